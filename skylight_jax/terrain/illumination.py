"""Sun geometry, shadow maps of the surface cells (truth and voxel models), shadow metrics.

The paper's motivation (introduction): at low sun "even small rocks cast long shadows", and
the 3-D models are meant to predict where those shadows fall. This module asks a model that
question and compares its answer with the true mesh (issue 15, items 1-3).

Frame: x east, y north, z up, metres (`grid.py`). Angles are degrees at the API edge and
radians inside.

Sun geometry
------------
`sun_direction(azimuth_deg, elevation_deg)`: the unit vector toward the sun, azimuth measured
from north (y) clockwise (toward east, x), elevation above the horizon; the sun must be above
the horizon. It is the package's one sun convention: the rendered figures (`render.render`
takes this vector) and the shadow maps use it alike.

`sun_track(latitude_deg, n)`: the sun over one synodic month at a site (module doc of the
function gives the model: uniform hour angle, sinusoidal declination within the 1.54 deg
obliquity of the lunar equator to the ecliptic).

Shadow maps
-----------
Cells are the columns of the voxel grid over the target area (`hazards.MapFrame.from_grid`);
each cell gets one point, ``offset`` metres above its top surface at the cell centre
(`cell_points`; the offset is the caller's choice, e.g. the height of a rover's solar panel;
any offset > 0 leaves the cell's own triangles behind, and the voxelization error below falls
steeply as the offset grows beside the voxel). One ray per (sun, cell) runs
from that point toward the sun.

* Truth (`truth_shadow_map`): the rays against the true mesh with `caster.cast_rays`; lit
  when nothing is hit. ``within=grid`` counts only hits before the ray leaves the grid's box,
  the region the voxel models describe (terrain beyond the target area, which no model holds,
  then casts no shadow); without it the whole scene casts shadows.
* A model (`shadow_map_jit`, host wrapper `model_shadow_map`): the same rays through the
  voxel model with the package's one traversal kernel (`traversal.traverse_batch`) and a new
  reduction (`_shadow_reduce`): the first OCCUPIED voxel ends the ray in shadow. UNSEEN voxels
  are, by the static ``unseen`` policy:

  - "empty": ignored (the ray passes through);
  - "occupied": they end the ray in shadow like OCCUPIED ones;
  - "unknown": the ray is UNKNOWN (-1) when it meets an UNSEEN voxel and no OCCUPIED voxel
    anywhere along its path; an OCCUPIED voxel anywhere (before or after the UNSEEN ones)
    makes it a certain SHADOW. (The brief's wording stops at the first UNSEEN voxel; walking
    on to an OCCUPIED one is strictly more informative: whatever the UNSEEN voxels hold, a
    known surface on the path shadows the cell.) Consequences, exact and tested: a cell is lit
    under "unknown" iff it is lit under "occupied", and in shadow under "unknown" iff it is in
    shadow under "empty"; the lit shares order empty >= unknown (counting unknown as lit) >=
    occupied.

  Where the ray starts in the model (self-occlusion): a voxel model's surface is rounded to
  the voxel, so a point ``offset`` above the true surface can lie inside the cell's own top
  OCCUPIED voxel, or below the top of the voxel layer its flat neighbours fill, and a low sun
  would then be blocked by the ground itself. The model's ray therefore starts ``offset``
  above the TOP FACE of the highest OCCUPIED voxel in the point's column (at least a hair,
  1e-3 voxel, above it): ``z0 = z_top_face + max(offset, 1e-3 voxel)``. Its x, y are the
  point's (the cell centre in both maps). Why the top face and not the voxel centre (the
  height of `hazards.surface_from_model`): an OCCUPIED voxel blocks over its full height, so
  obstacles in the model reach the top faces of their voxels; measured from the top faces,
  the model's height differences between the cell and an obstacle are unbiased estimates of
  the true ones (both rounded the same way), while from the centre every obstacle would be
  half a voxel too tall. The column's own voxels then never block its ray (a rising ray
  stays above them). A column with no OCCUPIED voxel keeps the given point (the model knows
  no surface there; under "unknown" such a cell is usually UNKNOWN).

  Voxelization error (what "the truth up to voxelization" means): a model equal to the
  ground-truth voxels still rounds every height to the voxel, so at a sun elevation e a
  height error of one voxel moves a shadow edge by up to ``voxel / tan(e)`` (9.5 m for 0.5 m
  voxels at 3 deg). The tests bound the measured mismatch; the benchmark prints it.

Encoding: int8 per (sun, cell): LIT = 1, SHADOW = 0, UNKNOWN = -1.

Metrics (`shadow_metrics`): per sun, accuracy, IoU of the shadow masks, false-lit rate (cells
the model calls lit that are in shadow in truth, over the cells in shadow in truth),
false-shadow rate, unknown share (definitions in the function's docstring).

`shadow_map_jit` is the jittable kernel (static grid, policy, chunk size); `sun_direction`,
`sun_track`, `cell_points`, `truth_shadow_map`, `model_shadow_map` and `shadow_metrics` are
host functions that validate their inputs (one-line `ConfigError`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import Bvh, LazyBvh
from skylight_jax.terrain import hazards
from skylight_jax.terrain.hazards import MapFrame
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

__all__ = [
    "LIT",
    "SHADOW",
    "UNKNOWN",
    "UNSEEN_POLICIES",
    "SYNODIC_MONTH_DAYS",
    "ECLIPSE_YEAR_DAYS",
    "LUNAR_OBLIQUITY_DEG",
    "SunTrack",
    "sun_direction",
    "sun_track",
    "cell_points",
    "grid_exit_distance",
    "truth_shadow_map",
    "shadow_map_jit",
    "model_shadow_map",
    "shadow_metrics",
    "ShadowConfig",
    "evaluate_shadows",
]

LIT, SHADOW, UNKNOWN = 1, 0, -1  # int8 values of a shadow map
UNSEEN_POLICIES = ("empty", "occupied", "unknown")

SYNODIC_MONTH_DAYS = 29.530589  # one lunar day: sunrise to sunrise at a site
# The sun's declination in the Moon's frame returns with the eclipse (draconic) year: the
# Moon's spin axis precesses with its orbital node (Cassini's laws).
ECLIPSE_YEAR_DAYS = 346.62
LUNAR_OBLIQUITY_DEG = 1.54  # lunar equator to the ecliptic

# The model's ray starts at least this many voxels above the top face of its column's highest
# OCCUPIED voxel (half-open voxels put a point on the face in the voxel above; the margin
# keeps it there after float32 rounding).
_LIFT_EPS = 1e-3


# --------------------------------------------------------------------------------------------
# Sun geometry
# --------------------------------------------------------------------------------------------


def _angles(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if not np.issubdtype(np.asarray(value).dtype, np.number) or np.asarray(value).dtype == bool:
        raise ConfigError(f"{name} must be a number or an array of numbers (degrees), "
                          f"got {value!r}")
    return a


def sun_direction(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vector(s) from the surface toward the sun (x east, y north, z up).

    azimuth_deg: () or (m,) float, degrees clockwise from north (0 north, 90 east); finite.
    elevation_deg: () or (m,) float, degrees above the horizon, in (0, 90].
    Returns (3,) float32 for scalars, (m, 3) float32 for arrays (broadcast together):
    ``(cos el sin az, cos el cos az, sin el)``, evaluated as ``(cos el cos a, cos el sin a,
    sin el)`` with ``a = 90 - az`` (the angle from east, counter-clockwise) in float64.
    Raises ConfigError (one line naming the field) for a sun on or below the horizon, NaN or
    inf.
    """
    az = _angles("sun_direction.azimuth_deg", azimuth_deg)
    el = _angles("sun_direction.elevation_deg", elevation_deg)
    if not np.all(np.isfinite(az)):
        raise ConfigError(f"sun_direction.azimuth_deg must be finite degrees, got "
                          f"{int(np.sum(~np.isfinite(az)))} non-finite value(s)")
    bad = ~(np.isfinite(el) & (el > 0) & (el <= 90))
    if np.any(bad):
        first = el.reshape(-1)[np.argmax(bad.reshape(-1))]
        raise ConfigError(f"sun_direction.elevation_deg must be in (0, 90] degrees (the sun "
                          f"above the horizon), got {int(bad.sum())} value(s) outside, e.g. "
                          f"{float(first)!r}")
    az, el = np.broadcast_arrays(az, el)
    flat = []
    for az_deg, el_deg in zip(az.reshape(-1), el.reshape(-1), strict=True):
        a, e = math.radians(float(90.0 - az_deg)), math.radians(float(el_deg))
        flat.append([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    out = np.asarray(flat, np.float32).reshape(az.shape + (3,))
    return out


class SunTrack(NamedTuple):
    """The sun over one lunar day at a site; every field (n,) float64.

    t_days: time since the start (local midnight), days. hour_angle_deg: degrees, 0 at local
    noon, growing westward (afternoon). declination_deg: the sun's declination in the Moon's
    equatorial frame, degrees. azimuth_deg: clockwise from north, in (-180, 180].
    elevation_deg: above the horizon, degrees (<= 0: night).
    """

    t_days: np.ndarray
    hour_angle_deg: np.ndarray
    declination_deg: np.ndarray
    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray

    def above(self, min_elevation_deg: float = 0.0) -> SunTrack:
        """The samples with elevation > min_elevation_deg (daylight: the default)."""
        number("SunTrack.above", "min_elevation_deg", min_elevation_deg, -90.0, 90.0,
               unit="degrees")
        keep = self.elevation_deg > min_elevation_deg
        return SunTrack(*(np.asarray(f)[keep] for f in self))

    def directions(self) -> np.ndarray:
        """(n, 3) float32 unit vectors toward the sun (`sun_direction`); every sample must be
        above the horizon (use `above` first)."""
        return sun_direction(self.azimuth_deg, self.elevation_deg).reshape(-1, 3)


def sun_track(latitude_deg: float, n: int, *, obliquity_deg: float = LUNAR_OBLIQUITY_DEG,
              declination_deg: float | None = None, season: float = 0.0) -> SunTrack:
    """The sun's azimuth and elevation at a lunar site over one synodic month (29.53 d).

    A simple model, no ephemeris: the Moon turns once per synodic month relative to the sun,
    so the local hour angle grows uniformly; the sun's declination moves sinusoidally within
    the lunar obliquity over the eclipse year (346.62 d). For samples k = 0 .. n-1:

        t_k = k T / n,                     T = 29.530589 d (synodic month)
        H_k = -180 deg + 360 deg * k / n   (local midnight at k = 0, noon at H = 0)
        delta_k = declination_deg if given, else
                  obliquity_deg * sin(2 pi (season + t_k / 346.62 d))
        sin(el) = sin(phi) sin(delta) + cos(phi) cos(delta) cos(H)
        the vector (east, north, up) = (-cos(delta) sin(H),
                                        sin(delta) cos(phi) - cos(delta) sin(phi) cos(H),
                                        sin(el)),  azimuth = atan2(east, north)

    with phi the latitude. Libration, parallax and the sun's 0.53 deg disc are ignored (the
    sun is a point: hard shadows).

    latitude_deg: site latitude, degrees in [-90, 90] (north positive).
    n: samples over the month, integer >= 1.
    obliquity_deg: degrees in [0, 90] (default 1.54, the lunar equator to the ecliptic).
    declination_deg: a fixed declination, degrees in [-90, 90] (None: the seasonal model).
    season: the phase of the eclipse year at the start, a fraction (0: declination 0,
        rising; 0.25: +obliquity, the northern summer solstice).
    Returns a SunTrack (night samples included; `SunTrack.above` keeps the day). Raises
    ConfigError with a one-line message naming the field for bad input.
    """
    phi = math.radians(number("sun_track", "latitude_deg", latitude_deg, -90.0, 90.0,
                              unit="degrees"))
    n = number("sun_track", "n", n, 1, 10_000_000, integer=True)
    eps = number("sun_track", "obliquity_deg", obliquity_deg, 0.0, 90.0, unit="degrees")
    season = number("sun_track", "season", season, unit="(fraction of the eclipse year)")
    k = np.arange(n, dtype=np.float64)
    t = k * SYNODIC_MONTH_DAYS / n
    hour = -180.0 + 360.0 * k / n
    if declination_deg is None:
        dec = eps * np.sin(2.0 * np.pi * (season + t / ECLIPSE_YEAR_DAYS))
    else:
        dec = np.full(n, number("sun_track", "declination_deg", declination_deg, -90.0, 90.0,
                                unit="degrees"))
    h, d = np.radians(hour), np.radians(dec)
    east = -np.cos(d) * np.sin(h)
    north = np.sin(d) * math.cos(phi) - np.cos(d) * math.sin(phi) * np.cos(h)
    up = np.sin(d) * math.sin(phi) + np.cos(d) * math.cos(phi) * np.cos(h)
    el = np.degrees(np.arcsin(np.clip(up, -1.0, 1.0)))
    az = np.degrees(np.arctan2(east, north))
    return SunTrack(t, hour, dec, az, el)


def _check_suns(name: str, suns) -> np.ndarray:
    """(m, 3) float32 unit vectors toward the sun from (m, 3) or (3,) input; ConfigError for
    NaN/inf, zero vectors or a sun on or below the horizon."""
    s = np.asarray(suns, dtype=np.float64)
    if s.ndim == 1:
        s = s[None]
    if s.ndim != 2 or s.shape[1] != 3 or s.shape[0] < 1:
        raise ConfigError(f"{name}.suns must have shape (m, 3) with m >= 1 (vectors toward "
                          f"the sun), got {np.shape(suns)}")
    if not np.all(np.isfinite(s)):
        raise ConfigError(f"{name}.suns must be finite, got {int(np.sum(~np.isfinite(s)))} "
                          f"non-finite value(s)")
    norm = np.linalg.norm(s, axis=1)
    if np.any(norm == 0):
        raise ConfigError(f"{name}.suns must be non-zero vectors, got {int(np.sum(norm == 0))} "
                          f"zero vector(s)")
    s = s / norm[:, None]
    if np.any(s[:, 2] <= 0):
        raise ConfigError(f"{name}.suns must point above the horizon (z > 0, elevation in "
                          f"(0, 90] degrees), got {int(np.sum(s[:, 2] <= 0))} at or below it")
    return s.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Cell points and the truth
# --------------------------------------------------------------------------------------------


def cell_points(height, frame: MapFrame, offset: float) -> np.ndarray:
    """The ray origins of the surface cells: (nx * ny, 3) float32 metres, cell ``[i, j]`` at
    row ``i * ny + j`` (reshape maps to (m, nx, ny)).

    height: (nx, ny) float metres, the top surface (`hazards.surface_from_scene` for the
    truth; its max over the cell keeps the point above the cell's own triangles), finite.
    frame: the cells' MapFrame (`MapFrame.from_grid(grid)`). offset: metres >= 0 above it.
    """
    if not isinstance(frame, MapFrame):
        raise ConfigError(f"cell_points.frame must be a MapFrame, got {type(frame).__name__}")
    h = np.asarray(height, dtype=np.float64)
    if h.shape != frame.shape:
        raise ConfigError(f"cell_points.height must have the frame's shape {frame.shape}, "
                          f"got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ConfigError(f"cell_points.height must be finite, got "
                          f"{int(np.sum(~np.isfinite(h)))} non-finite value(s)")
    off = number("cell_points", "offset", offset, 0.0, unit="metres")
    c = frame.centers()
    return np.concatenate([c, (h + off)[..., None]], axis=-1).reshape(-1, 3).astype(np.float32)


def grid_exit_distance(grid: VoxelGrid, points, suns) -> np.ndarray:
    """(m, n) float64: the distance, metres, from each point along each unit sun vector to
    where the ray leaves the grid's box (0 for a point outside the box). Host, numpy.

    points: (n, 3) metres; suns: (m, 3) unit vectors.
    """
    p = np.asarray(points, np.float64)[None]
    d = np.asarray(suns, np.float64)[:, None]
    lo, hi = grid.lower, grid.upper
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (hi - p) / d, np.where(d < 0, (lo - p) / d, np.inf))
    inside = np.all((p >= lo) & (p < hi), axis=-1)
    return np.where(inside, np.min(t_hi, axis=-1), 0.0)


def truth_shadow_map(bvh: Bvh | LazyBvh, points, suns, *, within: VoxelGrid | None = None,
                     max_range: float = math.inf, backend: str = "auto") -> np.ndarray:
    """The true shadow map: (m, n) int8, LIT where the ray from a point toward a sun hits no
    triangle of the mesh, else SHADOW.

    bvh: `Bvh` (or `LazyBvh`) of the scene mesh. points: (n, 3) float metres (`cell_points`).
    suns: (m, 3) or (3,) vectors toward the sun (normalized here), above the horizon.
    within: a VoxelGrid: only hits before the ray leaves its box shadow (what the voxel
        models describe, module doc); None: the whole mesh.
    max_range: metres > 0, hits farther away are ignored. backend: as `caster.cast_rays`
        ('auto': Embree on the CPU when installed).
    All m * n rays go to `caster.cast_rays` in one call. Host function.
    """
    s = _check_suns("truth_shadow_map", suns)
    p = _check_points("truth_shadow_map", points)
    m, n = s.shape[0], p.shape[0]
    origins = np.broadcast_to(p[None], (m, n, 3)).reshape(-1, 3)
    dirs = np.broadcast_to(s[:, None], (m, n, 3)).reshape(-1, 3)
    hits = caster.cast_rays(bvh, origins, dirs, max_range, backend=backend)
    t = np.asarray(hits.t, np.float64).reshape(m, n)
    limit = np.inf if within is None else grid_exit_distance(within, p, s)
    return np.where(t < limit, SHADOW, LIT).astype(np.int8)


# --------------------------------------------------------------------------------------------
# The model: one reduction over the one traversal kernel
# --------------------------------------------------------------------------------------------


def _shadow_reduce(unseen: str):
    """The per-ray reduction for policy `unseen` (module doc): carry () int8, LIT at first.

    OCCUPIED always ends the ray in SHADOW. "empty": UNSEEN is passed through. "occupied":
    UNSEEN ends the ray in SHADOW. "unknown": UNSEEN marks the ray UNKNOWN and the walk goes
    on (a later OCCUPIED voxel still makes it SHADOW).
    """

    def reduce(carry, visit: traversal.Visit):
        occ = visit.state == traversal.OCCUPIED
        uns = visit.state == traversal.UNSEEN
        if unseen == "empty":
            stop = occ
            new = jnp.where(occ, jnp.int8(SHADOW), carry)
        elif unseen == "occupied":
            stop = occ | uns
            new = jnp.where(stop, jnp.int8(SHADOW), carry)
        else:
            stop = occ
            new = jnp.where(occ, jnp.int8(SHADOW), jnp.where(uns, jnp.int8(UNKNOWN), carry))
        return new, stop

    return reduce


def _model_origins(states, grid: VoxelGrid, points, offset):
    """(n, 3) float32 ray starts in the model (module doc: offset above the top face of the
    column's highest OCCUPIED voxel, at least a hair; the given point where the column holds
    no OCCUPIED voxel or lies outside the grid)."""
    points = jnp.asarray(points, jnp.float32)
    v = grid.voxel_size
    nx, ny, nz = grid.shape
    ij = jnp.floor((points[:, :2] - jnp.asarray(grid.origin[:2], jnp.float32)) / v)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    ij = jnp.where(inside[:, None], ij, 0).astype(jnp.int32)
    k = jnp.arange(nz, dtype=jnp.int32)
    top = jnp.max(jnp.where(states == traversal.OCCUPIED, k, -1), axis=-1)  # (nx, ny)
    top = jnp.where(inside, top[ij[:, 0], ij[:, 1]], -1)
    face = grid.origin[2] + (top.astype(jnp.float32) + 1.0) * v
    lift = jnp.maximum(jnp.asarray(offset, jnp.float32), _LIFT_EPS * v)
    z = jnp.where(top >= 0, face + lift, points[:, 2])
    return points.at[:, 2].set(z)


@functools.partial(runtime.jit, static_argnames=("grid", "unseen", "chunk_size", "max_steps"))
def shadow_map_jit(model, grid: VoxelGrid, points, suns, offset, *, unseen: str = "unknown",
                   chunk_size: int, max_steps: int | None = None):
    """Jittable model shadow map (no input checks): returns (shadow, overflow).

    model: (nx, ny, nz) uint8 voxel states on `grid` (UNSEEN / EMPTY / OCCUPIED), or bool
        occupancy (True -> OCCUPIED, False -> EMPTY: a fully known model, e.g. the ground
        truth).
    grid: static VoxelGrid. points: (n, 3) float metres, the cells' points (`cell_points`).
    suns: (m, 3) float unit vectors toward the sun. offset: () float metres, the height of
        the ray's start above the model's surface (the top face of the column's highest
        OCCUPIED voxel, module doc); pass the truth points' offset.
    unseen: static policy, one of UNSEEN_POLICIES. chunk_size: static int >= 1, rays in
        lockstep (`runtime.policy().carve_chunk`). max_steps: static budget (default:
        cannot overflow).
    Returns shadow (m, n) int8 (LIT 1, SHADOW 0, UNKNOWN -1; UNKNOWN only with "unknown") and
    overflow (m, n) bool. All m * n rays go through ONE `traversal.traverse_batch` call (rays are
    sorted by length across suns there, so low and high suns share chunks without idling).
    The result does not depend on chunk_size; vmappable over model, points, suns, offset.
    """
    if unseen not in UNSEEN_POLICIES:
        raise ConfigError(f"shadow_map_jit.unseen must be one of {UNSEEN_POLICIES}, "
                          f"got {unseen!r}")
    model = jnp.asarray(model)
    if model.dtype == jnp.bool_:
        states = jnp.where(model, traversal.OCCUPIED, traversal.EMPTY).astype(jnp.uint8)
    else:
        states = model.astype(jnp.uint8)
    origins = _model_origins(states, grid, points, offset)
    suns = jnp.asarray(suns, jnp.float32)
    m, n = suns.shape[0], origins.shape[0]
    o = jnp.broadcast_to(origins[None], (m, n, 3)).reshape(-1, 3)
    d = jnp.broadcast_to(suns[:, None], (m, n, 3)).reshape(-1, 3)
    out, overflow = traversal.traverse_batch(grid, o, d, jnp.inf, _shadow_reduce(unseen),
                                          jnp.int8(LIT), model=states, max_steps=max_steps,
                                          chunk_size=chunk_size)
    return out.reshape(m, n), overflow.reshape(m, n)


def model_shadow_map(model, grid: VoxelGrid, points, suns, *, offset: float,
                     unseen: str = "unknown", chunk_size: int | None = None) -> np.ndarray:
    """A voxel model's shadow map: (m, n) int8, LIT / SHADOW / UNKNOWN (module doc).

    model: (nx, ny, nz) uint8 states or bool occupancy on `grid` (see `shadow_map_jit`).
    points: (n, 3) float metres, the cells' points (`cell_points`, the truth's).
    suns: (m, 3) or (3,) vectors toward the sun (normalized here), above the horizon.
    offset: metres >= 0, the points' height above the surface (`cell_points`' offset).
    unseen: "empty", "occupied" or "unknown". chunk_size: rays in lockstep (default: the
    execution policy's `carve_chunk`). Host wrapper: ConfigError on bad input, TypeError with
    traced arguments (call `shadow_map_jit` there).
    """
    runtime.host_only("terrain.illumination.model_shadow_map",
                        "terrain.illumination.shadow_map_jit", model, points, suns, offset)
    name = "model_shadow_map"
    if not isinstance(grid, VoxelGrid):
        raise ConfigError(f"{name}.grid must be a VoxelGrid, got {type(grid).__name__}")
    if tuple(np.shape(model)) != grid.shape:
        raise ConfigError(f"{name}.model must have the grid's shape {grid.shape}, got "
                          f"{tuple(np.shape(model))}")
    model = np.asarray(model)
    if model.dtype != np.bool_ and model.dtype != np.uint8:
        raise ConfigError(f"{name}.model must be uint8 voxel states or bool occupancy, got "
                          f"{model.dtype}")
    choice(name, "unseen", unseen, UNSEEN_POLICIES)
    off = number(name, "offset", offset, 0.0, unit="metres")
    s = _check_suns(name, suns)
    p = _check_points(name, points)
    chunk = (runtime.policy().carve_chunk if chunk_size is None
             else number(name, "chunk_size", chunk_size, 1, integer=True))
    args = (model, grid, p, s, np.float32(off))
    kw = dict(unseen=unseen, chunk_size=int(chunk))
    out, overflow = runtime.compiled(shadow_map_jit, *args, **kw)(*args, **kw)
    if bool(np.any(overflow)):  # the default budget cannot overflow: a bug if it does
        raise RuntimeError("model_shadow_map: a ray overflowed the default step budget")
    return np.asarray(out)


def _check_points(name: str, points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ConfigError(f"{name}.points must have shape (n, 3), got {np.shape(points)}")
    if not np.all(np.isfinite(p)):
        raise ConfigError(f"{name}.points must be finite, got "
                          f"{int(np.sum(~np.isfinite(p)))} non-finite value(s)")
    return p.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def _share(num, den):
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    return np.where(den > 0, num / np.maximum(den, 1.0), np.nan)


def shadow_metrics(pred, truth, mask=None) -> dict[str, np.ndarray]:
    """Per-sun agreement of a predicted shadow map with the true one.

    pred: (m, ...) int8, LIT / SHADOW / UNKNOWN; truth: the same shape, LIT / SHADOW
    (a single map without the sun axis is taken as m = 1). mask: optional bool over the
    cells (the trailing shape, or the full shape): the cells counted (e.g. outside the pit).
    Returns a dict of (m,) float64 arrays (nan where a denominator is 0), with S = the cells
    in shadow in truth, L = lit in truth, N = all counted cells:

    * accuracy: cells where pred == truth / N (an UNKNOWN cell is not correct);
    * accuracy_known: the same over the cells the model does not call UNKNOWN;
    * iou: |pred SHADOW and truth SHADOW| / |pred SHADOW or truth SHADOW| (UNKNOWN is not
      shadow);
    * false_lit_rate: |pred LIT and truth SHADOW| / |S|: the share of the true shadow the
      model calls lit, the dangerous error for a solar rover (UNKNOWN cells are not lit);
    * false_shadow_rate: |pred SHADOW and truth LIT| / |L|;
    * unknown_share: |pred UNKNOWN| / N;
    * lit_share, truth_lit_share: |pred LIT| / N and |L| / N;
    * cells: N (as float).
    """
    p = np.asarray(pred)
    t = np.asarray(truth)
    if p.shape != t.shape:
        raise ConfigError(f"shadow_metrics: pred and truth must have the same shape, got "
                          f"{p.shape} and {t.shape}")
    if p.ndim == 0:
        raise ConfigError("shadow_metrics: pred must be a map (..., cells), got a scalar")
    if p.ndim == 1:
        p, t = p[None], t[None]
    if not np.all(np.isin(p, (LIT, SHADOW, UNKNOWN))):
        raise ConfigError("shadow_metrics: pred must hold only 1 (lit), 0 (shadow), "
                          "-1 (unknown)")
    if not np.all(np.isin(t, (LIT, SHADOW))):
        raise ConfigError("shadow_metrics: truth must hold only 1 (lit) and 0 (shadow)")
    m = p.shape[0]
    if mask is None:
        w = np.ones(p.shape, bool)
    else:
        w = np.asarray(mask, bool)
        if w.shape == p.shape[1:]:
            w = np.broadcast_to(w[None], p.shape)
        elif w.shape != p.shape:
            raise ConfigError(f"shadow_metrics: mask must have shape {p.shape[1:]} or "
                              f"{p.shape}, got {w.shape}")
    p = p.reshape(m, -1)
    t = t.reshape(m, -1)
    w = w.reshape(m, -1)

    def count(x):
        return np.sum(x & w, axis=1)

    n = count(np.ones_like(w))
    known = p != UNKNOWN
    ps, ts = p == SHADOW, t == SHADOW
    pl, tl = p == LIT, t == LIT
    return {
        "accuracy": _share(count(p == t), n),
        "accuracy_known": _share(count((p == t) & known), count(known)),
        "iou": _share(count(ps & ts), count(ps | ts)),
        "false_lit_rate": _share(count(pl & ts), count(ts)),
        "false_shadow_rate": _share(count(ps & tl), count(tl)),
        "unknown_share": _share(count(~known), n),
        "lit_share": _share(count(pl), n),
        "truth_lit_share": _share(count(tl), n),
        "cells": n.astype(np.float64),
    }


# --------------------------------------------------------------------------------------------
# The runner's stage: every model against the truth at a set of low suns
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ShadowConfig:
    """The shadow evaluation of a run (`evaluate_shadows`; results.json ``shadows``).

    enabled: run it (a few seconds at the paper's scale on a 2-core CPU).
    elevations_deg: sun elevations, degrees in (0, 90): the low suns of a skylight or a polar
        rim; every elevation is evaluated at every azimuth.
    azimuths_deg: sun azimuths, degrees clockwise from north (finite).
    offset_m: metres > 0: the height above the surface of the point each cell's ray starts
        from (a rover's solar panel, ~1 m; with 0.5 m voxels an offset under one voxel makes
        the voxel rounding dominate: a model equal to the ground-truth voxels then disagrees
        with the mesh on ~3-10 % of the cells at 1-15 deg, 1-2 % at 1 m, bench_shadows.py).
    figure_elevation_deg: the elevation of the shadow-map figure (one of elevations_deg).
    latitude_deg: the site's latitude, degrees in [-90, 90], or None (not stated: the pit
        presets). When set, every elevation must be one the sun reaches there: at most
        ``90 - |latitude| + LUNAR_OBLIQUITY_DEG`` (the highest noon of `sun_track`'s model);
        results.json records it, with the share of a lunar day (`sun_track`, the seasonal
        model at its mean season) that the sun spends below each elevation.
    """

    enabled: bool = True
    elevations_deg: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 15.0)
    azimuths_deg: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)
    offset_m: float = 1.0
    figure_elevation_deg: float = 3.0
    latitude_deg: float | None = None

    def __post_init__(self):
        c = "ShadowConfig"
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"{c}.enabled must be true or false, got {self.enabled!r}")
        for name, lo, hi in (("elevations_deg", 0.0, 90.0), ("azimuths_deg", -360.0, 720.0)):
            vals = getattr(self, name)
            if not isinstance(vals, tuple) or not vals:
                raise ConfigError(f"{c}.{name} must be a non-empty list of degrees, got "
                                  f"{vals!r}")
            for k, v in enumerate(vals):
                number(c, f"{name}[{k}]", v, lo, hi, lo_open=name == "elevations_deg",
                       hi_open=name == "elevations_deg", unit="degrees")
        number(c, "offset_m", self.offset_m, 0.0, 10.0, lo_open=True, unit="metres")
        if self.latitude_deg is not None:
            lat = number(c, "latitude_deg", self.latitude_deg, -90.0, 90.0, unit="degrees")
            top = 90.0 - abs(lat) + LUNAR_OBLIQUITY_DEG
            for k, v in enumerate(self.elevations_deg):
                if v > top:
                    raise ConfigError(
                        f"{c}.elevations_deg[{k}] must be <= {top:.4g} degrees (the highest "
                        f"sun at latitude_deg {lat:g}: 90 - |latitude| + "
                        f"{LUNAR_OBLIQUITY_DEG}), got {v!r}")
        number(c, "figure_elevation_deg", self.figure_elevation_deg, 0.0, 90.0, lo_open=True,
               hi_open=True, unit="degrees")  # a bool would pass `in` below as 1 or 0
        if self.figure_elevation_deg not in self.elevations_deg:
            raise ConfigError(f"{c}.figure_elevation_deg must be one of elevations_deg "
                              f"{list(self.elevations_deg)}, got {self.figure_elevation_deg!r}")


def _per_elevation(metrics: dict, n_el: int, n_az: int) -> dict:
    """Per-sun metric arrays (el-major) -> per-elevation means over the azimuths (JSON)."""
    out = {}
    for k, v in metrics.items():
        if k == "cells":
            continue
        a = np.asarray(v, np.float64).reshape(n_el, n_az)
        with np.errstate(invalid="ignore"):
            m = np.nanmean(np.where(np.isfinite(a), a, np.nan), axis=1) if np.isfinite(
                a).any() else np.full(n_el, np.nan)
        out[k] = [None if not np.isfinite(x) else float(x) for x in m]
    return out


def evaluate_shadows(scene, bvh, grid: VoxelGrid, cfg: ShadowConfig, models: dict, *,
                     backend: str = "auto") -> dict:
    """Shadow maps of the target area's surface cells from the truth and from each model, at
    every (elevation, azimuth) of `cfg`, and their agreement (`shadow_metrics`).

    scene: the `scene.Scene` (its true surface places the cells' points, `cell_points`);
    bvh: its `Bvh` or `LazyBvh` (the truth maps, clipped to the grid: module doc); grid: the models'
    VoxelGrid; models: name -> (nx, ny, nz) uint8 voxel model (e.g. lander, rover, combined).
    One traversal per model with UNSEEN as "unknown" gives all three policies exactly: "empty"
    is that map with UNKNOWN read as LIT, "occupied" with UNKNOWN read as SHADOW (module doc).
    Returns {"record": JSON-ready dict (results.json ``shadows``), "maps": the truth's and
    every model's (nx, ny) int8 map at the figure sun (figure elevation, first azimuth),
    "extent": (x0, x1, y0, y1) metres}.
    """

    frame = hazards.MapFrame.from_grid(grid)
    height, _ = hazards.surface_from_scene(scene, frame)
    points = cell_points(height, frame, cfg.offset_m)
    el = np.asarray(cfg.elevations_deg, np.float64)
    az = np.asarray(cfg.azimuths_deg, np.float64)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    suns = sun_direction(aa.ravel(), ee.ravel())
    truth = truth_shadow_map(bvh, points, suns, within=grid, backend=backend)
    fig_sun = int(np.flatnonzero(el == cfg.figure_elevation_deg)[0]) * len(az)
    maps = {"truth": truth[fig_sun].reshape(frame.shape)}
    record = {"offset_m": float(cfg.offset_m), "elevations_deg": el.tolist(),
              "azimuths_deg": az.tolist(), "cells": int(points.shape[0]),
              "figure_sun": {"elevation_deg": float(el[fig_sun // len(az)]),
                             "azimuth_deg": float(az[0])},
              "truth_lit_share": _per_elevation(
                  {"s": (truth == LIT).mean(axis=1)}, len(el), len(az))["s"],
              "models": {}}
    if cfg.latitude_deg is not None:
        # how much of a lunar month the sun spends in (0, e] at the site, zero declination
        track_el = sun_track(cfg.latitude_deg, 7200, declination_deg=0.0).elevation_deg
        record["latitude_deg"] = float(cfg.latitude_deg)
        record["month_share_up_to_elevation"] = [
            float(np.mean((track_el > 0) & (track_el <= e))) for e in el]
    for name, model in models.items():
        pred = model_shadow_map(model, grid, points, suns, offset=cfg.offset_m,
                                unseen="unknown")
        maps[name] = pred[fig_sun].reshape(frame.shape)
        by_policy = {}
        for policy, fill in (("unknown", None), ("empty", LIT), ("occupied", SHADOW)):
            p = pred if fill is None else np.where(pred == UNKNOWN, fill, pred).astype(np.int8)
            by_policy[policy] = _per_elevation(shadow_metrics(p, truth), len(el), len(az))
        record["models"][name] = by_policy
    x0, y0, cell = frame.x0, frame.y0, frame.cell
    extent = (x0 - cell / 2, x0 + (frame.nx - 0.5) * cell, y0 - cell / 2,
              y0 + (frame.ny - 0.5) * cell)
    return {"record": record, "maps": maps, "extent": extent}
