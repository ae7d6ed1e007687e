"""Far-field horizons (terrain/horizon.py) and their use in the shadow evaluation: the horizon
of a straight ridge and the shadow length it casts against the analytic ones, the near-field
exclusion, interpolation between sectors, chunk-size invariance, and the two truths (whole
scene vs the grid's box) with and without the far field on a tiny scene."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.terrain import hazards, horizon, illumination
from skylight_jax.terrain.illumination import LIT, SHADOW
from skylight_jax.voxels import traversal, truth

# A plateau H metres high east of x = D (a ridge seen from the west), on a 1 m lattice.
H, D, POST = 6.0, 40.0, 1.0


def _ridge_dem():
    xs = np.arange(-100.0, 100.0 + POST / 2, POST)
    z = np.where(xs[None, :] >= D, H, 0.0) * np.ones((len(xs), 1))
    return horizon.FarFieldDem(z.astype(np.float32), float(xs[0]), float(xs[0]), POST)


def _west_points():
    x = np.arange(-60.0, D - 1.0 + 0.5, 1.0)  # integer x: the samples hit x = D exactly
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)


def test_ridge_horizon_and_shadow_length():
    """Toward the east the horizon is atan(H / (D - x)); a sun in the east at elevation e
    shadows the points within H / tan(e) of the ridge, and none beyond."""
    pts = _west_points()
    mask = horizon.horizon_mask(_ridge_dem(), pts, 72)
    east = mask.elevation_at([90.0])[0]
    np.testing.assert_allclose(east, np.degrees(np.arctan(H / (D - pts[:, 0]))), atol=1e-3)
    # Westward the ground is flat at the points' height: a level horizon.
    np.testing.assert_allclose(mask.elevation_at([270.0])[0], 0.0, atol=1e-6)
    for e in (5.0, 10.0, 20.0):  # shadows 69, 34, 16 m long
        sun = illumination.sun_direction(90.0, e)
        shadow = mask.shadowed(sun)[0]
        length = H / math.tan(math.radians(e))
        d = D - pts[:, 0]
        clear = np.abs(d - length) > 0.5  # away from the edge of the shadow
        np.testing.assert_array_equal(shadow[clear], (d <= length)[clear])
        assert shadow.any() and (~shadow).any()


def test_near_field_excluded_and_sector_interpolation():
    """Samples inside the excluded footprint do not count; between sector centres the mask
    is linear in azimuth; the chunk size changes nothing."""
    dem, pts = _ridge_dem(), _west_points()
    gone = horizon.horizon_mask(dem, pts, 8, exclude=((-101.0, -101.0), (101.0, 101.0)))
    assert np.all(gone.elevation_deg < -89.0)
    m = horizon.horizon_mask(dem, pts, 8)
    mid = m.elevation_at([67.5])[0]
    np.testing.assert_allclose(mid, 0.5 * (m.elevation_deg[1] + m.elevation_deg[2]), atol=1e-5)
    np.testing.assert_allclose(m.elevation_at([360.0 + 45.0])[0], m.elevation_deg[1])
    small = horizon.horizon_mask(dem, pts, 8, chunk_size=7)
    np.testing.assert_allclose(small.elevation_deg, m.elevation_deg, atol=1e-5)


def test_points_split_over_devices_give_the_one_device_result(monkeypatch):
    """With two host devices the points are dealt to them (an odd count: padded); the
    horizon equals the one-device result exactly."""
    dem, pts = _ridge_dem(), _west_points()[:-3]  # 97 points
    assert runtime.mesh() is not None and len(pts) % 2 == 1
    split = horizon.horizon_mask(dem, pts, 12)
    monkeypatch.setattr(runtime, "mesh", lambda *a, **k: None)
    one = horizon.horizon_mask(dem, pts, 12)
    np.testing.assert_array_equal(split.elevation_deg, one.elevation_deg)


def test_horizon_bad_input():
    dem = _ridge_dem()
    with pytest.raises(ConfigError, match="horizon_mask.sectors"):
        horizon.horizon_mask(dem, _west_points(), 2)
    with pytest.raises(ConfigError, match="horizon_mask.points"):
        horizon.horizon_mask(dem, np.zeros((3, 2)), 8)
    with pytest.raises(ConfigError, match="horizon_mask.dem"):
        horizon.horizon_mask(dem.z, _west_points(), 8)
    with pytest.raises(ConfigError, match="with_horizon: below_horizon"):
        illumination.with_horizon(np.ones((2, 3), np.int8), np.ones((2, 2), bool))
    for kw, word in ((dict(truth="mesh"), "ShadowConfig.truth"),
                     (dict(far_posting_m=0.0), "ShadowConfig.far_posting_m"),
                     (dict(horizon_sectors=3), "ShadowConfig.horizon_sectors")):
        with pytest.raises(ConfigError, match=word):
            illumination.ShadowConfig(**kw)


@functools.cache
def _tiny():
    from skylight_jax.scene.generate import SceneConfig, make_scene

    # rough terrain (1.5 m rms): at a 1 deg sun the ground beyond the box shadows ~1.4 % of
    # the cells (80.4 % lit with the whole scene, 81.8 % with the box only)
    sc = make_scene(SceneConfig.small(target_size=30.0, terrain_size=90.0, pit_radius=5.0,
                                      pit_depth=6.0, roughness_rms=1.5))
    grid, gt = truth.ground_truth(sc, voxel_size=0.5)
    return sc, grid, gt, build_bvh(sc.mesh.vertices, sc.mesh.faces)


def test_truth_variants_and_far_field_on_a_tiny_scene():
    """The whole-scene truth has no more light than the box-only one (and less at a low sun:
    terrain beyond the box shadows); the far field applied to the box-only truth moves it
    toward the whole-scene truth; a model (the ground-truth voxels) with the far field is
    closer to the whole-scene truth than without; `truth` picks the reference."""
    sc, grid, gt, bvh = _tiny()
    kw = dict(elevations_deg=(1.0, 4.0), azimuths_deg=(0.0, 90.0, 200.0),
              figure_elevation_deg=1.0, far_posting_m=2.0, horizon_sectors=36)
    states = np.where(gt, traversal.OCCUPIED, traversal.EMPTY).astype(np.uint8)
    out = illumination.evaluate_shadows(sc, bvh, grid, illumination.ShadowConfig(**kw),
                                        {"gt": states}, backend="jax")
    rec = out["record"]
    scene_lit = np.array(rec["truth_lit_share_by_occluders"]["scene"])
    box_lit = np.array(rec["truth_lit_share_by_occluders"]["box"])
    assert rec["truth"] == "scene" and rec["truth_lit_share"] == list(scene_lit)
    assert np.all(scene_lit <= box_lit) and scene_lit[0] < box_lit[0] - 0.005
    # The same numbers as the direct truth maps.
    frame = hazards.MapFrame.from_grid(grid)
    height, _ = hazards.surface_from_scene(sc, frame)
    pts = illumination.cell_points(height, frame, 1.0)
    e, a = np.meshgrid(kw["elevations_deg"], kw["azimuths_deg"], indexing="ij")
    suns = illumination.sun_direction(a.ravel(), e.ravel())
    whole = illumination.truth_shadow_map(bvh, pts, suns, backend="jax")
    np.testing.assert_allclose(scene_lit, (whole == LIT).reshape(2, 3, -1).mean(axis=(1, 2)))
    far = rec["far_field"]
    box_far = np.array(far["truth_box_lit_share"])
    assert np.all(box_far <= box_lit + 1e-12)
    assert np.all(np.abs(box_far - scene_lit) <= np.abs(box_lit - scene_lit) + 1e-12)
    assert np.abs(box_far - scene_lit)[0] < 0.5 * np.abs(box_lit - scene_lit)[0]
    near_gap = np.abs(np.array(rec["models"]["gt"]["unknown"]["lit_share"]) - scene_lit)
    far_gap = np.abs(np.array(far["models"]["gt"]["unknown"]["lit_share"]) - scene_lit)
    assert far_gap[0] < near_gap[0]
    assert "combined + far field" not in out["maps"] and set(out["maps"]) == {"truth", "gt"}
    # The box-only truth as the reference; no far field.
    box = illumination.evaluate_shadows(
        sc, bvh, grid, illumination.ShadowConfig(**{**kw, "truth": "box",
                                                    "far_posting_m": None}),
        {"gt": states}, backend="jax")["record"]
    assert box["truth_lit_share"] == list(box_lit) and box["far_field"] is None
    assert box["models"]["gt"]["unknown"]["accuracy"][0] > rec["models"]["gt"]["unknown"][
        "accuracy"][0]


def test_with_horizon_rule():
    m = np.array([[LIT, SHADOW, -1, LIT]], np.int8)
    below = np.array([[True, False, True, False]])
    np.testing.assert_array_equal(illumination.with_horizon(m, below),
                                  [[SHADOW, SHADOW, SHADOW, LIT]])
