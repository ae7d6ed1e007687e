"""The mission clock (missions/clock.py): the times of the views summed against drive length
/ speed + stops + views, stops in driving order on a route that passes a point twice, the
lit share of a view against a box's exact shadow, views in darkness counted, the start
refused in darkness, and `illumination.sun_at` against `sun_track`."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from skylight_jax.core.errors import ConfigError
from skylight_jax.missions import clock
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.terrain import illumination

CFG = clock.ClockConfig(drive_speed_m_s=0.5, stop_s=10.0, slew_s=2.0, exposure_s=0.5,
                        lidar_frame_s=1.5)


def test_view_times_sum_to_drive_stops_and_views():
    path = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 40.0], [0.0, 40.0]])  # 100 m
    # three stops (2, 1 and 3 views), the last 10 m before the end of the route
    xy = np.array([[10.0, 0.0]] * 2 + [[30.0, 20.0]] + [[10.0, 40.0]] * 3)
    t = clock.view_times(CFG, path, xy)
    per_view = 2.0 + 0.5 + 1.5
    assert t.drive_m == pytest.approx(100.0)
    assert t.duration_s == pytest.approx(100.0 / 0.5 + 3 * 10.0 + 6 * per_view)
    assert (t.drive_s, t.stops_s, t.views_s) == pytest.approx((200.0, 30.0, 24.0))
    np.testing.assert_array_equal(t.stop, [0, 0, 1, 2, 2, 2])
    t0 = CFG.start_h * 3600.0
    s = np.array([10.0, 50.0, 90.0])  # arclength of the stops
    arrive = t0 + s / 0.5 + np.array([0.0, 1.0, 2.0]) * 10.0 + np.array([0, 2, 3]) * per_view
    np.testing.assert_allclose(t.arrive_s, arrive)
    # each view exposes after its stop's settling, the earlier views and its own slew
    np.testing.assert_allclose(t.t_s[:2], arrive[0] + 10.0 + np.array([0, 1]) * per_view + 2.0)
    assert np.all(np.diff(t.t_s) > 0)


def test_stops_follow_the_route_order():
    """A route out and back passes (10, 0) twice: the second visit's stop is timed on the way
    back, not on the way out."""
    path = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 0.0]])
    xy = np.array([[10.0, 0.0], [20.0, 0.0], [10.0, 0.0]])
    t = clock.view_times(CFG, path, xy)
    np.testing.assert_array_equal(t.stop, [0, 1, 2])
    gaps = np.diff(t.arrive_s) - 10.0 - 1 * CFG.per_view_s
    np.testing.assert_allclose(gaps, [10.0 / 0.5, 10.0 / 0.5])
    assert t.duration_s == pytest.approx(40.0 / 0.5 + 3 * 10.0 + 3 * CFG.per_view_s)
    empty = clock.view_times(CFG, path, np.zeros((0, 2)))
    assert empty.duration_s == pytest.approx(80.0) and len(empty.t_s) == 0


def _plane_with_box():
    plane = trimesh.creation.box(extents=(60.0, 60.0, 0.2))
    plane.apply_translation((0.0, 0.0, -0.1))
    box = trimesh.creation.box(extents=(2.0, 20.0, 4.0))
    box.apply_translation((5.0, 0.0, 2.0))  # x in [4, 6], y in [-10, 10], 4 m tall
    mesh = trimesh.util.concatenate([plane, box])
    return build_bvh(mesh.vertices, mesh.faces)


def test_view_light_against_a_box_shadow_and_darkness_counted():
    """Returns on the ground west of a 4 m wall with the sun in the east at 45 deg: those
    within 4 m of the wall are in its shadow (a quarter of a 16 m strip). A second view at
    night is counted dark with lit share 0; a view with no return has none."""
    bvh = _plane_with_box()
    x = np.linspace(-12.0 + 0.05, 4.0 - 0.05, 160)  # 16 m strip west of the wall
    y = np.linspace(-5.0, 5.0, 11)
    gx, gy = np.meshgrid(x, y)
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    r = len(pts)
    origins = pts + np.array([-3.0, 0.0, 2.0])
    scans = (np.concatenate([origins] * 3), np.concatenate([pts] * 3),
             np.concatenate([np.ones(r, bool), np.ones(r, bool), np.zeros(r, bool)]))
    suns = illumination.SunTrack(np.zeros(3), np.zeros(3), np.zeros(3),
                                 np.array([90.0, 90.0, 90.0]), np.array([45.0, -5.0, 30.0]))
    out = clock.view_light(bvh, scans, suns, points_per_view=r, floor=(8.0, 1.0))
    assert out["lit_share"][0] == pytest.approx(0.75, abs=0.01)
    assert out["lit_share"][1] == 0.0 and bool(out["dark"][1]) and not out["dark"][0]
    assert math.isnan(out["lit_share"][2]) and out["sampled"][2] == 0
    # the floor: returns within 8 m of the origin (x in (-8, 4)): 4 of its 12 m in shadow
    assert out["floor_lit_share"][0] == pytest.approx(8.0 / 12.0, abs=0.02)
    sub = clock.view_light(bvh, scans, suns, points_per_view=100)
    assert sub["sampled"][0] == 100 and sub["lit_share"][0] == pytest.approx(0.75, abs=0.05)


def test_mission_clock_counts_dark_views():
    """A start just before sunset: the later views are in darkness, counted, not dropped."""
    bvh = _plane_with_box()
    # lat 0, lon 0: sunset at hour angle 90 deg, t = 270 / 360 of a lunar day
    sunset_h = 0.75 * illumination.SYNODIC_MONTH_DAYS * 24.0
    cfg = dataclasses.replace(CFG, latitude_deg=0.0, longitude_deg=0.0,
                              start_h=sunset_h - 1.5, stop_s=3600.0)
    path = np.array([[-20.0, 0.0], [-10.0, 0.0]])
    xy = np.array([[-20.0, 0.0], [-10.0, 0.0]])
    pts = np.array([[-15.0, 1.0, 0.0], [-16.0, 2.0, 0.0]])
    scans = (np.concatenate([pts + 2.0] * 2), np.concatenate([pts] * 2), np.ones(4, bool))
    rec = clock.mission_clock(cfg, bvh, path, xy, scans)
    assert rec["views"] == 2 and rec["dark_views"] == 1
    assert rec["per_view"]["sun_elevation_deg"][0] > 0 > rec["per_view"]["sun_elevation_deg"][1]
    assert rec["per_view"]["lit_share"] == [1.0, 0.0]
    assert rec["duration_s"] == pytest.approx(10.0 / 0.5 + 2 * 3600.0 + 2 * cfg.per_view_s)


def test_clock_config_errors():
    with pytest.raises(ConfigError, match="ClockConfig.start_h must put the sun above"):
        clock.ClockConfig(start_h=0.0)  # local midnight-ish at the default site
    for kw, word in ((dict(drive_speed_m_s=0.0), "drive_speed_m_s"),
                     (dict(stop_s=-1.0), "stop_s"), (dict(points_per_view=0), "points_per_view"),
                     (dict(latitude_deg=91.0), "latitude_deg")):
        with pytest.raises(ConfigError, match=f"ClockConfig.{word}"):
            clock.ClockConfig(**kw)


def test_sun_at_is_sun_track_in_time_and_longitude():
    track = illumination.sun_track(-30.0, 50, season=0.2)
    at = illumination.sun_at(-30.0, track.t_days, season=0.2)
    for a, b in zip(track, at, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    # 90 deg of longitude east: the same sun a quarter of a lunar day earlier
    t = np.array([3.0, 11.0, 20.0])
    east = illumination.sun_at(10.0, t, longitude_deg=90.0, declination_deg=1.0)
    later = illumination.sun_at(10.0, t + illumination.SYNODIC_MONTH_DAYS / 4,
                                declination_deg=1.0)
    np.testing.assert_allclose(east.elevation_deg, later.elevation_deg, atol=1e-9)
    np.testing.assert_allclose(east.azimuth_deg, later.azimuth_deg, atol=1e-9)
    with pytest.raises(ConfigError, match="sun_at.longitude_deg"):
        illumination.sun_at(0.0, t, longitude_deg=400.0)


def test_waiting_for_the_floor_light():
    """The 'floor' (a 3 m disc) lies west of a 4 m wall with the morning sun in the east:
    taken as it comes it is mostly in the wall's shadow; the rule waits (in whole steps) until
    half of it is lit, and the duration grows by exactly the wait."""
    plane = trimesh.creation.box(extents=(60.0, 60.0, 0.2))
    plane.apply_translation((0.0, 0.0, -0.1))
    wall = trimesh.creation.box(extents=(2.0, 20.0, 4.0))
    wall.apply_translation((4.0, 0.0, 2.0))  # x in [3, 5]
    bvh = build_bvh(*(lambda m: (m.vertices, m.faces))(trimesh.util.concatenate([plane, wall])))
    g = np.linspace(-2.9, 2.9, 30)
    gx, gy = np.meshgrid(g, g)
    keep = np.hypot(gx, gy) < 2.9
    pts = np.stack([gx[keep], gy[keep], np.zeros(keep.sum())], axis=1)
    scans = (pts + np.array([-6.0, 0.0, 3.0]), pts, np.ones(len(pts), bool))
    cfg = dataclasses.replace(CFG, latitude_deg=0.0, longitude_deg=0.0, max_wait_h=200.0,
                              wait_step_h=4.0, floor_lit_min=0.5,
                              start_h=(180.0 - 60.0) / 360.0 * 708.73)  # sun ~30 deg, east
    rec = clock.mission_clock(cfg, bvh, np.array([[-6.0, 0.0], [-5.0, 0.0]]),
                              np.array([[-6.0, 0.0]]), scans, floor=(3.0, 1.0))
    w = rec["waiting"]
    assert rec["floor_lit_share"] < 0.5 <= w["floor_lit_share"]
    assert w["stops_waited"] == 1 and w["wait_s"] > 0
    assert (w["wait_s"] / 3600.0 / 4.0) == pytest.approx(round(w["wait_s"] / 3600.0 / 4.0))
    assert w["duration_s"] == pytest.approx(rec["duration_s"] + w["wait_s"])
    # one step less was not enough
    t_view = np.array(w["t_h"]) * 3600.0 - 4.0 * 3600.0
    before = clock.view_light(bvh, scans, cfg.sun(t_view), points_per_view=cfg.points_per_view,
                              floor=(3.0, 1.0))
    assert before["floor_lit"].sum() / before["floor_sampled"].sum() < 0.5
