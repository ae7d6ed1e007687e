"""Accuracy metrics beside coverage: false occupancy, surface error, pose error.

Coverage (traversal.coverage, the paper's metric, section 4.1) only counts true voxels that were
found; it is blind to misplaced data. Under pose or range errors a model can keep its coverage
and still be wrong, so these measure the wrong part:

- `false_occupied_rate`: the share of OCCUPIED model voxels farther than one voxel from the
  true surface (not inside a 3x3x3 dilation of the truth; `traversal.false_occupied_rate`).
- `surface_error`: distances from model points (LIDAR returns, or voxel centres) to the true
  mesh, exact point-to-triangle distances for triangles within ``max_dist`` (found through a
  `registration.BucketGrid` of triangle boxes); farther points count as ``max_dist`` (a lower
  bound) and are reported as a fraction.
  `surface_distances` gives the per-point distances.
- `pose_error_stats`: position and heading error statistics along a traverse.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.voxels import traversal

from .registration import bucket_candidates, build_bucket_grid

__all__ = [
    "PoseErrorStats",
    "SurfaceError",
    "dilate",
    "false_occupied_rate",
    "point_triangle_distance",
    "pose_error_stats",
    "surface_distances",
    "surface_error",
]


def dilate(mask):
    """3x3x3 binary dilation of a (nx, ny, nz) bool array: `traversal.dilate` with radius 1."""
    return traversal.dilate(mask, 1)


def false_occupied_rate(model, truth) -> float:
    """Share of OCCUPIED model voxels not within one voxel (26-neighbourhood) of the truth.

    model: (nx, ny, nz) uint8 voxel states; truth: (nx, ny, nz) bool ground-truth occupancy
    on the same grid. Returns a float in [0, 1] (0.0 for a model with nothing occupied).
    `traversal.false_occupied_rate` with tolerance 1 (the one implementation).
    """
    return traversal.false_occupied_rate(model, truth, 1)


def point_triangle_distance(p, a, b, c):
    """Euclidean distance from a point to a triangle (Ericson, Real-Time Collision Detection 5.1.5).

    p, a, b, c: (..., 3) float, metres (broadcast). Returns (...) metres. Degenerate triangles
    reduce to their edges' distances.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = jnp.sum(ab * ap, -1), jnp.sum(ac * ap, -1)
    bp = p - b
    d3, d4 = jnp.sum(ab * bp, -1), jnp.sum(ac * bp, -1)
    cp = p - c
    d5, d6 = jnp.sum(ab * cp, -1), jnp.sum(ac * cp, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def sdiv(n, d):
        return n / jnp.where(d == 0, 1.0, d)

    denom = va + vb + vc
    v_in, w_in = sdiv(vb, denom), sdiv(vc, denom)
    q = a + v_in[..., None] * ab + w_in[..., None] * ac
    # Edge regions (the clamped projections), then vertex regions, in Ericson's order reversed
    # so that the earlier tests win.
    t_bc = sdiv(d4 - d3, (d4 - d3) + (d5 - d6))
    q = jnp.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None],
                  b + t_bc[..., None] * (c - b), q)
    t_ac = sdiv(d2, d2 - d6)
    q = jnp.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + t_ac[..., None] * ac, q)
    q = jnp.where(((d6 >= 0) & (d5 <= d6))[..., None], c, q)
    t_ab = sdiv(d1, d1 - d3)
    q = jnp.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + t_ab[..., None] * ab, q)
    q = jnp.where(((d3 >= 0) & (d4 <= d3))[..., None], b, q)
    q = jnp.where(((d1 <= 0) & (d2 <= 0))[..., None], a, q)
    # Degenerate (zero-area) triangles: the minimum over the three edges.
    area2 = jnp.sum(jnp.cross(ab, ac) ** 2, -1)
    dist = jnp.linalg.norm(p - q, axis=-1)

    def seg(u, v):
        uv = v - u
        t = jnp.clip(sdiv(jnp.sum((p - u) * uv, -1), jnp.sum(uv * uv, -1)), 0.0, 1.0)
        return jnp.linalg.norm(p - (u + t[..., None] * uv), axis=-1)

    edges = jnp.minimum(jnp.minimum(seg(a, b), seg(b, c)), seg(a, c))
    return jnp.where(area2 > 0, dist, edges)


def _nearest_triangle(tri, grid, max_dist, p):
    ids = bucket_candidates(grid, p)
    t = tri[jnp.maximum(ids, 0)]
    d = point_triangle_distance(p, t[:, 0], t[:, 1], t[:, 2])
    d = jnp.where(ids >= 0, d, jnp.inf)
    return jnp.minimum(jnp.min(d), max_dist)


@functools.partial(runtime.jit, static_argnames=("chunk_size",))
def _distances(tri, grid, max_dist, points, *, chunk_size):
    fn = functools.partial(_nearest_triangle, tri, grid, max_dist)
    return jax.lax.map(fn, points, batch_size=chunk_size)


class SurfaceError(NamedTuple):
    """Point-to-true-surface error statistics (metres)."""

    mean: float
    p95: float
    median: float
    max: float
    beyond: float  # fraction of points with no triangle within max_dist (counted as max_dist)
    n: int
    rms: float


def surface_distances(points, vertices, faces, *, valid=None, max_dist: float = 2.0,
                      chunk_size: int | None = None) -> np.ndarray:
    """Distance from each point to a triangle mesh, capped at max_dist (host wrapper).

    points: (n, 3) metres; vertices: (v, 3) metres and faces: (f, 3) int of the true mesh;
    valid: optional (n,) bool. Returns (k,) float64 metres for the k valid, finite points,
    in their order; a point farther than max_dist from every triangle gets max_dist. See
    `surface_error` for the arguments.
    """
    if not (isinstance(max_dist, int | float) and math.isfinite(max_dist) and max_dist > 0):
        raise ValueError(f"surface_error.max_dist must be a finite number > 0, got {max_dist!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"surface_error.points must be (n, 3), got shape {pts.shape}")
    keep = np.all(np.isfinite(pts), axis=1)
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != pts.shape[:1]:
            raise ValueError(f"surface_error.valid must have shape {pts.shape[:1]}, got "
                             f"{valid.shape}")
        keep &= valid
    pts = pts[keep]
    if pts.shape[0] == 0:
        raise ValueError("surface_error.points has no valid points")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri = vertices[faces]
    lo_t, hi_t = tri.min(axis=1), tri.max(axis=1)
    lo_p, hi_p = pts.min(axis=0) - max_dist, pts.max(axis=0) + max_dist
    near = np.all((hi_t >= lo_p) & (lo_t <= hi_p), axis=1)
    if not near.any():
        return np.full(pts.shape[0], float(max_dist))
    tri, lo_t, hi_t = tri[near], lo_t[near], hi_t[near]
    if chunk_size is None:
        chunk_size = runtime.policy().query_chunk
    grid = build_bucket_grid(lo_t, hi_t, max_dist, max_bucket_size=256,
                             max_cells_per_item=1 << 16)
    out = runtime.call(_distances, jnp.asarray(tri, jnp.float32), grid, jnp.float32(max_dist),
                       jnp.asarray(pts, jnp.float32), chunk_size=chunk_size)
    return np.asarray(out, np.float64)


def surface_error(points, vertices, faces, *, valid=None, max_dist: float = 2.0,
                  chunk_size: int | None = None) -> SurfaceError:
    """Distances from points to a triangle mesh: mean, 95th percentile, median, max, RMS.

    points: (n, 3) metres (e.g. all valid LIDAR returns of a model, or OCCUPIED voxel
    centres); vertices: (v, 3) metres and faces: (f, 3) int of the true mesh (e.g.
    ``scene.mesh.vertices, scene.mesh.faces``); valid: optional (n,) bool.
    max_dist: metres, the reach of the exact search (and the index cell size); points farther
    than this from every triangle count as max_dist and are reported in ``beyond``.
    The mesh is cropped to the points' bounding box plus max_dist before indexing.
    chunk_size: points per `lax.map` step (results do not depend on it; None: the execution
    policy's `query_chunk`).
    """
    d = surface_distances(points, vertices, faces, valid=valid, max_dist=max_dist,
                          chunk_size=chunk_size)
    return SurfaceError(float(d.mean()), float(np.percentile(d, 95)), float(np.median(d)),
                        float(d.max()), float(np.mean(d >= max_dist)), int(d.size),
                        float(np.sqrt(np.mean(d * d))))


class PoseErrorStats(NamedTuple):
    """Pose error statistics along a traverse (metres, degrees)."""

    pos_mean: float
    pos_rms: float
    pos_p95: float
    pos_max: float
    pos_final: float
    horiz_mean: float
    heading_mean_deg: float  # mean absolute heading (pan) error
    heading_p95_deg: float
    n: int


def _position_heading(x):
    if hasattr(x, "position"):
        return np.asarray(x.position, np.float64), np.asarray(x.pan, np.float64)
    return np.asarray(x, np.float64), None


def pose_error_stats(true_poses, est_poses) -> PoseErrorStats:
    """Position and heading errors of estimated poses against the true ones.

    true_poses, est_poses: two `sensors.Pose` (position (k, 3), pan (k,)) or two (k, 3)
    position arrays, in traverse order. Heading statistics are NaN for bare positions.
    """
    tp, th = _position_heading(true_poses)
    ep, eh = _position_heading(est_poses)
    tp, ep = tp.reshape(-1, 3), ep.reshape(-1, 3)
    if tp.shape != ep.shape or tp.shape[0] == 0:
        raise ValueError(f"pose_error_stats: true and estimated positions must be the same "
                         f"non-empty (k, 3), got {tp.shape} and {ep.shape}")
    err = np.linalg.norm(ep - tp, axis=1)
    horiz = np.linalg.norm(ep[:, :2] - tp[:, :2], axis=1)
    if th is not None and eh is not None:
        dh = np.abs(np.angle(np.exp(1j * (eh.reshape(-1) - th.reshape(-1)))))
        h_mean, h_p95 = float(np.degrees(dh.mean())), float(np.degrees(np.percentile(dh, 95)))
    else:
        h_mean = h_p95 = float("nan")
    return PoseErrorStats(float(err.mean()), float(np.sqrt(np.mean(err ** 2))),
                          float(np.percentile(err, 95)), float(err.max()), float(err[-1]),
                          float(horiz.mean()), h_mean, h_p95, int(err.size))
