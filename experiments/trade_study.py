"""The mission trade study: lander designs (along-track speed x pass altitude x aim pattern)
x rover path budgets; lander delta-v against combined coverage, with the Pareto set.

    python experiments/trade_study.py [--preset quick] [--out runs/trade] [any option of
        `skylight-jax trade`: --speeds, --pass-altitudes, --aims, --budgets, --set KEY=VALUE]

Defaults: the `quick` preset with the planner's candidate grid at 15 m, 6 speeds x 4 pass
altitudes x 3 aim patterns + the preset's lander = 73 designs, budgets 100/200/300 m and the
whole plan (the quick plans are ~300 m long). Resumable: rerun the same command to finish an
interrupted study. Multi-process: start the same command in every process with
SKYLIGHT_COORDINATOR=host:port, SKYLIGHT_NUM_PROCESSES and SKYLIGHT_PROCESS_ID, --out on a
shared filesystem; process i runs designs j % n == i and process 0 writes the table.
"""

import argparse
import sys

from skylight_jax import cli

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="quick")
    p.add_argument("--out", default="runs/trade")
    p.add_argument("--budgets", default="100,200,300,inf")
    a, rest = p.parse_known_args(sys.argv[1:])
    # The quick preset's planner grid at 15 m (a later --set of the key wins).
    grid = ["--set", "planner.grid_spacing_m=15"] if a.preset == "quick" else []
    sys.exit(cli.main(["trade", "--preset", a.preset, "--out", a.out, "--budgets", a.budgets,
                       "--quiet", *grid, *rest]))
