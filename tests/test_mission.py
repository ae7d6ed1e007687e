"""The terrain-aware rover end to end on the tiny scene: planned on the lander model's hazard
map, tours improved, both rovers executed on the true terrain (the `mission` preset's
settings at test scale)."""

import json

import jsonschema
import numpy as np
import pytest
from conftest import tiny_config

from skylight_jax.experiment import outputs, presets, runner

# Runs experiments, processes or notebooks: the whole suite only (make test).
pytestmark = pytest.mark.slow

TERRAIN = ["planner.distance=terrain", "planner.tour=opt", "terrain.execute=true"]


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    res = runner.run(tiny_config(*TERRAIN), progress=False)
    out = tmp_path_factory.mktemp("runs") / "mission"
    outputs.write_run(res, out)
    return res, out


def test_mission_preset_is_the_paper_on_terrain():
    m, p = presets.preset("mission"), presets.preset("paper")
    assert (m.planner.distance, m.planner.tour, m.terrain.execute) == ("terrain", "opt", True)
    assert (p.planner.distance, p.planner.tour, p.terrain.execute) == ("straight", "nn", False)
    assert m.scene == p.scene and m.voxel_size == p.voxel_size and m.lander == p.lander


def test_executed_fields(mission):
    res, out = mission
    summary = json.loads((out / "results.json").read_text())
    jsonschema.validate(summary, outputs.results_schema())  # the executed-rover branch
    planned = summary["paths"]["planned"]
    for key in ("rover", "combined"):  # the plan's route beside the driven one, from the
        # same start (the driven path starts at the centre of the start's map cell)
        assert len(planned[key]) >= 2
        gap = np.subtract(planned[key][0], summary["paths"][key][0])
        assert np.hypot(*gap) <= 1.0, gap
    sc = summary["scenarios"]
    for key in ("rover", "combined"):
        r = sc[key]
        assert r["executed"] is True
        assert r["hazard_cells_crossed"] == 0
        assert np.isfinite(r["path_length_m"]) and r["path_length_m"] > 0
        assert r["planned_path_length_m"] > 0 and 0 < r["predicted_coverage"] <= 1
        for name in ("reroutes", "views_skipped", "waypoints_snapped", "waypoints_skipped"):
            assert isinstance(r[name], int) and r[name] >= 0
    tour = sc["combined"]["tour"]
    assert tour["optimized_m"] <= tour["nn_m"] + 1e-6
    assert tour["reference_m"] is not None
    assert sc["rover"]["tour"] is None  # the naive rover's order is the paper's


def test_paths_are_the_executed_polylines(mission):
    res, out = mission
    summary = json.loads((out / "results.json").read_text())
    for key, scen in (("rover", "rover"), ("combined", "combined")):
        poly = np.asarray(summary["paths"][key])
        assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 2
        length = float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))
        assert length == pytest.approx(summary["scenarios"][scen]["path_length_m"], rel=1e-3)


def test_views_are_taken_where_the_rover_stopped(mission):
    res, _ = mission
    comb = res.artifacts["combined"]
    d = comb.execution["drive"]
    rover_xy = np.asarray(comb.poses.position)[comb.source == 1][:, :2]
    stops = d.stops[d.reached]
    gap = np.min(np.linalg.norm(rover_xy[:, None] - stops[None], axis=2), axis=1)
    assert gap.max() < 1e-3
    n_planned = int(np.shape(res.artifacts["plan"].views.pan)[0])
    assert len(rover_xy) + comb.execution["views_skipped"] == n_planned


def test_terrain_figures_and_table(mission):
    _, out = mission
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert {"terrain_informed.png", "terrain_naive.png", "tour.png"} <= figs
    table = (out / "table.md").read_text()
    assert "executed on the true terrain" in table and "hazard cells crossed" in table


def test_paper_preset_reports_the_hazards_its_straight_paths_cross(tiny_results):
    sc = tiny_results.scenarios
    for key in ("rover", "combined"):
        assert sc[key]["executed"] is False
        assert sc[key]["hazard_cells_crossed"] >= 0
        assert sc[key]["planned_path_length_m"] == sc[key]["path_length_m"]


def test_solar_rover_never_enters_true_shadow():
    """With a drive-time sun the true shadows are hazards: the executed paths avoid them
    (checked against the mesh's own shadow rays, not the map) and the plan map marks the
    lander model's predicted shadow."""
    from skylight_jax.terrain import driving, hazards, illumination

    cfg = tiny_config(*TERRAIN, "terrain.shadow_elevation_deg=6", "terrain.shadow_azimuth_deg=90",
                      "shadows.enabled=false")
    res = runner.run(cfg, progress=False)
    art = res.artifacts
    for key in ("rover", "combined"):
        ex = art[key].execution
        true_map, frame = ex["true_map"], ex["frame"]
        assert np.any(np.asarray(true_map.flags) & hazards.FLAG_SHADOW)
        assert ex["drive"].hazard_cells_crossed == 0
        # Independent check: shadow rays from the visited cells against the mesh.
        cells = driving.polyline_cells(ex["drive"].path, frame)[1:]
        h, _ = hazards.surface_from_scene(art["scene"], frame)
        pts = illumination.cell_points(h, frame, cfg.terrain.panel_height_m).reshape(
            frame.nx, frame.ny, 3)[cells[:, 0], cells[:, 1]]
        sun = illumination.sun_direction(90.0, 6.0)
        lit = illumination.truth_shadow_map(art["bvh"], pts, sun)
        assert np.all(lit == illumination.LIT)
    plan_map = art["combined"].execution["plan_map"]
    assert np.any(np.asarray(plan_map.flags) & hazards.FLAG_SHADOW)


def test_frames_map_to_stops_in_driving_order():
    from skylight_jax.experiment import scenarios

    stops = np.array([[0.0, 0], [5, 0], [10, 0], [5, 0], [0, 0]])  # the path comes back
    frames = np.array([[0.0, 0], [5, 0], [5, 0], [10, 0], [5, 0], [0, 0]])
    assert scenarios._stop_of_frames(frames, stops).tolist() == [0, 1, 1, 2, 3, 4]


def test_executed_coverage_curves_are_monotone_in_distance(mission):
    res, _ = mission
    for name in ("naive", "combined"):
        length = np.asarray(res.summary["curves"][name]["length_m"], float)
        assert np.all(np.diff(length) >= -1e-9), name


def test_budget_curve_ends_at_the_optimized_route():
    """With planner.tour=opt the budget curve measures the prefixes along the route's own
    (optimized) tour, not nearest neighbour: its last budget is the plan's route length."""
    res = runner.run(tiny_config("planner.tour=opt", "shadows.enabled=false"),
                         progress=False)
    s = json.loads(res.to_json())
    tour = s["scenarios"]["combined"]["tour"]
    assert tour["optimized_m"] < tour["nn_m"] - 1.0  # the two tours differ here
    budget = np.asarray(s["curves"]["budget"]["open"]["budget_m"])
    assert len(budget) == len(s["plan"]["waypoints"]) + 1
    assert budget[-1] == pytest.approx(s["plan"]["path_length_m"], rel=1e-9)
    assert budget[-1] == pytest.approx(s["plan"]["records"]["prefix_path_m"][-1], rel=1e-12)
    assert np.all(np.diff(budget) >= 0)


def test_terrain_budget_curve_ends_at_the_planned_tour(mission):
    """On terrain distances the curve ends at the route's optimized tour along the planning
    geodesics (what the budget is held to), not the nearest-neighbour one."""
    res, _ = mission
    tour = res.summary["scenarios"]["combined"]["tour"]
    budget = res.summary["curves"]["budget"]["open"]["budget_m"]
    assert budget[-1] == pytest.approx(tour["optimized_m"], rel=1e-5)
    assert tour["optimized_m"] <= tour["nn_m"] + 1e-6
