"""Sun geometry, shadow maps and shadow metrics (illumination.py): the exact shadow of a box
on a plane, the truth map against Embree shadow rays (trimesh's embreex path), the
ground-truth voxels against the truth, the UNSEEN policies, batch == loop, chunk-size
invariance, no retrace per call, and one-line errors for bad suns."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest
import trimesh

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.terrain import hazards, illumination
from skylight_jax.terrain.illumination import LIT, SHADOW, UNKNOWN
from skylight_jax.voxels import traversal, truth
from skylight_jax.voxels.grid import VoxelGrid

# --------------------------------------------------------------------------------------------
# A plane with one box
# --------------------------------------------------------------------------------------------

V = 0.5
PLANE_Z = 0.1  # inside voxel layer [0, 0.5): its top face is 0.5
BOX = (0.05, 0.95, 2.1)  # x = y in [0.05, 0.95], top z = 2.1 (voxel layer [2, 2.5))
GRID = VoxelGrid((-10.0, -10.0, -0.5), V, (40, 40, 8))
FRAME = hazards.MapFrame.from_grid(GRID)


@functools.cache
def _box_scene():
    plane = trimesh.creation.box(extents=(20.0, 20.0, 0.2))
    plane.apply_translation((0.0, 0.0, PLANE_Z - 0.1))
    lo, hi, top = BOX
    box = trimesh.creation.box(extents=(hi - lo, hi - lo, top - PLANE_Z))
    box.apply_translation(((lo + hi) / 2, (lo + hi) / 2, (top + PLANE_Z) / 2))
    mesh = trimesh.util.concatenate([plane, box])
    c = FRAME.centers()
    on_box = (c[..., 0] > lo) & (c[..., 0] < hi) & (c[..., 1] > lo) & (c[..., 1] < hi)
    height = np.where(on_box, top, PLANE_Z)
    return mesh, build_bvh(mesh.vertices, mesh.faces), height


@pytest.mark.parametrize("elevation", [22.0, 35.0])
def test_box_shadow_length_exact(elevation):
    """Sun in the east: the shadow runs west along the box's rows, with the length of the
    analytic construction, in the truth and in the box's voxels (within one voxel of each
    other)."""
    mesh, bvh, height = _box_scene()
    off = 0.25
    pts = illumination.cell_points(height, FRAME, off)
    sun = illumination.sun_direction(90.0, elevation)
    np.testing.assert_allclose(sun, [math.cos(math.radians(elevation)), 0.0,
                                     math.sin(math.radians(elevation))], atol=1e-6)
    t_map = illumination.truth_shadow_map(bvh, pts, sun, backend="jax").reshape(FRAME.shape)
    model = truth.voxelize_surface(mesh, GRID)
    m_map = illumination.model_shadow_map(model, GRID, pts, sun, offset=off).reshape(
        FRAME.shape)
    tan_e = math.tan(math.radians(elevation))
    x = FRAME.centers()[:, 0, 0]
    lo, hi, top = BOX
    # Truth: the ray from PLANE_Z + off meets the box's west face x = lo below its top when
    # x > lo - (top - PLANE_Z - off) / tan(e).
    want_t = (x < lo) & (x > lo - (top - PLANE_Z - off) / tan_e)
    # Model: the ground's top face is 0.5, the box's voxels span x in [0, 1) up to 2.5.
    want_m = (x < 0.0) & (x > 0.0 - (2.5 - 0.5 - off) / tan_e)
    rows = [j for j in range(FRAME.ny) if lo < FRAME.y0 + j * V < hi]
    assert rows == [20, 21]
    for j in rows:
        np.testing.assert_array_equal(t_map[:, j] == SHADOW, want_t)
        np.testing.assert_array_equal(m_map[:, j] == SHADOW, want_m)
    # Nothing else is in shadow in the truth.
    assert int(np.sum(t_map == SHADOW)) == 2 * int(want_t.sum())
    # The model's shadow has the same rows and is as long within a voxel.
    assert abs(int(want_t.sum()) - int(want_m.sum())) <= 1
    assert set(np.nonzero(np.any(m_map == SHADOW, axis=0))[0]) == {20, 21}
    assert not np.any(m_map == UNKNOWN)


# --------------------------------------------------------------------------------------------
# A small generated scene
# --------------------------------------------------------------------------------------------

ELEVATIONS = np.array([3.0, 5.0, 10.0, 30.0])
AZIMUTHS = np.array([30.0, 120.0, 200.0, 300.0])


@functools.cache
def _scene():
    from skylight_jax.scene.generate import SceneConfig, make_scene

    sc = make_scene(SceneConfig.small(target_size=30.0, terrain_size=60.0, pit_radius=5.0,
                                      pit_depth=6.0))
    grid, gt = truth.ground_truth(sc, voxel_size=0.5)
    frame = hazards.MapFrame.from_grid(grid)
    height, _ = hazards.surface_from_scene(sc, frame)
    bvh = build_bvh(sc.mesh.vertices, sc.mesh.faces)
    return sc, grid, gt, frame, height, bvh


def test_truth_against_embree_shadow_rays():
    """The truth map (the JAX BVH kernel) against trimesh's Embree `intersects_any` on the
    same rays; `within` drops exactly the hits beyond the grid's box."""
    rp = pytest.importorskip("trimesh.ray.ray_pyembree")
    sc, grid, _, frame, height, bvh = _scene()
    pts = illumination.cell_points(height, frame, 0.25)
    suns = illumination.sun_direction(AZIMUTHS, ELEVATIONS)
    ours = illumination.truth_shadow_map(bvh, pts, suns, backend="jax")
    m, n = ours.shape
    o = np.broadcast_to(pts[None], (m, n, 3)).reshape(-1, 3).astype(np.float64)
    d = np.broadcast_to(suns[:, None], (m, n, 3)).reshape(-1, 3).astype(np.float64)
    hit = rp.RayMeshIntersector(sc.mesh).intersects_any(o, d).reshape(m, n)
    ref = np.where(hit, SHADOW, LIT)
    # Rays grazing an edge within float rounding may differ between the two tests.
    assert np.mean(ours == ref) >= 0.999
    assert np.mean(ours == SHADOW) > 0.01  # the check is not vacuous
    inside = illumination.truth_shadow_map(bvh, pts, suns, within=grid, backend="jax")
    # Clipping to the grid only turns shadows into light, and the low sun is shadowed by
    # terrain outside the target area.
    assert np.all(inside[ours == LIT] == LIT)
    assert np.sum(inside != ours) > 0
    hits = caster.cast_rays(bvh, o.astype(np.float32), d.astype(np.float32), backend="jax")
    t = np.asarray(hits.t).reshape(m, n)
    exit_t = illumination.grid_exit_distance(grid, pts, suns)
    np.testing.assert_array_equal(inside == SHADOW, t < exit_t)


def test_ground_truth_voxels_give_truth_up_to_voxelization():
    """The ground-truth voxels against the truth clipped to the grid: all cells, per sun.
    Heights rounded to the voxel move shadow edges by up to voxel / tan(e), and a one-voxel
    rounding step between neighbours shadows a point less than a voxel above the ground at
    a low sun; with the point 2 voxels up the maps nearly agree."""
    _, grid, gt, frame, height, bvh = _scene()
    suns = illumination.sun_direction(AZIMUTHS, ELEVATIONS)
    mismatch = {}
    for offset in (1.0, 0.25):
        pts = illumination.cell_points(height, frame, offset)
        t_map = illumination.truth_shadow_map(bvh, pts, suns, within=grid)
        m_map = illumination.model_shadow_map(gt, grid, pts, suns, offset=offset)
        met = illumination.shadow_metrics(m_map, t_map)
        assert np.all(met["unknown_share"] == 0)  # a bool model is fully known
        mismatch[offset] = 1 - met["accuracy"]
    # Measured (sun 3, 5, 10, 30 deg): offset 1 m: 0.11, 0.17, 0.25, 0.22 %; offset 0.25 m:
    # 17.8, 9.8, 11.9, 5.4 %.
    assert np.all(mismatch[1.0] <= 0.01), mismatch
    assert np.all(mismatch[0.25] <= 0.35), mismatch
    assert mismatch[0.25][0] > 5 * mismatch[1.0][0]  # the rounding error is real at low sun


def _holey_model(gt, seed=0):
    """The ground truth as states with a share of the voxels UNSEEN (some OCCUPIED ones
    too)."""
    rng = np.random.default_rng(seed)
    states = np.where(gt, traversal.OCCUPIED, traversal.EMPTY).astype(np.uint8)
    hole = rng.random(gt.shape) < 0.15
    states[hole] = traversal.UNSEEN
    return states


def test_unseen_policies_order_and_identities():
    _, grid, gt, frame, height, _ = _scene()
    pts = illumination.cell_points(height, frame, 0.5)
    suns = illumination.sun_direction(AZIMUTHS, ELEVATIONS)
    model = _holey_model(gt)
    maps = {p: illumination.model_shadow_map(model, grid, pts, suns, offset=0.5, unseen=p)
            for p in illumination.UNSEEN_POLICIES}
    assert set(np.unique(maps["empty"])) <= {LIT, SHADOW}
    assert set(np.unique(maps["occupied"])) <= {LIT, SHADOW}
    unk = maps["unknown"]
    assert np.mean(unk == UNKNOWN) > 0.05
    lit_empty = np.mean(maps["empty"] == LIT, axis=1)
    lit_unknown_as_lit = np.mean(unk != SHADOW, axis=1)
    lit_occupied = np.mean(maps["occupied"] == LIT, axis=1)
    assert np.all(lit_empty >= lit_unknown_as_lit)
    assert np.all(lit_unknown_as_lit >= lit_occupied)
    assert np.all(lit_empty > lit_occupied)
    # Exact identities (module doc): "unknown" is "empty" with its doubt kept.
    np.testing.assert_array_equal(unk == LIT, maps["occupied"] == LIT)
    np.testing.assert_array_equal(unk == SHADOW, maps["empty"] == SHADOW)


def test_batch_equals_loop_vmap_and_chunk_invariance():
    _, grid, gt, frame, height, _ = _scene()
    pts = illumination.cell_points(height, frame, 0.5)[::7]
    suns = illumination.sun_direction(AZIMUTHS, ELEVATIONS)
    model = _holey_model(gt, seed=1)
    batch = illumination.model_shadow_map(model, grid, pts, suns, offset=0.5)
    loop = np.stack([illumination.model_shadow_map(model, grid, pts, s, offset=0.5)[0]
                     for s in suns])
    np.testing.assert_array_equal(batch, loop)
    # jax.vmap of the kernel over the suns (one sun per call, a small lockstep chunk instead
    # of the policy's) gives the batch too.
    one = functools.partial(illumination.shadow_map_jit, unseen="unknown", chunk_size=64)
    vm, _ = jax.vmap(lambda s: one(model, grid, pts, s[None], 0.5))(suns)
    np.testing.assert_array_equal(np.asarray(vm)[:, 0], batch)


def test_no_retrace_per_call():
    _, grid, gt, frame, height, _ = _scene()
    pts = illumination.cell_points(height, frame, 0.5)[::11]
    fn = illumination.shadow_map_jit
    illumination.model_shadow_map(gt, grid, pts, illumination.sun_direction([10.0], [7.0]),
                                  offset=0.5)
    before = runtime.compile_count(fn)
    for az in (50.0, 140.0, 230.0):
        illumination.model_shadow_map(gt, grid, pts, illumination.sun_direction([az], [9.0]),
                                      offset=0.3)
    assert runtime.compile_count(fn) == before


# --------------------------------------------------------------------------------------------
# Sun geometry
# --------------------------------------------------------------------------------------------


def test_sun_direction_convention():
    np.testing.assert_allclose(illumination.sun_direction(0.0, 30.0),
                               [0.0, math.cos(math.radians(30)), 0.5], atol=1e-6)
    np.testing.assert_allclose(illumination.sun_direction(90.0, 90.0), [0, 0, 1], atol=1e-6)
    d = illumination.sun_direction([0.0, 90.0, 180.0, 270.0], 10.0)
    assert d.shape == (4, 3)
    np.testing.assert_allclose(np.sign(np.round(d[:, :2], 6)),
                               [[0, 1], [1, 0], [0, -1], [-1, 0]])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-6)


def test_sun_track_model():
    # Equator, declination 0: the sun rises in the east, passes the zenith at noon.
    tr = illumination.sun_track(0.0, 360, declination_deg=0.0)
    np.testing.assert_allclose(tr.elevation_deg, 90.0 - np.abs(tr.hour_angle_deg), atol=1e-9)
    morning = (tr.hour_angle_deg > -89) & (tr.hour_angle_deg < -1)
    np.testing.assert_allclose(tr.azimuth_deg[morning], 90.0, atol=1e-9)
    np.testing.assert_allclose(tr.t_days[-1] + tr.t_days[1], illumination.SYNODIC_MONTH_DAYS)
    # A southern polar site: the sun skims the horizon; at noon it is due north at
    # 90 - |lat| - dec (a positive declination is the northern summer).
    tr = illumination.sun_track(-85.0, 720, season=0.25)
    assert np.all(np.abs(tr.declination_deg) <= illumination.LUNAR_OBLIQUITY_DEG + 1e-12)
    assert tr.elevation_deg.max() <= 5.0 + 1.54 + 1e-9
    noon = np.argmin(np.abs(tr.hour_angle_deg))
    assert abs(abs(tr.azimuth_deg[noon]) - 0.0) < 1e-6  # southern site: the sun is north
    np.testing.assert_allclose(tr.elevation_deg[noon], 5.0 - tr.declination_deg[noon],
                               atol=1e-9)
    day = tr.above(0.5)
    assert 0 < len(day.t_days) < len(tr.t_days) and np.all(day.elevation_deg > 0.5)
    np.testing.assert_allclose(np.degrees(np.arcsin(day.directions()[:, 2])),
                               day.elevation_deg, atol=1e-4)


@pytest.mark.parametrize("az, el, field", [
    (10.0, 0.0, "elevation_deg"), (10.0, -5.0, "elevation_deg"),
    (10.0, float("nan"), "elevation_deg"), (10.0, 95.0, "elevation_deg"),
    (float("nan"), 10.0, "azimuth_deg"), ([10.0, 20.0], [5.0, -1.0], "elevation_deg")])
def test_bad_sun_direction(az, el, field):
    with pytest.raises(ConfigError, match=field) as e:
        illumination.sun_direction(az, el)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kw, field", [
    (dict(latitude_deg=91.0, n=10), "latitude_deg"),
    (dict(latitude_deg=float("nan"), n=10), "latitude_deg"),
    (dict(latitude_deg=10.0, n=0), "n"),
    (dict(latitude_deg=10.0, n=10, obliquity_deg=-1.0), "obliquity_deg"),
    (dict(latitude_deg=10.0, n=10, declination_deg=100.0), "declination_deg")])
def test_bad_sun_track(kw, field):
    with pytest.raises(ConfigError, match=field):
        illumination.sun_track(**kw)


@pytest.mark.parametrize("suns", [[0.0, 1.0, -0.1], [0.0, 1.0, 0.0], [np.nan, 0.0, 1.0],
                                  [0.0, 0.0, 0.0], [[0.0, 0.0, 1.0, 2.0]]])
def test_bad_suns_in_maps(suns):
    _, _, height = _box_scene()
    pts = illumination.cell_points(height, FRAME, 0.25)
    model = np.zeros(GRID.shape, bool)
    with pytest.raises(ConfigError, match="suns") as e:
        illumination.model_shadow_map(model, GRID, pts, suns, offset=0.25)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="unseen"):
        illumination.model_shadow_map(model, GRID, pts, [0, 0, 1], offset=0.25, unseen="x")


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def test_shadow_metrics_by_hand():
    truth_map = np.array([[0, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1]], np.int8)
    pred = np.array([[0, 1, -1, 0, 1, 1], [1, 1, 1, 1, -1, 0]], np.int8)
    m = illumination.shadow_metrics(pred, truth_map)
    np.testing.assert_allclose(m["accuracy"], [3 / 6, 4 / 6])
    np.testing.assert_allclose(m["accuracy_known"], [3 / 5, 4 / 5])
    np.testing.assert_allclose(m["iou"], [1 / 4, 0.0])
    np.testing.assert_allclose(m["false_lit_rate"], [1 / 3, np.nan])
    np.testing.assert_allclose(m["false_shadow_rate"], [1 / 3, 1 / 6])
    np.testing.assert_allclose(m["unknown_share"], [1 / 6, 1 / 6])
    mask = np.array([True, True, True, False, False, False])
    np.testing.assert_allclose(illumination.shadow_metrics(pred, truth_map, mask)["accuracy"],
                               [1 / 3, 1.0])
    with pytest.raises(ConfigError, match="same shape"):
        illumination.shadow_metrics(pred[:, :3], truth_map)
