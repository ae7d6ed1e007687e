"""Execution policy: the one module that knows the machine.

The kernels (BVH traversal, voxel walk, carving, visibility, view scoring, registration) take
their chunk and lane sizes as explicit static arguments and never look at the backend, the
device count or the CPU set. The host wrappers and the runner ask this module instead:

* `policy` chooses, once per backend and device count, the sizes the kernels get: the BVH
  lane pool, the lockstep ray chunks of carving and of scoring, how rays are dealt to
  devices, and whether the CPU compile trick is used.
* `mesh` is the 1-D device mesh one call's rays are split over (None for one device).
* `compiled` compiles a jitted function ahead of time for one argument signature, under the
  policy's compile trick, caches the executable and returns it; the caller calls that
  executable, so the trick never depends on JAX's own caches.

The CPU compile trick. What XLA:CPU makes of a loop kernel (a carving walk, a BVH traversal)
depends on the CPUs it may use while it compiles: compiled with more than one, each step's
small memory-bound ops are split into parallel tasks, which costs more than it gains at these
sizes, once per step (the split is not visible in the optimized HLO text; the measured effect
is in docs/BENCHMARKS.md). `compiled` therefore compiles such kernels with
the process restricted to one CPU, for the duration of the compile only (not while lowering,
never while running), and then gives every thread its own CPU set back exactly; threads
started during the compile get the calling thread's set. The whole process is restricted,
not only the calling thread, because the compile does part of its work on XLA's own threads,
which cannot be told apart from the caller's (restricting only the calling thread was
measured to lose the benefit, docs/BENCHMARKS.md); a thread of the user's that runs during
those seconds runs on one CPU. The compiled executable then runs like any other, on as many
cores as its devices use. ``SKYLIGHT_ONE_CORE_COMPILE=0`` turns the trick off; it is never
used on GPU or TPU, without per-thread CPU affinity (non-Linux), or with one CPU.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import inspect
import os
import threading

import jax
import numpy as np
from jax.sharding import Mesh, SingleDeviceSharding

from skylight_jax.core.errors import ConfigError, one_line

__all__ = [
    "Policy",
    "default_platform",
    "policy",
    "mesh",
    "compiled",
    "host_only",
    "Executable",
    "compile_count",
    "clear_cache",
    "RAYS",
    "GEODESIC_BACKENDS",
]

# The mesh axis one call's rays are split along.
RAYS = "rays"

_ENV_ONE_CORE = "SKYLIGHT_ONE_CORE_COMPILE"


@dataclasses.dataclass(frozen=True)
class Policy:
    """The sizes and placement the kernels get on one backend with one device count.

    platform: "cpu", "gpu" or "tpu" (JAX's platform name).
    n_devices: local devices one call's rays are split over.
    ray_lanes: lanes of the BVH traversal's refilled pool, per device (`raycast`).
    carve_chunk: rays stepped in lockstep per chunk when carving (`voxels.carve_jit`).
    score_chunk: the largest lockstep ray chunk for visibility prediction and view scoring;
        `score_chunk_for` gives the chunk for a number of rays per view.
    score_chunk_min: the smallest lockstep chunk `score_chunk_for` gives.
    deal_group: rays are dealt to the devices in turn in groups of this many consecutive
        rays (every device gets rays of every frame; neighbouring rays stay together).
    compile_on_one_core: compile loop kernels with the process on one CPU for the compile
        (XLA:CPU only; see the module docstring).
    geodesic: who computes the rover's geodesic fields and distance matrices on the host
        path (`geodesic.distance_field`, `geodesic.distance_matrix` with backend=...):
        "scipy" (Dijkstra, scipy.sparse.csgraph) on the CPU, where one field of the 200 x 250
        mission map takes ~5 ms against ~0.3 s for the JAX label-correcting kernel (it needs
        12-20 whole-map sweeps on a map full of rocks, docs/BENCHMARKS.md); "jax" on
        accelerators, where the kernel's whole-map array steps and a vmapped batch of sources
        are what the device is good at. ``SKYLIGHT_GEODESIC=jax|scipy`` overrides it.
    geodesic_batch: sources per vmapped call of the JAX distance matrix.
    host_threads: threads host-side ray casting (Embree, which releases the GIL) splits one
        call's rays over: the CPUs this process may use; ``SKYLIGHT_HOST_THREADS=k`` sets k
        (1: the calling thread only).
    host_thread_min_rays: the fewest rays a host thread is given (smaller calls use fewer
        threads; thread start-up is ~0.1 ms, Embree ~1 us a ray).
    view_chunk: views scored per `lax.map` step of view scoring (`scoring.score_views`):
        bounds the memory of one step.
    frames_per_call: sensor frames (LIDAR scans, views of the achievable bound) cast per
        call: bounds the memory of one call.
    query_chunk: point queries per `lax.map` step of the point-search kernels (nearest
        reference point, surface normals, distance to the true surface: `localization`).
    scan_chunk: scans per vmapped chunk of batched registration (`register_many`).

    None of these changes a result; they are the runtime's, not the experiment's, and a sweep
    does not compare on them when it resumes. Each size above can be overridden by an
    environment variable ``SKYLIGHT_<FIELD>`` (e.g. ``SKYLIGHT_VIEW_CHUNK=32``,
    ``SKYLIGHT_FRAMES_PER_CALL=8``), an integer >= 1 (`SIZE_OVERRIDES`).
    """

    platform: str
    n_devices: int
    ray_lanes: int
    carve_chunk: int
    score_chunk: int
    score_chunk_min: int
    deal_group: int
    compile_on_one_core: bool
    geodesic: str
    geodesic_batch: int
    host_threads: int
    host_thread_min_rays: int
    view_chunk: int
    frames_per_call: int
    query_chunk: int
    scan_chunk: int

    def score_chunk_for(self, rays_per_view: int) -> int:
        """The lockstep ray chunk for scoring views of `rays_per_view` rays each: the rays of
        one view, within [score_chunk_min, score_chunk]."""
        return int(min(self.score_chunk, max(self.score_chunk_min, int(rays_per_view))))


# Sizes per platform. CPU: a chunk's per-step state stays in cache (values chosen on the
# project's 2-core CPU, see docs/BENCHMARKS.md). Accelerators: enough rays in flight to fill
# the device and to amortise the kernel launches of each loop step; these are GPU defaults
# chosen for a GPU, not measured on one (docs/BENCHMARKS.md says so).
_CPU_SIZES = dict(ray_lanes=4096, carve_chunk=4096, score_chunk=4096, score_chunk_min=1024,
                  deal_group=8, geodesic="scipy", geodesic_batch=16, host_thread_min_rays=16384,
                  view_chunk=128, frames_per_call=32, query_chunk=2048, scan_chunk=8)
_ACCELERATOR_SIZES = dict(ray_lanes=1 << 18, carve_chunk=1 << 17, score_chunk=1 << 17,
                          score_chunk_min=1 << 17, deal_group=8, geodesic="jax",
                          geodesic_batch=128, host_thread_min_rays=16384, view_chunk=128,
                          frames_per_call=32, query_chunk=1 << 16, scan_chunk=64)
_ENV_GEODESIC = "SKYLIGHT_GEODESIC"
_ENV_HOST_THREADS = "SKYLIGHT_HOST_THREADS"
GEODESIC_BACKENDS = ("jax", "scipy")
# The integer sizes an environment variable SKYLIGHT_<NAME upper-cased> may override.
SIZE_OVERRIDES = ("ray_lanes", "carve_chunk", "score_chunk", "score_chunk_min", "deal_group",
                  "geodesic_batch", "host_thread_min_rays", "view_chunk", "frames_per_call",
                  "query_chunk", "scan_chunk")
_PLATFORMS = ("cpu", "gpu", "tpu")


def _one_core_setting() -> str:
    """``SKYLIGHT_ONE_CORE_COMPILE``: "1" (the default, also when unset or empty) or "0"."""
    value = os.environ.get(_ENV_ONE_CORE, "").strip() or "1"
    if value not in ("0", "1"):
        raise ConfigError(f"{_ENV_ONE_CORE} must be 0 (off) or 1 (on, the default) or unset, "
                          f"got {os.environ[_ENV_ONE_CORE]!r}")
    return value


def _one_core_wanted(platform: str, setting: str) -> bool:
    if platform != "cpu" or setting == "0":
        return False
    if not (hasattr(os, "sched_getaffinity") and hasattr(os, "sched_setaffinity")):
        return False
    return len(os.sched_getaffinity(0)) > 1


def _local_device_count(platform: str) -> int:
    try:
        return len(jax.local_devices(backend=platform))
    except RuntimeError:  # that backend is not present on this machine
        return 1


def default_platform() -> str:
    """JAX's default backend (starting JAX's backends if they are not yet running); a
    ConfigError naming ``JAX_PLATFORMS`` when none of the platforms it lists can start here
    (JAX raises a RuntimeError, or, for ``cuda`` on a machine without an NVIDIA GPU, a bare
    AssertionError)."""
    try:
        return jax.default_backend()
    except (RuntimeError, AssertionError) as e:
        asked = os.environ.get("JAX_PLATFORMS", "")
        why = one_line(e) or "no platform it names is present on this machine"
        raise ConfigError(f"JAX_PLATFORMS={asked!r}: JAX cannot start a backend ({why}); set "
                          "JAX_PLATFORMS to a platform this machine has (cpu always is), or "
                          "leave it unset") from None


def policy(platform: str | None = None, n_devices: int | None = None) -> Policy:
    """The execution policy for `platform` (default: JAX's default backend) and `n_devices`
    (default: that backend's local device count; 1 when the backend is not present).

    Cached per (platform, device count, SKYLIGHT_ONE_CORE_COMPILE, SKYLIGHT_GEODESIC,
    SKYLIGHT_HOST_THREADS, the size overrides). Raises ConfigError for an unknown platform, a
    device count < 1, a SKYLIGHT_ONE_CORE_COMPILE other than 0 or 1, an unknown
    SKYLIGHT_GEODESIC, a SKYLIGHT_HOST_THREADS or size override that is not an integer >= 1,
    or a JAX_PLATFORMS that cannot start (`default_platform`).
    """
    one_core = _one_core_setting()
    platform = default_platform() if platform is None else str(platform).lower()
    if platform == "cuda" or platform == "rocm":
        platform = "gpu"
    if platform not in _PLATFORMS:
        raise ConfigError(f"platform must be one of {_PLATFORMS}, got {platform!r}")
    if n_devices is None:
        n_devices = _local_device_count(platform)
    if not (isinstance(n_devices, int | np.integer) and n_devices >= 1):
        raise ConfigError(f"n_devices must be an integer >= 1, got {n_devices!r}")
    geo = os.environ.get(_ENV_GEODESIC, "").strip().lower()
    if geo and geo not in GEODESIC_BACKENDS:
        raise ConfigError(f"{_ENV_GEODESIC} must be one of {GEODESIC_BACKENDS} or unset, "
                          f"got {geo!r}")
    threads = _env_int(_ENV_HOST_THREADS)
    sizes = tuple((name, v) for name in SIZE_OVERRIDES
                  if (v := _env_int(f"SKYLIGHT_{name.upper()}")) is not None)
    return _policy(platform, int(n_devices), one_core, geo,
                   threads if threads is not None else _host_cpus(), sizes)


def _env_int(name: str) -> int | None:
    """The integer >= 1 in environment variable `name`, or None when it is unset or empty."""
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    if not (text.isdigit() and int(text) >= 1):
        raise ConfigError(f"{name} must be an integer >= 1 or unset, got {text!r}")
    return int(text)


def _host_cpus() -> int:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


@functools.cache
def _policy(platform: str, n_devices: int, one_core: str, geodesic: str,
            host_threads: int, overrides: tuple[tuple[str, int], ...]) -> Policy:
    sizes = dict(_CPU_SIZES if platform == "cpu" else _ACCELERATOR_SIZES)
    sizes.update(overrides)
    if geodesic:
        sizes["geodesic"] = geodesic
    return Policy(platform=platform, n_devices=n_devices,
                  compile_on_one_core=_one_core_wanted(platform, one_core),
                  host_threads=host_threads,
                  **sizes)


def host_only(name: str, kernel: str, *xs, why: str = "") -> None:
    """Raises TypeError when the host wrapper `name` gets traced arguments (inside jit or
    vmap), naming the jittable `kernel` to call there; host wrappers never change behaviour
    under jit."""
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs)):
        raise TypeError(f"{name} is a host function{why}; inside jit or vmap call {kernel}")


def mesh(devices=None, axis: str = RAYS) -> Mesh | None:
    """The 1-D mesh one call's rays are split over, or None for one device.

    devices: None (every local device of JAX's default backend), an int k (the first k of
    them) or a sequence of devices.
    """
    if devices is None or isinstance(devices, int | np.integer):
        local = jax.local_devices()
        if devices is not None:
            if not 1 <= int(devices) <= len(local):
                raise ConfigError(f"devices must be in [1, {len(local)}] (the local devices), "
                                 f"got {devices!r}")
            local = local[: int(devices)]
        devices = local
    devices = list(devices)
    if not devices:
        raise ConfigError("devices must name at least one device, got none")
    return None if len(devices) == 1 else Mesh(np.asarray(devices), (axis,))


# --------------------------------------------------------------------------------------------
# Ahead-of-time compilation, cached per argument signature
# --------------------------------------------------------------------------------------------


def _thread_ids() -> set[int]:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:  # no /proc: no threads to look after
        return set()


@contextlib.contextmanager
def _process_on_one_cpu():
    """Restricts every thread of this process to one CPU for the body, then gives each thread
    its own CPU set back exactly (threads started meanwhile get the calling thread's set)."""
    original = os.sched_getaffinity(0)  # pid 0: the calling thread
    one = {min(original)}
    saved = {}
    for tid in _thread_ids():
        with contextlib.suppress(OSError):  # the thread ended meanwhile
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, one)
    try:
        yield
    finally:
        for tid in _thread_ids():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, saved.get(tid, original))


# Static parameters of the functions made by `jit`, which JAX does not expose publicly.
_STATIC: dict = {}


def jit(fun=None, *, static_argnums=(), static_argnames=(), **jit_kwargs):
    """`jax.jit` that records its static parameters, so that `compiled` can key its cache.

    Use as ``jit(f, static_argnames=...)`` or ``functools.partial(jit, ...)`` as a decorator;
    the result is the `jax.jit` function itself.
    """
    if fun is None:
        return functools.partial(jit, static_argnums=static_argnums,
                                 static_argnames=static_argnames, **jit_kwargs)
    nums = (static_argnums,) if isinstance(static_argnums, int) else tuple(static_argnums)
    names = (static_argnames,) if isinstance(static_argnames, str) else tuple(static_argnames)
    jitted = jax.jit(fun, static_argnums=nums or None, static_argnames=names or None,
                     **jit_kwargs)
    # As jax.jit does when given one of the two: the other from the signature.
    params = [p for p in inspect.signature(fun).parameters.values()
              if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if names and not nums:
        nums = tuple(i for i, p in enumerate(params) if p.name in names)
    elif nums and not names:
        names = tuple(params[i].name for i in nums if i < len(params))
    _STATIC[jitted] = (frozenset(nums), frozenset(names))
    return jitted


def _static_params(fn) -> tuple[frozenset, frozenset]:
    """(static positional indices, static keyword names) of a function made by `jit`."""
    try:
        return _STATIC[fn]
    except (KeyError, TypeError):
        raise TypeError(f"execution.compiled needs a function made by execution.jit (a jax.jit "
                        f"that records its static parameters), got {fn!r}") from None


def _leaf_key(x):
    """One argument's part of the signature: what the compiled executable depends on."""
    if isinstance(x, jax.core.Tracer):
        raise TypeError("execution.compiled takes concrete arguments; inside jit call the "
                        "jitted function itself")
    if isinstance(x, jax.Array):
        sharding = x.sharding
        if isinstance(sharding, SingleDeviceSharding) and \
                sharding.device_set == {_default_device()}:
            sharding = None  # where a numpy argument goes too: one executable for both
        return ("array", x.shape, x.dtype, x.weak_type, sharding)
    if isinstance(x, np.ndarray | np.generic):
        return ("array", x.shape, jax.dtypes.canonicalize_dtype(x.dtype), False, None)
    # A Python scalar passed as a dynamic argument: a weakly typed 0-d array of its kind.
    return ("scalar", type(x))


def _default_device():
    return jax.config.jax_default_device or jax.local_devices()[0]


class Executable:
    """A compiled function for one argument signature. Call it with the same arguments as
    the jitted function (static ones included; they are part of the signature and ignored
    here)."""

    def __init__(self, fn, compiled, static_nums: frozenset, static_names: frozenset):
        self.fn = fn
        self.compiled = compiled
        self._static_nums = static_nums
        self._static_names = static_names

    def __call__(self, *args, **kwargs):
        dyn_args = tuple(a for i, a in enumerate(args) if i not in self._static_nums)
        dyn_kwargs = {k: v for k, v in kwargs.items() if k not in self._static_names}
        return self.compiled(*dyn_args, **dyn_kwargs)


_CACHE: collections.OrderedDict = collections.OrderedDict()
_CACHE_SIZE = 256
_LOCK = threading.Lock()
_COMPILES = collections.Counter()


def _signature(fn, args, kwargs, static_nums, static_names) -> tuple:
    static = tuple((i, a) for i, a in enumerate(args) if i in static_nums) + tuple(
        sorted((k, v) for k, v in kwargs.items() if k in static_names))
    dyn = (tuple(a for i, a in enumerate(args) if i not in static_nums),
           {k: v for k, v in kwargs.items() if k not in static_names})
    leaves, treedef = jax.tree_util.tree_flatten(dyn)
    return (fn, static, treedef, tuple(_leaf_key(x) for x in leaves))


def compiled(fn, *args, **kwargs) -> Executable:
    """The executable of the jitted `fn` for these arguments, compiled once per signature.

    The signature is the function, the static arguments (by value), the pytree structure and,
    per array, its shape, dtype, weak type and placement (numpy arrays and jax arrays on the
    default device share one; Python scalars: their type). The
    first call for a signature compiles ahead of time (`fn.lower(...).compile()`), under the
    CPU compile trick when the policy of JAX's default backend uses it; later calls return
    the cached executable. Compile errors propagate. Call the result with the same
    arguments: ``compiled(fn, *args, **kw)(*args, **kw)``.
    """
    static_nums, static_names = _static_params(fn)
    key = _signature(fn, args, kwargs, static_nums, static_names)
    try:
        hash(key)
    except TypeError:  # an unhashable static argument: JAX's own call reports it
        fn.lower(*args, **kwargs)
        raise
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
        lowered = fn.lower(*args, **kwargs)
        if policy().compile_on_one_core:
            with _process_on_one_cpu():
                exe = lowered.compile()
        else:
            exe = lowered.compile()
        out = Executable(fn, exe, static_nums, static_names)
        _CACHE[key] = out
        _COMPILES[fn] += 1
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return out


def compile_count(fn=None) -> int:
    """How many times `compiled` compiled `fn` (all functions when None) in this process."""
    return sum(_COMPILES.values()) if fn is None else _COMPILES[fn]


def clear_cache() -> None:
    """Drops every cached executable (the compile counts are kept)."""
    with _LOCK:
        _CACHE.clear()
