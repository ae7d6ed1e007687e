"""The three scenarios end to end on the small scene."""

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import scenarios
from skylight_jax.missions import trajectories
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene import generate as scene_mod
from skylight_jax.voxels import traversal
from skylight_jax.voxels import truth as truth_mod


@pytest.fixture(scope="module")
def world():
    scene = scene_mod.make_scene(scene_mod.SceneConfig.small())
    grid, truth = truth_mod.ground_truth(scene, voxel_size=0.5)
    bvh = build_bvh(np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces))
    return scene, bvh, grid, truth


@pytest.fixture(scope="module")
def results(world):
    return scenarios.run_all(*world, scenarios.ScenarioConfig.small())


def _coverage_ref(model, truth, region=None):
    t = truth if region is None else truth & region
    return np.sum(t & (model == traversal.OCCUPIED)) / np.sum(t)


def test_coverage_numbers_match_an_independent_count(world, results):
    scene, _, grid, truth = world
    masks = traversal.region_masks(grid, scene.pit_radius, scene.pit_depth, 3.0)
    for r in results.values():
        assert r.coverage == pytest.approx(_coverage_ref(r.model, truth), abs=1e-6)
        for name, mask in masks.items():
            assert r.coverage_by_region[name] == pytest.approx(
                _coverage_ref(r.model, truth, mask), abs=1e-6, nan_ok=True)


def test_expected_shape_of_the_results(results):
    lander, rover, informed = results["lander"], results["rover"], results["combined"]
    assert lander.coverage < rover.coverage
    assert lander.coverage < informed.coverage
    # Merging only adds OCCUPIED voxels, so case 3 contains case 1 everywhere.
    assert np.all(informed.model[lander.model == traversal.OCCUPIED] == traversal.OCCUPIED)
    # Rovers cannot see the middle of the pit floor; the lander can.
    assert rover.coverage_by_region["pit_floor"] < lander.coverage_by_region["pit_floor"]
    # The informed path is clearly shorter than the naive one.
    assert 0 < informed.path_length_m < 0.8 * rover.path_length_m
    assert lander.path_length_m == 0.0


def test_informed_plan_respects_the_keepout(world, results):
    scene, *_ = world
    informed = results["combined"]
    r_keep = scene.pit_radius + 3.0
    wp = informed.waypoints
    assert np.hypot(wp[1:, 0], wp[1:, 1]).min() >= r_keep - 1e-4
    p, q = informed.path[:-1], informed.path[1:]
    d = q - p
    s = np.clip(np.sum(-p * d, 1) / np.maximum(np.sum(d * d, 1), 1e-12), 0, 1)
    assert np.linalg.norm(p + s[:, None] * d, axis=1).min() >= r_keep * (1 - 1e-5)
    plan = informed.plan
    n_l = int(np.shape(results["lander"].poses.pan)[0])
    assert informed.source.sum() == len(plan.view_waypoint)
    assert int(np.shape(informed.poses.pan)[0]) == n_l + len(plan.view_waypoint)
    np.testing.assert_allclose(wp[0, :2], results["lander"].mission["lander"].landing_site[:2])


def test_models_rebuild_from_their_scans(world, results):
    _, _, grid, _ = world
    r = results["rover"]
    o, p, v = r.scans
    np.testing.assert_array_equal(np.asarray(traversal.merge(grid, (o, p, v))), r.model)
    assert r.points.shape == (v.sum(), 3)


def test_scan_frames_is_batching_invariant(world, results):
    scene, bvh, _, _ = world
    spec = scenarios.ScenarioConfig.small().lander_lidar
    poses = results["lander"].mission["lander"].poses
    a = scenarios.scan_frames(bvh, poses, spec, frames_per_call=32)
    b = scenarios.scan_frames(bvh, poses, spec, frames_per_call=5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_bad_inputs(world):
    scene, bvh, grid, truth = world
    # The rover's resolution must be reachable with its mast and lidar: checked up front.
    with pytest.raises(ConfigError, match="NaiveRoverConfig.desired_resolution_m must be > "):
        scenarios.ScenarioConfig.small(rover=trajectories.NaiveRoverConfig(
            mast_height_m=100.0))
    # One keep-out width (the rover's): the planner has none of its own.
    with pytest.raises(TypeError):
        PlannerConfig(keepout_width_m=3.0)
    with pytest.raises(ValueError, match="truth"):
        scenarios.run_lander_only(scene, bvh, grid, truth[:-1], scenarios.ScenarioConfig.small())
