"""A stand-in for `runner.run` / `outputs.write_run` in outer-sweep tests of the
splitting and aggregation logic (results derived from the point's config, no JAX work)."""

from skylight_jax.core import files
from skylight_jax.experiment import outputs, runner
from skylight_jax.studies import sweep

VALUES = ["1.0", "1.5", "2.0"]  # the swept voxel_size values
GRID = {"voxel_size": VALUES}
RAN: list[int] = []  # indices of the points this process ran


def fake_run(cfg, progress=True):
    RAN.append(VALUES.index(f"{cfg.voxel_size:.1f}"))
    return cfg


def fake_write_run(cfg, stage):
    v = cfg.voxel_size
    files.write_json(stage / "config.json", sweep.comparable(cfg))
    files.write_json(stage / "results.json", {"scenarios": {
        "lander": {"coverage": v / 10}, "rover": {"coverage": v / 5, "path_length_m": 100 * v},
        "combined": {"coverage": v / 4, "path_length_m": 50 * v}}, "timings_s": {"total": 0.0}})


def patch(setattr_fn):
    """Installs the fakes with `setattr_fn(obj, name, value)` (monkeypatch.setattr or
    setattr)."""
    setattr_fn(runner, "run", fake_run)  # what studies.sweep.outer_sweep calls
    setattr_fn(outputs, "write_run", fake_write_run)
