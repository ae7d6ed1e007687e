"""Sweep the candidate-position grid spacing of the informed planner (outer loop).

    python experiments/sweep_grid_spacing.py [--preset quick] [--values 5,10,15] [--out DIR]

Resumable: rerun into the same --out and finished points are skipped.
"""

import sys

from skylight_jax.cli import script_main

if __name__ == "__main__":
    sys.exit(script_main("planner.grid_spacing_m", "5,10,15", "runs/sweep-grid-spacing"))
