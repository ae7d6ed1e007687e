"""Features, homographies, mosaics and the descent's poses against the true poses (tiny scene)."""

import math

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.localization import features
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import camera, sensors
from skylight_jax.terrain import illumination

# A wide field of view: with a narrow one a near-planar ground leaves the lateral position
# and the tilt nearly interchangeable (0.25 m at 30 deg with 0.2 px feature noise).
CAM = camera.CameraConfig(resolution=192, fov_deg=60.0)
SUN = illumination.sun_direction(180.0, 35.0)
M = 6  # frames of the synthetic descent


def _poses():
    """A short nadir-ish descent over the terrain east of the pit, overlapping frames."""
    x = np.linspace(18.0, 30.0, M)
    z = np.linspace(30.0, 24.0, M)
    pos = np.stack([x, np.full(M, 20.0), z], -1)
    return sensors.make_pose(pos, 0.0, np.linspace(-80.0, -88.0, M), np.linspace(0, 3.0, M))


@pytest.fixture(scope="module")
def world():
    scene = make_scene(SceneConfig.small())
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    surface = camera.make_surface(scene, bvh)
    poses = _poses()
    frames = camera.render_frames(bvh, surface, poses, CAM, SUN, backend="embree")
    feats = [features.detect(img) for img in frames.image]
    K = camera.intrinsics(CAM.fov_deg, CAM.spec.shape)
    return scene, bvh, surface, poses, frames, feats, K


def pose_at(poses, i):
    return sensors.Pose(*(np.asarray(x)[i] for x in poses))


def test_homography_matches_the_true_plane_homography(world):
    *_, poses, frames, feats, K = world
    for i in range(M - 1):
        st = features.pair_stats(feats[i], feats[i + 1], features.FeatureConfig(), K,
                                 pose_at(poses, i), pose_at(poses, i + 1), frames.depth[i],
                                 CAM.spec.shape)
        assert st.inliers >= 50, st
        assert st.reproj_px <= 1.0, st
        # Ground within ~1 m of a plane, seen from ~40 m: a few pixels of parallax at most.
        assert st.corner_px <= 5.0, st


def test_plane_homography_maps_plane_points():
    K = camera.intrinsics(20.0, (100, 100))
    p1 = sensors.make_pose([0.0, 0.0, 50.0], 0.0, -80.0)
    p2 = sensors.make_pose([5.0, 1.0, 45.0], 10.0, -85.0, 2.0)
    R1, C1 = camera.world_to_camera(p1)
    R2, C2 = camera.world_to_camera(p2)
    X = np.c_[np.random.default_rng(0).uniform(-5, 5, (20, 2)) + [8, 0], np.full(20, 2.0)]
    H = features.plane_homography(K, R1, C1, K, R2, C2, np.array([0, 0, 1.0]), 2.0)
    uv1, _ = features.project(K, R1, C1, X)
    uv2, _ = features.project(K, R2, C2, X)
    q = np.c_[uv1, np.ones(20)] @ H.T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], uv2, atol=1e-6)
    assert features.corner_error(H, H, (100, 100)) == 0.0


def test_mosaic_of_two_views_with_known_overlap():
    rng = np.random.default_rng(1)
    big = (rng.random((120, 200)) * 200 + 30).astype(np.uint8)
    big = np.repeat(np.repeat(big, 2, 0), 2, 1)  # (240, 400), blobs of 2 px
    a, b = big[:, :240], big[:, 160:]  # overlap of 80 columns, b shifted by 160
    fa, fb = features.detect(a), features.detect(b)
    ia, ib = features.match(fb, fa)
    fit = features.fit_homography(fb.xy[ia], fa.xy[ib])
    np.testing.assert_allclose(fit.H, [[1, 0, 160], [0, 1, 0], [0, 0, 1]], atol=0.05)
    canvas, count = features.mosaic([a, b], [np.eye(3), fit.H])
    assert abs(canvas.shape[0] - 240) <= 1 and abs(canvas.shape[1] - 400) <= 1
    assert (count == 2).sum() == pytest.approx(240 * 80, rel=0.03)
    assert np.mean(np.abs(canvas[:240, :400].astype(int) - big)) < 3.0


def test_trajectory_error_is_zero_without_anchor_errors(world):
    *_, poses, frames, feats, _ = world
    truth0 = pose_at(poses, 0)
    track = features.track_descent(frames.image, frames.depth, poses, truth0,
                                   fov_deg=CAM.fov_deg, features=feats)
    err = features.pose_errors(track, poses)
    assert list(track.status[1:]) == [features.STATUS.index("pnp")] * (M - 1)
    # Exact depths, noise-free images: only feature localization (~0.2 px rms) is left, and
    # the PnP optimum sits that far from the truth (measured 0.05 m, 0.16 deg at ~25 m range).
    assert err["position_m"].max() < 0.1, err
    assert err["attitude_deg"].max() < 0.3, err
    assert np.all(np.isfinite(track.C)) and np.all(track.inliers[1:] >= 50)


def test_anchor_error_and_landing_fix(world):
    *_, poses, frames, feats, _ = world
    R0, C0 = camera.world_to_camera(pose_at(poses, 0))
    off = camera.pose_from_camera(R0, C0 + np.array([0.3, -0.4, 0.0]))
    track = features.track_descent(frames.image, frames.depth, poses, off,
                                   fov_deg=CAM.fov_deg, features=feats)
    err = features.pose_errors(track, poses)
    np.testing.assert_allclose(err["position_m"], 0.5, atol=0.12)  # the offset carries along
    last = np.asarray(poses.position, np.float64)[-1]
    fixed = features.track_descent(frames.image, frames.depth, poses, off,
                                   fov_deg=CAM.fov_deg, features=feats, landing_fix=last)
    assert features.pose_errors(fixed, poses)["position_m"][-1] < 0.02


def test_featureless_and_non_overlapping_frames_fall_back(world):
    _, bvh, _, poses, frames, feats, _ = world
    images = frames.image.copy()
    images[2] = 0  # the sun below the horizon / a black frame
    depths = frames.depth.copy()
    track = features.track_descent(images, depths, poses, pose_at(poses, 0),
                                   fov_deg=CAM.fov_deg)
    dr = features.STATUS.index("dead_reckoning")
    assert track.status[2] == dr and features.REASONS[track.reason[2]] == "few_features"
    assert track.status[3] == features.STATUS.index("pnp")  # chained past the gap
    assert np.all(np.isfinite(track.C)) and np.all(np.isfinite(track.R))
    # A frame looking at the sky: no features, a reported fallback, a finite pose.
    sky = camera.render_frames(bvh, camera.make_surface(world[0], bvh),
                               sensors.make_pose([20.0, 20.0, 40.0], 0.0, 60.0), CAM, SUN,
                               backend="embree")
    assert sky.image.max() == 0
    # Frames that do not overlap: two views far apart.
    apart = sensors.make_pose(np.array([[-45.0, -45.0, 30.0], [45.0, 45.0, 30.0]]), 0.0, -90.0)
    fr = camera.render_frames(bvh, world[2], apart, CAM, SUN, backend="embree")
    t2 = features.track_descent(fr.image, fr.depth, apart, pose_at(apart, 0),
                                fov_deg=CAM.fov_deg)
    assert features.REASONS[t2.reason[1]] == "no_overlap" and t2.status[1] == dr
    np.testing.assert_allclose(t2.C[1], [45.0, 45.0, 30.0], atol=1e-4)  # dead reckoning
    uniform = np.full((64, 64), 128, np.uint8)
    assert len(features.detect(uniform).xy) == 0
    ia, _ = features.match(features.detect(uniform), feats[0])
    assert len(ia) == 0
    assert features.fit_homography(np.zeros((3, 2)), np.zeros((3, 2))).H is None


@pytest.mark.parametrize("kwargs, field", [
    (dict(detector="surf"), "detector"), (dict(ratio=0.0), "ratio"),
    (dict(min_inliers=2), "min_inliers"), (dict(ransac_px=-1.0), "ransac_px"),
])
def test_bad_feature_settings_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"FeatureConfig.{field}"):
        features.FeatureConfig(**kwargs)


def test_orb_and_bad_inputs(world):
    *_, frames, _, _ = world
    cfg = features.FeatureConfig(detector="orb")
    fa, fb = features.detect(frames.image[0], cfg), features.detect(frames.image[1], cfg)
    ia, ib = features.match(fa, fb, cfg)
    assert features.fit_homography(fa.xy[ia], fb.xy[ib], cfg).H is not None
    with pytest.raises(ConfigError, match="features.image"):
        features.detect(frames.image[0].astype(np.float32))
    with pytest.raises(ConfigError, match="track_descent.ranges"):
        features.track_descent(frames.image, frames.depth[:2], _poses(),
                               pose_at(_poses(), 0), fov_deg=30.0)
    assert math.isinf(features.corner_error(None, np.eye(3), (4, 4)))
