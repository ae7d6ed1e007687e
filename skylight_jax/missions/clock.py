"""A mission clock: when the rover takes each view, where the sun is then, and how much of
what the view saw was lit (issue 22, item 3).

The paper's rover plans are timeless: the sun stands still. Here the rover drives its route at
a constant speed, stops at each waypoint for a fixed time (settling, localization), and at
each stop takes its views one after another, each a pan-tilt slew, a camera exposure and a
LIDAR frame. `ClockConfig` holds those durations (assumptions, not the paper's) and the
start time; `view_times` turns a route into the time of every view, host numpy:

    arrive(stop k) = depart(stop k-1) + (s_k - s_{k-1}) / speed    (s: arclength on the route)
    view j of stop k exposes at arrive + stop_s + j * per_view + slew_s
    depart(stop k) = arrive + stop_s + views_k * per_view,  per_view = slew + exposure + lidar
    duration = route length / speed + stops * stop_s + views * per_view

(the drive after the last stop to the route's end included). The sun at each view comes from
`illumination.sun_at` (the analytic model of `illumination.sun_track` at the site's latitude
and longitude). `view_light` casts, from a sample of each view's LIDAR returns, a ray toward
that view's sun against the true mesh: the view's lit share of what it saw, and the same over
the returns on the pit floor. A view taken with the sun at or below the horizon is counted
(``dark_views``; its lit share is 0), never dropped.

Times are seconds inside, hours at the config edge (``start_h``), days for `sun_at`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from skylight_jax.core.checks import number
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.terrain import illumination

__all__ = ["ClockConfig", "ViewTimes", "view_times", "stops_of_frames", "view_light",
           "wait_for_floor", "mission_clock"]

_HOUR = 3600.0
_DAY = 86400.0
# The shadow ray of a return starts this far back toward the sensor (off the surface).
_LIFT_M = 0.05


@dataclasses.dataclass(frozen=True)
class ClockConfig:
    """The rover's clock (`mission_clock`; results.json ``clock``). Every duration is an
    assumption of this project (the paper has no clock).

    enabled: run the clock stage (a few seconds).
    drive_speed_m_s: m/s > 0 along the route (0.1: a small solar rover's careful pace).
    stop_s: seconds >= 0 at each stop before its views (settling, localization).
    slew_s, exposure_s, lidar_frame_s: seconds >= 0 per view: the pan-tilt slew to the view,
        the camera exposure, the LIDAR frame (taken one after another).
    start_h: hours since the epoch of `illumination.sun_at` (local midnight at longitude 0);
        the sun must be above the horizon there at the start (one lunar day is 708.7 h).
        Default 151.5 h: about 20 deg of morning sun at the default site.
    latitude_deg, longitude_deg: the site, degrees (default the Mare Tranquillitatis pit,
        8.3 N, 33.2 E).
    points_per_view: returns per view (an evenly spaced sample of its valid ones) whose
        shadow ray gives the view's lit share, an integer in [1, 1_000_000].
    max_wait_h, wait_step_h, floor_lit_min: the waiting rule (`wait_for_floor`), evaluated
        beside the views taken as they come: at a stop whose views see the pit floor while
        less than floor_lit_min (a fraction in [0, 1]) of the floor they see is lit, the
        rover waits, checking every wait_step_h hours (> 0), up to max_wait_h hours (>= 0;
        0: the rule is not evaluated).
    """

    enabled: bool = True
    drive_speed_m_s: float = 0.1
    stop_s: float = 30.0
    slew_s: float = 3.0
    exposure_s: float = 0.1
    lidar_frame_s: float = 1.0
    start_h: float = 151.5
    latitude_deg: float = 8.3
    longitude_deg: float = 33.2
    points_per_view: int = 2048
    max_wait_h: float = 96.0
    wait_step_h: float = 4.0
    floor_lit_min: float = 0.5

    def __post_init__(self):
        c = "ClockConfig"
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"{c}.enabled must be true or false, got {self.enabled!r}")
        number(c, "drive_speed_m_s", self.drive_speed_m_s, 0.0, 100.0, lo_open=True,
               unit="m/s")
        for name in ("stop_s", "slew_s", "exposure_s", "lidar_frame_s"):
            number(c, name, getattr(self, name), 0.0, 86400.0, unit="seconds")
        number(c, "latitude_deg", self.latitude_deg, -90.0, 90.0, unit="degrees")
        number(c, "longitude_deg", self.longitude_deg, -360.0, 360.0, unit="degrees")
        number(c, "points_per_view", self.points_per_view, 1, 1_000_000, integer=True)
        number(c, "max_wait_h", self.max_wait_h, 0.0, 1e4, unit="hours")
        number(c, "wait_step_h", self.wait_step_h, 0.0, 1e4, lo_open=True, unit="hours")
        number(c, "floor_lit_min", self.floor_lit_min, 0.0, 1.0, unit="(a fraction)")
        start = number(c, "start_h", self.start_h, 0.0, 1e6, unit="hours")
        el = float(self.sun(np.array([start * _HOUR])).elevation_deg[0])
        if el <= 0.0:
            raise ConfigError(f"{c}.start_h must put the sun above the horizon at latitude "
                              f"{self.latitude_deg:g}, longitude {self.longitude_deg:g} "
                              f"(elevation > 0 deg), got {start!r} h (elevation {el:.2f} deg)")

    @property
    def per_view_s(self) -> float:
        return float(self.slew_s + self.exposure_s + self.lidar_frame_s)

    def sun(self, t_s) -> illumination.SunTrack:
        """The sun at mission times t_s (n,) seconds since the epoch (`illumination.sun_at`)."""
        return illumination.sun_at(self.latitude_deg, np.asarray(t_s, np.float64) / _DAY,
                                   longitude_deg=self.longitude_deg)


class ViewTimes(NamedTuple):
    """The clock of one route: t_s (v,) float64 seconds since the epoch at each view's
    exposure; stop (v,) int the stop of each view; arrive_s, depart_s (k,) per stop; and the
    totals duration_s, drive_s, stops_s, views_s (seconds), drive_m (metres)."""

    t_s: np.ndarray
    stop: np.ndarray
    arrive_s: np.ndarray
    depart_s: np.ndarray
    duration_s: float
    drive_s: float
    stops_s: float
    views_s: float
    drive_m: float


def _arclength(path: np.ndarray, stops: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """(k,) metres along the polyline `path` (p, 2) to each stop (k, 2), in order: each stop
    is placed at the first point of the route, at or after the previous stop's, that passes
    within `tol` of it (a route may pass a point twice), else at the nearest such point."""
    if len(path) < 2:
        return np.zeros(len(stops))
    a, seg = path[:-1], np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    out = np.zeros(len(stops))
    prev = 0.0
    for k, q in enumerate(stops):
        t = np.clip(np.einsum("ij,ij->i", q - a, seg) / np.maximum(length ** 2, 1e-24), 0, 1)
        d = np.linalg.norm(a + t[:, None] * seg - q, axis=1)
        s = cum[:-1] + t * length
        ahead = s >= prev - 1e-9
        if not ahead.any():  # past the route's end: the end
            out[k] = prev = cum[-1]
            continue
        close = np.flatnonzero(ahead & (d <= tol))
        i = int(close[0]) if len(close) else int(np.flatnonzero(ahead)[np.argmin(d[ahead])])
        out[k] = prev = float(s[i])
    return out


def stops_of_frames(positions, tol: float = 1e-3) -> np.ndarray:
    """(v,) int: the stop of each view, views in driving order; consecutive views from the
    same position (within `tol` metres horizontally) share a stop. positions: (v, 2 or 3)."""
    p = np.asarray(positions, np.float64)[:, :2]
    if not len(p):
        return np.zeros(0, np.int64)
    moved = np.linalg.norm(np.diff(p, axis=0), axis=1) > tol
    return np.concatenate([[0], np.cumsum(moved)]).astype(np.int64)


def view_times(cfg: ClockConfig, path, view_xy) -> ViewTimes:
    """The time of every view of a route (module doc). Host.

    path: (p, 2) float metres, the driven route from its start. view_xy: (v, 2) float metres,
    the rover's position at each view, in driving order (consecutive views at one position
    are one stop). Returns ViewTimes.
    """
    path = np.asarray(path, np.float64).reshape(-1, 2)
    xy = np.asarray(view_xy, np.float64).reshape(-1, 2)
    stop = stops_of_frames(xy)
    n_stops = int(stop[-1]) + 1 if len(stop) else 0
    first = np.searchsorted(stop, np.arange(n_stops))
    s = _arclength(path, xy[first]) if n_stops else np.zeros(0)
    total_m = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if len(
        path) > 1 else 0.0
    v = cfg.drive_speed_m_s
    counts = np.bincount(stop, minlength=n_stops)
    arrive, depart = np.zeros(n_stops), np.zeros(n_stops)
    t, here = cfg.start_h * _HOUR, 0.0
    for k in range(n_stops):
        t += max(s[k] - here, 0.0) / v
        arrive[k] = t
        t += cfg.stop_s + counts[k] * cfg.per_view_s
        depart[k] = t
        here = s[k]
    t += max(total_m - here, 0.0) / v
    j = np.arange(len(stop)) - first[stop] if len(stop) else np.zeros(0, np.int64)
    t_view = (arrive[stop] + cfg.stop_s + j * cfg.per_view_s + cfg.slew_s) if len(
        stop) else np.zeros(0)
    return ViewTimes(t_view, stop, arrive, depart, float(t - cfg.start_h * _HOUR),
                     max(total_m, float(s[-1]) if n_stops else 0.0) / v,
                     n_stops * cfg.stop_s, len(stop) * cfg.per_view_s,
                     max(total_m, float(s[-1]) if n_stops else 0.0))


class _Returns(NamedTuple):
    """The returns sampled from v views for the light test."""

    owner: np.ndarray  # (n,) int64 the view of each sampled return
    start: np.ndarray  # (n, 3) float32 shadow-ray origins (5 cm back toward the sensor)
    on_floor: np.ndarray  # (n,) bool
    v: int


def _sample_returns(scans, v: int, points_per_view: int, floor, floor_only: bool) -> _Returns:
    o, p, ok = (np.asarray(x) for x in scans)
    r = len(p) // max(v, 1)
    if r * v != len(p):
        raise ConfigError(f"view_light: {len(p)} rays do not split into {v} views")
    picks = []
    for k in range(v):
        idx = k * r + np.flatnonzero(ok[k * r:(k + 1) * r])
        if len(idx) > points_per_view:
            idx = idx[np.linspace(0, len(idx) - 1, points_per_view).round().astype(np.int64)]
        picks.append(idx)
    owner = np.concatenate([np.full(len(x), k) for k, x in enumerate(picks)] or [[]])
    owner = owner.astype(np.int64)
    idx = np.concatenate(picks or [np.zeros(0, np.int64)]).astype(np.int64)
    pts = p[idx].astype(np.float64)
    on_floor = np.zeros(len(idx), bool)
    if floor is not None:
        on_floor = (np.hypot(pts[:, 0], pts[:, 1]) < floor[0]) & (pts[:, 2] < floor[1])
        if floor_only:
            idx, owner, pts, on_floor = (a[on_floor] for a in (idx, owner, pts, on_floor))
    back = o[idx].astype(np.float64) - pts
    back /= np.maximum(np.linalg.norm(back, axis=1, keepdims=True), 1e-12)
    return _Returns(owner, (pts + _LIFT_M * back).astype(np.float32), on_floor, v)


def _lit(bvh, ret: _Returns, suns: list[illumination.SunTrack], backend: str) -> np.ndarray:
    """(len(suns), n) bool: each sampled return lit under each of the sun tracks (v samples
    each, one per view), all cast in one call; nothing is lit where its view's sun is at or
    below the horizon."""
    n = len(ret.owner)
    lit = np.zeros((len(suns), n), bool)
    day = np.stack([np.asarray(s.elevation_deg, np.float64) > 0.0 for s in suns])  # (s, v)
    day_ray = day[:, ret.owner]  # (s, n)
    if not np.any(day_ray):
        return lit
    sd = np.zeros((len(suns), ret.v, 3), np.float32)
    for i, s in enumerate(suns):
        el = np.asarray(s.elevation_deg, np.float64)
        if np.any(day[i]):
            sd[i, day[i]] = illumination.sun_direction(np.asarray(s.azimuth_deg)[day[i]],
                                                       el[day[i]]).reshape(-1, 3)
    which, ray = np.nonzero(day_ray)
    hits = caster.cast_rays(bvh, ret.start[ray], sd[which, ret.owner[ray]], backend=backend)
    lit[which, ray] = ~np.isfinite(np.asarray(hits.t))
    return lit


def view_light(bvh, scans, suns: illumination.SunTrack, *, points_per_view: int,
               floor=None, floor_only: bool = False, backend: str = "auto") -> dict:
    """Each view's lit share of what it saw, at its own sun. Host.

    bvh: the true mesh's `Bvh` / `LazyBvh`. scans: (origins (v*r, 3), points (v*r, 3),
    valid (v*r,)) of the v views, r rays each, views in order. suns: a SunTrack of v samples
    (one per view). points_per_view: the returns sampled per view (evenly spaced among its
    valid ones); each casts one ray toward the view's sun from ``5 cm`` back toward the
    sensor. floor: (xy radius metres, z metres below which) of the pit floor, or None.
    floor_only: cast the floor's returns only (the other counts are then of those).
    Returns (v,) arrays: "lit_share" (of the sampled returns; nan: no return; 0 in
    darkness), "sampled", "floor_sampled", "floor_lit" (counts), "floor_lit_share" (nan: none
    on the floor), "dark" (bool: the sun at or below the horizon).
    """
    el = np.asarray(suns.elevation_deg, np.float64)
    ret = _sample_returns(scans, len(el), points_per_view, floor, floor_only)
    return _light_counts(ret, _lit(bvh, ret, [suns], backend)[0], el <= 0.0)


def _light_counts(ret: _Returns, lit: np.ndarray, dark: np.ndarray) -> dict:
    def count(mask):
        return np.bincount(ret.owner[mask], minlength=ret.v)

    n, n_lit = count(np.ones(len(ret.owner), bool)), count(lit)
    nf, nf_lit = count(ret.on_floor), count(ret.on_floor & lit)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"lit_share": np.where(n > 0, n_lit / n, np.nan), "sampled": n,
                "floor_sampled": nf, "floor_lit": nf_lit,
                "floor_lit_share": np.where(nf > 0, nf_lit / nf, np.nan), "dark": dark}


def _best_wait(shares: np.ndarray, floor_lit_min: float) -> int:
    """The option taken: the first share reaching floor_lit_min, else the first largest."""
    reach = np.flatnonzero(shares >= floor_lit_min)
    return int(reach[0]) if len(reach) else int(np.argmax(shares))


def wait_for_floor(cfg: ClockConfig, bvh, scans, times: ViewTimes, floor, *,
                   sees_floor=None, backend: str = "auto") -> dict:
    """The waiting rule: wait at a stop until the pit floor its views see is lit. Host.

    Stops are taken in the route's order. At a stop whose views see the floor (sampled floor
    returns, `view_light`), the floor's lit share over them is evaluated at the views' times
    plus the waits so far plus w = 0, wait_step_h, ... up to max_wait_h (every w in one
    cast); the rover waits the first w at which the share reaches floor_lit_min, else the
    earliest w of the largest share (no wait when waiting gains nothing). Every later view
    is delayed by the waits before it. The light is the true mesh's (`view_light`): an
    oracle of the light, as a planner would predict it from a good model and the ephemeris.
    scans: the views' (origins, points, valid); times: `view_times` of the route.
    sees_floor: optional (v,) bool, the views with floor returns (others are not cast).
    Returns {"t_s": (v,) float the views' times with the waits, "waits_s": (k,) per stop,
    "floor_lit": (v,), "floor_sampled": (v,) counts at those times}.
    """
    o, p, ok = (np.asarray(x) for x in scans)
    v = len(times.t_s)
    r = len(p) // max(v, 1)
    n_stops = len(times.arrive_s)
    waits = np.zeros(n_stops)
    lit, sampled = np.zeros(v, np.int64), np.zeros(v, np.int64)
    step, top = cfg.wait_step_h * _HOUR, cfg.max_wait_h * _HOUR
    options = np.arange(0.0, top + 0.5 * step, step) if top > 0 else np.zeros(1)
    delay = 0.0
    for k in range(n_stops):
        views = np.flatnonzero(times.stop == k)
        a, b = int(views[0]), int(views[-1]) + 1
        if sees_floor is not None and not np.any(sees_floor[a:b]):
            continue
        part = (o[a * r:b * r], p[a * r:b * r], ok[a * r:b * r])
        ret = _sample_returns(part, b - a, cfg.points_per_view, floor, True)
        if len(ret.owner) == 0:
            continue  # no floor return: nothing to wait for
        suns = [cfg.sun(times.t_s[a:b] + delay + w) for w in options]
        lit_all = _lit(bvh, ret, suns, backend)  # (options, n)
        pick = _best_wait(lit_all.sum(axis=1) / len(ret.owner), cfg.floor_lit_min)
        got = _light_counts(ret, lit_all[pick],
                            np.asarray(suns[pick].elevation_deg, np.float64) <= 0.0)
        waits[k] = options[pick]
        delay += options[pick]
        lit[a:b], sampled[a:b] = got["floor_lit"], got["floor_sampled"]
    return {"t_s": times.t_s + np.repeat(np.cumsum(waits), np.bincount(times.stop,
                                                                       minlength=n_stops)),
            "waits_s": waits, "floor_lit": lit, "floor_sampled": sampled}


def mission_clock(cfg: ClockConfig, bvh, path, poses_xy, scans, *, floor=None,
                  backend: str = "auto") -> dict:
    """The clock of one rover route and the light of its views: JSON-ready (results.json
    ``clock.<scenario>``).

    path: (p, 2) the route; poses_xy: (v, 2) each view's position in order; scans: the
    views' (origins, points, valid) (`view_light`); floor: as `view_light`.
    """
    times = view_times(cfg, path, poses_xy)
    sun = cfg.sun(times.t_s)
    light = view_light(bvh, scans, sun, points_per_view=cfg.points_per_view, floor=floor,
                       backend=backend)

    def js(a):
        return [None if not np.isfinite(x) else float(x) for x in np.asarray(a, np.float64)]

    def ratio(num, den):
        return None if den == 0 else float(num / den)

    lit = light["lit_share"]
    waiting = None
    if cfg.max_wait_h > 0 and floor is not None and len(times.t_s):
        w = wait_for_floor(cfg, bvh, scans, times, floor,
                           sees_floor=light["floor_sampled"] > 0, backend=backend)
        waiting = {"rule": f"wait at a stop (every {cfg.wait_step_h:g} h, up to "
                           f"{cfg.max_wait_h:g} h) until >= {cfg.floor_lit_min:g} of the pit "
                           f"floor its views see is lit",
                   "duration_s": times.duration_s + float(w["waits_s"].sum()),
                   "wait_s": float(w["waits_s"].sum()),
                   "stops_waited": int(np.sum(w["waits_s"] > 0)),
                   "floor_lit_share": ratio(w["floor_lit"].sum(), w["floor_sampled"].sum()),
                   "t_h": js(w["t_s"] / _HOUR)}
    return {
        "duration_s": times.duration_s, "duration_h": times.duration_s / _HOUR,
        "drive_s": times.drive_s, "stops_s": times.stops_s, "views_s": times.views_s,
        "drive_m": times.drive_m, "stops": int(len(times.arrive_s)),
        "views": int(len(times.t_s)), "start_h": float(cfg.start_h),
        "end_h": float(cfg.start_h + times.duration_s / _HOUR),
        "dark_views": int(np.sum(light["dark"])),
        "mean_lit_share": None if not np.any(np.isfinite(lit)) else float(np.nanmean(lit)),
        "views_seeing_floor": int(np.sum(light["floor_sampled"] > 0)),
        "floor_lit_share": ratio(light["floor_lit"].sum(), light["floor_sampled"].sum()),
        "per_view": {"t_h": js(times.t_s / _HOUR), "stop": times.stop.tolist(),
                     "sun_azimuth_deg": js(sun.azimuth_deg),
                     "sun_elevation_deg": js(sun.elevation_deg),
                     "lit_share": js(lit), "floor_lit_share": js(light["floor_lit_share"])},
        "waiting": waiting,
    }
