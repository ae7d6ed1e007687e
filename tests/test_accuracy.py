"""Accuracy metrics against brute-force references."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax.localization import accuracy
from skylight_jax.sensing.sensors import make_pose


def _dilate_loop(mask):
    out = np.zeros_like(mask)
    nx, ny, nz = mask.shape
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        out[i, j, k] = mask[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2, max(k - 1, 0):k + 2].any()
    return out


def test_dilate_and_false_occupied_match_loops():
    rng = np.random.default_rng(0)
    truth = rng.uniform(size=(9, 7, 6)) < 0.05
    np.testing.assert_array_equal(np.asarray(accuracy.dilate(truth)), _dilate_loop(truth))
    model = rng.integers(0, 3, size=truth.shape).astype(np.uint8)
    near = _dilate_loop(truth)
    occ = model == 2
    want = (occ & ~near).sum() / occ.sum()
    assert abs(accuracy.false_occupied_rate(model, truth) - want) < 1e-6
    assert accuracy.false_occupied_rate(np.zeros_like(model), truth) == 0.0
    # The truth itself, and the truth shifted by one voxel, are not false.
    m = np.where(truth, 2, 1).astype(np.uint8)
    assert accuracy.false_occupied_rate(m, truth) == 0.0
    one = np.ones_like(m)
    one[1:] = m[:-1]
    assert accuracy.false_occupied_rate(one, truth) == 0.0
    two = np.ones_like(m)
    two[2:] = m[:-2]
    want2 = ((two == 2) & ~near).sum() / (two == 2).sum()
    assert want2 > 0 and abs(accuracy.false_occupied_rate(two, truth) - want2) < 1e-6
    with pytest.raises(ValueError, match="same 3-D shape"):
        accuracy.false_occupied_rate(model, truth[:-1])


def _dist_reference(p, a, b, c):
    """Plane distance if the projection falls inside, else the nearest edge (numpy loop)."""
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n)

    def seg(u, v):
        t = np.clip(np.dot(p - u, v - u) / np.dot(v - u, v - u), 0, 1)
        return np.linalg.norm(p - (u + t * (v - u)))

    edges = min(seg(a, b), seg(b, c), seg(c, a))
    if nn == 0:
        return edges
    n = n / nn
    q = p - np.dot(p - a, n) * n
    inside = all(np.dot(np.cross(v - u, q - u), n) >= 0 for u, v in ((a, b), (b, c), (c, a)))
    return abs(np.dot(p - a, n)) if inside else edges


def test_point_triangle_distance_matches_reference():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(400, 3, 3))
    tri[:5, 2] = tri[:5, 0] + 0.5 * (tri[:5, 1] - tri[:5, 0])  # degenerate (collinear)
    p = rng.normal(size=(400, 3)) * 2
    got = np.asarray(jax.jit(accuracy.point_triangle_distance)(
        jnp.asarray(p), jnp.asarray(tri[:, 0]), jnp.asarray(tri[:, 1]), jnp.asarray(tri[:, 2])))
    want = np.array([_dist_reference(p[i], *tri[i]) for i in range(400)])
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_surface_error_exact_on_a_plane_and_a_sphere():
    plane = trimesh.creation.box(extents=(40.0, 40.0, 2.0))
    plane.apply_translation((0, 0, -1.0))  # top face at z = 0
    rng = np.random.default_rng(2)
    h = rng.uniform(0, 0.8, 5000)
    pts = np.c_[rng.uniform(-15, 15, (5000, 2)), h]
    err = accuracy.surface_error(pts, plane.vertices, plane.faces, max_dist=1.0)
    assert abs(err.mean - h.mean()) < 1e-4
    assert abs(err.p95 - np.percentile(h, 95)) < 1e-4
    assert err.beyond == 0.0 and err.n == 5000
    # Beyond max_dist: counted as max_dist and reported.
    far = np.c_[pts[:10, :2], np.full(10, 5.0)]
    e2 = accuracy.surface_error(np.r_[pts, far], plane.vertices, plane.faces, max_dist=1.0)
    assert abs(e2.beyond - 10 / 5010) < 1e-9 and e2.max == 1.0
    # A sphere against brute force over every triangle.
    sph = trimesh.creation.icosphere(subdivisions=2)
    q = rng.normal(size=(300, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * rng.uniform(0.5, 1.5, (300, 1))
    tri = sph.triangles
    brute = np.asarray(jax.vmap(lambda x: jnp.min(accuracy.point_triangle_distance(
        x, tri[:, 0], tri[:, 1], tri[:, 2])))(jnp.asarray(q)))
    e3 = accuracy.surface_error(q, sph.vertices, sph.faces, max_dist=0.6)
    assert abs(e3.mean - brute.mean()) < 1e-5 and abs(e3.max - brute.max()) < 1e-5
    valid = np.zeros(300, bool)
    valid[:100] = True
    e4 = accuracy.surface_error(q, sph.vertices, sph.faces, valid=valid, max_dist=0.6)
    assert abs(e4.mean - brute[:100].mean()) < 1e-5 and e4.n == 100
    with pytest.raises(ValueError, match="no valid points"):
        accuracy.surface_error(q, sph.vertices, sph.faces, valid=np.zeros(300, bool))
    with pytest.raises(ValueError, match="max_dist"):
        accuracy.surface_error(q, sph.vertices, sph.faces, max_dist=0.0)


def test_pose_error_stats():
    rng = np.random.default_rng(3)
    tp = rng.normal(size=(50, 3)) * 10
    d = rng.normal(size=(50, 3))
    true = make_pose(tp, np.zeros(50), np.zeros(50))
    est = make_pose(tp + d, np.full(50, 2.0), np.zeros(50))
    s = accuracy.pose_error_stats(true, est)
    e = np.linalg.norm(d, axis=1)
    assert abs(s.pos_mean - e.mean()) < 1e-4 and abs(s.pos_max - e.max()) < 1e-4
    assert abs(s.pos_rms - np.sqrt((e ** 2).mean())) < 1e-4
    assert abs(s.pos_final - e[-1]) < 1e-4 and s.n == 50
    assert abs(s.horiz_mean - np.linalg.norm(d[:, :2], axis=1).mean()) < 1e-4
    assert abs(s.heading_mean_deg - 2.0) < 1e-4
    # Heading differences wrap: 359 deg vs 1 deg is 2 deg apart.
    a = make_pose(tp[:2], [359.0, -179.0], [0.0, 0.0])
    b = make_pose(tp[:2], [1.0, 179.0], [0.0, 0.0])
    assert abs(accuracy.pose_error_stats(a, b).heading_mean_deg - 2.0) < 1e-3
    bare = accuracy.pose_error_stats(tp, tp + d)
    assert np.isnan(bare.heading_mean_deg) and abs(bare.pos_mean - e.mean()) < 1e-9
    with pytest.raises(ValueError, match="same"):
        accuracy.pose_error_stats(tp, tp[:-1])
