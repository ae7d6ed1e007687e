"""Closed-loop and budgeted planning and the achievable bound (issue 14), on the small scene
at coarse settings."""

import dataclasses

import jax
import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import scenarios
from skylight_jax.experiment.evaluation import budget_curve
from skylight_jax.planning import views
from skylight_jax.planning.candidates import candidate_poses
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.planning.scoring import score_views, scoring_model, scoring_spec
from skylight_jax.voxels import traversal


@pytest.fixture(scope="module")
def world(tiny_results):
    """The tiny experiment's scene, BVH, grid, truth and lander (built once per session)."""
    art = tiny_results.artifacts
    base = tiny_results.config.scenario
    return art["scene"], art["bvh"], art["grid"], art["truth"], art["lander"], base


def _cfg(world, terrain=None, **planner):
    base = world[-1]
    out = dataclasses.replace(base, planner=dataclasses.replace(base.planner, **planner))
    return out if terrain is None else dataclasses.replace(out, terrain=terrain)


def _informed(world, cfg):
    scene, bvh, grid, truth, lander, _ = world
    return scenarios.run_informed(scene, bvh, grid, truth, cfg, lander=lander)


@pytest.fixture(scope="module")
def open_plan(tiny_results):
    return tiny_results.artifacts["combined"]


@pytest.fixture(scope="module")
def closed_run(world):
    return _informed(world, _cfg(world, mode="closed"))


def _occupied_truth(model, truth):
    return int(np.sum((np.asarray(model) == traversal.OCCUPIED) & truth))


def _plan(world, cfg, observe=None):
    scene, bvh, grid, _, lander, _ = world
    if observe is None and cfg.planner.mode == "closed":
        observe = scenarios._observer(scene, bvh, cfg)
    return views.plan_rover_views(lander.model, grid, scene,
                                     lander.mission["lander"].landing_site[:2], cfg.planner,
                                     spec=cfg.rover_lidar, rover=cfg.rover, observe=observe)


def test_closed_loop_with_a_perfect_prediction_is_the_open_loop(world):
    """Scans that see exactly the voxels the planner predicted (a return in each, nothing
    carved) leave re-scoring nothing to change: the closed loop must make the open loop's
    choices, in order, with the same views."""
    _, _, grid, _, lander, _ = world
    cfg = _cfg(world, mode="closed")
    spec = scoring_spec(cfg.rover_lidar, cfg.planner)
    copy = np.array(lander.model)
    far = np.asarray(grid.origin, np.float32) - 100.0  # outside the grid: carves nothing

    def perfect(poses):
        k = len(poses.pan)  # padded to one shape, so score_views compiles once
        pad = type(poses)(*(np.asarray(x)[np.minimum(np.arange(16), k - 1)] for x in poses))
        ids = np.asarray(score_views(copy, pad, grid=grid, spec=spec))[:k]
        ids = ids.reshape(-1)
        pts = np.tile(far, (len(ids), 1))
        ok = ids >= 0
        ijk = np.stack(np.unravel_index(ids[ok], grid.shape), 1)
        pts[ok] = np.asarray(grid.origin) + (ijk + 0.5) * grid.voxel_size
        copy.reshape(-1)[ids[ok]] = traversal.OCCUPIED
        return pts.copy(), pts, ok

    plan = _plan(world, cfg, perfect)
    assert plan.mode == "closed" and plan.closed["steps"] == len(plan.waypoints) > 2
    for key in ("position", "gain", "view_gain", "distance_m"):
        np.testing.assert_array_equal(plan.records[key], plan.open_records[key])
    # The perfect scans put a return in every voxel the plan predicted, nothing else.
    assert int(np.sum(copy != np.asarray(lander.model))) == plan.predicted_seen


def test_closed_loop_rescoring_variants_choose_the_same(world, open_plan, closed_run):
    a = closed_run.plan
    b = _plan(world, _cfg(world, mode="closed", rescore="all"))
    assert a.closed["rescore"] == "changed" and b.closed["rescore"] == "all"
    np.testing.assert_array_equal(a.records["position"], b.records["position"])
    np.testing.assert_array_equal(a.records["view_gain"], b.records["view_gain"])
    assert a.closed["rescored_views"] < b.closed["rescored_views"]
    # The closed loop plans from the same lander model: its open-loop record is the open plan.
    np.testing.assert_array_equal(a.open_records["position"],
                                  open_plan.plan.records["position"])


def test_the_bound_is_exact_and_bounds_every_plan(tiny_results, world, open_plan, closed_run):
    scene, bvh, grid, truth, lander, cfg = world
    bound = tiny_results.artifacts["oracle"]
    # Against carving every candidate view with the lander's scans (exact counts).
    p, v = len(open_plan.plan.candidates), cfg.planner.n_views
    poses = candidate_poses(open_plan.plan.candidates, cfg.planner)
    flat = type(poses)(*(np.asarray(x).reshape((p * v,) + np.shape(x)[2:]) for x in poses))
    every = scenarios.scan_frames(bvh, flat, cfg.rover_lidar)
    model = np.asarray(traversal.merge(grid, lander.scans, every))
    assert bound["truth_voxels_seen"] == _occupied_truth(model, truth)
    assert bound["coverage"] == pytest.approx(traversal.coverage(model, truth), abs=1e-7)
    assert bound["n_views"] == p * v
    for res in (lander, open_plan, closed_run):
        assert _occupied_truth(res.model, truth) <= bound["truth_voxels_seen"]
    # The budget curve's last point is the plan's own coverage (exact counts), for both.
    n_truth = int(truth.sum())
    for res in (open_plan, closed_run):
        _, cov = budget_curve(res.plan.records, bound, n_truth, v)
        assert round(cov[-1] * n_truth) == _occupied_truth(res.model, truth)
    b, cov = budget_curve(closed_run.plan.open_records, bound, n_truth, v)
    assert np.all(np.diff(b) >= 0) and np.all(np.diff(cov) >= 0)
    assert round(cov[-1] * n_truth) == _occupied_truth(open_plan.model, truth)


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_a_budget_is_never_exceeded(world, open_plan, mode):
    full = open_plan.plan
    budget = 0.45 * full.path_length_m
    plan = _plan(world, _cfg(world, mode=mode, max_path_m=budget))
    assert 0 < plan.path_length_m <= budget
    assert plan.budget["stopped"] and plan.budget["waypoints"] == len(plan.waypoints) > 0
    assert np.all(plan.records["prefix_path_m"] <= budget)
    if mode == "open":
        # The sequence is the unbudgeted one up to the first pick that would exceed it.
        k = plan.budget["waypoints"]
        np.testing.assert_array_equal(plan.records["position"], full.records["position"][:k])
        assert full.records["prefix_path_m"][k] > budget
        none = _plan(world, _cfg(world, max_path_m=0.0))
        assert none.path_length_m == 0.0 and len(none.waypoints) == 0


def test_closed_loop_on_terrain_executed_within_a_budget(world, open_plan):
    from skylight_jax.terrain import hazards

    budget = 0.5 * open_plan.plan.path_length_m
    cfg = _cfg(world, hazards.TerrainConfig(execute=True), mode="closed", distance="terrain",
               max_path_m=budget)
    res = _informed(world, cfg)
    assert res.plan.mode == "closed" and len(res.plan.waypoints) > 0
    assert res.plan.path_length_m <= budget
    assert res.execution["drive"].path_length_m <= budget and res.path_length_m <= budget


@pytest.mark.parametrize("field,value", [("mode", "closedloop"), ("rescore", "some"),
                                         ("max_path_m", -1.0), ("oracle", "yes")])
def test_bad_planner_values_are_one_line_config_errors(field, value):
    with pytest.raises(ConfigError) as e:
        PlannerConfig(**{field: value})
    msg = str(e.value)
    assert "\n" not in msg and f"PlannerConfig.{field}" in msg


def test_scoring_model_marks_surface_neighbours_unknown():
    e, o, u = traversal.EMPTY, traversal.OCCUPIED, traversal.UNSEEN
    model = np.full((4, 3, 2), e, np.uint8)
    model[1, 1, 0] = o
    model[3, 0, 1] = u
    cfg = PlannerConfig(surface_unknown=True)
    out = scoring_model(model, cfg)
    want = model.copy()
    for ijk in ((0, 1, 0), (2, 1, 0), (1, 0, 0), (1, 2, 0)):  # x / y neighbours, same layer
        want[ijk] = u
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(scoring_model(model, PlannerConfig()),
                                  model)


def test_a_noisy_bound_is_batching_invariant(world, open_plan):
    """With a noisy rover lidar the bound gives each candidate view its own key (a split of
    the stage's key by flat view index), so the number of views per cast call does not change
    a single return; the noise is really applied (dropout loses returns)."""
    scene, bvh, grid, truth, lander, base = world
    noisy = dataclasses.replace(base, rover_lidar=dataclasses.replace(
        base.rover_lidar, range_noise_std=0.05, dropout=0.3))
    key = scenarios.stage_keys(jax.random.PRNGKey(7)).oracle
    plan = open_plan.plan
    a = scenarios.oracle_bound(scene, bvh, grid, truth, noisy, lander, plan, key=key)
    b = scenarios.oracle_bound(scene, bvh, grid, truth, noisy, lander, plan, key=key,
                               views_per_call=7)
    for x, y in zip(a["view_truth_ids"], b["view_truth_ids"], strict=True):
        np.testing.assert_array_equal(x, y)
    clean = scenarios.oracle_bound(scene, bvh, grid, truth, base, lander, plan)
    # Summed over views (the union can grow: range noise smears returns into neighbouring
    # truth voxels, and with the small preset's ring candidates the union is near saturation).
    assert len(a["view_truth_ids"][0]) < len(clean["view_truth_ids"][0])
    with pytest.raises(ValueError, match="key is required"):
        scenarios.oracle_bound(scene, bvh, grid, truth, noisy, lander, plan)
