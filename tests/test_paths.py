"""Keep-out paths against an independent visibility-graph shortest path and geometry checks."""

import heapq
import math

import jax
import numpy as np
import pytest

from skylight_jax.terrain import paths

CENTER = np.array([1.5, -2.0])
RADIUS = 10.0


def _segments_clear(p, q, c, r):
    """(n,) bool: whether segments p[i]-q[i] stay out of the open disk (numpy reference)."""
    d = q - p
    dd = np.sum(d * d, axis=1)
    s = np.clip(np.sum((c - p) * d, axis=1) / np.where(dd > 0, dd, 1), 0, 1)
    closest = p + s[:, None] * d
    return np.linalg.norm(closest - c, axis=1) >= r * (1 - 1e-9)


def _visibility_graph_length(a, b, c, r, n_poly=720):
    """Dijkstra over a polygon circumscribed about the disk: an upper bound that converges."""
    ang = (np.arange(n_poly) + 0.5) * 2 * np.pi / n_poly
    poly = c + (r / math.cos(math.pi / n_poly)) * np.stack([np.cos(ang), np.sin(ang)], 1)
    nodes = np.concatenate([a[None], b[None], poly])
    n = len(nodes)
    ii, jj = np.triu_indices(n, 1)
    ok = _segments_clear(nodes[ii], nodes[jj], c, r)
    adj = [[] for _ in range(n)]
    for i, j in zip(ii[ok], jj[ok], strict=True):
        w = float(np.linalg.norm(nodes[i] - nodes[j]))
        adj[i].append((j, w))
        adj[j].append((i, w))
    dist = np.full(n, np.inf)
    dist[0] = 0
    heap = [(0.0, 0)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if u == 1:
            return d
        for v, w in adj[u]:
            if d + w < dist[v]:
                dist[v] = d + w
                heapq.heappush(heap, (d + w, v))
    return dist[1]


def _random_outside(rng, n, rmin, rmax, ang=None):
    ang = rng.uniform(0, 2 * np.pi, n) if ang is None else ang
    rad = rng.uniform(rmin, rmax, n)
    return CENTER + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)


def test_keepout_radius_and_validation():
    assert paths.keepout_radius(30.0, 7.5) == 37.5
    with pytest.raises(ValueError, match="keepout_width"):
        paths.keepout_radius(30.0, -1.0)


def test_straight_when_clear():
    a, b = np.array([-20.0, 15.0]), np.array([20.0, 15.0])  # passes above the disk
    assert float(paths.path_length(a, b, CENTER, RADIUS)) == pytest.approx(40.0, rel=1e-6)
    assert paths.path_polyline(a, b, CENTER, RADIUS).shape == (2, 2)


def test_diametric_detour_is_analytic():
    # From (-d, 0) to (d, 0) around a disk of radius r centred at the origin:
    # 2 sqrt(d^2 - r^2) + r (pi - 2 arccos(r / d)).
    d, r = 25.0, 10.0
    a, b = np.array([-d, 0.0]), np.array([d, 0.0])
    expected = 2 * math.sqrt(d * d - r * r) + r * (math.pi - 2 * math.acos(r / d))
    got = float(paths.path_length(a, b, np.zeros(2), r))
    assert got == pytest.approx(expected, rel=1e-6)


def test_matches_visibility_graph_reference():
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 2 * np.pi, 12)
    a = _random_outside(rng, 12, RADIUS * 1.01, 40, ang)
    # Half the goals roughly opposite the starts, so that many segments cross the disk.
    ang_b = ang + np.pi + rng.uniform(-1, 1, 12) * np.where(np.arange(12) % 2, 1.0, 3.0)
    b = _random_outside(rng, 12, RADIUS * 1.01, 40, ang_b)
    lengths = jax.vmap(paths.path_length, in_axes=(0, 0, None, None))
    got = np.asarray(lengths(a, b, CENTER, RADIUS))
    crossed = 0
    for i in range(len(a)):
        ref = _visibility_graph_length(a[i], b[i], CENTER, RADIUS)
        crossed += bool(paths.segment_hits_disk(a[i], b[i], CENTER, RADIUS))
        assert ref >= got[i] * (1 - 1e-5)  # the polygon route is an upper bound
        assert got[i] == pytest.approx(ref, rel=1e-4)
    assert crossed >= 3  # the sample exercises the detour branch


def test_polyline_never_enters_disk_and_has_the_analytic_length():
    rng = np.random.default_rng(1)
    a = _random_outside(rng, 30, RADIUS, 50)
    b = _random_outside(rng, 30, RADIUS, 50)
    for p, q in zip(a, b, strict=True):
        poly = paths.path_polyline(p, q, CENTER, RADIUS, arc_step_m=0.05)
        np.testing.assert_allclose(poly[0], p)
        np.testing.assert_allclose(poly[-1], q)
        assert np.all(_segments_clear(poly[:-1], poly[1:], CENTER, RADIUS * (1 - 1e-6)))
        exact = float(paths.path_length(p, q, CENTER, RADIUS))
        assert paths.polyline_length(poly) == pytest.approx(exact, rel=2e-4)


def test_pairwise_is_symmetric_and_matches_single_calls():
    rng = np.random.default_rng(2)
    pts = _random_outside(rng, 7, RADIUS * 1.05, 30)
    mat = np.asarray(paths.pairwise_path_lengths(pts, CENTER, RADIUS))
    np.testing.assert_allclose(mat, mat.T, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.diag(mat), 0, atol=1e-5)
    # The host (numpy float64) and jax (float32) evaluations agree.
    jmat = np.asarray(paths.pairwise_path_lengths(jax.numpy.asarray(pts), CENTER, RADIUS))
    assert isinstance(mat, np.ndarray) and mat.dtype == np.float64
    np.testing.assert_allclose(jmat, mat, rtol=1e-5, atol=1e-4)
    for i in range(len(pts)):
        for j in range(len(pts)):
            single = float(paths.path_length(pts[i], pts[j], CENTER, RADIUS))
            assert mat[i, j] == pytest.approx(single, rel=1e-6, abs=1e-5)


def test_route_length_equals_sum_of_legs_and_polyline():
    wp = np.array([[-30.0, 0.0], [30.0, 1.0], [0.0, 25.0], [0.0, -25.0]])
    legs = sum(
        float(paths.path_length(wp[i], wp[i + 1], CENTER, RADIUS)) for i in range(len(wp) - 1)
    )
    assert paths.route_length(wp, CENTER, RADIUS) == pytest.approx(legs, rel=1e-6)
    poly = paths.route_polyline(wp, CENTER, RADIUS, arc_step_m=0.05)
    assert paths.polyline_length(poly) == pytest.approx(legs, rel=2e-4)


def test_nearest_neighbour_order_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-10, 10, (9, 2))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    order = paths.nearest_neighbour_order(d, start=4)
    assert order[0] == 4 and sorted(order.tolist()) == list(range(9))
    for k in range(1, 9):  # each step goes to the closest point not yet visited
        rest = [i for i in range(9) if i not in order[:k]]
        assert order[k] == min(rest, key=lambda i: d[order[k - 1], i])
