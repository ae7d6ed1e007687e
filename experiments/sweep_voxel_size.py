"""Sweep the model voxel size (shape-changing: an outer loop, one run directory per point).

    python experiments/sweep_voxel_size.py [--preset quick] [--values 0.5,1.0,2.0] [--out DIR]

Resumable: rerun into the same --out and finished points are skipped.
"""

import sys

from skylight_jax.cli import script_main

if __name__ == "__main__":
    sys.exit(script_main("voxel_size", "0.5,1.0,2.0", "runs/sweep-voxel-size"))
