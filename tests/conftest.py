"""Test-wide settings: CPU only, two host devices so the sharding tests have a mesh, and one
persistent XLA compilation cache."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
# The suite starts many processes (CLI runs, notebooks, distributed workers) that compile
# the same kernels for the same shapes: with one persistent compilation cache (set in the
# environment, so every child process shares it) each is compiled once per machine, not once
# per process. Kept in .pytest_cache/ (`make clean` removes it); results never depend on it.
# SKYLIGHT_TEST_JAX_CACHE=0 turns it off.
if os.environ.get("SKYLIGHT_TEST_JAX_CACHE", "1") != "0":
    # One cache per pytest-xdist worker (and the processes it starts): JAX writes a cache
    # entry without a lock, so two workers sharing a directory could read a half-written one.
    # (The workers inherit the controlling process's environment, hence the replacement of
    # its default directory by the worker's own.)
    _base = pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax"
    _worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if os.environ.get("JAX_COMPILATION_CACHE_DIR", str(_base)) == str(_base):
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(
            _base.with_name(f"jax-{_worker}") if _worker else _base)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

import pytest  # noqa: E402

from skylight_jax.experiment import presets  # noqa: E402

# A tiny experiment (the `small` preset, coarser sensors): shared by the runner, CLI and
# sensitivity tests so its kernels compile once per session.
TINY = ["lander_lidar.resolution=24", "rover_lidar.resolution=16",
        "planner.grid_spacing_m=12", "lander.frame_rate_hz=0.5"]


def tiny_config(*extra):

    cfg = presets.preset("small")
    for s in TINY + list(extra):
        cfg = presets.apply_set(cfg, s)
    return cfg


@pytest.fixture(scope="session")
def tiny_results():
    from skylight_jax.experiment import runner

    return runner.run(tiny_config(), progress=False)


# The slow tier: tests marked `slow` in their files, and those measured at 3 s or more
# (tests/slow_tests.txt, written by tests/helpers/tier.py: `make test-tiers`).
_SLOW_LIST = pathlib.Path(__file__).resolve().parent / "slow_tests.txt"


def pytest_collection_modifyitems(config, items):
    if not _SLOW_LIST.is_file():
        return
    listed = {line.strip() for line in _SLOW_LIST.read_text().splitlines()
              if line.strip() and not line.startswith("#")}
    for item in items:
        if item.nodeid in listed:
            item.add_marker(pytest.mark.slow)
