"""Ray casting against independent references: brute force float64 and Embree (trimesh)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax.raycast import bvh as bvh_module
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import build_bvh, bvh_triangles
from skylight_jax.raycast.caster import cast_rays

embreex = pytest.importorskip("embreex")
from trimesh.ray.ray_pyembree import RayMeshIntersector  # noqa: E402


def brute_force(tris, o, d):
    """Nearest hit (t, triangle) of each ray over every triangle, float64 Moller-Trumbore."""
    tris = np.asarray(tris, np.float64)
    o = np.asarray(o, np.float64)[:, None, :]
    d = np.asarray(d, np.float64)[:, None, :]
    v0, e1, e2 = (
        tris[None, :, 0],
        tris[None, :, 1] - tris[None, :, 0],
        tris[None, :, 2] - tris[None, :, 0],
    )
    p = np.cross(d, e2)
    det = np.sum(e1 * p, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - v0
        u = np.sum(s * p, -1) * inv
        q = np.cross(s, e1)
        v = np.sum(d * q, -1) * inv
        t = np.sum(e2 * q, -1) * inv
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    tri = np.argmin(t, axis=1)
    tmin = t[np.arange(len(t)), tri]
    return tmin, np.where(np.isfinite(tmin), tri, -1)


def embree_reference(mesh, o, d):
    """Embree's first hits through trimesh (independent of skylight_jax): (t, triangle)."""
    rmi = RayMeshIntersector(mesh)
    tri = rmi.intersects_first(o, d)
    t = np.full(len(o), np.inf)
    hit = tri >= 0
    if hit.any():
        v0 = mesh.triangles[tri[hit], 0]
        n = mesh.face_normals[tri[hit]]
        dd = d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
        t[hit] = np.sum((v0 - o[hit]) * n, 1) / np.sum(dd * n, 1)
        t[hit] /= np.linalg.norm(d[hit], axis=1)
    return t, tri


def heightfield(n=12, size=10.0, seed=0, noise=0.3):
    rng = np.random.default_rng(seed)
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    Z = rng.normal(scale=noise, size=X.shape)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    f = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return trimesh.Trimesh(v, f, process=False)


def overhang():
    """A floor, a back wall and a shelf sticking out over the floor: an undercut."""
    floor = trimesh.creation.box(extents=(20, 20, 0.2))
    wall = trimesh.creation.box(extents=(1, 20, 10))
    wall.apply_translation((-5, 0, 5))
    shelf = trimesh.creation.box(extents=(6, 20, 0.5))
    shelf.apply_translation((-2, 0, 6))
    return trimesh.util.concatenate([floor, wall, shelf])


def random_rays(rng, n, center, spread, target_spread):
    o = center + rng.normal(size=(n, 3)) * spread
    target = rng.normal(size=(n, 3)) * target_spread
    return o.astype(np.float32), (target - o).astype(np.float32)


MESHES = {
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=2),
    "box": lambda: trimesh.creation.box(extents=(2.0, 1.0, 0.5)),
    "soup": lambda: trimesh.Trimesh(
        np.random.default_rng(3).uniform(-1, 1, (300, 3)),
        np.arange(300).reshape(-1, 3),
        process=False,
    ),
    "heightfield": lambda: heightfield(),
    "overhang": overhang,
}
# All test meshes live in one scene, 100 m apart along x, so that one BVH (one compiled
# kernel) serves every test; rays are aimed at one object at a time.
OFFSETS = {name: np.array([100.0 * i, 0.0, 0.0], np.float32) for i, name in enumerate(MESHES)}
N_RAYS = 1024  # every JAX call in this file casts this many rays: one compile per BVH


@pytest.fixture(scope="module")
def zoo():
    parts = []
    for name, make in MESHES.items():
        mesh = make()
        mesh.apply_translation(OFFSETS[name])
        parts.append(mesh)
    mesh = trimesh.util.concatenate(parts)
    return mesh, build_bvh(mesh.vertices, mesh.faces)


def cast(bvh, o, d, *args, **kw):
    """cast_rays on exactly N_RAYS rays (padding with zero-direction rays, which miss)."""
    n = len(o)
    assert n <= N_RAYS
    pad = ((0, N_RAYS - n), (0, 0))
    o = np.pad(np.asarray(o, np.float32), pad)
    d = np.pad(np.asarray(d, np.float32), pad)
    hits = cast_rays(bvh, o, d, *args, **kw)
    return caster.RayHits(*(np.asarray(x)[:n] for x in hits))


@pytest.fixture(scope="module")
def rays():
    rng = np.random.default_rng(1)
    o, d = random_rays(rng, N_RAYS, 0.0, 4.0, 0.7)
    return o, d


def aimed(rays, name):
    """The shared random rays moved to one object (looking down at the terrain-like ones)."""
    o, d = rays
    target = o + d
    if name in ("heightfield", "overhang"):
        o = o * np.float32(2) + np.float32([0, 0, 12])
    return o + OFFSETS[name], target - o


def assert_agree(t, tri, t_ref, tri_ref, min_agree=0.999):
    t, tri = np.asarray(t), np.asarray(tri)
    hit, hit_ref = tri >= 0, tri_ref >= 0
    assert np.mean(hit == hit_ref) >= min_agree
    both = hit & hit_ref
    np.testing.assert_array_less(np.abs(t[both] - t_ref[both]), 1e-4 * np.abs(t_ref[both]) + 1e-4)
    assert np.all(np.isinf(t[~hit]))


@pytest.mark.parametrize("name", list(MESHES))
def test_matches_brute_force_and_embree(zoo, rays, name):
    mesh, bvh = zoo
    o, d = aimed(rays, name)
    hits = cast(bvh, o, d, backend="jax")
    t_bf, tri_bf = brute_force(mesh.triangles, o, d)
    assert_agree(hits.t, hits.triangle, t_bf, tri_bf)
    t_em, tri_em = embree_reference(mesh, o, d)
    assert_agree(hits.t, hits.triangle, t_em, tri_em)
    assert np.mean(hits.triangle >= 0) > 0.2  # the test is not all misses
    hit = hits.triangle >= 0
    np.testing.assert_allclose(hits.point[hit], o[hit] + hits.t[hit, None] * d[hit], atol=1e-4)
    np.testing.assert_array_equal(hits.point[~hit], o[~hit])


@pytest.mark.parametrize("name", list(MESHES))
def test_embree_backend_equals_jax(zoo, rays, name):
    _, bvh = zoo
    o, d = aimed(rays, name)
    a = cast(bvh, o, d, 15.0, backend="jax")
    b = cast(bvh, o, d, 15.0, backend="embree")
    same = a.triangle == b.triangle
    assert same.mean() >= 0.999
    # Same formula; XLA may fuse multiply-adds that numpy rounds separately.
    np.testing.assert_allclose(a.t[same], b.t[same], rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(a.point[same], b.point[same], atol=1e-4)


@pytest.mark.parametrize("name", ["sphere", "box"])
def test_rays_from_inside_closed_mesh_always_hit(zoo, name):
    _, bvh = zoo
    rng = np.random.default_rng(7)
    o = rng.uniform(-0.2, 0.2, (N_RAYS - 9, 3))
    d = rng.normal(size=(N_RAYS - 9, 3))
    # Axis-parallel and diagonal directions, including ones aimed at edges and corners.
    axes = np.concatenate([np.eye(3), -np.eye(3), np.array([[1, 1, 0], [1, -1, 1], [0, 1, 1]])])
    o = np.concatenate([o, np.zeros((9, 3))]) + OFFSETS[name]
    d = np.concatenate([d, axes])
    hits = cast(bvh, o, d, backend="jax")
    assert np.all(hits.triangle >= 0)


def test_watertight_on_shared_edges_and_vertices(zoo):
    mesh = heightfield()
    _, bvh = zoo
    # Aim exactly at every vertex and every edge midpoint of the interior of the grid.
    v = mesh.vertices
    targets = np.concatenate([v, v[mesh.edges_unique].mean(axis=1)])
    targets = targets[np.all(np.abs(targets[:, :2]) < 4.9, axis=1)]
    assert len(targets) <= N_RAYS
    rng = np.random.default_rng(2)
    o = targets + np.column_stack([rng.normal(size=(len(targets), 2)), np.full(len(targets), 8.0)])
    off = OFFSETS["heightfield"].astype(np.float64)
    o32, t32 = (o + off).astype(np.float32), (targets + off).astype(np.float32)
    hits = cast(bvh, o32, t32 - o32, backend="jax")
    assert np.all(hits.triangle >= 0)
    np.testing.assert_allclose(hits.t, 1.0, atol=1e-4)


def test_grazing_and_axis_parallel_rays(zoo):
    mesh, bvh = zoo  # the box: 2 x 1 x 0.5 centred at OFFSETS["box"]
    # Rays skimming just above the top face at small angles, and axis-parallel rays that hit a
    # face squarely, run along a face plane, or pass just outside.
    angles = np.array([1e-1, 1e-2, 1e-3, 1e-4])
    o1 = np.tile([[-5.0, 0.1, 0.25 + 1e-3]], (4, 1))
    d1 = np.stack([np.cos(angles), np.zeros(4), -np.sin(angles)], 1)
    o2 = np.array([[-5, 0, 0], [-5, 0.3, 0.2], [0, -5, 0], [0, 0, 5], [0, 0.6, 5], [5, 0.5001, 0]])
    d2 = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -1], [0, 0, -1], [-1, 0, 0]])
    o = (np.concatenate([o1, o2]) + OFFSETS["box"]).astype(np.float32)
    d = np.concatenate([d1, d2]).astype(np.float32)
    hits = cast(bvh, o, d, backend="jax")
    t_bf, tri_bf = brute_force(mesh.triangles, o, d)
    np.testing.assert_array_equal(hits.triangle >= 0, tri_bf >= 0)
    hit = tri_bf >= 0
    np.testing.assert_allclose(hits.t[hit], t_bf[hit], rtol=1e-4, atol=1e-4)
    # The last ray passes just beside the box and goes on to hit the sphere 100 m away.
    assert hit[:4].sum() >= 2 and hit[4:8].all() and not hit[8] and hits.t[9] > 90


def test_undercut_scene_against_embree():
    from skylight_jax.scene.generate import SceneConfig, make_scene

    scene = make_scene(SceneConfig.small(pit_undercut=5.0))
    mesh = scene.mesh
    bvh = build_bvh(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(5)
    # From above the pit and from the rim, looking into it and under the overhang.
    n = N_RAYS // 2
    o = np.concatenate(
        [
            np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), np.full(n, 40.0)]),
            np.column_stack(
                [np.full(n, -scene.pit_radius - 5), rng.uniform(-5, 5, n), np.full(n, 2.0)]
            ),
        ]
    )
    target = np.column_stack(
        [rng.uniform(-40, 40, 2 * n), rng.uniform(-40, 40, 2 * n), rng.uniform(-45, 0, 2 * n)]
    )
    o, d = o.astype(np.float32), (target - o).astype(np.float32)
    hits = cast_rays(bvh, o, d, backend="jax")
    t_em, tri_em = embree_reference(mesh, o, d)
    assert_agree(hits.t, hits.triangle, t_em, tri_em)


def test_max_range_and_non_unit_directions(zoo):
    _, bvh = zoo
    o = np.array([[-5.0, 0.0, 0.0]] * 3, np.float32) + OFFSETS["box"]
    d = np.array([[1.0, 0, 0], [2.0, 0, 0], [0.5, 0, 0]], np.float32)
    hits = cast(bvh, o, d, backend="jax")  # the -x face at x = -1: 4 m away
    np.testing.assert_allclose(hits.t, [4.0, 2.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(hits.point[:, 0], OFFSETS["box"][0] - 1.0, atol=1e-5)
    for backend in ("jax", "embree"):
        near = cast(bvh, o, d, 3.9, backend=backend)  # max_range is metres
        assert np.all(near.triangle == -1) and np.all(np.isinf(near.t))
        far = cast(bvh, o, d, 4.1, backend=backend)
        assert np.all(far.triangle >= 0)


def test_bad_rays_are_documented_misses(zoo):
    _, bvh = zoo
    o = np.array([[np.nan, 0, 0], [0, 0, 0], [0, 0, 0], [np.inf, 0, 0], [0, 0, 0]], np.float32)
    d = np.array([[1, 0, 0], [0, 0, 0], [np.nan, 1, 0], [1, 0, 0], [1, 0, 0]], np.float32)
    for backend in ("jax", "embree"):
        hits = cast(bvh, o, d, backend=backend)
        np.testing.assert_array_equal(hits.triangle[:4], -1)
        assert np.all(np.isinf(hits.t[:4]))
        assert hits.triangle[4] >= 0  # the one good ray still hits (the sphere, from inside)
        assert np.all(np.isfinite(hits.point))


def test_bad_input_errors(zoo):
    _, bvh = zoo
    o = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="directions"):
        cast_rays(bvh, o, np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="origins"):
        cast_rays(bvh, np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="max_range"):
        cast_rays(bvh, o, o, 0.0)
    with pytest.raises(ValueError, match="max_range"):
        cast_rays(bvh, o, o, math.nan)
    with pytest.raises(ValueError, match="backend"):
        cast_rays(bvh, o, o, backend="optix")
    with pytest.raises(ValueError, match="chunk_size"):
        cast_rays(bvh, o, o, chunk_size=0)
    with pytest.raises(ValueError, match="bvh"):
        cast_rays("mesh", o, o)
    with pytest.raises(ValueError, match="faces"):
        build_bvh(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="faces"):
        build_bvh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertices"):
        build_bvh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="width"):
        build_bvh(np.zeros((3, 3)), np.array([[0, 1, 2]]), width=1)
    with pytest.raises(TypeError, match="caster.trace"):
        jax.jit(lambda oo: cast_rays(bvh, oo, oo).t)(o)
    empty = cast_rays(bvh, np.zeros((0, 3)), np.zeros((0, 3)), backend="jax")
    assert empty.t.shape == (0,) and empty.point.shape == (0, 3)


def test_chunk_size_invariance_and_vmap_equals_loop(zoo, rays):
    _, bvh = zoo
    o, d = aimed(rays, "overhang")
    ref = cast(bvh, o, d, backend="jax")  # 1024 lanes
    other = cast(bvh, o, d, backend="jax", chunk_size=48)  # a pool smaller than the batch
    np.testing.assert_array_equal(other.triangle, ref.triangle)
    np.testing.assert_array_equal(other.t, ref.t)
    one = jax.jit(caster._cast_one)
    for i in range(0, N_RAYS, 97):
        t, tri, _ = one(bvh, jnp.asarray(o[i]), jnp.asarray(d[i]), jnp.float32(np.inf))
        assert int(tri) == int(ref.triangle[i])
        # A scalar program may contract multiply-adds differently from the vector one.
        np.testing.assert_allclose(float(t), float(ref.t[i]), rtol=1e-6)


@pytest.mark.parametrize("devices", [1, None])
def test_no_retrace_per_call(zoo, rays, devices):
    from skylight_jax.core import runtime

    _, bvh = zoo
    o, d = rays

    def sizes():
        return (runtime.compile_count(caster._cast_jit),
                runtime.compile_count(caster._cast_sharded),
                runtime.compile_count(caster._cast_host_jit))

    for backend in ("jax", "embree"):
        cast(bvh, o, d, backend=backend, devices=devices)
    before = sizes()
    for backend in ("jax", "embree"):
        for r in (1.0, 2.0, np.inf):
            cast(bvh, o + np.float32(r), d, r, backend=backend, devices=devices)
        cast(bvh, o[:700], d[:700], backend=backend, devices=devices)
    assert sizes() == before and sum(before[:2]) >= 1 and before[2] >= 1


def test_rays_split_over_devices_equal_one_device(zoo, rays):
    # conftest gives two host devices: the rays are split over them, the BVH replicated.
    assert len(jax.local_devices()) == 2
    _, bvh = zoo
    o, d = aimed(rays, "overhang")
    one = cast_rays(bvh, o[:1001], d[:1001], 30.0, backend="jax", devices=1)
    two = cast_rays(bvh, o[:1001], d[:1001], 30.0, backend="jax", devices=2)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert b.devices() == {jax.local_devices()[0]} and b.shape[0] == 1001
    assert np.mean(np.asarray(one.triangle) >= 0) > 0.2
    # Rays and a BVH committed to the first device are placed on the mesh.
    first = jax.local_devices()[0]
    committed = cast_rays(jax.device_put(bvh, first), jax.device_put(o[:1001], first),
                          jax.device_put(d[:1001], first), 30.0, backend="jax", devices=2)
    np.testing.assert_array_equal(np.asarray(committed.t), np.asarray(one.t))
    with pytest.raises(ValueError, match="devices"):
        cast_rays(bvh, o, d, backend="jax", devices=3)


def test_trace_is_jittable_and_vmappable(zoo, rays):
    _, bvh = zoo
    o, d = aimed(rays, "sphere")
    ref = cast(bvh, o, d, backend="jax")
    # Two batches with different range limits in one vmapped, jitted call.
    f = jax.jit(
        jax.vmap(
            lambda oo, dd, r: caster.trace(bvh, oo, dd, r, chunk_size=256).t,
            in_axes=(None, None, 0),
        )
    )
    t = np.asarray(f(jnp.asarray(o), jnp.asarray(d), jnp.array([np.inf, 4.0])))
    np.testing.assert_array_equal(t[0], ref.t)
    np.testing.assert_array_equal(
        t[1], np.where(ref.t <= 4.0 / np.linalg.norm(d, axis=1), ref.t, np.inf)
    )


@pytest.mark.parametrize("vmap_method", ["expand_dims", "broadcast_all", "sequential"])
def test_embree_scene_in_jitted_vmapped_trace(zoo, rays, monkeypatch, vmap_method):
    """`trace` on an Embree scene (a host callback) inside jit + vmap gives the JAX kernel's
    hits, and with a batching vmap_method all members reach Embree in one host call."""
    from skylight_jax.raycast import embree

    _, bvh = zoo
    o, d = aimed(rays, "overhang")
    calls = []
    host = embree._first_hits_into
    monkeypatch.setattr(embree, "_first_hits_into",
                        lambda *a: calls.append(np.shape(a[1])) or host(*a))
    scene = embree.scene(bvh, vmap_method=vmap_method)
    shifts = jnp.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.0], [0.0, 0.0, 1.0]], jnp.float32)

    def member(shift, r):
        return caster.trace(scene, jnp.asarray(o) + shift, jnp.asarray(d), r, chunk_size=64)

    got = jax.jit(jax.vmap(member))(shifts, jnp.array([np.inf, 30.0, 12.0]))
    assert len(calls) == (3 if vmap_method == "sequential" else 1)
    for k, r in enumerate((np.inf, 30.0, 12.0)):
        ref = cast(bvh, o + np.asarray(shifts[k]), d, r, backend="jax")
        same = np.asarray(got.triangle[k]) == ref.triangle
        assert same.mean() >= 0.999 and (ref.triangle >= 0).mean() > 0.2
        np.testing.assert_allclose(np.asarray(got.t[k])[same], ref.t[same], rtol=2e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(got.point[k])[same], ref.point[same], atol=1e-4)


def test_embree_scene_lives_with_its_bvh():
    import gc

    from skylight_jax.raycast import embree

    mesh = heightfield(n=6)
    bvh = build_bvh(mesh.vertices, mesh.faces)
    scene = caster.embree_scene(bvh)
    assert caster.embree_scene(bvh) == scene  # built once per BVH, a hashable handle
    assert jax.tree_util.tree_leaves(scene) == []  # static: passes through jit as structure
    o = np.array([[0.0, 0.0, 5.0]], np.float32)
    d = np.array([[0.0, 0.0, -1.0]], np.float32)
    face, verts, t = embree.host_first_hits(scene.token, o, d, np.float32([10.0]))
    assert face[0] >= 0 and np.isfinite(t[0]) and verts.shape == (1, 9)
    del bvh
    gc.collect()
    with pytest.raises(ValueError, match="released"):
        embree.host_first_hits(scene.token, o, d, np.float32([10.0]))
    with pytest.raises(ValueError, match="vmap_method"):
        embree.scene(build_bvh(mesh.vertices, mesh.faces), vmap_method="loop")


def check_bvh(bvh, mesh, min_kids=2):
    """Structure invariants: every face in exactly one leaf slot, with its own vertices; every
    inner record's box contains its child's content; children in range; the stack bound
    holds on every root-to-leaf path."""
    w = bvh.width
    ids = np.asarray(bvh.tri_ids)
    np.testing.assert_array_equal(np.sort(ids[ids >= 0]), np.arange(len(mesh.faces)))
    np.testing.assert_array_equal(bvh_triangles(bvh), mesh.triangles.astype(np.float32))
    nodes, child = np.asarray(bvh.nodes), np.asarray(bvh.child)
    leaves = -1 - child[child < 0]
    np.testing.assert_array_equal(np.sort(leaves), np.arange(len(ids) // w))
    # Padding slots hold all-zero (never hit) triangles.
    for k in np.nonzero(child < 0)[0]:
        slots = (-1 - child[k]) * w + np.arange(w)
        assert np.all(nodes[k][ids[slots] < 0] == 0)
    pushes = np.zeros(len(child), np.int64)  # stack entries pushed on the path to a node
    seen = np.zeros(len(child), np.int64)
    seen[0] = 1
    for k in range(len(child)):  # parents precede their children (level order)
        if child[k] < 0:
            continue
        n_kids = 0
        for j in range(w):
            c = child[k] + j
            lo, hi = nodes[k, j, :3], nodes[k, j, 3:6]
            if not np.all(lo <= hi):
                continue  # an empty padding box
            assert c < len(child) and c > k
            n_kids += 1
            seen[c] += 1
            if child[c] < 0:  # a leaf: the box of its real triangles
                slots = (-1 - child[c]) * w + np.arange(w)
                v = nodes[c][ids[slots] >= 0].reshape(-1, 3)
                blo, bhi = v.min(0), v.max(0)
            else:
                rows = nodes[c][nodes[c][:, 0] <= nodes[c][:, 3]]
                blo, bhi = rows[:, :3].min(0), rows[:, 3:6].max(0)
            assert np.all(lo <= blo) and np.all(hi >= bhi)
        assert n_kids >= min_kids
        for j in range(n_kids):
            pushes[child[k] + j] = pushes[k] + n_kids - 1
    assert np.all(seen == 1)  # a tree: every node reached exactly once
    assert pushes.max() + 1 <= bvh.stack_size


@pytest.mark.parametrize("method", ["sah", "morton"])
def test_bvh_structure(method):
    mesh = heightfield(n=40)
    bvh = build_bvh(mesh.vertices, mesh.faces, method=method)
    assert bvh.depth >= 2 and np.asarray(bvh.child)[0] >= 0
    # The Morton build's last node of a level may have a single child.
    check_bvh(bvh, mesh, min_kids=2 if method == "sah" else 1)


def test_sah_build_edge_cases(monkeypatch):
    # Fewer faces than the width: the root is a leaf.
    tiny = trimesh.creation.box().subdivide()
    one = trimesh.Trimesh(tiny.vertices, tiny.faces[:3], process=False)
    bvh = build_bvh(one.vertices, one.faces)
    assert bvh.depth == 0 and bvh.n_nodes == 1
    check_bvh(bvh, one)
    # All centroids equal (equal Morton codes): splits still make progress.
    rng = np.random.default_rng(5)
    v = rng.normal(size=(300, 3))
    v = np.concatenate([v, -v, np.zeros((1, 3))])
    f = np.stack([np.arange(300), np.arange(300, 600), np.full(300, 600)], 1)
    same = trimesh.Trimesh(v, f, process=False)
    check_bvh(build_bvh(same.vertices, same.faces), same)
    # The median-split fallback for deep levels.
    monkeypatch.setattr(bvh_module, "_SAH_MAX_LEVELS", 3)
    mesh = heightfield(n=30)
    check_bvh(build_bvh(mesh.vertices, mesh.faces), mesh)


def test_sah_and_morton_trees_give_the_same_hits(zoo, rays):
    mesh, bvh = zoo
    old = build_bvh(mesh.vertices, mesh.faces, method="morton")
    assert old.depth != bvh.depth or old.n_nodes != bvh.n_nodes
    for name in MESHES:
        o, d = aimed(rays, name)
        a = cast(bvh, o, d, backend="jax")
        b = cast(old, o, d, backend="jax")
        # Same triangle test on the same float32 vertices: equal t; the triangle may differ
        # only where two faces tie (a ray through a shared edge).
        np.testing.assert_array_equal(a.t, b.t)
        assert np.mean(a.triangle == b.triangle) >= 0.99


def test_embree_threads_split_the_rays_without_changing_a_hit(zoo, rays, monkeypatch):
    """Embree's host casting split over 3 threads (blocks of >= 8 rays) gives the hits of one
    thread, bit for bit; a bad SKYLIGHT_HOST_THREADS is a one-line ConfigError."""
    import dataclasses

    from skylight_jax.core import runtime
    from skylight_jax.core.errors import ConfigError
    from skylight_jax.raycast import embree

    _, bvh = zoo
    o, d = aimed(rays, "heightfield")
    token = embree.scene(bvh).token
    limit = np.full(len(o), 40.0, np.float32)
    out = {}
    for k in ("1", "3"):
        monkeypatch.setenv("SKYLIGHT_HOST_THREADS", k)
        pol = runtime.policy("cpu", n_devices=1)
        assert pol.host_threads == int(k)
        small = dataclasses.replace(pol, host_thread_min_rays=8)
        monkeypatch.setattr(runtime, "_policy", lambda *a, small=small: small)
        out[k] = embree.host_first_hits(token, o, d, limit)
        monkeypatch.undo()
    assert np.mean(out["1"][0] >= 0) > 0.2
    for a, b in zip(out["1"], out["3"], strict=True):
        np.testing.assert_array_equal(a, b)
    monkeypatch.setenv("SKYLIGHT_HOST_THREADS", "0")
    with pytest.raises(ConfigError, match="SKYLIGHT_HOST_THREADS must be an integer >= 1"):
        runtime.policy("cpu", n_devices=1)


def test_lazy_bvh_builds_only_for_the_jax_kernel(zoo, rays, monkeypatch):
    """A `LazyBvh` gives Embree the BVH's own triangles without building it (the same hits as
    the built BVH's Embree scene, bit for bit), builds it once on the first JAX cast, and
    casts then exactly as that BVH."""
    mesh, bvh = zoo
    built = []
    monkeypatch.setattr(bvh_module, "build_bvh",
                        lambda *a, **k: built.append(1) or build_bvh(*a, **k))
    lazy = bvh_module.LazyBvh(mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(lazy.triangles(), bvh_triangles(bvh))
    np.testing.assert_array_equal(np.asarray(lazy.face_normals), np.asarray(bvh.face_normals))
    assert lazy.n_faces == bvh.n_faces
    o, d = aimed(rays, "overhang")
    got = cast(lazy, o, d, backend="embree")
    ref = cast(bvh, o, d, backend="embree")
    assert not lazy.built and not built and lazy.build_s == 0.0
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    assert caster.embree_scene(lazy) == caster.embree_scene(lazy)  # one scene per holder
    got = cast(lazy, o, d, backend="jax")
    assert lazy.built and built == [1] and lazy.build_s > 0
    ref = cast(bvh, o, d, backend="jax")
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    assert bvh_module.as_bvh(lazy) is lazy.get() and built == [1]
    assert bvh_module.as_bvh(bvh) is bvh
    with pytest.raises(ValueError, match="LazyBvh.faces"):
        bvh_module.LazyBvh(mesh.vertices, np.zeros((0, 3), np.int64))
    with pytest.raises(ValueError, match="LazyBvh.width"):
        bvh_module.LazyBvh(mesh.vertices, mesh.faces, width=1)
    with pytest.raises(ValueError, match="LazyBvh"):
        bvh_module.as_bvh(mesh)
