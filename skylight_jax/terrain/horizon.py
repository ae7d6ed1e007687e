"""Far-field horizons: a coarse DEM of the surroundings and a horizon mask per surface cell.

The voxel models describe only the target area's box, so terrain beyond it (a crater rim a
few hundred metres away, the far wall of a polar crater) casts no shadow in them, and at a
low sun that is most of the shadow (issue 22, item 4: at `polar`, 0.5 deg, 53 % lit with the
box's occluders against 34 % with the whole scene). A mission would have an orbital DEM of the
surroundings (LOLA-like, metres of posting); real polar illumination studies turn it into a
horizon mask per site: the elevation of the skyline in each azimuth sector. This module does
the same.

* `far_field_dem(scene, posting)` (host): the scene's top-visible surface
  (`Scene.heightmap`) resampled on a square lattice of ``posting`` metres over the whole terrain
  square: the orbital product. The runner's default posting is 2 m
  (`illumination.ShadowConfig.far_posting_m`, which gives the measured error of coarser
  ones), between the voxel (0.5 m) and the scene.
* `horizon_mask(dem, points, sectors, exclude=...)` (host wrapper of the jitted
  `horizon_jit`): for each point and each of ``sectors`` azimuths ``k * 360 / sectors``
  (clockwise from north), the horizon elevation: the largest ``atan2(z(s) - z0, s)`` over
  samples at horizontal distances ``s = step, 2 step, ...`` (``step = posting / 2``, out to
  where the farthest ray leaves the DEM) along the azimuth, z bilinear in the DEM. Samples
  outside the DEM, and samples inside the ``exclude`` box's x-y footprint (the near field,
  which the voxel model answers for), are skipped; an azimuth with no sample has horizon
  -90 deg.
* `HorizonMask.elevation_at(azimuths_deg)`: the horizon at any azimuth, linear between the two
  neighbouring sector centres (exact at a centre); `HorizonMask.shadowed(suns)`: where the sun
  is at or below it.

Assumptions: the Moon is flat over the scene (the curvature drop at 400 m is 5 cm); the sun
is a point (no penumbra from its 0.53 deg disc); the DEM holds no overhangs (a heightfield),
which is true of the terrain outside any pit. Angles are degrees at the API edge, radians
inside. Frame: x east, y north, z up, metres.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import number
from skylight_jax.core.errors import ConfigError

__all__ = ["FarFieldDem", "HorizonMask", "far_field_dem", "horizon_jit", "horizon_mask"]

# Horizon where an azimuth has no far-field sample: nothing there can shadow (radians).
_NO_HORIZON = -0.5 * math.pi


class FarFieldDem(NamedTuple):
    """A heightfield on a square lattice: ``z[iy, ix]`` at ``(x0 + ix posting, y0 + iy
    posting)``; z (ny, nx) float32 metres, x0, y0, posting metres (Python floats)."""

    z: np.ndarray
    x0: float
    y0: float
    posting: float


def far_field_dem(scene, posting: float) -> FarFieldDem:
    """The scene's top-visible surface resampled every `posting` metres over the whole
    terrain square (`Scene.heightmap`): the orbital DEM a mission would have. Host, numpy.

    posting: metres in (0, terrain_size]. Returns a FarFieldDem (float32 heights).
    """
    size = float(scene.config.terrain_size)
    posting = number("far_field_dem", "posting", posting, 0.0, size, lo_open=True,
                     unit="metres (at most the scene's terrain_size)")
    xs, ys, z = scene.heightmap(spacing=posting)
    return FarFieldDem(np.asarray(z, np.float32), float(xs[0]), float(ys[0]), posting)


def _bilinear(z, x0, y0, h, x, y):
    """Heights at (x, y) and whether they lie on the lattice (both (...,))."""
    ny, nx = z.shape
    fx, fy = (x - x0) / h, (y - y0) / h
    on = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
    fx, fy = jnp.clip(fx, 0.0, nx - 1.0), jnp.clip(fy, 0.0, ny - 1.0)
    ix = jnp.minimum(jnp.floor(fx).astype(jnp.int32), nx - 2)
    iy = jnp.minimum(jnp.floor(fy).astype(jnp.int32), ny - 2)
    tx, ty = fx - ix, fy - iy
    z0 = z[iy, ix] * (1 - tx) + z[iy, ix + 1] * tx
    z1 = z[iy + 1, ix] * (1 - tx) + z[iy + 1, ix + 1] * tx
    return z0 * (1 - ty) + z1 * ty, on


@functools.partial(runtime.jit, static_argnames=("n_steps", "chunk_size"))
def horizon_jit(z, x0, y0, posting, points, azimuths_rad, box_lo, box_hi, step, *,
                n_steps: int, chunk_size: int):
    """Jittable horizon elevations (no input checks): (k, n) float32 radians.

    z: (ny, nx) float DEM heights (`FarFieldDem`); x0, y0, posting: () float metres.
    points: (n, 3) float metres, where the horizon is seen from. azimuths_rad: (k,) float,
    clockwise from north. box_lo, box_hi: (2,) float metres, the x-y footprint whose samples
    are skipped (the near field; an empty box, lo >= hi, skips none). step: () float metres
    between samples. n_steps: static, samples per azimuth. chunk_size: static, points per
    `lax.map` step (bounds memory at chunk_size * k * n_steps floats). Single-point kernel
    vmapped over azimuths, chunked over points; the result does not depend on chunk_size.
    """
    z = jnp.asarray(z, jnp.float32)
    step = jnp.asarray(step, jnp.float32)
    s = step * jnp.arange(1, n_steps + 1, dtype=jnp.float32)
    box_lo = jnp.asarray(box_lo, jnp.float32)
    box_hi = jnp.asarray(box_hi, jnp.float32)

    def one(p, az):
        x = p[0] + s * jnp.sin(az)
        y = p[1] + s * jnp.cos(az)
        zs, on = _bilinear(z, x0, y0, posting, x, y)
        near = (x >= box_lo[0]) & (x < box_hi[0]) & (y >= box_lo[1]) & (y < box_hi[1])
        # the largest slope, then one arctan: atan is monotonic, and a slope costs less
        slope = jnp.max(jnp.where(on & ~near, (zs - p[2]) / s, -jnp.inf))
        return jnp.where(jnp.isfinite(slope), jnp.arctan(slope), _NO_HORIZON)

    per_point = jax.vmap(one, in_axes=(None, 0))
    out = jax.lax.map(lambda p: per_point(p, jnp.asarray(azimuths_rad, jnp.float32)),
                      jnp.asarray(points, jnp.float32), batch_size=chunk_size)
    return out.T


@functools.partial(runtime.jit, static_argnames=("mesh", "n_steps", "chunk_size"))
def _horizon_sharded(z, x0, y0, posting, points, azimuths_rad, box_lo, box_hi, step, *,
                     mesh, n_steps: int, chunk_size: int):
    """`horizon_jit` with the points split over the devices of a 1-D mesh: (n, k), rows in
    the points' order (every device runs the same kernel on its rows)."""

    def per_device(pts, *rest):
        return horizon_jit(*rest[:4], pts, *rest[4:], n_steps=n_steps,
                           chunk_size=chunk_size).T

    split = (True,) + (False,) * 8
    return runtime.split_map(per_device, mesh, split)(
        points, z, x0, y0, posting, azimuths_rad, box_lo, box_hi, step)


def _reach(dem: FarFieldDem, points: np.ndarray) -> float:
    """Metres: the farthest any point is from a corner of the DEM (no ray from a point
    leaves the lattice later)."""
    ny, nx = dem.z.shape
    cx = np.array([dem.x0, dem.x0 + (nx - 1) * dem.posting])
    cy = np.array([dem.y0, dem.y0 + (ny - 1) * dem.posting])
    dx = np.max(np.abs(points[:, 0:1] - cx[None]), axis=1)
    dy = np.max(np.abs(points[:, 1:2] - cy[None]), axis=1)
    return float(np.max(np.hypot(dx, dy))) if len(points) else 0.0


class HorizonMask(NamedTuple):
    """Horizon elevation per azimuth sector and point: elevation_deg (k, n) float32 degrees
    at the sector centres azimuths_deg (k,) = ``j * 360 / k`` clockwise from north."""

    azimuths_deg: np.ndarray
    elevation_deg: np.ndarray

    def elevation_at(self, azimuths_deg) -> np.ndarray:
        """(m, n) float64 degrees: the horizon toward each azimuth (m,), linear in azimuth
        between the two neighbouring sector centres (circularly)."""
        k = len(self.azimuths_deg)
        width = 360.0 / k
        f = np.mod(np.asarray(azimuths_deg, np.float64).reshape(-1), 360.0) / width
        j0 = np.floor(f).astype(np.int64) % k
        t = (f - np.floor(f))[:, None]
        e = np.asarray(self.elevation_deg, np.float64)
        return e[j0] * (1 - t) + e[(j0 + 1) % k] * t

    def shadowed(self, suns) -> np.ndarray:
        """(m, n) bool: the sun (m, 3) unit vectors toward it) at or below the horizon."""
        s = np.asarray(suns, np.float64).reshape(-1, 3)
        az = np.degrees(np.arctan2(s[:, 0], s[:, 1]))
        el = np.degrees(np.arcsin(np.clip(s[:, 2] / np.linalg.norm(s, axis=1), -1, 1)))
        return el[:, None] <= self.elevation_at(az)


def horizon_mask(dem: FarFieldDem, points, sectors: int, *, exclude=None,
                 step_m: float | None = None, chunk_size: int | None = None) -> HorizonMask:
    """The far-field horizon of each point in `sectors` azimuth sectors (module doc).

    dem: a FarFieldDem. points: (n, 3) float metres. sectors: integer in [4, 3600].
    exclude: ((xmin, ymin), (xmax, ymax)) metres, the near field's footprint (e.g. the voxel
    grid's box: ``(grid.lower[:2], grid.upper[:2])``), or None (every sample counts).
    step_m: metres between samples along an azimuth, in (0, posting] (default posting / 2).
    chunk_size: points per `lax.map` step (default: 256). Host wrapper: ConfigError (one line
    naming the field) on bad input.
    """
    name = "horizon_mask"
    if not isinstance(dem, FarFieldDem):
        raise ConfigError(f"{name}.dem must be a FarFieldDem, got {type(dem).__name__}")
    k = number(name, "sectors", sectors, 4, 3600, integer=True)
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ConfigError(f"{name}.points must be finite with shape (n, 3), got shape "
                          f"{p.shape}")
    if exclude is None:
        lo, hi = np.zeros(2), np.zeros(2)  # an empty box
    else:
        lo, hi = (np.asarray(b, np.float64).reshape(-1)[:2] for b in exclude)
    chunk = 256 if chunk_size is None else number(name, "chunk_size", chunk_size, 1,
                                                  integer=True)
    step = 0.5 * dem.posting if step_m is None else number(
        name, "step_m", step_m, 0.0, dem.posting, lo_open=True, unit="metres (the posting)")
    n_steps = max(1, int(math.ceil(_reach(dem, p) / step)))
    az = 360.0 * np.arange(k) / k
    args = (dem.z, np.float32(dem.x0), np.float32(dem.y0), np.float32(dem.posting),
            p.astype(np.float32), np.radians(az).astype(np.float32), lo.astype(np.float32),
            hi.astype(np.float32), np.float32(step))
    kw = dict(n_steps=n_steps, chunk_size=int(chunk))
    # The points dealt to the local devices (one XLA:CPU device runs on one core), padded to
    # whole chunks per device: every device then runs the same chunk program, and the
    # horizon does not depend on the device count to the last bit (XLA's code for a shorter
    # chunk may round differently).
    mesh = runtime.mesh() or runtime.batch_mesh(jax.local_devices()[:1])
    n_dev = mesh.devices.size
    pad = -len(p) % (n_dev * kw["chunk_size"])
    pts = np.concatenate([args[4], np.repeat(args[4][-1:], pad, axis=0)])
    rest = args[:4] + args[5:]
    out = runtime.call(_horizon_sharded, *rest[:4], runtime.deal(pts, mesh), *rest[4:],
                       mesh=mesh, **kw)
    out = np.asarray(runtime.gather_to_first(mesh, out))[:len(p)].T
    return HorizonMask(az, np.degrees(out).astype(np.float32))
