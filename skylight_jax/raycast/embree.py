"""Embree's first hits on the host (the optional `embreex` package), callable from jitted code.

`scene(bvh)` builds (once per BVH, or per `LazyBvh` without building its BVH) an Embree scene
of the mesh's triangles and returns an
`EmbreeScene`: a pytree with no array leaves whose static `token` names that host scene, so it
can be passed through `jit`, `vmap` and `lax.map` like a BVH. `first_hits(scene, ...)` is
jittable: it calls the host on XLA's buffers (`jax.experimental.buffer_callback`, the
zero-copy sibling of `jax.pure_callback`; see `first_hits` for why not pure_callback), so the
rays of every member of an enclosing `vmap` reach Embree in one call
(``vmap_method="expand_dims"``), and returns per ray Embree's hit face, that face's vertices
and Embree's distance. `raycast` recomputes t from
the vertices with its watertight triangle test (the package's only one), so both backends
report the same distances.

The callback runs on the host, in the thread executing the XLA program: on the CPU that costs
no copies; it is not available for accelerator programs, where the execution policy uses the
JAX kernel. In a program sharded over several devices, split it with `jax.shard_map` so that
each device calls back for its own share (under automatic partitioning a callback runs on one
device only). Embree works in float32: the scene is moved next to the
origin (as trimesh does) and the rays with it.
"""

from __future__ import annotations

import dataclasses
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.raycast.bvh import Bvh, LazyBvh
from skylight_jax.raycast.handles import HostScenes, anchor_of, mesh_triangles

__all__ = ["EmbreeScene", "embree_available", "scene", "first_hits", "host_first_hits"]

VMAP_METHODS = ("expand_dims", "broadcast_all", "sequential")


@functools.partial(jax.tree_util.register_dataclass, data_fields=[],
                   meta_fields=["token", "n_faces", "vmap_method"])
@dataclasses.dataclass(frozen=True)
class EmbreeScene:
    """A handle on a host Embree scene (static: no array leaves; hashable).

    token: names the scene in this process's registry (it lives as long as its BVH or
        `LazyBvh`).
    n_faces: faces of the mesh (triangle ids are in [0, n_faces)).
    vmap_method: how `first_hits` is batched under `vmap` (as for `jax.pure_callback`):
        'expand_dims' (one host call for all members; the default), 'broadcast_all' (the
        same, every input broadcast to the batch first) or 'sequential' (one call per member).
    """

    token: int
    n_faces: int
    vmap_method: str = "expand_dims"


def embree_available() -> bool:
    """Whether the optional embreex package (Embree through trimesh) can be imported."""
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


# token -> (Embree scene, shift (3,) float32, triangles (n_faces + 1, 9) float32 in input
# order, then an all-zero row that misses gather)
_SCENES = HostScenes("Embree")


def scene(bvh: Bvh | LazyBvh, *, vmap_method: str = "expand_dims") -> EmbreeScene:
    """The Embree scene of `bvh` (host): built on the first call for this BVH, then reused;
    released when the BVH's arrays are. A `LazyBvh` gives its triangles without building its
    BVH (the same float32 triangles in the same order, so the same hits). Needs embreex (see
    `embree_available`)."""
    if vmap_method not in VMAP_METHODS:
        raise ValueError(f"vmap_method must be one of {', '.join(VMAP_METHODS)}, got "
                         f"{vmap_method!r}")
    anchor = anchor_of(bvh)
    token = _SCENES.find(anchor)
    if token is not None:
        return EmbreeScene(token, bvh.n_faces, vmap_method)
    from embreex import mesh_construction, rtcore_scene

    tris = mesh_triangles(bvh)  # (n_faces, 3, 3) float32, input order: what the kernel tests
    verts = tris.reshape(-1, 3).astype(np.float64)
    shift = verts.min(axis=0)
    es = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(
        es, (verts - shift).astype(np.float32),
        np.arange(len(verts), dtype=np.int32).reshape(-1, 3))
    # The shift is a float32 vertex coordinate: a float32 subtraction of it is correctly
    # rounded, as the float64 subtraction rounded to float32 would be.
    padded = np.concatenate([tris.reshape(-1, 9), np.zeros((1, 9), np.float32)])
    token = _SCENES.add(anchor, (es, shift.astype(np.float32), padded))
    return EmbreeScene(token, bvh.n_faces, vmap_method)


def host_first_hits(token: int, origins, directions, t_limit):
    """Embree's first hit of each ray (host, numpy), for any common leading shape ``...``.

    origins, directions: (..., 3) float32; t_limit: (...) float32 ray-parameter limits (the
    leading shapes broadcast together). Rays with a non-finite origin or direction, a zero
    direction or a limit <= 0 are not cast. Returns (face (...) int32, -1 on a miss;
    vertices (..., 9) float32 of that face, zero on a miss; t (...) float32, Embree's
    distance, inf on a miss).
    """
    lead = np.broadcast_shapes(np.shape(origins)[:-1], np.shape(directions)[:-1],
                               np.shape(t_limit))
    out = (np.empty(lead, np.int32), np.empty(lead + (9,), np.float32),
           np.empty(lead, np.float32))
    _first_hits_into(token, origins, directions, t_limit, *out)
    return out


def _first_hits_into(token, origins, directions, t_limit, face, verts, t) -> None:
    """`host_first_hits` writing into preallocated C-contiguous outputs face (...), verts
    (..., 9), t (...) (for the callback: XLA's own output buffers, no copies)."""
    es, shift, tris = _SCENES.get(token)
    lead = face.shape
    o = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, np.float32), lead + (3,)))
    d = np.ascontiguousarray(np.broadcast_to(np.asarray(directions, np.float32), lead + (3,)))
    tl = np.ascontiguousarray(np.broadcast_to(np.asarray(t_limit, np.float32), lead))
    o, d, tl = o.reshape(-1, 3), d.reshape(-1, 3), tl.reshape(-1)
    face, verts, t = face.reshape(-1), verts.reshape(-1, 9), t.reshape(-1)
    ok = (np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (d != 0).any(axis=1)
          & (tl > 0))
    every = bool(ok.all())
    idx = None if every else np.flatnonzero(ok)
    face.fill(-1)
    t.fill(np.inf)
    if every or idx.size:
        sel = slice(None) if every else idx
        prim, tfar = _run_threaded(es, o[sel] - shift,
                                   d if every else np.ascontiguousarray(d[idx]),
                                   np.minimum(tl[sel], np.float32(1e37)))
        hit = prim >= 0
        face[sel] = np.where(hit, prim, -1)
        t[sel] = np.where(hit, tfar, np.float32(np.inf))
    # Misses (and rays not cast, face -1) gather the all-zero last row.
    np.take(tris, np.where(face >= 0, face, len(tris) - 1), axis=0, out=verts, mode="clip")


def _run_threaded(es, o, d, dists):
    """Embree's first hits of (n, 3) rays: (primID (n,) int32, tfar (n,) float32).

    Embree releases the GIL while it traces, so the rays are split into contiguous blocks
    over `runtime.Policy.host_threads` threads (the CPUs this process may use: 2.1x on the
    project's 2-core CPU, docs/BENCHMARKS.md); calls under `host_thread_min_rays` rays per
    thread stay on the calling thread. The hits do not depend on the split."""

    pol = runtime.policy("cpu", n_devices=1)  # host threads do not depend on devices
    n = len(o)
    k = int(max(1, min(pol.host_threads, n // max(pol.host_thread_min_rays, 1))))
    prim, tfar = np.empty(n, np.int32), np.empty(n, np.float32)

    def block(lo, hi):
        res = es.run(o[lo:hi], d[lo:hi], dists=dists[lo:hi], output=1)
        prim[lo:hi] = res["primID"]
        tfar[lo:hi] = res["tfar"]

    edges = [n * j // k for j in range(k + 1)]
    if k == 1:
        block(0, n)
        return prim, tfar
    errors = []

    def guarded(lo, hi):
        try:
            block(lo, hi)
        except BaseException as e:  # noqa: BLE001 -- re-raised on the calling thread
            errors.append(e)

    threads = [threading.Thread(target=guarded, args=(edges[j], edges[j + 1]))
               for j in range(1, k)]
    for th in threads:
        th.start()
    guarded(edges[0], edges[1])
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    return prim, tfar


def _write_first_hits(token: int, ctx, out, origins, directions, t_limit) -> None:
    """The buffer callback: Embree on XLA's own input buffers, its results written into the
    output buffers (no copies)."""
    del ctx
    face, verts, t = (np.asarray(b) for b in out)
    _first_hits_into(token, np.asarray(origins), np.asarray(directions),
                     np.asarray(t_limit), face, verts, t)


def first_hits(scene: EmbreeScene, origins, directions, t_limit):
    """`host_first_hits` from jitted code, vmappable (see `EmbreeScene.vmap_method`).

    origins, directions: (n, 3) float32; t_limit: (n,) float32. Returns (face (n,) int32,
    vertices (n, 9) float32, t (n,) float32).

    A host callback on XLA's buffers (`jax.experimental.buffer_callback`), not
    `jax.pure_callback`: pure_callback first copies every operand onto CPU device 0 with
    `device_put`, and with several host devices running callbacks at once that copy waits
    for a thread of XLA's CPU pool, all of whose threads are waiting in the callbacks: the
    program hangs (seen with 0.6 M rays per call on 2 host devices). In a sharded program
    call it inside `jax.shard_map`, so that each device calls back for its own share.
    """
    from jax.experimental.buffer_callback import buffer_callback

    n = origins.shape[0]
    out = (jax.ShapeDtypeStruct((n,), jnp.int32), jax.ShapeDtypeStruct((n, 9), jnp.float32),
           jax.ShapeDtypeStruct((n,), jnp.float32))
    call = buffer_callback(functools.partial(_write_first_hits, scene.token), out,
                           vmap_method=scene.vmap_method)
    return call(origins, directions, t_limit)
