"""The command line: one-line errors with exit status 2, refusal to overwrite, resume."""

import json
import subprocess
import sys

import pytest
from conftest import TINY

from skylight_jax import cli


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


def test_config_file_errors(tmp_path, capsys):
    bad = tmp_path / "c.toml"
    bad.write_text("[planner]\nspacing = 3\n")
    assert cli.main(["run", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "unknown config key 'planner.spacing'" in capsys.readouterr().err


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


def test_sweep_resumes(tmp_path, capsys):
    out = tmp_path / "sweep"
    base = ["sweep", *_sets("figures=false", "exports=false"), "--quiet", "--out", str(out),
            "--param", "planner.min_gain"]
    assert cli.main([*base, "--values", "1"]) == 0
    assert (out / "points" / "planner.min_gain=1" / "results.json").is_file()
    capsys.readouterr()
    assert cli.main([*base, "--values", "1,50"]) == 0
    table = (out / "table.md").read_text()
    assert "| 1 |" in table and "resumed" in table and "| 50 |" in table and "ran" in table
    assert (out / "figures" / "sweep.png").is_file()
    # a bad value anywhere in the grid fails before anything runs
    assert cli.main([*base, "--values", "1,-3"]) == 2
    assert not (out / "points" / "planner.min_gain=-3").exists()


def test_keys_lists_every_key(capsys):
    assert cli.main(["keys", "--preset", "paper"]) == 0
    text = capsys.readouterr().out
    assert "planner.grid_spacing_m = 5.0" in text and "scene.pit_radius = 30.0" in text
