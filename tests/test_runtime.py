"""The runtime: the execution policy's sizes per backend (no CPU clamp on accelerators), the
device mesh and the shard helpers, `compiled` and `call` (one AOT compile per signature, the
cached executable is what runs, the CPU compile trick only around the compile with every
thread's CPU set restored), chunk-size invariance of the kernels, and host wrappers that never
change behaviour under jit."""

import contextlib
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.planning.scoring import score_views, score_views_loop
from skylight_jax.sensing import sensors
from skylight_jax.voxels import traversal as V
from skylight_jax.voxels.grid import VoxelGrid

GRID = VoxelGrid((-1.0, -2.0, 0.5), 0.5, (6, 7, 5))
_AFFINITY = hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2


# --------------------------------------------------------------------------------------------
# policy and mesh


def test_cpu_and_gpu_policies_differ_and_gpu_is_not_clamped():
    cpu, gpu, tpu = (runtime.policy(p, 1) for p in ("cpu", "gpu", "tpu"))
    assert cpu.platform == "cpu" and gpu.platform == "gpu"
    for size in ("ray_lanes", "carve_chunk", "score_chunk"):
        assert getattr(cpu, size) <= 4096
        assert getattr(gpu, size) >= 1 << 16 and getattr(tpu, size) >= 1 << 16
    # Scoring: the rays of one view on a CPU, within [1024, 4096] ...
    assert [cpu.score_chunk_for(r) for r in (16**2, 32**2, 64**2, 128**2)] == [1024, 1024,
                                                                               4096, 4096]
    # ... and a large batch on a GPU whatever the view size (no CPU clamp).
    assert min(gpu.score_chunk_for(r) for r in (16**2, 32**2, 128**2)) >= 1 << 16
    assert not gpu.compile_on_one_core and not tpu.compile_on_one_core
    assert runtime.policy("cuda", 1) == gpu
    assert runtime.policy("cpu", 3).n_devices == 3


def test_policy_defaults_and_errors(monkeypatch):
    here = runtime.policy()
    assert here.platform == jax.default_backend()
    assert here.n_devices == len(jax.local_devices())
    assert runtime.policy() is here  # cached
    assert runtime.policy("gpu").n_devices == 1  # no GPU here: one assumed
    with pytest.raises(ConfigError, match="platform must be one of"):
        runtime.policy("quantum")
    with pytest.raises(ConfigError, match="n_devices"):
        runtime.policy("cpu", 0)
    monkeypatch.setenv("SKYLIGHT_ONE_CORE_COMPILE", "0")
    assert not runtime.policy("cpu", 2).compile_on_one_core


def test_mesh():
    assert len(jax.local_devices()) == 2  # conftest
    assert runtime.mesh(1) is None
    m = runtime.mesh()
    assert m.devices.size == 2 and m.axis_names == (runtime.RAYS,)
    assert runtime.mesh(jax.local_devices()[:1]) is None
    with pytest.raises(ConfigError, match=r"devices must be in \[1, 2\]"):
        runtime.mesh(3)
    with pytest.raises(ConfigError, match="at least one"):
        runtime.mesh([])


def test_shard_helpers_place_split_and_merge():
    """replicate puts every array whole on each device, deal splits rows in device order,
    split_map runs a function per device on its rows (replicated arguments whole), and
    shards_to_first / gather_to_first bring the pieces back onto the first device."""
    m = runtime.mesh()
    x = np.arange(12, dtype=np.float32).reshape(6, 2)
    w = np.float32(10.0)
    rep = runtime.replicate({"x": x, "none": None, "k": 3}, m)
    assert rep["none"] is None and rep["k"] == 3
    assert rep["x"].sharding.is_fully_replicated
    assert all(np.array_equal(sh.data, x) for sh in rep["x"].addressable_shards)
    rows = runtime.deal(x, m)
    assert [np.asarray(sh.data).tolist() for sh in
            sorted(rows.addressable_shards, key=lambda sh: sh.index[0].start or 0)] == \
        [x[:3].tolist(), x[3:].tolist()]

    def per_device(a, b):  # this device's rows, b whole: one row of partial sums each
        return (a.sum(axis=0, keepdims=True) + b)

    out = runtime.split_map(per_device, m, (True, False))(rows, runtime.replicate(w, m))
    pieces = runtime.shards_to_first(m, out)
    first = m.devices.flat[0]
    assert [p.devices() for p in pieces] == [{first}, {first}]
    assert np.allclose(np.concatenate([np.asarray(p) for p in pieces]),
                       np.stack([x[:3].sum(0), x[3:].sum(0)]) + w)
    whole = runtime.gather_to_first(m, out)
    assert whole.devices() == {first} and whole.shape == (2, 2)


def test_call_is_compiled_and_equals_the_jitted_function():
    f = runtime.jit(lambda a, n: jnp.cumsum(a) * n, static_argnames="n")
    a = np.arange(5, dtype=np.float32)
    before = runtime.compile_count(f)
    assert np.array_equal(runtime.call(f, a, n=2), f(a, n=2))
    assert np.array_equal(runtime.call(f, a + 1, n=2), f(a + 1, n=2))  # same signature
    assert runtime.compile_count(f) == before + 1
    runtime.call(f, a, n=3)  # a static value is part of the signature
    assert runtime.compile_count(f) == before + 2
    with pytest.raises(TypeError, match="made by runtime.jit"):
        runtime.call(jax.jit(lambda a: a), a)
    # typed PRNG key arrays (no weak_type) are arguments like any other
    g = runtime.jit(lambda k: jax.random.normal(k, (3,)))
    key = jax.random.key(0)
    assert np.array_equal(runtime.call(g, key), g(key))


def test_run_batch_keeps_one_jit_per_batch_function():
    def batch(p, scale):
        return p["a"] * scale

    params = {"a": np.ones(3, np.float32)}
    out = runtime.run_batch(batch, params, np.float32(2.0))
    assert np.array_equal(out, np.full(3, 2.0, np.float32))
    assert runtime.jit_batch(batch) is runtime.jit_batch(batch)


# --------------------------------------------------------------------------------------------
# compiled


def _loop_fn():
    traces = []

    def body(x, k):
        traces.append(1)
        return jax.lax.fori_loop(0, k, lambda i, y: y * 1.5 + 1.0, x)

    return runtime.jit(body, static_argnames="k"), traces


def test_compiled_compiles_once_per_signature_and_runs_the_cached_executable():
    f, traces = _loop_fn()
    x = np.ones(5, np.float32)
    exe = runtime.compiled(f, x, k=3)
    assert runtime.compile_count(f) == 1 and len(traces) == 1
    assert runtime.compiled(f, x + 1, k=3) is exe  # same signature: the same executable
    assert runtime.compiled(f, jnp.asarray(x), k=3) is exe  # numpy or jax array alike
    assert runtime.compile_count(f) == 1
    on_second = jax.device_put(x, jax.local_devices()[1])  # another placement: its own
    np.testing.assert_array_equal(runtime.compiled(f, on_second, k=3)(on_second, k=3),
                                  f(x, k=3))
    assert runtime.compile_count(f) == 2
    for _ in range(3):
        got = exe(x + 1, k=3)
    np.testing.assert_array_equal(got, f(x + 1, k=3))  # equals the plain jit
    np.testing.assert_allclose(got, ((2 * 1.5 + 1) * 1.5 + 1) * 1.5 + 1)
    assert f._cache_size() == 1  # only the plain call above went through the jit's dispatch
    n_traces = len(traces)
    runtime.compiled(f, np.ones(6, np.float32), k=3)  # a new shape
    runtime.compiled(f, x, k=4)  # a new static value
    assert runtime.compile_count(f) == 4 and len(traces) == n_traces + 2


def test_compiled_static_positional_arguments_and_scalars():
    f = runtime.jit(lambda grid, x, s: x * grid.voxel_size + s, static_argnums=0)
    exe = runtime.compiled(f, GRID, np.ones(3, np.float32), 2.0)
    assert runtime.compiled(f, GRID, np.zeros(3, np.float32), 7.5) is exe  # scalar: by type
    np.testing.assert_allclose(exe(GRID, np.zeros(3, np.float32), 7.5), [7.5] * 3)


def test_compiled_errors_propagate():
    f = runtime.jit(lambda x, y: x + y)
    with pytest.raises(TypeError):
        runtime.compiled(f, np.ones(3, np.float32), np.ones(4, np.float32))
    g = runtime.jit(lambda x, table: x + len(table), static_argnames="table")
    with pytest.raises(ValueError, match="hashable"):  # JAX's own message
        runtime.compiled(g, np.ones(3, np.float32), table=np.zeros(2))
    with pytest.raises(TypeError, match="runtime.jit"):
        runtime.compiled(lambda x: x, np.ones(3))
    with pytest.raises(TypeError, match="runtime.jit"):
        runtime.compiled(jax.jit(lambda x: x), np.ones(3))
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda x: runtime.compiled(f, x, x))(np.ones(3, np.float32))


def test_compile_trick_wraps_only_the_compile(monkeypatch):
    entered = []

    @contextlib.contextmanager
    def recorder():
        entered.append(1)
        yield

    monkeypatch.setattr(runtime, "_process_on_one_cpu", recorder)
    f, _ = _loop_fn()
    x = np.ones(4, np.float32)
    runtime.compiled(f, x, k=2)(x, k=2)
    runtime.compiled(f, x, k=2)(x, k=2)
    assert len(entered) == int(runtime.policy().compile_on_one_core)
    n = len(entered)
    monkeypatch.setenv("SKYLIGHT_ONE_CORE_COMPILE", "0")  # the opt-out
    runtime.compiled(f, x, k=5)
    assert len(entered) == n


@pytest.mark.skipif(not _AFFINITY, reason="needs per-thread CPU affinity and two CPUs")
def test_one_cpu_compile_restores_every_thread_exactly():
    cpus = os.sched_getaffinity(0)
    own = {max(cpus)}  # a user thread with its own CPU set
    ready, done = threading.Event(), threading.Event()
    seen = {}

    def worker():
        seen["tid"] = threading.get_native_id()
        os.sched_setaffinity(0, own)
        ready.set()
        done.wait(10)

    t = threading.Thread(target=worker)
    t.start()
    ready.wait(10)
    started = {}

    def child():
        started["cpus"] = os.sched_getaffinity(0)
        started["tid"] = threading.get_native_id()
        done.wait(10)

    c = threading.Thread(target=child)
    with runtime._process_on_one_cpu():
        assert os.sched_getaffinity(0) == {min(cpus)}
        assert os.sched_getaffinity(seen["tid"]) == {min(cpus)}
        c.start()  # a thread started during the compile inherits the one-CPU set ...
        while "tid" not in started:
            pass
    assert os.sched_getaffinity(0) == cpus
    assert os.sched_getaffinity(seen["tid"]) == own  # exactly its own set back
    assert started["cpus"] == {min(cpus)}
    assert os.sched_getaffinity(started["tid"]) == cpus  # ... and the caller's set after
    done.set()
    t.join()
    c.join()
    with pytest.raises(RuntimeError, match="inside"), runtime._process_on_one_cpu():
        raise RuntimeError("inside")  # restored on errors too
    assert os.sched_getaffinity(0) == cpus


# --------------------------------------------------------------------------------------------
# kernels: identical results whatever the chunk size


@pytest.fixture(scope="module")
def rays():
    rng = np.random.default_rng(11)
    n = 97
    origins = rng.uniform(GRID.lower - 1, GRID.upper + 1, (n, 3)).astype(np.float32)
    points = rng.uniform(GRID.lower, GRID.upper, (n, 3)).astype(np.float32)
    valid = rng.random(n) > 0.2
    return origins, points, valid


@pytest.mark.parametrize("chunk", [1, 7, 64, 4096, 1 << 17])
def test_carve_kernel_chunk_invariant(rays, chunk):
    o, p, v = rays
    want, ov = V.carve_jit(GRID, o, p, None, v, chunk_size=8)
    got, ov2 = V.carve_jit(GRID, o, p, None, v, chunk_size=chunk)
    np.testing.assert_array_equal(got, want)
    assert not bool(ov) and not bool(ov2)
    np.testing.assert_array_equal(V.carve(GRID, o, p, valid=v, chunk_size=chunk, devices=2),
                                  want)


@pytest.mark.parametrize("chunk", [3, 50, 1 << 17])
def test_visibility_kernel_chunk_invariant(rays, chunk):
    o, p, _ = rays
    model = np.random.default_rng(2).choice([V.UNSEEN, V.EMPTY, V.EMPTY, V.OCCUPIED],
                                            GRID.shape).astype(np.uint8)
    for gain, depth in (("first", 1), ("depth", 3)):
        want, _ = V.visible_unseen_jit(model, GRID, o, p - o, 4.0, gain=gain, depth=depth,
                                       chunk_size=16)
        got, _ = V.visible_unseen_jit(model, GRID, o, p - o, 4.0, gain=gain, depth=depth,
                                      chunk_size=chunk)
        np.testing.assert_array_equal(got, want)


def test_score_views_ray_chunk_invariant():
    model = np.random.default_rng(3).choice([V.UNSEEN, V.EMPTY, V.OCCUPIED],
                                            GRID.shape).astype(np.uint8)
    spec = sensors.LidarSpec(fov_deg=45.0, resolution=4, max_range=5.0)
    pos = np.array([[0.0, -0.5, 1.5], [0.2, 0.1, 1.2], [0.4, -1.0, 2.0]], np.float32)
    poses = sensors.make_pose(pos, np.array([0.0, 90.0, 200.0], np.float32),
                              np.array([-10.0, -30.0, -10.0], np.float32))
    kw = dict(grid=GRID, spec=spec)
    want = np.asarray(score_views(model, poses, ray_chunk=16, chunk_size=2, **kw))
    for ray_chunk, views in ((1, 1), (5, 3), (1 << 17, 64), (None, 64)):
        got = score_views(model, poses, ray_chunk=ray_chunk, chunk_size=views, **kw)
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(score_views_loop(model, poses, **kw), want)


# --------------------------------------------------------------------------------------------
# no function changes behaviour or return type under jit


def test_kernels_return_the_same_types_inside_and_outside_jit(rays):
    o, p, v = rays
    truth = np.zeros(GRID.shape, bool)
    truth[:, :, 1] = True
    out = V.carve_jit(GRID, o, p, None, v, chunk_size=32)
    inside = jax.jit(lambda o, p, v: V.carve_jit(GRID, o, p, None, v, chunk_size=32))(o, p, v)
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(inside)
    assert [x.dtype for x in out] == [x.dtype for x in inside] == [jnp.uint8, jnp.bool_]
    model = out[0]
    c_out = V.coverage_jit(model, truth)
    c_in = jax.jit(V.coverage_jit)(model, truth)
    assert isinstance(c_out, jax.Array) and c_out.shape == c_in.shape == ()
    assert isinstance(V.coverage(model, truth), float)
    assert float(c_out) == V.coverage(model, truth)
    occ = V.occupancy_jit(GRID, p, v)
    np.testing.assert_array_equal(jax.jit(V.occupancy_jit, static_argnums=0)(GRID, p, v), occ)
    np.testing.assert_array_equal(V.occupancy(GRID, p, v), occ)


@pytest.mark.parametrize("name, call", [
    ("carve", lambda o, p, m, t: V.carve(GRID, o, p)),
    ("occupancy", lambda o, p, m, t: V.occupancy(GRID, p)),
    ("visible_unseen", lambda o, p, m, t: V.visible_unseen(m, GRID, o, p - o, 2.0)),
    ("coverage", lambda o, p, m, t: V.coverage(m, t)),
    ("precision", lambda o, p, m, t: V.precision(m, t)),
    ("false_occupied_rate", lambda o, p, m, t: V.false_occupied_rate(m, t)),
])
def test_host_wrappers_refuse_traced_arguments(rays, name, call):
    o, p, _ = rays
    model = np.zeros(GRID.shape, np.uint8)
    truth = np.ones(GRID.shape, bool)
    with pytest.raises(TypeError, match=f"voxels.traversal.{name} is a host function"):
        jax.jit(call)(o, p, model, truth)


def test_score_views_refuses_traced_arguments():
    spec = sensors.LidarSpec(fov_deg=45.0, resolution=4, max_range=5.0)
    poses = sensors.make_pose(np.zeros((1, 3), np.float32), np.zeros(1, np.float32),
                              np.zeros(1, np.float32))
    with pytest.raises(TypeError, match="score_views_jit"):
        jax.jit(lambda m: score_views(m, poses, grid=GRID, spec=spec))(
            np.zeros(GRID.shape, np.uint8))
