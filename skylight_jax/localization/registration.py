"""Scan-to-model registration: align rover scans to a reference surface with optax.

Beyond the paper (its section 7 names localization as future work): a rover scan taken from a
drifted pose estimate is misplaced by a rigid transform; aligning it to the lander model (or to
the model accumulated so far) recovers that transform, and the corrected scans feed carving.

Pipeline, host builders separate from jittable queries:

- `build_bucket_grid` (host, numpy): a sorted cell list filing items (points or triangle
  bounding boxes) into ``(cells, bucket_size)`` int32 id buckets, one row per non-empty cell;
  static shapes, no hash collisions, an explicit count of dropped entries (the jax-md habit).
- `bucket_candidates` (jittable): the ids stored in the 27 cells around a query point. Any item
  with a point within one ``cell_size`` of the query is among them (if nothing was dropped).
- `build_reference` / `reference_from_model` (host + one jitted normal kernel): a voxel-averaged
  reference point cloud with PCA normals from the neighbours within ``normal_radius``.
- `register` / `register_many` / `register_sequence` (jitted; `register_many` vmapped over scans,
  chunked with `lax.map`): an ICP-style loop. The outer `lax.while_loop` re-associates each scan
  point with its nearest reference point; the inner loop runs a fixed number of optax L-BFGS
  steps (short zoom line search) on the robust (Huber) point-to-plane cost with those
  correspondences fixed, plus an optional quadratic odometry prior. `register_sequence` runs
  the frames of a traverse in order (`lax.scan`), each starting from the last correction;
  `window_scans` groups consecutive frames into one rigid body.
- `apply_corrections` (jittable): the corrected frames, ready for `voxels.carve`/`merge`.

Transforms are world-frame rigid maps ``q' = R(rotvec) q + translation`` (metres, radians);
`apply_transform` applies one and `correct_pose` moves a `sensors.Pose` with it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from skylight_jax.core import runtime
from skylight_jax.core.checks import DerivedDefaults, number
from skylight_jax.voxels.traversal import OCCUPIED

_OFFSETS27 = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------


def rotvec_to_matrix(rotvec):
    """Rodrigues' formula, differentiable at zero.

    rotvec: (..., 3) float, radians (axis times angle).
    Returns (..., 3, 3) rotation matrices.
    """
    rotvec = jnp.asarray(rotvec)
    theta2 = jnp.sum(rotvec * rotvec, axis=-1)
    small = theta2 < 1e-8
    # Double where: the exact branch never sees theta = 0, so its gradient stays finite.
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0,
                                                                                 theta2))
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1),
                   jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    eye = jnp.eye(3, dtype=rotvec.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def apply_transform(rotvec, translation, points):
    """Apply the rigid map ``q' = R(rotvec) q + translation``.

    rotvec: (3,) radians; translation: (3,) metres; points: (..., 3) metres.
    Returns (..., 3) metres. Use `jax.vmap` for one transform per scan.
    """
    r = rotvec_to_matrix(rotvec)
    return points @ r.T + translation


def correct_pose(pose, rotvec, translation):
    """Move a `sensors.Pose` (position, pan, tilt, roll) by a rigid map.

    pose: a Pose NamedTuple (position (..., 3) m, pan/tilt/roll (...) rad); rotvec,
    translation: (..., 3) radians, metres, broadcast against the pose.
    Returns a Pose of the same type whose boresight and image-right vectors are the rotated
    ones (DESIGN.md: ``f = (cos t cos p, cos t sin p, sin t)``, ``r = (sin p, -cos p, 0)``
    turned by ``roll`` about ``f``).
    """
    position = jnp.asarray(pose.position)
    pan, tilt, roll = (jnp.asarray(v) for v in (pose.pan, pose.tilt, pose.roll))
    rot = rotvec_to_matrix(jnp.asarray(rotvec))
    f = jnp.stack([jnp.cos(tilt) * jnp.cos(pan), jnp.cos(tilt) * jnp.sin(pan), jnp.sin(tilt)], -1)
    r0 = jnp.stack([jnp.sin(pan), -jnp.cos(pan), jnp.zeros_like(pan)], -1)
    u0 = jnp.cross(r0, f)
    right = jnp.cos(roll)[..., None] * r0 + jnp.sin(roll)[..., None] * u0
    f2 = jnp.einsum("...ij,...j->...i", rot, f)
    right2 = jnp.einsum("...ij,...j->...i", rot, right)
    pan2 = jnp.arctan2(f2[..., 1], f2[..., 0])
    tilt2 = jnp.arcsin(jnp.clip(f2[..., 2], -1.0, 1.0))
    r02 = jnp.stack([jnp.sin(pan2), -jnp.cos(pan2), jnp.zeros_like(pan2)], -1)
    u02 = jnp.cross(r02, f2)
    roll2 = jnp.arctan2(jnp.sum(right2 * u02, -1), jnp.sum(right2 * r02, -1))
    position2 = jnp.einsum("...ij,...j->...i", rot, position) + jnp.asarray(translation)
    return pose._replace(position=position2.astype(position.dtype),
                         pan=pan2.astype(pan.dtype), tilt=tilt2.astype(tilt.dtype),
                         roll=roll2.astype(roll.dtype))


# ----------------------------------------------------------------------------------------------
# Fixed-shape spatial index
# ----------------------------------------------------------------------------------------------


class BucketGrid(NamedTuple):
    """A sorted cell list of item ids (a pytree of jax arrays; static shapes).

    keys: (c,) int32, sorted linear ids of the non-empty cells within the box ``dims``.
    table: (c, bucket_size) int32 item ids per cell, -1 for an empty slot.
    lo: (3,) int32, the integer index of the box's first cell; dims: (3,) int32 its extent.
    cell_size: () float32, metres.
    dropped: () int32, entries that did not fit their bucket (0 means every query is exact).
    """

    keys: jax.Array
    table: jax.Array
    lo: jax.Array
    dims: jax.Array
    cell_size: jax.Array
    dropped: jax.Array


def build_bucket_grid(lower, upper, cell_size: float, *, bucket_size: int | None = None,
                      max_bucket_size: int = 64, max_cells_per_item: int = 4096) -> BucketGrid:
    """File items into every cell their axis-aligned box touches (host, numpy).

    lower, upper: (m, 3) float, metres, the item boxes (equal for points).
    cell_size: metres. bucket_size: slots per cell (default: the fullest cell, capped at
    `max_bucket_size`; extra entries are dropped, counted and warned about).
    """
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if lower.ndim != 2 or lower.shape[1] != 3 or lower.shape != upper.shape:
        raise ValueError(f"items must be (m, 3) boxes, got {lower.shape} and {upper.shape}")
    if lower.shape[0] == 0:
        raise ValueError("items must hold at least one box, got 0")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("items must be finite")
    if not (math.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be a finite number > 0, got {cell_size!r}")
    lo = np.floor(lower / cell_size).astype(np.int64)
    hi = np.floor(upper / cell_size).astype(np.int64)
    counts = hi - lo + 1
    per_item = np.prod(counts, axis=1)
    if per_item.max() > max_cells_per_item:
        raise ValueError(f"an item touches {int(per_item.max())} cells, more than "
                         f"max_cells_per_item={max_cells_per_item}; use a larger cell_size")
    item = np.repeat(np.arange(lower.shape[0]), per_item)
    start = np.concatenate([[0], np.cumsum(per_item)[:-1]])
    local = np.arange(item.size) - start[item]
    c = counts[item]
    off = np.stack([local // (c[:, 1] * c[:, 2]), (local // c[:, 2]) % c[:, 1], local % c[:, 2]],
                   -1)
    cells = lo[item] + off
    box_lo = cells.min(axis=0)
    dims = cells.max(axis=0) - box_lo + 1
    if np.prod(dims) >= 2**31:
        raise ValueError(f"the items span {dims.tolist()} cells, too many for int32 cell ids; "
                         f"use a larger cell_size")
    rel = cells - box_lo
    key = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
    order = np.lexsort((item, key))
    key, item = key[order], item[order]
    ukeys, first, per_cell = np.unique(key, return_index=True, return_counts=True)
    row = np.repeat(np.arange(ukeys.size), per_cell)
    rank = np.arange(key.size) - first[row]
    fullest = int(per_cell.max())
    if bucket_size is None:
        bucket_size = min(fullest, max_bucket_size)
    keep = rank < bucket_size
    dropped = int((~keep).sum())
    if dropped:
        warnings.warn(f"build_bucket_grid dropped {dropped} entries (fullest cell {fullest} > "
                      f"bucket_size {bucket_size}); queries may miss items", stacklevel=2)
    table = np.full((ukeys.size, bucket_size), -1, dtype=np.int32)
    table[row[keep], rank[keep]] = item[keep]
    return BucketGrid(jnp.asarray(ukeys.astype(np.int32)), jnp.asarray(table),
                      jnp.asarray(box_lo.astype(np.int32)), jnp.asarray(dims.astype(np.int32)),
                      jnp.float32(cell_size), jnp.int32(dropped))


def bucket_candidates(grid: BucketGrid, q):
    """Ids of the items filed in the 27 cells around one query point (jittable).

    q: (3,) float, metres. Returns (27 * bucket_size,) int32 ids, -1 for none. Any item with a
    point within one cell_size of q is among them; points give each id at most once.
    """
    ijk = jnp.floor(q / grid.cell_size).astype(jnp.int32) + jnp.asarray(_OFFSETS27, jnp.int32)
    rel = ijk - grid.lo
    inside = jnp.all((rel >= 0) & (rel < grid.dims), axis=-1)
    key = (rel[:, 0] * grid.dims[1] + rel[:, 1]) * grid.dims[2] + rel[:, 2]
    row = jnp.clip(jnp.searchsorted(grid.keys, key), 0, grid.keys.shape[0] - 1)
    hit = inside & (grid.keys[row] == key)
    return jnp.where(hit[:, None], grid.table[row], -1).reshape(-1)


def _nearest(points, grid: BucketGrid, q):
    """Nearest item point to q among the bucket candidates: (id int32, distance float)."""
    ids = bucket_candidates(grid, q)
    d2 = jnp.sum((points[jnp.maximum(ids, 0)] - q) ** 2, axis=-1)
    d2 = jnp.where(ids >= 0, d2, jnp.inf)
    best = jnp.argmin(d2)
    found = jnp.isfinite(d2[best])
    return jnp.where(found, ids[best], -1), jnp.sqrt(jnp.where(found, d2[best], jnp.inf))


def nearest_points(points, grid: BucketGrid, queries, *, chunk_size: int):
    """Nearest stored point for each query (jittable; exact within one cell_size).

    points: (m, 3) the points the grid was built from; queries: (n, 3) metres; chunk_size:
    queries per `lax.map` step (results do not depend on it; host callers pass the execution
    policy's `query_chunk`).
    Returns ids (n,) int32 (-1 if none within reach) and distances (n,) metres (inf if none).
    """
    fn = functools.partial(_nearest, points, grid)
    return jax.lax.map(fn, queries, batch_size=chunk_size)


# ----------------------------------------------------------------------------------------------
# Reference surface
# ----------------------------------------------------------------------------------------------


class Reference(NamedTuple):
    """A reference surface for registration (a pytree of jax arrays).

    points: (m, 3) float32, metres, voxel-averaged surface samples.
    normals: (m, 3) float32 unit normals (sign arbitrary) from PCA of the neighbours.
    normal_ok: (m,) bool, enough neighbours for a trustworthy normal.
    grid: the `BucketGrid` of `points`; its cell_size bounds the correspondence distance.
    """

    points: jax.Array
    normals: jax.Array
    normal_ok: jax.Array
    grid: BucketGrid


def _voxel_average(points: np.ndarray, spacing: float) -> np.ndarray:
    ijk = np.floor(points / spacing).astype(np.int64)
    _, inverse, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def _normal_one(points, grid, radius, min_neighbors, p):
    ids = bucket_candidates(grid, p)
    nb = points[jnp.maximum(ids, 0)]
    w = ((ids >= 0) & (jnp.sum((nb - p) ** 2, -1) <= radius * radius)).astype(points.dtype)
    count = jnp.sum(w)
    mean = jnp.sum(w[:, None] * nb, 0) / jnp.maximum(count, 1.0)
    d = (nb - mean) * w[:, None]
    cov = d.T @ d / jnp.maximum(count, 1.0)
    evals, evecs = jnp.linalg.eigh(cov)
    # Planar enough: the smallest spread well below the middle one (a line or a blob is not).
    ok = (count >= min_neighbors) & (evals[0] <= 0.5 * evals[1]) & (evals[1] > 0)
    return evecs[:, 0], ok


@functools.partial(runtime.jit, static_argnames=("min_neighbors", "chunk_size"))
def _normals(points, grid, radius, *, min_neighbors, chunk_size):
    fn = functools.partial(_normal_one, points, grid, radius, min_neighbors)
    return jax.lax.map(fn, points, batch_size=chunk_size)


def build_reference(points, *, spacing: float = 0.3, cell_size: float = 1.0,
                    normal_radius: float = 0.75, min_neighbors: int = 6,
                    max_bucket_size: int = 64) -> Reference:
    """Build a registration reference from a surface point cloud (host + one jitted kernel).

    points: (m, 3) float, metres (e.g. lander LIDAR returns); non-finite rows are ignored.
    spacing: metres, points are averaged per cube of this edge (bounds the density, keeps the
        samples on the surface). cell_size: metres, the index cell; correspondences reach at
        most this far. normal_radius: metres, the PCA neighbourhood (<= cell_size).
    """
    for name, v in (("spacing", spacing), ("cell_size", cell_size),
                    ("normal_radius", normal_radius)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise ValueError(f"build_reference.{name} must be a finite number > 0, got {v!r}")
    if normal_radius > cell_size:
        raise ValueError(f"build_reference.normal_radius must be <= cell_size={cell_size}, "
                         f"got {normal_radius}")
    if not (isinstance(min_neighbors, int) and min_neighbors >= 3):
        raise ValueError(f"build_reference.min_neighbors must be an int >= 3, got "
                         f"{min_neighbors!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"build_reference.points must be (m, 3), got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < min_neighbors:
        raise ValueError(f"build_reference.points must hold >= {min_neighbors} finite points, "
                         f"got {pts.shape[0]}")
    pts = _voxel_average(pts, spacing).astype(np.float32)
    grid = build_bucket_grid(pts, pts, cell_size, max_bucket_size=max_bucket_size)
    pj = jnp.asarray(pts)
    normals, ok = runtime.call(_normals, pj, grid, jnp.float32(normal_radius),
                               min_neighbors=min_neighbors,
                               chunk_size=runtime.policy().query_chunk)
    if not bool(jnp.any(ok)):
        raise ValueError("build_reference.points: no point has a planar neighbourhood; the "
                         "reference is too sparse for normal_radius")
    return Reference(pj, normals, ok, grid)


def reference_from_model(model, grid, **kwargs) -> Reference:
    """A reference from the centres of the OCCUPIED voxels of a voxel model (host).

    model: (nx, ny, nz) uint8 voxel states; grid: its `VoxelGrid`. Keyword arguments go to
    `build_reference` (spacing defaults to the voxel size). Voxel centres quantize the surface
    by up to half a voxel, so prefer `build_reference` on the LIDAR points where you have them.
    """
    model = np.asarray(model)
    if model.shape != tuple(grid.shape):
        raise ValueError(f"reference_from_model.model must have shape {grid.shape}, got "
                         f"{model.shape}")
    ijk = np.argwhere(model == OCCUPIED)
    if ijk.shape[0] == 0:
        raise ValueError("reference_from_model.model has no OCCUPIED voxels")
    kwargs.setdefault("spacing", grid.voxel_size)
    kwargs.setdefault("cell_size", max(2.0 * grid.voxel_size, 1.0))
    kwargs.setdefault("normal_radius", min(1.5 * grid.voxel_size * math.sqrt(3),
                                           kwargs["cell_size"]))
    return build_reference(grid.voxel_centers(ijk), **kwargs)


# ----------------------------------------------------------------------------------------------
# Registration
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RegistrationConfig(DerivedDefaults):
    """Static settings of the registration loop (frozen, hashable; changing one recompiles).

    max_points: scan points used per scan (a fixed pseudo-random subset of the valid ones).
    max_dist: metres, correspondences farther than this are ignored (<= reference cell_size).
    huber_delta: metres, the point-to-plane residual where the Huber loss turns linear.
    max_outer: re-association (ICP) iterations at most. inner_steps: L-BFGS steps per
        association. memory_size: L-BFGS history.
        linesearch_steps: function evaluations of each step's zoom line search at most.
    tol_trans: metres, tol_rot_deg: degrees; converged when one outer iteration moves the pose
        by less than both.
    min_inliers: correspondences needed to move the pose at all (else it stays at the initial
        guess and `converged` is False); None (the default): 50, or max_points if fewer.
        min_inlier_fraction: the same as a share of the used
        points (a scan mostly outside the reference is not trusted).
    prior_weight: dimensionless weight of a quadratic pull ``0.5 w |x - x0|^2`` toward the
        initial guess (both halves of the pose x in metres of point motion) added to the mean
        Huber cost (m^2); 0 = none. It keeps directions that a scan of flat ground cannot
        observe at the odometry estimate.
    max_correction: metres, the largest accepted change from the initial guess (translation
        and scaled rotation together); a larger result is rejected (the pose stays at the
        initial guess, `converged` is False). inf = no limit.
    """

    max_points: int = 2048
    max_dist: float = 1.0
    huber_delta: float = 0.2
    max_outer: int = 30
    inner_steps: int = 10
    memory_size: int = 6
    linesearch_steps: int = 4
    tol_trans: float = 5e-4
    tol_rot_deg: float = 5e-3
    min_inliers: int | None = None  # derived: 50, at most max_points
    min_inlier_fraction: float = 0.0
    prior_weight: float = 0.0
    max_correction: float = math.inf

    def __post_init__(self):
        c = "RegistrationConfig"
        for name in ("max_points", "max_outer", "inner_steps", "memory_size",
                     "linesearch_steps"):
            number(c, name, getattr(self, name), 1, integer=True)
        for name, unit in (("max_dist", "metres"), ("huber_delta", "metres"),
                           ("tol_trans", "metres"), ("tol_rot_deg", "degrees")):
            number(c, name, getattr(self, name), 0, lo_open=True, unit=unit)
        number(c, "min_inlier_fraction", self.min_inlier_fraction, 0, 1)
        number(c, "prior_weight", self.prior_weight, 0, 1e6)
        if self.max_correction != math.inf:
            number(c, "max_correction", self.max_correction, 0, lo_open=True,
                   unit="metres (or inf)")
        if self.min_inliers is not None:
            number(c, "min_inliers", self.min_inliers, 1, self.max_points, integer=True,
                   unit="(max_points)")
        self._set_derived({"min_inliers": min(50, self.max_points)})  # None: min(50, max_points)


class Registration(NamedTuple):
    """Result of registering scans (leading batch axes as the input).

    rotvec: (..., 3) radians and translation: (..., 3) metres of the world-frame correction
        ``q_corrected = R(rotvec) q + translation``.
    residual: (...) metres, RMS point-to-plane residual of the final inliers (inf if none).
    inlier_fraction: (...) fraction of the used scan points with a correspondence.
    inliers: (...) int32 number of those points (the pose moved only if >= min_inliers).
    iterations: (...) int32 outer iterations run. converged: (...) bool, the pose stopped
        moving (within tol) before max_outer.
    """

    rotvec: jax.Array
    translation: jax.Array
    residual: jax.Array
    inlier_fraction: jax.Array
    inliers: jax.Array
    iterations: jax.Array
    converged: jax.Array


def _huber(r, delta):
    a = jnp.abs(r)
    return jnp.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def _select(valid, max_points):
    """A fixed pseudo-random subset of valid rays: indices (max_points,), mask."""
    n = valid.shape[0]
    perm = jnp.asarray(np.random.default_rng(0).permutation(n), jnp.int32)
    (pos,) = jnp.nonzero(valid[perm], size=max_points, fill_value=n)
    ok = pos < n
    return perm[jnp.minimum(pos, n - 1)], ok


def _register_one(ref: Reference, points, valid, rotvec0, trans0, cfg: RegistrationConfig):
    sel, mask = _select(valid, cfg.max_points)
    q = points[sel].astype(jnp.float32)
    fmask = mask.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(fmask), 1.0)
    centre = jnp.sum(q * fmask[:, None], 0) / count
    # Rotation parameters are scaled by the scan's radius so both halves of x are metres of
    # point motion: L-BFGS then sees a well-conditioned problem.
    scale = jnp.maximum(jnp.sqrt(jnp.sum(jnp.sum((q - centre) ** 2, -1) * fmask) / count), 1.0)
    qc = q - centre
    r0 = rotvec_to_matrix(rotvec0)
    x0 = jnp.concatenate([r0 @ centre + trans0 - centre, rotvec0 * scale])

    def moved(x):
        return qc @ rotvec_to_matrix(x[3:] / scale).T + centre + x[:3]

    def associate(x):
        qx = moved(x)
        ids, dist = jax.vmap(functools.partial(_nearest, ref.points, ref.grid))(qx)
        safe = jnp.maximum(ids, 0)
        w = mask & (ids >= 0) & (dist <= cfg.max_dist) & ref.normal_ok[safe]
        return ref.points[safe], ref.normals[safe], w.astype(jnp.float32)

    def cost(x, p, n, w):
        r = jnp.sum(n * (moved(x) - p), -1)
        data = jnp.sum(w * _huber(r, cfg.huber_delta)) / jnp.maximum(jnp.sum(w), 1.0)
        # The odometry prior: directions the scan cannot constrain stay at the initial guess.
        return data + 0.5 * cfg.prior_weight * jnp.sum((x - x0) ** 2)

    # A short zoom line search: under vmap every scan waits for the slowest one's search, and
    # plain unit L-BFGS steps (no search) diverge on the first associations.
    search = optax.scale_by_zoom_linesearch(max_linesearch_steps=cfg.linesearch_steps)
    opt = optax.lbfgs(memory_size=cfg.memory_size, linesearch=search)

    def inner(x, p, n, w):
        f = functools.partial(cost, p=p, n=n, w=w)
        vg = optax.value_and_grad_from_state(f)

        def step(_, carry):
            x, state = carry
            value, grad = vg(x, state=state)
            upd, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
            x_new = optax.apply_updates(x, upd)
            # A zero gradient (already optimal) must not turn into NaN through the line search.
            x_new = jnp.where(jnp.all(jnp.isfinite(x_new)), x_new, x)
            return x_new, state

        x, _ = jax.lax.fori_loop(0, cfg.inner_steps, step, (x, opt.init(x)))
        return x

    tol_rot = math.radians(cfg.tol_rot_deg)

    def enough_inliers(w):
        nw = jnp.sum(w)
        return (nw >= cfg.resolved().min_inliers) & (nw >= cfg.min_inlier_fraction * count)

    def cond(c):
        x, it, done = c
        return (it < cfg.max_outer) & ~done

    def body(c):
        x, it, _ = c
        p, n, w = associate(x)
        enough = enough_inliers(w)
        x_new = jnp.where(enough, inner(x, p, n, w), x)
        dt = jnp.linalg.norm(x_new[:3] - x[:3])
        dr = jnp.linalg.norm(x_new[3:] - x[3:]) / scale
        done = (dt < cfg.tol_trans) & (dr < tol_rot) & enough
        return x_new, it + 1, done

    x, iters, done = jax.lax.while_loop(cond, body, (x0, jnp.int32(0), jnp.bool_(False)))
    # A correction far beyond what the odometry can have drifted is a false alignment
    # (self-similar terrain): keep the initial guess.
    accept = jnp.linalg.norm(x - x0) <= cfg.max_correction
    x = jnp.where(accept, x, x0)
    done = done & accept
    p, n, w = associate(x)
    r = jnp.sum(n * (moved(x) - p), -1)
    nw = jnp.sum(w)
    residual = jnp.where(nw > 0, jnp.sqrt(jnp.sum(w * r * r) / jnp.maximum(nw, 1.0)), jnp.inf)
    rotvec = x[3:] / scale
    translation = centre + x[:3] - rotvec_to_matrix(rotvec) @ centre
    converged = done & enough_inliers(w)
    return Registration(rotvec, translation, residual, nw / count, nw.astype(jnp.int32), iters,
                        converged)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def _register_jit(ref, points, valid, rotvec0, trans0, *, cfg):
    return _register_one(ref, points, valid, rotvec0, trans0, cfg)


@functools.partial(runtime.jit, static_argnames=("cfg", "chunk_size"))
def _register_many_jit(ref, points, valid, rotvec0, trans0, *, cfg, chunk_size):
    fn = lambda a: _register_one(ref, a[0], a[1], a[2], a[3], cfg)
    return jax.lax.map(fn, (points, valid, rotvec0, trans0), batch_size=chunk_size)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def _register_sequence_jit(ref, points, valid, rotvec0, trans0, *, cfg):
    def step(carry, a):
        rv, tr = carry
        res = _register_one(ref, a[0], a[1], rv, tr, cfg)
        # A scan without enough correspondences passes its initial guess on; one that hit
        # max_outer still passes its (improved) estimate.
        ok = ((res.inliers >= cfg.resolved().min_inliers)
              & (res.inlier_fraction >= cfg.min_inlier_fraction)
              & jnp.isfinite(res.residual))
        rv = jnp.where(ok, res.rotvec, rv)
        tr = jnp.where(ok, res.translation, tr)
        return (rv, tr), res

    _, out = jax.lax.scan(step, (rotvec0, trans0), (points, valid))
    return out


def _check_inputs(ref: Reference, points, valid, cfg: RegistrationConfig, batched: bool):
    if not isinstance(cfg, RegistrationConfig):
        raise ValueError(f"config must be a RegistrationConfig, got {type(cfg).__name__}")
    pts = np.asarray(points)
    val = np.asarray(valid)
    want = 3 if batched else 2
    if pts.ndim != want or pts.shape[-1] != 3:
        raise ValueError(f"points must be {'(m, n, 3)' if batched else '(n, 3)'}, got shape "
                         f"{pts.shape}")
    if val.shape != pts.shape[:-1] or val.dtype != np.bool_:
        raise ValueError(f"valid must be bool of shape {pts.shape[:-1]}, got {val.dtype} "
                         f"{val.shape}")
    val = val & np.all(np.isfinite(pts), axis=-1)
    n_valid = val.sum(axis=-1)
    if np.any(n_valid == 0):
        bad = np.flatnonzero(np.atleast_1d(n_valid == 0))
        raise ValueError(f"points: scan(s) {bad.tolist()[:10]} have no valid points")
    if not bool(np.any(np.asarray(ref.normal_ok))):
        raise ValueError("reference has no usable points (nothing occupied)")
    if cfg.max_dist > float(ref.grid.cell_size) + 1e-6:
        raise ValueError(f"RegistrationConfig.max_dist must be <= the reference cell_size="
                         f"{float(ref.grid.cell_size)}, got {cfg.max_dist}")
    return jnp.asarray(pts, jnp.float32), jnp.asarray(val)


def _init(init, lead):
    if init is None:
        z = jnp.zeros((*lead, 3), jnp.float32)
        return z, z
    rv, tr = (jnp.broadcast_to(jnp.asarray(v, jnp.float32), (*lead, 3)) for v in init)
    return rv, tr


def register(ref: Reference, points, valid, *, init=None,
             config: RegistrationConfig = RegistrationConfig()) -> Registration:
    """Align one scan to the reference (host checks, then one jitted call).

    points: (n, 3) float, metres, the scan's returns placed with the estimated pose (a window
        of consecutive scans sharing one error can be concatenated into one `points`).
    valid: (n,) bool. init: optional (rotvec (3,), translation (3,)) initial correction.
    Returns a `Registration` whose transform maps the given points onto the reference.
    """
    pts, val = _check_inputs(ref, points, valid, config, batched=False)
    rv, tr = _init(init, ())
    return runtime.call(_register_jit, ref, pts, val, rv, tr, cfg=config)


def register_many(ref: Reference, points, valid, *, init=None,
                  config: RegistrationConfig = RegistrationConfig(),
                  chunk_size: int | None = None) -> Registration:
    """Align a batch of scans independently: one jitted call, vmapped in chunks (`lax.map`).

    points: (m, n, 3) metres; valid: (m, n) bool; init: optional (rotvec, translation), each
    (3,) or (m, 3). chunk_size: scans per vmapped chunk (bounds memory; results do not depend
    on it; None: the execution policy's `scan_chunk`). Returns a `Registration` with leading
    axis (m,).
    """
    if chunk_size is None:
        chunk_size = runtime.policy().scan_chunk
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"register_many.chunk_size must be an int >= 1, got {chunk_size!r}")
    pts, val = _check_inputs(ref, points, valid, config, batched=True)
    rv, tr = _init(init, (pts.shape[0],))
    return runtime.call(_register_many_jit, ref, pts, val, rv, tr, cfg=config,
                        chunk_size=chunk_size)


def register_sequence(ref: Reference, points, valid, *, init=None,
                      config: RegistrationConfig = RegistrationConfig()) -> Registration:
    """Align consecutive scans in order, each starting from the previous scan's correction.

    Odometry drift is a random walk, so the last correction is the best guess for the next
    scan; this keeps large accumulated drift inside the basin of convergence. points:
    (m, n, 3) metres; valid: (m, n) bool; init: optional (rotvec (3,), translation (3,)) for
    the first scan. Returns a `Registration` with leading axis (m,).
    """
    pts, val = _check_inputs(ref, points, valid, config, batched=True)
    rv, tr = _init(init, ())
    return runtime.call(_register_sequence_jit, ref, pts, val, rv, tr, cfg=config)


def window_scans(points, valid, window: int):
    """Group consecutive scans into windows registered as one rigid body (host reshape).

    points: (m, n, 3); valid: (m, n); window: scans per window (m must be a multiple).
    Returns points (m // window, window * n, 3) and valid (m // window, window * n).
    """
    points = jnp.asarray(points)
    valid = jnp.asarray(valid)
    m, n = valid.shape
    if not (isinstance(window, int) and window >= 1 and m % window == 0):
        raise ValueError(f"window_scans.window must be an int >= 1 dividing {m}, got {window!r}")
    return (points.reshape(m // window, window * n, 3), valid.reshape(m // window, window * n))


def apply_corrections(result: Registration, origins, points):
    """Move each frame by its registration correction (jittable, vmapped over frames).

    result: a `Registration` with leading axis (m,); origins, points: (m, n, 3) metres.
    Returns the corrected (origins, points), ready for `voxels.carve` / `voxels.merge`.
    """
    move = jax.vmap(apply_transform)
    return (move(result.rotvec, result.translation, jnp.asarray(origins)),
            move(result.rotvec, result.translation, jnp.asarray(points)))
