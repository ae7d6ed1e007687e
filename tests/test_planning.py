"""Greedy next-best-view selection and the scoring kernel against Python references."""

import numpy as np
import pytest

from skylight_jax.planning import views
from skylight_jax.terrain import paths

N_VOX = 500


def _synthetic(seed, p=30, v=4, m=12, fill=0.3):
    """Random per-view ids with overlaps (ids < N_VOX) and misses (-1)."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, N_VOX // 3, (p, v, m)).astype(np.int32)
    ids[rng.random((p, v, m)) < fill] = -1
    pos = rng.uniform(-50, 50, (p, 2)).astype(np.float32)
    return ids, pos


def _reference_greedy(ids_pv, pos, start, min_gain, dmin, dist_fn, max_steps=10_000):
    """Plain-Python greedy over sets (the paper's section 3.3 loop)."""
    sets = [set(int(i) for i in row.ravel() if i >= 0) for row in ids_pv]
    marked, cur, out = set(), np.asarray(start, np.float64), []
    for _ in range(max_steps):
        gains = np.array([len(s - marked) for s in sets])
        d = np.array([dist_fn(cur, q) for q in pos])
        metric = np.where(gains >= min_gain, gains / np.maximum(d, dmin), -np.inf)
        best = int(np.argmax(metric))
        if gains[best] < min_gain:
            break
        out.append((best, int(gains[best]), float(metric[best]), float(d[best])))
        marked |= sets[best]
        cur = pos[best].astype(np.float64)
    return out, marked


def _run(ids_pv, pos, start, min_gain=1, dmin=1.0, max_steps=64, keepout=False,
         center=(0.0, 0.0), radius=0.0):
    ids, view_of = position_voxel_ids(ids_pv)
    return greedy_select(
        ids, view_of, pos, np.asarray(start, np.float32), np.asarray(center, np.float32),
        np.float32(radius), min_gain, dmin, n_voxels=N_VOX, n_views=ids_pv.shape[1],
        max_steps=max_steps, keepout=keepout)


def test_position_voxel_ids_match_numpy_unique():
    ids_pv, _ = _synthetic(0, p=9)
    ids, view_of = map(np.asarray, position_voxel_ids(ids_pv))
    for p in range(ids_pv.shape[0]):
        ref = np.unique(ids_pv[p][ids_pv[p] >= 0])
        got = ids[p][ids[p] >= 0]
        np.testing.assert_array_equal(got, ref)  # distinct, sorted, nothing lost
        for i, vv in zip(got, view_of[p][ids[p] >= 0], strict=True):
            assert vv == np.nonzero((ids_pv[p] == i).any(axis=1))[0].min()
        assert np.all(view_of[p][ids[p] < 0] == -1)


@pytest.mark.parametrize("seed,min_gain", [(1, 1), (2, 5)])
def test_greedy_matches_python_reference(seed, min_gain):
    ids_pv, pos = _synthetic(seed)
    start = np.array([60.0, 0.0])
    res = _run(ids_pv, pos, start, min_gain=min_gain)
    ref, marked = _reference_greedy(ids_pv, pos, start, min_gain, 1.0,
                                    lambda a, b: np.linalg.norm(a - b))
    n = int(res.n_steps)
    assert n == len(ref) and n > 3
    np.testing.assert_array_equal(np.asarray(res.chosen[:n]), [r[0] for r in ref])
    np.testing.assert_array_equal(np.asarray(res.gain[:n]), [r[1] for r in ref])
    np.testing.assert_allclose(np.asarray(res.metric[:n]), [r[2] for r in ref], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(res.distance[:n]), [r[3] for r in ref], rtol=1e-5)
    assert np.all(np.asarray(res.chosen[n:]) == -1)
    assert not bool(res.overflow)
    np.testing.assert_array_equal(np.nonzero(np.asarray(res.marked))[0], sorted(marked))
    # Per-view gains partition the step's gain.
    np.testing.assert_array_equal(np.asarray(res.view_gain[:n]).sum(1), np.asarray(res.gain[:n]))


def test_greedy_stops_when_nothing_unseen_is_visible():
    ids_pv, pos = _synthetic(3)
    res = _run(ids_pv, pos, np.zeros(2))
    everything = np.unique(ids_pv[ids_pv >= 0])
    # Stopped by exhaustion: every visible voxel is marked, and no position has gain left.
    np.testing.assert_array_equal(np.nonzero(np.asarray(res.marked))[0], everything)
    assert int(res.n_steps) < 64 and not bool(res.overflow)
    # With nothing visible at all the loop takes no step.
    empty = _run(np.full_like(ids_pv, -1), pos, np.zeros(2))
    assert int(empty.n_steps) == 0 and np.all(np.asarray(empty.chosen) == -1)


def test_greedy_budget_sets_overflow():
    ids_pv, pos = _synthetic(4)
    res = _run(ids_pv, pos, np.zeros(2), max_steps=2)
    assert int(res.n_steps) == 2 and bool(res.overflow)


def test_greedy_keepout_distance_matches_reference():
    ids_pv, pos = _synthetic(5)
    pos = pos[np.linalg.norm(pos, axis=1) > 12]
    ids_pv = ids_pv[: len(pos)]
    center, radius = np.zeros(2, np.float32), np.float32(10.0)
    res = _run(ids_pv, pos, np.array([45.0, 0.0]), keepout=True, center=center, radius=radius)
    ref, _ = _reference_greedy(
        ids_pv, pos, np.array([45.0, 0.0]), 1, 1.0,
        lambda a, b: float(paths.path_length(a, b, center, radius)))
    n = int(res.n_steps)
    np.testing.assert_array_equal(np.asarray(res.chosen[:n]), [r[0] for r in ref])
    np.testing.assert_allclose(np.asarray(res.distance[:n]), [r[3] for r in ref], rtol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="PlannerConfig.grid_spacing_m"):
        PlannerConfig(grid_spacing_m=0.0)
    with pytest.raises(ValueError, match="PlannerConfig.gain"):
        PlannerConfig(gain="entropy")
    with pytest.raises(ValueError, match="PlannerConfig.depth"):
        PlannerConfig(gain="first", depth=3)
    with pytest.raises(ValueError, match="PlannerConfig.tilts_deg"):
        PlannerConfig(tilts_deg=(-100.0,))
    assert PlannerConfig().n_views == 16


# ------------------------------------------------------------------ scoring on a voxel model

from types import SimpleNamespace  # noqa: E402

import jax  # noqa: E402

from skylight_jax.missions import trajectories  # noqa: E402
from skylight_jax.planning.candidates import candidate_poses, candidate_positions  # noqa: E402
from skylight_jax.planning.config import PlannerConfig  # noqa: E402
from skylight_jax.planning.greedy import greedy_select  # noqa: E402
from skylight_jax.planning.scoring import (  # noqa: E402
    position_voxel_ids,
    score_views,
    score_views_loop,
    scoring_spec,
)
from skylight_jax.sensing import sensors  # noqa: E402
from skylight_jax.voxels import traversal  # noqa: E402
from skylight_jax.voxels.grid import VoxelGrid  # noqa: E402

GRID = VoxelGrid((-20.0, -20.0, -2.0), 0.5, (80, 80, 10))
SPEC = sensors.LidarSpec(fov_deg=45.0, resolution=128, max_range=40.0)
CFG = PlannerConfig(score_resolution=24)
ROVER = trajectories.NaiveRoverConfig(keepout_width_m=1.0)  # the vehicle: keep-out and mast


def _flat_model():
    """Flat ground at z in [-0.5, 0): OCCUPIED; EMPTY above it; UNSEEN below."""
    m = np.zeros(GRID.shape, np.uint8)
    k0 = int(np.floor((-0.25 - GRID.origin[2]) / GRID.voxel_size))
    m[:, :, k0] = traversal.OCCUPIED
    m[:, :, k0 + 1:] = traversal.EMPTY
    return m, k0


def _scene():
    return SimpleNamespace(pit_center=np.zeros(2), pit_radius=2.0,
                           target_bounds=((-20.0, -20.0), (20.0, 20.0)),
                           terrain_height=lambda xy: np.zeros(np.shape(xy)[:-1]))


@pytest.fixture(scope="module")
def patch_model():
    m, k0 = _flat_model()
    i, j = GRID.index(np.array([9.6, 6.1, -0.25]))[:2]
    m[i, j, k0] = traversal.UNSEEN  # one unseen patch: a single ground voxel
    return m, int(GRID.flat(np.array([i, j, k0])))


def test_first_position_is_the_nearest_that_sees_the_patch(patch_model):
    model, pid = patch_model
    scene = _scene()
    start = np.array([-18.0, -18.0, 1.5], np.float32)
    plan = views.plan_rover_views(model, GRID, scene, start, CFG, spec=SPEC, rover=ROVER)
    # Which candidates see the patch (score_views equals a Python loop over views: tested
    # below).
    cand = candidate_poses(plan.candidates, CFG)
    sspec = scoring_spec(SPEC, CFG)
    p, v = cand.pan.shape
    flat = jax.tree_util.tree_map(lambda x: x.reshape((p * v,) + x.shape[2:]), cand)
    ids = np.asarray(score_views(model, flat, grid=GRID, spec=sspec)).reshape(p, -1)
    sees = (ids == pid).any(axis=1)
    assert 1 <= sees.sum() < p  # some, not all, candidates see the patch
    d = np.linalg.norm(plan.candidates[:, :2] - start[:2], axis=1)
    nearest = np.flatnonzero(sees)[np.argmin(d[sees])]
    assert plan.records["position"][0] == nearest
    # One voxel, one waypoint: greedy stops once nothing unseen is visible.
    assert len(plan.waypoints) == 1 and plan.predicted_seen == 1
    np.testing.assert_allclose(plan.waypoints[0], plan.candidates[nearest])
    # The kept views see it: the patch centre projects inside one of them (pinhole check).
    f, r, u = (np.asarray(a, np.float64) for a in sensors.pose_axes(plan.views))
    vec = GRID.voxel_centers(GRID.unflat(np.array(pid))) - np.asarray(plan.views.position)
    z = np.sum(vec * f, -1)
    half = np.tan(np.radians(22.5))
    inside = (z > 0) & (np.abs(np.sum(vec * r, -1)) <= half * z) & \
        (np.abs(np.sum(vec * u, -1)) <= half * z)
    assert inside.any()
    assert plan.path_length_m == pytest.approx(d[nearest], rel=1e-4)


def test_nothing_unseen_nothing_planned():
    model, _ = _flat_model()
    plan = views.plan_rover_views(model, GRID, _scene(), np.array([-18.0, -18.0]), CFG,
                                     spec=SPEC, rover=ROVER)
    assert len(plan.waypoints) == 0 and plan.path_length_m == 0.0 and not plan.overflow


@pytest.fixture(scope="module")
def holes_model():
    m, k0 = _flat_model()
    rng = np.random.default_rng(0)
    holes = rng.random(GRID.shape[:2]) < 0.3
    m[:, :, k0][holes] = traversal.UNSEEN
    m[:30, 50:, k0 + 1:k0 + 4] = traversal.UNSEEN  # an unseen block above the ground
    return m


@pytest.fixture(scope="module")
def some_views():
    pos = np.array([[-15.0, 5.0, 1.5], [12.0, -14.0, 1.5], [3.0, 16.0, 1.5]], np.float32)
    poses = candidate_poses(pos, CFG)
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[::2], poses)


def test_vectorized_scores_equal_a_python_loop_over_views(holes_model, some_views):
    sspec = scoring_spec(SPEC, CFG)
    vec = np.asarray(score_views(holes_model, some_views, grid=GRID, spec=sspec,
                                          chunk_size=5))
    loop = score_views_loop(holes_model, some_views, grid=GRID, spec=sspec)
    np.testing.assert_array_equal(vec, loop)
    assert (vec >= 0).sum() > 100  # the views do see unseen voxels
    other = np.asarray(score_views(holes_model, some_views, grid=GRID, spec=sspec,
                                            chunk_size=64))
    np.testing.assert_array_equal(other, vec)  # chunk-size invariance


def test_depth_gain_extends_the_first_gain(holes_model, some_views):
    sspec = scoring_spec(SPEC, CFG)
    first = np.asarray(score_views(holes_model, some_views, grid=GRID, spec=sspec))
    deep = np.asarray(score_views(holes_model, some_views, grid=GRID, spec=sspec,
                                           gain="depth", depth=3)).reshape(first.shape[0],
                                                                           -1, 3)
    hit = first >= 0
    np.testing.assert_array_equal(deep[..., 0][hit], first[hit])
    assert (deep >= 0).sum() > (first >= 0).sum()  # it sees through unseen voxels
    loop = score_views_loop(holes_model, some_views, grid=GRID, spec=sspec,
                                     gain="depth", depth=3)
    np.testing.assert_array_equal(deep.reshape(loop.shape), loop)


def test_plan_on_holes_is_consistent(holes_model):
    plan = views.plan_rover_views(holes_model, GRID, _scene(), np.array([-18.0, -18.0]),
                                     CFG, spec=SPEC, rover=ROVER)
    n = len(plan.waypoints)
    assert n >= 2 and not plan.overflow
    g = plan.records["gain"]
    assert np.all(g >= CFG.min_gain) and g.sum() == plan.predicted_seen
    np.testing.assert_allclose(plan.records["metric"],
                               g / np.maximum(plan.records["distance_m"], 1.0), rtol=1e-5)
    # Every waypoint has at least one kept view; the reordered route is no longer than the
    # greedy order's here, and it is measured along keep-out-aware legs.
    assert set(plan.view_waypoint.tolist()) == set(range(n))
    assert plan.path_length_m <= plan.greedy_path_length_m + 1e-3


def test_candidate_grid_excludes_the_keepout_disk():
    scene = SimpleNamespace(pit_center=np.zeros(2), pit_radius=30.0,
                            target_bounds=((-50.0, -50.0), (50.0, 50.0)),
                            terrain_height=lambda xy: np.full(np.shape(xy)[:-1], 2.0))
    cfg = PlannerConfig()
    cand = candidate_positions(scene, cfg)
    # Brute force: the 5 m cell centres of the 100 m square outside r = 37.5 m.
    g = np.arange(-47.5, 50, 5.0)
    ref = np.array([(x, y) for x in g for y in g if np.hypot(x, y) >= 37.5])
    np.testing.assert_allclose(np.sort(cand[:, :2], axis=0), np.sort(ref, axis=0))
    np.testing.assert_allclose(cand[:, 2], 3.5)  # terrain + mast
    ring = candidate_positions(scene, PlannerConfig(ring_spacing_m=5.0))
    extra = ring[len(cand):, :2]
    assert len(extra) == int(np.ceil(2 * np.pi * 37.5 / 5.0))
    np.testing.assert_allclose(np.hypot(*extra.T), 37.5, rtol=1e-3)
    assert np.hypot(*extra.T).min() >= 37.5
    poses = candidate_poses(cand[:2], cfg)
    assert poses.pan.shape == (2, 16)
    np.testing.assert_allclose(np.degrees(np.asarray(poses.pan[0, ::2])), np.arange(8) * 45.0,
                               atol=1e-4)
    np.testing.assert_allclose(np.degrees(np.asarray(poses.tilt[0, :2])), [-10.0, -30.0],
                               atol=1e-4)


def test_greedy_on_a_distance_matrix_equals_straight_and_skips_unreachable():
    """`dist_rows` (the terrain mode's geodesic matrix) replaces the straight distances:
    the same matrix of straight distances gives the same picks; an unreachable (+inf)
    position is never taken."""
    ids_pv, pos = _synthetic(3)
    start = np.array([0.5, -0.5], np.float32)
    pts = np.concatenate([start[None], pos[:, :2]]).astype(np.float64)
    rows = np.linalg.norm(pts[:, None] - pts[None, 1:], axis=2).astype(np.float32)
    ids, view_of = position_voxel_ids(ids_pv)
    kw = dict(n_voxels=N_VOX, n_views=ids_pv.shape[1], max_steps=64)
    args = (ids, view_of, pos, start, np.zeros(2, np.float32), np.float32(0.0), 1, 1.0)
    plain = greedy_select(*args, **kw)
    mat = greedy_select(*args, rows, **kw)
    n = int(plain.n_steps)
    assert n > 2 and int(mat.n_steps) == n
    np.testing.assert_array_equal(np.asarray(mat.chosen), np.asarray(plain.chosen))
    first = int(plain.chosen[0])
    blocked = rows.copy()
    blocked[:, first] = np.inf
    res = greedy_select(*args, blocked, **kw)
    chosen = np.asarray(res.chosen)[: int(res.n_steps)]
    assert first not in chosen.tolist() and len(chosen) >= 1
