"""The trade study: the fuel model against a hand computation, the vmapped design batch
against the scenarios run one design at a time, budgets, the CLI's refusals, and 2 processes
of jax.distributed against 1."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from conftest import TINY, tiny_config

from skylight_jax import cli
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import outputs, scenarios
from skylight_jax.experiment.presets import TradeConfig
from skylight_jax.missions import trajectories
from skylight_jax.studies import sweep, trade

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE / "helpers"))
import procs  # noqa: E402

# Runs experiments, processes or notebooks: the whole suite only (make test).
pytestmark = pytest.mark.slow

# Two designs (the preset and one grid point) whose flyovers share one padded batch.
TRADE_ARGS = ["--speeds", "15", "--pass-altitudes", "40", "--aims", "raster",
              "--budgets", "50,inf", "--frame-bucket", "64"]
TRADE = TradeConfig(speeds_mps=(15,), pass_altitudes_m=(40,), aim_patterns=("raster",),
                    budgets_m=(50, math.inf), frame_bucket=64)


def test_delta_v_against_a_hand_computation():
    # Paper preset: 500 m at 3.5 m/s down -> T = 142.857 s; g T = 231.43 m/s; + 7.5 + 3.5.
    got = trajectories.lander_delta_v(trajectories.LanderConfig())
    t = 500.0 / 3.5
    dv = 1.62 * t + 7.5 + 3.5
    assert got["flight_time_s"] == pytest.approx(t)
    assert got["delta_v_mps"] == pytest.approx(242.428571, abs=1e-5)
    assert got["delta_v_mps"] == pytest.approx(dv)
    assert got["mass_ratio"] == pytest.approx(math.exp(dv / (320.0 * 9.80665)))
    assert got["propellant_fraction"] == pytest.approx(0.074344, abs=1e-6)
    # 30 m/s on the same approach path: w = 14 m/s, T = 35.714 s.
    fast = trajectories.lander_design(trajectories.LanderConfig(), along_track_speed_mps=30.0)
    got = trajectories.lander_delta_v(fast, isp_s=300.0)
    assert got["delta_v_mps"] == pytest.approx(1.62 * 500 / 14 + 30 + 14)
    assert got["mass_ratio"] == pytest.approx(math.exp(got["delta_v_mps"] / (300 * 9.80665)))
    with pytest.raises(ConfigError, match="isp_s"):
        trajectories.lander_delta_v(fast, isp_s=0.0)


def test_design_knobs_set_the_pass_altitude_and_refuse_unflyable_ones():
    base = trajectories.LanderConfig()
    assert trajectories.lander_pass_altitude(base) == pytest.approx(102.0)
    d = trajectories.lander_design(base, along_track_speed_mps=20.0, pass_altitude_m=150.0,
                               aim_pattern="nadir")
    assert trajectories.lander_pass_altitude(d) == pytest.approx(150.0)
    assert d.descent_speed_mps == pytest.approx(20.0 * 3.5 / 7.5)
    assert d.aim_pattern == "nadir" and base.aim_pattern == "raster"
    fixed = trajectories.lander_design(base, along_track_speed_mps=20.0, keep_glide_slope=False)
    assert fixed.descent_speed_mps == 3.5
    with pytest.raises(ConfigError, match=r"pass_altitude_m must be in \(42, 500\]"):
        trajectories.lander_design(base, pass_altitude_m=30.0)
    with pytest.raises(ConfigError, match="aim_pattern must be one of"):
        trajectories.LanderConfig(aim_pattern="backward")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("trade") / "t"
    res = trade.run_trade(tiny_config(), TRADE, out, progress=False)
    return out, res


def test_vmapped_designs_equal_the_designs_run_one_by_one(study, tiny_results):
    out, res = study
    art = tiny_results.artifacts
    cfg = tiny_config()
    named = trade.designs(cfg.lander, TRADE)
    flights, models, covered, occupied, _ = trade.run_designs_batched(
        art["scene"], art["bvh"], art["grid"], art["truth"], [c for _, c in named],
        cfg.lander_lidar, backend=cfg.backend, bucket=TRADE.frame_bucket)
    records = {r["name"]: r for r in res["rows"]}
    assert len({int(np.shape(f.poses.pan)[0]) for f in flights}) == 2  # padded into one batch
    for j, (name, lander) in enumerate(named):
        if name == "preset":  # case 1 of the run
            one = art["lander"]
        else:
            one = scenarios.run_lander_only(art["scene"], art["bvh"], art["grid"],
                                            art["truth"],
                                            dataclasses.replace(cfg.scenario, lander=lander))
        np.testing.assert_array_equal(models[j], one.model)  # exact voxel states
        assert covered[j] == int(((one.model == 2) & art["truth"]).sum())
        assert occupied[j] == records[name]["lander"]["occupied_voxels"] == int(
            (one.model == 2).sum())
        assert records[name]["frames"] == int(np.shape(flights[j].poses.pan)[0])
    # The preset design's whole plan is case 3 of the run (the run's ratios are float32:
    # compare voxel counts).
    n = int(np.asarray(art["truth"]).sum())
    preset = next(r for r in res["rows"] if r["name"] == "preset" and math.isinf(r["budget_m"]))
    for got, case in ((preset["coverage"], "combined"), (preset["lander"]["coverage"], "lander")):
        assert round(got * n) == round(tiny_results.scenarios[case]["coverage"] * n)


def test_budgets_are_never_exceeded(study):
    out, res = study
    assert len(res["rows"]) == 2 * 2
    for r in res["rows"]:
        assert r["path_m"] <= r["budget_m"]
        assert r["coverage"] >= r["lander"]["coverage"]
    by = {}
    for r in res["rows"]:
        by.setdefault(r["name"], []).append(r["coverage"])
    assert all(a <= b for a, b in by.values())  # more budget never loses coverage
    assert (out / "table.md").read_text().startswith("| design |")
    assert (out / "figures" / "pareto.png").stat().st_size > 10_000
    assert len((out / "table.csv").read_text().splitlines()) == 1 + 4


def test_pareto_mask_against_brute_force():
    rng = np.random.default_rng(0)
    dv, pm, cv = rng.integers(0, 4, (3, 40)).astype(float)
    got = trade.pareto_mask(dv, pm, cv)
    for i in range(40):
        dominated = any(dv[j] <= dv[i] and pm[j] <= pm[i] and cv[j] >= cv[i]
                        and (dv[j], pm[j], cv[j]) != (dv[i], pm[i], cv[i]) for j in range(40))
        assert got[i] == (not dominated)


def _trade_cli(out, *extra):
    args = ["trade", "--preset", "small"]
    for s in TINY:
        args += ["--set", s]
    return cli.main([*args, *TRADE_ARGS, "--out", str(out), "--quiet", *extra])


@pytest.mark.parametrize("extra,needle", [
    (["--speeds", "fast"], "trade.speeds_mps[0] must be a number, got 'fast'"),
    (["--speeds", "-5"], "TradeConfig.speeds_mps must be in (0, 100]"),
    (["--aims", "raster,backward"], "aim_patterns entries must be one of"),
    (["--budgets", "-1"], "budgets_m[0] must be >= 0 metres (inf: unlimited)"),
    (["--budgets", "5,5"], "budgets_m must list distinct budgets >= 0"),
    (["--pass-altitudes", "5"], "trade design v15_h5_raster"),
    (["--frame-bucket", "0"], "frame_bucket must be an integer in [1, 1024]"),
    (["--isp", "x"], "trade.isp_s must be a number, got 'x'"),
    (["--set", "trade.isp_s=-5"], "TradeConfig.isp_s must be > 0 seconds"),
    (["--set", "trade.aims=raster"], "unknown config key 'trade.aims'"),
])
def test_bad_trade_inputs_exit_2_one_line(extra, needle, tmp_path, capsys):
    out = tmp_path / "t"
    assert _trade_cli(out, *extra) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_trade_resumes_and_refuses_other_settings(study, tmp_path, capsys):
    out, res = study
    assert _trade_cli(out) == 0  # every design reused: no JAX work
    assert json.loads((out / "summary.json").read_text())["resumed"] == 2
    assert capsys.readouterr().out.startswith(res["table"])
    assert _trade_cli(out, "--isp", "300") == 2
    assert "was run with other settings" in capsys.readouterr().err


def test_two_processes_give_the_same_tables_as_one(study, tmp_path, monkeypatch):
    """The trade study and an outer sweep split over 2 jax.distributed processes."""
    import fake_sweep

    out1, res = study
    fake_sweep.patch(monkeypatch.setattr)
    sweep.outer_sweep(fake_sweep.GRID, tmp_path / "sweep1", preset="small", sets=TINY,
                    progress=False)
    assert fake_sweep.RAN == [0, 1, 2]
    procs.run_workers(HERE / "helpers" / "dist_outer.py", lambda pid: [tmp_path])
    assert (tmp_path / "trade" / "table.md").read_text() == (out1 / "table.md").read_text()
    ran = [json.loads((tmp_path / f"ran{pid}.json").read_text()) for pid in range(2)]
    assert ran[0]["designs"] == ["preset"] and ran[1]["designs"] == ["v15_h40_raster"]
    # The sweep: each process ran its points, process 0 wrote the table of all of them.
    one = tmp_path / "sweep1" / "table.md"
    assert (tmp_path / "sweep" / "table.md").read_text() == one.read_text()
    assert ran[0]["points"] == [0, 2] and ran[1]["points"] == [1]


# Every noise key of both lidars, as typed (the bound stage used to fail without a key, and
# the design batch refused a noisy lander lidar).
NOISY = ["lander_lidar.range_noise_std=0.05", "lander_lidar.dropout=0.1",
         "rover_lidar.range_noise_std=0.05", "rover_lidar.dropout=0.1", "seed=3"]


def test_noisy_run_and_trade_take_their_keys_from_the_seed(tmp_path, capsys, tiny_results):
    """A run with lidar noise runs every stage (the bound included), and a trade study of the
    same settings scans its preset design as that run's cases 1 and 3: the same lander model
    voxel for voxel and the same combined coverage, so both derive every stage's key from
    the seed in one way (`scenarios.stage_keys`)."""
    sets = []
    for s in TINY + NOISY + ["figures=false"]:
        sets += ["--set", s]
    run = tmp_path / "run"
    assert cli.main(["run", "--preset", "small", *sets, "--out", str(run), "--quiet"]) == 0
    summary = json.loads((run / "results.json").read_text())
    jsonschema.validate(summary, outputs.results_schema())  # the noisy branch (precision)
    assert "precision" in summary["scenarios"]["combined"]
    assert summary["scenarios"]["oracle"]["coverage"] >= summary["scenarios"]["combined"][
        "coverage"]
    assert summary["shadows"] is not None
    out = tmp_path / "t"
    assert cli.main(["trade", "--preset", "small", *sets, *TRADE_ARGS, "--out", str(out),
                     "--quiet"]) == 0
    capsys.readouterr()
    from skylight_jax.voxels import export

    lander, _, _ = export.load_model_npz(run / "models" / "lander.npz")
    truth, _, _ = export.load_model_npz(run / "models" / "truth.npz")
    truth = truth > 0
    rec = json.loads((out / "designs" / "preset.json").read_text())
    assert rec["lander"]["occupied_voxels"] == int((lander == 2).sum())
    assert rec["lander"]["covered_voxels"] == int(((lander == 2) & truth).sum())
    n = int(truth.sum())
    assert n == summary["scene"]["truth_voxels"]
    whole = rec["curve"]["coverage"][-1]
    assert round(whole * n) == round(summary["scenarios"]["combined"]["coverage"] * n)
    # the noise is on: the noise-free tiny run's lander model differs
    assert not np.array_equal(lander, tiny_results.artifacts["lander"].model)


class _Reached(Exception):
    """Raised in place of the study's compute stage: the command got past its checks."""


def test_trade_defaults_are_flown_on_every_preset(tmp_path, monkeypatch):
    """Issue 20, item 9.2: ``skylight-jax trade --preset small`` as typed was refused (the
    default 200 m pass altitude is above small's 150 m start altitude). The default altitudes
    are the ones the preset's lander can fly; one typed by the user that it cannot fly is
    still refused with one line."""
    from skylight_jax.experiment import presets

    def reached(cfg, tc, todo, named, progress, write):
        raise _Reached([named[i][0] for i in todo])

    monkeypatch.setattr(trade, "_compute", reached)
    with pytest.raises(_Reached) as got:
        cli.main(["trade", "--preset", "small", "--quiet", "--out", str(tmp_path / "t")])
    names = got.value.args[0]
    hs = {n.split("_")[1] for n in names if n != "preset"}
    assert hs == {"h60", "h102", "h150"}  # 200 m > small's lander.start_altitude_m
    assert len(names) == 1 + 6 * 3 * 3
    for name in presets.PRESETS:  # the defaults fly on every preset, either descent rule
        lander = presets.preset(name).lander
        for keep in (True, False):
            named = trade.designs(lander, TradeConfig(keep_glide_slope=keep))
            assert len(named) > 1, name
    assert trade.designs(trajectories.LanderConfig(), TradeConfig())[-1][0] == \
        "v30_h200_raster_nadir"  # the quick / paper grid is the documented one
    with pytest.raises(ConfigError, match="pass_altitude_m must be in"):
        trade.designs(presets.preset("small").lander, TradeConfig(
            pass_altitudes_m=(200.0,)))
