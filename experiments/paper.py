"""The paper's experiment (section 5): the three-scenario table beside the paper's numbers.

    python experiments/paper.py [--preset paper|quick] [--out runs/paper] [--set key=value ...]

A thin wrapper over `skylight-jax run`; the run directory holds results.json, table.md,
figures/ and models/.
"""

import datetime
import sys

from skylight_jax import cli

if __name__ == "__main__":
    args = sys.argv[1:]

    def given(opt):
        return any(a == opt or a.startswith(opt + "=") for a in args)

    if not given("--preset"):
        args = ["--preset", "paper", *args]
    if not given("--out"):
        args += ["--out", f"runs/paper-{datetime.datetime.now():%Y%m%d-%H%M%S}"]
    sys.exit(cli.main(["run", *args]))
