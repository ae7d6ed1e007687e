"""Lander flyover and naive rover coverage: geometry checked against independent references."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from skylight_jax.missions import trajectories
from skylight_jax.sensing import sensors


def _flat_scene(pit_radius=30.0, half=50.0):
    """A scene stand-in: flat ground at z = 0, the pit at the origin, a square target area."""
    return SimpleNamespace(
        pit_center=np.zeros(2), pit_radius=pit_radius, pit_depth=40.0,
        target_bounds=((-half, -half), (half, half)),
        terrain_height=lambda xy: np.zeros(np.shape(xy)[:-1]),
    )


def _segments_clear(p, q, c, r):
    d = q - p
    dd = np.sum(d * d, axis=1)
    s = np.clip(np.sum((c - p) * d, axis=1) / np.where(dd > 0, dd, 1), 0, 1)
    return np.linalg.norm(p + s[:, None] * d - c, axis=1) >= r * (1 - 1e-6)


def _seen_by(poses, spec, pts):
    """(n_pts,) bool: whether ground points (n, 3) fall inside some frame (pinhole test).

    An independent projection: camera axes from docs/DESIGN.md, image-plane tangents within
    +-tan(fov / 2), in front of the camera and within range.
    """
    pos = np.asarray(poses.position, np.float64)
    p, t = np.asarray(poses.pan, np.float64), np.asarray(poses.tilt, np.float64)
    f = np.stack([np.cos(t) * np.cos(p), np.cos(t) * np.sin(p), np.sin(t)], -1)
    r = np.stack([np.sin(p), -np.cos(p), np.zeros_like(p)], -1)
    u = np.cross(r, f)
    half = math.tan(math.radians(spec.fov_deg) / 2)
    seen = np.zeros(len(pts), bool)
    for i in range(len(pos)):
        v = pts - pos[i]
        z = v @ f[i]
        ok = (z > 0) & (np.abs(v @ r[i]) <= half * z) & (np.abs(v @ u[i]) <= half * z)
        seen |= ok & (np.linalg.norm(v, axis=1) <= spec.max_range)
    return seen


# ------------------------------------------------------------------------------------ lander


@pytest.mark.parametrize("heading", [0.0, 35.0])
def test_lander_never_looks_backward(heading):
    cfg = trajectories.LanderConfig(heading_deg=heading, frame_rate_hz=2.0)
    m = trajectories.lander_flyover(_flat_scene(), cfg)
    f, _, _ = sensors.pose_axes(m.poses)
    u = np.array([math.cos(math.radians(heading)), math.sin(math.radians(heading)), 0.0])
    along = np.asarray(f) @ u
    assert along.min() >= -1e-5
    np.testing.assert_allclose(np.asarray(f), m.boresight, atol=1e-5)
    # The schedule does use forward and sideways views (not all nadir).
    assert (along > 0.3).sum() > 10


def test_lander_trajectory_follows_the_glide_then_descends_vertically():
    cfg = trajectories.LanderConfig().resolved()
    assert (cfg.hover_altitude_m, cfg.final_altitude_m) == (60.0, 10.0)  # the derived values
    m = trajectories.lander_flyover(_flat_scene(), cfg)
    pos = np.asarray(m.poses.position, np.float64)
    glide = m.phase == trajectories.PHASE_GLIDE
    dt = np.diff(m.times_s)
    np.testing.assert_allclose(dt, 1.0 / cfg.frame_rate_hz, rtol=1e-6)
    vel = np.diff(pos, axis=0) / dt[:, None]
    both = glide[1:] & glide[:-1]
    np.testing.assert_allclose(vel[both, 0], cfg.along_track_speed_mps, rtol=1e-4)
    np.testing.assert_allclose(vel[both, 1], 0, atol=1e-4)
    np.testing.assert_allclose(vel[both, 2], -cfg.descent_speed_mps, rtol=1e-4)
    vert = ~glide
    assert vert.sum() >= 5
    np.testing.assert_allclose(pos[vert, :2] - m.landing_site[None, :2], 0, atol=1e-4)
    assert np.all(np.diff(pos[vert, 2]) < 0)
    # Scanning starts scan_start_m before the pit; the glide would reach the landing site
    # from start_altitude_m; the last frame is at final_altitude_m.
    assert pos[0, 0] == pytest.approx(-cfg.scan_start_m, abs=1e-3)
    s0 = cfg.landing_offset_m - (cfg.start_altitude_m - cfg.hover_altitude_m) * 7.5 / 3.5
    assert m.track[0, 0] == pytest.approx(s0) and m.track[0, 2] == pytest.approx(500.0)
    assert pos[-1, 2] >= cfg.final_altitude_m - 1e-3
    assert m.landing_site[0] == pytest.approx(cfg.landing_offset_m)


@pytest.mark.parametrize("aim_depth", [0.0, 20.0])
def test_lander_points_at_the_pit_and_the_landing_zone(aim_depth):
    scene = _flat_scene()
    m = trajectories.lander_flyover(scene, trajectories.LanderConfig(pit_aim_depth_m=aim_depth))
    pos = np.asarray(m.poses.position, np.float64)
    near_pit = np.hypot(*m.aims[:, :2].T) < 50
    near_landing = np.hypot(*(m.aims[:, :2] - m.landing_site[:2]).T) < 25
    assert np.all(near_pit | near_landing)
    assert near_pit.sum() >= 20 and near_landing.sum() >= 10
    in_pit = np.hypot(*m.aims[:, :2].T) < scene.pit_radius
    np.testing.assert_allclose(m.aims[in_pit, 2], -aim_depth)
    # Where the aim is ahead, the boresight points straight at it.
    to_aim = m.aims - pos
    ahead = to_aim[:, 0] >= 0
    unit = to_aim / np.linalg.norm(to_aim, axis=1, keepdims=True)
    np.testing.assert_allclose(m.boresight[ahead], unit[ahead], atol=1e-5)
    assert ahead.mean() > 0.8


@pytest.mark.parametrize("pattern", ["nadir", "raster_nadir"])
def test_nadir_patterns_look_down_over_the_pit_and_never_backward(pattern):
    scene = _flat_scene()
    base = trajectories.lander_flyover(scene, trajectories.LanderConfig(frame_rate_hz=2.0))
    m = trajectories.lander_flyover(scene, trajectories.LanderConfig(frame_rate_hz=2.0,
                                                             aim_pattern=pattern))
    pos = np.asarray(m.poses.position, np.float64)
    over = np.hypot(*pos[:, :2].T) < scene.pit_radius
    down = np.abs(m.boresight[:, 2] + 1) < 1e-5
    expect = over if pattern == "nadir" else over & (np.arange(len(over)) % 2 == 0)
    assert expect.sum() >= 4
    np.testing.assert_array_equal(down, expect)
    np.testing.assert_allclose(m.aims[expect, 2], -20.0)  # the pit aim depth below the lander
    assert m.boresight[:, 0].min() >= -1e-5  # heading 0: never backward
    # Every other frame keeps the raster's pointing; the trajectory is the same.
    np.testing.assert_allclose(m.boresight[~expect], base.boresight[~expect], atol=1e-6)
    np.testing.assert_array_equal(m.times_s, base.times_s)


def test_lander_config_validation():
    with pytest.raises(ValueError, match="LanderConfig.frame_rate_hz"):
        trajectories.LanderConfig(frame_rate_hz=0.0)
    with pytest.raises(ValueError, match=r"LanderConfig.hover_altitude_m must be in \(0, 500\]"):
        trajectories.LanderConfig(hover_altitude_m=600.0)
    with pytest.raises(ValueError, match=r"final_altitude_m must be in \[0, 5\]"):
        trajectories.LanderConfig(hover_altitude_m=5.0, final_altitude_m=8.0)


def test_lander_altitudes_are_derived_from_the_start_altitude():
    """A lower start never invalidates the untouched hover / final altitudes."""
    low = trajectories.LanderConfig(start_altitude_m=40.0)
    assert low.hover_altitude_m is None
    assert (low.resolved().hover_altitude_m, low.resolved().final_altitude_m) == (40.0, 10.0)
    lower = trajectories.LanderConfig(start_altitude_m=6.0).resolved()
    assert (lower.hover_altitude_m, lower.final_altitude_m) == (6.0, 6.0)
    m = trajectories.lander_flyover(_flat_scene(), low)
    assert len(m.times_s) == len(trajectories.lander_frame_times(low)[0]) > 0
    pos = np.asarray(m.poses.position, np.float64)
    assert pos[:, 2].max() <= 40.0 + 1e-3 and pos[-1, 2] >= 10.0 - 1e-3


def test_boresight_is_the_sensor_convention():
    m = trajectories.lander_flyover(_flat_scene(), trajectories.LanderConfig())
    f = np.asarray(sensors.pose_axes(m.poses)[0])
    np.testing.assert_array_equal(m.boresight, f.astype(np.float64))


def test_rover_footprint_refuses_unreachable_resolutions():
    spec = sensors.ROVER_LIDAR
    fov, delta = np.radians(45.0), np.radians(45.0) / 128
    lowest = 1.5 * delta / np.cos(fov) ** 2
    trajectories.rover_footprint(spec, 1.5, lowest * 1.01)
    with pytest.raises(ValueError, match="desired_resolution_m must be > "):
        trajectories.rover_footprint(spec, 1.5, lowest * 0.99)


# ------------------------------------------------------------------------------ naive rover


@pytest.fixture(scope="module")
def naive():
    scene = _flat_scene()
    cfg = trajectories.NaiveRoverConfig()
    m = trajectories.naive_rover_path(scene, sensors.ROVER_LIDAR, np.array([90.0, 0.0]), cfg)
    return scene, cfg, m


def test_footprint_rectangle_and_resolution_against_ray_directions():
    spec = sensors.ROVER_LIDAR
    fp = trajectories.rover_footprint(spec, 1.5, 0.5)
    pose = sensors.make_pose(np.array([0.0, 0.0, 1.5]), 90.0, math.degrees(fp.tilt))
    d = np.asarray(sensors.ray_directions(pose, spec), np.float64).reshape(128, 128, 3)
    ground = -1.5 / d[..., 2:3] * d  # rays meet z = 0 (all look down)
    centre_col = ground[:, 63:65, 1].mean(axis=1)
    # Top / bottom rows land near far_m / near_m (half a pixel inside the image edges).
    assert centre_col[0] == pytest.approx(fp.far_m, rel=0.05)
    assert centre_col[-1] == pytest.approx(fp.near_m, rel=0.05)
    # Along-range spacing of the top rows is at most the desired resolution, and close to
    # it (the top pixel centre sits half a pixel inside the edge the tilt was solved for).
    assert 0.75 * 0.5 <= centre_col[0] - centre_col[1] <= 0.5
    # The rectangle's corners are inside the image (pinhole projection).
    corners = np.array([[sx * fp.rect_width_m / 2, y, 0.0] for sx in (-1, 1)
                        for y in (fp.rect_near_m, fp.rect_near_m + fp.rect_length_m)])
    spec_r = sensors.LidarSpec(fov_deg=45.0 * 1.001, resolution=8, max_range=120.0)
    one = sensors.Pose(*(np.asarray(x)[None] for x in pose))
    assert _seen_by(one, spec_r, corners).all()


def test_naive_path_stays_out_of_the_keepout_zone(naive):
    scene, cfg, m = naive
    r_keep = scene.pit_radius + cfg.keepout_width_m
    assert np.all(_segments_clear(m.path[:-1], m.path[1:], np.zeros(2), r_keep))
    pos = np.asarray(m.poses.position)
    assert np.hypot(pos[:, 0], pos[:, 1]).min() >= r_keep
    np.testing.assert_allclose(m.stops[0, :2], [90.0, 0.0])
    from skylight_jax.terrain import paths

    assert m.path_length_m == pytest.approx(
        paths.route_length(m.stops, np.zeros(2), r_keep), rel=1e-6)
    assert paths.polyline_length(m.path) == pytest.approx(m.path_length_m, rel=1e-3)


def test_naive_path_covers_the_target_area_at_the_set_overlap(naive):
    scene, cfg, m = naive
    fp = m.footprint
    lane = m.kind == trajectories.FRAME_LANE
    pos = np.asarray(m.poses.position, np.float64)
    # Lane spacing and frame spacing respect the overlaps.
    xs = np.unique(np.round(pos[lane, 0], 6))
    assert np.diff(xs).max() <= fp.rect_width_m * (1 - cfg.overlap_between) + 1e-6
    for x in xs:
        ys = np.sort(pos[lane & (np.abs(pos[:, 0] - x) < 1e-6), 1])
        gaps = np.diff(ys)
        long = gaps > fp.rect_length_m * (1 - cfg.overlap_along) + 1e-4
        # Only jumps across the keep-out disk are longer than the frame step.
        mid = (ys[1:] + ys[:-1]) / 2
        assert np.all(np.hypot(x, mid[long]) < m.ring_radius_m)
    # Every ground point of the target area outside the keep-out disk is in some frame.
    g = np.arange(-49.75, 50, 0.5)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    r = np.hypot(*xy.T)
    r_keep = scene.pit_radius + cfg.keepout_width_m
    out = xy[r >= r_keep]
    seen = _seen_by(m.poses, sensors.ROVER_LIDAR, np.c_[out, np.zeros(len(out))])
    assert seen.mean() >= 0.995, f"outside keep-out: {seen.mean():.4f} covered"
    # The keep-out ring is covered too: its inner part (the rim) by the inward-looking
    # frames of the rim circle alone, its outer edge also by frames approaching it.
    ring = xy[(r < r_keep) & (r >= scene.pit_radius)]
    ring3 = np.c_[ring, np.zeros(len(ring))]
    assert _seen_by(m.poses, sensors.ROVER_LIDAR, ring3).mean() >= 0.995
    kinds = m.kind == trajectories.FRAME_RING
    ring_poses = sensors.Pose(*(np.asarray(x)[kinds] for x in m.poses))
    inner = np.hypot(*ring.T) < m.ring_radius_m - m.footprint.rect_near_m
    assert _seen_by(ring_poses, sensors.ROVER_LIDAR, ring3[inner]).mean() >= 0.995


def test_naive_far_wall_stops_cover_the_opposite_wall(naive):
    scene, cfg, m = naive
    wall = m.kind == trajectories.FRAME_FAR_WALL
    assert wall.sum() >= 3
    # Points on a cylindrical wall just below the rim, all around: each seen by a stop.
    ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    pts = np.c_[scene.pit_radius * np.cos(ang), scene.pit_radius * np.sin(ang),
                np.full(180, -2.0)]
    poses = sensors.Pose(*(np.asarray(x)[wall] for x in m.poses))
    assert _seen_by(poses, sensors.ROVER_LIDAR, pts).all()


def test_naive_config_validation():
    with pytest.raises(ValueError, match="NaiveRoverConfig.overlap_along"):
        trajectories.NaiveRoverConfig(overlap_along=1.5)
    with pytest.raises(ValueError, match="desired_resolution_m"):
        trajectories.naive_rover_path(_flat_scene(), sensors.ROVER_LIDAR, np.zeros(2),
                                  trajectories.NaiveRoverConfig(desired_resolution_m=0.001))


def test_far_wall_resolution_adds_subpixel_frames():
    scene = _flat_scene()
    spec = sensors.ROVER_LIDAR
    fine = trajectories.naive_rover_path(scene, spec, np.array([90.0, 0.0]),
                                     trajectories.NaiveRoverConfig(desired_resolution_m=0.2))
    coarse = trajectories.naive_rover_path(scene, spec, np.array([90.0, 0.0]))
    wall_f = np.flatnonzero(fine.kind == trajectories.FRAME_FAR_WALL)
    wall_c = np.flatnonzero(coarse.kind == trajectories.FRAME_FAR_WALL)
    pos = np.asarray(fine.poses.position)[wall_f]
    stops = np.unique(np.round(pos[:, :2], 4), axis=0)
    # Far wall ~67.5 m away: 67.5 m * (45 deg / 128) = 0.41 m > 0.2 m, so 3 x 3 frames a stop
    # (0.5 m desired: 1 frame).
    assert len(wall_f) == 9 * len(stops)
    assert len(wall_c) == len(np.unique(np.round(np.asarray(coarse.poses.position)[wall_c, :2],
                                                 4), axis=0))
    pans = np.asarray(fine.poses.pan)[wall_f[:9]]
    pitch = np.radians(45.0) / 128
    assert np.ptp(pans) < pitch and np.ptp(pans) > 0


def test_naive_lanes_along_x_stay_out_and_cover():
    scene = _flat_scene()
    cfg = trajectories.NaiveRoverConfig(lanes_along="x")
    m = trajectories.naive_rover_path(scene, sensors.ROVER_LIDAR, np.array([0.0, 90.0]), cfg)
    assert np.all(_segments_clear(m.path[:-1], m.path[1:], np.zeros(2), 37.5))
    g = np.arange(-49.5, 50, 1.0)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    out = xy[np.hypot(*xy.T) >= 37.5]
    assert _seen_by(m.poses, sensors.ROVER_LIDAR, np.c_[out, np.zeros(len(out))]).mean() >= 0.995


def test_small_pit_between_lanes_still_gets_its_rim_circle():
    scene = _flat_scene(pit_radius=0.3)
    cfg = trajectories.NaiveRoverConfig(keepout_width_m=0.2)
    first = trajectories.naive_rover_path(scene, sensors.ROVER_LIDAR, np.array([90.0, 0.0]), cfg)
    lane_x = np.asarray(first.poses.position)[first.kind == trajectories.FRAME_LANE, 0]
    lanes = np.unique(np.round(lane_x, 3))
    # Put the pit half-way between two lanes, so no lane meets its keep-out disk.
    mid = lanes[np.searchsorted(lanes, 0.0)] - np.diff(lanes).min() / 2
    scene.pit_center = np.array([mid, 0.0])
    m = trajectories.naive_rover_path(scene, sensors.ROVER_LIDAR, np.array([90.0, 0.0]), cfg)
    assert (m.kind == trajectories.FRAME_LANE_FILL).sum() == 0  # indeed no lane was split
    assert (m.kind == trajectories.FRAME_RING).sum() >= 64
    assert (m.kind == trajectories.FRAME_FAR_WALL).sum() >= 1
    assert np.all(_segments_clear(m.path[:-1], m.path[1:], scene.pit_center, 0.5))
