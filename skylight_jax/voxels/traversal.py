"""Voxel states, ONE ray-voxel traversal kernel, carving, visibility prediction and coverage.

Paper section 3.3: the point cloud is binned into a voxel array (voxels holding a point are
OCCUPIED, all others UNSEEN); rays from each sensor pose then mark every voxel they pass through
before they reach an OCCUPIED voxel as EMPTY (seen), using the Amanatides-Woo traversal. The
planner predicts what a candidate view would see with the same kernel and another reduction.
Section 4.1: percent coverage is the share of ground-truth voxels that are also OCCUPIED in the
model.

The traversal
-------------
`traverse` walks ONE segment ``origin + t * direction, 0 <= t <= t_max`` through a static
`VoxelGrid` and feeds each voxel it passes through, in order, to a pluggable reduction
``reduce(carry, visit) -> (carry, stop)``. It is lifted to batches with `jax.vmap` and chunked
with `lax.map` in `traverse_batch`. Carving (`carve`) and visibility prediction
(`visible_unseen`) are two reductions over this one kernel.

Definition of "the voxels a segment passes through": with the half-open voxels of `VoxelGrid`,
the voxels in which the segment spends a positive length. Consequences, all tested against an
exact slab-clipping reference:

* Tie-breaking: when the segment crosses two or three voxel faces at the same ``t`` (it passes
  exactly through a voxel edge or corner), every tied axis steps at once (a diagonal step). The
  voxels that the segment only touches at that edge or corner have zero length in them and are
  not visited. (Classic Amanatides-Woo picks one axis and visits one of them.)
* A segment lying in a voxel face plane belongs to the voxel on the upper side of that plane
  (half-open boxes: ``lower <= x < upper``).
* A segment of zero length (``t_max <= 0`` or a zero direction) visits no voxel; a segment that
  only touches the grid's boundary visits none either.
* A segment starting or ending outside the grid is clipped to the grid box first.

Face crossings are computed from the ray origin as ``t_k = (k - g0) / dg`` in grid units (one
rounding, no accumulated increments), and the clipping, the starting voxel and every step use
this one monotone function, so the walk is self-consistent in float32 and exact ties compare
equal.

Step budget: ``max_steps`` (static) bounds the loop; the default ``nx + ny + nz`` exceeds the
``nx + ny + nz - 2`` voxels that any straight segment can visit inside the grid, so the default
never overflows. A smaller budget can; every batched function returns or checks the flag.

Writes without contention losses
--------------------------------
The kernel is written for ONE ray (`ray_start`, `ray_visit`, `ray_advance`: exact DDA state,
one voxel per step) and lifted with vmap; `_walk` is the one loop, stepping a chunk of rays in
lockstep until all are finished. The state holds one scalar per axis (not (3,) vectors), so a
batch is a set of contiguous (c,) vectors and the step is purely elementwise (no (c, 3) arrays,
transposes or axis reductions inside the loop). The state also carries the flat id of the voxel
to visit, stepped by +-stride (the sentinel ``grid.size`` once the ray has finished or was
stopped): a step's lookups index the model with it directly and liveness is one compare.
Rays are ordered by their clipped length first, in groups of 8 consecutive input rays, so the
rays of a chunk finish together while neighbours of a frame stay together (their gathers and
scatters hit the same cache lines); each chunk starts its own rays inside the loop, so no start
state for all rays is ever held. The length estimate cannot see the early stops at OCCUPIED
voxels, so some lockstep steps of a chunk are idle (docs/BENCHMARKS.md gives the measured
shares).
Per-ray reductions (`traverse`, `visible_unseen_jit`) keep a small carry per ray. Carving
instead carves ONE shared flat model in place: at every step each live ray reads its voxel's
state and, unless it is OCCUPIED (the ray stops there), writes EMPTY at that id; rays that do
not write this step write a spare slot at the end of the array. Every write stores the same
value and no write touches an OCCUPIED voxel, so the stops are those of the binned points
alone, duplicate ids within a step and across rays cannot lose or corrupt updates on any
backend (no atomics, no read-modify-write of a shared counter), and the result is exact and
independent of ray order and chunk size. Memory is the model plus a few hundred bytes per ray
in flight: no ``(rays, max_steps)`` id buffer and no separate visited mask.
With several devices (`carve`'s ``devices``), each device bins all the points itself and
carves its share of the rays (groups of consecutive rays dealt to the devices in turn, so the
work is balanced) into its own copy of the start model; the copies are merged by an
elementwise max: exact for the same reason (states only grow, UNSEEN < EMPTY < OCCUPIED). One
XLA:CPU device runs a loop on one core, so this is how carving uses every core of a CPU.
Thanks to the spare slot every index is in bounds, so scatters and gathers are
``promise_in_bounds`` (much faster than ``mode="drop"`` on XLA:CPU). The state order
``UNSEEN < EMPTY < OCCUPIED`` makes merging models an elementwise max.

Kernels and host wrappers
-------------------------
The jittable kernels take the static grid, traced arrays and their chunk sizes as explicit
static arguments; they never look at the machine and behave the same inside and outside
`jit` (`carve_jit`, `visible_unseen_jit`, `occupancy_jit`, `coverage_jit`,
`false_occupied_counts`, `traverse_batch`). The host wrappers (`carve`, `merge`,
`visible_unseen`, `occupancy`, `coverage`, `precision`, `false_occupied_rate`) validate
concrete inputs (NaN, shapes) and raise ValueError before any JAX work, take their chunk sizes
and device mesh from `runtime`, and return host values; called with traced arguments they
raise TypeError (call the kernel there).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.voxels.grid import VoxelGrid

__all__ = [
    "UNSEEN",
    "EMPTY",
    "OCCUPIED",
    "Visit",
    "RayWalk",
    "ray_start",
    "ray_visit",
    "ray_advance",
    "traverse",
    "traverse_batch",
    "ray_voxels",
    "occupancy",
    "carve",
    "carve_jit",
    "visible_unseen",
    "merge",
    "coverage",
    "region_masks",
    "coverage_by_region",
    "precision",
    "dilate",
    "default_max_steps",
    "occupancy_jit",
    "visible_unseen_jit",
    "coverage_jit",
    "false_occupied_counts",
    "false_occupied_share",
    "false_occupied_rate",
    "f_score",
]

UNSEEN = 0
EMPTY = 1
OCCUPIED = 2

_STATE_DTYPE = jnp.uint8


class Visit(NamedTuple):
    """One voxel visited by `traverse`, as passed to a reduction.

    step: () int32, 0-based position of the voxel along the ray.
    voxel: () int32, flat C-order voxel id (``grid.flat``).
    ijk: (3,) int32, voxel indices.
    t_enter, t_exit: () float32, the ray parameter where the segment enters and leaves the
        voxel (units of ``direction``; clipped to the segment).
    state: () uint8, ``model[ijk]`` when `traverse` got a model, else UNSEEN.
    """

    step: jax.Array
    voxel: jax.Array
    ijk: jax.Array
    t_enter: jax.Array
    t_exit: jax.Array
    state: jax.Array


Reduce = Callable[[Any, Visit], tuple[Any, jax.Array]]


def default_max_steps(grid: VoxelGrid) -> int:
    """Static step budget that no straight segment in `grid` can exceed: nx + ny + nz."""
    return int(sum(grid.shape))


def _host_only(where: str, kernel: str, *xs) -> None:
    """Raises TypeError when a host wrapper gets traced arguments (inside jit / vmap)."""
    runtime.host_only(f"voxels.traversal.{where}", f"voxels.traversal.{kernel}", *xs,
                        why=" (it checks its inputs and returns host values)")


# --------------------------------------------------------------------------------------------
# The traversal kernel: one ray's DDA state, its start and its step
# --------------------------------------------------------------------------------------------


class RayWalk(NamedTuple):
    """The DDA state of ONE ray, one scalar per axis (batched with vmap: every leaf gains one
    leading axis, so a batch is a set of contiguous (c,) vectors, structure of arrays).

    voxel: () int32, flat id of the voxel the ray visits next; ``grid.size`` (the spare slot of
    the carved model, never a voxel) once the ray has finished or a reduction stopped it.
    i: 3-tuple of () int32, that voxel's indices. t_next: 3-tuple of () float32, the ray
    parameter where it crosses the next face of each axis (inf: never). t: () float32, where
    it entered the current voxel. t_end: () float32, where the clipped segment ends.
    g0, dg: 3-tuples of () float32, origin and direction in grid units (dg = 1 on axes the ray
    does not move along; their t_next is inf). dv: 3-tuple of () int32, the change of the flat
    id for a step along each axis (+-stride; never used on axes the ray does not move along).
    n: () int32, voxels visited so far.

    The next face of axis a is ``i[a] + 1`` when ``dg[a] > 0``, else ``i[a]``. The loop state
    that changes per step is voxel, i, t_next, t and n; the flat id is carried (not recomputed
    from i) so that the lookups of a step index the model directly.
    """

    voxel: jax.Array
    i: tuple
    t_next: tuple
    t: jax.Array
    t_end: jax.Array
    g0: tuple
    dg: tuple
    dv: tuple
    n: jax.Array


def _t_face(g0, dg, moving, k):
    # The one crossing-time function that clipping, the start voxel and every step use: one
    # rounding from the origin (no accumulated increments), monotone in k, so exact ties
    # (edges, corners) compare equal.
    return jnp.where(moving, (k - g0) / dg, jnp.inf)


def _clip(grid: VoxelGrid, origin, direction, t_max):
    """Per-axis grid-unit origin/direction and the clipped parameter interval of one segment.

    Returns (g0, dg, moving, t0, t1, active) with 3-tuples for the per-axis values.
    """
    f32 = jnp.float32
    g0, dg, moving = [], [], []
    t_in, t_out = [], []
    for a in range(3):
        g = (jnp.asarray(origin[a], f32) - f32(grid.origin[a])) / f32(grid.voxel_size)
        d = jnp.asarray(direction[a], f32) / f32(grid.voxel_size)
        pos = d > 0
        mov = pos | (d < 0)
        d = jnp.where(mov, d, 1.0)
        n_a = f32(grid.shape[a])
        inside = (g >= 0) & (g < n_a)
        t_in.append(jnp.where(mov, _t_face(g, d, mov, jnp.where(pos, 0.0, n_a)),
                              jnp.where(inside, -jnp.inf, jnp.inf)))
        t_out.append(jnp.where(mov, _t_face(g, d, mov, jnp.where(pos, n_a, 0.0)),
                               jnp.where(inside, jnp.inf, -jnp.inf)))
        g0.append(g)
        dg.append(d)
        moving.append(mov)
    t_max = jnp.asarray(t_max, f32)
    t0 = jnp.maximum(jnp.maximum(jnp.maximum(t_in[0], t_in[1]), t_in[2]), 0.0)
    t1 = jnp.minimum(jnp.minimum(jnp.minimum(t_out[0], t_out[1]), t_out[2]), t_max)
    active = (t0 < t1) & (t_max > 0) & (moving[0] | moving[1] | moving[2])
    return tuple(g0), tuple(dg), tuple(moving), jnp.where(active, t0, 0.0), t1, active


def _strides(grid: VoxelGrid):
    nx, ny, nz = grid.shape
    return (ny * nz, nz, 1)


def ray_start(grid: VoxelGrid, origin, direction, t_max) -> RayWalk:
    """Clip one segment ``origin + t * direction, 0 <= t <= t_max`` to the grid; its start.

    origin: (3,) float, metres; direction: (3,) float, metres per unit t; t_max: () float.
    Returns the RayWalk positioned on the first voxel (finished at once, ``voxel ==
    grid.size``, when the segment has zero length or misses the grid).
    """
    g0, dg, moving, t0, t1, active = _clip(grid, origin, direction, t_max)
    ijk, t_next = [], []
    for a in range(3):
        g, d, mov = g0[a], dg[a], moving[a]
        pos = d > 0
        step = jnp.where(mov, jnp.where(pos, 1.0, -1.0), 0.0)
        # Starting voxel: the one in which the segment spends positive length right after
        # t0; a +-1 correction makes the floor estimate agree with _t_face.
        est = jnp.floor(g + jnp.where(mov, t0 * d, 0.0))
        est = est + jnp.where(_t_face(g, d, mov, jnp.where(pos, est + 1.0, est)) <= t0, step, 0.0)
        est = est - jnp.where(_t_face(g, d, mov, jnp.where(pos, est, est + 1.0)) > t0, step, 0.0)
        est = jnp.clip(est, 0.0, float(grid.shape[a] - 1))
        ijk.append(est.astype(jnp.int32))
        t_next.append(_t_face(g, d, mov, jnp.where(pos, est + 1.0, est)))
    t_end = jnp.where(active, t1, t0)
    # The flat id and its steps are derived from the other outputs only (t0 < t_end iff the
    # segment is active; dv's sign on an axis the ray does not move along is never used, its
    # face time being inf): XLA then computes the clip once, not once per output.
    voxel = jnp.where(t0 < t_end, grid.flat(tuple(ijk)), grid.size).astype(jnp.int32)
    dv = tuple(jnp.where(d > 0, st, -st).astype(jnp.int32)
               for d, st in zip(dg, _strides(grid), strict=True))
    return RayWalk(voxel=voxel, i=tuple(ijk), t_next=tuple(t_next), t=t0, t_end=t_end, g0=g0,
                   dg=dg, dv=dv, n=jnp.int32(0))


def ray_live(grid: VoxelGrid, w: RayWalk, max_steps: int | None):
    """() bool: the ray has a voxel to visit (not finished, not stopped, within budget).

    max_steps None: no budget check (for budgets that no segment in the grid can reach).
    """
    live = w.voxel != grid.size
    return live if max_steps is None else live & (w.n < max_steps)


def ray_overflow(grid: VoxelGrid, w: RayWalk):
    """() bool, after a walk: the budget ran out before the segment ended or a reduction
    stopped it (the ray still had a voxel to visit)."""
    return w.voxel != grid.size


def ray_visit(grid: VoxelGrid, w: RayWalk, model_flat=None) -> Visit:
    """The Visit record of the current voxel of one ray."""
    state = (jnp.zeros((), _STATE_DTYPE) if model_flat is None
             else model_flat.at[w.voxel].get(mode="clip").astype(_STATE_DTYPE))
    t_exit = jnp.minimum(jnp.minimum(jnp.minimum(w.t_next[0], w.t_next[1]), w.t_next[2]),
                         w.t_end)
    return Visit(w.n, w.voxel, jnp.stack(w.i), w.t, t_exit, state)


def ray_advance(grid: VoxelGrid, w: RayWalk, stop, live=True) -> RayWalk:
    """Step one ray into its next voxel; every axis whose face is crossed first steps (ties:
    a diagonal step through the edge or corner). The ray finishes (``voxel = grid.size``) when
    a reduction stopped it at the current voxel or the segment ends inside it.

    stop: () bool, a reduction ended the walk at the current voxel. live: () bool, whether the
    ray really visited its voxel; a ray that is not live keeps its voxel, t and n (the other
    fields may move on: they are not read again once the ray is not live).
    """
    t_min = jnp.minimum(jnp.minimum(w.t_next[0], w.t_next[1]), w.t_next[2])
    ijk, t_next, dvox = [], [], []
    for a in range(3):
        # An axis the ray does not move along has t_next = inf and never equals a finite
        # t_min; when t_min is inf the segment has ended and the ray finishes.
        pos = w.dg[a] > 0
        cross = w.t_next[a] == t_min
        i = w.i[a] + jnp.where(cross, jnp.where(pos, 1, -1), 0).astype(jnp.int32)
        face = (i + pos.astype(jnp.int32)).astype(jnp.float32)
        ijk.append(i)
        t_next.append(jnp.where(cross, (face - w.g0[a]) / w.dg[a], w.t_next[a]))
        dvox.append(jnp.where(cross, w.dv[a], 0))
    live = jnp.asarray(live, bool)
    go_on = ~jnp.asarray(stop, bool) & (t_min < w.t_end)
    voxel = jnp.where(live, jnp.where(go_on, w.voxel + dvox[0] + dvox[1] + dvox[2],
                                      grid.size), w.voxel)
    return w._replace(voxel=voxel.astype(jnp.int32), i=tuple(ijk), t_next=tuple(t_next),
                      t=jnp.where(live, t_min, w.t), n=w.n + live.astype(jnp.int32))


def ray_length_estimate(grid: VoxelGrid, origin, direction, t_max):
    """() float32: voxels the clipped segment crosses (its L1 length in voxels + 1; 0 when
    it misses the grid). Cheaper than `ray_start` (no start voxel)."""
    _, dg, moving, t0, t1, active = _clip(grid, origin, direction, t_max)
    l1 = sum(jnp.where(m, jnp.abs(d), 0.0) for d, m in zip(dg, moving, strict=True))
    return jnp.where(active, (t1 - t0) * l1 + 1.0, 0.0)


def _walk(grid: VoxelGrid, walks: RayWalk, reduce_batch, carry, model_flat, max_steps):
    """THE loop: step a batch of rays (leading axis) in lockstep until all are finished.

    reduce_batch(carry, visits, live) -> (carry, stop): `visits` is a batched Visit, `live`
    (c,) bool marks the rays that really visit a voxel this step; `stop` (c,) bool.
    max_steps: int, or None when no segment can exhaust the budget (then the step count is
    not checked, and XLA drops it when the reduction does not read ``visit.step``).
    Returns (walks, carry).
    """
    # Every leaf of the batched RayWalk is a contiguous (c,) vector and every operation of
    # the step is elementwise over rays (no (c, 3) arrays, no reductions over axes, no
    # transposes): XLA fuses the step into a few loops.
    visit = jax.vmap(ray_visit, in_axes=(None, 0, None))
    advance = jax.vmap(ray_advance, in_axes=(None, 0, 0, 0))
    live_of = jax.vmap(ray_live, in_axes=(None, 0, None))

    def cond(s):
        return jnp.any(live_of(grid, s[0], max_steps))

    def body(s):
        w, carry = s
        # One voxel per iteration (unrolling several steps per iteration gained nothing).
        live = live_of(grid, w, max_steps)
        carry, stop = reduce_batch(carry, visit(grid, w, model_flat), live)
        return advance(grid, w, stop, live), carry

    return jax.lax.while_loop(cond, body, (walks, carry))


def _lift(reduce: Reduce):
    """A per-ray reduction as a batched one: vmapped, and frozen on rays that are not live."""

    def reduce_batch(carry, visits, live):
        new, stop = jax.vmap(reduce)(carry, visits)
        carry = jax.tree_util.tree_map(
            lambda a, b: jnp.where(live.reshape(live.shape + (1,) * (a.ndim - 1)), a, b),
            new, carry)
        return carry, jnp.asarray(stop, bool) & live

    return reduce_batch


def traverse(
    grid: VoxelGrid,
    origin,
    direction,
    t_max,
    reduce: Reduce,
    carry0,
    *,
    model=None,
    max_steps: int | None = None,
):
    """Walk one segment through the grid, voxel by voxel, folding `reduce` over the visits.

    grid: static VoxelGrid.
    origin: (3,) float, metres.
    direction: (3,) float, metres per unit of t (need not be unit length).
    t_max: () float, the segment is ``origin + t * direction`` for ``0 <= t <= t_max``.
    reduce: ``reduce(carry, visit: Visit) -> (carry, stop)``; `stop` () bool ends the walk
        after this voxel. It is called for the visited voxels in order along the ray.
    carry0: pytree, the initial carry.
    model: optional (nx, ny, nz) uint8 voxel states, looked up into ``visit.state``.
    max_steps: static int, the most voxels visited (default `default_max_steps(grid)`).

    Returns (carry, overflow): the final carry and a () bool that is True when the budget ran
    out before the segment ended or `reduce` stopped (the walk is then incomplete).

    Jittable and vmappable; `traverse_batch` is the chunked batch form. Tie-breaking and edge
    cases are described in the module docstring.
    """
    steps = _budget(grid, max_steps)
    model_flat = None if model is None else jnp.ravel(model)
    w = jax.tree_util.tree_map(lambda x: x[None], ray_start(grid, origin, direction, t_max))
    carry = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], carry0)
    w, carry = _walk(grid, w, _lift(reduce), carry, model_flat, steps)
    return jax.tree_util.tree_map(lambda x: x[0], carry), ray_overflow(
        grid, jax.tree_util.tree_map(lambda x: x[0], w))


def _steps(grid: VoxelGrid, max_steps) -> int:
    steps = default_max_steps(grid) if max_steps is None else int(max_steps)
    if steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    return steps


def _chunk(chunk_size) -> int:
    if not (isinstance(chunk_size, int | np.integer) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    return int(chunk_size)


def _budget(grid: VoxelGrid, max_steps) -> int | None:
    """The budget `_walk` checks: None when it is at least the most voxels any segment in the
    grid visits (nx + ny + nz - 2), so it cannot bind."""
    steps = _steps(grid, max_steps)
    return None if steps >= default_max_steps(grid) - 2 else steps


def _length_order(est, max_idx_bits: int = 22):
    """A permutation of rays that groups similar estimated lengths (ascending).

    One sort of packed uint32 keys ``(length << idx_bits) | index`` instead of an argsort (a
    comparator sort over (key, index) pairs is much slower on XLA:CPU). Rays are sorted in
    blocks of up to 2^22 (only grouping matters), and lengths are clipped to what the spare
    key bits hold (>= 1023 voxels).
    """
    n = est.shape[0]
    idx_bits = min(max_idx_bits, max(1, (n - 1).bit_length()))
    block = 1 << idx_bits
    n_blocks = -(-n // block)
    key_max = min((1 << (32 - idx_bits)) - 1, 1 << 16)
    key = jnp.clip(jnp.ceil(est), 0, key_max).astype(jnp.uint32)
    key = jnp.pad(key, (0, n_blocks * block - n), constant_values=key_max)  # padding sorts last
    local = jnp.arange(block, dtype=jnp.uint32)
    packed = jnp.sort((key.reshape(n_blocks, block) << idx_bits) | local, axis=-1)
    order = (packed & (block - 1)).astype(jnp.int32) + (jnp.arange(n_blocks, dtype=jnp.int32)
                                                        * block)[:, None]
    return order.reshape(-1)[:n]


# Rays are ordered by length in groups of this many consecutive input rays (a group's key is
# its longest ray). Neighbouring rays of a frame have similar lengths and cross the same
# voxels, so whole groups keep the gathers and scatters of a chunk cache-friendly, and the sort
# has 8x fewer keys, at a small loss of lockstep efficiency (docs/BENCHMARKS.md).
_GROUP = 8


def _ray_blocks(grid: VoxelGrid, origins, directions, t_max, chunk: int):
    """The rays, ordered so that each lockstep chunk does similar work, as (n_chunks, chunk)
    blocks of (origins, directions, t_max); padding rays have t_max = 0 (finished at once).
    Each chunk starts its own rays (`ray_start`) inside the loop over chunks, so no start
    state for all rays is ever held.

    Returns (blocks, order): ray ``order[k]`` of the padded input is ray k of the flattened
    blocks (a permutation of ``range(n_chunks * chunk)``; indices >= n are padding).
    """
    n = origins.shape[0]
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    origins = jnp.pad(origins, ((0, pad), (0, 0)))
    directions = jnp.pad(directions, ((0, pad), (0, 0)))
    t_max = jnp.pad(t_max, (0, pad))
    group = _GROUP if chunk % _GROUP == 0 else 1
    est = jax.vmap(ray_length_estimate, in_axes=(None, 0, 0, 0))(grid, origins, directions,
                                                                 t_max)
    groups = _length_order(jnp.max(est.reshape(-1, group), axis=1))
    order = (groups[:, None] * group + jnp.arange(group, dtype=jnp.int32)).reshape(-1)

    def block(x):
        x = x.at[order].get(mode="promise_in_bounds")  # a permutation: in bounds
        return x.reshape((n_chunks, chunk) + x.shape[1:])

    return (block(origins), block(directions), block(t_max)), order


_start_batch = jax.vmap(ray_start, in_axes=(None, 0, 0, 0))


def traverse_batch(
    grid: VoxelGrid,
    origins,
    directions,
    t_max,
    reduce: Reduce,
    carry0,
    *,
    model=None,
    max_steps: int | None = None,
    chunk_size: int,
):
    """`traverse` over a batch of rays: vmapped kernel, chunked with `lax.map`.

    origins, directions: (n, 3) float, metres; t_max: () or (n,) float.
    carry0: the initial carry of every ray (the same pytree for all).
    chunk_size: static int >= 1, rays stepped in lockstep per chunk (the execution policy's
        sizes: `runtime.policy().carve_chunk` / `score_chunk_for`).
    Rays are sorted by length before chunking (chunks then finish together) and the results
    put back in input order, so results do not depend on chunk_size.

    Returns (carry, overflow): the carry pytree with a leading (n,) axis and (n,) bool.
    """
    steps = _budget(grid, max_steps)
    origins = jnp.asarray(origins, jnp.float32)
    directions = jnp.asarray(directions, jnp.float32)
    n = origins.shape[0]
    t_max = jnp.broadcast_to(jnp.asarray(t_max, jnp.float32), (n,))
    chunk = min(_chunk(chunk_size), max(n, 1))
    model_flat = None if model is None else jnp.ravel(model)
    blocks, order = _ray_blocks(grid, origins, directions, t_max, chunk)
    carry_block = jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(jnp.asarray(x), (chunk,) + jnp.shape(x)), carry0)
    reduce_batch = _lift(reduce)

    def one_chunk(block):
        w, carry = _walk(grid, _start_batch(grid, *block), reduce_batch, carry_block,
                         model_flat, steps)
        return carry, jax.vmap(ray_overflow, in_axes=(None, 0))(grid, w)

    carry, overflow = jax.lax.map(one_chunk, blocks)
    # Back to input order: ray k of the blocks is input ray order[k].
    inverse = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype),
                                                  mode="promise_in_bounds")
    return jax.tree_util.tree_map(
        lambda x: x.reshape((-1,) + x.shape[2:]).at[inverse[:n]].get(mode="promise_in_bounds"),
        (carry, overflow))


# --------------------------------------------------------------------------------------------
# Reductions
# --------------------------------------------------------------------------------------------


def _carve_reduce(grid: VoxelGrid):
    """Carving, a batched reduction over ONE shared model, updated in place.

    The carry is the flat model with one spare slot, ``(size + 1,)`` uint8. Every live ray
    reads its voxel's state and writes EMPTY there unless it is OCCUPIED (then the ray stops).
    All writes store the same value EMPTY and never touch an OCCUPIED voxel, so reading the
    model while it is being carved gives the same stops as reading the binned points alone,
    duplicate ids within a step and across rays cannot lose or corrupt updates on any backend
    (no atomics, no read-modify-write), and the result is independent of ray order. Rays that
    do not write this step write the spare slot, so every index is in bounds.
    """

    def reduce_batch(model, visits: Visit, live):
        # Finished rays may have stepped out of the grid: they read the spare slot (UNSEEN).
        ids = jnp.where(live, visits.voxel, grid.size)
        hit = model.at[ids].get(mode="promise_in_bounds") == OCCUPIED
        ids = jnp.where(hit, grid.size, ids)
        return model.at[ids].set(jnp.uint8(EMPTY), mode="promise_in_bounds"), hit

    return reduce_batch


def _emit_all(buf, visit: Visit):
    return buf.at[visit.step].set(visit.voxel), jnp.bool_(False)


def _first_non_empty_unseen(best, visit: Visit):
    """Paper's gain: the first voxel that is not EMPTY, reported only if it is UNSEEN."""
    stop = visit.state != EMPTY
    found = jnp.where(visit.state == UNSEEN, visit.voxel, -1)
    return jnp.where(stop, found, best), stop


def _first_unseen_until_occupied(carry, visit: Visit):
    """Depth gain: collect UNSEEN voxels in order, passing through them, until OCCUPIED."""
    ids, count = carry
    unseen = visit.state == UNSEEN
    ids = ids.at[count].set(jnp.where(unseen, visit.voxel, ids[count]))
    count = count + unseen.astype(jnp.int32)
    stop = (visit.state == OCCUPIED) | (count >= ids.shape[0])
    return (ids, count), stop


def ray_voxels(grid: VoxelGrid, origin, direction, t_max=1.0, *, max_steps: int | None = None):
    """The voxels one segment passes through, in order (a convenience over `traverse`).

    Returns (ids, count, overflow): ids (max_steps,) int32 flat ids, -1 after the first
    `count`; count () int32; overflow () bool.
    """
    steps = default_max_steps(grid) if max_steps is None else int(max_steps)
    buf0 = jnp.full((steps,), -1, jnp.int32)
    ids, overflow = traverse(grid, origin, direction, t_max, _emit_all, buf0, max_steps=steps)
    return ids, jnp.sum(ids >= 0).astype(jnp.int32), overflow


# --------------------------------------------------------------------------------------------
# Occupancy and carving
# --------------------------------------------------------------------------------------------


def _point_ids(grid: VoxelGrid, points, valid):
    """(n,) int32 flat ids of points, grid.size where invalid or outside (drop in scatters)."""
    points = jnp.asarray(points, jnp.float32)
    rel = (points - jnp.asarray(grid.origin, jnp.float32)) / grid.voxel_size
    # Check the range in floats, before the cast, so huge coordinates cannot wrap around.
    inside = jnp.all((rel >= 0) & (rel < jnp.asarray(grid.shape, jnp.float32)), axis=-1)
    ijk = jnp.floor(jnp.where(inside[:, None], rel, 0.0)).astype(jnp.int32)
    ok = inside if valid is None else inside & jnp.asarray(valid, bool)
    return jnp.where(ok, grid.flat(ijk), grid.size)


@functools.partial(runtime.jit, static_argnames=("grid",))
def occupancy_jit(grid: VoxelGrid, points, valid=None):
    """Jittable `occupancy` (no input checks): (nx, ny, nz) uint8, OCCUPIED or UNSEEN.

    points: (n, 3) float, metres; valid: optional (n,) bool. Vmappable over points / valid.
    """
    if valid is None:
        valid = jnp.ones(jnp.shape(points)[:1], bool)
    ids = _point_ids(grid, points, valid)
    hit = _mark(grid.size, ids)
    return jnp.where(hit, OCCUPIED, UNSEEN).astype(_STATE_DTYPE).reshape(grid.shape)


def _mark(size: int, ids):
    """(size,) bool, True at ids; ids == size are dropped. The mask has one spare slot that
    takes the dropped writes, so every index is in bounds (on XLA:CPU a scatter promised in
    bounds is much faster than one with mode="drop")."""
    return jnp.zeros(size + 1, bool).at[ids].set(True, mode="promise_in_bounds")[:size]


def occupancy(grid: VoxelGrid, points, valid=None):
    """Bin points into the grid: voxels holding at least one point are OCCUPIED.

    grid: VoxelGrid. points: (n, 3) float, metres (points outside the grid are ignored).
    valid: optional (n,) bool, rays whose point is used.
    Returns (nx, ny, nz) uint8, OCCUPIED or UNSEEN (a jax array). Host wrapper: raises
    ValueError on non-finite points or a mismatched `valid`; inside jit use `occupancy_jit`.
    """
    _host_only("occupancy", "occupancy_jit", points, valid)
    points = _check_points("points", points)
    valid = np.ones(points.shape[0], bool) if valid is None else _check_valid(valid,
                                                                              points.shape[0])
    return runtime.call(occupancy_jit, grid, points, valid)


def _start_model(grid: VoxelGrid, points, valid, model):
    """The flat start model ``(size + 1,)`` uint8: `model` (or UNSEEN), the points binned as
    OCCUPIED (OCCUPIED is the highest state, so a set is the max), and one spare slot that
    takes the writes of rays that do not carve a step (it stays UNSEEN). Built in one buffer:
    every extra model-sized temporary costs its page faults on each call."""
    ids = _point_ids(grid, points, valid)  # grid.size (the spare slot) where dropped
    if model is None:
        flat = jnp.zeros(grid.size + 1, _STATE_DTYPE)
    else:
        flat = jnp.concatenate([jnp.asarray(model, _STATE_DTYPE).reshape(-1),
                                jnp.zeros(1, _STATE_DTYPE)])
    flat = flat.at[ids].set(jnp.uint8(OCCUPIED), mode="promise_in_bounds")
    return flat.at[grid.size].set(jnp.uint8(UNSEEN))


def _segments(origins, points, valid, miss_directions, miss_range):
    """Each ray's segment ``origin + t * direction, 0 <= t <= t_max``: (origins, directions,
    t_max)."""
    origins = jnp.asarray(origins, jnp.float32)
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    directions = points - origins
    t_max = valid.astype(jnp.float32)
    if miss_directions is not None:
        # Rays with no return carve up to the sensor range along their direction.
        miss_d = jnp.asarray(miss_directions, jnp.float32)
        miss_d = miss_d / jnp.maximum(jnp.linalg.norm(miss_d, axis=-1, keepdims=True), 1e-30)
        miss_r = jnp.asarray(miss_range, jnp.float32)
        miss_r = miss_r[..., None] if miss_r.ndim else miss_r
        directions = jnp.where(valid[:, None], directions, miss_d * miss_r)
        t_max = jnp.ones_like(t_max)
    return origins, directions, t_max


def _carve_inputs(grid, origins, points, model, valid, miss_directions, miss_range):
    """The flat start model (`_start_model`) and each ray's segment (`_segments`)."""
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    return (_start_model(grid, points, valid, model),
            *_segments(origins, points, valid, miss_directions, miss_range))


def _carve_rays(grid, flat, origins, directions, t_max, max_steps, chunk_size):
    """Carve segments into the flat model ``(size + 1,)``: returns (flat, overflow)."""
    steps = default_max_steps(grid) if max_steps is None else int(max_steps)
    chunk = min(_chunk(chunk_size), max(origins.shape[0], 1))
    blocks, _ = _ray_blocks(grid, origins, directions, t_max, chunk)
    budget = _budget(grid, steps)

    def chunk_step(carry, block):
        model, overflow = carry
        w, model = _walk(grid, _start_batch(grid, *block), _carve_reduce(grid), model, None,
                         budget)
        overflow = overflow | jnp.any(jax.vmap(ray_overflow, in_axes=(None, 0))(grid, w))
        return (model, overflow), None

    (flat, overflow), _ = jax.lax.scan(chunk_step, (flat, jnp.bool_(False)), blocks)
    return flat, overflow


def _carve_impl(grid, origins, points, model, valid, miss_directions, miss_range, max_steps,
                chunk_size):
    flat, origins, directions, t_max = _carve_inputs(grid, origins, points, model, valid,
                                                     miss_directions, miss_range)
    flat, overflow = _carve_rays(grid, flat, origins, directions, t_max, max_steps, chunk_size)
    return flat[: grid.size].reshape(grid.shape), overflow


_RAYS = "rays"


@functools.partial(runtime.jit, static_argnames=("grid", "mesh", "max_steps", "chunk_size",
                                             "deal_group"))
def _carve_per_device(grid: VoxelGrid, mesh, origins, points, model, valid, miss_directions,
                      miss_range, *, max_steps, chunk_size, deal_group):
    """`carve_jit` with the rays split over the devices of a 1-D mesh: (models, overflow),
    one flat model ``(size + 1,)`` per device (sharded, stacked) and its overflow flag.

    Every device carves its share of the rays into its own copy of the start model (the
    points of ALL rays binned, so every device stops at the same voxels). `_carve_sharded`
    merges the copies by an elementwise max, which is exact because carving only ever writes
    EMPTY over UNSEEN and the states are ordered UNSEEN < EMPTY < OCCUPIED.
    """

    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    n = points.shape[0]
    n_dev = mesh.devices.size
    pad = -n % (n_dev * deal_group)

    def deal(x):
        # Padding rays are invalid with a zero miss direction: zero-length segments, no point.
        # Groups of `deal_group` consecutive rays are dealt to the devices in turn, so every
        # device gets rays from every frame (contiguous blocks give the device that holds the
        # longest frames more steps) and neighbouring rays stay together.
        x = jnp.pad(x, ((0, pad),) + ((0, 0),) * (x.ndim - 1))
        x = x.reshape((-1, n_dev, deal_group) + x.shape[1:])
        return jnp.swapaxes(x, 0, 1).reshape((-1,) + x.shape[3:])

    ray_args = [deal(jnp.asarray(origins, jnp.float32)), deal(points), deal(valid)]
    if miss_directions is not None:
        ray_args.append(deal(jnp.asarray(miss_directions, jnp.float32)))
        ray_args.append(deal(jnp.broadcast_to(jnp.asarray(miss_range, jnp.float32), (n,))))
    prior = () if model is None else (jnp.asarray(model, _STATE_DTYPE),)

    def per_device(points_all, valid_all, *rest):
        # Every device bins ALL points (no cross-device gather of the model), then carves
        # its own share of the rays.
        n_ray = len(ray_args)
        o, p, v, *miss = rest[:n_ray]
        start = _start_model(grid, points_all, valid_all, rest[n_ray] if prior else None)
        segs = _segments(o, p, v, *(miss if miss else (None, None)))
        out, overflow = _carve_rays(grid, start, *segs, max_steps, chunk_size)
        return out[None], overflow[None]

    split = (False, False) + (True,) * len(ray_args) + (False,) * len(prior)
    return runtime.split_map(per_device, mesh, split, out_split=(True, True))(
        points, valid, *ray_args, *prior)


@functools.partial(runtime.jit, static_argnames=("grid",))
def _max_merge(grid: VoxelGrid, *flats):
    out = functools.reduce(jnp.maximum, flats)  # each (1, size + 1): one device's model
    return out[0, : grid.size].reshape(grid.shape)


def _carve_sharded(grid: VoxelGrid, mesh, *args, max_steps, chunk_size, deal_group):
    """Carve over the mesh's devices, then merge the per-device models on the first device:
    (model, overflow). The merge copies each device's model to the first one (a memcpy on a
    CPU) and takes one max, which is cheaper than a max over the sharded stack inside the
    jitted computation (a cross-device reduction)."""

    # Every input replicated on the mesh (host arrays, and arrays committed to one device such
    # as a model from an earlier call): each device then slices its own rays locally, with no
    # cross-device gather inside the computation.
    args = runtime.replicate(list(args), mesh)
    kw = dict(max_steps=max_steps, chunk_size=chunk_size, deal_group=deal_group)
    models, overflow = runtime.compiled(_carve_per_device, grid, mesh, *args, **kw)(
        grid, mesh, *args, **kw)
    flats = runtime.shards_to_first(mesh, models)
    return runtime.call(_max_merge, grid, *flats), jnp.any(runtime.gather_to_first(mesh, overflow))


@functools.partial(runtime.jit, static_argnames=("grid", "max_steps", "chunk_size"))
def carve_jit(grid: VoxelGrid, origins, points, model=None, valid=None, miss_directions=None,
              miss_range=None, *, max_steps: int | None = None, chunk_size: int):
    """Jittable carving kernel (no input checks): returns (model, overflow).

    Same arguments as `carve` (valid None: all rays), with `chunk_size` (static int >= 1, rays
    stepped in lockstep per chunk; `runtime.policy().carve_chunk` is the machine's choice)
    required. model: (nx, ny, nz) uint8; `overflow` () bool is True when some ray ran out of
    the `max_steps` budget. Always returns both, inside or outside jit; vmappable over a
    leading batch axis of the array arguments. Results do not depend on chunk_size.
    """
    if valid is None:
        valid = jnp.ones(jnp.shape(origins)[:1], bool)
    return _carve_impl(grid, origins, points, model, valid, miss_directions, miss_range,
                       max_steps, chunk_size)


def carve(grid: VoxelGrid, origins, points, model=None, valid=None, *, miss_directions=None,
          miss_range=None, max_steps: int | None = None, chunk_size: int | None = None,
          devices=None):
    """Bin the points as OCCUPIED (on top of `model`), then carve each ray's free space.

    Each ray walks from its origin toward its point and marks the voxels it passes through
    EMPTY until the first OCCUPIED voxel (paper section 3.3). Rays are clipped to the grid: an
    origin outside the grid starts carving where the ray enters it, a point outside the grid
    carves until the ray leaves it.

    grid: VoxelGrid. origins, points: (n, 3) float, metres.
    model: optional (nx, ny, nz) uint8 prior states (kept where higher: states only grow).
    valid: optional (n,) bool; invalid rays add no point and carve nothing unless
        `miss_directions` and `miss_range` are given: then they carve up to `miss_range`
        metres along `miss_directions` ((n, 3), any length). Off by default, as in the paper.
    max_steps: step budget (default `default_max_steps`, which cannot overflow).
    chunk_size: rays stepped in lockstep per chunk (default: the execution policy's
        `carve_chunk` for JAX's default backend); results do not depend on it.
    devices: where the rays are carved: None (every local device of JAX's default backend),
        an int k (the first k) or a sequence of devices (`runtime.mesh`). With several
        devices the rays are split over them and the per-device models merged by a max
        (exact, see `_carve_sharded`); results do not depend on the device count. A CPU shows
        one device unless ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` is set
        before JAX starts (the CLI sets it to the core count); then carving uses N cores.

    Returns (nx, ny, nz) uint8 states (a jax array on the first device). Documented results:
    an empty batch returns the model (or an all-UNSEEN grid); a ray whose point equals its
    origin carves nothing. Raises ValueError on NaN/inf coordinates or mismatched shapes,
    RuntimeError if a ray overflowed a user-given `max_steps`. Host wrapper: with traced
    arguments (inside jit / vmap) it raises TypeError; use `carve_jit` there.
    """
    _host_only("carve", "carve_jit", origins, points, model, valid, miss_directions,
               miss_range)
    origins = _check_points("origins", origins)
    points = _check_points("points", points)
    if origins.shape != points.shape:
        raise ValueError(f"origins and points must have the same shape (n, 3), got "
                         f"{origins.shape} and {points.shape}")
    n = origins.shape[0]
    valid = np.ones((n,), bool) if valid is None else _check_valid(valid, n)
    if model is not None and tuple(np.shape(model)) != grid.shape:
        raise ValueError(f"model must have the grid shape {grid.shape}, got "
                         f"{tuple(np.shape(model))}")
    if (miss_directions is None) != (miss_range is None):
        raise ValueError("miss_directions and miss_range must be given together")
    if miss_directions is not None:
        miss_directions = _check_points("miss_directions", miss_directions)
        if miss_directions.shape != origins.shape:
            raise ValueError(f"miss_directions must have shape {origins.shape}, got "
                             f"{miss_directions.shape}")
        r = np.asarray(miss_range, np.float64)
        if not (np.all(np.isfinite(r)) and np.all(r >= 0)):
            raise ValueError(f"miss_range must be finite and >= 0, got {miss_range!r}")
    _check_budgets(max_steps, chunk_size)
    if n == 0:
        if model is None:
            return jnp.zeros(grid.shape, _STATE_DTYPE)
        return jnp.asarray(model, _STATE_DTYPE)
    pol = runtime.policy()
    chunk = pol.carve_chunk if chunk_size is None else int(chunk_size)
    max_steps = None if max_steps is None else int(max_steps)
    mesh = runtime.mesh(devices, _RAYS)
    args = (origins, points, model, valid, miss_directions, miss_range)
    if mesh is None:
        kw = dict(max_steps=max_steps, chunk_size=chunk)
        out, overflow = runtime.compiled(carve_jit, grid, *args, **kw)(grid, *args, **kw)
    else:
        # The result is one array on the first device, like the one-device result.
        out, overflow = _carve_sharded(grid, mesh, *args, max_steps=max_steps,
                                       chunk_size=chunk, deal_group=pol.deal_group)
    if bool(overflow):
        raise RuntimeError(f"carve: a ray needed more than max_steps={max_steps} voxel steps; "
                           f"use the default budget {default_max_steps(grid)}")
    return out


def merge(grid: VoxelGrid, *sources, model=None, max_steps: int | None = None,
          chunk_size: int | None = None, devices=None):
    """Merge scans from several sources (lander + rover) into one model.

    The union of all sources' points is binned first, then every ray of every source is
    carved against it, so the result does not depend on the order of sources or rays (a
    point seen only by the rover still stops the lander's rays).

    sources: each a `Scan` (anything with ``origins``, ``points``, ``valid`` arrays, any
        leading batch axes, e.g. from ``scan_many``) or a tuple ``(origins, points[, valid])``.
    model, max_steps, chunk_size, devices: as in `carve`.
    Returns (nx, ny, nz) uint8.
    """
    if not sources:
        raise ValueError("merge needs at least one source, got none")
    origins, points, valid = [], [], []
    for k, src in enumerate(sources):
        if hasattr(src, "origins") and hasattr(src, "points"):
            o, p, v = src.origins, src.points, getattr(src, "valid", None)
        elif isinstance(src, tuple | list) and len(src) in (2, 3):
            o, p = src[0], src[1]
            v = src[2] if len(src) == 3 else None
        else:
            raise ValueError(f"merge source {k} must be a Scan or (origins, points[, valid]), "
                             f"got {type(src).__name__}")
        o = np.asarray(o, np.float32).reshape(-1, 3)
        p = np.asarray(p, np.float32).reshape(-1, 3)
        v = np.ones(o.shape[0], bool) if v is None else np.asarray(v, bool).reshape(-1)
        origins.append(o)
        points.append(p)
        valid.append(v)
    return carve(grid, np.concatenate(origins), np.concatenate(points), model=model,
                 valid=np.concatenate(valid), max_steps=max_steps, chunk_size=chunk_size,
                 devices=devices)


# --------------------------------------------------------------------------------------------
# Visibility prediction (the planner's reduction)
# --------------------------------------------------------------------------------------------


@functools.partial(runtime.jit,
                   static_argnames=("grid", "gain", "depth", "max_steps", "chunk_size"))
def visible_unseen_jit(model, grid: VoxelGrid, origins, directions, max_range, *,
                       gain: str = "first", depth: int = 1, max_steps: int | None = None,
                       chunk_size: int):
    """Jittable `visible_unseen` (no input checks): returns (ids, overflow).

    Same arguments as `visible_unseen`, with `chunk_size` (static int >= 1, rays stepped in
    lockstep; `runtime.policy().score_chunk_for` is the machine's choice) required. ids:
    (n,) int32 for gain="first", (n, depth) for gain="depth"; overflow: (n,) bool. Always
    returns both; vmappable over origins / directions / max_range / model.
    """
    if gain not in ("first", "depth"):
        raise ValueError(f"gain must be 'first' or 'depth', got {gain!r}")
    directions = jnp.asarray(directions, jnp.float32)
    norm = jnp.linalg.norm(directions, axis=-1, keepdims=True)
    # Zero directions stay zero (a zero-length segment: no voxel).
    unit = directions / jnp.where(norm > 0, norm, 1.0)
    model = jnp.asarray(model, _STATE_DTYPE)
    if gain == "first":
        ids, overflow = traverse_batch(grid, origins, unit, max_range, _first_non_empty_unseen,
                                       jnp.int32(-1), model=model, max_steps=max_steps,
                                       chunk_size=chunk_size)
    else:
        carry0 = (jnp.full((depth,), -1, jnp.int32), jnp.int32(0))
        (ids, _), overflow = traverse_batch(grid, origins, unit, max_range,
                                            _first_unseen_until_occupied, carry0, model=model,
                                            max_steps=max_steps, chunk_size=chunk_size)
    return ids, overflow


def visible_unseen(model, grid: VoxelGrid, origins, directions, max_range, *, gain="first",
                   depth: int = 1, max_steps: int | None = None, chunk_size: int | None = None,
                   return_overflow: bool = False):
    """Predict which UNSEEN voxels a bundle of rays would see (the planner's gain).

    model: (nx, ny, nz) uint8 states. grid: static VoxelGrid.
    origins: (n, 3) float, metres; directions: (n, 3) float (normalized here);
    max_range: () or (n,) float, metres (inf: to the grid's edge).
    gain: "first" (the paper): per ray, the id of the first voxel that is not EMPTY if it is
        UNSEEN, else -1; shape (n,). "depth": the first `depth` UNSEEN voxels along the ray,
        passing through UNSEEN ones and stopping at the first OCCUPIED; shape (n, depth), -1
        padded.
    max_steps: step budget; the default cannot overflow. chunk_size: rays stepped in lockstep
        (default: the execution policy's `score_chunk_for(n)`); results do not depend on it.
    return_overflow: also return the (n,) bool overflow flags.

    Returns int32 flat voxel ids (-1: none) [, overflow]; ids are not deduplicated.
    The walk starts in the voxel holding the origin (when inside the grid): a sensor sitting
    in an UNSEEN voxel reports that voxel first with gain="first". Host wrapper: raises
    ValueError on bad inputs, TypeError with traced arguments (use `visible_unseen_jit`).
    """
    _host_only("visible_unseen", "visible_unseen_jit", model, origins, directions, max_range)
    if gain not in ("first", "depth"):
        raise ValueError(f"gain must be 'first' or 'depth', got {gain!r}")
    if not (isinstance(depth, int | np.integer) and depth >= 1):
        raise ValueError(f"depth must be an integer >= 1, got {depth!r}")
    _check_budgets(max_steps, chunk_size)
    if tuple(np.shape(model)) != grid.shape:
        raise ValueError(f"model must have the grid shape {grid.shape}, got "
                         f"{tuple(np.shape(model))}")
    if np.ndim(origins) != 2 or np.shape(origins)[-1] != 3 or \
            np.shape(directions) != np.shape(origins):
        raise ValueError(f"origins and directions must both be (n, 3), got {np.shape(origins)} "
                         f"and {np.shape(directions)}")
    origins = _check_points("origins", origins)
    directions = _check_points("directions", directions)
    r = np.asarray(max_range, np.float64)
    if np.any(np.isnan(r)) or np.any(r < 0):
        raise ValueError(f"max_range must be >= 0 (inf allowed), got {max_range!r}")
    chunk = (runtime.policy().score_chunk_for(origins.shape[0]) if chunk_size is None
             else int(chunk_size))
    max_range = np.asarray(max_range, np.float32)
    kw = dict(gain=gain, depth=int(depth), chunk_size=chunk,
              max_steps=None if max_steps is None else int(max_steps))
    ids, overflow = runtime.compiled(visible_unseen_jit, model, grid, origins, directions,
                                       max_range, **kw)(model, grid, origins, directions,
                                                        max_range, **kw)
    return (ids, overflow) if return_overflow else ids


# --------------------------------------------------------------------------------------------
# Coverage, regions, precision
# --------------------------------------------------------------------------------------------


def _ratio(num, den):
    den_f = jnp.asarray(den, jnp.float32)
    return jnp.where(den_f > 0, jnp.asarray(num, jnp.float32) / jnp.maximum(den_f, 1.0),
                     jnp.nan)


@runtime.jit
def coverage_jit(model, truth, region=None):
    """Jittable `coverage` (no shape checks): () float32, nan when the truth has no voxel in
    the region."""
    truth = jnp.asarray(truth, bool)
    if region is not None:
        truth = truth & jnp.asarray(region, bool)
    hit = jnp.sum(truth & (jnp.asarray(model) == OCCUPIED))
    return _ratio(hit, jnp.sum(truth))


def coverage(model, truth, region=None) -> float:
    """Percent coverage as a fraction (paper section 4.1).

    The share of voxels filled in the ground truth that are also filled (OCCUPIED) in the
    model: ``|OCCUPIED & truth & region| / |truth & region|``.

    model: (nx, ny, nz) uint8 states; truth: (nx, ny, nz) bool; region: optional bool mask.
    Returns a Python float in [0, 1]; nan when the truth has no voxel in the region. Host
    wrapper (TypeError with traced arguments; use `coverage_jit` inside jit).
    """
    _host_only("coverage", "coverage_jit", model, truth, region)
    shape = tuple(np.shape(truth))
    if tuple(np.shape(model)) != shape:
        raise ValueError(f"model and truth must have the same shape, got "
                         f"{tuple(np.shape(model))} and {shape}")
    if region is not None and tuple(np.shape(region)) != shape:
        raise ValueError(f"region must have shape {shape}, got {tuple(np.shape(region))}")
    return float(runtime.call(coverage_jit, model, truth, region))


def region_masks(grid: VoxelGrid, pit_radius: float, pit_depth: float,
                 keepout_width: float = 7.5, pit_center=(0.0, 0.0), *, undercut: float = 0.0,
                 floor_fraction: float = 0.8, wall_top: float = -1.0) -> dict[str, np.ndarray]:
    """Boolean masks that partition the grid into the paper's regions of interest.

    Classified by voxel centre, with r the horizontal distance from the pit centre and z the
    height (terrain near z = 0), in this order (each voxel gets the first that applies):

    * ``pit_floor``: r < pit_radius + undercut and z < -floor_fraction * pit_depth;
    * ``pit_wall``: r < pit_radius + undercut + voxel_size and z < wall_top (the rest of the
      inside of the pit below the lip; one voxel of margin holds the wall's voxels); for a
      crater's bowl (undercut < 0: the wall recedes inward to the floor radius pit_radius +
      undercut) everything else inside the rim crest, r < pit_radius, at any height (the bowl
      is the only surface inside the crest, and a raised rim puts its top above z = 0);
    * ``rim``: r < pit_radius + keepout_width (the keep-out ring and the lip above wall_top);
    * ``terrain``: everything else.

    pit_radius, pit_depth, keepout_width (section 4.4: 7.5 m): metres; undercut: metres,
    > -pit_radius (`scene.SceneConfig.pit_undercut`).
    Returns dict name -> (nx, ny, nz) bool numpy arrays; every voxel is in exactly one.
    """
    for name, v, lo in (("pit_radius", pit_radius, 0.0), ("pit_depth", pit_depth, 0.0)):
        if not (np.isfinite(v) and v > lo):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if not (np.isfinite(keepout_width) and keepout_width >= 0):
        raise ValueError(f"keepout_width must be a finite number >= 0, got {keepout_width!r}")
    if not (np.isfinite(undercut) and undercut > -pit_radius):
        raise ValueError(f"undercut must be a finite number > -pit_radius = {-pit_radius:g}, "
                         f"got {undercut!r}")
    if not (0.0 < floor_fraction < 1.0):
        raise ValueError(f"floor_fraction must be in (0, 1), got {floor_fraction!r}")
    cx, cy = (float(c) for c in pit_center)
    x = grid.centers(0)[:, None, None]
    y = grid.centers(1)[None, :, None]
    z = grid.centers(2)[None, None, :]
    r = np.broadcast_to(np.hypot(x - cx, y - cy), grid.shape)
    z = np.broadcast_to(z, grid.shape)
    floor = (r < pit_radius + undercut) & (z < -floor_fraction * pit_depth)
    if undercut < 0:  # a bowl: the whole inside of the rim crest
        wall = (r < pit_radius) & ~floor
    else:
        wall = (r < pit_radius + undercut + grid.voxel_size) & (z < wall_top) & ~floor
    rim = (r < pit_radius + keepout_width) & ~floor & ~wall
    terrain = ~(floor | wall | rim)
    return {"pit_floor": floor, "pit_wall": wall, "rim": rim, "terrain": terrain}


def coverage_by_region(model, truth, masks: dict) -> dict[str, float]:
    """Coverage per region: dict name -> float (nan where the truth has no voxel), plus "all"."""
    out = {name: coverage(model, truth, mask) for name, mask in masks.items()}
    out["all"] = coverage(model, truth)
    return out


def dilate(mask, radius: int = 1):
    """Dilate a (nx, ny, nz) bool mask by a (2r+1)^3 cube (Chebyshev distance <= radius)."""
    if not (isinstance(radius, int | np.integer) and radius >= 0):
        raise ValueError(f"radius must be an integer >= 0, got {radius!r}")
    return _dilate(jnp.asarray(mask, bool), int(radius))


@functools.partial(jax.jit, static_argnames=("radius",))
def _dilate(m, radius: int):
    for axis in range(3):
        # The cube is separable: three 1D max filters.
        acc = m
        n = m.shape[axis]
        for s in range(1, min(int(radius), n - 1) + 1):
            pad = [(0, 0)] * 3
            pad[axis] = (s, 0)
            lo = jax.lax.slice_in_dim(jnp.pad(m, pad), 0, n, axis=axis)
            pad[axis] = (0, s)
            hi = jax.lax.slice_in_dim(jnp.pad(m, pad), s, n + s, axis=axis)
            acc = acc | lo | hi
        m = acc
    return m


def false_occupied_counts(model, near_truth):
    """Jittable counts for the false-occupied share: (occupied, false_occupied), () int32.

    model: (nx, ny, nz) uint8 states; near_truth: (nx, ny, nz) bool, the truth dilated by
    the tolerance (``dilate(truth, tolerance)``). occupied: OCCUPIED voxels; false_occupied:
    OCCUPIED voxels outside `near_truth`. Integer counts are exact whatever the sharding;
    turn them into the share with `false_occupied_share`.
    """
    occupied = jnp.asarray(model) == OCCUPIED
    return (jnp.sum(occupied, dtype=jnp.int32),
            jnp.sum(occupied & ~jnp.asarray(near_truth, bool), dtype=jnp.int32))


def false_occupied_share(false_occupied, occupied):
    """The false-occupied share from `false_occupied_counts`: false / occupied, and 0.0 for a
    model with no OCCUPIED voxel (it holds no wrong data). Numpy, elementwise over batches;
    returns float64 (a numpy scalar for scalar counts)."""
    f = np.asarray(false_occupied, np.float64)
    n = np.asarray(occupied, np.float64)
    return np.where(n > 0, f / np.maximum(n, 1.0), 0.0)


@functools.partial(runtime.jit, static_argnames=("tolerance",))
def _false_occupied_jit(model, truth, tolerance: int):
    return false_occupied_counts(model, _dilate(jnp.asarray(truth, bool), tolerance))


def false_occupied_rate(model, truth, tolerance: int = 1) -> float:
    """Share of OCCUPIED model voxels farther than `tolerance` voxels (Chebyshev) from every
    truth voxel: spurious data from noise or misregistration.

    model: (nx, ny, nz) uint8 states; truth: (nx, ny, nz) bool on the same grid; tolerance:
    int >= 0 (1: outside the 3x3x3 neighbourhood of the truth). Returns a Python float in
    [0, 1]; 0.0 for a model with no OCCUPIED voxel (`false_occupied_share`). Host wrapper.
    """
    _host_only("false_occupied_rate", "false_occupied_counts", model, truth)
    if not (isinstance(tolerance, int | np.integer) and tolerance >= 0):
        raise ValueError(f"tolerance must be an integer >= 0, got {tolerance!r}")
    if np.ndim(model) != 3 or tuple(np.shape(model)) != tuple(np.shape(truth)):
        raise ValueError(f"model and truth must be the same 3-D shape, got "
                         f"{tuple(np.shape(model))} and {tuple(np.shape(truth))}")
    counts = runtime.call(_false_occupied_jit, model, truth, int(tolerance))
    occupied, false = jax.device_get(counts)
    return float(false_occupied_share(int(false), int(occupied)))


def precision(model, truth, tolerance: int = 1) -> float:
    """Share of OCCUPIED model voxels within `tolerance` voxels (Chebyshev) of a truth voxel:
    ``1 - false_occupied_rate(model, truth, tolerance)``, so 1.0 for a model with no OCCUPIED
    voxel. Returns a Python float in [0, 1]. Host wrapper."""
    _host_only("precision", "false_occupied_counts", model, truth)
    return 1.0 - false_occupied_rate(model, truth, tolerance)


def f_score(coverage, precision):
    """The F-score of a model: the harmonic mean ``2 c p / (c + p)`` of its coverage (recall
    of the truth voxels) and its precision, 0.0 where both are 0. Use the precision at
    tolerance 0: under range noise, returns smeared into the truth's neighbours raise the
    coverage and pass a 1-voxel tolerance, but not tolerance 0. Numpy, elementwise over
    batches; returns float64 (a numpy scalar for scalars)."""
    c = np.asarray(coverage, np.float64)
    p = np.asarray(precision, np.float64)
    s = c + p
    return np.where(s > 0, 2.0 * c * p / np.where(s > 0, s, 1.0), 0.0)


# --------------------------------------------------------------------------------------------
# Host-side input checks
# --------------------------------------------------------------------------------------------


def _check_points(name: str, x) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.sum(~np.isfinite(a)))
        raise ValueError(f"{name} must be finite (no NaN or inf), got {bad} non-finite values")
    return a.astype(np.float32, copy=False)


def _check_valid(valid, n: int) -> np.ndarray:
    v = np.asarray(valid)
    if v.shape != (n,):
        raise ValueError(f"valid must have shape ({n},), got {v.shape}")
    return v.astype(bool, copy=False)


def _check_budgets(max_steps, chunk_size) -> None:
    if max_steps is not None and not (isinstance(max_steps, int | np.integer) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if chunk_size is not None and not (isinstance(chunk_size, int | np.integer)
                                       and chunk_size >= 1):
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
