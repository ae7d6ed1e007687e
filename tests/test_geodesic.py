"""Geodesic distances (geodesic.py) against an independent graph and scipy's Dijkstra, the
analytic keep-out detour of paths.py, path extraction, distance matrices, vmap and bad input
(the JAX kernel, and the scipy backend of the host wrappers against the same reference).

The reference graph is built here from the module doc's rule with plain loops over cells and
moves (nothing of geodesic.py is reused), so a kernel rewrite is checked against the graph's
definition, not against itself. Every map has the same shape (NX, NY), so each connectivity
compiles the kernel once for the whole file.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from skylight_jax.core.errors import ConfigError
from skylight_jax.terrain import geodesic, paths

NX, NY = 96, 64  # one shape for every map; large enough for a keep-out disk of 20 cells
CELL = 0.5  # metres, the paper's voxel size
RTOL = 1e-4  # the agreement with scipy
SOURCES = np.array([[5, 5], [20, 50], [88, 40]])
POCKET = (slice(70, 81), slice(10, 21))  # a closed ring of inf cells around 9 x 9 cells


# ----------------------------------------------------------------------------- reference


def _moves(connectivity):
    """The graph's moves from the doc: king moves, plus knight moves with 16."""
    king = [(p, q) for p in (-1, 0, 1) for q in (-1, 0, 1) if (p, q) != (0, 0)]
    knight = [(p, q) for p in (-2, -1, 1, 2) for q in (-2, -1, 1, 2) if abs(p) != abs(q)]
    return king if connectivity == 8 else king + knight


def _crossed(p, q):
    """Offsets from the start of the cells the move (p, q) crosses (the doc's rule)."""
    if abs(p) == 1 and abs(q) == 1:  # diagonal: its two side cells
        return [(p, 0), (0, q)]
    if abs(p) == 1 and abs(q) == 2:
        return [(0, q // 2), (p, q // 2)]
    if abs(p) == 2 and abs(q) == 1:
        return [(p // 2, 0), (p // 2, q)]
    return []


def _finite(cost, i, j):
    return 0 <= i < cost.shape[0] and 0 <= j < cost.shape[1] and math.isfinite(cost[i, j])


def _reference_edges(cost, cell, connectivity):
    """{(a, b): weight} over node ids i * ny + j, float64, by loops over cells and moves."""
    nx, ny = cost.shape
    edges = {}
    for i in range(nx):
        for j in range(ny):
            if not math.isfinite(cost[i, j]):
                continue
            for p, q in _moves(connectivity):
                bi, bj = i + p, j + q
                if not _finite(cost, bi, bj):
                    continue
                if not all(_finite(cost, i + si, j + sj) for si, sj in _crossed(p, q)):
                    continue
                w = math.hypot(p, q) * cell * (float(cost[i, j]) + float(cost[bi, bj])) / 2
                edges[(i * ny + j, bi * ny + bj)] = w
    return edges


def _reference_graph(edges, n):
    keys = np.array(list(edges), np.int64).reshape(-1, 2)
    vals = np.array(list(edges.values()), np.float64)
    return sparse.csr_matrix((vals, (keys[:, 0], keys[:, 1])), shape=(n, n))


def _dijkstra(graph, cells, ny):
    """Multi-source shortest distances (nx * ny,), scipy on the given graph."""
    idx = [int(i) * ny + int(j) for i, j in cells]
    return csgraph.dijkstra(graph, directed=True, indices=idx, min_only=True)


def _assert_close(ours, ref, rtol=RTOL):
    ours = np.asarray(ours, np.float64)
    assert np.array_equal(np.isinf(ours), np.isinf(ref)), "reachable sets differ"
    fin = np.isfinite(ref)
    err = np.abs(ours[fin] - ref[fin]) / np.maximum(ref[fin], 1e-12)
    assert err.max() <= rtol, f"max relative error {err.max():.3g} > {rtol}"


# ----------------------------------------------------------------------------- maps


def _random_map(seed):
    """Costs in [1, 3], 15 % inf obstacles, a wall at i = 30 with a 4-cell gap, a closed
    pocket (ring of inf, obstacle-free inside), the sources and their neighbours free."""
    rng = np.random.default_rng(seed)
    cost = rng.uniform(1.0, 3.0, (NX, NY))
    cost[rng.random((NX, NY)) < 0.15] = np.inf
    cost[30, :] = np.inf
    cost[30, 40:44] = 1.0
    ring = np.zeros((NX, NY), bool)
    ring[POCKET] = True
    inner = np.zeros((NX, NY), bool)
    inner[71:80, 11:20] = True
    cost[inner] = rng.uniform(1.0, 3.0, inner.sum())
    cost[ring & ~inner] = np.inf
    for i, j in SOURCES:
        cost[i - 1:i + 2, j - 1:j + 2] = 1.0
    return cost.astype(np.float32)


@pytest.fixture(scope="module")
def rmap():
    return _random_map(0)


@pytest.fixture(scope="module", params=[8, 16])
def graph(request, rmap):
    """(connectivity, reference edges, reference csr) on the random map."""
    conn = request.param
    edges = _reference_edges(rmap.astype(np.float64), CELL, conn)
    return conn, edges, _reference_graph(edges, NX * NY)


# ----------------------------------------------------------------------------- (a) scipy


def test_edge_offsets():
    for conn in (8, 16):
        off = geodesic.edge_offsets(conn)
        assert off.shape == (conn, 2)
        assert set(map(tuple, off.tolist())) == set(_moves(conn))
        ang = np.mod(np.arctan2(off[:, 1], off[:, 0]), 2 * np.pi)
        assert ang[0] == 0 and np.all(np.diff(ang) > 0)  # counter-clockwise from +x


def test_to_csgraph_is_the_documented_graph(graph, rmap):
    conn, _, ref = graph
    ours = geodesic.to_csgraph(rmap, cell=CELL, connectivity=conn)
    assert ours.shape == ref.shape == (NX * NY, NX * NY)
    assert ((ours != 0) != (ref != 0)).nnz == 0, "edge sets differ"
    rel = abs(ours - ref).max() / ref.max()
    assert rel < 1e-6  # float32 weights against float64
    # the side-cell rule removed edges: a free-for-all graph would have more
    assert ref.nnz < sum(1 for i, j in np.argwhere(np.isfinite(rmap)) for p, q in _moves(conn)
                         if _finite(rmap, i + p, j + q))


def test_field_matches_scipy_dijkstra(graph, rmap):
    conn, _, ref_graph = graph
    ref = _dijkstra(ref_graph, SOURCES, NY).reshape(NX, NY)
    ours = np.asarray(geodesic.distance_field(rmap, SOURCES, cell=CELL, connectivity=conn))
    assert ours.shape == (NX, NY) and ours.dtype == np.float32
    _assert_close(ours, ref)
    assert np.all(ours[tuple(SOURCES.T)] == 0)
    # the map exercises what it should: the pocket and cells shut in by obstacles are
    # unreachable although passable
    assert np.all(np.isinf(ours[71:80, 11:20]))
    assert (np.isinf(ours) & np.isfinite(rmap)).sum() > 81
    # one source on its own, given as initial distances (floating sources)
    init = np.full((NX, NY), np.inf, np.float32)
    init[tuple(SOURCES[1])] = 0.0
    single = np.asarray(geodesic.distance_field(rmap, init, cell=CELL, connectivity=conn))
    _assert_close(single, _dijkstra(ref_graph, SOURCES[1:2], NY).reshape(NX, NY))


def test_scipy_backend_and_limit(graph, rmap):
    conn, _, ref_graph = graph
    ref = _dijkstra(ref_graph, SOURCES, NY).reshape(NX, NY)
    sp = geodesic.distance_field(rmap, SOURCES, cell=CELL, connectivity=conn, backend="scipy")
    _assert_close(sp, ref)
    lim = 20.0
    for backend in ("jax", "scipy"):
        d = np.asarray(geodesic.distance_field(rmap, SOURCES, cell=CELL, connectivity=conn,
                                               backend=backend, limit=lim))
        _assert_close(d, np.where(ref <= lim, ref, np.inf))
    cells = np.concatenate([SOURCES, [[72, 12], [78, 18]]])
    idx = cells[:, 0] * NY + cells[:, 1]
    dm = geodesic.distance_matrix(rmap, cells, cell=CELL, connectivity=conn, backend="scipy")
    _assert_close(dm, csgraph.dijkstra(ref_graph, directed=True, indices=idx)[:, idx])
    with pytest.raises(ConfigError, match="backend"):
        geodesic.distance_field(rmap, SOURCES, cell=CELL, backend="fmm")
    with pytest.raises(ConfigError, match="limit"):
        geodesic.distance_field(rmap, SOURCES, cell=CELL, limit=0.0)


# ----------------------------------------------------------------------------- (b) keep-out

DISK_C = np.array([48, 32])  # cells
DISK_R = 20  # cells: 10 m at 0.5 m


def _disk_map():
    ij = np.stack(np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij"), -1)
    inside = np.hypot(ij[..., 0] - DISK_C[0], ij[..., 1] - DISK_C[1]) < DISK_R
    return np.where(inside, np.inf, 1.0).astype(np.float32)


def _disk_errors(conn):
    """Relative errors of the graph distance against the tangent-arc-tangent length for
    pairs on opposite sides of the disk, 8 directions over a half turn."""
    cost = _disk_map()
    center, radius = DISK_C * CELL, DISK_R * CELL
    rx, ry = NX // 2 - 3, NY // 2 - 3
    errs = []
    for t in np.linspace(0.0, np.pi, 8, endpoint=False):
        off = np.array([rx * math.cos(t), ry * math.sin(t)])
        a = np.round(DISK_C + off).astype(int)
        b = np.round(DISK_C - off).astype(int)
        d = np.asarray(geodesic.distance_field(cost, a[None], cell=CELL, connectivity=conn))
        exact = float(paths.path_length(a * CELL, b * CELL, center.astype(float), radius))
        assert exact > np.linalg.norm((a - b) * CELL) + 1.0  # a real detour
        errs.append(float(d[tuple(b)]) / exact - 1.0)
    return np.array(errs)


def test_keepout_disk_matches_the_analytic_detour():
    e16, e8 = _disk_errors(16), _disk_errors(8)
    # R = 20 cells: measured max 2.9 % (16) and 7.7 % (8) when this test was written
    print(f"\nkeep-out disk R = {DISK_R} cells, relative error of the graph distance: "
          f"16-conn max {e16.max():.4f} mean {e16.mean():.4f}; "
          f"8-conn max {e8.max():.4f} mean {e8.mean():.4f}")
    assert np.all(np.abs(e16) < 0.03), e16
    assert np.all(np.abs(e8) < 0.085), e8
    assert e16.mean() < e8.mean()
    # paths through cell centres outside the disk are longer than the continuous detour,
    # up to chords that cut a little inside the circle
    assert e16.min() > -0.005 and e8.min() > -0.005


# ----------------------------------------------------------------------------- (c) paths


def test_extract_path(graph, rmap):
    conn, edges, _ = graph
    dist = np.asarray(geodesic.distance_field(rmap, SOURCES, cell=CELL, connectivity=conn))
    src = set(map(tuple, SOURCES.tolist()))
    rng = np.random.default_rng(1)
    reach = np.argwhere(np.isfinite(dist) & (dist > 0))
    far = np.unravel_index(np.argmax(np.where(np.isfinite(dist), dist, -1)), dist.shape)
    goals = [tuple(map(int, far))] + [tuple(g) for g in reach[rng.choice(len(reach), 7)]]
    for goal in goals:
        assert np.isfinite(dist[goal])
        path = geodesic.extract_path(dist, rmap, goal, cell=CELL, connectivity=conn)
        assert path.ndim == 2 and path.shape[1] == 2
        assert tuple(path[0]) == goal and tuple(path[-1]) in src
        assert np.all(np.isfinite(rmap[path[:, 0], path[:, 1]]))
        total = 0.0
        for a, b in zip(path[:-1], path[1:], strict=True):
            key = (int(a[0]) * NY + int(a[1]), int(b[0]) * NY + int(b[1]))
            assert key in edges, f"{tuple(a)} -> {tuple(b)} is not an edge of the graph"
            total += edges[key]
        pc = geodesic.path_cost(path, rmap, cell=CELL)
        assert pc == pytest.approx(float(dist[goal]), rel=RTOL)
        assert total == pytest.approx(float(dist[goal]), rel=RTOL)
    assert geodesic.extract_path(dist, rmap, SOURCES[0], cell=CELL,
                                 connectivity=conn).tolist() == [SOURCES[0].tolist()]
    with pytest.raises(ValueError):
        geodesic.extract_path(dist, rmap, (75, 15), cell=CELL, connectivity=conn)  # pocket


def test_path_cost_of_blocked_and_invalid_moves(rmap):
    cost = np.ones((NX, NY), np.float32)
    cost[1, 0] = cost[0, 1] = np.inf
    assert geodesic.path_cost([[0, 0], [1, 1]], cost, cell=CELL) == math.inf  # corner cut
    assert geodesic.path_cost([[2, 2], [3, 4]], cost, cell=CELL) == pytest.approx(
        math.sqrt(5) * CELL)
    with pytest.raises(ValueError):
        geodesic.path_cost([[2, 2], [5, 2]], cost, cell=CELL)


# ----------------------------------------------------------------------------- (d) inf


def _walled_map():
    """Flat ground, a one-cell diagonal wall i + j = 30 (its cells touch only at corners) that
    cuts off the corner i + j < 30, and the closed pocket."""
    cost = np.ones((NX, NY), np.float32)
    for i in range(31):
        cost[i, 30 - i] = np.inf
    cost[POCKET] = np.inf
    cost[71:80, 11:20] = 1.0
    return cost


@pytest.mark.parametrize("conn", [8, 16])
def test_unreachable_and_impassable_are_inf(conn):
    cost = _walled_map()
    src = np.array([[60, 40]])
    d = np.asarray(geodesic.distance_field(cost, src, cell=CELL, connectivity=conn))
    ii, jj = np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij")
    corner = ii + jj < 30
    assert np.all(np.isinf(d[corner])), "the field leaked through the corners of the wall"
    assert np.all(np.isinf(d[71:80, 11:20]))
    assert np.all(np.isinf(d[~np.isfinite(cost)]))
    rest = np.isfinite(cost) & ~corner
    rest[71:80, 11:20] = False
    assert np.all(np.isfinite(d[rest]))
    ref = _dijkstra(_reference_graph(_reference_edges(cost.astype(np.float64), CELL, conn),
                                     NX * NY), src, NY).reshape(NX, NY)
    _assert_close(d, ref)
    # an initial distance on an impassable cell is ignored: no source there
    init = np.full((NX, NY), np.inf, np.float32)
    init[60, 40] = 0.0
    init[10, 20] = 0.0  # on the wall
    init[70, 10] = 0.0  # on the pocket's ring
    dj = np.asarray(geodesic.distance_field_jit(cost, init, cell=CELL, connectivity=conn))
    np.testing.assert_allclose(dj, d, rtol=1e-6)


# ----------------------------------------------------------------------------- (e) matrix


def test_distance_matrix(rmap):
    # 8 neighbours: the kernel of that connectivity compiles faster (16 is checked above)
    ref_graph = _reference_graph(_reference_edges(rmap.astype(np.float64), CELL, 8), NX * NY)
    from_first = _dijkstra(ref_graph, SOURCES[:1], NY).reshape(NX, NY)
    rng = np.random.default_rng(2)
    main = np.argwhere(np.isfinite(from_first))
    cells = np.concatenate([SOURCES, main[rng.choice(len(main), 7, replace=False)],
                            [[72, 12], [78, 18]]])  # the last two in the pocket
    n = len(cells)
    d = geodesic.distance_matrix(rmap, cells, cell=CELL, connectivity=8, batch=5)  # 5+5+2
    assert d.shape == (n, n) and d.dtype == np.float32
    assert np.array_equal(d, d.T)
    assert np.all(np.diag(d) == 0)
    pocket = np.zeros(n, bool)
    pocket[-2:] = True
    assert np.all(np.isinf(d[np.ix_(pocket, ~pocket)]))
    assert np.all(np.isfinite(d[np.ix_(~pocket, ~pocket)]))
    assert np.isfinite(d[-1, -2])
    idx = cells[:, 0] * NY + cells[:, 1]
    ref = csgraph.dijkstra(ref_graph, directed=True, indices=idx)[:, idx]
    _assert_close(d, ref)
    fields = np.stack([np.asarray(geodesic.distance_field(rmap, c[None], cell=CELL,
                                                          connectivity=8))
                       for c in cells])
    sampled = fields[:, cells[:, 0], cells[:, 1]]
    np.testing.assert_allclose(d, np.minimum(sampled, sampled.T), rtol=1e-6)


# ----------------------------------------------------------------------------- (f) vmap

_VMAP_FIELD = jax.jit(jax.vmap(
    lambda c, i: geodesic.distance_field_jit(c, i, cell=CELL, connectivity=8)))


def test_vmap_over_costs_equals_loop():
    costs = np.stack([_random_map(s) for s in (3, 4, 5)] + [_walled_map()])
    inits = np.full(costs.shape, np.inf, np.float32)
    for b, (i, j) in enumerate([(5, 5), (20, 50), (88, 40), (60, 40)]):
        inits[b, i, j] = 0.0
    batched = np.asarray(_VMAP_FIELD(costs, inits))
    for b in range(len(costs)):
        one = np.asarray(geodesic.distance_field_jit(costs[b], inits[b], cell=CELL,
                                                     connectivity=8))
        assert np.array_equal(np.isinf(batched[b]), np.isinf(one))
        np.testing.assert_allclose(batched[b], one, rtol=1e-6)
    assert not np.allclose(batched[0], batched[1])


# ----------------------------------------------------------------------------- (g) bad input


def test_bad_input_raises_config_error(rmap):
    ok = np.ones((NX, NY), np.float32)
    src = np.array([[1, 1]])
    nan = ok.copy()
    nan[3, 3] = np.nan
    zero = ok.copy()
    zero[3, 3] = 0.0
    neg = ok.copy()
    neg[3, 3] = -1.0
    cases = [
        (nan, src, CELL, 16, "NaN"),
        (zero, src, CELL, 16, "> 0"),
        (neg, src, CELL, 16, "> 0"),
        (rmap, np.array([[30, 0]]), CELL, 16, "impassable"),
        (ok, np.array([[-1, 0]]), CELL, 16, "map"),
        (ok, np.array([[NX, 0]]), CELL, 16, "map"),
        (ok, np.array([[0, NY]]), CELL, 16, "map"),
        (ok, src, CELL, 4, "connectivity"),
        (ok, src, 0.0, 16, "cell"),
        (ok, src, -0.5, 16, "cell"),
        (ok, src, math.nan, 16, "cell"),
        (ok, np.array([[1.0, 1.0]]), CELL, 16, "sources"),  # float cells: not initial distances
        (ok, np.zeros((1, 2, 2), np.int64), CELL, 16, "sources"),
    ]
    for cost, s, cell, conn, match in cases:
        with pytest.raises(ConfigError, match=match):
            geodesic.distance_field(cost, s, cell=cell, connectivity=conn)
    with pytest.raises(ConfigError, match="sources"):
        geodesic.distance_field(ok, np.full((NX, NY), -1.0, np.float32), cell=CELL)
    with pytest.raises(ConfigError, match="connectivity"):
        geodesic.edge_offsets(4)
    with pytest.raises(ConfigError, match="connectivity"):
        geodesic.to_csgraph(ok, cell=CELL, connectivity=4)
    with pytest.raises(ConfigError, match="NaN"):
        geodesic.to_csgraph(nan, cell=CELL, connectivity=8)
    with pytest.raises(ConfigError, match="cells"):
        geodesic.distance_matrix(rmap, np.array([[1, 1], [30, 0]]), cell=CELL)
    with pytest.raises(ConfigError, match="cell"):
        geodesic.distance_matrix(ok, src, cell=0.0)
    with pytest.raises(ConfigError, match="batch"):
        geodesic.distance_matrix(ok, src, cell=CELL, batch=0)
