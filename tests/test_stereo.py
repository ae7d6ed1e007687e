"""The rover's stereo pair: calibration, depth on a plane against the error model, disparity
against the ray caster, nothing in shadow, and bad input."""

import dataclasses
import types

import cv2
import numpy as np
import pytest
import trimesh

from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import camera, sensors, stereo
from skylight_jax.terrain import illumination

# Tiny pair: 160 px keeps each render to ~100 k rays.
CFG = stereo.StereoConfig(camera=dataclasses.replace(stereo.ROVER_STEREO_CAMERA,
                                                     resolution=160),
                          baseline_m=0.3, min_range_m=1.5, max_range_m=30.0,
                          max_sigma_m=None)


def _grid_mesh(half: float, spacing: float, extra=()):
    n = int(round(2 * half / spacing)) + 1
    x = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(x, x, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n, i + n + 1], 1), np.stack([i, i + n + 1, i + 1], 1)])
    verts, faces = [v], [f]
    for quad in extra:  # (4, 3) corners of a wall
        base = sum(len(a) for a in verts)
        verts.append(np.asarray(quad, float))
        faces.append(base + np.array([[0, 1, 2], [0, 2, 3]]))
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)


def _world(extra=()):
    """A textured plane z = 0 (40 m square, 0.5 m lattice) as a minimal scene."""
    mesh = _grid_mesh(20.0, 0.5, extra)
    scene = types.SimpleNamespace(
        mesh=mesh, craters=np.zeros((0, 3)), rocks=np.zeros((0, 3)),
        config=types.SimpleNamespace(seed=7, lattice_spacing=0.5))
    bvh = build_bvh(mesh.vertices, mesh.faces)
    return bvh, camera.make_surface(scene, bvh)


@pytest.fixture(scope="module")
def plane():
    return _world()


def _nadir(height):
    return sensors.make_pose(np.array([[0.0, 0.0, height]]), 0.0, -90.0)


def test_calibration_follows_opencv():
    cal = stereo.calibration(CFG)
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(cal.K1, cal.D1, cal.K2, cal.D2, cal.size,
                                                 cal.R, cal.T.reshape(3, 1), alpha=0)
    np.testing.assert_allclose(p1, cal.P1, atol=1e-6)
    np.testing.assert_allclose(p2, cal.P2, atol=1e-6)
    # Q maps a disparity to the depth f b / d, as OpenCV's does.
    disp = np.full((4, 4), 12.0, np.float32)
    z_ours = cv2.reprojectImageTo3D(disp, cal.Q)[..., 2]
    z_cv = cv2.reprojectImageTo3D(disp, q)[..., 2]
    np.testing.assert_allclose(z_ours, cal.focal_px * cal.baseline_m / 12.0, rtol=1e-5)
    np.testing.assert_allclose(np.abs(z_cv), np.abs(z_ours), rtol=1e-5)


def test_depth_on_plane_matches_error_model(plane):
    """A textured plane seen at nadir from 4 m and 8 m: the disparity error measured at 4 m
    predicts, through sigma_z = z**2 sigma_d / (f b), the depth error at 8 m (within 1.5 x);
    both are within 2 x of the default model's sigma_d."""
    bvh, surface = plane
    sun = illumination.sun_direction(135.0, 50.0)
    heights = (4.0, 8.0)
    heads = sensors.make_pose(np.array([[0.0, 0.0, h] for h in heights]), 0.0, -90.0)
    scan = stereo.scan_stereo(bvh, surface, heads, CFG, sun)
    fb = CFG.focal_px * CFG.baseline_m
    n = CFG.camera.spec.n_rays
    rms = []
    for i, h in enumerate(heights):
        valid = scan.valid[i * n:(i + 1) * n]
        assert valid.mean() > 0.5
        err = (h - scan.points[i * n:(i + 1) * n][valid, 2]) - h  # depth = height drop
        assert abs(float(np.median(err))) < 2 * float(stereo.depth_sigma(h, CFG))
        rms.append(float(np.sqrt(np.mean(err ** 2))))
        assert 0.5 <= rms[-1] / float(stereo.depth_sigma(h, CFG)) <= 2.0
    d = scan.disparity[0][np.isfinite(scan.disparity[0])]
    sigma_d = float(np.sqrt(np.mean((d - fb / heights[0]) ** 2)))
    predicted = heights[1] ** 2 * sigma_d / fb
    assert predicted / 1.5 <= rms[1] <= 1.5 * predicted, (rms, predicted)


def test_disparity_against_ray_caster_on_tiny_scene():
    scene = make_scene(SceneConfig.small(terrain_size=60.0, pit_radius=6.0, pit_depth=6.0,
                                         target_size=30.0))
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    surface = camera.make_surface(scene, bvh)
    z0 = float(np.max(scene.mesh.vertices[:, 2]))
    heads = sensors.make_pose(np.array([[-12.0, -12.0, z0 + 1.5]]), 45.0, -25.0)
    sun = illumination.sun_direction(200.0, 40.0)
    scan = stereo.scan_stereo(bvh, surface, heads, CFG, sun)
    truth, both = stereo.true_disparity(bvh, heads, scan.frames.depth, CFG)
    lit = scan.frames.radiance > 0
    textured = stereo.texture_mask(scan.frames.left, CFG)
    cols = CFG.camera.spec.shape[1]
    inside = np.arange(cols)[None, None, :] >= CFG.num_disparities
    sel = lit & textured & both & inside & (truth < CFG.num_disparities)
    assert sel.sum() > 2000
    close = np.abs(scan.disparity - truth) <= 1.0
    assert close[sel].mean() >= 0.85
    # Nothing matched where the ray caster says there is no surface.
    assert not np.isfinite(scan.disparity[~np.isfinite(scan.frames.depth)]).any()


def test_no_returns_in_shadow():
    # A wall 3 m high along x = 8.24 (out of view) and a sun 20 deg up in the east: its
    # shadow covers 8.24 - 3 / tan(20 deg) = 0 <= x <= 8.24, half of the view's footprint.
    x = 3.0 / np.tan(np.radians(20.0))
    wall = [[x, -20.0, 0.0], [x, 20.0, 0.0], [x, 20.0, 3.0], [x, -20.0, 3.0]]
    bvh, surface = _world([wall])
    sun = illumination.sun_direction(90.0, 20.0)
    heads = _nadir(6.0)
    scan = stereo.scan_stereo(bvh, surface, heads, CFG, sun)
    shadow = (scan.frames.radiance == 0).reshape(-1) & np.isfinite(
        scan.frames.depth.reshape(-1))
    assert 0.2 < shadow.mean() < 0.8
    assert scan.valid[~shadow].mean() > 0.5
    assert not scan.valid[shadow].any()
    assert np.all(scan.points[scan.valid, 0] < 0.3)


def test_returns_limited_where_the_error_model_allows():
    cfg = dataclasses.replace(CFG, max_sigma_m=0.5)
    fb = cfg.focal_px * cfg.baseline_m
    limit = cfg.range_limit_m
    assert limit == pytest.approx(np.sqrt(0.5 * fb / cfg.sigma_d_px))
    assert float(stereo.depth_sigma(limit, cfg)) == pytest.approx(0.5)
    rows, cols = cfg.camera.spec.shape
    heads = _nadir(50.0)
    for z, kept in ((0.9 * limit, True), (1.1 * limit, False), (1.2, False)):
        disp = np.full((1, rows, cols), fb / z, np.float32)
        o, p, v = stereo.points_from_disparity(heads, disp, cfg)
        assert v.all() == kept and v.any() == kept
        if kept:  # nadir: the depth is the height drop
            np.testing.assert_allclose(o[:, 2] - p[:, 2], z, rtol=1e-4)


@pytest.mark.parametrize("field, value", [("baseline_m", 0.0), ("baseline_m", -0.3),
                                          ("block_size", 4), ("mode", "bm"),
                                          ("max_range_m", 1.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field) as e:
        dataclasses.replace(CFG, **{field: value})
    assert "\n" not in str(e.value)
