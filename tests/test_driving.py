"""Execution of plans on the true terrain (`driving.drive`): re-routes, snapping, skipping,
and an executed path that never crosses a true hazard (checked against the scene itself)."""

import math

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.terrain import driving, hazards

CFG = hazards.TerrainConfig(detection_range_m=4.0, snap_radius_m=1.5)
FRAME = hazards.MapFrame(x0=0.25, y0=0.25, cell=0.5, nx=48, ny=48)


def _map(cost):
    cost = np.asarray(cost, np.float32)
    z = np.zeros_like(cost)
    flags = np.where(np.isfinite(cost), 0, hazards.FLAG_STEP).astype(np.uint8)
    return hazards.HazardMap(height=z, known=np.ones(cost.shape, bool), slope_deg=z, step_m=z,
                             flags=flags, cost=cost)


def _free():
    return np.ones((FRAME.nx, FRAME.ny), np.float32)


def _xy(i, j):
    return FRAME.to_xy(np.array([i, j]))


def _cells(poly):
    return driving.polyline_cells(poly, FRAME)


def test_perfectly_known_map_executes_the_plan():
    cost = _free()
    cost[20:28, 5:40] = np.inf  # a known wall: the plan goes round it
    m = _map(cost)
    wps = np.stack([_xy(40, 20), _xy(10, 30), _xy(5, 5)])
    d = driving.drive(_xy(2, 20), wps, m, m, FRAME, CFG)
    assert d.reached.all() and d.reroutes == 0 and d.hazard_cells_crossed == 0
    np.testing.assert_allclose(d.path, d.planned_path)
    assert d.path_length_m == pytest.approx(d.planned_length_m)
    np.testing.assert_allclose(d.stops, wps)


def test_unseen_wall_forces_a_reroute_and_is_never_crossed():
    plan = _free()
    truth = _free()
    truth[24, 0:44] = np.inf  # a wall the plan does not know, open at the top
    d = driving.drive(_xy(10, 10), [_xy(40, 10)], _map(plan), _map(truth), FRAME, CFG)
    assert d.reached.all()
    assert d.reroutes >= 1 and len(d.reroute_xy) == d.reroutes
    assert d.hazard_cells_crossed == 0
    cells = _cells(d.path)
    assert np.all(np.isfinite(truth[cells[:, 0], cells[:, 1]]))
    assert d.path_length_m > d.planned_length_m + 10.0  # the detour round the wall's end
    assert d.planned_length_m == pytest.approx(15.0, rel=1e-6)  # straight on the plan map


def test_waypoint_off_the_map_stops_on_the_border_and_is_counted():
    m = _map(_free())
    inside = _xy(10, 10) + np.array([0.1, -0.2])  # in its cell, off the cell centre
    off = np.array([_xy(30, 0)[0], -3.0])  # 3 m south of the map
    d = driving.drive(_xy(2, 2), [inside, off], m, m, FRAME, CFG)
    assert d.reached.all() and d.snapped.tolist() == [False, True]
    np.testing.assert_allclose(d.stops[0], inside)  # the waypoint itself, not the centre
    np.testing.assert_allclose(d.stops[1], _xy(30, 0))  # the border cell below it
    assert FRAME.inside(d.stops).all()


def test_waypoint_in_a_hazard_is_snapped_or_skipped_and_counted():
    truth = _free()
    truth[30, 30] = np.inf  # a rock on the waypoint: nearest safe cell is one cell away
    truth[8:17, 8:17] = np.inf  # a 4.5 m block: its centre is beyond the snap radius
    wps = [_xy(30, 30), _xy(12, 12), _xy(40, 40)]
    d = driving.drive(_xy(2, 2), wps, _map(_free()), _map(truth), FRAME, CFG)
    assert d.reached.tolist() == [True, False, True]
    assert d.snapped.tolist() == [True, False, False]
    assert np.linalg.norm(d.stops[0] - _xy(30, 30)) == pytest.approx(0.5)
    assert np.isnan(d.stops[1]).all() and math.isnan(d.stop_distance_m[1])
    assert np.isfinite(d.path_length_m) and d.hazard_cells_crossed == 0
    assert d.stop_distance_m[0] < d.stop_distance_m[2] <= d.path_length_m + 1e-6


def test_enclosed_waypoint_is_skipped_not_an_infinite_path():
    truth = _free()
    truth[18:31, 18:31] = np.inf
    truth[20:29, 20:29] = 1.0  # a passable pocket walled in
    d = driving.drive(_xy(2, 2), [_xy(24, 24), _xy(45, 45)], _map(_free()), _map(truth),
                       FRAME, CFG)
    assert d.reached.tolist() == [False, True]
    assert np.isfinite(d.path_length_m) and d.hazard_cells_crossed == 0


def test_start_outside_the_map_is_a_one_line_error():
    with pytest.raises(ConfigError, match="outside the hazard map"):
        driving.drive([-50.0, 3.0], [_xy(5, 5)], _map(_free()), _map(_free()), FRAME, CFG)


def test_hazard_cells_crossed_counts_a_straight_leg_through_a_wall():
    truth = _free()
    truth[24, :] = np.inf
    poly = np.stack([_xy(10, 10), _xy(40, 10)])
    assert driving.hazard_cells_crossed(poly, FRAME, truth) == 1


@pytest.fixture(scope="module")
def rocky():
    """A small scene at 0.5 m with many rocks, its true hazard map, and a drive across it
    from an all-unknown prior (the naive rover's situation)."""
    from skylight_jax.scene.generate import SceneConfig, make_scene
    from skylight_jax.terrain import paths
    from skylight_jax.voxels import truth

    scene = make_scene(SceneConfig.small(spacing=0.5, rock_density=0.08, seed=3))
    grid = truth.default_grid(scene, 0.5)
    frame = hazards.MapFrame.from_grid(grid)
    cfg = hazards.TerrainConfig()
    center = np.asarray(scene.pit_center)[:2]
    radius = paths.keepout_radius(scene.pit_radius, 3.0)
    true_map = hazards.truth_hazard_map(scene, frame, cfg, keepout_center=center,
                                        keepout_radius=radius)
    prior = hazards.unknown_map(frame, cfg, keepout_center=center, keepout_radius=radius)
    (x0, y0), (x1, y1) = scene.target_bounds
    wps = np.array([[x1 - 3, y0 + 3], [x1 - 3, y1 - 3], [x0 + 3, y1 - 3], [x0 + 4, 0.0],
                    [x1 - 8, -2.0]])
    d = driving.drive([x0 + 3, y0 + 3], wps, prior, true_map, frame, cfg)
    return scene, frame, cfg, true_map, d


def test_rocky_drive_reroutes_and_reaches(rocky):
    _, _, _, _, d = rocky
    assert d.reroutes >= 1
    assert d.reached.sum() >= 4
    assert d.hazard_cells_crossed == 0


def test_executed_path_clears_every_tall_rock_of_the_scene(rocky):
    """Independent of the module's own map: the scene's rock list itself."""
    scene, frame, cfg, _, d = rocky
    rocks = np.asarray(scene.rocks)
    tall = rocks[scene.config.rock_height_ratio * rocks[:, 2] > cfg.max_step_m]
    assert len(tall) > 5
    poly = d.path
    pts = [poly[:1]]
    for a, b in zip(poly[:-1], poly[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.05)))
        pts.append(a + (np.arange(1, n + 1) / n)[:, None] * (b - a))
    pts = np.concatenate(pts)[1:]  # the landing site itself is where the lander put it
    gap = np.linalg.norm(pts[:, None, :] - tall[None, :, :2], axis=2) - tall[None, :, 2] / 2
    assert gap.min() > 0.0, f"the path touches a rock {gap.min():.2f} m"


def test_executed_path_stays_off_steep_ground_of_the_scene(rocky):
    """Slopes from the scene's own lattice (central differences, averaged over the rover's
    footprint), not from the hazard module."""
    scene, frame, cfg, _, d = rocky
    hf = scene.terrain
    gy, gx = np.gradient(hf.z, hf.h)
    cells = driving.polyline_cells(d.path, frame)[1:]
    xy = frame.to_xy(cells)
    k = max(1, int(round(cfg.footprint_m / 2 / hf.h)))
    ix = np.clip(np.rint((xy[:, 0] - hf.lo) / hf.h).astype(int), k, hf.z.shape[1] - k - 1)
    iy = np.clip(np.rint((xy[:, 1] - hf.lo) / hf.h).astype(int), k, hf.z.shape[0] - k - 1)
    slopes = []
    for a, b in zip(ix, iy, strict=True):
        sx = gx[b - k:b + k + 1, a - k:a + k + 1].mean()
        sy = gy[b - k:b + k + 1, a - k:a + k + 1].mean()
        slopes.append(math.degrees(math.atan(math.hypot(sx, sy))))
    assert max(slopes) < cfg.max_slope_deg + 3.0
