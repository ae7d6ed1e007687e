"""One process of the 2-process outer-loop test (launched by tests/test_trade.py): a trade
study and an outer sweep (with `fake_sweep`'s stand-in runs) split over jax.distributed."""

import json
import math
import os
import sys
from pathlib import Path

os.environ["JAX_PLATFORMS"] = "cpu"
# One CPU device per process (conftest leaves a set device count alone).
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
sys.path[:0] = [str(Path(__file__).parent), str(Path(__file__).parent.parent)]

import fake_sweep  # noqa: E402
from conftest import TINY, tiny_config  # noqa: E402

from skylight_jax.core import runtime  # noqa: E402
from skylight_jax.experiment.presets import TradeConfig  # noqa: E402
from skylight_jax.studies import sweep, trade  # noqa: E402


def main():
    port, pid, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    runtime.init_distributed(f"127.0.0.1:{port}", 2, pid)
    fake_sweep.patch(setattr)
    sweep.outer_sweep(fake_sweep.GRID, out / "sweep", preset="small", sets=TINY,
                    progress=False)
    tc = TradeConfig(speeds_mps=(15,), pass_altitudes_m=(40,),
                           aim_patterns=("raster",), budgets_m=(50, math.inf),
                           frame_bucket=64)
    names = [n for n, _ in trade.designs(tiny_config().lander, tc)]
    trade.run_trade(tiny_config(), tc, out / "trade", progress=False)
    (out / f"ran{pid}.json").write_text(json.dumps({
        "points": fake_sweep.RAN, "designs": [names[i] for i in runtime.process_share(
            len(names))]}))
    import jax

    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
