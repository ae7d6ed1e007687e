"""Config round trips, dotted overrides and their errors; atomic writes and staged run dirs."""

import dataclasses
import json

import pytest

from skylight_jax import config, io


@dataclasses.dataclass(frozen=True)
class Inner:
    spacing: float = 5.0
    tilts_deg: tuple = (-10.0, -30.0)
    gain: str = "first"
    steps: int = 3
    enabled: bool = True

    def __post_init__(self):
        if not self.spacing > 0:
            raise ValueError(f"Inner.spacing must be > 0, got {self.spacing}")


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = dataclasses.field(default_factory=Inner)
    voxel_size: float = 0.5
    max_range: float = float("inf")


def test_round_trip_through_json():
    cfg = config.override(Outer(), "inner.tilts_deg", "-5,-20,-40")
    d = json.loads(json.dumps(config.to_dict(cfg)))
    assert config.from_dict(Outer, d) == cfg
    assert cfg.inner.tilts_deg == (-5.0, -20.0, -40.0)


@pytest.mark.parametrize("key,value,expected", [
    ("inner.spacing", "10", 10.0),
    ("inner.steps", "7", 7),
    ("inner.enabled", "false", False),
    ("inner.gain", "depth", "depth"),
    ("voxel_size", "0.25", 0.25),
])
def test_override_coerces_types(key, value, expected):
    cfg = config.override(Outer(), key, value)
    got = config.get_path(cfg, key)
    assert got == expected and type(got) is type(expected)


def test_unknown_key_names_allowed_ones():
    with pytest.raises(config.ConfigError, match="unknown config key 'inner.spasing'.*spacing"):
        config.override(Outer(), "inner.spasing", "3")
    with pytest.raises(config.ConfigError, match="unknown config key"):
        config.get_path(Outer(), "nope.x")


def test_bad_values_are_one_line_errors():
    with pytest.raises(config.ConfigError, match="inner.steps must be an integer"):
        config.override(Outer(), "inner.steps", "2.5")
    with pytest.raises(config.ConfigError, match="Inner.spacing must be > 0"):
        config.override(Outer(), "inner.spacing", "-1")
    with pytest.raises(config.ConfigError, match="must be true or false"):
        config.override(Outer(), "inner.enabled", "maybe")
    with pytest.raises(config.ConfigError, match="key.path=value"):
        config.parse_assignment("nothing")


def test_load_toml_and_json(tmp_path):
    (tmp_path / "a.toml").write_text("voxel_size = 1.0\n[inner]\nspacing = 2.0\n")
    (tmp_path / "b.json").write_text('{"inner": {"gain": "depth"}}')
    assert config.from_dict(Outer, config.load_file(tmp_path / "a.toml")).inner.spacing == 2.0
    assert config.from_dict(Outer, config.load_file(tmp_path / "b.json")).inner.gain == "depth"
    (tmp_path / "c.toml").write_text("voxel_size = = 1")
    with pytest.raises(config.ConfigError, match="not valid"):
        config.load_file(tmp_path / "c.toml")
    with pytest.raises(config.ConfigError, match="does not exist"):
        config.load_file(tmp_path / "missing.toml")


def test_staged_dir_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), io.staged_dir(out) as stage:
        io.write_json(stage / "results.json", {"a": 1})
        raise KeyboardInterrupt
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_staged_dir_refuses_then_overwrites(tmp_path):
    out = tmp_path / "run"
    with io.staged_dir(out) as stage:
        io.write_json(stage / "results.json", {"a": 1})
    with pytest.raises(io.OutputExistsError, match="--overwrite"), io.staged_dir(out):
        pass
    with io.staged_dir(out, overwrite=True) as stage:
        io.write_json(stage / "results.json", {"a": 2})
    assert io.read_json(out / "results.json") == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_write_json_handles_arrays_and_inf(tmp_path):
    import numpy as np

    io.write_json(tmp_path / "x.json", {"a": np.arange(3), "b": float("inf"), "c": np.float32(2)})
    assert io.read_json(tmp_path / "x.json") == {"a": [0, 1, 2], "b": None, "c": 2.0}
