"""Sensor models: pose conventions, ray bundles, scans against analytic references."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.sensing import sensors
from skylight_jax.sensing.sensors import LidarSpec, make_pose

SPEC = LidarSpec(fov_deg=30.0, resolution=16, max_range=60.0)


@pytest.fixture(scope="module")
def plane_bvh():
    """The plane z = 0 over [-100, 100]^2 (two triangles) plus a 2 m cube standing on it."""
    v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], float)
    plane = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    cube = trimesh.creation.box(extents=(2, 2, 2))
    cube.apply_translation((10, 0, 1))
    mesh = trimesh.util.concatenate([plane, cube])
    return build_bvh(mesh.vertices, mesh.faces)


def test_make_pose_broadcasts_and_converts_degrees():
    pose = make_pose(np.zeros((4, 3)), 90.0, np.array([-90.0, 0, 10, 20]))
    assert pose.position.shape == (4, 3) and pose.pan.shape == (4,) and pose.roll.shape == (4,)
    assert pose.position.dtype == jnp.float32
    np.testing.assert_allclose(pose.pan, math.pi / 2, rtol=1e-6)
    np.testing.assert_allclose(pose.tilt[0], -math.pi / 2, rtol=1e-6)
    grid = make_pose(np.zeros((2, 1, 3)), np.array([0.0, 45.0, 90.0]), 0.0)
    assert grid.pan.shape == (2, 3) and grid.position.shape == (2, 3, 3)
    with pytest.raises(ValueError, match="position"):
        make_pose(np.zeros(2), 0.0, 0.0)
    with pytest.raises(ValueError, match="broadcast"):
        make_pose(np.zeros((4, 3)), np.zeros(3), 0.0)


def test_pose_axes_follow_the_design_formulas():
    rng = np.random.default_rng(0)
    pan, tilt = rng.uniform(-np.pi, np.pi, 20), rng.uniform(-np.pi / 2, np.pi / 2, 20)
    pose = sensors.Pose(jnp.zeros((20, 3)), jnp.asarray(pan), jnp.asarray(tilt), jnp.zeros(20))
    f, r, u = (np.asarray(a) for a in sensors.pose_axes(pose))
    np.testing.assert_allclose(
        f,
        np.stack([np.cos(tilt) * np.cos(pan), np.cos(tilt) * np.sin(pan), np.sin(tilt)], 1),
        atol=1e-6,
    )
    np.testing.assert_allclose(r, np.stack([np.sin(pan), -np.cos(pan), 0 * pan], 1), atol=1e-6)
    np.testing.assert_allclose(u, np.cross(r, f), atol=1e-6)
    # Roll of 90 degrees turns the image right axis into the old up axis.
    rolled = pose._replace(roll=jnp.full(20, math.pi / 2))
    _, r2, u2 = (np.asarray(a) for a in sensors.pose_axes(rolled))
    np.testing.assert_allclose(r2, u, atol=1e-6)
    np.testing.assert_allclose(u2, -r, atol=1e-6)


def test_ray_directions_pixel_order_and_field_of_view():
    spec = sensors.CameraSpec(fov_deg=40.0, resolution=(6, 8))
    pose = make_pose([0.0, 0.0, 0.0], 0.0, 0.0)  # looking east, horizontal
    d = np.asarray(sensors.ray_directions(pose, spec))
    assert d.shape == (48, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    img = d.reshape(6, 8, 3)
    assert img[0, 4, 2] > img[5, 4, 2]  # row 0 at the top: looks higher
    assert img[3, 0, 1] > img[3, 7, 1]  # column 0 on the left: north when looking east
    # Pixel-centre tangents: the outermost columns sit half a pixel inside the FOV edge.
    half = math.tan(math.radians(20.0))
    x = img[..., 1] / img[..., 0]
    np.testing.assert_allclose(x[0, 0], half * (1 - 1 / 8), rtol=1e-5)
    z = img[..., 2] / img[..., 0]
    np.testing.assert_allclose(z[0, 0], half * 6 / 8 * (1 - 1 / 6), rtol=1e-5)
    # Batched poses give a leading axis, matching one-by-one calls.
    poses = make_pose(np.zeros((3, 3)), np.array([0.0, 30.0, 200.0]), np.array([0.0, -40, 10]))
    batched = np.asarray(sensors.ray_directions(poses, spec))
    for i in range(3):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i], poses)
        np.testing.assert_allclose(batched[i], sensors.ray_directions(one, spec), atol=1e-7)


def test_paper_defaults_and_validation():
    assert sensors.LANDER_LIDAR.fov_deg == 15 and sensors.LANDER_LIDAR.shape == (128, 128)
    assert sensors.LANDER_LIDAR.max_range == 1000
    assert sensors.ROVER_LIDAR.fov_deg == 45 and sensors.ROVER_LIDAR.max_range == 120
    assert sensors.LANDER_CAMERA.shape == (1944, 1944) and sensors.ROVER_CAMERA.n_rays == 10**6
    assert hash(sensors.ROVER_LIDAR) == hash(LidarSpec(45.0, 128, 120.0))
    bad = [
        (dict(fov_deg=0.0), "fov_deg"),
        (dict(fov_deg=180.0), "fov_deg"),
        (dict(resolution=0), "resolution"),
        (dict(resolution=(4, 4, 4)), "resolution"),
        (dict(max_range=-1.0), "max_range"),
        (dict(max_range=math.inf), "max_range"),
        (dict(range_noise_std=-0.1), "range_noise_std"),
        (dict(dropout=1.0), "dropout"),
    ]
    for kw, field in bad:
        args = dict(fov_deg=10.0, resolution=8, max_range=10.0) | kw
        with pytest.raises(ValueError, match=field):
            LidarSpec(**args)


def test_nadir_scan_of_a_plane_matches_analytic_ranges(plane_bvh):
    h = 20.0
    pose = make_pose([-30.0, 5.0, h], 17.0, -90.0)
    d = np.asarray(sensors.ray_directions(pose, SPEC))
    expected = h / -d[:, 2]
    for backend in ("jax", "embree"):
        s = sensors.scan(plane_bvh, pose, SPEC, backend=backend)
        assert s.valid.all()
        np.testing.assert_allclose(np.asarray(s.range), expected, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(s.points)[:, 2], 0.0, atol=1e-4)
        np.testing.assert_allclose(np.asarray(s.origins), np.broadcast_to([-30, 5, h], (256, 3)))


def test_invalid_rays_sky_and_beyond_range(plane_bvh):
    # Looking up: all sky. Looking far down the plane: the farthest returns exceed 60 m.
    up = sensors.scan(plane_bvh, make_pose([0.0, -50.0, 2.0], 90.0, 45.0), SPEC, backend="jax")
    assert not up.valid.any() and np.all(np.isinf(np.asarray(up.range)))
    np.testing.assert_array_equal(np.asarray(up.points), np.asarray(up.origins))
    pose = make_pose([-50.0, -50.0, 2.0], 90.0, -5.0)  # away from the cube
    s = sensors.scan(plane_bvh, pose, SPEC, backend="jax")
    d = np.asarray(sensors.ray_directions(pose, SPEC))
    true_range = np.where(d[:, 2] < 0, 2.0 / np.maximum(-d[:, 2], 1e-9), np.inf)
    clear = np.abs(true_range - 60.0) > 0.01  # float32 may round either way at the limit
    np.testing.assert_array_equal(np.asarray(s.valid)[clear], (true_range <= 60.0)[clear])
    assert 0 < s.valid.mean() < 1
    np.testing.assert_array_equal(np.asarray(s.points)[~s.valid], np.asarray(s.origins)[~s.valid])


def test_backends_give_the_same_scan(plane_bvh):
    pose = make_pose([2.0, 0.3, 1.5], 3.0, -12.0)  # looking at the cube
    a = sensors.scan(plane_bvh, pose, SPEC, backend="jax")
    b = sensors.scan(plane_bvh, pose, SPEC, backend="embree")
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    # Both backends use the same float32 formula; XLA's fused multiply-adds and, on the
    # plane's shared diagonal, a different (equally valid) triangle differ by ~1 ulp of the
    # 100 m vertex coordinates.
    np.testing.assert_allclose(np.asarray(a.range), np.asarray(b.range), rtol=1e-5)
    assert np.asarray(a.range)[np.asarray(a.valid)].min() < 8.0  # some rays hit the cube


def test_noise_and_dropout_use_the_key(plane_bvh):
    spec = LidarSpec(fov_deg=30.0, resolution=16, max_range=60.0, range_noise_std=0.1, dropout=0.2)
    pose = make_pose([0.0, 0.0, 20.0], 0.0, -90.0)
    clean = sensors.scan(plane_bvh, pose, SPEC, backend="jax")
    with pytest.raises(ValueError, match="key"):
        sensors.scan(plane_bvh, pose, spec, backend="jax")
    key = jax.random.key(3)
    a = sensors.scan(plane_bvh, pose, spec, key, backend="jax")
    b = sensors.scan(plane_bvh, pose, spec, key, backend="embree")
    c = sensors.scan(plane_bvh, pose, spec, jax.random.key(4), backend="jax")
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_allclose(np.asarray(a.range), np.asarray(b.range), rtol=1e-5)
    assert not np.array_equal(np.asarray(a.valid), np.asarray(c.valid))
    kept = np.asarray(a.valid)
    assert 0.1 < 1 - kept.mean() < 0.3
    err = np.asarray(a.range)[kept] - np.asarray(clean.range)[kept]
    assert 0.07 < err.std() < 0.13 and abs(err.mean()) < 0.03
    # Points move along their rays by the noisy range.
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(a.points - a.origins), axis=1)[kept],
        np.asarray(a.range)[kept],
        rtol=1e-5,
    )


def test_scan_many_vmap_and_loop_agree(plane_bvh):
    spec = LidarSpec(fov_deg=30.0, resolution=16, max_range=60.0, range_noise_std=0.05)
    poses = make_pose(
        np.array([[0.0, 0, 20], [5, 5, 3], [-20, 0, 2], [3, 0, 1.5]]),
        np.array([0.0, 45, 0, 0]),
        np.array([-90.0, -30, -10, -5]),
    )
    key = jax.random.key(0)
    keys = jax.random.split(key, 4)
    many = sensors.scan_many(plane_bvh, poses, spec, key, backend="jax")
    many_em = sensors.scan_many(plane_bvh, poses, spec, key, backend="embree")
    vmapped = jax.jit(jax.vmap(sensors.make_scanner(spec), in_axes=(None, 0, 0)))(
        plane_bvh, poses, keys
    )
    assert many.points.shape == (4, 256, 3)
    for i in range(4):
        pose = jax.tree_util.tree_map(lambda a, i=i: a[i], poses)
        one = sensors.scan(plane_bvh, pose, spec, keys[i], backend="jax")
        for other in (many, many_em, vmapped):
            np.testing.assert_array_equal(np.asarray(other.valid[i]), np.asarray(one.valid))
            np.testing.assert_allclose(np.asarray(other.range[i]), np.asarray(one.range), rtol=1e-5)


def test_scanner_vmaps_over_pointing_offsets(plane_bvh):
    """A whole batch of perturbed passes in one vmapped call (the sensitivity-sweep use)."""
    scan_fn = sensors.make_scanner(SPEC)
    base = make_pose([0.0, 0.0, 20.0], 0.0, -90.0)

    def mean_height(offset_deg):
        pose = base._replace(tilt=base.tilt + jnp.deg2rad(offset_deg))
        s = scan_fn(plane_bvh, pose)
        return jnp.sum(jnp.where(s.valid, s.points[:, 2], 0.0)) / jnp.sum(s.valid)

    heights = jax.jit(jax.vmap(mean_height))(jnp.array([0.0, 5.0, 10.0]))
    np.testing.assert_allclose(np.asarray(heights), 0.0, atol=1e-4)


def test_bad_scan_arguments(plane_bvh):
    pose = make_pose([0.0, 0.0, 20.0], 0.0, -90.0)
    with pytest.raises(ValueError, match="spec"):
        sensors.scan(plane_bvh, pose, sensors.ROVER_CAMERA)
    with pytest.raises(ValueError, match="pose"):
        sensors.scan(plane_bvh, (1, 2, 3), SPEC)
    with pytest.raises(ValueError, match="single pose"):
        sensors.scan(plane_bvh, make_pose(np.zeros((2, 3)), 0.0, 0.0), SPEC)
    with pytest.raises(ValueError, match="batch"):
        sensors.scan_many(plane_bvh, pose, SPEC)
    with pytest.raises(ValueError, match="backend"):
        sensors.scan(plane_bvh, pose, SPEC, backend="gpu")
