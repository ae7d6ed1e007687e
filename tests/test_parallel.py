"""Sharded batches equal unsharded ones: 2 host devices, and 2 processes on 127.0.0.1."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skylight_jax.core import runtime

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE / "helpers"))
import procs  # noqa: E402

# Runs experiments, processes or notebooks: the whole suite only (make test).
pytestmark = pytest.mark.slow


def _member(p):
    x = jnp.linspace(0.0, 1.0, 64)
    return {"y": jnp.sum(jnp.sin(p["a"] * x) * p["b"]), "v": p["a"] * x[:3]}


def _params(n=7):
    return {"a": np.linspace(0.5, 3.0, n).astype(np.float32), "b": np.arange(n, dtype=np.float32)}


def test_two_host_devices_present():
    assert len(jax.devices()) == 2, "conftest must force 2 host devices"


@pytest.mark.parametrize("n", [1, 2, 7])
def test_sharded_equals_unsharded(n):
    p = _params(n)
    ref = jax.vmap(_member)({k: jnp.asarray(v) for k, v in p.items()})
    got = runtime.sharded_map(jax.vmap(_member), p)
    np.testing.assert_array_equal(got["y"], np.asarray(ref["y"]))
    np.testing.assert_array_equal(got["v"], np.asarray(ref["v"]))
    assert got["y"].shape == (n,)


def test_sharded_map_rejects_ragged_batches():
    with pytest.raises(ValueError, match="leading batch size"):
        runtime.sharded_map(jax.vmap(_member), {"a": np.ones(3), "b": np.ones(4)})


def test_two_processes_jax_distributed(tmp_path):
    outs = [tmp_path / f"out{pid}.json" for pid in range(2)]
    procs.run_workers(HERE / "helpers" / "dist_worker.py", lambda pid: [outs[pid]],
                      timeout=120)
    ref = jax.vmap(_member)({k: jnp.asarray(v) for k, v in _params().items()})
    for out in outs:
        res = json.loads(out.read_text())
        assert res["devices"] == 2
        np.testing.assert_allclose(res["y"], np.asarray(ref["y"]), rtol=1e-6)
        np.testing.assert_allclose(res["v"], np.asarray(ref["v"]), rtol=1e-6)


def _fresh_python(code, **env_extra):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", **env_extra)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)


def test_use_host_cores_in_a_fresh_process():
    code = ("from skylight_jax.core import runtime; import jax; n = runtime.use_host_cores(); "
            "print(n, len(jax.devices()), runtime.use_host_cores())")
    out = _fresh_python(code, SKYLIGHT_HOST_DEVICES="3")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["3", "3", "None"]  # set once; a second call is a no-op
    off = _fresh_python(code, SKYLIGHT_HOST_DEVICES="1")
    assert off.stdout.split() == ["None", "1", "None"]


def test_cli_bad_host_devices_exit_2():
    out = _fresh_python("import sys; from skylight_jax import cli; "
                        "sys.exit(cli.main(['keys']))", SKYLIGHT_HOST_DEVICES="two")
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "skylight-jax: error: SKYLIGHT_HOST_DEVICES must be an integer >= 1, got 'two'"]
