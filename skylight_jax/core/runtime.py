"""The runtime: the one module that knows the machine (execution policy, compilation, devices,
sharding and scale-out).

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

Sharding. Two 1-D meshes: `mesh` splits one call's rays (axis ``rays``), `batch_mesh` splits
a batch of experiment members (axis ``batch``). The shard helpers `replicate`, `deal`,
`split_map` and `gather_to_first` are what carving, casting and the sensitivity batches call,
so none of them builds shardings of its own.

Scale-out of vmapped batches (`sharded_map`). A batch function ``f(params) -> outputs``
(already vmapped over a leading axis) is compiled with its inputs and outputs sharded along
that axis over every device of the mesh: all local devices, and, when the process was started
under `jax.distributed`, the devices of every host.
The batch is padded to a multiple of the device count by repeating its last member; the pad is
dropped from the outputs, so sharded and unsharded results are equal.

CPU cores: one XLA:CPU device runs a loop (a carving walk, a traversal) on one core. With
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX starts, the CPU shows N
devices and everything sharded here, and `voxels.carve`, uses N cores. `use_host_cores` sets it
(the CLI calls it; ``SKYLIGHT_HOST_DEVICES=1`` opts out).

Multi-host launch: set ``SKYLIGHT_COORDINATOR=host:port``, ``SKYLIGHT_NUM_PROCESSES=N`` and
``SKYLIGHT_PROCESS_ID=i`` (or pass them to `init_distributed`) in each process, then run the
same command everywhere. Every process computes its slice; all of them get the whole result.

Outer loops (a sweep's points, the trade study's designs) split over the processes instead:
`process_share` gives each process its points (point i on process i % n), every process
writes its points into one directory on a shared filesystem, and after `barrier` process 0
(`is_first_process`) writes the aggregate.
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
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

from skylight_jax.core.errors import ConfigError, one_line

__all__ = [
    "Policy",
    "default_platform",
    "policy",
    "mesh",
    "compiled",
    "call",
    "host_only",
    "Executable",
    "compile_count",
    "clear_cache",
    "RAYS",
    "GEODESIC_BACKENDS",
    "BATCH_AXIS",
    "init_distributed",
    "use_host_cores",
    "process_share",
    "is_first_process",
    "barrier",
    "local_mesh",
    "batch_mesh",
    "replicate",
    "deal",
    "split_map",
    "gather_to_first",
    "sharded_map",
    "jit_batch",
    "run_batch",
    "shards_to_first",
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
        raise TypeError(f"runtime.compiled needs a function made by runtime.jit (a jax.jit "
                        f"that records its static parameters), got {fn!r}") from None


def _leaf_key(x):
    """One argument's part of the signature: what the compiled executable depends on."""
    if isinstance(x, jax.core.Tracer):
        raise TypeError("runtime.compiled takes concrete arguments; inside jit call the "
                        "jitted function itself")
    if isinstance(x, jax.Array):
        sharding = x.sharding
        if isinstance(sharding, SingleDeviceSharding) and \
                sharding.device_set == {_default_device()}:
            sharding = None  # where a numpy argument goes too: one executable for both
        # (typed PRNG key arrays have no weak_type)
        return ("array", x.shape, x.dtype, getattr(x, "weak_type", False), sharding)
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
_CACHE_SIZE = 1024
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


def call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` through `compiled`: the one compile path of every host
    wrapper (`fn` made by `jit`; concrete arguments only)."""
    return compiled(fn, *args, **kwargs)(*args, **kwargs)


def compile_count(fn=None) -> int:
    """How many times `compiled` compiled `fn` (all functions when None) in this process."""
    return sum(_COMPILES.values()) if fn is None else _COMPILES[fn]


def clear_cache() -> None:
    """Drops every cached executable (the compile counts are kept)."""
    with _LOCK:
        _CACHE.clear()


# --------------------------------------------------------------------------------------------
# Scale-out: host cores as devices, jax.distributed, sharded batch maps
# --------------------------------------------------------------------------------------------

BATCH_AXIS = "batch"
_initialized = False


def _int_setting(name: str, value) -> int:
    """`value`, or the environment variable `name`, as an int; ConfigError when missing/bad."""
    if value is None:
        value = os.environ.get(name)
        if value is None:
            raise ConfigError(f"{name} must be set (an integer) when SKYLIGHT_COORDINATOR is")
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an integer, got {value!r}") from None


def _coordinator_address(value: str, name: str) -> str:
    """`value` if it is ``host:port`` with a port in [1, 65535] (``[::1]:port`` for IPv6),
    else ConfigError naming the setting `name` (jax.distributed would fail with an
    IndexError or only at the connection)."""
    host, sep, port = value.strip().rpartition(":")
    if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
        raise ConfigError(f"{name} must be host:port with a port in [1, 65535], got {value!r}")
    return value.strip()


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:
    """Joins a multi-process JAX job when asked to (arguments or SKYLIGHT_* variables).

    Returns True when running multi-process. Safe to call more than once. Raises ConfigError
    (naming the variable) for a coordinator that is not ``host:port``, a process count < 1
    or a process id outside [0, count).
    """
    global _initialized
    name = "coordinator" if coordinator else "SKYLIGHT_COORDINATOR"
    coordinator = coordinator or os.environ.get("SKYLIGHT_COORDINATOR")
    if not coordinator:
        return jax.process_count() > 1
    if _initialized:
        return True
    coordinator = _coordinator_address(coordinator, name)
    num_processes = _int_setting("SKYLIGHT_NUM_PROCESSES", num_processes)
    process_id = _int_setting("SKYLIGHT_PROCESS_ID", process_id)
    if num_processes < 1:
        raise ConfigError(f"SKYLIGHT_NUM_PROCESSES must be an integer >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ConfigError(f"SKYLIGHT_PROCESS_ID must be in [0, {num_processes}) "
                          f"(SKYLIGHT_NUM_PROCESSES = {num_processes}), got {process_id}")
    # CPU cross-process collectives (the all-gather of results) go through gloo; the flag
    # only concerns CPU devices. Asking for the backend here would initialise it too early.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
    _initialized = True
    return True


_HOST_FLAG = "--xla_force_host_platform_device_count"



def use_host_cores(n: int | None = None) -> int | None:
    """Expose the CPU's cores as `n` JAX host devices, if JAX has not started its backends.

    n: devices to ask for (default: ``SKYLIGHT_HOST_DEVICES``, else the cores this process may
    run on). Does nothing when XLA_FLAGS already sets a host device count or when n is 1.
    Call it before JAX's first computation: XLA reads the flag once, when its backends start,
    so a later call changes the environment but not the device count.
    Returns the host device count that will be in effect, or None when left unchanged.
    GPU runs are unaffected: the default backend stays the GPU; only CPU devices multiply.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if _HOST_FLAG in flags:
        return None
    if n is None:
        env = os.environ.get("SKYLIGHT_HOST_DEVICES")
        if env and not env.strip().isdigit():
            raise ConfigError(f"SKYLIGHT_HOST_DEVICES must be an integer >= 1, got {env!r}")
        n = int(env) if env else len(os.sched_getaffinity(0))
    if n < 1:
        raise ConfigError(f"SKYLIGHT_HOST_DEVICES must be an integer >= 1, got {n!r}")
    if n == 1:
        return None
    os.environ["XLA_FLAGS"] = f"{flags} {_HOST_FLAG}={n}".strip()
    return n


def process_share(n_points: int) -> list[int]:
    """The indices of `n_points` outer-loop points this process runs: i with i % n == this
    process's index (all of them in a single-process program)."""
    n, pid = jax.process_count(), jax.process_index()
    return [i for i in range(int(n_points)) if i % n == pid]


def is_first_process() -> bool:
    """True on process 0 (the one that writes an outer loop's aggregate files)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process of a `jax.distributed` job reaches the barrier `name` (a
    no-op in a single-process program)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def local_mesh() -> Mesh:
    """A 1-D ``batch`` mesh over this process's own devices (an outer-loop point's batch)."""
    return batch_mesh(jax.local_devices())


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``batch`` over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def _pad(x: np.ndarray, total: int) -> np.ndarray:
    if x.shape[0] == total:
        return x
    reps = np.repeat(x[-1:], total - x.shape[0], axis=0)
    return np.concatenate([x, reps], axis=0)


def sharded_map(batch_fn, params, *, mesh: Mesh | None = None, static=()):
    """Runs ``batch_fn(params, *static)`` with `params` sharded along axis 0 over `mesh`.

    batch_fn: a function of a pytree of (b, ...) arrays returning a pytree of (b, ...) arrays
      (usually ``jax.vmap`` of a single-member function); `static` is passed through
      unchanged (e.g. a BVH or a model, replicated on every device).
    params: pytree of host arrays with a common leading batch size b.
    Returns a pytree of numpy arrays of leading size b, identical on every process.
    """
    mesh = batch_mesh() if mesh is None else mesh
    leaves, treedef = jax.tree_util.tree_flatten(params)
    if not leaves:
        raise ValueError("params must contain at least one array")
    b = int(np.shape(leaves[0])[0])
    if b == 0 or any(np.shape(x)[0] != b for x in leaves):
        raise ValueError("every parameter array needs the same leading batch size >= 1")
    n_dev = mesh.devices.size
    total = -(-b // n_dev) * n_dev
    sharding = NamedSharding(mesh, P(BATCH_AXIS))
    # The processes the mesh spans (one for a `local_mesh` inside a multi-process job).
    n_proc = len({d.process_index for d in mesh.devices.flat})
    placed = []
    for x in leaves:
        x = _pad(np.asarray(x), total)
        if n_proc == 1:
            placed.append(jax.device_put(x, sharding))
        else:
            # each process contributes the rows of its own devices
            per = total // n_proc
            pid = sorted({d.process_index for d in mesh.devices.flat}).index(
                jax.process_index())
            placed.append(jax.make_array_from_process_local_data(
                sharding, x[pid * per:(pid + 1) * per]))
    args = jax.tree_util.tree_unflatten(treedef, placed)
    out = run_batch(batch_fn, args, *static)
    if n_proc > 1:
        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda y: np.asarray(y)[:b], out)


_BATCH_JITS: dict = {}


def jit_batch(batch_fn):
    """`batch_fn` jitted once (by `jit`, so `compiled` can key it) and kept, so that repeated
    sweeps over the same batch function reuse its executables."""
    if batch_fn not in _BATCH_JITS:
        _BATCH_JITS[batch_fn] = jit(batch_fn)
    return _BATCH_JITS[batch_fn]


def run_batch(batch_fn, params, *static):
    """``batch_fn(params, *static)`` on the default device through the one compile path."""
    fn = jit_batch(batch_fn)
    return compiled(fn, params, *static)(params, *static)


# --------------------------------------------------------------------------------------------
# Shard helpers: what carving, casting and the batch maps call to place and merge arrays
# --------------------------------------------------------------------------------------------


def replicate(tree, mesh: Mesh):
    """Every array of `tree` placed whole on every device of `mesh` (None leaves stay None;
    Python scalars are left as they are)."""
    everywhere = NamedSharding(mesh, P())
    return jax.tree_util.tree_map(
        lambda x: x if isinstance(x, int | float) else jax.device_put(x, everywhere), tree)


def deal(tree, mesh: Mesh):
    """Every array of `tree` split along its leading axis over the devices of the 1-D `mesh`
    (the leading size must be a multiple of the device count)."""
    rows = NamedSharding(mesh, P(mesh.axis_names[0]))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, rows), tree)


def split_map(fn, mesh: Mesh, split: tuple[bool, ...], out_split=True):
    """`fn` run per device of the 1-D `mesh` (`jax.shard_map`): the positional arguments
    flagged True in `split` arrive as this device's rows of the leading axis, the others
    whole; outputs are stacked along the leading axis (`out_split` a pytree of bools, or one
    bool, for outputs returned whole). The per-device function sees no collectives, so host
    callbacks (Embree) run on every device at once."""
    axis = mesh.axis_names[0]
    in_specs = tuple(P(axis) if s else P() for s in split)
    out_specs = jax.tree_util.tree_map(lambda s: P(axis) if s else P(), out_split)
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                         check_vma=False)


def gather_to_first(mesh: Mesh, tree):
    """Copies every (sharded) array of `tree` onto the mesh's first device, as one array."""
    first = mesh.devices.flat[0]
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, first), tree)


def shards_to_first(mesh: Mesh, x) -> list:
    """The per-device shards of `x` (split along its leading axis), in device order, each
    copied whole onto the mesh's first device (a merge then runs there, with no per-shard
    indexing op on the other devices before the copy)."""
    first = mesh.devices.flat[0]
    shards = sorted(x.addressable_shards, key=lambda sh: sh.index[0].start or 0)
    return [jax.device_put(sh.data, first) for sh in shards]
