"""Scale-out of vmapped batches: a 1-D device mesh, local sharding, and jax.distributed.

A batch function ``f(params) -> outputs`` (already vmapped over a leading axis) is jitted with
its inputs and outputs sharded along that axis over every device of the mesh: all local
devices, and, when the process was started under `jax.distributed`, the devices of every host.
The batch is padded to a multiple of the device count by repeating its last member; the pad is
dropped from the outputs, so sharded and unsharded results are equal.

CPU cores: one XLA:CPU device runs a loop (a carving walk, a traversal) on one core. With
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX starts, the CPU shows N
devices and everything sharded here, and `voxels.carve`, uses N cores. `use_host_cores` sets it
(the CLI calls it; ``SKYLIGHT_HOST_DEVICES=1`` opts out). Chunk sizes, the mesh of one call's
rays and the CPU compile trick belong to `execution`.

Multi-host launch: set ``SKYLIGHT_COORDINATOR=host:port``, ``SKYLIGHT_NUM_PROCESSES=N`` and
``SKYLIGHT_PROCESS_ID=i`` (or pass them to `init_distributed`) in each process, then run the
same command everywhere. Every process computes its slice; all of them get the whole result.

Outer loops (a sweep's points, the trade study's designs) split over the processes instead:
`process_share` gives each process its points (point i on process i % n), every process
writes its points into one directory on a shared filesystem, and after `barrier` process 0
(`is_first_process`) writes the aggregate.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from skylight_jax.core.errors import ConfigError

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


def gather_to_first(mesh: Mesh, tree):
    """Copies every (sharded) array of `tree` onto the mesh's first device, as one array."""
    first = mesh.devices.flat[0]
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, first), tree)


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
    out = _jitted(batch_fn)(args, *static)
    if n_proc > 1:
        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda y: np.asarray(y)[:b], out)


_JIT_CACHE: dict = {}


def _jitted(fn):
    # one jit wrapper per batch function, so repeated sweeps reuse the compiled executable
    key = fn
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = jax.jit(fn)
    return _JIT_CACHE[key]
