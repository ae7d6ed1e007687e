"""Sweep the candidate-position grid spacing of the informed planner (outer loop).

    python experiments/sweep_grid_spacing.py [--preset quick] [--values 5,10,15] [--out DIR]

Resumable: rerun into the same --out and finished points are skipped.
"""

import argparse
import sys

from skylight_jax import cli

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="quick")
    p.add_argument("--values", default="5,10,15")
    p.add_argument("--out", default="runs/sweep-grid-spacing")
    a, rest = p.parse_known_args()
    sys.exit(cli.main(["sweep", "--preset", a.preset, "--param", "planner.grid_spacing_m",
                       "--values", a.values, "--out", a.out, *rest]))
