"""Ray casting against independent references: brute force float64 and Embree (trimesh)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax import raycast
from skylight_jax.raycast import build_bvh, cast_rays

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


@pytest.fixture(scope="module")
def built():
    out = {}
    for name, make in MESHES.items():
        mesh = make()
        out[name] = (mesh, build_bvh(mesh.vertices, mesh.faces))
    return out


@pytest.fixture(scope="module")
def rays():
    rng = np.random.default_rng(1)
    o, d = random_rays(rng, 1024, 0.0, 4.0, 0.7)
    return o, d


def assert_agree(t, tri, t_ref, tri_ref, min_agree=0.999):
    t, tri = np.asarray(t), np.asarray(tri)
    hit, hit_ref = tri >= 0, tri_ref >= 0
    assert np.mean(hit == hit_ref) >= min_agree
    both = hit & hit_ref
    np.testing.assert_array_less(np.abs(t[both] - t_ref[both]), 1e-4 * np.abs(t_ref[both]) + 1e-4)
    assert np.all(np.isinf(t[~hit]))


@pytest.mark.parametrize("name", list(MESHES))
def test_matches_brute_force_and_embree(built, rays, name):
    mesh, bvh = built[name]
    o, d = rays
    if name in ("heightfield", "overhang"):  # look down at these
        target = o + d
        o = o * np.float32(2) + np.float32([0, 0, 12])
        d = target - o
    hits = cast_rays(bvh, o, d, backend="jax")
    t_bf, tri_bf = brute_force(mesh.triangles, o, d)
    assert_agree(hits.t, hits.triangle, t_bf, tri_bf)
    t_em, tri_em = embree_reference(mesh, o, d)
    assert_agree(hits.t, hits.triangle, t_em, tri_em)
    assert np.mean(np.asarray(hits.triangle) >= 0) > 0.2  # the test is not all misses
    hit = np.asarray(hits.triangle) >= 0
    np.testing.assert_allclose(
        np.asarray(hits.point)[hit], o[hit] + np.asarray(hits.t)[hit, None] * d[hit], atol=1e-4
    )
    np.testing.assert_array_equal(np.asarray(hits.point)[~hit], o[~hit])


@pytest.mark.parametrize("name", list(MESHES))
def test_embree_backend_equals_jax(built, rays, name):
    _, bvh = built[name]
    o, d = rays
    a = cast_rays(bvh, o, d, 5.0, backend="jax")
    b = cast_rays(bvh, o, d, 5.0, backend="embree")
    same = np.asarray(a.triangle) == np.asarray(b.triangle)
    assert same.mean() >= 0.999
    # Same formula; XLA may fuse multiply-adds that numpy rounds separately.
    np.testing.assert_allclose(np.asarray(a.t)[same], np.asarray(b.t)[same], rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.point)[same], np.asarray(b.point)[same], atol=1e-5)


@pytest.mark.parametrize("name", ["sphere", "box"])
def test_rays_from_inside_closed_mesh_always_hit(built, name):
    _, bvh = built[name]
    rng = np.random.default_rng(7)
    o = (rng.uniform(-0.2, 0.2, (2000, 3))).astype(np.float32)
    d = rng.normal(size=(2000, 3)).astype(np.float32)
    # Axis-parallel and diagonal directions, including ones aimed at edges and corners.
    axes = np.concatenate([np.eye(3), -np.eye(3), np.array([[1, 1, 0], [1, -1, 1], [0, 1, 1]])])
    o = np.concatenate([o, np.zeros((9, 3), np.float32)])
    d = np.concatenate([d, axes.astype(np.float32)])
    hits = cast_rays(bvh, o, d, backend="jax")
    assert np.all(np.asarray(hits.triangle) >= 0)


def test_watertight_on_shared_edges_and_vertices(built):
    mesh, bvh = built["heightfield"]
    # Aim exactly at every vertex and every edge midpoint of the interior of the grid.
    v = mesh.vertices
    edges = mesh.edges_unique
    targets = np.concatenate([v, v[edges].mean(axis=1)])
    inner = np.all(np.abs(targets[:, :2]) < 4.9, axis=1)
    targets = targets[inner]
    rng = np.random.default_rng(2)
    o = targets + np.concatenate(
        [rng.normal(size=(len(targets), 2)), np.full((len(targets), 1), 8.0)], 1
    )
    hits = cast_rays(bvh, o.astype(np.float32), (targets - o).astype(np.float32), backend="jax")
    assert np.all(np.asarray(hits.triangle) >= 0)
    np.testing.assert_allclose(np.asarray(hits.t), 1.0, atol=1e-4)


def test_grazing_and_axis_parallel_rays(built):
    mesh, bvh = built["box"]  # a 2 x 1 x 0.5 box centred at 0
    # Rays skimming just above the top face at small angles, and axis-parallel rays that hit a
    # face squarely, run along a face plane, or pass just outside.
    angles = np.array([1e-1, 1e-2, 1e-3, 1e-4])
    o1 = np.tile([[-5.0, 0.1, 0.25 + 1e-3]], (4, 1))
    d1 = np.stack([np.cos(angles), np.zeros(4), -np.sin(angles)], 1)
    o2 = np.array([[-5, 0, 0], [-5, 0.3, 0.2], [0, -5, 0], [0, 0, 5], [0, 0.6, 5], [5, 0.5001, 0]])
    d2 = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -1], [0, 0, -1], [-1, 0, 0]])
    o = np.concatenate([o1, o2]).astype(np.float32)
    d = np.concatenate([d1, d2]).astype(np.float32)
    hits = cast_rays(bvh, o, d, backend="jax")
    t_bf, tri_bf = brute_force(mesh.triangles, o, d)
    np.testing.assert_array_equal(np.asarray(hits.triangle) >= 0, tri_bf >= 0)
    hit = tri_bf >= 0
    np.testing.assert_allclose(np.asarray(hits.t)[hit], t_bf[hit], rtol=1e-4, atol=1e-4)
    assert hit[:4].sum() >= 2 and hit[4:8].all() and not hit[8:].any()


def test_undercut_scene_against_embree():
    from skylight_jax.scene import SceneConfig, make_scene

    scene = make_scene(SceneConfig.small(pit_undercut=5.0))
    mesh = scene.mesh
    bvh = build_bvh(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(5)
    # From above the pit and from the rim, looking into it and under the overhang.
    n = 1500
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


def test_max_range_and_non_unit_directions(built):
    _, bvh = built["box"]
    o = np.array([[-5.0, 0.0, 0.0]] * 3, np.float32)
    d = np.array([[1.0, 0, 0], [2.0, 0, 0], [0.5, 0, 0]], np.float32)
    hits = cast_rays(bvh, o, d, backend="jax")  # the -x face at x = -1: 4 m away
    np.testing.assert_allclose(np.asarray(hits.t), [4.0, 2.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(hits.point)[:, 0], -1.0, atol=1e-6)
    for backend in ("jax", "embree"):
        near = cast_rays(bvh, o, d, 3.9, backend=backend)  # max_range is metres
        assert np.all(np.asarray(near.triangle) == -1) and np.all(np.isinf(np.asarray(near.t)))
        far = cast_rays(bvh, o, d, 4.1, backend=backend)
        assert np.all(np.asarray(far.triangle) >= 0)


def test_bad_rays_are_documented_misses(built):
    _, bvh = built["sphere"]
    o = np.array([[np.nan, 0, 0], [0, 0, 0], [0, 0, 0], [np.inf, 0, 0], [0, 0, 0]], np.float32)
    d = np.array([[1, 0, 0], [0, 0, 0], [np.nan, 1, 0], [1, 0, 0], [1, 0, 0]], np.float32)
    for backend in ("jax", "embree"):
        hits = cast_rays(bvh, o, d, backend=backend)
        np.testing.assert_array_equal(np.asarray(hits.triangle)[:4], -1)
        assert np.all(np.isinf(np.asarray(hits.t)[:4]))
        assert int(hits.triangle[4]) >= 0  # the one good ray still hits
        assert np.all(np.isfinite(np.asarray(hits.point)))


def test_bad_input_errors(built):
    _, bvh = built["sphere"]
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
    with pytest.raises(ValueError, match="faces"):
        build_bvh(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="faces"):
        build_bvh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertices"):
        build_bvh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="width"):
        build_bvh(np.zeros((3, 3)), np.array([[0, 1, 2]]), width=1)
    empty = cast_rays(bvh, np.zeros((0, 3)), np.zeros((0, 3)), backend="jax")
    assert empty.t.shape == (0,) and empty.point.shape == (0, 3)


def test_chunk_size_invariance_and_vmap_equals_loop(built, rays):
    _, bvh = built["overhang"]
    o, d = rays
    target = o[:300] + d[:300]
    o = o[:300] * np.float32(2) + np.float32([0, 0, 12])
    d = target - o
    ref = cast_rays(bvh, o, d, backend="jax", chunk_size=300)
    for chunk in (7, 64):
        other = cast_rays(bvh, o, d, backend="jax", chunk_size=chunk)
        np.testing.assert_array_equal(np.asarray(other.triangle), np.asarray(ref.triangle))
        np.testing.assert_array_equal(np.asarray(other.t), np.asarray(ref.t))
    one = jax.jit(raycast._cast_one)
    for i in range(0, 300, 37):
        t, tri, _ = one(bvh, jnp.asarray(o[i]), jnp.asarray(d[i]), jnp.float32(np.inf))
        assert int(tri) == int(ref.triangle[i])
        # A scalar program may contract multiply-adds differently from the vector one.
        np.testing.assert_allclose(float(t), float(ref.t[i]), rtol=1e-6)


def test_no_retrace_per_call(built, rays):
    _, bvh = built["sphere"]
    o, d = rays
    cast_rays(bvh, o, d, backend="jax", chunk_size=256)
    before = raycast._cast_jit._cache_size()
    for r in (1.0, 2.0, np.inf):
        cast_rays(bvh, o + np.float32(r), d, r, backend="jax", chunk_size=256)
    assert raycast._cast_jit._cache_size() == before


def test_bvh_structure(built):
    mesh, bvh = built["heightfield"]
    w = bvh.width
    ids = np.asarray(bvh.tri_ids)
    np.testing.assert_array_equal(np.sort(ids[ids >= 0]), np.arange(len(mesh.faces)))
    np.testing.assert_array_equal(raycast.bvh_triangles(bvh), mesh.triangles.astype(np.float32))
    nodes, child = np.asarray(bvh.nodes), np.asarray(bvh.child)
    assert bvh.depth >= 2 and child[0] >= 0

    def bounds(k):
        if child[k] < 0:  # leaf: the box of its real triangles
            slots = (-1 - child[k]) * w + np.arange(w)
            v = nodes[k][ids[slots] >= 0].reshape(-1, 3)
            return v.min(0), v.max(0)
        return None

    # Every inner node's recorded child box contains the child's content.
    for k in np.nonzero(child >= 0)[0]:
        for j in range(w):
            c = child[k] + j
            lo, hi = nodes[k, j, :3], nodes[k, j, 3:6]
            if c >= len(child) or not np.all(lo <= hi):
                continue
            if child[c] < 0:
                blo, bhi = bounds(c)
            else:
                rows = nodes[c][nodes[c][:, 0] <= nodes[c][:, 3]]
                blo, bhi = rows[:, :3].min(0), rows[:, 3:6].max(0)
            assert np.all(lo <= blo) and np.all(hi >= bhi)
