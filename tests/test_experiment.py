"""The runner end to end on a tiny scene: results schema, run directory, figures, curves."""

import json

import numpy as np
import pytest
from conftest import tiny_config

from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import evaluation, outputs, presets, runner
from skylight_jax.experiment.presets import ExperimentConfig
from skylight_jax.raycast import caster


@pytest.fixture(scope="session")
def tiny_run_dir(tiny_results, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    outputs.write_run(tiny_results, out)
    return out


def test_results_schema(tiny_run_dir):
    res = json.loads((tiny_run_dir / "results.json").read_text())
    sc = res["scenarios"]
    for name in ("lander", "rover", "combined"):
        assert 0.0 <= sc[name]["coverage"] <= 1.0
    for name in ("rover", "combined"):
        assert sc[name]["path_length_m"] > 0
    assert {"scene", "truth", "bvh", "lander", "rover", "combined", "total"} <= set(
        res["timings_s"])
    assert res["versions"]["jax"]
    cfg = json.loads((tiny_run_dir / "config.json").read_text())
    assert cfg["name"] == "small"
    # Where every scan goes through Embree the JAX BVH is never built (issue 23).
    if caster.resolve_backend(cfg["backend"]) == "embree":
        assert res["timings_s"]["bvh.build_s"] == 0.0
    # the lander's fuel: the run's own lander, g T + v + w (section 3.2's constant-velocity model)
    lander = presets.config_from_dict(cfg).lander
    t = lander.start_altitude_m / lander.descent_speed_mps
    assert sc["lander"]["delta_v_mps"] == pytest.approx(
        1.62 * t + lander.along_track_speed_mps + lander.descent_speed_mps, rel=1e-9)
    assert "Lander delta-v" in (tiny_run_dir / "table.md").read_text()


def test_run_dir_has_table_figures_models(tiny_run_dir):
    table = (tiny_run_dir / "table.md").read_text()
    assert "46%" in table and "2152" in table  # the paper's numbers beside ours
    figs = {p.name for p in (tiny_run_dir / "figures").glob("*.png")}
    assert {"fig3_scene_top.png", "fig5_rover_view.png", "fig6_naive_path.png",
            "fig7_planned_path.png", "fig8_point_clouds.png", "coverage_vs_path.png",
            "lander_view.png", "shadows.png", "false_lit.png"} <= figs
    for f in (tiny_run_dir / "figures").glob("*.png"):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000
    for name in ("lander", "rover", "combined", "truth"):
        assert (tiny_run_dir / "models" / f"{name}.npz").is_file()
    assert not list(tiny_run_dir.parent.glob(".tiny.*")), "staging directory left behind"


def test_results_round_trip(tiny_results, tiny_run_dir):
    loaded = runner.Results.load(tiny_run_dir)
    assert loaded.config == tiny_results.config
    assert loaded.scenarios["combined"]["coverage"] == pytest.approx(
        tiny_results.scenarios["combined"]["coverage"])
    np.testing.assert_array_equal(loaded.artifacts["model_combined"],
                                  np.asarray(tiny_results.artifacts["combined"].model))
    again = runner.Results.from_json(tiny_results.to_json())
    assert again.summary["scenarios"] == json.loads(tiny_results.to_json())["scenarios"]


def test_coverage_curves_end_at_the_scenario_coverage(tiny_results):
    s = tiny_results.summary
    for curve, scen in (("naive", "rover"), ("combined", "combined")):
        c = s["curves"][curve]
        cov = np.asarray(c["coverage"])
        assert np.all(np.diff(cov) >= 0) and np.all(np.diff(c["length_m"]) >= -1e-9)
        # (the scenarios' coverage is a float32 ratio, the curve's a float64 one)
        assert cov[-1] == pytest.approx(s["scenarios"][scen]["coverage"], abs=1e-6)
    # case 3 starts from the lander model's coverage before the rover drives
    assert s["curves"]["combined"]["coverage"][0] == pytest.approx(
        s["scenarios"]["lander"]["coverage"], abs=1e-6)


def test_coverage_curve_against_prefix_occupancy(tiny_results):
    """The first-frame bookkeeping equals binning each prefix's points from scratch."""
    from skylight_jax.voxels import traversal

    art = tiny_results.artifacts
    grid, truth, rover = art["grid"], art["truth"], art["rover"]
    o, p, v = rover.scans
    n = tiny_results.config.rover_lidar.n_rays
    m = len(v) // n
    lengths = np.arange(1, m + 1, dtype=float)
    _, cov = evaluation.coverage_curve(grid, truth, p, v, np.arange(len(v)) // n, lengths)
    for k in (1, m // 2, m):
        occ = np.asarray(traversal.occupancy(grid, p[:k * n], v[:k * n]))
        assert cov[k] == pytest.approx(traversal.coverage(occ, truth), abs=1e-6)


@pytest.mark.slow
def test_same_config_same_results(tiny_results):
    again = runner.run(tiny_config(), progress=False)
    for name in ("lander", "rover", "combined"):
        assert again.scenarios[name]["coverage"] == tiny_results.scenarios[name]["coverage"]


def test_presets_and_errors():
    assert presets.preset("paper") == ExperimentConfig()
    assert presets.preset("quick").voxel_size == 1.0
    allowed = "allowed: estimated, mission, paper, polar, quick, small"
    with pytest.raises(ConfigError, match=f"unknown preset 'fast'; {allowed}"):
        presets.preset("fast")
    with pytest.raises(ValueError, match="voxel_size must be in"):
        presets.apply_set(presets.preset("paper"), "voxel_size=0")
    # The keep-out width is the rover's alone (planner.keepout_width_m is not a key).
    with pytest.raises(ConfigError, match="unknown config key 'planner.keepout_width_m'"):
        presets.apply_set(presets.preset("paper"), "planner.keepout_width_m=3")
    assert presets.apply_set(presets.preset("paper"),
                                "rover.keepout_width_m=3").rover.keepout_width_m == 3.0


def test_shadow_record(tiny_results):
    sh = tiny_results.summary["shadows"]
    n_el = len(sh["elevations_deg"])
    assert sh["cells"] > 0 and len(sh["truth_lit_share"]) == n_el
    assert set(sh["models"]) == {"lander", "rover", "combined"}
    for name, pol in sh["models"].items():
        assert set(pol) == {"unknown", "empty", "occupied"}
        u, e, o = (np.array(pol[k]["lit_share"], float) for k in ("unknown", "empty",
                                                                  "occupied"))
        # One traversal gives all three policies: "unknown" is lit exactly where "occupied"
        # is; "empty" calls every unknown cell lit as well.
        np.testing.assert_allclose(u, o)
        np.testing.assert_allclose(e, u + np.array(pol["unknown"]["unknown_share"], float))
        fl_u = np.array(pol["unknown"]["false_lit_rate"], float)
        fl_e = np.array(pol["empty"]["false_lit_rate"], float)
        assert np.all(fl_e >= fl_u - 1e-12), name
        assert np.all(np.array(pol["occupied"]["unknown_share"], float) == 0)
    table = tiny_results.table_markdown()
    assert f"Shadows at {sh['figure_sun']['elevation_deg']:g} deg sun" in table


def test_far_field_and_clock_records(tiny_results):
    """Issue 22: both truths and the far field in ``shadows``; the clock of both rovers: the
    duration is drive length / speed + stops + views, one record per rover frame."""
    sh = tiny_results.summary["shadows"]
    occ = sh["truth_lit_share_by_occluders"]
    assert sh["truth"] == "scene" and sh["truth_lit_share"] == occ["scene"]
    assert all(a <= b + 1e-12 for a, b in zip(occ["scene"], occ["box"], strict=True))
    far = sh["far_field"]
    assert set(far["models"]) == set(sh["models"]) and far["posting_m"] == 2.0
    for name, pol in far["models"].items():  # the far field only adds shadow
        for a, b in zip(pol["empty"]["lit_share"], sh["models"][name]["empty"]["lit_share"],
                        strict=True):
            assert a <= b + 1e-12
    ck = tiny_results.summary["clock"]
    cfg = tiny_results.config.clock
    for name in ("rover", "combined"):
        c, res = ck["scenarios"][name], tiny_results.artifacts[name]
        assert c["views"] == int(np.sum(np.asarray(res.source) == 1))
        assert c["duration_s"] == pytest.approx(c["drive_m"] / cfg.drive_speed_m_s
                                                + c["stops"] * cfg.stop_s
                                                + c["views"] * cfg.per_view_s)
        # the clock drives the route's polyline; path_length_m measures its arcs exactly
        assert c["drive_m"] == pytest.approx(res.path_length_m, rel=1e-4)
        pv = c["per_view"]
        assert len(pv["t_h"]) == len(pv["lit_share"]) == c["views"]
        assert all(b >= a for a, b in zip(pv["t_h"], pv["t_h"][1:], strict=False))
        assert c["dark_views"] == sum(e <= 0 for e in pv["sun_elevation_deg"])
        assert all(x is None or 0 <= x <= 1 for x in pv["lit_share"])
    assert "Mission clock" in tiny_results.table_markdown()
    assert "truth, grid box + far field" in tiny_results.table_markdown()


def test_shadow_config_errors():
    from skylight_jax.terrain import illumination

    for kw, word in ((dict(elevations_deg=(0.0,)), "elevations_deg"),
                     (dict(elevations_deg=(float("nan"),)), "elevations_deg"),
                     (dict(elevations_deg=()), "elevations_deg"),
                     (dict(offset_m=0.0), "offset_m"),
                     (dict(figure_elevation_deg=4.0), "figure_elevation_deg")):
        with pytest.raises(ConfigError, match=word):
            illumination.ShadowConfig(**kw)
    with pytest.raises(ConfigError, match="shadows.elevations_deg|elevations_deg"):
        presets.apply_set(tiny_config(), "shadows.elevations_deg=[-1]")


def test_oracle_mode_and_budget_fields(tiny_results, tiny_run_dir):
    """Issue 14: the achievable bound, each scenario's share of it, the plan mode and the
    coverage-vs-budget curves in results.json, table.md and figures/budget.png."""
    res = json.loads((tiny_run_dir / "results.json").read_text())
    sc, plan = res["scenarios"], res["plan"]
    bound = sc["oracle"]
    assert {"coverage", "coverage_by_region", "n_views", "n_positions", "rays_per_view",
            "truth_voxels_seen", "time_s"} <= set(bound)
    assert bound["n_views"] == plan["candidate_views"]
    assert bound["coverage"] >= sc["combined"]["coverage"] >= sc["lander"]["coverage"]
    for key in ("lander", "rover", "combined"):
        assert sc[key]["of_oracle"] == pytest.approx(sc[key]["coverage"] / bound["coverage"])
    assert plan["mode"] == "open" and plan["budget"] is None and plan["closed"] is None
    assert "oracle" in res["timings_s"]
    curve = res["curves"]["budget"]
    assert set(curve) == {"naive", "open"}
    assert curve["open"]["coverage"][0] == pytest.approx(sc["lander"]["coverage"])
    assert curve["open"]["coverage"][-1] == pytest.approx(sc["combined"]["coverage"])
    assert "of the bound" in (tiny_run_dir / "table.md").read_text()
    assert (tiny_run_dir / "figures" / "budget.png").stat().st_size > 5000


def test_noise_adds_precision_and_f_score_beside_coverage(tiny_results):
    """Issue 20, item 9.3: with LIDAR noise on, every scenario's record gets the precision at
    tolerance 0 (OCCUPIED voxels that are truth voxels) and the F-score, and the table shows
    them beside coverage; a noise-free run's record and table are as before."""
    import dataclasses

    from skylight_jax.experiment import evaluation
    from skylight_jax.voxels import traversal as voxels

    art, cfg = tiny_results.artifacts, tiny_results.config
    assert not cfg.noisy
    for name in ("lander", "rover", "combined"):
        assert not {"precision", "f_score"} & set(tiny_results.scenarios[name])
    assert "precision" not in tiny_results.table_markdown()

    truth = art["truth"]
    # the lander's model one voxel off in x: what a 1-voxel tolerance does not see
    shifted = np.roll(np.asarray(art["lander"].model), 1, axis=0)
    lander = art["lander"]._replace(model=shifted, coverage=voxels.coverage(shifted, truth))
    noisy = dataclasses.replace(cfg, rover_lidar=dataclasses.replace(cfg.rover_lidar,
                                                                     range_noise_std=0.2))
    assert noisy.noisy
    ev = evaluation.evaluate(art["scene"], art["grid"], truth, noisy, lander, art["rover"],
                             art["combined"], oracle=art["oracle"])
    sc = ev["scenarios"]
    for name, res in (("lander", lander), ("rover", art["rover"]),
                      ("combined", art["combined"])):
        occ = np.asarray(res.model) == voxels.OCCUPIED
        assert sc[name]["precision"] == pytest.approx((occ & truth).sum() / occ.sum())
        c, p = sc[name]["coverage"], sc[name]["precision"]
        assert sc[name]["f_score"] == pytest.approx(2 * c * p / (c + p))
    assert sc["lander"]["precision"] < sc["combined"]["precision"] - 0.05
    assert sc["combined"]["coverage"] == tiny_results.scenarios["combined"]["coverage"]
    table = evaluation.results_table({**tiny_results.summary, "scenarios": sc})
    assert "| scenario | coverage | precision (tolerance 0) | F-score |" in table
    assert (f"| 1. lander only | {100 * sc['lander']['coverage']:.1f}% | "
            f"{100 * sc['lander']['precision']:.1f}% | {100 * sc['lander']['f_score']:.1f}% |"
            ) in table



@pytest.mark.slow
def test_small_keeps_the_papers_ordering():
    """The small preset's ring candidates (``planner.ring_spacing_m = 3``, issue 23) keep the
    paper's ordering: lander < rover alone < lander + informed rover (measured 78.4 / 86.5 /
    87.5 %; 82.8 % combined without the ring). The full preset, not the tiny variant: with
    the tiny variant's 16 x 16 rover lidar and 12 m grid the ordering does not hold (85.1 %
    rover alone, 82.6 % combined). The bound and shadows are off: they change no coverage."""
    cfg = presets.preset("small")
    assert cfg.planner.ring_spacing_m == 3.0
    for s in ("planner.oracle=false", "shadows.enabled=false"):
        cfg = presets.apply_set(cfg, s)
    sc = runner.run(cfg, progress=False).scenarios
    assert sc["lander"]["coverage"] < sc["rover"]["coverage"] < sc["combined"]["coverage"]
