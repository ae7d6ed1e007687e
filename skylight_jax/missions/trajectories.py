"""Mission geometry: the lander's flyover and the rover's naive full-coverage path.

Paper section 4.3 (lander) and section 4.4 (naive rover). Both are host-side (numpy) builders
of pose schedules: they run once per scenario, have data-dependent lengths (a path has as
many frames as the area needs) and feed the jitted scanners in `sensors`.

Frame: x east, y north, z up, metres; angles in radians inside, degrees in config fields
named ``*_deg``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from skylight_jax.core.checks import DerivedDefaults, choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.sensing import sensors
from skylight_jax.terrain import paths

__all__ = [
    "LanderConfig",
    "LanderMission",
    "lander_flyover",
    "lander_frame_times",
    "lander_pass_altitude",
    "lander_design",
    "lander_delta_v",
    "AIM_PATTERNS",
    "LUNAR_G",
    "G0",
    "DEFAULT_ISP_S",
    "NaiveRoverConfig",
    "NaiveRoverMission",
    "RoverFootprint",
    "rover_footprint",
    "naive_rover_path",
    "PHASE_GLIDE",
    "PHASE_VERTICAL",
    "FRAME_LANE",
    "FRAME_LANE_FILL",
    "FRAME_RING",
    "FRAME_FAR_WALL",
]

PHASE_GLIDE = 0
PHASE_VERTICAL = 1
FRAME_LANE = 0
FRAME_LANE_FILL = 1
FRAME_RING = 2
FRAME_FAR_WALL = 3

# Pointing schedules of the lander (`LanderConfig.aim_pattern`).
AIM_PATTERNS = ("raster", "nadir", "raster_nadir")
LUNAR_G = 1.62  # m/s^2, lunar surface gravity (the paper's constant-velocity descent)
G0 = 9.80665  # m/s^2, standard gravity of the rocket equation's Isp
DEFAULT_ISP_S = 320.0  # s, a storable bipropellant lander engine (assumption)


def _pose(position, pan, tilt):
    """A `sensors.Pose` (radians) from numpy arrays."""
    pan = np.asarray(pan, np.float32)
    return sensors.Pose(jnp.asarray(position, jnp.float32), jnp.asarray(pan),
                        jnp.asarray(tilt, jnp.float32), jnp.zeros_like(jnp.asarray(pan)))


# --------------------------------------------------------------------------------------------
# Lander


@dataclasses.dataclass(frozen=True)
class LanderConfig(DerivedDefaults):
    """Lander flyover: trajectory, pointing schedule and frame rate.

    The paper fixes the glide (section 4.3: ~7.5 m/s along track, ~3.5 m/s down), the
    straight ground track across the pit centre, the final vertical descent and the
    no-backward-views rule. It leaves open, and these defaults assume:

    start_altitude_m: 500 m above the landing site (section 3.2: "the final 500 m of
        descent" is the part of interest).
    heading_deg: ground track direction, degrees counter-clockwise from +x (east).
    landing_offset_m: the landing site lies this far beyond the pit centre along track, so
        the lander does not land inside the 100 m target area being modelled.
    hover_altitude_m: altitude above the landing site at which the lander zeros its forward
        velocity (it then descends vertically, section 4.3); with the glide slope this puts
        the lander about 100 m above the pit as it passes it. None (the default): 60 m, or
        start_altitude_m if that is lower.
    scan_start_m: scanning starts this far (along track) before the pit centre; further out
        the pit is seen at long range and grazing incidence.
    final_altitude_m: the last frame is taken at this altitude during the vertical descent
        (plume and dust hide the ground below it). None (the default): 10 m, or the hover
        altitude if that is lower.
    frame_rate_hz: lidar/camera frames per second (flash lidars run at 1-30 Hz; 1 Hz keeps
        the data volume of a real descent).
    raster_n, raster_half_width_m: an n x n raster of aim points spanning +-half width around
        the pit centre (covers the pit and the 100 m target area).
    landing_raster_n, landing_half_width_m: the same over the landing zone.
    pit_aim_depth_m: aim points inside the pit rim are put this far below the rim (the
        lander knows the pit's depth roughly from orbital images), so views of the pit
        centre on its floor and lower walls rather than on the rim plane (assumption: half
        the 40 m depth; +1 % lander coverage over aiming at the rim plane).
    aim_pattern: how frames are pointed. "raster" (the default, the paper's): frame k aims at
        the k-th (cyclically) of the aim points that lie ahead of the lander (along track); if
        the boresight would still point backward it is projected onto the cross-track plane,
        so no view ever looks backward (section 4.3). "nadir": the same, except that frames
        taken while the lander's ground position is over the pit (within the pit radius of
        its centre) look straight down, at the pit floor (a nadir view is neither forward nor
        backward: within the paper's "forward and to the sides" rule). "raster_nadir": over
        the pit, even frames look straight down and odd frames follow the raster.
    """

    start_altitude_m: float = 500.0  # section 3.2
    along_track_speed_mps: float = 7.5  # section 4.3
    descent_speed_mps: float = 3.5  # section 4.3
    heading_deg: float = 0.0
    landing_offset_m: float = 90.0
    hover_altitude_m: float | None = None  # derived: 60 m, at most start_altitude_m
    scan_start_m: float = 300.0
    final_altitude_m: float | None = None  # derived: 10 m, at most the hover altitude
    frame_rate_hz: float = 1.0
    raster_n: int = 3
    raster_half_width_m: float = 35.0
    landing_raster_n: int = 2
    landing_half_width_m: float = 15.0
    pit_aim_depth_m: float = 20.0
    aim_pattern: str = "raster"  # section 4.3 (forward and to the sides)

    def __post_init__(self):
        c = "LanderConfig"
        m = "metres"
        number(c, "pit_aim_depth_m", self.pit_aim_depth_m, 0.0, unit=m)
        start = number(c, "start_altitude_m", self.start_altitude_m, 0.0, lo_open=True, unit=m)
        number(c, "along_track_speed_mps", self.along_track_speed_mps, 0.0, lo_open=True,
               unit="m/s")
        number(c, "descent_speed_mps", self.descent_speed_mps, 0.0, lo_open=True, unit="m/s")
        number(c, "heading_deg", self.heading_deg, -360.0, 360.0, unit="degrees")
        number(c, "landing_offset_m", self.landing_offset_m, 0.0, unit=m)
        derived = {}
        hover = self.hover_altitude_m
        if hover is None:
            hover = derived["hover_altitude_m"] = min(60.0, start)
        else:
            number(c, "hover_altitude_m", hover, 0.0, start, lo_open=True,
                   unit="metres (start_altitude_m)")
        if self.final_altitude_m is None:
            derived["final_altitude_m"] = min(10.0, hover)
        else:
            number(c, "final_altitude_m", self.final_altitude_m, 0.0, hover,
                   unit="metres (hover_altitude_m)")
        self._set_derived(derived)
        number(c, "scan_start_m", self.scan_start_m, 0.0, unit=m)
        number(c, "frame_rate_hz", self.frame_rate_hz, 0.0, 1000.0, lo_open=True, unit="Hz")
        number(c, "raster_n", self.raster_n, 1, integer=True)
        number(c, "raster_half_width_m", self.raster_half_width_m, 0.0, unit=m)
        number(c, "landing_raster_n", self.landing_raster_n, 0, integer=True)
        number(c, "landing_half_width_m", self.landing_half_width_m, 0.0, unit=m)
        choice(c, "aim_pattern", self.aim_pattern, AIM_PATTERNS)


class LanderMission(NamedTuple):
    """The lander's frames (host arrays; `poses` is a `sensors.Pose` of shape (m,)).

    poses: sensor poses, radians. times_s: (m,) seconds since the trajectory start.
    phase: (m,) int32, PHASE_GLIDE or PHASE_VERTICAL. aims: (m, 3) aim points, metres.
    boresight: (m, 3) unit boresights. track: (k, 3) the trajectory vertices (start, end of
    the glide, touchdown), metres. landing_site: (3,) on the ground, metres.
    heading: (2,) unit along-track direction.
    """

    poses: object
    times_s: np.ndarray
    phase: np.ndarray
    aims: np.ndarray
    boresight: np.ndarray
    track: np.ndarray
    landing_site: np.ndarray
    heading: np.ndarray


def _raster(center, half, n):
    if n <= 0:
        return np.zeros((0, 2))
    off = np.linspace(-half, half, n) if n > 1 else np.zeros(1)
    gx, gy = np.meshgrid(off, off, indexing="ij")
    # Serpentine order so consecutive aims are neighbours.
    gy[1::2] = gy[1::2, ::-1]
    return np.asarray(center, np.float64)[:2] + np.stack([gx, gy], -1).reshape(-1, 2)


def lander_frame_times(cfg: LanderConfig) -> tuple[np.ndarray, float]:
    """The lander's frame times: ((m,) seconds since the trajectory start, glide duration s).

    The schedule depends on the config alone (not on the scene), so the number of frames is
    known before a scene is built (`resources.estimate` uses it).
    """
    cfg = cfg.resolved()
    v, w = cfg.along_track_speed_mps, cfg.descent_speed_mps
    glide_time = (cfg.start_altitude_m - cfg.hover_altitude_m) / w
    s0 = cfg.landing_offset_m - glide_time * v
    vertical_time = (cfg.hover_altitude_m - cfg.final_altitude_m) / w
    t_scan0 = max(0.0, (-cfg.scan_start_m - s0) / v)
    times = np.arange(t_scan0, glide_time + vertical_time + 1e-9, 1.0 / cfg.frame_rate_hz)
    return times, glide_time


def lander_pass_altitude(cfg: LanderConfig) -> float:
    """Altitude above the landing site at which the glide crosses over the pit centre, metres.

    On the glide h = hover + w * (landing_offset - s) / v for along-track s (0 at the pit
    centre), so the pass altitude is hover + landing_offset * w / v (the paper preset: 60 +
    90 * 3.5 / 7.5 = 102 m, "about 100 m above the pit"). A glide that starts beyond the pit
    centre passes it at no point: then the start altitude.
    """
    cfg = cfg.resolved()
    w, v = cfg.descent_speed_mps, cfg.along_track_speed_mps
    return min(cfg.hover_altitude_m + cfg.landing_offset_m * w / v, cfg.start_altitude_m)


def lander_design(cfg: LanderConfig, *, along_track_speed_mps: float | None = None,
                  pass_altitude_m: float | None = None, aim_pattern: str | None = None,
                  keep_glide_slope: bool = True) -> LanderConfig:
    """`cfg` flown at another along-track speed, pass altitude and aim pattern (the knobs of
    the trade study, `skylight_jax.studies.trade`); None keeps the field of `cfg`.

    keep_glide_slope: the descent rate is scaled with the along-track speed (w = v * w0 / v0),
        so the lander flies the same approach path, only faster or slower: the paper's trade
        (section 3.2, "flying slowly ... requires more fuel"). False keeps the descent rate.
    pass_altitude_m: sets the hover altitude to pass_altitude - landing_offset * w / v
        (`lander_pass_altitude`); a derived final altitude follows it. Raises
        `errors.ConfigError` naming the pass altitude when it is not above the glide's drop
        from the pit to the hover point or exceeds the start altitude.
    """
    base = cfg.resolved()
    v = base.along_track_speed_mps if along_track_speed_mps is None else along_track_speed_mps
    v = number("lander_design", "along_track_speed_mps", v, 0.0, lo_open=True, unit="m/s")
    w = base.descent_speed_mps * (v / base.along_track_speed_mps if keep_glide_slope else 1.0)
    changes = {"along_track_speed_mps": float(v), "descent_speed_mps": float(w)}
    if aim_pattern is not None:
        changes["aim_pattern"] = aim_pattern
    if pass_altitude_m is not None:
        drop = base.landing_offset_m * w / v
        number("lander_design", "pass_altitude_m", pass_altitude_m, drop,
               base.start_altitude_m, lo_open=True,
               unit=f"metres (the glide drops {drop:.4g} m from the pit to the hover point; "
               "at most start_altitude_m)")
        changes["hover_altitude_m"] = float(pass_altitude_m) - drop
    return dataclasses.replace(cfg, **changes)


def lander_delta_v(cfg: LanderConfig, *, isp_s: float = DEFAULT_ISP_S,
                   gravity_mps2: float = LUNAR_G) -> dict:
    """Propellant cost of the final descent in the paper's model (sections 3.2, 4.3).

    The lander enters the final `start_altitude_m` (500 m) already moving at the glide's
    velocity (along-track v, descent w) and flies at constant velocity: its thrust cancels
    lunar gravity the whole time. It glides to the hover altitude, zeroes its along-track
    speed there, descends vertically at w and cancels w at touchdown. With the descent rate
    w in both phases the flight time is T = start_altitude / w, and

        delta_v = g T  (gravity loss: thrust holding the constant velocity)
                + v    (cancelling the along-track speed before the vertical descent)
                + w    (cancelling the descent rate at touchdown)

    The rocket equation gives the mass ratio m0 / m1 = exp(delta_v / (Isp g0)), g0 = 9.80665
    m/s^2, and the propellant fraction 1 - m1 / m0. Attitude and pointing manoeuvres (the
    slews between frames), engine throttling limits and margins are not modelled.

    cfg: a `LanderConfig`. isp_s: specific impulse, seconds (default 320 s). gravity_mps2:
    the body's surface gravity (default the Moon's 1.62 m/s^2).
    Returns {"delta_v_mps", "flight_time_s", "mass_ratio", "propellant_fraction",
    "gravity_loss_mps", "along_track_mps", "touchdown_mps", "isp_s"} (floats).
    """
    isp = number("lander_delta_v", "isp_s", isp_s, 0.0, lo_open=True, unit="seconds")
    g = number("lander_delta_v", "gravity_mps2", gravity_mps2, 0.0, lo_open=True,
               unit="m/s^2")
    cfg = cfg.resolved()
    t = cfg.start_altitude_m / cfg.descent_speed_mps
    terms = {"gravity_loss_mps": g * t, "along_track_mps": cfg.along_track_speed_mps,
             "touchdown_mps": cfg.descent_speed_mps}
    dv = sum(terms.values())
    ratio = math.exp(dv / (isp * G0))
    return {"delta_v_mps": dv, "flight_time_s": t, "mass_ratio": ratio,
            "propellant_fraction": 1.0 - 1.0 / ratio, **terms, "isp_s": float(isp)}


def _nadir_frames(pattern: str, dist_m: np.ndarray, pit_radius: float) -> np.ndarray:
    """(m,) bool: the frames `pattern` points straight down (the lander over the pit)."""
    over = dist_m < pit_radius
    if pattern == "nadir":
        return over
    if pattern == "raster_nadir":
        return over & (np.arange(len(dist_m)) % 2 == 0)
    return np.zeros(len(dist_m), bool)


def lander_flyover(scene, cfg: LanderConfig | None = None) -> LanderMission:
    """Poses of the lander's flash lidar / camera over the final descent (section 4.3).

    scene: a `Scene` (pit_center, terrain_height). Returns a `LanderMission`.
    Altitudes are above the landing site's terrain height (the glide is inertial).
    """
    cfg = (LanderConfig() if cfg is None else cfg).resolved()
    c = np.asarray(scene.pit_center, np.float64)[:2]
    hd = math.radians(cfg.heading_deg)
    u = np.array([math.cos(hd), math.sin(hd)])
    land_xy = c + cfg.landing_offset_m * u
    z_ref = float(np.asarray(scene.terrain_height(land_xy[None]))[0])
    v, w = cfg.along_track_speed_mps, cfg.descent_speed_mps
    # Along-track coordinate s (0 at the pit centre) and altitude h on the glide.
    times, glide_time = lander_frame_times(cfg)
    s0 = cfg.landing_offset_m - glide_time * v
    glide = times <= glide_time
    s = np.where(glide, s0 + v * times, cfg.landing_offset_m)
    h = np.where(glide, cfg.start_altitude_m - w * times,
                 cfg.hover_altitude_m - w * (times - glide_time))
    xy = c + s[:, None] * u
    pos = np.concatenate([xy, (z_ref + h)[:, None]], axis=1)

    aims_xy = np.concatenate([
        _raster(c, cfg.raster_half_width_m, cfg.raster_n),
        _raster(land_xy, cfg.landing_half_width_m, cfg.landing_raster_n),
    ])
    in_pit = np.hypot(*(aims_xy - c).T) < float(scene.pit_radius)
    aims_z = np.where(in_pit, z_ref - cfg.pit_aim_depth_m, z_ref)
    aims3 = np.concatenate([aims_xy, aims_z[:, None]], axis=1)
    aim_s = (aims_xy - c) @ u
    chosen = np.empty((len(times), 3))
    for k in range(len(times)):
        ahead = np.nonzero(aim_s >= s[k])[0]
        if ahead.size == 0:  # nothing ahead (vertical descent): the landing site
            chosen[k] = np.array([land_xy[0], land_xy[1], z_ref])
        else:
            chosen[k] = aims3[ahead[k % ahead.size]]
    nadir = _nadir_frames(cfg.aim_pattern, np.abs(s), float(scene.pit_radius))
    # Straight down, onto the pit floor's aim depth below the lander.
    chosen[nadir] = np.concatenate([xy[nadir], np.full((int(nadir.sum()), 1),
                                                       z_ref - cfg.pit_aim_depth_m)], axis=1)
    f = chosen - pos
    u3 = np.array([u[0], u[1], 0.0])
    along = f @ u3
    f = np.where((along < 0)[:, None], f - along[:, None] * u3, f)  # never backward
    norm = np.linalg.norm(f, axis=1, keepdims=True)
    f = np.where(norm > 1e-9, f / np.maximum(norm, 1e-12), np.array([0.0, 0.0, -1.0]))
    tilt = np.arcsin(np.clip(f[:, 2], -1, 1))
    pan = np.where(np.hypot(f[:, 0], f[:, 1]) > 1e-9, np.arctan2(f[:, 1], f[:, 0]), hd)
    track = np.array([
        [*(c + s0 * u), z_ref + cfg.start_altitude_m],
        [*land_xy, z_ref + cfg.hover_altitude_m],
        [*land_xy, z_ref],
    ])
    poses = _pose(pos, pan, tilt)
    return LanderMission(
        poses=poses,
        times_s=times,
        phase=np.where(glide, PHASE_GLIDE, PHASE_VERTICAL).astype(np.int32),
        aims=chosen,
        boresight=np.asarray(sensors.pose_axes(poses)[0], np.float64),
        track=track,
        landing_site=np.array([land_xy[0], land_xy[1], z_ref]),
        heading=u,
    )


# --------------------------------------------------------------------------------------------
# Naive rover


@dataclasses.dataclass(frozen=True)
class NaiveRoverConfig:
    """The rover vehicle and its naive full-coverage path (section 4.4).

    The vehicle facts (`mast_height_m`, `keepout_width_m`) are stored here only: the informed
    planner (`planning.plan_rover_views`) and the evaluation take them from this config.

    mast_height_m: sensor height above the terrain (assumption: 1.5 m).
    desired_resolution_m: the ground sample spacing wanted at the far edge of each frame,
        metres (assumption: the 0.5 m model voxel, section 4.1); sets the sensor tilt.
    overlap_along, overlap_between: fractional overlap of frames along a lane and between
        neighbouring lanes (assumption: 10 %).
    keepout_width_m: keep-out ring beyond the rim (section 4.4: 7.5 m).
    wall_overlap: overlap of consecutive far-wall frames around the rim (assumption: 10 %).
    lanes_along: "y" (lanes run north-south, stepping east-west) or "x".
    """

    mast_height_m: float = 1.5
    desired_resolution_m: float = 0.5
    overlap_along: float = 0.1
    overlap_between: float = 0.1
    keepout_width_m: float = 7.5  # section 4.4
    wall_overlap: float = 0.1
    lanes_along: str = "y"

    def __post_init__(self):
        c = "NaiveRoverConfig"
        number(c, "mast_height_m", self.mast_height_m, 0.0, lo_open=True, unit="metres")
        number(c, "desired_resolution_m", self.desired_resolution_m, 0.0, lo_open=True,
               unit="metres")
        for name in ("overlap_along", "overlap_between", "wall_overlap"):
            number(c, name, getattr(self, name), 0.0, 0.9)
        number(c, "keepout_width_m", self.keepout_width_m, 0.0, unit="metres")
        choice(c, "lanes_along", self.lanes_along, ("x", "y"))


class RoverFootprint(NamedTuple):
    """Ground footprint of a forward-looking frame on flat ground (section 4.4 geometry).

    tilt: boresight elevation, radians (< 0). near_m, far_m: ground range of the image's
    bottom and top rows. rect_near_m: the near edge of the largest rectangle inside the
    trapezoid; rect_width_m, rect_length_m: that rectangle (across x along), metres.
    """

    tilt: float
    near_m: float
    far_m: float
    rect_near_m: float
    rect_width_m: float
    rect_length_m: float


def _fov_res(spec):
    res = spec.resolution
    res = res[0] if isinstance(res, tuple | list) else res
    return math.radians(float(spec.fov_deg)), int(res)


def rover_footprint(spec, mast_height_m: float, desired_resolution_m: float) -> RoverFootprint:
    """The tilt that gives `desired_resolution_m` at the frame's far edge, and its footprint.

    Along-range ground spacing of one pixel at depression b is h * delta / sin(b)^2 for
    pixel pitch delta = fov / resolution; the top row is put where that equals the desired
    resolution. A pinhole image row meets flat ground in a line across the heading, so the
    footprint is a trapezoid with half width tan(fov/2) (D cos t - h sin t) at ground range D.
    """
    fov, res = _fov_res(spec)
    h = float(mast_height_m)
    delta = fov / res
    # The top row must look below the horizon (ratio < 1) and the bottom row above nadir
    # (b_top + fov < pi / 2), i.e. desired > h delta / cos(fov)^2.
    lowest = h * delta / math.cos(fov) ** 2 if fov < math.pi / 2 else math.inf
    if not float(desired_resolution_m) > lowest:
        raise ConfigError(
            f"NaiveRoverConfig.desired_resolution_m must be > {lowest:.4g} metres for "
            f"mast_height_m {h} and a {math.degrees(fov):.4g} deg, {res}-pixel rover lidar "
            f"(finer would look past nadir), got {desired_resolution_m!r}")
    ratio = h * delta / float(desired_resolution_m)
    b_top = math.asin(math.sqrt(ratio))
    tilt = -(b_top + fov / 2)
    far = h / math.tan(b_top)
    near = h / math.tan(b_top + fov)
    ct, st, tf = math.cos(tilt), math.sin(tilt), math.tan(fov / 2)
    d1 = min(max(far / 2 + h * st / (2 * ct), near), far)
    width = 2 * tf * (d1 * ct - h * st)
    return RoverFootprint(tilt, near, far, d1, width, far - d1)


class NaiveRoverMission(NamedTuple):
    """The naive rover's frames and path (host arrays; `poses` is a `sensors.Pose` (m,)).

    kind: (m,) int32 per frame: FRAME_LANE, FRAME_LANE_FILL (looking back at the strip just
        behind the keep-out disk), FRAME_RING (aiming inward at the keep-out ring),
        FRAME_FAR_WALL (a stop on the rim circle scanning the opposite wall).
    stops: (k, 3) rover sensor positions in driving order (each frame's position, plus the
        start), metres. path: (q, 2) polyline of the route. path_length_m: its length along
        keep-out-aware legs. footprint: the `RoverFootprint`. ring_radius_m: the circle.
    """

    poses: object
    kind: np.ndarray
    stops: np.ndarray
    path: np.ndarray
    path_length_m: float
    footprint: RoverFootprint
    ring_radius_m: float


def _even(lo, hi, length, step):
    """Starts of intervals of `length` covering [lo, hi], at most `step` apart."""
    span = hi - lo - length
    if span <= 0:
        return np.array([lo + span / 2])
    n = math.ceil(span / step - 1e-9) + 1
    return lo + np.linspace(0.0, span, n)


def _far_wall_half_angle(ring_r, pit_r, half_fov):
    """Half the angle (about the pit centre) of the far wall a centred frame sees."""
    # Ray from (-ring_r, 0) at half_fov to the axis; far intersection with the cylinder.
    dx, dy = math.cos(half_fov), math.sin(half_fov)
    b = -2 * ring_r * dx
    cc = ring_r * ring_r - pit_r * pit_r
    disc = b * b - 4 * cc
    if disc < 0:
        # The frame's edge ray passes beside the pit (a ring far out, a wide lidar): the frame
        # sees all the far wall there is to see from there, up to the tangent points, at
        # pi - acos(pit_r / ring_r) (the ray's far intersection at tangency).
        return math.pi - math.acos(min(1.0, pit_r / ring_r))
    s = (-b + math.sqrt(disc)) / 2
    return math.atan2(s * dy, -ring_r + s * dx)


def naive_rover_path(scene, spec, start, cfg: NaiveRoverConfig | None = None
                     ) -> NaiveRoverMission:
    """The naive full-coverage rover path of section 4.4.

    scene: a `Scene` (pit_center, pit_radius, target_bounds, terrain_height).
    spec: the rover lidar (`sensors.ROVER_LIDAR`: fov_deg, resolution).
    start: (2,) or (3,) the landing site, metres.

    Zig-zag lanes tile the target area with the footprint rectangle at the set overlaps,
    each frame looking along the lane. Frames whose rover position would fall in the
    keep-out disk are dropped; the rover skirts the disk (tangent-arc-tangent) and, where a
    lane resumes behind the disk, first looks back at the strip behind it. When a lane
    first meets the disk the rover circles the pit on a ring just outside the keep-out
    disk, aiming inward at the keep-out ring, and stops to scan the opposite wall; the
    stops are spaced by the far-wall arc one frame sees (cylindrical pit), and where the
    far-wall pixel spacing exceeds the desired resolution several sub-pixel-offset frames
    are taken. Then it resumes the zig-zag.
    """
    cfg = NaiveRoverConfig() if cfg is None else cfg
    fp = rover_footprint(spec, cfg.mast_height_m, cfg.desired_resolution_m)
    c = np.asarray(scene.pit_center, np.float64)[:2]
    r_pit = float(scene.pit_radius)
    r_keep = paths.keepout_radius(r_pit, cfg.keepout_width_m)
    start = np.asarray(start, np.float64).reshape(-1)[:2]
    lanes = _lanes(scene.target_bounds, start, c, fp, cfg)
    # The ring: chords between consecutive ring positions must stay outside the disk.
    ring_r = r_keep / math.cos(math.pi / _N_RING_MIN) + 1e-3
    ring = _RingPlan(c, ring_r, r_pit, fp, *_fov_res(spec), cfg)
    frames = _coverage_frames(lanes, ring, fp, start)
    return _mission(frames, start, scene, r_keep, ring, cfg)


_N_RING_MIN = 64  # fewest stops on the ring around the keep-out disk


class _Lanes(NamedTuple):
    """The zig-zag lanes in lane coordinates (a across lanes, b along them), metres."""

    swap: bool  # lanes along x: (a, b) = (y, x)
    lane_a: np.ndarray  # (k,) lane centres, in visiting order
    fwd_b: np.ndarray  # (m,) rover positions along a lane heading +b
    step_b: float
    first_up: bool  # the first lane heads +b
    ca: float  # the pit centre
    cb: float
    b_lo: float
    b_hi: float

    def to_xy(self, a, b):
        return np.array([b, a]) if self.swap else np.array([a, b])

    def heading_pan(self, sign):
        ang = math.pi / 2 if sign > 0 else -math.pi / 2
        if self.swap:  # lanes along x: +b is +x
            ang = 0.0 if sign > 0 else math.pi
        return ang


def _lanes(bounds, start, c, fp, cfg) -> _Lanes:
    """Lanes tiling the target area with the footprint rectangle at the set overlaps."""
    (xmin, ymin), (xmax, ymax) = bounds
    swap = cfg.lanes_along == "x"
    a_lo, a_hi, b_lo, b_hi = (ymin, ymax, xmin, xmax) if swap else (xmin, xmax, ymin, ymax)
    lane_a = _even(a_lo, a_hi, fp.rect_width_m, fp.rect_width_m * (1 - cfg.overlap_between))
    lane_a = lane_a + fp.rect_width_m / 2
    starts_b = _even(b_lo, b_hi, fp.rect_length_m, fp.rect_length_m * (1 - cfg.overlap_along))
    # Rover positions along a lane heading +b: the rectangle starts rect_near ahead.
    fwd_b = starts_b - fp.rect_near_m
    step_b = fp.rect_length_m * (1 - cfg.overlap_along)
    start_ab = start[::-1] if swap else start
    if abs(start_ab[0] - lane_a[0]) > abs(start_ab[0] - lane_a[-1]):
        lane_a = lane_a[::-1]
    first_up = abs(start_ab[1] - fwd_b[0]) <= abs(start_ab[1] - fwd_b[-1])
    ca, cb = (c[1], c[0]) if swap else (c[0], c[1])
    return _Lanes(swap, lane_a, fwd_b, step_b, first_up, ca, cb, b_lo, b_hi)


class _RingPlan:
    """The circle around the pit: inward frames, and far-wall stops spaced by the far-wall
    arc one frame sees (cylindrical pit), with sub-pixel-offset frames where the far wall's
    pixel spacing exceeds the desired resolution."""

    def __init__(self, c, ring_r, r_pit, fp, fov, res, cfg):
        self.c, self.ring_r, self.fp = c, ring_r, fp
        # Inward frames: the footprint rectangle's angular width at its near edge.
        ang_in = 2 * math.atan2(fp.rect_width_m / 2, max(ring_r - fp.rect_near_m, 1e-6))
        self.n_in = max(_N_RING_MIN,
                        math.ceil(2 * math.pi / (ang_in * (1 - cfg.overlap_along))))
        phi = _far_wall_half_angle(ring_r, r_pit, fov / 2)
        n_wall = max(1, math.ceil(2 * math.pi / (2 * phi * (1 - cfg.wall_overlap))))
        # Elevations: from the far rim down to the deepest wall point seen over the near rim.
        top = -math.atan2(cfg.mast_height_m, ring_r + r_pit)
        bottom = -math.atan2(cfg.mast_height_m, max(ring_r - r_pit, 1e-6))
        span = top - bottom
        n_tilt = max(1, math.ceil(span / (fov * (1 - cfg.wall_overlap))))
        self.tilts = top - (np.arange(n_tilt) + 0.5) * span / n_tilt
        far_range = ring_r + r_pit
        n_sub = max(1, math.ceil(far_range * fov / res / cfg.desired_resolution_m))
        self.sub = (np.arange(n_sub) - (n_sub - 1) / 2) * (fov / res) / n_sub
        self.wall_every = max(1, self.n_in // n_wall)

    def frames(self, entry_xy) -> list:
        """(xy, pan, tilt, kind) of one circle entered at `entry_xy`, ending there."""
        c, ring_r, n_in, tilt = self.c, self.ring_r, self.n_in, self.fp.tilt
        out = []
        theta0 = math.atan2(entry_xy[1] - c[1], entry_xy[0] - c[0])
        for i in range(n_in + 1):
            th = theta0 + 2 * math.pi * i / n_in
            xy = c + ring_r * np.array([math.cos(th), math.sin(th)])
            inward = th + math.pi
            if i < n_in:
                out.append((xy, inward, tilt, FRAME_RING))
            if i < n_in and i % self.wall_every == 0:
                for t in self.tilts:
                    for dp in self.sub:
                        for dt in self.sub:
                            out.append((xy, inward + dp, t + dt, FRAME_FAR_WALL))
            if i == n_in:
                out.append((xy, inward, tilt, -1))  # back at the entry: a stop only
        return out


def _coverage_frames(lanes: _Lanes, ring: _RingPlan, fp, start) -> list:
    """(xy, pan, tilt, kind) of every frame: the lanes in zig-zag order, the ring where a
    lane first meets the keep-out disk, and look-back frames where a lane resumes."""
    frames, ring_done, up = [], False, lanes.first_up
    ca, cb, ring_r = lanes.ca, lanes.cb, ring.ring_r
    for a in lanes.lane_a:
        sign = 1 if up else -1
        bs = lanes.fwd_b if up else (lanes.b_lo + lanes.b_hi) - lanes.fwd_b  # heading -b
        pan = lanes.heading_pan(sign)
        outside = np.hypot(a - ca, bs - cb) >= ring_r
        if outside.all():
            frames.extend((lanes.to_xy(a, b), pan, fp.tilt, FRAME_LANE) for b in bs)
            up = not up
            continue
        db = math.sqrt(max(ring_r**2 - (a - ca) ** 2, 0.0))
        entry_b, exit_b = cb - sign * db, cb + sign * db
        before = [b for b in bs[outside] if sign * (b - cb) < 0]
        after = [b for b in bs[outside] if sign * (b - cb) > 0]
        frames.extend((lanes.to_xy(a, b), pan, fp.tilt, FRAME_LANE) for b in before)
        if not ring_done:
            # The pattern meets the keep-out edge for the first time: circle the pit.
            frames.extend(ring.frames(lanes.to_xy(a, entry_b)))
            ring_done = True
        # Behind the disk the forward frames only cover from rect_near ahead of the first
        # of them: look back over that strip from positions stepping out from the exit.
        cover_to = (after[0] if after else exit_b) + sign * fp.rect_near_m
        seg = [(b, pan, FRAME_LANE) for b in after]
        q = exit_b
        while True:
            seg.append((q, pan + math.pi, FRAME_LANE_FILL))
            if sign * (q - sign * fp.rect_near_m - cover_to) >= 0:
                break
            q += sign * lanes.step_b
        seg.sort(key=lambda e: sign * e[0])
        frames.extend((lanes.to_xy(a, b), p, fp.tilt, kind) for b, p, kind in seg)
        up = not up
    if not ring_done:
        # No lane crossed the keep-out disk (a pit small against the lane spacing): circle
        # it at the end, entering the ring at the point nearest the last frame.
        last = frames[-1][0] if frames else start
        d = last - ring.c
        d = d / max(float(np.hypot(*d)), 1e-9)
        frames.extend(ring.frames(ring.c + ring_r * d))
    return frames


def _mission(frames, start, scene, r_keep, ring: _RingPlan, cfg) -> NaiveRoverMission:
    """The frames kept (outside the keep-out ring), as poses on the terrain, and the route
    through their distinct stops."""
    c, fp, ring_r = ring.c, ring.fp, ring.ring_r
    stops_xy = np.array([f[0] for f in frames])
    keep = np.array([f[3] >= 0 for f in frames])
    # Fill frames are placed by stepping; drop any that fell inside the keep-out ring.
    ok = np.hypot(*(stops_xy - c).T) >= r_keep * (1 - 1e-6)
    keep &= ok
    route_xy = np.concatenate([start[None], stops_xy[ok]])
    # Collapse repeated stops (several frames at one position) for the route.
    dup = np.concatenate([[False], np.all(np.abs(np.diff(route_xy, axis=0)) < 1e-9, axis=1)])
    route_xy = route_xy[~dup]
    z = np.asarray(scene.terrain_height(route_xy), np.float64) + cfg.mast_height_m
    fxy = stops_xy[keep]
    fz = np.asarray(scene.terrain_height(fxy), np.float64) + cfg.mast_height_m
    pans = np.array([f[1] for f in frames])[keep]
    tilts = np.array([f[2] for f in frames])[keep]
    kinds = np.array([f[3] for f in frames], np.int32)[keep]
    pans = (pans + math.pi) % (2 * math.pi) - math.pi
    return NaiveRoverMission(
        poses=_pose(np.concatenate([fxy, fz[:, None]], 1), pans, tilts),
        kind=kinds,
        stops=np.concatenate([route_xy, z[:, None]], 1),
        path=paths.route_polyline(route_xy, c, r_keep),
        path_length_m=paths.route_length(route_xy, c, r_keep),
        footprint=fp,
        ring_radius_m=ring_r,
    )
