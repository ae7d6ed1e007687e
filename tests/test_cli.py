"""The command line: one-line errors with exit status 2, refusal to overwrite, resume (and
refusal to resume a point computed with other settings). Subprocess checks of the refusals,
signals and file modes are in test_safety.py."""

import json
import subprocess
import sys

import pytest
from conftest import TINY

from skylight_jax import cli
from skylight_jax.core import files
from skylight_jax.experiment import runner
from skylight_jax.studies import sweep


def _sets(*extra):
    out = ["--preset", "small"]
    for s in TINY + list(extra):
        out += ["--set", s]
    return out


def test_unknown_key_subprocess_exit_2_no_traceback(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "skylight_jax.cli", "run", "--set",
                        "planner.grid_spacing=5", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "planner.grid_spacing" in lines[0] and "grid_spacing_m" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--set", "voxel_size=-1"], "voxel_size must be in [0.05, 10]"),
    (["--set", "scene.pit_radius=nan"], "SceneConfig.pit_radius"),
    (["--set", "planner.gain=best"], "PlannerConfig.gain must be one of"),
    (["--set", "rover_lidar.dropout=1.5"], "LidarSpec.dropout must be in [0, 1)"),
    (["--set", "planner.n_pans=2.5"], "planner.n_pans must be an integer"),
    (["--set", "shadows.far_posting_m=0.1"], "far_posting_m must be in [1, 300]"),
    (["--set", "shadows.far_posting_m=700"], "far_posting_m must be in [1, 300]"),
    (["--set", "shadows.truth=mesh"], "ShadowConfig.truth must be one of"),
    (["--set", "clock.start_h=0"], "ClockConfig.start_h must put the sun above the horizon"),
    (["--set", "nonsense"], "key.path=value"),
    (["--preset", "fastest"], "unknown preset 'fastest'"),
])
def test_bad_values_one_line_exit_2(args, needle, tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(["run", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_footprint_wider_than_the_target_refused_before_any_work(tmp_path, capsys,
                                                                monkeypatch):
    """The small preset's target is 60 one-metre voxels: a 60 m footprint's 61-cell window
    does not fit its hazard maps, refused with the range that fits before anything runs."""
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("the run started"))
    out = tmp_path / "run"
    code = cli.main(["run", *_sets("terrain.footprint_m=60"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "terrain.footprint_m must be in (0, 60) metres" in err and "60 x 60 cells" in err
    assert not out.exists()


def test_config_file_errors(tmp_path, capsys):
    bad = tmp_path / "c.toml"
    bad.write_text("[planner]\nspacing = 3\n")
    assert cli.main(["run", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "unknown config key 'planner.spacing'" in capsys.readouterr().err


@pytest.mark.slow
def test_run_refuses_existing_then_overwrites(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", *_sets("figures=false"), "--quiet", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "lander + informed rover" in printed and str(out) in printed
    first = json.loads((out / "results.json").read_text())
    assert cli.main(["run", *_sets("figures=false"), "--quiet", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert json.loads((out / "results.json").read_text()) == first
    assert cli.main(["run", *_sets("figures=false"), "--quiet", "--overwrite", "--out",
                     str(out)]) == 0


@pytest.mark.slow
def test_sweep_resumes(tmp_path, capsys):
    out = tmp_path / "sweep"
    base = ["sweep", *_sets("figures=false", "exports=false"), "--quiet", "--out", str(out),
            "--param", "planner.min_gain"]
    assert cli.main([*base, "--values", "1"]) == 0
    assert (out / "points" / "planner.min_gain=1" / "results.json").is_file()
    # A point stored before the runtime sizes left the config (its config.json holds them)
    # is the same point: they change no result, so resume does not compare on them.
    stored_path = out / "points" / "planner.min_gain=1" / "config.json"
    stored = json.loads(stored_path.read_text())
    stored["frames_per_call"], stored["planner"]["chunk_size"] = 8, 16
    stored_path.write_text(json.dumps(stored))
    capsys.readouterr()
    assert cli.main([*base, "--values", "1,50"]) == 0
    table = (out / "table.md").read_text()
    assert "| 1 |" in table and "resumed" in table and "| 50 |" in table and "ran" in table
    assert (out / "figures" / "sweep.png").is_file()
    # a bad value anywhere in the grid fails before anything runs
    assert cli.main([*base, "--values", "1,-3"]) == 2
    assert not (out / "points" / "planner.min_gain=-3").exists()
    assert sweep_leftovers(out) == []


def sweep_leftovers(out):
    return sorted(str(p) for p in out.rglob("*") if ".staging-" in p.name or ".old-" in p.name)


@pytest.mark.slow
def test_sweep_refuses_other_settings_then_overwrite_reruns(tmp_path, capsys):
    """Issue 12 "Why" 4: a rerun with --set seed=3 must not report seed-0 results."""
    out = tmp_path / "sweep"
    base = ["sweep", *_sets("figures=false", "exports=false"), "--quiet", "--out", str(out),
            "--param", "planner.min_gain", "--values", "1"]
    assert cli.main(base) == 0
    point = out / "points" / "planner.min_gain=1"
    before = (point / "results.json").read_bytes()
    capsys.readouterr()
    assert cli.main([*base, "--set", "seed=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seed: 0 -> 3" in err[0] and "--overwrite" in err[0], err
    assert (point / "results.json").read_bytes() == before
    assert json.loads((point / "config.json").read_text())["seed"] == 0
    assert cli.main([*base, "--set", "seed=3", "--overwrite"]) == 0
    assert json.loads((point / "config.json").read_text())["seed"] == 3
    assert "| ran |" in (out / "table.md").read_text()
    assert cli.main([*base, "--set", "seed=3"]) == 0  # the same settings again: resumed
    assert "| resumed |" in (out / "table.md").read_text()
    assert sweep_leftovers(out) == []


def test_sweep_directory_guarded(tmp_path, capsys):
    """A sweep never writes into, or resumes from, what it did not write; all before work."""
    user = tmp_path / "user"
    user.mkdir()
    (user / "important.txt").write_text("keep")
    args = ["sweep", *_sets(), "--quiet", "--param", "seed", "--values", "1"]
    assert cli.main([*args, "--out", str(user), "--overwrite"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert sorted(p.name for p in user.iterdir()) == ["important.txt"]
    # a run directory is not a sweep directory
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text("{}")
    (run / "config.json").write_text("{}")
    files.write_marker(run, "run")
    assert cli.main([*args, "--out", str(run), "--overwrite"]) == 2
    assert "is a skylight-jax run directory, not a sweep directory" in capsys.readouterr().err
    # a point directory holding a user's file stops the sweep before it runs anything
    sweep = tmp_path / "sweep"
    files.open_dir(sweep, "sweep")
    files.write_json(sweep / "sweep.json", {})
    (sweep / "points" / "seed=1").mkdir(parents=True)
    (sweep / "points" / "seed=1" / "mine.txt").write_text("keep")
    assert cli.main([*args, "--out", str(sweep), "--overwrite"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (sweep / "points" / "seed=1" / "mine.txt").read_text() == "keep"


def test_only_config_errors_are_user_errors(tmp_path, capsys):
    bad = tmp_path / "list.json"
    bad.write_text("[1, 2, 3]")
    assert cli.main(["run", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "table of keys" in err[0]
    assert cli.main(["keys", "--preset", "nope"]) == 2
    allowed = "allowed: estimated, mission, paper, polar, quick, small"
    assert f"unknown preset 'nope'; {allowed}" in capsys.readouterr().err
    assert cli.main(["run", "--out", str(tmp_path / "r"), "--bogus"]) == 2  # argparse: 1 line
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bogus" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["list.json"]


@pytest.mark.slow
def test_sensitivity_command_writes_a_marked_directory(tmp_path, capsys):
    out = tmp_path / "sens"
    args = ["sensitivity", *_sets("figures=false", "exports=false"), "--quiet", "--param",
            "range_std", "--values", "0,0.2", "--out", str(out)]
    assert cli.main(args) == 0
    assert "2 members in one vmapped call" in capsys.readouterr().out
    assert files.written_kind(out) == "sensitivity"
    summary = files.read_json(out / "sensitivity.json")["summary"]
    assert [row["range_std"] for row in summary] == [0.0, 0.2]
    # issue 20, item 9.3: precision at tolerance 0 and the F-score beside coverage
    assert "| combined precision % | combined F % |" in (out / "table.md").read_text()
    clean, noisy = summary
    assert noisy["combined_precision"] < clean["combined_precision"]
    assert noisy["combined_f_score"] < clean["combined_f_score"]
    assert cli.main(args) == 2  # exists: refused before the base run
    assert "--overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sens"]


def test_keys_lists_every_key(capsys):
    assert cli.main(["keys", "--preset", "paper"]) == 0
    text = capsys.readouterr().out
    assert "planner.grid_spacing_m = 5.0" in text and "scene.pit_radius = 30.0" in text


@pytest.fixture
def no_work(monkeypatch):
    """Any scene built fails the test: a refusal must come before the work."""

    def started(*a, **k):
        raise AssertionError("work started: the scene was built")

    monkeypatch.setattr(runner, "make_scene", started)


@pytest.mark.parametrize("sets,needle", [
    # an OverflowError (jax.random.PRNGKey) once the noisy lander scanned; 2**32 aliased 0
    (["seed=100000000000000000000", "rover_lidar.dropout=0.1"],
     "ExperimentConfig.seed must be an integer in [0, 2147483647], got 100000000000000000000"),
    (["seed=4294967296"], "ExperimentConfig.seed must be an integer in [0, 2147483647]"),
    # non-finite returns deep in the carving (the sensitivity batch's bound, `NOISE_BOUNDS`)
    (["rover_lidar.range_noise_std=1e30"], "LidarSpec.range_noise_std must be in [0, 100] "
     "metres, got 1e+30"),
    (["planner.max_path_m=-1"], "PlannerConfig.max_path_m must be >= 0 metres (inf: "
     "unlimited), got -1.0"),
])
def test_bad_values_refused_before_any_work(sets, needle, tmp_path, capsys, no_work):
    out = tmp_path / "run"
    code = cli.main(["run", *_sets(*sets), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and needle in err, err
    assert not out.exists()


@pytest.mark.parametrize("value", ["inf", "none", "Infinity"])
def test_max_path_inf_is_unlimited(value, capsys):
    """``planner.max_path_m=inf`` (the README's "unlimited", and the spelling of
    ``trade --budgets``) is the unlimited default; it was refused as not finite."""
    assert cli.main(["keys", "--preset", "small", "--set", f"planner.max_path_m={value}"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.split("  #")[0] == "planner.max_path_m = None" for line in lines)
    from skylight_jax.planning.config import PlannerConfig

    assert PlannerConfig(max_path_m=float("inf")) == PlannerConfig()
    assert PlannerConfig(max_path_m=700).max_path_m == 700.0


@pytest.mark.slow
def test_noisy_closed_loop_and_executed_plans_run(tmp_path, capsys):
    """A noisy rover lidar in the stages that scan besides the three cases: the closed
    loop's real scans, the executed drives' predicted coverage and the bound (each used to
    fail: ``scan_many.key is required``)."""
    out = tmp_path / "run"
    sets = _sets("rover_lidar.range_noise_std=0.05", "rover_lidar.dropout=0.1",
                 "planner.mode=closed", "terrain.execute=true", "figures=false",
                 "exports=false", "shadows.enabled=false")
    assert cli.main(["run", *sets, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    res = json.loads((out / "results.json").read_text())
    sc = res["scenarios"]
    assert res["plan"]["mode"] == "closed"
    assert sc["rover"]["executed"] and sc["combined"]["executed"]
    assert 0 < sc["combined"]["predicted_coverage"] <= 1
    assert sc["oracle"]["coverage"] > sc["lander"]["coverage"]


def test_sweep_table_shows_precision_only_for_noisy_points():
    """A sweep over range noise gets precision (tolerance 0) and F-score columns beside
    coverage (issue 20, item 9.3); a noise-free sweep's table keeps its columns."""
    def row(value, noisy):
        case = {"coverage": 0.75, "path_length_m": 300.0}
        combined = {**case, **({"precision": 0.8, "f_score": 0.774} if noisy else {})}
        return ({"rover_lidar.range_noise_std": value},
                {"scenarios": {"lander": case, "rover": case, "combined": combined},
                 "timings_s": {"total": 1.0}}, "ran")

    clean = sweep.sweep_table([row("0", False)])
    assert "precision" not in clean
    table = sweep.sweep_table([row("0", False), row("0.2", True)])
    head, _, first, second = table.splitlines()
    assert "| combined cov % | combined precision % | combined F % |" in head
    assert "| 75.0 | - | - |" in first and "| 75.0 | 80.0 | 77.4 |" in second


def test_keys_show_each_documented_keys_help(capsys):
    """Issue 20, item 9.2: ``seed`` alone changes nothing on a noise-free preset, and
    ``skylight-jax keys`` says so: every key documented in its config class's docstring is
    listed with that help text after its value."""
    from skylight_jax.core import config
    from skylight_jax.experiment import presets

    assert cli.main(["keys", "--preset", "small"]) == 0
    lines = capsys.readouterr().out.splitlines()
    cfg = presets.preset("small")
    keys = config.leaf_paths(cfg)
    assert len(lines) == len(keys)
    by_key = dict(zip(keys, lines, strict=True))
    for key, line in by_key.items():
        assert line.startswith(f"{key} = {config.get_path(cfg, key)!r}"), line
    assert "changes nothing" in by_key["seed"] and "noise-free" in by_key["seed"]
    assert by_key["planner.grid_spacing_m"].endswith(
        "  # candidate rover grid step, metres (section 4.5: 5 m squares).")
    # "a, b: text" documents two fields; a multi-line entry is joined
    assert "frames per second" in by_key["lander.frame_rate_hz"]
    assert "write figures/ and models/" in by_key["exports"]
