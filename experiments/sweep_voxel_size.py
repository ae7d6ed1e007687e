"""Sweep the model voxel size (shape-changing: an outer loop, one run directory per point).

    python experiments/sweep_voxel_size.py [--preset quick] [--values 0.5,1.0,2.0] [--out DIR]

Resumable: rerun into the same --out and finished points are skipped.
"""

import argparse
import sys

from skylight_jax import cli

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="quick")
    p.add_argument("--values", default="0.5,1.0,2.0")
    p.add_argument("--out", default="runs/sweep-voxel-size")
    a, rest = p.parse_known_args()
    sys.exit(cli.main(["sweep", "--preset", a.preset, "--param", "voxel_size", "--values",
                       a.values, "--out", a.out, *rest]))
