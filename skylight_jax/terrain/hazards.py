"""Hazard maps: a 2.5-D traversability map of the target area from a voxel model or a scene.

The rover plans on a map of square cells at the voxel size over the target area (the voxel
grid's x-y columns, `MapFrame`), indexed ``[i, j]`` with i along x, like the voxel grid. For
every cell it holds the top-surface height, whether the height is known, the slope and step
the rover would meet standing there, hazard flags and a cost in metres per metre (issue 13).

Sources of heights.
* `surface_from_model`: a voxel model (the lander's for planning, the combined one, or the
  ground-truth voxels). The height of a column is the centre of its highest OCCUPIED voxel;
  a column with no OCCUPIED voxel is unknown. Heights are therefore rounded to the voxel.
* `surface_from_scene`: the true terrain for execution, the maximum of the scene's
  heightfield over a few points per cell spanning the cell with its edges (rocks are stamped
  on single lattice posts, and a post on a cell edge must be caught by the cells on both
  sides); the pit floor inside the rim. Every cell is known.

Definitions (``cfg`` is a `TerrainConfig`; lengths in metres, cell = the map's cell size):

slope: a least-squares plane ``z = a x + b y + c`` fitted to the known cells of the
    ``(2 fit_k + 1)^2`` window around the cell: the window is ``slope_window_m`` wide,
    rounded to an odd number of cells, at least 3 (``fit_k = max(1, round((slope_window_m /
    cell - 1) / 2))``, halves up); ``slope_deg = atan(hypot(a, b))``. The window sums are
    separable sums of ``u^p v^q`` times the known mask and heights (u, v the cell offsets in
    the window: local coordinates keep float32 exact), O(cells x fit_k), jittable, no loop
    over cells. An unknown cell gets the slope of its known neighbours (used in its cost),
    never a SLOPE flag of its own. A known cell whose window holds too few known cells to
    determine a plane (fewer than three, or all on one line) counts as UNKNOWN: nothing can
    be said of its tilt.
    Why a window wider than the footprint: a voxel model's heights are a staircase of
    voxel-high treads, and a plane fitted over 3 cells reads the staircase as slope. On the
    paper scene (0.5 m voxels, ground-truth voxels against the true terrain, outside the
    keep-out) a 3-cell (1.5 m) window makes 33 % of the voxel map too steep where the true
    terrain has 9 %; with 5 cells (2.5 m) the shares are 6.3 % and 5.7 % and the voxel map
    flags 0.7 % of the cells the true map calls safe; wider windows lower that to 0.1 % but
    flatten the crater walls (the true steep share falls to 3 % at 9 cells).
step: the range (max - min), over the footprint window ``(2 foot_k + 1)^2`` (``footprint_m``
    rounded to an odd number of cells the same way, at least 3), of the known heights minus
    the plane through the cell with the local gradient (below), less ``quantization_m``
    (floored at 0). Deviations from the issue's literal "max height difference inside the
    footprint", with the reasons:
    1. Detrended: a raw max - min makes any slope steeper than atan(max_step / footprint)
       (14 deg at the defaults) a step, and the slope limit meaningless.
    2. Robust gradient: the gradient removed is the mean of the side-adjacent cell height
       differences in the slope window, leaving out differences larger than
       ``max(max_step_m, tan(max_slope) cell) + quantization_m``: such a rise between two
       neighbouring cells is itself a step (beyond what the allowed slope or the rounding
       explains), not terrain slope. A least-squares plane would tilt toward a ledge and
       absorb ``1.5 h / (2 k + 1)`` of it (a 0.3 m ledge reads 0.21 m with the default 5-cell
       window and passes the 0.25 m limit); left out, the ledge keeps its full height. Where
       every difference is left out (a slope steeper than both limits) the fitted plane's
       gradient is used. The slope window, not the footprint, gives the gradient: over the
       footprint's few differences a cluster of rocks just under the limit tilts the estimate
       and hides a rock beside them. Consequence: where ``tan(max_slope) cell`` exceeds
       ``max_step_m`` (1 m cells at 20 deg, or 0.5 m cells above 26.6 deg) rises below
       ``tan(max_slope) cell`` are partly absorbed; use cells of at most max_step_m /
       tan(max_slope_deg) (0.69 m at the defaults).
    3. Quantization allowance: a voxel model's heights are rounded to the voxel, so a
       perfect plane sampled that way shows a residual range of up to one voxel; that much is
       subtracted for models (``quantization_m`` = voxel size). Honest consequence: a 0.5 m
       voxel model cannot see a 0.25 m rock; the rover discovers such rocks on the ground
       (execution uses the true map, quantization 0).
    4. Never more than the raw range: the detrended range is capped by the footprint's raw
       max - min (the issue's literal step), which no gradient error can exceed: on flat
       ground strewn with rocks just under the limit, the rocks tilt the estimated gradient
       and the detrended range alone would invent a step taller than any rock there.
    5. The route's centre line is tested, the footprint through the window: the rover is
       checked only in the cells its centre enters (`driving`), but a cell's step is the
       range over its footprint window, which at the defaults is the footprint plus one cell
       (1.5 m for 1 m on 0.5 m cells; on 1 m cells the 3-cell minimum, wider), so it holds
       the footprint of a rover centred anywhere in the cell (axis-aligned; tested). What
       this misses, measured on the `mission` preset: its executed 1 m footprints reach over
       3-6 rocks of 0.26-0.34 m a run (rocks narrower than the lattice are one raised
       post), their centre lines 0.55-0.75 m from the rock.
       Two causes, both the cell size: (a) a true cell's height is its highest sample (so a
       rock on a cell edge is caught on both sides), on a slope its uphill corner, while the
       rock stays where it is: detrended at the cell centres, a rock reads up to one cell's
       rise (|gx| + |gy|, 0.06-0.27 m there) lower in the windows uphill of it, and 4-10 of
       the 12 cells around each such rock pass; (b) on a diagonal heading the footprint's
       corners reach (sqrt(2) - 1) / 2 footprint (0.21 m) past the window. An exact test
       needs the surface below the cell size, and the cell map is what planning, the
       geodesics and the voxel models share. A window that holds the diagonal footprint
       (5 cells) flags these rocks, but blocks 31 % more of the paper scene's true map
       (24,406 -> 32,036 cells), changes the hazard cells the `paper` preset's straight
       naive lanes cross (805 -> 1361) and puts 1129 (naive) and 420 (informed) newly
       blocked cells on the mission's executed paths. For a margin, lower `max_step_m` by
       the terrain's rise per cell or raise `footprint_m`.
    Unknown cells in the window are left out; an unknown cell gets no STEP flag of its own.
flags (uint8 bits): FLAG_SLOPE if slope > max_slope_deg, FLAG_STEP if step > max_step_m
    (both on known cells only), FLAG_UNKNOWN if the column is unknown (or its plane is
    undetermined), FLAG_KEEPOUT if the cell centre is closer than keepout_radius to
    keepout_center (the pit rim plus the keep-out ring, section 4.4, as a hazard).
cost: metres driven per horizontal metre: ``1 / cos(slope)`` (the 3-D length over the
    slope), times ``unknown_cost`` on unknown cells; +inf where SLOPE, STEP or KEEPOUT, and
    on unknown cells with ``unknown="impassable"``.

`hazard_map_jit` is the jitted kernel; its thresholds are traced scalars, so one compiled
kernel serves every threshold and ``jax.vmap`` batches maps or thresholds. `hazard_map`,
`model_hazard_map`, `truth_hazard_map` and `unknown_map` are host wrappers that validate
their inputs (one-line `ConfigError`) and refuse a map with no passable cell.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import DerivedDefaults, choice, number, range_text
from skylight_jax.core.errors import ConfigError
from skylight_jax.voxels import traversal

__all__ = [
    "FLAG_KEEPOUT",
    "FLAG_SHADOW",
    "FLAG_SLOPE",
    "FLAG_STEP",
    "FLAG_UNKNOWN",
    "HazardMap",
    "MapFrame",
    "TerrainConfig",
    "check_footprint",
    "hazard_map",
    "hazard_map_jit",
    "model_hazard_map",
    "surface_from_model",
    "surface_from_scene",
    "truth_hazard_map",
    "unknown_map",
    "window_cells",
]

FLAG_SLOPE, FLAG_STEP, FLAG_UNKNOWN, FLAG_KEEPOUT = 1, 2, 4, 8  # uint8 bits of HazardMap.flags
FLAG_SHADOW = 16  # in shadow at the drive-time sun (TerrainConfig.shadow_elevation_deg)

UNKNOWN_POLICIES = ("cost", "impassable")
CONNECTIVITIES = (8, 16)
# Derived slope window: at least the footprint, and at least this many metres (measured on the
# paper scene, see TerrainConfig).
SLOPE_WINDOW_MIN_M = 2.5


@dataclasses.dataclass(frozen=True)
class TerrainConfig(DerivedDefaults):
    """How the rover judges terrain (issue 13; the paper's rover is a point on a plane).

    footprint_m: side of the rover's square footprint, metres > 0 (assumption: 1.0 m, a
        small rover; the step window covers it, with the limits of the module doc's step
        item 5); its window must fit the map (`check_footprint`).
    max_slope_deg: steepest drivable slope, degrees, in (0, 90] (assumption: 20 deg, typical
        of planetary rovers).
    max_step_m: highest drivable step or rock, metres, > 0 (assumption: 0.25 m; the paper
        calls 0.2-1 m objects hazards).
    slope_window_m: side of the plane-fit window, metres, > 0. None (the default): derived,
        ``max(footprint_m, 2.5 m)``; 2.5 m was chosen by comparing the hazard map of the
        paper scene's ground-truth voxels (0.5 m) with that of its true terrain (module doc):
        narrower windows make the voxel staircase read as slope, wider ones flatten the
        crater walls the rover would meet. It is meant for voxels up to 0.5 m; for coarser
        models set about 5 voxels.
    unknown: how unknown cells are treated: "cost" (passable at unknown_cost per metre) or
        "impassable".
    unknown_cost: cost factor on unknown cells, >= 1, metres per metre.
    connectivity: 8 or 16, the neighbourhood of the geodesic graph (geodesic.py).
    detection_range_m: a true hazard becomes known to the executing rover within this range,
        metres, > 0 (assumption: 8 m, a mast stereo pair).
    snap_radius_m: a waypoint in a hazard moves to the nearest safe cell within this radius,
        metres, >= 0 (else it is skipped and counted).
    execute: drive the plans on the true terrain (the runner).
    shadow_elevation_deg: None (the default: off) or the sun's elevation at the drive time,
        degrees in (0, 90): a solar rover must not enter shadow, so the cells a map predicts
        in shadow at that sun become impassable (FLAG_SHADOW): on the planning map those the
        lander model shadows (`illumination.model_shadow_map`, UNSEEN as unknown: an unknown
        cell keeps the unknown treatment), on the true map the mesh's shadows
        (`illumination.truth_shadow_map`), which the executing rover learns within its
        detection range like any hazard. One sun for the whole drive (a lunar day moves the
        sun ~0.5 deg per hour).
    shadow_azimuth_deg: the sun's azimuth, degrees clockwise from north.
    panel_height_m: metres > 0, the height of the solar panel above the ground (the shadow
        rays start there).
    """

    footprint_m: float = 1.0  # issue 13
    max_slope_deg: float = 20.0  # issue 13
    max_step_m: float = 0.25  # issue 13 (paper: hazards are 0.2-1 m)
    slope_window_m: float | None = None  # derived: max(footprint_m, 2.5 m)
    unknown: str = "cost"
    unknown_cost: float = 2.0
    connectivity: int = 16
    detection_range_m: float = 8.0
    snap_radius_m: float = 2.5
    execute: bool = False
    shadow_elevation_deg: float | None = None
    shadow_azimuth_deg: float = 90.0
    panel_height_m: float = 1.0

    def __post_init__(self):
        c = "TerrainConfig"
        if self.shadow_elevation_deg is not None:
            number(c, "shadow_elevation_deg", self.shadow_elevation_deg, 0.0, 90.0,
                   lo_open=True, hi_open=True, unit="degrees")
        number(c, "shadow_azimuth_deg", self.shadow_azimuth_deg, -360.0, 720.0, unit="degrees")
        number(c, "panel_height_m", self.panel_height_m, 0.0, 10.0, lo_open=True,
               unit="metres")
        m = "metres"
        # No fixed upper bound: what bounds it is the map it runs on (`check_footprint`).
        fp = number(c, "footprint_m", self.footprint_m, 0.0, lo_open=True, unit=m)
        number(c, "max_slope_deg", self.max_slope_deg, 0.0, 90.0, lo_open=True,
               unit="degrees")
        number(c, "max_step_m", self.max_step_m, 0.0, lo_open=True, unit=m)
        derived = {}
        if self.slope_window_m is None:
            derived["slope_window_m"] = max(fp, SLOPE_WINDOW_MIN_M)
        else:
            number(c, "slope_window_m", self.slope_window_m, 0.0, lo_open=True, unit=m)
        self._set_derived(derived)
        choice(c, "unknown", self.unknown, UNKNOWN_POLICIES)
        number(c, "unknown_cost", self.unknown_cost, 1.0, unit="(metres per metre)")
        if isinstance(self.connectivity, bool) or not isinstance(self.connectivity,
                                                                 int | np.integer):
            raise ConfigError(f"TerrainConfig.connectivity must be one of 8, 16, "
                              f"got {self.connectivity!r}")
        choice(c, "connectivity", self.connectivity, CONNECTIVITIES)
        number(c, "detection_range_m", self.detection_range_m, 0.0, lo_open=True, unit=m)
        number(c, "snap_radius_m", self.snap_radius_m, 0.0, unit=m)
        if not isinstance(self.execute, bool | np.bool_):
            raise ConfigError(f"TerrainConfig.execute must be true or false, "
                              f"got {self.execute!r}")


def window_cells(cfg: TerrainConfig, cell: float) -> tuple[int, int]:
    """(fit_k, foot_k): the half-widths, in cells, of the plane-fit and footprint windows.

    Each window is its length (``slope_window_m``, ``footprint_m``) rounded to an odd number
    of cells, at least 3: ``k = max(1, round((length / cell - 1) / 2))``, halves up.
    cell: metres.
    """
    cfg = cfg.resolved()
    fit_k = max(1, math.floor((cfg.slope_window_m / cell - 1) / 2 + 0.5))
    foot_k = max(1, math.floor((cfg.footprint_m / cell - 1) / 2 + 0.5))
    return fit_k, foot_k


def check_footprint(cfg: TerrainConfig, nx: int, ny: int, cell: float) -> None:
    """Refuses a footprint whose window (`window_cells`, at least 3 cells) does not fit a map
    of nx x ny cells of `cell` metres: one-line ConfigError naming terrain.footprint_m and
    the footprints that fit. The host wrappers call it with the map's frame, the experiment
    config with its target area, so a run is refused before it starts."""
    _, foot_k = window_cells(cfg, cell)
    n = min(int(nx), int(ny))
    if 2 * foot_k + 1 <= n:
        return
    where = (f"the footprint window, rounded to an odd number of {cell:g} m cells, must fit "
             f"the map's {nx} x {ny} cells")
    k_max = (n - 1) // 2
    if k_max < 1:
        raise ConfigError(f"terrain.footprint_m: no footprint fits ({where}; the window is at "
                          f"least 3 cells), got {cfg.footprint_m!r}")
    # window_cells gives k <= k_max exactly for footprints below (2 k_max + 2) cells
    allowed = range_text(0.0, (2 * k_max + 2) * cell, lo_open=True, hi_open=True)
    raise ConfigError(f"terrain.footprint_m must be {allowed} metres ({where}), "
                      f"got {cfg.footprint_m!r}")


@dataclasses.dataclass(frozen=True)
class MapFrame:
    """The cells of a hazard map (static, hashable: a `static_argnames` argument).

    x0, y0: centre of cell (0, 0), metres. cell: cell side, metres. nx, ny: cells along x, y.
    Cell ``[i, j]`` is centred at ``(x0 + i cell, y0 + j cell)``.
    """

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    def __post_init__(self):
        c = "MapFrame"
        for name in ("x0", "y0"):
            object.__setattr__(self, name, number(c, name, getattr(self, name), unit="metres"))
        object.__setattr__(self, "cell", number(c, "cell", self.cell, 0.0, lo_open=True,
                                                unit="metres"))
        for name in ("nx", "ny"):
            value = getattr(self, name)
            if isinstance(value, np.integer):
                value = int(value)
            object.__setattr__(self, name, number(c, name, value, 1, integer=True))

    @classmethod
    def from_grid(cls, grid) -> MapFrame:
        """The x-y columns of a `grid.VoxelGrid` (cell = the voxel size)."""
        v = grid.voxel_size
        return cls(grid.origin[0] + 0.5 * v, grid.origin[1] + 0.5 * v, v,
                   int(grid.shape[0]), int(grid.shape[1]))

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny): the shape of every HazardMap field on this frame."""
        return (self.nx, self.ny)

    def centers(self) -> np.ndarray:
        """(nx, ny, 2) float64 cell centres, metres."""
        x = self.x0 + np.arange(self.nx) * self.cell
        y = self.y0 + np.arange(self.ny) * self.cell
        gx, gy = np.meshgrid(x, y, indexing="ij")
        return np.stack([gx, gy], axis=-1)

    def cell_of(self, xy) -> np.ndarray:
        """(..., 2) int64 indices [i, j] of the cells holding points (..., 2) metres; points
        outside the map are clipped to its border cells (see `inside`)."""
        xy = np.asarray(xy, dtype=np.float64)
        i = np.floor((xy[..., 0] - self.x0) / self.cell + 0.5).astype(np.int64)
        j = np.floor((xy[..., 1] - self.y0) / self.cell + 0.5).astype(np.int64)
        return np.stack([np.clip(i, 0, self.nx - 1), np.clip(j, 0, self.ny - 1)], axis=-1)

    def inside(self, xy) -> np.ndarray:
        """(...,) bool: whether points (..., 2) metres lie on the map (half-open cells)."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - self.x0) / self.cell + 0.5
        v = (xy[..., 1] - self.y0) / self.cell + 0.5
        return (u >= 0) & (u < self.nx) & (v >= 0) & (v < self.ny)

    def to_xy(self, ij) -> np.ndarray:
        """(..., 2) float64 cell centres, metres, of integer indices (..., 2)."""
        ij = np.asarray(ij)
        return np.stack([self.x0 + ij[..., 0] * self.cell, self.y0 + ij[..., 1] * self.cell],
                        axis=-1).astype(np.float64)


class HazardMap(NamedTuple):
    """A hazard map; every field (nx, ny), indexed [i, j] (i along x).

    height: float32 metres, the top surface; unknown cells filled from the plane of their
        known neighbours (nan where none is near).
    known: bool, the column's height is measured.
    slope_deg: float32 degrees (of the plane fitted around the cell).
    step_m: float32 metres (residual range over the footprint less the quantization).
    flags: uint8, FLAG_* bits.
    cost: float32 metres per metre, +inf where impassable.
    """

    height: jax.Array
    known: jax.Array
    slope_deg: jax.Array
    step_m: jax.Array
    flags: jax.Array
    cost: jax.Array


# ----------------------------------------------------------------------------- surfaces


@functools.partial(runtime.jit, static_argnames=("grid",))
def surface_from_model(model, grid):
    """The top surface of a voxel model (jitted; vmap it over a batch of models).

    model: (nx, ny, nz) uint8 voxel states (`traversal.OCCUPIED` is surface) or bool
        (ground-truth occupancy), on `grid`.
    grid: the model's `grid.VoxelGrid` (static).
    Returns (height (nx, ny) float32 metres, the centre z of each column's highest OCCUPIED
    voxel, nan where none; known (nx, ny) bool, the column has an OCCUPIED voxel).
    """
    if tuple(model.shape) != tuple(grid.shape):
        raise ConfigError(f"surface_from_model: model must have the grid's shape "
                          f"{tuple(grid.shape)}, got {tuple(model.shape)}")
    occ = model if model.dtype == jnp.bool_ else model == traversal.OCCUPIED
    k = jnp.arange(grid.shape[2], dtype=jnp.int32)
    top = jnp.max(jnp.where(occ, k, -1), axis=-1)
    known = top >= 0
    z = grid.origin[2] + (top.astype(jnp.float32) + 0.5) * grid.voxel_size
    return jnp.where(known, z, jnp.nan).astype(jnp.float32), known


def surface_from_scene(scene, frame: MapFrame, samples: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The true top surface of a scene on a map frame (host, numpy).

    scene: `scene.Scene`. frame: MapFrame. samples: points per cell along each axis, >= 1,
    evenly spanning the cell including its edges (1: the centre only).
    Returns (height (nx, ny) float32 metres, the maximum of the terrain heightfield (the pit
    floor inside the rim) over the samples; known (nx, ny) bool, all True).
    """
    samples = number("surface_from_scene", "samples", samples, 1, 64, integer=True)
    offsets = (np.zeros(1) if samples == 1
               else np.linspace(-0.5, 0.5, samples) * frame.cell)
    c = frame.centers()
    x = c[:, :, 0, None, None] + offsets[None, None, :, None]
    y = c[:, :, 1, None, None] + offsets[None, None, None, :]
    x, y = np.broadcast_arrays(x, y)
    z = scene.terrain.sample(x, y)
    px, py = (float(v) for v in np.asarray(scene.pit_center, dtype=np.float64)[:2])
    inside = np.hypot(x - px, y - py) < scene.pit_radius
    if inside.any():
        z[inside] = scene.floor.sample(x[inside], y[inside])
    height = z.reshape(frame.nx, frame.ny, -1).max(axis=-1).astype(np.float32)
    return height, np.ones(frame.shape, dtype=bool)


# ----------------------------------------------------------------------------- the kernel

# Offsets the kernel's window loops take per loop step: a fixed factor, so the program does not
# grow with the window, and the default windows (a 5-cell fit, the 3 x 3 footprint on 0.5 m
# cells) run as one fused step; one offset a step was 2-3 x slower there (docs/BENCHMARKS.md).
_UNROLL_PASS, _UNROLL_OFFSETS = 5, 9


def _shift(x, t: int, axis: int):
    """y[i] = x[i + t] along `axis`, zero (False) outside (static t)."""
    n = x.shape[axis]
    if abs(t) >= n:
        return jnp.zeros_like(x)
    pad = [(0, 0)] * x.ndim
    pad[axis] = (max(0, -t), max(0, t))
    start = max(0, t)
    return jax.lax.slice_in_dim(jnp.pad(x, pad), start, start + n, axis=axis)


def _pass(xs, lo: int, hi: int, powers, axis: int):
    """One separable pass: ``{p: sum_{t=lo..hi} t^p xs[..., i + t, ...]}`` along `axis` (of
    the last two), zero outside. The array is padded once and the shifts are dynamic slices
    in one `lax.fori_loop` over t, so the trace does not grow with the window (a Python loop
    over t unrolled 2 k + 1 slices a pass, and k follows the footprint). The terms are added
    in the order t = lo..hi, the t = 0 term skipped for p > 0, as the unrolled loop did: the
    sums are its sums to the bit where every product t^p x is exact (|t| <= 2: the windows
    of every preset); wider, XLA may fuse a product and its sum into one FMA in one form and
    not the other (a last-bit difference). Offsets beyond the array add zeros and are left
    out, so a window wider than the map costs no more than the map. O(cells x window)."""
    n = xs.shape[axis]
    lo, hi = max(lo, 1 - n), min(hi, n - 1)
    pad = [(0, 0)] * xs.ndim
    pad[axis] = (max(0, -lo), max(0, hi))
    xp = jnp.pad(xs, pad)
    powers = list(powers)

    def add(t, out):
        sl = jax.lax.dynamic_slice_in_dim(xp, t + max(0, -lo), n, axis=axis)
        tf = t.astype(xs.dtype)
        new = []
        for p, acc in zip(powers, out, strict=True):
            if p == 0:
                new.append(acc + sl)
            else:
                new.append(jnp.where(t != 0, acc + jax.lax.integer_pow(tf, p) * sl, acc))
        return tuple(new)

    out = jax.lax.fori_loop(lo, hi + 1, add, tuple(jnp.zeros_like(xs) for _ in powers),
                            unroll=_UNROLL_PASS)
    return dict(zip(powers, out, strict=True))


def _window_sums(xs, xr: tuple[int, int], yr: tuple[int, int], moments) -> dict:
    """``{(p, q): sum over u in xr, v in yr (inclusive) of u^p v^q xs[..., i + u, j + v]}``.

    xs: (..., nx, ny) float32; u, v are cell offsets (local coordinates keep float32 exact
    for the integer-valued mask sums). Separable: one pass along x per power p, then along
    y, no loop over cells.
    """
    rows = _pass(xs, *xr, sorted({p for p, _ in moments}), xs.ndim - 2)
    out = {}
    for p in sorted({p for p, _ in moments}):
        cols = _pass(rows[p], *yr, sorted({q for pp, q in moments if pp == p}), xs.ndim - 1)
        out.update({(p, q): cols[q] for q in cols})
    return out


def _footprint_extremes(z, known, gx, gy, f: int):
    """Extremes over the footprint window ``(2 f + 1)^2`` of each cell, known cells only:
    (hi, lo) of the heights less the cell's plane ``gx u + gy v`` (u, v the cell offsets in
    the window), (raw_hi, raw_lo) of the heights; -inf / +inf where the window holds no known
    cell.

    z: (nx, ny) float32 metres; known: (nx, ny) bool; gx, gy: (nx, ny) float32 metres per
    cell. One `lax.fori_loop` over the offsets with dynamic slices of the padded arrays: the
    detrending plane is the centre cell's, so this is no fixed-weight window reduction
    (`lax.reduce_window`), and an unrolled Python loop traced (2 f + 1)^2 slices (40,401 for
    a 100 m footprint on 0.5 m cells). Max and min are exact, so the result does not depend
    on the order. O(cells x window^2).
    """
    f32 = jnp.float32
    nx, ny = z.shape
    w = 2 * f + 1
    zp = jnp.pad(z, f)
    kp = jnp.pad(known, f)

    def visit(t, carry):
        hi, lo, raw_hi, raw_lo = carry
        a, b = t // w, t % w  # the offset (u, v) = (a - f, b - f)
        zv = jax.lax.dynamic_slice(zp, (a, b), (nx, ny))
        kv = jax.lax.dynamic_slice(kp, (a, b), (nx, ny))
        r = zv - (gx * (a - f).astype(f32) + gy * (b - f).astype(f32))
        return (jnp.where(kv, jnp.maximum(hi, r), hi), jnp.where(kv, jnp.minimum(lo, r), lo),
                jnp.where(kv, jnp.maximum(raw_hi, zv), raw_hi),
                jnp.where(kv, jnp.minimum(raw_lo, zv), raw_lo))

    up = jnp.full(z.shape, -jnp.inf, f32)
    down = jnp.full(z.shape, jnp.inf, f32)
    return jax.lax.fori_loop(0, w * w, visit, (up, down, up, down), unroll=_UNROLL_OFFSETS)


@functools.partial(runtime.jit, static_argnames=("frame", "fit_k", "foot_k", "unknown_impassable"))
def hazard_map_jit(height, known, max_slope_deg, max_step_m, unknown_cost, quantization_m,
                   keepout_center, keepout_radius, *, frame: MapFrame, fit_k: int,
                   foot_k: int, unknown_impassable: bool) -> HazardMap:
    """The hazard-map kernel (module doc); no validation. vmap over maps or thresholds.

    height: (nx, ny) float metres (any value in unknown cells, finite in known ones).
    known: (nx, ny) bool. max_slope_deg, max_step_m, unknown_cost, quantization_m: scalars
    (degrees, metres, metres per metre, metres). keepout_center: (2,) metres.
    keepout_radius: scalar metres. frame: MapFrame (static). fit_k, foot_k: window half-widths
    in cells (static, `window_cells`). unknown_impassable: static bool.
    Returns a HazardMap.
    """
    f32 = jnp.float32
    cell = f32(frame.cell)
    known = jnp.asarray(known, dtype=bool)
    w = known.astype(f32)
    height = jnp.asarray(height, dtype=f32)
    # Heights relative to the mean known height keep the float32 normal equations accurate.
    n_known = jnp.maximum(jnp.sum(w), 1.0)
    z_ref = jnp.sum(jnp.where(known, height, 0.0)) / n_known
    z = jnp.where(known, height - z_ref, 0.0)

    # --- least-squares plane over the fit window, in cell units (u, v integer offsets)
    k = fit_k
    mw = _window_sums(w, (-k, k), (-k, k), [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)])
    mz = _window_sums(w * z, (-k, k), (-k, k), [(0, 0), (1, 0), (0, 1)])
    s00, s10, s01 = mw[0, 0], mw[1, 0], mw[0, 1]
    s20, s11, s02 = mw[2, 0], mw[1, 1], mw[0, 2]
    z00, z10, z01 = mz[0, 0], mz[1, 0], mz[0, 1]
    # Normal equations [[s20 s11 s10] [s11 s02 s01] [s10 s01 s00]] (a, b, c) = (z10, z01, z00).
    c00 = s02 * s00 - s01 * s01
    c01 = s11 * s00 - s01 * s10
    c02 = s11 * s01 - s02 * s10
    c11 = s20 * s00 - s10 * s10
    c12 = s20 * s01 - s11 * s10
    c22 = s20 * s02 - s11 * s11
    det = s20 * c00 - s11 * c01 + s10 * c02
    # The moments are integers, so a determined plane has det >= 1 relative to its scale;
    # a relative floor rejects round-off on collinear windows.
    fit_ok = (s00 >= 3) & (det > 1e-4 * jnp.maximum(s20 * s02 * s00, 1.0))
    inv_det = jnp.where(fit_ok, 1.0 / jnp.where(fit_ok, det, 1.0), 0.0)
    a = (c00 * z10 - c01 * z01 + c02 * z00) * inv_det  # metres per cell along x
    b = (-c01 * z10 + c11 * z01 - c12 * z00) * inv_det
    c = (c02 * z10 - c12 * z01 + c22 * z00) * inv_det  # the plane at the cell centre
    slope = jnp.where(fit_ok, jnp.degrees(jnp.arctan(jnp.hypot(a, b) / cell)), 0.0)

    mean_known = z00 / jnp.maximum(s00, 1.0)
    fill = jnp.where(fit_ok, c, jnp.where(s00 > 0, mean_known, jnp.nan)) + z_ref
    height_out = jnp.where(known, height, fill)

    # --- the gradient to detrend by: mean adjacent difference, big rises left out (module doc)
    rise = jnp.maximum(max_step_m, jnp.tan(jnp.radians(max_slope_deg)) * cell) + quantization_m
    dzx = _shift(z, 1, 0) - z
    dzy = _shift(z, 1, 1) - z
    okx = known & _shift(known, 1, 0) & (jnp.abs(dzx) <= rise)
    oky = known & _shift(known, 1, 1) & (jnp.abs(dzy) <= rise)
    # differences between cells u and u + 1 lie in the window for u in [-k, k - 1]
    nx_ok, sx = _window_sums(jnp.stack([okx.astype(f32), jnp.where(okx, dzx, 0.0)]),
                             (-k, k - 1), (-k, k), [(0, 0)])[0, 0]
    ny_ok, sy = _window_sums(jnp.stack([oky.astype(f32), jnp.where(oky, dzy, 0.0)]),
                             (-k, k), (-k, k - 1), [(0, 0)])[0, 0]
    gx = jnp.where(nx_ok > 0, sx / jnp.maximum(nx_ok, 1.0), a)
    gy = jnp.where(ny_ok > 0, sy / jnp.maximum(ny_ok, 1.0), b)

    # --- step: residual range over the footprint, never more than the raw range (module doc)
    hi, lo, raw_hi, raw_lo = _footprint_extremes(z, known, gx, gy, foot_k)
    spread = jnp.minimum(hi - lo, raw_hi - raw_lo)
    step = jnp.where(hi >= lo, jnp.maximum(spread - quantization_m, 0.0), 0.0)

    # --- flags and cost
    unknown = ~known | ~fit_ok
    centers = jnp.asarray(frame.centers(), dtype=f32)
    d = jnp.hypot(centers[..., 0] - keepout_center[0], centers[..., 1] - keepout_center[1])
    keepout = d < keepout_radius
    steep = ~unknown & (slope > max_slope_deg)
    stepped = ~unknown & (step > max_step_m)
    flags = (steep.astype(jnp.uint8) * FLAG_SLOPE | stepped.astype(jnp.uint8) * FLAG_STEP
             | unknown.astype(jnp.uint8) * FLAG_UNKNOWN | keepout.astype(jnp.uint8) * FLAG_KEEPOUT)
    blocked = steep | stepped | keepout
    if unknown_impassable:
        blocked = blocked | unknown
    sec = 1.0 / jnp.cos(jnp.radians(slope))
    cost = jnp.where(blocked, jnp.inf, sec * jnp.where(unknown, unknown_cost, 1.0))
    return HazardMap(height_out.astype(f32), known, slope.astype(f32), step.astype(f32),
                     flags, cost.astype(f32))


# ----------------------------------------------------------------------------- host wrappers


def _check_terrain(cfg) -> TerrainConfig:
    if not isinstance(cfg, TerrainConfig):
        raise ConfigError(f"cfg must be a TerrainConfig, got {type(cfg).__name__}")
    return cfg.resolved()


def _check_keepout(name: str, keepout_center, keepout_radius):
    center = np.asarray(keepout_center, dtype=np.float64)
    if center.shape != (2,) or not np.all(np.isfinite(center)):
        raise ConfigError(f"{name}: keepout_center must be 2 finite numbers (metres), "
                          f"got {keepout_center!r}")
    radius = number(name, "keepout_radius", keepout_radius, 0.0, unit="metres")
    return center, radius


def _check_passable(name: str, hm: HazardMap) -> HazardMap:
    cost, flags = jax.device_get((hm.cost, hm.flags))
    if not np.isfinite(cost).any():
        n_unknown = int(np.count_nonzero(flags & FLAG_UNKNOWN))
        n_hazard = int(np.count_nonzero(flags & (FLAG_SLOPE | FLAG_STEP | FLAG_KEEPOUT)))
        raise ConfigError(f"terrain: no passable cell in the target area ({n_unknown} unknown, "
                          f"{n_hazard} hazard cells of {cost.size}); set terrain.unknown='cost' "
                          f"or relax terrain.max_slope_deg / terrain.max_step_m")
    return hm


def hazard_map(height, known, frame: MapFrame, cfg: TerrainConfig, *, keepout_center,
               keepout_radius, quantization_m: float = 0.0) -> HazardMap:
    """The hazard map of a surface (host wrapper over `hazard_map_jit`; module doc).

    height: (nx, ny) float metres, finite in known cells (unknown ones are ignored).
    known: (nx, ny) bool. frame: the map's MapFrame. cfg: TerrainConfig.
    keepout_center: (2,) metres; keepout_radius: metres >= 0 (`paths.keepout_radius`).
    quantization_m: metres >= 0, the height rounding of the source (the voxel size for
    voxel models) subtracted from the step.
    Returns a HazardMap. Raises ConfigError on bad input or when no cell is passable.
    """
    name = "hazard_map"
    runtime.host_only(name, "hazard_map_jit", height, known, keepout_center, keepout_radius,
              quantization_m)
    cfg = _check_terrain(cfg)
    if not isinstance(frame, MapFrame):
        raise ConfigError(f"{name}: frame must be a MapFrame, got {type(frame).__name__}")
    height = np.asarray(height)
    known = np.asarray(known)
    for field, arr in (("height", height), ("known", known)):
        if arr.shape != frame.shape:
            raise ConfigError(f"{name}: {field} must have the frame's shape {frame.shape}, "
                              f"got {arr.shape}")
    if known.dtype != np.bool_:
        raise ConfigError(f"{name}: known must be a bool array, got {known.dtype}")
    if not np.issubdtype(height.dtype, np.floating):
        height = height.astype(np.float32)
    bad = int(np.count_nonzero(known & ~np.isfinite(height)))
    if bad:
        raise ConfigError(f"{name}: height must be finite in known cells, got {bad} "
                          f"non-finite of {int(known.sum())}")
    center, radius = _check_keepout(name, keepout_center, keepout_radius)
    q = number(name, "quantization_m", quantization_m, 0.0, unit="metres")
    check_footprint(cfg, frame.nx, frame.ny, frame.cell)
    fit_k, foot_k = window_cells(cfg, frame.cell)
    hm = runtime.call(hazard_map_jit, height.astype(np.float32), known,
                      np.float32(cfg.max_slope_deg),
                      np.float32(cfg.max_step_m), np.float32(cfg.unknown_cost),
                      np.float32(q), center.astype(np.float32), np.float32(radius),
                      frame=frame, fit_k=fit_k, foot_k=foot_k,
                      unknown_impassable=cfg.unknown == "impassable")
    return _check_passable(name, hm)


def model_hazard_map(model, grid, cfg: TerrainConfig, *, keepout_center,
                     keepout_radius) -> HazardMap:
    """The hazard map of a voxel model on its grid's columns (quantization = voxel size).

    model: (nx, ny, nz) uint8 states or bool occupancy on `grid` (a VoxelGrid).
    """
    runtime.host_only("model_hazard_map", "surface_from_model and hazard_map_jit", model)
    if tuple(np.shape(model)) != tuple(grid.shape):
        raise ConfigError(f"model_hazard_map: model must have the grid's shape "
                          f"{tuple(grid.shape)}, got {tuple(np.shape(model))}")
    height, known = runtime.call(surface_from_model, jnp.asarray(model), grid)
    return hazard_map(height, known, MapFrame.from_grid(grid), cfg,
                      keepout_center=keepout_center, keepout_radius=keepout_radius,
                      quantization_m=grid.voxel_size)


def truth_hazard_map(scene, frame: MapFrame, cfg: TerrainConfig, *, keepout_center,
                     keepout_radius) -> HazardMap:
    """The hazard map of the scene's true terrain (`surface_from_scene`, quantization 0)."""
    height, known = surface_from_scene(scene, frame)
    return hazard_map(height, known, frame, cfg, keepout_center=keepout_center,
                      keepout_radius=keepout_radius)


def with_shadows(hm: HazardMap, shadow) -> HazardMap:
    """The map with the cells of `shadow` ((nx, ny) bool) impassable and flagged
    FLAG_SHADOW (TerrainConfig.shadow_elevation_deg)."""
    m = np.asarray(shadow, bool)
    if m.shape != np.shape(hm.cost):
        raise ConfigError(f"with_shadows: the shadow mask must have the map's shape "
                          f"{np.shape(hm.cost)}, got {m.shape}")
    cost = np.where(m, np.inf, np.asarray(hm.cost)).astype(np.float32)
    flags = (np.asarray(hm.flags) | np.where(m, FLAG_SHADOW, 0)).astype(np.uint8)
    return hm._replace(cost=cost, flags=flags)


def unknown_map(frame: MapFrame, cfg: TerrainConfig, *, keepout_center,
                keepout_radius) -> HazardMap:
    """The map of a rover with no prior (the naive rover): every cell unknown but passable at
    cost 1, the keep-out disk impassable. Heights nan, slopes and steps 0."""
    cfg = _check_terrain(cfg)
    if not isinstance(frame, MapFrame):
        raise ConfigError(f"unknown_map: frame must be a MapFrame, got {type(frame).__name__}")
    center, radius = _check_keepout("unknown_map", keepout_center, keepout_radius)
    c = frame.centers()
    keepout = np.hypot(c[..., 0] - center[0], c[..., 1] - center[1]) < radius
    flags = (FLAG_UNKNOWN | keepout * FLAG_KEEPOUT).astype(np.uint8)
    zeros = np.zeros(frame.shape, np.float32)
    hm = HazardMap(jnp.full(frame.shape, jnp.nan, jnp.float32), jnp.zeros(frame.shape, bool),
                   jnp.asarray(zeros), jnp.asarray(zeros), jnp.asarray(flags),
                   jnp.asarray(np.where(keepout, np.inf, 1.0).astype(np.float32)))
    return _check_passable("unknown_map", hm)
