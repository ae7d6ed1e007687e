"""NVIDIA Warp's mesh ray queries (the optional ``gpu`` extra, warp-lang), callable from jitted
code on CUDA GPUs and on the CPU.

`scene(bvh)` builds (once per BVH, or per `LazyBvh` without building its BVH) a Warp mesh of
the mesh's triangles, in input order and unindexed like Embree's, and returns a `WarpScene`:
a pytree with no array leaves whose static `token` names the host-side registry entry, so it
passes through `jit`, `vmap` and `lax.map` like a BVH or an `EmbreeScene`.
`first_hits(scene, ...)` is jittable and returns what `embree.first_hits` returns (per ray the
hit face, that face's vertices and the query's ray parameter), so `caster` finishes both the
same way: t from its own watertight triangle test on the face's vertices.

What runs where. The call is an XLA foreign function (`warp.jax_callable`, Warp's JAX
interop): XLA hands Warp its own buffers (no copies) and Warp launches one thread per ray
running `wp.mesh_query_ray` (Warp's BVH and its watertight Woop-Benthin-Wald test).
* On a CUDA device the launch goes on XLA's stream, on the mesh built on that GPU: the rays
  never leave the device, and XLA schedules the cast with the rest of the program.
* On the CPU the same call runs Warp's CPU kernel in the thread executing the XLA program.
  It is for parity tests and for machines without Embree: Embree is several times faster on
  the CPU, so `backend="auto"` keeps Embree there.
Warp compiles its kernel once per device kind and caches it on disk (Warp's kernel cache),
so the first call of a process may take seconds. A Warp mesh lives on one device; a call from
another device of the same platform builds that device's mesh on first use. In a program
sharded over several GPUs, call it inside `jax.shard_map` so that each device casts its share.
"""

from __future__ import annotations

import dataclasses
import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.raycast.bvh import Bvh, LazyBvh
from skylight_jax.raycast.handles import HostScenes, anchor_of, mesh_triangles

__all__ = ["WarpScene", "WARP_EXTRA", "warp_available", "warp_devices", "scene", "first_hits"]

# The one sentence every missing-Warp error says.
WARP_EXTRA = "needs NVIDIA Warp: pip install 'skylight_jax[gpu]' (the warp-lang package)"


@functools.partial(jax.tree_util.register_dataclass, data_fields=[],
                   meta_fields=["token", "n_faces"])
@dataclasses.dataclass(frozen=True)
class WarpScene:
    """A handle on host-side Warp meshes of one triangle mesh (static: no array leaves).

    token: names the meshes in this process's registry (they live as long as the BVH or
        `LazyBvh` they were made from).
    n_faces: faces of the mesh (triangle ids are in [0, n_faces)).
    """

    token: int
    n_faces: int


def warp_available() -> bool:
    """Whether the optional warp-lang package can be imported."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def warp_devices(platform: str) -> bool:
    """Whether Warp can run where JAX's `platform` ('cpu' or 'gpu') runs: installed, and for
    'gpu' built with CUDA and seeing a CUDA driver. Initializes Warp (quietly)."""
    if not warp_available():
        return False
    if platform == "cpu":
        return True
    return platform == "gpu" and _runtime()[0].is_cuda_available()


@functools.cache
def _runtime():
    """(the warp module, the first-hit kernel), initialized once per process."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no banner, no per-module load lines
    wp.init()

    @wp.kernel
    def first_hits_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
                          directions: wp.array(dtype=wp.vec3),
                          t_limit: wp.array(dtype=wp.float32), face: wp.array(dtype=wp.int32),
                          verts: wp.array2d(dtype=wp.float32), t: wp.array(dtype=wp.float32)):
        i = wp.tid()
        face[i] = -1
        t[i] = wp.inf
        for k in range(9):
            verts[i, k] = 0.0
        # Untraceable rays come with a limit <= 0 (the caller sanitizes them).
        if t_limit[i] > 0.0:
            q = wp.mesh_query_ray(mesh, origins[i], directions[i], t_limit[i])
            if q.result:
                face[i] = q.face
                t[i] = q.t
                m = wp.mesh_get(mesh)
                for k in range(3):
                    p = m.points[m.indices[q.face * 3 + k]]
                    verts[i, 3 * k + 0] = p[0]
                    verts[i, 3 * k + 1] = p[1]
                    verts[i, 3 * k + 2] = p[2]

    return wp, first_hits_kernel


class _Entry:
    """The meshes of one scene, one per Warp device, and its jittable call."""

    def __init__(self, triangles: np.ndarray):
        self.points = np.ascontiguousarray(triangles.reshape(-1, 3), np.float32)
        self.meshes: dict[str, object] = {}
        self.lock = threading.Lock()
        self.call = None

    def mesh(self, device):
        """The Warp mesh on `device` (a Warp device), built on first use."""
        key = str(device)
        with self.lock:
            m = self.meshes.get(key)
            if m is None:
                wp = _runtime()[0]
                pts = wp.array(self.points, dtype=wp.vec3, device=device)
                idx = wp.array(np.arange(len(self.points), dtype=np.int32), dtype=wp.int32,
                               device=device)
                m = self.meshes[key] = wp.Mesh(points=pts, indices=idx)
            return m


_SCENES = HostScenes("Warp")


def _jittable(entry: _Entry):
    """`entry`'s jittable first-hit call: flat rays (n, 3) -> (face, verts, t); under `vmap`
    every member's rays go to one launch (flattened), as Embree's callback does."""
    wp, kernel = _runtime()

    def launch(origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
               t_limit: wp.array(dtype=wp.float32), face: wp.array(dtype=wp.int32),
               verts: wp.array2d(dtype=wp.float32), t: wp.array(dtype=wp.float32)):
        # Runs when XLA executes the call, on XLA's buffers and (on a GPU) its stream.
        device = origins.device
        wp.launch(kernel, dim=origins.shape[0],
                  inputs=[entry.mesh(device).id, origins, directions, t_limit],
                  outputs=[face, verts, t], device=device)

    # No graph capture: on the CPU Warp allows none, and on a GPU the call is one launch.
    ffi = wp.jax_callable(launch, num_outputs=3, graph_mode=wp.JaxCallableGraphMode.NONE,
                          vmap_method="sequential")

    @jax.custom_batching.custom_vmap
    def call(o, d, tl):
        n = o.shape[0]
        return tuple(ffi(o, d, tl, output_dims={"face": (n,), "verts": (n, 9), "t": (n,)}))

    @call.def_vmap
    def _batched(axis_size, in_batched, o, d, tl):
        o, d, tl = (x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                    for x, b in zip((o, d, tl), in_batched, strict=True))
        n = o.shape[1]
        out = call(o.reshape(-1, 3), d.reshape(-1, 3), tl.reshape(-1))
        return (tuple(x.reshape((axis_size, n) + x.shape[1:]) for x in out),
                (True, True, True))

    return call


def scene(bvh: Bvh | LazyBvh) -> WarpScene:
    """The Warp scene of `bvh` (host): made on the first call for this BVH, then reused;
    released when the BVH's arrays are. A `LazyBvh` gives its triangles without building its
    BVH. The meshes themselves are built on the first cast on each device. Needs warp-lang
    (see `warp_available`)."""
    anchor = anchor_of(bvh)
    token = _SCENES.find(anchor)
    if token is not None:
        return WarpScene(token, bvh.n_faces)
    entry = _Entry(mesh_triangles(bvh))
    entry.call = _jittable(entry)
    return WarpScene(_SCENES.add(anchor, entry), bvh.n_faces)


def first_hits(scene: WarpScene, origins, directions, t_limit):
    """Warp's first hit of each ray, from jitted code (CPU or CUDA), vmappable.

    origins, directions: (n, 3) float32, finite; t_limit: (n,) float32 ray-parameter
    limits, <= 0 for a ray not to cast. Returns (face (n,) int32, -1 on a miss; vertices
    (n, 9) float32 of that face, zero on a miss; t (n,) float32, Warp's ray parameter, inf on
    a miss).
    """
    return _SCENES.get(scene.token).call(origins, directions, t_limit)
