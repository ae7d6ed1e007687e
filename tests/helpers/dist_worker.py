"""One process of the 2-process jax.distributed test (launched by tests/test_parallel.py)."""

import json
import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ.pop("XLA_FLAGS", None)  # one CPU device per process: the mesh spans processes

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from skylight_jax.core import runtime


def member(p):
    x = jnp.linspace(0.0, 1.0, 64)
    return {"y": jnp.sum(jnp.sin(p["a"] * x) * p["b"]), "v": p["a"] * x[:3]}


def main():
    port, pid, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    runtime.init_distributed(f"127.0.0.1:{port}", 2, pid)
    assert jax.process_count() == 2, jax.process_count()
    params = {"a": np.linspace(0.5, 3.0, 7).astype(np.float32),
              "b": np.arange(7, dtype=np.float32)}
    res = runtime.sharded_map(jax.vmap(member), params)
    with open(out, "w") as f:
        json.dump({"y": res["y"].tolist(), "v": res["v"].tolist(),
                   "devices": len(jax.devices())}, f)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
