"""View scoring: for every candidate view, the voxels it would newly see, from the one
traversal kernel (`traversal.visible_unseen_jit`), and each position's deduplicated ids.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.sensing import sensors
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

__all__ = ["position_voxel_ids", "score_views", "score_views_jit", "score_views_loop",
           "scoring_model", "scoring_spec"]


def scoring_model(model, cfg: PlannerConfig) -> np.ndarray:
    """The model the views are scored on (host): `model` itself, or with
    ``cfg.surface_unknown`` its EMPTY voxels that have an OCCUPIED x or y neighbour set
    UNSEEN. model: (nx, ny, nz) uint8. Returns (nx, ny, nz) uint8."""
    model = np.asarray(model, np.uint8)
    if not cfg.surface_unknown:
        return model
    occ = np.pad(model == traversal.OCCUPIED, ((1, 1), (1, 1), (0, 0)))
    near = occ[:-2, 1:-1] | occ[2:, 1:-1] | occ[1:-1, :-2] | occ[1:-1, 2:]
    return np.where((model == traversal.EMPTY) & near, traversal.UNSEEN, model).astype(np.uint8)


def scoring_spec(spec, cfg: PlannerConfig):
    """The rover lidar spec with `cfg.score_resolution` rays per side (same FOV, range)."""
    return dataclasses.replace(spec, resolution=cfg.score_resolution)


def _bundle(pose, spec):
    """Origins and unit directions of ONE view's rays: two (n_rays, 3) float32 arrays."""
    dirs = sensors.ray_directions(pose, spec)
    return jnp.broadcast_to(pose.position, dirs.shape), dirs


def _view_ids(model, pose, *, grid, spec, gain, depth, ray_chunk):
    """Flat ids of the unseen voxels ONE view would see: (n_rays * depth,) int32, -1 = none."""
    origins, dirs = _bundle(pose, spec)
    ids, _ = traversal.visible_unseen_jit(model, grid, origins, dirs, spec.max_range, gain=gain,
                                       depth=depth, chunk_size=ray_chunk)
    return ids.reshape(-1)


def _ray_chunk(ray_chunk, spec) -> int:
    if ray_chunk is None:
        return runtime.policy().score_chunk_for(spec.n_rays)
    if not (isinstance(ray_chunk, int) and ray_chunk >= 1):
        raise ValueError(f"ray_chunk must be an integer >= 1 or None, got {ray_chunk!r}")
    return ray_chunk


def score_views(model, poses, *, grid: VoxelGrid, spec, gain: str = "first", depth: int = 1,
                chunk_size: int | None = None, ray_chunk: int | None = None):
    """Newly visible voxel ids for a batch of views, all at once (host wrapper).

    model: (nx, ny, nz) uint8 voxel states; poses: `sensors.Pose` with leading shape (n,).
    spec: the (subsampled) lidar spec whose rays are cast; gain/depth: see `PlannerConfig`.
    Returns (n, n_rays * depth) int32 flat voxel ids, -1 where a ray sees nothing new.
    chunk_size: views per `lax.map` step (bounds memory; None: the execution policy's
    `view_chunk`). ray_chunk: rays the traversal steps in lockstep (None: the execution policy's
    `score_chunk_for(spec.n_rays)`). Results do not depend on either. Compiled once per
    signature through `runtime.compiled`; with traced arguments (inside jit) it raises
    TypeError: call `score_views_jit` there.
    """
    runtime.host_only("planning.scoring.score_views", "planning.scoring.score_views_jit",
                        model, poses)
    if chunk_size is None:
        chunk_size = runtime.policy().view_chunk
    kw = dict(grid=grid, spec=spec, gain=gain, depth=depth, chunk_size=chunk_size,
              ray_chunk=_ray_chunk(ray_chunk, spec))
    return runtime.compiled(score_views_jit, model, poses, **kw)(model, poses, **kw)


@functools.partial(runtime.jit, static_argnames=("grid", "spec", "gain", "depth", "chunk_size",
                                             "ray_chunk"))
def score_views_jit(model, poses, *, grid: VoxelGrid, spec, gain: str, depth: int,
                    chunk_size: int, ray_chunk: int):
    """Jittable `score_views`: the same result, with `chunk_size` (views per `lax.map` step)
    and `ray_chunk` (rays in lockstep) explicit static ints.

    The ray bundles of `chunk_size` views (vmapped) go through `traversal.visible_unseen_jit`
    as one batch per `lax.map` step. Views are grouped by tilt before chunking (and put back
    in order after): rays of one tilt end after similar numbers of voxel steps, so fewer
    lockstep steps are wasted.
    """
    n = poses.pan.shape[0]
    c = max(1, min(chunk_size, n))
    n_chunks = -(-n // c)
    pad = n_chunks * c - n
    order = jnp.argsort(poses.tilt, stable=True)
    inverse = jnp.zeros_like(order).at[order].set(jnp.arange(n, dtype=order.dtype))
    grouped = jax.tree_util.tree_map(lambda x: x[order], poses)
    padded = jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x, grouped)
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((n_chunks, c) + x.shape[1:]), padded)

    def one_chunk(ch):
        origins, dirs = jax.vmap(_bundle, in_axes=(0, None))(ch, spec)  # (c, n_rays, 3)
        ids, _ = traversal.visible_unseen_jit(model, grid, origins.reshape(-1, 3),
                                           dirs.reshape(-1, 3), spec.max_range, gain=gain,
                                           depth=depth, chunk_size=ray_chunk)
        return ids.reshape(c, -1)

    out = jax.lax.map(one_chunk, chunks)
    return out.reshape((n_chunks * c,) + out.shape[2:])[:n][inverse]


@functools.partial(runtime.jit, static_argnames=("grid", "spec", "gain", "depth", "ray_chunk"))
def _one_view_jit(model, pose, *, grid, spec, gain, depth, ray_chunk):
    return _view_ids(model, pose, grid=grid, spec=spec, gain=gain, depth=depth,
                     ray_chunk=ray_chunk)


def score_views_loop(model, poses, *, grid: VoxelGrid, spec, gain: str = "first",
                     depth: int = 1, ray_chunk: int | None = None) -> np.ndarray:
    """Reference / baseline: a Python loop over views, one compiled call per view.

    Same inputs and output as `score_views`, as numpy (compiled through `runtime.compiled`
    like `score_views`, so the comparison is fair).
    """
    n = poses.pan.shape[0]
    kw = dict(grid=grid, spec=spec, gain=gain, depth=depth,
              ray_chunk=_ray_chunk(ray_chunk, spec))
    rows = []
    for i in range(n):
        pose = jax.tree_util.tree_map(lambda x, i=i: x[i], poses)
        rows.append(np.asarray(runtime.compiled(_one_view_jit, model, pose, **kw)(
            model, pose, **kw)))
    return np.stack(rows)


@runtime.jit
def position_voxel_ids(view_ids):
    """Each position's distinct voxel ids over its views, and the first view that sees each.

    view_ids: (P, V, M) int32 flat ids per view (-1 = none).
    Returns (ids (P, V*M) int32, view_of (P, V*M) int32): per row the distinct ids in
    increasing order after the -1 padding (duplicates and misses are -1), and for each the
    lowest view index that sees it (-1 where the id is -1).
    """
    p, v, m = view_ids.shape
    flat = view_ids.reshape(p, v * m)
    view = jnp.broadcast_to(jnp.repeat(jnp.arange(v, dtype=jnp.int32), m), (p, v * m))
    # A stable sort by id keeps equal ids in view order, so the first of a run is the
    # lowest view that sees the voxel.
    order = jnp.argsort(flat, axis=1, stable=True)
    ids = jnp.take_along_axis(flat, order, axis=1)
    view = jnp.take_along_axis(view, order, axis=1)
    first = jnp.concatenate([jnp.ones((p, 1), bool), ids[:, 1:] != ids[:, :-1]], axis=1)
    keep = first & (ids >= 0)
    return jnp.where(keep, ids, -1), jnp.where(keep, view, -1)
