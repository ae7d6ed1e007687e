"""Test-wide settings: CPU only, and two host devices so the sharding tests have a mesh."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()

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
