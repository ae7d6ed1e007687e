"""Config round trips, dotted overrides and their errors; atomic writes and staged run dirs."""

import dataclasses
import json
import os

import pytest

from skylight_jax.core import config, files
from skylight_jax.core.errors import ConfigError, OutputExistsError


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
    ("inner.tilts_deg", "[-1, 2.5]", (-1.0, 2.5)),
    ("inner.tilts_deg", "(3;4)", (3.0, 4.0)),
    ("inner.tilts_deg", "-7", (-7.0,)),
])
def test_override_coerces_types(key, value, expected):
    cfg = config.override(Outer(), key, value)
    got = config.get_path(cfg, key)
    assert got == expected and type(got) is type(expected)


def test_unknown_key_names_allowed_ones():
    with pytest.raises(ConfigError, match="unknown config key 'inner.spasing'.*spacing"):
        config.override(Outer(), "inner.spasing", "3")
    with pytest.raises(ConfigError, match="unknown config key"):
        config.get_path(Outer(), "nope.x")


def test_bad_values_are_one_line_errors():
    with pytest.raises(ConfigError, match="inner.steps must be an integer"):
        config.override(Outer(), "inner.steps", "2.5")
    with pytest.raises(ConfigError, match="Inner.spacing must be > 0"):
        config.override(Outer(), "inner.spacing", "-1")
    with pytest.raises(ConfigError, match="must be true or false"):
        config.override(Outer(), "inner.enabled", "maybe")
    with pytest.raises(ConfigError, match="key.path=value"):
        config.parse_assignment("nothing")


def test_load_toml_and_json(tmp_path):
    (tmp_path / "a.toml").write_text("voxel_size = 1.0\n[inner]\nspacing = 2.0\n")
    (tmp_path / "b.json").write_text('{"inner": {"gain": "depth"}}')
    assert config.from_dict(Outer, config.load_file(tmp_path / "a.toml")).inner.spacing == 2.0
    assert config.from_dict(Outer, config.load_file(tmp_path / "b.json")).inner.gain == "depth"
    (tmp_path / "c.toml").write_text("voxel_size = = 1")
    with pytest.raises(ConfigError, match="not valid"):
        config.load_file(tmp_path / "c.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        config.load_file(tmp_path / "missing.toml")


def test_staged_dir_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), files.staged_dir(out) as stage:
        files.write_json(stage / "results.json", {"a": 1})
        raise KeyboardInterrupt
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def _fake_run(stage, value):
    files.write_json(stage / "results.json", {"a": value})
    files.write_json(stage / "config.json", {})


def test_staged_dir_refuses_then_overwrites(tmp_path):
    out = tmp_path / "run"
    with files.staged_dir(out) as stage:
        _fake_run(stage, 1)
    assert files.written_kind(out) == "run"
    with pytest.raises(OutputExistsError, match="--overwrite"), files.staged_dir(out):
        pass
    with files.staged_dir(out, overwrite=True) as stage:
        _fake_run(stage, 2)
    assert files.read_json(out / "results.json") == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_overwrite_replaces_only_what_this_program_wrote(tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "important.txt").write_text("keep")
    for overwrite in (False, True):
        with pytest.raises(OutputExistsError, match="did not write"), \
                files.staged_dir(user, overwrite=overwrite):
            pytest.fail("the block must not run")
    assert (user / "important.txt").read_text() == "keep"
    # a marker alone does not make a run: its files must be there too
    files.write_marker(user, "run")
    with pytest.raises(OutputExistsError, match="did not write"):
        files.check_output_dir(user, overwrite=True)
    # a sweep directory is not a run directory
    sweep, _ = files.open_dir(tmp_path / "sweep", "sweep")
    files.write_json(sweep / "sweep.json", {})
    with pytest.raises(OutputExistsError, match="sweep directory, not a run directory"):
        files.check_output_dir(sweep, overwrite=True, kind="run")
    assert files.open_dir(sweep, "sweep") == (sweep, True)
    with pytest.raises(OutputExistsError, match="did not write"):
        files.open_dir(user, "sweep")
    # an empty directory may be used
    (tmp_path / "empty").mkdir()
    with files.staged_dir(tmp_path / "empty") as stage:
        _fake_run(stage, 3)
    assert files.read_json(tmp_path / "empty" / "results.json") == {"a": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "sweep", "user"]


@pytest.mark.parametrize("out,match", [
    ("", "empty string"), (".", "current directory"), ("..", "parent of the current"),
    ("/", "root directory"), ("~", "home directory")])
def test_never_an_output_directory(out, match, tmp_path, monkeypatch):
    (tmp_path / "home").mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    out = str(tmp_path / "home") if out == "~" else out
    with pytest.raises(OutputExistsError, match=match):
        files.check_output_dir(out, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["home"]


def test_staged_dir_checks_first_and_removes_the_parents_it_made(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="cannot be written"), \
            files.staged_dir(tmp_path / "afile" / "sub"):
        pytest.fail("the block must not run")
    with pytest.raises(RuntimeError), files.staged_dir(tmp_path / "a" / "b" / "run") as stage:
        assert stage.parent == tmp_path / "a" / "b"
        raise RuntimeError
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_something_appearing_during_the_run_is_kept(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(OutputExistsError, match="kept in"), files.staged_dir(out) as stage:
        _fake_run(stage, 1)
        out.mkdir()
        (out / "theirs.txt").write_text("keep")  # another program, mid-run
    assert (out / "theirs.txt").read_text() == "keep"
    (kept,) = tmp_path.glob("run.new-*/run")
    assert files.read_json(kept / "results.json") == {"a": 1}
    assert not list(tmp_path.glob(".run.*"))


def test_modes_honour_the_umask(tmp_path):
    import stat

    old = os.umask(0o027)
    try:
        files.write_atomic(tmp_path / "a.txt", "x")
        with files.atomic_path(tmp_path / "b.bin") as tmp, open(tmp, "wb") as f:
            f.write(b"y")
        with files.staged_dir(tmp_path / "run") as stage:
            _fake_run(stage, 1)
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
    assert mode(tmp_path / "a.txt") == mode(tmp_path / "b.bin") == 0o640
    assert mode(tmp_path / "run") == 0o750 and mode(tmp_path / "run" / files.MARKER) == 0o640


def test_write_run_takes_out_or_stage():
    from skylight_jax.experiment import outputs

    with pytest.raises(TypeError, match="exactly one"):
        outputs.write_run(None)
    with pytest.raises(TypeError, match="exactly one"):
        outputs.write_run(None, "a", stage="b")


def test_resolve_merges_everything_then_validates_once(tmp_path):
    import itertools

    from skylight_jax.experiment import presets

    sets = ["scene.pit_radius=45", "scene.pit_undercut=15", "scene.target_size=150"]
    with pytest.raises(ConfigError, match="pit_radius"):  # one at a time: refused
        cfg = presets.preset("paper")
        for s in sets:
            cfg = presets.apply_set(cfg, s)
    got = {presets.resolve("paper", sets=order) for order in itertools.permutations(sets)}
    assert len(got) == 1
    (cfg,) = got
    assert (cfg.scene.pit_radius, cfg.scene.pit_undercut, cfg.scene.target_size) == (
        45.0, 15.0, 150.0)
    # files first, then --set; a later value wins for the same key
    (tmp_path / "a.toml").write_text("seed = 4\nvoxel_size = 2.0\n[planner]\nn_pans = 4\n")
    (tmp_path / "b.json").write_text('{"seed": 5, "planner": {"min_gain": 3}}')
    cfg = presets.resolve("quick", [tmp_path / "a.toml", tmp_path / "b.json"],
                          ["seed=6", "seed=7"])
    assert (cfg.seed, cfg.voxel_size, cfg.planner.n_pans, cfg.planner.min_gain) == (
        7, 2.0, 4, 3)
    with pytest.raises(ConfigError, match="unknown preset"):
        presets.resolve("fastest")


def test_top_level_must_be_a_table(tmp_path):
    (tmp_path / "list.json").write_text("[1, 2, 3]")
    with pytest.raises(ConfigError, match="table of keys at the top level, got a list"):
        config.load_file(tmp_path / "list.json")
    with pytest.raises(ConfigError, match="table of keys"):
        config.from_dict(Outer, [1, 2, 3])
    with pytest.raises(ConfigError, match="inner must be a table"):
        config.from_dict(Outer, {"inner": 3})
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not valid"):
        config.load_file(tmp_path / "bin.toml")
    with pytest.raises(ConfigError, match="is not a file"):
        config.load_file(tmp_path)


def test_write_json_handles_arrays_and_inf(tmp_path):
    import numpy as np

    files.write_json(tmp_path / "x.json",
                     {"a": np.arange(3), "b": float("inf"), "c": np.float32(2)})
    assert files.read_json(tmp_path / "x.json") == {"a": [0, 1, 2], "b": None, "c": 2.0}


def test_a_parent_made_meanwhile_by_another_process_is_used(tmp_path, monkeypatch):
    """Two processes of a distributed sweep create the same missing parent: the loser of the
    race uses it (not an error) and does not count it as its own to remove."""
    import pathlib

    from skylight_jax.core import files

    real = pathlib.Path.mkdir
    target = tmp_path / "sweep" / "points"

    def racing(self, *a, **kw):
        if self == target:
            real(self)  # the other process got there first
        return real(self, *a, **kw)

    monkeypatch.setattr(pathlib.Path, "mkdir", racing)
    created = files._make_parents(target)
    assert target.is_dir() and created == [tmp_path / "sweep"]
    monkeypatch.undo()
    with files.staged_dir(tmp_path / "other" / "points" / "p", kind="run") as stage:
        (stage / "x").write_text("1")
    assert (tmp_path / "other" / "points" / "p" / "x").read_text() == "1"


def test_a_json_true_is_not_a_number(tmp_path, capsys, monkeypatch):
    """``{"voxel_size": true}`` in a config file, as typed: refused in one line naming the
    key before any work (it used to be taken as 1.0), nothing written."""
    from skylight_jax import cli
    from skylight_jax.experiment import runner

    def started(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(runner, "run", started)
    f = tmp_path / "c.json"
    f.write_text('{"voxel_size": true}')
    out = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", "--config", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "voxel_size must be in [0.05, 10] metres, got True" in err
    assert not out.exists()


def test_no_number_key_takes_a_bool():
    """Every number-valued key of the paper preset (and each entry of a list of numbers)
    refuses JSON/TOML true and false: the conversion passes bools on unchanged and the one
    number validator (`checks.number`) refuses them."""
    from skylight_jax.experiment import presets

    base = presets.preset("paper")
    keys = [k for k in config.leaf_paths(base)
            if not isinstance(config.get_path(base, k), bool | str)]
    assert "voxel_size" in keys and "planner.tilts_deg" in keys and "seed" in keys
    accepted = []
    for key in keys:
        for value in (True, False, [True]):
            try:
                cfg = config.from_dict(type(base), config.nested(key, value), base=base)
            except config.ConfigError:
                continue
            accepted.append((key, value, config.get_path(cfg, key)))
    assert accepted == []


@pytest.mark.parametrize("how, key, env", [
    ("set", "planner.chunk_size=16", "SKYLIGHT_VIEW_CHUNK"),
    ("set", "planner.ray_chunk=512", "SKYLIGHT_SCORE_CHUNK"),
    ("file", '{"frames_per_call": 8}', "SKYLIGHT_FRAMES_PER_CALL"),
])
def test_runtime_settings_are_not_experiment_keys(how, key, env, tmp_path, capsys, monkeypatch):
    """The execution knobs (they change no result) left the experiment's config for the
    runtime policy: an override of one, as typed, is a one-line exit 2 naming the environment
    variable that sets it, before any work; nothing is written."""
    from skylight_jax import cli
    from skylight_jax.experiment import runner

    def started(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(runner, "run", started)
    if how == "file":
        f = tmp_path / "c.json"
        f.write_text(key)
        extra = ["--config", str(f)]
    else:
        extra = ["--set", key]
    out = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "is a runtime setting now" in err and env in err
    assert not out.exists()


def test_runtime_sizes_come_from_the_environment(monkeypatch):
    """`runtime.policy` takes each size from SKYLIGHT_<FIELD> when set (an integer >= 1,
    else a one-line ConfigError naming the variable); a results.json written before the
    knobs moved (its config holds them) still loads."""
    from skylight_jax.core import runtime
    from skylight_jax.experiment import presets

    base = runtime.policy("cpu", 1)
    monkeypatch.setenv("SKYLIGHT_FRAMES_PER_CALL", "5")
    monkeypatch.setenv("SKYLIGHT_VIEW_CHUNK", "7")
    p = runtime.policy("cpu", 1)
    assert (p.frames_per_call, p.view_chunk) == (5, 7)
    assert dataclasses.replace(p, frames_per_call=base.frames_per_call,
                               view_chunk=base.view_chunk) == base
    monkeypatch.setenv("SKYLIGHT_VIEW_CHUNK", "0")
    with pytest.raises(ConfigError, match="SKYLIGHT_VIEW_CHUNK must be an integer >= 1"):
        runtime.policy("cpu", 1)
    monkeypatch.delenv("SKYLIGHT_VIEW_CHUNK")
    old = presets.config_dict(presets.preset("small"))
    old["frames_per_call"] = 32
    old["planner"]["chunk_size"] = 128
    old["planner"]["ray_chunk"] = 0
    assert presets.config_from_dict(old) == presets.preset("small")


def test_trade_grid_is_part_of_the_config_tree(capsys):
    """The trade study's grid is the tree's `trade` section: reachable by --set (an optional
    list too), listed by `keys`, and left out of what a run's results depend on."""
    from skylight_jax import cli
    from skylight_jax.experiment import presets

    cfg = presets.resolve("small", sets=["trade.pass_altitudes_m=40,60",
                                         "trade.budgets_m=100,inf", "trade.aim_patterns=nadir"])
    assert cfg.trade.pass_altitudes_m == (40.0, 60.0)
    assert cfg.trade.budgets_m == (100.0, float("inf"))
    assert cfg.trade.aim_patterns == ("nadir",)
    assert presets.resolve("small", sets=["trade.pass_altitudes_m=none"]).trade == \
        presets.TradeConfig()
    assert "trade" in presets.config_dict(cfg) and "trade" not in presets.run_settings(cfg)
    assert presets.run_settings(cfg) == presets.run_settings(presets.preset("small"))
    assert cli.main(["keys", "--preset", "small"]) == 0
    listed = capsys.readouterr().out
    assert "trade.speeds_mps" in listed and "trade.pass_altitudes_m" in listed
