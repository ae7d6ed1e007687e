"""Ray casting: the watertight ray-triangle test, the pure-JAX BVH traversal kernel, and the
host entry `cast_rays` that picks a backend (this kernel or Embree) and devices.

* The kernel: one ray's traversal is a near-first descent over a small fixed-size stack
  (`_step`, one node per step; `_cast_one` runs it to the end). It is lifted with `vmap` over
  a pool of `chunk_size` lanes; a lane whose ray is done takes the next ray of the queue
  (`_cast_pool`), so lanes do not idle waiting for the slowest ray of a chunk and memory stays
  O(lanes) for millions of rays. Each step gathers one node record (`bvh.Bvh`) and evaluates
  both the slab test and the triangle test on it, selecting by node kind, which is what a
  vectorized CPU or GPU wants. `trace` is the jittable form.
* The triangle test (`_ray_triangles`) is the watertight algorithm of Woop, Benthin and Wald
  (JCGT 2013): vertices are transformed into a per-ray sheared frame and tested with 2D edge
  functions, so two triangles sharing an edge evaluate that edge with the same floating-point
  operations on the same numbers, with opposite signs: no ray slips through a shared edge or
  vertex. It is the package's only triangle test: Embree's hits (`embree_backend`) get their
  distance from it too, so both backends report the same t.
* `cast_rays` (host): validates, buckets the ray count (a few compiled shapes), and runs the
  kernel on one device or split over several (`_cast_sharded`, the BVH replicated), or runs
  a host backend's first hits (Embree on the CPU, Warp on a CUDA GPU or the CPU), whose t
  this module's triangle test recomputes (`_host_hits`). Lane counts and devices are
  explicit arguments of the kernels; the defaults come from the execution policy, not from
  the kernels.

Conventions (docs/DESIGN.md): a miss is ``t = inf`` and ``triangle = -1``.
"""

from __future__ import annotations

import functools
import math
import weakref
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import embree, warp
from skylight_jax.raycast.bvh import Bvh, LazyBvh, as_bvh
from skylight_jax.raycast.embree import EmbreeScene, embree_available
from skylight_jax.raycast.warp import WARP_EXTRA, WarpScene, warp_available, warp_devices

__all__ = [
    "BACKENDS",
    "RayHits",
    "cast_rays",
    "trace",
    "default_chunk_size",
    "embree_scene",
    "warp_scene",
    "jit_scene",
    "one_call_scene",
    "check_backend",
    "resolve_backend",
]

# Ray-casting backends: "auto" (Embree on the CPU when installed, Warp on CUDA GPUs when
# installed, else the JAX kernel), "jax", "embree", "warp".
BACKENDS = ("auto", "jax", "embree", "warp")

# Directions' zero components are replaced by this (signed) value before inverting, so that
# slab products are finite: |lo - o| * 1 / _TINY stays far below float32's max.
_TINY = 1e-20


class RayHits(NamedTuple):
    """First hits of a batch of rays.

    t: (n,) float32, the ray parameter of the hit: ``point = origin + t * direction``, so a
        distance in metres when the direction is a unit vector (in units of ``|direction|``
        otherwise). ``inf`` on a miss.
    triangle: (n,) int32, the index of the hit face in the mesh given to `build_bvh`, -1 on a
        miss.
    point: (n, 3) float32, metres, ``origin + t * direction`` for hits and the origin itself
        for misses (never NaN or inf).
    """

    t: jax.Array
    triangle: jax.Array
    point: jax.Array


# --------------------------------------------------------------------------------------------
# Single-ray kernel (pure JAX)
# --------------------------------------------------------------------------------------------

class _Ray(NamedTuple):
    """Per-ray constants: origin, direction, inverse direction and the watertight shear."""

    o: jax.Array  # (3,)
    inv: jax.Array  # (3,)
    mx: jax.Array  # (3,) rows of the shear: x' = mx . (v - o), ...
    my: jax.Array
    mz: jax.Array
    one: jax.Array  # () 1.0 the compiler cannot see through (see _ray_triangles)


def _prepare_ray(o, d) -> _Ray:
    """Per-ray constants of the slab test and of the Woop-Benthin-Wald shear (one ray)."""
    ad = jnp.abs(d)
    kz = jnp.argmax(ad)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    eye = jnp.eye(3, dtype=d.dtype)
    dz = d[kz]
    dz_safe = jnp.where(dz == 0, 1.0, dz)
    sx, sy, sz = d[kx] / dz_safe, d[ky] / dz_safe, 1.0 / dz_safe
    d_safe = jnp.where(ad < _TINY, jnp.where(d < 0, -_TINY, _TINY), d)
    return _Ray(
        o=o,
        inv=1.0 / d_safe,
        mx=eye[kx] - sx * eye[kz],
        my=eye[ky] - sy * eye[kz],
        mz=sz * eye[kz],
        # Always 1 (o was made finite by the caller), but not a compile-time constant.
        one=jnp.where(jnp.isnan(o[0]), 2.0, 1.0).astype(d.dtype),
    )


def _dot3(a, m):
    """a: (..., 3), m: (3,) -> (...,), written out so every vertex gets the same operations."""
    return a[..., 0] * m[0] + a[..., 1] * m[1] + a[..., 2] * m[2]


def _ray_triangles(ray: _Ray, tris):
    """Watertight ray-triangle test of one ray against k triangles.

    tris: (k, 9) float32 vertices (v0, v1, v2). Returns t (k,) float32 (inf where missed),
    the ray parameter.
    """
    a = tris[:, 0:3] - ray.o
    b = tris[:, 3:6] - ray.o
    c = tris[:, 6:9] - ray.o
    ax, ay, az = _dot3(a, ray.mx), _dot3(a, ray.my), _dot3(a, ray.mz)
    bx, by, bz = _dot3(b, ray.mx), _dot3(b, ray.my), _dot3(b, ray.mz)
    cx, cy, cz = _dot3(c, ray.mx), _dot3(c, ray.my), _dot3(c, ray.mz)
    # Watertightness needs each edge function to be the exact negation of the same edge's
    # function in the neighbouring triangle, i.e. round(round(p) - round(q)). XLA contracts
    # p - q into a fused multiply-add, which rounds only one product and breaks the symmetry
    # (rays slipped through vertices in tests). Scaling both rounded products by a runtime 1
    # makes any contraction fma(round(p), 1, -round(q)), which is exact again.
    one = ray.one
    u = (cx * by) * one - (cy * bx) * one
    v = (ax * cy) * one - (ay * cx) * one
    w = (bx * ay) * one - (by * ax) * one
    neg = (u < 0) | (v < 0) | (w < 0)
    pos = (u > 0) | (v > 0) | (w > 0)
    det = u + v + w
    ok = ~(neg & pos) & (det != 0)
    tt = (u * az + v * bz + w * cz) / jnp.where(det == 0, 1.0, det)
    return jnp.where(ok & (tt > 0), tt, jnp.inf)


def _ray_boxes(ray: _Ray, rec):
    """Slab test of one ray against the k boxes of an inner-node record (k, >= 6).

    Returns (t_enter (k,), hit (k,)), t_enter clamped at 0; empty boxes (lo = inf, hi = -inf)
    never hit. Written per axis with elementwise max/min: XLA on the CPU runs small
    reductions (``max(axis=-1)`` over 3) an order of magnitude slower than this.
    """
    tn = tf = None
    for ax in range(3):
        lo, hi = rec[:, ax], rec[:, 3 + ax]
        pos = ray.inv[ax] >= 0
        a = (jnp.where(pos, lo, hi) - ray.o[ax]) * ray.inv[ax]
        b = (jnp.where(pos, hi, lo) - ray.o[ax]) * ray.inv[ax]
        tn = a if tn is None else jnp.maximum(tn, a)
        tf = b if tf is None else jnp.minimum(tf, b)
    tn = jnp.maximum(tn, 0.0)
    return tn, tn <= tf * (1.0 + 4e-7)


def _min_index(values):
    """(min, first index of the min) of a short Python list of scalars, unrolled."""
    best, j = values[0], jnp.int32(0)
    for k in range(1, len(values)):
        better = values[k] < best
        best = jnp.where(better, values[k], best)
        j = jnp.where(better, jnp.int32(k), j)
    return best, j


class _State(NamedTuple):
    node: jax.Array  # () int32, the node to visit next, -1 when done
    sp: jax.Array  # () int32, stack entries in use
    stack: jax.Array  # (S,) int32 pending nodes
    stack_t: jax.Array  # (S,) float32, their entry distances
    t: jax.Array  # () float32, nearest hit so far (starts at the range limit)
    slot: jax.Array  # () int32, triangle slot of that hit, -1 for none


def _init_state(bvh: Bvh, ray_ok, t_limit) -> _State:
    s = bvh.stack_size
    return _State(
        node=jnp.where(ray_ok, 0, -1).astype(jnp.int32),
        sp=jnp.int32(0),
        stack=jnp.zeros((s,), jnp.int32),
        stack_t=jnp.full((s,), jnp.inf, jnp.float32),
        t=jnp.asarray(t_limit, jnp.float32),
        slot=jnp.int32(-1),
    )


def _step(bvh: Bvh, ray: _Ray, st: _State) -> _State:
    """Visit one node: test its triangles (leaf) or child boxes (inner), descend near-first.

    A finished ray (node -1) is left unchanged, so several steps can run per loop iteration.
    Small fixed-size loops (over the width, the stack) are unrolled into elementwise ops.
    """
    w = bvh.width
    s = bvh.stack_size
    active = st.node >= 0
    node = jnp.maximum(st.node, 0)
    rec = bvh.nodes[node]  # (w, 9): the one gather of the step
    c = bvh.child[node]
    leaf = c < 0

    # Leaf: nearest triangle of the block.
    tt = _ray_triangles(ray, rec)
    tmin, j = _min_index([tt[k] for k in range(w)])
    better = active & leaf & (tmin < st.t)
    t = jnp.where(better, tmin, st.t)
    slot = jnp.where(better, (-1 - c) * w + j, st.slot)

    # Inner node: children whose boxes are entered before the current nearest hit.
    tn, bhit = _ray_boxes(ray, rec)
    bhit = bhit & ~leaf & (tn < t)
    hit = [bhit[k] for k in range(w)]
    key = [jnp.where(hit[k], tn[k], jnp.inf) for k in range(w)]
    # rank[k] = hit children before k in (distance, index) order; the nearest has rank 0.
    rank = []
    for k in range(w):
        r = jnp.int32(0)
        for m in range(w):
            if m != k:
                before = (key[m] <= key[k]) if m < k else (key[m] < key[k])
                r = r + (before & hit[m]).astype(jnp.int32)
        rank.append(r)
    nhit = sum(h.astype(jnp.int32) for h in hit)
    _, j0 = _min_index(key)
    # Push the hit children other than the nearest: farthest deepest, next-nearest on top.
    lanes = jnp.arange(s, dtype=jnp.int32)
    stack, stack_t = st.stack, st.stack_t
    for k in range(w):
        # One scattered write per child (an out-of-range index drops it): 2.3x faster on the
        # CPU than selecting over all stack slots for each child.
        pos = jnp.where(hit[k] & (rank[k] >= 1), st.sp + nhit - 1 - rank[k], s)
        stack = stack.at[pos].set(c + k, mode="drop")
        stack_t = stack_t.at[pos].set(key[k], mode="drop")
    sp_push = st.sp + jnp.maximum(nhit - 1, 0)

    # Nothing to descend into: pop the topmost pending node still nearer than the best hit
    # (entries above it are culled by the hit found meanwhile).
    live = (lanes < st.sp) & (stack_t < t)
    top = jnp.max(jnp.where(live, lanes, -1))
    popped = stack[jnp.maximum(top, 0)]
    descend = nhit > 0
    next_node = jnp.where(descend, c + j0, jnp.where(top >= 0, popped, -1))
    next_node = jnp.where(active, next_node, -1)
    sp = jnp.where(descend, sp_push, jnp.maximum(top, 0))
    return _State(
        next_node.astype(jnp.int32), sp.astype(jnp.int32), stack, stack_t, t, slot.astype(jnp.int32)
    )


def _ray_ok(o, d, t_limit):
    """Whether a ray is traceable: finite origin and direction, non-zero direction, limit > 0."""
    return jnp.all(jnp.isfinite(o)) & jnp.all(jnp.isfinite(d)) & jnp.any(d != 0) & (t_limit > 0)


def _sanitize(o, d, ok):
    return jnp.where(ok, o, 0.0), jnp.where(ok, d, jnp.array([0.0, 0.0, 1.0], d.dtype))


def _hit_record(o, o_safe, d_safe, ok, hit, t):
    """(t, point) of one ray, for every backend: t where it hit (else inf); the point on the
    ray at t, the (sanitized) origin on a miss, the input origin for an invalid ray (0 where
    not finite)."""
    t_out = jnp.where(hit, t, jnp.inf)
    point = jnp.where(hit, o_safe + jnp.where(hit, t, 0.0) * d_safe, o_safe)
    point = jnp.where(jnp.isfinite(point), point, 0.0)
    return t_out, jnp.where(ok, point, jnp.where(jnp.isfinite(o), o, 0.0))


def _triangle_of(bvh: Bvh, slot):
    """Mesh triangle id of a traversal's final slot (-1: no hit)."""
    return jnp.where(slot >= 0, bvh.tri_ids[jnp.maximum(slot, 0)], -1)


def _cast_one(bvh: Bvh, o, d, t_limit):
    """Trace one ray to its end (the single-ray reference kernel).

    o, d: (3,) float32; t_limit: () float32 ray-parameter limit. Returns (t, triangle, point);
    a non-finite origin or direction or a zero direction is a miss.
    """
    ok = _ray_ok(o, d, t_limit)
    o_safe, d_safe = _sanitize(o, d, ok)
    ray = _prepare_ray(o_safe, d_safe)
    st = jax.lax.while_loop(
        lambda st: st.node >= 0, lambda st: _step(bvh, ray, st), _init_state(bvh, ok, t_limit)
    )
    t, point = _hit_record(o, o_safe, d_safe, ok, st.slot >= 0, st.t)
    return t, _triangle_of(bvh, st.slot), point


def _cast_pool(bvh: Bvh, origins, directions, t_limit, lanes: int, steps_per_iter: int = 8):
    """Trace n rays with a fixed pool of `lanes` vmapped traversals, refilled as rays finish.

    A plain ``vmap`` of `_cast_one` over a chunk runs every lane until the chunk's slowest ray
    is done (2-4x the mean step count on terrain frames). Here a lane that finishes writes its
    result and takes the next unstarted ray (in order, so a frame's coherent rays stay
    together), so all lanes stay busy until the queue runs dry. Memory is O(lanes) besides the
    (n,) outputs; results do not depend on `lanes` or `steps_per_iter`.

    origins, directions: (n, 3) float32; t_limit: (n,) float32. Returns (t, slot) (n,).
    """
    n = origins.shape[0]
    # Per-ray constants, computed once for all rays and packed in one (n, 17) table so that
    # starting a ray in a lane is a single row gather: o, inv, mx, my, mz (3 each), one, limit.
    ok = jax.vmap(_ray_ok)(origins, directions, t_limit)
    o_s, d_s = jax.vmap(_sanitize)(origins, directions, ok)
    rays = jax.vmap(_prepare_ray)(o_s, d_s)
    table = jnp.concatenate(
        [
            rays.o,
            rays.inv,
            rays.mx,
            rays.my,
            rays.mz,
            rays.one[:, None],
            jnp.where(ok, t_limit, -1.0)[:, None],
        ],
        axis=1,
    )

    def start(i):
        """Ray constants and initial state of ray i (i = -1: an idle lane)."""
        row = table[jnp.maximum(i, 0)]
        ray = _Ray(o=row[0:3], inv=row[3:6], mx=row[6:9], my=row[9:12], mz=row[12:15], one=row[15])
        return ray, _init_state(bvh, (i >= 0) & (row[16] > 0), row[16])

    start_v = jax.vmap(start)
    step_v = jax.vmap(lambda ray, st: _step(bvh, ray, st))
    rid0 = jnp.where(jnp.arange(lanes) < n, jnp.arange(lanes), -1).astype(jnp.int32)
    ray0, st0 = start_v(rid0)

    def body(carry):
        rid, ray, st, queued, t_out, s_out = carry
        if steps_per_iter == 1:
            st = step_v(ray, st)
        else:
            st = jax.lax.fori_loop(0, steps_per_iter, lambda _, s: step_v(ray, s), st)
        finished = st.node < 0
        out = jnp.where(finished & (rid >= 0), rid, n)  # n: dropped
        t_out = t_out.at[out].set(st.t, mode="drop")
        s_out = s_out.at[out].set(st.slot, mode="drop")
        fin = finished.astype(jnp.int32)
        new_id = queued + jnp.cumsum(fin) - 1
        new_id = jnp.where(finished & (new_id < n), new_id, -1)
        new_ray, new_st = start_v(new_id)

        def pick(a, b):
            return jnp.where(finished.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

        ray = jax.tree_util.tree_map(pick, new_ray, ray)
        # The stack contents need no reset: entries at or above sp are never read.
        st = st._replace(
            node=pick(new_st.node, st.node),
            sp=pick(new_st.sp, st.sp),
            t=pick(new_st.t, st.t),
            slot=pick(new_st.slot, st.slot),
        )
        rid = jnp.where(finished, new_id, rid)
        return rid, ray, st, queued + jnp.sum(fin), t_out, s_out

    carry = (
        rid0,
        ray0,
        st0,
        jnp.int32(min(lanes, n)),
        jnp.full((n,), jnp.inf, jnp.float32),
        jnp.full((n,), -1, jnp.int32),
    )
    carry = jax.lax.while_loop(lambda c: jnp.any(c[0] >= 0), body, carry)
    return carry[4], carry[5]


def _cast_chunked(
    bvh: Bvh, origins, directions, t_limit, chunk_size: int, steps_per_iter: int = 8
) -> RayHits:
    """Cast (n, 3) rays with a per-ray parameter limit (n,) through a pool of `chunk_size`
    lanes; pure JAX."""
    n = origins.shape[0]
    lanes = min(chunk_size, n)
    t, slot = _cast_pool(bvh, origins, directions, t_limit, lanes, steps_per_iter)
    ok = jax.vmap(_ray_ok)(origins, directions, t_limit)
    o_safe, d_safe = jax.vmap(_sanitize)(origins, directions, ok)
    t, point = jax.vmap(_hit_record)(origins, o_safe, d_safe, ok, slot >= 0, t)
    return RayHits(t=t, triangle=_triangle_of(bvh, slot), point=point)


def _t_limit(directions, max_range):
    """Ray-parameter limit per ray for a range limit in metres."""
    norm = jnp.linalg.norm(directions, axis=-1)
    return jnp.where(norm > 0, max_range / jnp.where(norm > 0, norm, 1.0), 0.0)


@functools.partial(runtime.jit, static_argnames=("chunk_size", "steps_per_iter"))
def _cast_jit(bvh, origins, directions, max_range, chunk_size, steps_per_iter=8):
    t_limit = _t_limit(directions, max_range)
    return _cast_chunked(bvh, origins, directions, t_limit, chunk_size, steps_per_iter)


# --------------------------------------------------------------------------------------------
# Embree's hits, finished with the kernel's triangle test (pure JAX around a host callback)
# --------------------------------------------------------------------------------------------


def _triangle_t(o, d, verts):
    """The kernel's watertight test of one ray against one triangle: t () float32, inf on a
    miss. o, d: (3,) float32, finite, d non-zero; verts: (9,) float32 (v0, v1, v2)."""
    return _ray_triangles(_prepare_ray(o, d), verts[None])[0]


def _host_hits(scene: EmbreeScene | WarpScene, origins, directions, t_limit,
               exact_t: bool = True) -> RayHits:
    """First hits of (n, 3) rays with per-ray limits (n,) from Embree (host callback) or Warp
    (foreign call on the program's device), with t and point recomputed by `_ray_triangles`
    on the hit face, so every backend reports the same t for the same face (exact_t False:
    the library's own t, skipping that test). Jittable and vmappable."""
    ok = jax.vmap(_ray_ok)(origins, directions, t_limit)
    o_safe, d_safe = jax.vmap(_sanitize)(origins, directions, ok)
    if isinstance(scene, WarpScene):
        prim, verts, t_first = warp.first_hits(scene, o_safe, d_safe,
                                               jnp.where(ok, t_limit, -1.0))
    else:
        prim, verts, t_first = embree.first_hits(scene, origins, directions, t_limit)
    if exact_t:
        t = jax.vmap(_triangle_t)(o_safe, d_safe, verts)
        # The backend may accept a ray the watertight test puts on the other side of an
        # edge; keep its distance then.
        t = jnp.where(jnp.isfinite(t), t, t_first)
    else:
        t = t_first
    hit = ok & (prim >= 0) & (t < t_limit)
    t, point = jax.vmap(_hit_record)(origins, o_safe, d_safe, ok, hit, t)
    return RayHits(t=t, triangle=jnp.where(hit, prim, -1).astype(jnp.int32), point=point)


@runtime.jit
def _cast_host_jit(scene, origins, directions, max_range):
    return _host_hits(scene, origins, directions, _t_limit(directions, max_range))


def embree_scene(bvh: Bvh | LazyBvh) -> EmbreeScene:
    """The Embree scene of `bvh` (host; built once per BVH, or per `LazyBvh` without building
    its BVH): pass it to `trace` in place of the BVH to cast with Embree from jitted code on
    the CPU (see `embree_backend`)."""
    if not isinstance(bvh, Bvh | LazyBvh):
        raise ValueError(f"embree_scene.bvh must be a Bvh from build_bvh or a LazyBvh, got "
                         f"{type(bvh).__name__}")
    return embree.scene(bvh)


def warp_scene(bvh: Bvh | LazyBvh) -> WarpScene:
    """The Warp scene of `bvh` (host; made once per BVH, or per `LazyBvh` without building its
    BVH; its meshes are built on each device's first cast): pass it to `trace` in place of
    the BVH to cast with Warp from jitted code on a CUDA GPU or the CPU (`raycast.warp`)."""
    if not isinstance(bvh, Bvh | LazyBvh):
        raise ValueError(f"warp_scene.bvh must be a Bvh from build_bvh or a LazyBvh, got "
                         f"{type(bvh).__name__}")
    return warp.scene(bvh)


def one_call_scene(scene) -> bool:
    """Whether `trace` casts `scene` in one backend call per batch (an `EmbreeScene` or a
    `WarpScene`: vmap every frame into that call) rather than with the JAX kernel (map
    frames in chunks of lanes)."""
    return isinstance(scene, EmbreeScene | WarpScene)


def jit_scene(bvh: Bvh | LazyBvh, backend: str):
    """What `trace` takes for a resolved backend ('jax', 'embree' or 'warp', as
    `resolve_backend` gives): the `Bvh` (built now if lazy), the `EmbreeScene` or the
    `WarpScene`."""
    if backend == "embree":
        return embree_scene(bvh)
    if backend == "warp":
        return warp_scene(bvh)
    return as_bvh(bvh)


# --------------------------------------------------------------------------------------------
# Jittable entry and host entry
# --------------------------------------------------------------------------------------------

_RAYS = runtime.RAYS


@functools.partial(runtime.jit, static_argnames=("mesh", "chunk_size", "steps_per_iter"))
def _cast_sharded(bvh, mesh, origins, directions, max_range, chunk_size, steps_per_iter=8):
    """`_cast_jit` with the rays split over the devices of a 1-D mesh (the BVH replicated);
    every device casts its share with the same kernel, so the hits are identical."""

    def per_device(o, d, r, b):
        return _cast_chunked(b, o, d, _t_limit(d, r), chunk_size, steps_per_iter)

    return runtime.split_map(per_device, mesh, (True, True, False, False))(
        origins, directions, max_range, bvh)


_REPLICA_CACHE: dict = {}


def _replicated(bvh: Bvh, mesh):
    """The BVH placed on every device of `mesh` (copied once per BVH and mesh, cached by the
    BVH's identity): its arrays may be committed to one device."""

    key = (id(bvh.nodes), mesh)
    hit = _REPLICA_CACHE.get(key)
    if hit is not None and hit[0]() is bvh.nodes:
        return hit[1]
    replica = runtime.replicate(bvh, mesh)
    if len(_REPLICA_CACHE) >= 4:
        _REPLICA_CACHE.clear()
    _REPLICA_CACHE[key] = (weakref.ref(bvh.nodes), replica)
    return replica


def trace(
    scene,
    origins,
    directions,
    max_range=jnp.inf,
    *,
    chunk_size: int,
    steps_per_refill: int = 8,
    exact_t: bool = True,
) -> RayHits:
    """The jittable form of `cast_rays`: no host checks, jit- and vmap-friendly.

    scene: a `Bvh` (the JAX kernel, any backend), an `EmbreeScene` from `embree_scene`
        (Embree through a host callback: for programs that run on the CPU; the rays of every
        vmapped member go to Embree in one call) or a `WarpScene` from `warp_scene` (Warp's
        mesh queries as a foreign call on the program's device, CUDA or CPU; vmapped members
        go in one launch); a `LazyBvh` outside `jit` casts with its `Bvh` (built then if it
        was not).
    origins, directions: (n, 3) float32 (t in units of ``|direction|``); max_range: metres,
    a scalar or (n,) array, may be traced. chunk_size (static, required: the kernel knows
    nothing of the machine; `default_chunk_size()` gives the execution policy's): lanes of
    the kernel's refilled pool (unused by an `EmbreeScene`). steps_per_refill (static):
    traversal steps between refills (a finished lane idles for at most this many steps).
    Results do not depend on either, nor on the scene's backend beyond the tolerance
    `cast_rays` documents. exact_t (static) False: an `EmbreeScene` or `WarpScene` reports
    its library's own t (float32, within ~1e-6 relative of the kernel's test, the same
    triangle), skipping the kernel's triangle test on the hit face: for reductions that only
    bin the points (the achievable bound); the JAX kernel ignores it.
    """
    origins = jnp.asarray(origins, jnp.float32)
    directions = jnp.asarray(directions, jnp.float32)
    t_limit = _t_limit(directions, jnp.asarray(max_range, jnp.float32))
    if one_call_scene(scene):
        return _host_hits(scene, origins, directions, t_limit, exact_t)
    if isinstance(scene, LazyBvh):
        scene = scene.get()
    return _cast_chunked(scene, origins, directions, t_limit, chunk_size, steps_per_refill)


def default_chunk_size(backend: str | None = None) -> int:
    """Lanes of the kernel's refilled pool per device for a backend (default: JAX's default
    backend), as the execution policy chooses them (`runtime.Policy.ray_lanes`)."""
    return runtime.policy(backend).ray_lanes


def check_backend(backend: str) -> None:
    """Refuses, without starting JAX, a backend that is not in `BACKENDS` or whose package is
    not installed (ConfigError, one line naming the package or extra)."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got "
                          f"{backend!r}")
    if backend == "embree" and not embree_available():
        raise ConfigError("backend='embree' needs the embreex package (pip install embreex)")
    if backend == "warp" and not warp_available():
        raise ConfigError(f"backend='warp' {WARP_EXTRA}")


def resolve_backend(backend: str) -> str:
    """'jax' | 'embree' | 'warp' | 'auto' -> 'jax', 'embree' or 'warp'. auto, by the
    execution policy's platform: Embree on the CPU when embreex is installed, Warp on a GPU
    when warp-lang is installed and sees a CUDA device, else the JAX kernel. Raises
    ConfigError for an unknown backend, a missing package (`check_backend`), or 'warp' where
    Warp cannot run (a TPU, or a GPU without CUDA for Warp)."""
    check_backend(backend)
    platform = runtime.policy().platform  # where the program runs
    if backend == "auto":
        if platform == "cpu":
            return "embree" if embree_available() else "jax"
        return "warp" if platform == "gpu" and warp_devices("gpu") else "jax"
    if backend == "warp" and not warp_devices(platform):
        raise ConfigError(f"backend='warp' runs on the CPU or on CUDA GPUs that Warp sees; "
                          f"JAX's platform here is {platform!r} (use backend='jax' or 'auto')")
    return backend


def _check_max_range(max_range) -> float:
    try:
        value = float(max_range)
    except (TypeError, ValueError):
        raise ValueError(
            f"max_range must be a number > 0 (inf allowed), got {max_range!r}"
        ) from None
    if math.isnan(value) or value <= 0:
        raise ValueError(f"max_range must be a number > 0 (inf allowed), got {max_range!r}")
    return value


# Rays per padding block of the Embree and Warp paths (their compiled program is cheap
# elementwise work around one call).
_HOST_BLOCK = 1 << 16


def _bucket(n: int, block: int) -> int:
    """Padded ray count: the next power of two (>= 64) up to `block`, else whole blocks, so
    that callers with varying n reuse a few compiled kernels."""
    return max(64, 1 << (n - 1).bit_length()) if n <= block else -(-n // block) * block


def _pad_rays(o, d, n_pad):
    """Pad (n, 3) rays to n_pad with zero-direction rays (a miss that costs one step).
    Host arrays, and any arrays on the CPU, are padded on the host (a memcpy): an eager
    `jnp.pad` would compile once per ray count, which is every call for callers whose counts
    vary (the light tests of the clock)."""
    on_host = not isinstance(o, jax.Array) and not isinstance(d, jax.Array)
    if on_host or runtime.policy().platform == "cpu":
        o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
        pad = np.pad
    else:
        o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
        pad = jnp.pad
    n = o.shape[0]
    if n_pad != n:
        o = pad(o, ((0, n_pad - n), (0, 0)))
        d = pad(d, ((0, n_pad - n), (0, 0)))
    return o, d


def _trim(hits: RayHits, n: int) -> RayHits:
    """The first n hits. On the CPU the padded hits are cut on the host and put back (a
    memcpy); an eager slice would compile once per ray count."""
    if runtime.policy().platform == "cpu":
        return RayHits(*(jax.device_put(np.asarray(x)[:n]) for x in hits))
    return RayHits(*(x[:n] for x in hits))


def cast_rays(
    bvh: Bvh | LazyBvh,
    origins,
    directions,
    max_range=math.inf,
    *,
    backend: str = "auto",
    chunk_size: int | None = None,
    devices=None,
) -> RayHits:
    """First hit of each ray against the mesh of `bvh`: a `Bvh`, or a `LazyBvh`, whose BVH is
    built only when the jax backend casts (Embree casts its triangles directly).

    origins: (n, 3) float32, metres.
    directions: (n, 3) float32, any non-zero length; t is measured in units of
        ``|direction|`` (metres for unit directions).
    max_range: metres (a distance, whatever ``|direction|``), > 0; hits farther than it are
        misses.
    backend: 'jax' (the reference kernel), 'embree' (host, needs embreex), 'warp' (Warp's
        mesh queries on the program's device, CUDA or CPU; needs the gpu extra) or 'auto'
        (`resolve_backend`: Embree on the CPU, Warp on CUDA, when installed, else jax). All
        give the same `RayHits`: the same triangle but where a ray passes within float
        rounding of an edge (>= 99.9 % of rays agree with the kernel in the tests; Warp and
        Embree agreed on every ray tested), and t from the same float32 test (equal to
        ~1 ulp, rtol 2e-6).
    chunk_size: lanes per device of the jax backend's refilled pool (default: the execution
        policy's `ray_lanes`); results do not depend on it. The ray count is padded to a power
        of two (or a multiple of the lanes) so that varying n reuses a few compiled kernels.
    devices: jax backend only: None (every local device of JAX's default backend), an int k
        (the first k) or a sequence of devices (`runtime.mesh`); the rays are split over
        them (the BVH replicated) and the hits gathered on the first. One XLA:CPU device casts
        on one core: with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
        (`runtime.use_host_cores`, the CLI's default) a CPU casts on N cores. Results do not
        depend on it.

    A ray with a non-finite origin or direction, or a zero direction, is a miss. This entry
    validates on the host and raises TypeError with traced arguments; inside `jit` / `vmap`
    call `trace` instead. Returns `RayHits` of jax arrays.
    """
    runtime.host_only("raycast.caster.cast_rays", "raycast.caster.trace", bvh, origins,
                        directions, max_range,
                        why=" (it checks its inputs and picks backend and devices)")
    if not isinstance(bvh, Bvh | LazyBvh):
        raise ValueError(f"cast_rays.bvh must be a Bvh from build_bvh or a LazyBvh, got "
                         f"{type(bvh).__name__}")
    o_shape, d_shape = np.shape(origins), np.shape(directions)
    if len(o_shape) != 2 or o_shape[-1] != 3:
        raise ValueError(f"cast_rays.origins must have shape (n, 3), got {o_shape}")
    if d_shape != o_shape:
        raise ValueError(
            f"cast_rays.directions must have the shape of origins {o_shape}, got {d_shape}"
        )
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"cast_rays.chunk_size must be an integer >= 1, got {chunk_size!r}")
    value = _check_max_range(max_range)
    backend = resolve_backend(backend)
    n = o_shape[0]
    if n == 0:
        return RayHits(
            t=jnp.zeros((0,), jnp.float32),
            triangle=jnp.zeros((0,), jnp.int32),
            point=jnp.zeros((0, 3), jnp.float32),
        )
    if backend in ("embree", "warp"):
        # One call on the default device (Embree threads over the host's cores itself).
        o, d = _pad_rays(origins, directions, _bucket(n, _HOST_BLOCK))
        hits = runtime.call(_cast_host_jit, jit_scene(bvh, backend), o, d, jnp.float32(value))
    else:
        hits = _cast_jax(as_bvh(bvh), origins, directions, value, chunk_size, devices)
    if hits.t.shape[0] != n:
        hits = _trim(hits, n)
    return hits


def _cast_jax(bvh, origins, directions, value, chunk_size, devices) -> RayHits:
    """The JAX kernel on one device or split over a mesh; hits padded to the bucketed count.
    Sizes, mesh and compilation come from the execution policy (`runtime`)."""
    mesh = runtime.mesh(devices, _RAYS)
    n_dev = 1 if mesh is None else mesh.devices.size
    chunk = chunk_size or runtime.policy().ray_lanes
    per_pad = _bucket(-(-len(origins) // n_dev), chunk)
    o, d = _pad_rays(origins, directions, per_pad * n_dev)
    lanes = min(chunk, per_pad)
    if mesh is None:
        args = (bvh, o, d, jnp.float32(value))
        return runtime.compiled(_cast_jit, *args, chunk_size=lanes)(*args, chunk_size=lanes)

    # Place the rays on the mesh (they may be committed to one device).
    o, d = runtime.deal((o, d), mesh)
    args = (_replicated(bvh, mesh), mesh, o, d, jnp.float32(value))
    hits = runtime.compiled(_cast_sharded, *args, chunk_size=lanes)(*args, chunk_size=lanes)
    return runtime.gather_to_first(mesh, hits)
