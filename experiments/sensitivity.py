"""A vmapped sensitivity study: coverage and false-occupied rate of the three scenarios
against LIDAR range noise and pointing errors, every member in one jitted call sharded over
all devices.

    python experiments/sensitivity.py [--preset quick] [--param range_std]
        [--values 0,0.05,0.1,0.2,0.5] [--seeds 4] [--out DIR]

Parameters: see skylight_jax.studies.sensitivity.BATCH_PARAMS. Multi-host: start the same command on
every host with SKYLIGHT_COORDINATOR=host:port, SKYLIGHT_NUM_PROCESSES, SKYLIGHT_PROCESS_ID.
"""

import argparse
import sys

from skylight_jax import cli
from skylight_jax.core import runtime

if __name__ == "__main__":
    runtime.init_distributed()
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="quick")
    p.add_argument("--param", default="range_std")
    p.add_argument("--values", default="0,0.05,0.1,0.2,0.5")
    p.add_argument("--seeds", default="4")
    p.add_argument("--out", default="runs/sensitivity")
    a, rest = p.parse_known_args(cli.normalize_argv(sys.argv[1:]))  # --values -1,0.1
    sys.exit(cli.main(["sensitivity", "--preset", a.preset, "--param", a.param, "--values",
                       a.values, "--seeds", a.seeds, "--out", a.out, *rest]))
