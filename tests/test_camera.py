"""The lander camera: seeded albedo, photometry, 8-bit frames, both backends the same image."""

import math

import jax
import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import camera, sensors
from skylight_jax.terrain import illumination

SUN = illumination.sun_direction(180.0, 35.0)


@pytest.fixture(scope="module")
def world():
    scene = make_scene(SceneConfig.small(terrain_size=60.0, pit_radius=6.0, pit_depth=6.0,
                                         target_size=30.0))
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    return scene, bvh, camera.make_surface(scene, bvh)


def test_albedo_is_seeded_and_deterministic(world):
    scene, _, _ = world
    a = camera.surface_albedo(scene)
    b = camera.surface_albedo(scene)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (len(scene.mesh.vertices),) and a.dtype == np.float32
    assert 0.01 <= a.min() and a.max() <= 0.9 and a.std() > 0.01
    other = make_scene(SceneConfig.small(terrain_size=60.0, pit_radius=6.0, pit_depth=6.0,
                                         target_size=30.0, seed=1))
    assert not np.allclose(camera.surface_albedo(other)[:100], a[:100])
    flat = camera.surface_albedo(scene, camera.AlbedoConfig(contrast=0.0, ejecta_gain=0.0,
                                                            rock_gain=0.0))
    np.testing.assert_allclose(flat, 0.12, rtol=1e-6)


def test_photometric_functions():
    mu0, mu = np.float32(0.5), np.float32(0.8)
    lam = camera.reflectance("lambert", 0.1, mu0, mu, 0.3)
    ls = camera.reflectance("lommel_seeliger", 0.1, mu0, mu, 0.3)
    np.testing.assert_allclose(lam, 0.05, rtol=1e-6)
    np.testing.assert_allclose(ls, 0.1 * 2 * 0.5 / 1.3, rtol=1e-6)
    ell = float(camera.lunar_lambert_l(math.radians(30.0)))
    np.testing.assert_allclose(ell, 1 - 0.57 + 2.42e-4 * 900 - 1.46e-6 * 27000, rtol=1e-5)
    ll = camera.reflectance("lunar_lambert", 0.1, mu0, mu, math.radians(30.0))
    np.testing.assert_allclose(ll, ell * ls + (1 - ell) * lam, rtol=1e-5)
    assert float(camera.lunar_lambert_l(0.0)) == 1.0
    assert float(camera.reflectance("lunar_lambert", 0.1, -0.1, mu, 0.3)) == 0.0


def test_backends_give_the_same_image(world):
    _, bvh, surface = world
    cfg = camera.CameraConfig(resolution=24, fov_deg=30.0)
    poses = sensors.make_pose(np.array([[-12.0, 3.0, 25.0]]), 0.0, -70.0)
    a = camera.render_frames(bvh, surface, poses, cfg, SUN, backend="jax")
    b = camera.render_frames(bvh, surface, poses, cfg, SUN, backend="embree")
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-5)
    assert a.image.dtype == np.uint8 and a.image.shape == (1, 24, 24)
    assert a.image.max() > 100 and a.lit_fraction[0] > 0.5


def test_noise_is_seeded_and_sun_below_horizon_is_black(world):
    _, bvh, surface = world
    cfg = camera.CameraConfig(resolution=32, shot_noise=True, read_noise_e=20.0)
    pose = sensors.make_pose([0.0, 15.0, 40.0], 0.0, -90.0)
    a = camera.render_frames(bvh, surface, pose, cfg, SUN, jax.random.key(3), backend="embree")
    b = camera.render_frames(bvh, surface, pose, cfg, SUN, jax.random.key(3), backend="embree")
    c = camera.render_frames(bvh, surface, pose, cfg, SUN, jax.random.key(4), backend="embree")
    np.testing.assert_array_equal(a.image, b.image)
    assert np.any(a.image != c.image)
    dark = camera.render_frames(bvh, surface, pose, camera.CameraConfig(resolution=32),
                                [0.0, 0.0, -1.0], backend="embree")
    assert dark.image.max() == 0 and dark.lit_fraction[0] == 0.0


@pytest.mark.parametrize("kwargs, field", [
    (dict(photometry="phong"), "photometry"), (dict(resolution=4), "resolution"),
    (dict(fov_deg=0.0), "fov_deg"), (dict(exposure=-1.0), "exposure"),
    (dict(read_noise_e=-1.0), "read_noise_e"), (dict(shot_noise="yes"), "shot_noise"),
])
def test_bad_camera_settings_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"CameraConfig.{field}"):
        camera.CameraConfig(**kwargs)


def test_bad_render_inputs(world):
    _, bvh, surface = world
    pose = sensors.make_pose([0.0, 0.0, 40.0], 0.0, -90.0)
    with pytest.raises(ConfigError, match="render_frames.key"):
        camera.render_frames(bvh, surface, pose, camera.CameraConfig(shot_noise=True), SUN)
    with pytest.raises(ConfigError, match="render_frames.sun_dir"):
        camera.render_frames(bvh, surface, pose, camera.CameraConfig(), [0.0, 0.0, 0.0])


def test_camera_geometry_round_trips():
    pose = sensors.make_pose([1.0, 2.0, 30.0], 40.0, -60.0, 10.0)
    R, C = camera.world_to_camera(pose)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    back = camera.pose_from_camera(R, C)
    for x, y in zip(back, pose, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
    # K projects each pixel's ray (sensors.ray_directions) onto that pixel's centre.
    spec = sensors.CameraSpec(fov_deg=15.0, resolution=(6, 8))
    K = camera.intrinsics(15.0, spec.shape)
    d = np.asarray(sensors.ray_directions(pose, spec), np.float64) @ R.T
    uv = d[:, :2] / d[:, 2:] * K[0, 0] + K[:2, 2]
    cols, rows = np.meshgrid(np.arange(8), np.arange(6))
    np.testing.assert_allclose(uv, np.c_[cols.ravel(), rows.ravel()], atol=1e-3)
