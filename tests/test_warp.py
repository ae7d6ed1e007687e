"""backend="warp" (NVIDIA Warp's mesh queries, the gpu extra) against Embree on the CPU, and the
backend choice and its one-line errors (these run without Warp)."""

import gc
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax import cli
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import LazyBvh, build_bvh
from skylight_jax.raycast.embree import embree_available
from skylight_jax.raycast.warp import warp_available

needs_warp = pytest.mark.skipif(
    not warp_available(), reason="warp-lang (the gpu extra) is not installed")
needs_both = pytest.mark.skipif(
    not (warp_available() and embree_available()),
    reason="the parity test needs warp-lang (the gpu extra) and embreex")


def _terrain(n=16, size=12.0, seed=0):
    """A rough heightfield with a box sitting on it (edges and an overhang-free wall)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), rng.normal(scale=0.3, size=X.size)], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    box = trimesh.creation.box(extents=(2.0, 3.0, 2.0))
    box.apply_translation((1.0, -1.0, 1.0))
    return trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False), box])


def _rays(n=4096, seed=1):
    """Rays from above at every angle (some grazing, some missing), and a few untraceable."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3)) * np.float32([4, 4, 1]) + np.float32([0, 0, 8])
    d = rng.normal(size=(n, 3)) * np.float32([6, 6, 3]) - (o - rng.normal(size=(n, 3)))
    o, d = o.astype(np.float32), d.astype(np.float32)
    d[:4] = [0, 0, 0], [np.nan, 0, -1], [0, 0, -1], [0, 0, -1]
    o[3] = [np.inf, 0, 5]
    return o, d


@pytest.fixture(scope="module")
def scene():
    mesh = _terrain()
    return mesh, build_bvh(mesh.vertices, mesh.faces)


@needs_both
@pytest.mark.parametrize("max_range", [np.inf, 9.0])
def test_warp_hits_equal_embree(scene, max_range):
    """The brief's target: the same triangle on 100 % of rays and t within 1e-5 relative,
    for the finished records and for the two libraries' own ray parameters."""
    from skylight_jax.raycast import embree, warp

    _, bvh = scene
    o, d = _rays()
    w = caster.cast_rays(bvh, o, d, max_range, backend="warp")
    e = caster.cast_rays(bvh, o, d, max_range, backend="embree")
    tri_w, tri_e = np.asarray(w.triangle), np.asarray(e.triangle)
    assert np.mean(tri_e >= 0) > 0.1 and np.any(tri_e < 0)  # hits and misses both tested
    np.testing.assert_array_equal(tri_w, tri_e)
    np.testing.assert_allclose(np.asarray(w.t), np.asarray(e.t), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(w.point), np.asarray(e.point), rtol=1e-5, atol=1e-5)

    # The raw queries, before the shared triangle test recomputes t.
    ok = np.isfinite(o).all(1) & np.isfinite(d).all(1) & (d != 0).any(1)
    lim = np.where(ok, np.float32(max_range) / np.linalg.norm(np.where(ok[:, None], d, 1), axis=1),
                   -1).astype(np.float32)
    oo, dd = np.where(ok[:, None], o, 0), np.where(ok[:, None], d, [0, 0, 1])
    face_w, verts_w, t_w = (np.asarray(x) for x in jax.jit(warp.first_hits, static_argnums=0)(
        caster.warp_scene(bvh), jnp.asarray(oo, jnp.float32), jnp.asarray(dd, jnp.float32),
        jnp.asarray(lim)))
    face_e, verts_e, t_e = embree.host_first_hits(caster.embree_scene(bvh).token, oo, dd, lim)
    np.testing.assert_array_equal(face_w, face_e)
    np.testing.assert_array_equal(verts_w, verts_e)
    hit = face_e >= 0
    np.testing.assert_allclose(t_w[hit], t_e[hit], rtol=1e-5)
    assert np.all(np.isinf(t_w[~hit]))


@needs_both
def test_warp_hits_equal_embree_on_lidar_frames():
    """Rover-style frames (a 16 x 16 pinhole grid each) over the small preset's scene: every
    ray the same hit."""
    from skylight_jax.scene.generate import SceneConfig, make_scene
    from skylight_jax.sensing import sensors

    sc = make_scene(SceneConfig.small())
    lazy = LazyBvh(sc.mesh.vertices, sc.mesh.faces)
    spec = sensors.LidarSpec(fov_deg=45.0, resolution=16, max_range=40.0)
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    pos = np.stack([14 * np.cos(ang), 14 * np.sin(ang), np.full_like(ang, 3.0)], 1)
    poses = sensors.Pose(jnp.asarray(pos, jnp.float32), jnp.asarray(ang + np.pi, jnp.float32),
                         jnp.full(ang.shape, np.deg2rad(-20.0), jnp.float32),
                         jnp.zeros(ang.shape, jnp.float32))
    d = np.asarray(jax.vmap(sensors.ray_directions, in_axes=(0, None))(poses, spec))
    o = np.broadcast_to(pos[:, None, :], d.shape).reshape(-1, 3).astype(np.float32)
    d = d.reshape(-1, 3)
    w = caster.cast_rays(lazy, o, d, spec.max_range, backend="warp")
    e = caster.cast_rays(lazy, o, d, spec.max_range, backend="embree")
    assert not lazy.built  # neither backend needs the JAX BVH
    assert np.mean(np.asarray(e.triangle) >= 0) > 0.5
    np.testing.assert_array_equal(np.asarray(w.triangle), np.asarray(e.triangle))
    np.testing.assert_allclose(np.asarray(w.t), np.asarray(e.t), rtol=1e-5)


@needs_warp
def test_warp_scene_in_jitted_vmapped_trace(scene):
    """trace() on a WarpScene inside jit and vmap (nested too) equals the flat cast: the
    members are flattened into one launch by the custom batching rule."""
    _, bvh = scene
    o, d = _rays(1024)
    ws = caster.warp_scene(bvh)
    assert caster.warp_scene(bvh) == ws and jax.tree_util.tree_leaves(ws) == []
    flat = caster.trace(ws, o, d, 20.0, chunk_size=64)
    one = jax.jit(jax.vmap(lambda a, b: caster.trace(ws, a, b, 20.0, chunk_size=64)))
    got = one(jnp.asarray(o).reshape(4, 256, 3), jnp.asarray(d).reshape(4, 256, 3))
    two = jax.jit(jax.vmap(jax.vmap(lambda a, b: caster.trace(ws, a, b, 20.0, chunk_size=64)),
                           in_axes=(0, None)))
    o4, d2 = jnp.asarray(o).reshape(2, 2, 256, 3), jnp.asarray(d[:512]).reshape(2, 256, 3)
    got2 = two(o4, d2)  # got2[i, j] = trace(o4[i, j], d2[j])
    # The same faces; t from the same test, compiled inside and outside jit (~1 ulp apart).
    np.testing.assert_array_equal(np.asarray(got.triangle).reshape(-1), np.asarray(flat.triangle))
    np.testing.assert_allclose(np.asarray(got.t).reshape(-1), np.asarray(flat.t), rtol=2e-6)
    for i, j in ((0, 0), (1, 0), (0, 1), (1, 1)):
        ref = caster.trace(ws, o4[i, j], d2[j], 20.0, chunk_size=64)
        np.testing.assert_array_equal(np.asarray(got2.triangle[i, j]), np.asarray(ref.triangle))
        np.testing.assert_allclose(np.asarray(got2.t[i, j]), np.asarray(ref.t), rtol=2e-6)


@needs_warp
def test_warp_scene_lives_with_its_bvh():
    from skylight_jax.raycast import warp

    mesh = _terrain(n=6)
    bvh = build_bvh(mesh.vertices, mesh.faces)
    ws = caster.warp_scene(bvh)
    o, d = np.float32([[0, 0, 5]]), np.float32([[0, 0, -1]])
    assert int(caster.trace(ws, o, d, 10.0, chunk_size=8).triangle[0]) >= 0
    del bvh
    gc.collect()
    with pytest.raises(ValueError, match="released"):
        warp.first_hits(ws, jnp.asarray(o), jnp.asarray(d), jnp.float32([10.0]))


def test_warp_without_the_extra_is_one_line(monkeypatch, tmp_path, capsys):
    """backend=warp where warp-lang is missing: ConfigError naming the extra, before JAX
    starts; the CLI exits 2 with that one line and writes nothing."""
    monkeypatch.setattr(caster, "warp_available", lambda: False)
    with pytest.raises(ConfigError, match=r"skylight_jax\[gpu\]") as e:
        caster.check_backend("warp")
    assert "\n" not in str(e.value) and "warp-lang" in str(e.value)
    with pytest.raises(ConfigError, match="backend must be one of"):
        caster.resolve_backend("optix")
    out = tmp_path / "r"
    assert cli.main(["run", "--preset", "small", "--set", "backend=warp", "--quiet",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "skylight_jax[gpu]" in err, err
    assert not out.exists()


@pytest.mark.parametrize("platform, embree, warp, want", [
    ("cpu", True, True, "embree"), ("cpu", False, True, "jax"), ("gpu", True, True, "warp"),
    ("gpu", True, False, "jax"), ("tpu", True, True, "jax")])
def test_auto_picks_embree_on_cpu_and_warp_on_cuda(monkeypatch, platform, embree, warp, want):
    monkeypatch.setattr(caster.runtime, "policy",
                        lambda *a, **k: types.SimpleNamespace(platform=platform))
    monkeypatch.setattr(caster, "embree_available", lambda: embree)
    monkeypatch.setattr(caster, "warp_devices", lambda p: warp and p in ("cpu", "gpu"))
    assert caster.resolve_backend("auto") == want


def test_warp_where_warp_cannot_run_is_one_line(monkeypatch):
    monkeypatch.setattr(caster.runtime, "policy",
                        lambda *a, **k: types.SimpleNamespace(platform="tpu"))
    monkeypatch.setattr(caster, "warp_available", lambda: True)
    monkeypatch.setattr(caster, "warp_devices", lambda p: p in ("cpu", "gpu"))
    with pytest.raises(ConfigError, match="platform here is 'tpu'"):
        caster.resolve_backend("warp")


@needs_both
def test_moving_sensor_members_cast_with_warp_as_with_embree(tiny_results):
    """Sensitivity members that move the sensors cast inside the jitted, vmapped batch,
    sharded over both host devices (`caster.jit_scene`): Warp gives Embree's counts exactly."""
    from skylight_jax.studies import sensitivity

    p = sensitivity.batch_params(2, pointing_std_deg=[0.5, 0.0], lander_pos_std=[0.0, 1.0],
                                 seed=[0, 1])
    emb = sensitivity.sensitivity(tiny_results, p, max_frames=4, backend="embree")
    wrp = sensitivity.sensitivity(tiny_results, p, max_frames=4, backend="warp")
    assert emb.keys() == wrp.keys()
    for k in emb:
        np.testing.assert_array_equal(np.asarray(wrp[k]), np.asarray(emb[k]), err_msg=k)
    assert np.all(emb["combined_coverage"] > 0.05)
