"""Geodesic distances on a rover cost map: distance fields, paths and distance matrices.

The cost map is a (nx, ny) float array of metres driven per metre of ground (>= the
horizontal distance: 1 on easy ground, more on slopes), ``+inf`` where the rover may not go;
cell [i, j] is centred at x = x0 + i * cell, y = y0 + j * cell (`hazards` builds it).

The graph. Nodes are the cells of finite cost (node index ``i * ny + j``; impassable cells are
isolated nodes without edges). From a cell a there is an edge to b = a + (p, q) for each offset
of `edge_offsets` (8: the king moves; 16: those and the knight moves (+-1, +-2), (+-2, +-1)),
with weight ``|(p, q)| * cell * (cost[a] + cost[b]) / 2`` (the trapezoid rule along the
segment), when both ends are finite and the cells the segment crosses are finite:

* a diagonal (p, q), |p| = |q| = 1, crosses (touches) its two side cells a + (p, 0) and
  a + (0, q): no corner cutting between two hazards;
* a knight move with |q| = 2 |p| = 2 crosses a + (0, q/2) and a + (p, q/2), one with
  |p| = 2 |q| = 2 crosses a + (p/2, 0) and a + (p/2, q) (for (1, 2) from (0, 0): cells (0, 1)
  and (1, 1), those the centre-to-centre segment passes through).

The rule is symmetric (from b with the opposite offset it names the same cells), so the graph is
undirected: w(a, b) == w(b, a). `to_csgraph` builds exactly this graph for scipy. With 16
neighbours the graph's paths are within 1 - cos(atan(1/2) / 2) ~ 2.7 % of the Euclidean length
in the worst direction (8 neighbours: 1 - cos(pi / 8) ~ 7.6 %); on the keep-out disk the
measured errors are in docs/BENCHMARKS.md.

The kernel (`distance_field_jit`) is an exact label-correcting solver that runs to a fixed
point: Gauss-Seidel passes, one per edge direction, each of which solves every straight line
of that direction at once. Along a line the shortest path recurrence
``d[t] = min(d[t], d[t-1] + w[t])`` is a min-plus prefix scan; it is done by log-doubling
(Hillis-Steele): at level k every cell takes ``min(d, d shifted by 2^k steps + W_k)``, where
W_k, the summed weight of the 2^k edges ending at a cell, depends only on the cost map and is
computed once per call. So a pass is ~8 whole-map shift-add-min operations (fused, the same on
CPU and GPU, and vmappable), only additions of non-negative numbers (no float cancellation) and
inf propagates as "blocked". One sweep visits the directions counter-clockwise, the next
clockwise, so a path that keeps turning the same way round an obstacle is solved in one sweep;
the loop stops when a sweep changes nothing, which is the exact shortest-path fixed point of
the graph (Bellman's equations hold at every cell).

Measured (docs/BENCHMARKS.md, experiments/bench_paths.py): on the 251 x 200 mission map at
0.5 m, 44 % impassable with hundreds of rock hazards, the kernel needs 12-20 sweeps and takes
~0.3 s on a 2-core CPU, where scipy's Dijkstra on the same graph takes ~5 ms. So the host
wrappers take a ``backend``: "jax" (this kernel; jittable, vmappable, device-resident) or
"scipy" (Dijkstra on `to_csgraph`'s graph, identical distances to float rounding); the
pipeline passes None, which is the execution policy's choice (`runtime.Policy.geodesic`:
scipy on the CPU, the kernel on accelerators).

Host (numpy) helpers: `next_step`, `extract_path` (descend the field), `path_cost`,
`to_csgraph` (scipy graph, for tests and benchmarks). Jittable: `distance_field_jit`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from skylight_jax.core import checks, runtime
from skylight_jax.core.errors import ConfigError

__all__ = [
    "CONNECTIVITIES",
    "edge_offsets",
    "distance_field",
    "distance_field_jit",
    "distance_matrix",
    "next_step",
    "extract_path",
    "path_cost",
    "to_csgraph",
]

CONNECTIVITIES = (8, 16)

# Counter-clockwise from +x. The first half are the "line families" the kernel scans; the
# second half are their opposites.
_OFFSETS_16 = ((1, 0), (2, 1), (1, 1), (1, 2), (0, 1), (-1, 2), (-1, 1), (-2, 1),
               (-1, 0), (-2, -1), (-1, -1), (-1, -2), (0, -1), (1, -2), (1, -1), (2, -1))
_OFFSETS_8 = tuple(o for o in _OFFSETS_16 if max(abs(o[0]), abs(o[1])) == 1)
_ALL_MOVES = frozenset(_OFFSETS_16)


def _check_connectivity(connectivity, where="connectivity"):
    if isinstance(connectivity, bool) or connectivity not in CONNECTIVITIES:
        raise ConfigError(f"{where} must be one of 8, 16, got {connectivity!r}")
    return int(connectivity)


def edge_offsets(connectivity: int) -> np.ndarray:
    """The graph's moves, counter-clockwise from +x.

    connectivity: 8 (king moves) or 16 (king and knight moves).
    Returns (E, 2) int64 offsets (di, dj) in cells, E = connectivity.
    """
    c = _check_connectivity(connectivity)
    return np.array(_OFFSETS_8 if c == 8 else _OFFSETS_16, np.int64)


def _side_cells(p: int, q: int) -> tuple[tuple[int, int], ...]:
    """Offsets (from the edge's start) of the cells the move (p, q) crosses (see the doc)."""
    if abs(p) == 1 and abs(q) == 1:
        return ((p, 0), (0, q))
    if abs(q) == 2:
        return ((0, q // 2), (p, q // 2))
    if abs(p) == 2:
        return ((p // 2, 0), (p // 2, q))
    return ()


# ---------------------------------------------------------------------------------------
# The kernel


def _shift(x, di: int, dj: int, fill=jnp.inf):
    """y[i, j] = x[i - di, j - dj] (fill outside), over the last two axes."""
    nd = x.ndim
    cfg = [(0, 0, 0)] * (nd - 2) + [(di, -di, 0), (dj, -dj, 0)]
    return lax.pad(x, jnp.asarray(fill, x.dtype), cfg)


def _levels(shape, p: int, q: int) -> int:
    """Doubling levels that cover the longest line of direction (p, q) on the map."""
    nx, ny = shape
    steps = min((nx - 1) // abs(p) if p else 1 << 30, (ny - 1) // abs(q) if q else 1 << 30)
    return max(1, int(steps).bit_length())


def _edge_weights(cost, p: int, q: int, cell):
    """(nx, ny) weight of the edge from c - (p, q) to c (inf where there is none)."""
    prev = _shift(cost, p, q)
    w = (math.hypot(p, q) * cell * 0.5) * (cost + prev)
    for si, sj in _side_cells(p, q):
        side = _shift(cost, p - si, q - sj)  # cost at (c - (p, q)) + (si, sj)
        w = jnp.where(jnp.isfinite(side), w, jnp.inf)
    return w


def _window_weights(w, p: int, q: int, levels: int):
    """[W_0, ..., W_{L-1}]: W_k[c] = summed weight of the 2^k edges ending at c."""
    out = [w]
    for k in range(levels - 1):
        s = 1 << k
        out.append(out[-1] + _shift(out[-1], s * p, s * q))
    return out


def _relax(d, w, *, off):
    """min(d, d shifted by off + w): one doubling level of one direction."""
    return jnp.minimum(d, _shift(d, off[0], off[1]) + w)


def _steps(shape, connectivity: int):
    """The static schedule of one sweep pair: per step the family, level and direction.

    Returns (families, table, order): table rows (family, level, forward) index the stacked
    window weights; order (2 * S,) the rows visited by a counter-clockwise then a clockwise
    sweep (levels ascending inside every direction: the doubling needs that order).
    """
    families = _OFFSETS_16[:8] if connectivity == 16 else _OFFSETS_8[:4]
    table, by_dir = [], []
    for fwd in (True, False):
        for f, (p, q) in enumerate(families):
            rows = []
            for k in range(_levels(shape, p, q)):
                rows.append(len(table))
                table.append((f, k, fwd))
            by_dir.append(rows)
    ccw = [r for rows in by_dir for r in rows]
    cw = [r for rows in by_dir[::-1] for r in rows]
    return families, table, np.array(ccw + cw, np.int32)


def _solve(cost, init, cell, connectivity: int):
    """(field, sweep pairs run); see `distance_field_jit`."""
    cost = jnp.asarray(cost, jnp.float32)
    init = jnp.asarray(init, jnp.float32)
    cell = jnp.asarray(cell, jnp.float32)
    families, table, order = _steps(cost.shape, connectivity)
    windows = [_window_weights(_edge_weights(cost, p, q, cell), p, q, _levels(cost.shape, p, q))
               for p, q in families]
    wsteps, branches = [], []
    for f, k, fwd in table:
        p, q = families[f]
        s = 1 << k
        if fwd:  # the 2^k edges from c - s v to c
            wsteps.append(windows[f][k])
            off = (s * p, s * q)
        else:  # the same edges walked backwards, from c + s v to c
            wsteps.append(_shift(windows[f][k], -s * p, -s * q))
            off = (-s * p, -s * q)
        branches.append(functools.partial(_relax, off=off))
    wsteps = jnp.stack(wsteps)

    def step(d, r):
        # One branch per static shift: a loop over steps with a shift known at compile time
        # (an unrolled chain of ~240 whole-map steps compiles for minutes and runs slower).
        return lax.switch(r, branches, d, wsteps[r]), None

    def body(state):
        d, _, it = state
        new, _ = lax.scan(step, d, jnp.asarray(order))
        return new, jnp.any(new < d), it + 1

    def cond(state):
        _, changed, it = state
        return changed & (it < cost.size)  # the cap is never reached (see the module doc)

    d0 = jnp.where(jnp.isfinite(cost), init, jnp.inf)
    d, _, it = lax.while_loop(cond, body, (d0, jnp.array(True), jnp.array(0, jnp.int32)))
    return d, it


@functools.partial(runtime.jit, static_argnames=("connectivity",))
def distance_field_jit(cost, init, *, cell, connectivity: int):
    """Geodesic distance from sources over the cost map's graph (see the module doc).

    cost: (nx, ny) float, metres per metre, > 0 or +inf (impassable).
    init: (nx, ny) float32 initial distances, metres: 0 at the sources, +inf elsewhere (any
        non-negative values: a multi-source field with head starts). Values on impassable
        cells are ignored.
    cell: the cell size, metres (traced: a new cell size does not recompile).
    connectivity: 8 or 16 (static).
    Returns (nx, ny) float32 distance, metres; +inf where unreachable or impassable.
    Jittable and vmappable over cost and/or init. Inputs are not validated (see
    `distance_field`).
    """
    return _solve(cost, init, cell, connectivity)[0]


# ---------------------------------------------------------------------------------------
# Host wrappers


def _check_cell(cell) -> float:

    return checks.number("geodesic", "cell", cell, 0.0, lo_open=True, unit="metres")


def _check_cost(cost) -> np.ndarray:
    try:
        c = np.asarray(cost, np.float32)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"cost must be a 2-D float array (metres per metre), got {e}") from None
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
        raise ConfigError(f"cost must be a 2-D (nx, ny) array, got shape {c.shape}")
    if np.isnan(c).any():
        raise ConfigError(f"cost must not contain NaN, got {int(np.isnan(c).sum())} NaN cells")
    if not (c > 0).all():
        raise ConfigError(f"cost must be > 0 (metres per metre) or +inf, got min "
                          f"{float(c.min())!r}")
    return c


def _check_cells(cells, cost: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(cells)
    if a.ndim == 1 and a.shape[0] == 2:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1 or not np.issubdtype(a.dtype, np.integer):
        raise ConfigError(f"{name} must be a (k, 2) integer array of cell indices, "
                          f"got shape {a.shape} dtype {a.dtype}")
    a = a.astype(np.int64)
    nx, ny = cost.shape
    out = ~((a[:, 0] >= 0) & (a[:, 0] < nx) & (a[:, 1] >= 0) & (a[:, 1] < ny))
    if out.any():
        k = int(np.argmax(out))
        raise ConfigError(f"{name}[{k}] = {tuple(a[k].tolist())} must be a cell index in "
                          f"[0, {nx}) x [0, {ny}) (the map)")
    bad = ~np.isfinite(cost[a[:, 0], a[:, 1]])
    if bad.any():
        k = int(np.argmax(bad))
        raise ConfigError(f"{name}[{k}] = {tuple(a[k].tolist())} must be a passable cell, it "
                          f"lies on an impassable (inf cost) cell")
    return a


def _init_from(sources, cost: np.ndarray) -> np.ndarray:
    s = np.asarray(sources)
    if np.issubdtype(s.dtype, np.floating):
        if s.shape != cost.shape:
            raise ConfigError(f"sources as initial distances must have the cost's shape "
                              f"{cost.shape}, got {s.shape} (cell indices must be integers)")
        s = s.astype(np.float32)
        if np.isnan(s).any() or (s < 0).any():
            raise ConfigError("sources (initial distances) must be >= 0 or +inf, got NaN or "
                              "a negative value")
        if not np.isfinite(s[np.isfinite(cost)]).any():
            raise ConfigError("sources (initial distances) must be finite on at least one "
                              "passable cell")
        return s
    a = _check_cells(s, cost, "sources")
    init = np.full(cost.shape, np.inf, np.float32)
    init[a[:, 0], a[:, 1]] = 0.0
    return init


def _check_backend(backend) -> str:

    if backend is None:
        return runtime.policy().geodesic
    if backend not in runtime.GEODESIC_BACKENDS:
        raise ConfigError(f"backend must be one of {runtime.GEODESIC_BACKENDS} or None (the "
                          f"execution policy's), got {backend!r}")
    return backend


def distance_field(cost, sources, *, cell: float, connectivity: int = 16,
                   backend: str = "jax", limit: float | None = None) -> jax.Array | np.ndarray:
    """Geodesic distance field from sources over the cost map (host wrapper, validated).

    cost: (nx, ny) float, metres per metre, > 0 or +inf.
    sources: (k, 2) int cell indices (passable cells), or an (nx, ny) float array of initial
        distances (0 at the sources, inf elsewhere).
    cell: cell size, metres; connectivity: 8 or 16.
    backend: "jax" (`distance_field_jit`, a jax.Array), "scipy" (Dijkstra on `to_csgraph`'s
        graph, the same graph: a numpy array; initial distances other than 0 / inf need
        "jax"), or None: the execution policy's choice (`runtime.Policy.geodesic`).
    limit: metres or None; distances above it are returned as +inf (Dijkstra stops its search
        there, which makes short legs on a big map cheap; the JAX field is masked to match).
    Returns (nx, ny) float32 distance, metres, +inf where unreachable or impassable.
    Raises ConfigError on NaN / non-positive cost, a source outside the map or on an
    impassable cell, a bad connectivity, cell or backend.
    """
    connectivity = _check_connectivity(connectivity)
    cell = _check_cell(cell)
    backend = _check_backend(backend)
    c = _check_cost(cost)
    init = _init_from(sources, c)
    if limit is not None:
        limit = checks.number("geodesic", "limit", limit, 0.0, lo_open=True, unit="metres")
    if backend == "scipy":
        zero = (init == 0) & np.isfinite(c)
        if not np.all((init == 0) | np.isinf(init)):
            raise ConfigError("sources with head starts (initial distances other than 0 and "
                              "inf) need backend='jax'")
        d = _dijkstra(c, np.flatnonzero(zero), cell, connectivity,
                      limit=np.inf if limit is None else limit).min(axis=0)
        return d.reshape(c.shape).astype(np.float32)
    d = runtime.call(distance_field_jit, c, init, cell=cell, connectivity=connectivity)
    return d if limit is None else jnp.where(d <= limit, d, jnp.inf)


def default_batch() -> int:
    """Fields computed together by `distance_matrix` on the current backend (the execution
    policy's `geodesic_batch`)."""

    return runtime.policy().geodesic_batch


@functools.partial(runtime.jit, static_argnames=("connectivity",))
def _rows(cost, src, cells, cell, connectivity: int):
    """(b, n) distances from each src cell (b, 2) to every cell of cells (n, 2)."""
    def one(s):
        init = jnp.full(cost.shape, jnp.inf, jnp.float32).at[s[0], s[1]].set(0.0)
        d = distance_field_jit(cost, init, cell=cell, connectivity=connectivity)
        return d[cells[:, 0], cells[:, 1]]

    return jax.vmap(one)(src)


def distance_matrix(cost, cells, *, cell: float, connectivity: int = 16,
                    batch: int | None = None, backend: str = "jax") -> np.ndarray:
    """Geodesic distances between all pairs of cells.

    cost: (nx, ny) float, metres per metre; cells: (n, 2) int passable cell indices.
    batch: fields computed at once by one vmapped call (None: `default_batch()`, 16 on CPU);
        the last batch is padded, so every call has the same shape (one compile).
    backend: "jax", "scipy" (Dijkstra from every cell on the same graph) or None (the
        execution policy's), as in `distance_field`.
    Returns (n, n) float32, metres: row a is the field from cells[a] sampled at every
    cells[b]. The graph is undirected, so D and D.T agree up to float32 rounding of the sums;
    the result is symmetrised as min(D, D.T) (each entry the better of the two computed
    paths); the diagonal is 0, unreachable pairs are +inf.
    """
    connectivity = _check_connectivity(connectivity)
    cell = _check_cell(cell)
    backend = _check_backend(backend)
    c = _check_cost(cost)
    a = _check_cells(cells, c, "cells")
    if backend == "scipy":
        flat = a[:, 0] * c.shape[1] + a[:, 1]
        d = _dijkstra(c, flat, cell, connectivity)[:, flat].astype(np.float32)
        d = np.minimum(d, d.T)
        np.fill_diagonal(d, 0.0)
        return d
    if batch is None:
        batch = default_batch()
    elif isinstance(batch, bool) or not isinstance(batch, int | np.integer) or batch < 1:
        raise ConfigError(f"batch must be an integer >= 1 or None, got {batch!r}")
    n = a.shape[0]
    b = min(int(batch), n)
    cost_j = jnp.asarray(c)
    cells_j = jnp.asarray(a, jnp.int32)
    rows = []
    for s in range(0, n, b):
        src = a[s:s + b]
        if src.shape[0] < b:
            src = np.concatenate([src, np.repeat(src[-1:], b - src.shape[0], 0)])
        rows.append(runtime.call(_rows, cost_j, jnp.asarray(src, jnp.int32), cells_j, cell,
                                 connectivity))
    d = np.concatenate([np.asarray(r) for r in rows])[:n]
    d = np.minimum(d, d.T)
    np.fill_diagonal(d, 0.0)
    return d


def _edge_weight_host(cost: np.ndarray, a, p: int, q: int, cell: float) -> float:
    """Weight of the edge a -> a + (p, q) on the host (inf where the graph has no edge)."""
    nx, ny = cost.shape
    i, j = int(a[0]), int(a[1])
    bi, bj = i + p, j + q
    if not (0 <= bi < nx and 0 <= bj < ny):
        return math.inf
    for si, sj in _side_cells(p, q):
        if not math.isfinite(cost[i + si, j + sj]):
            return math.inf
    return math.hypot(p, q) * cell * 0.5 * (float(cost[i, j]) + float(cost[bi, bj]))


def next_step(dist, cost, ij, *, cell: float, connectivity: int = 16):
    """The neighbour of ij on a shortest path toward the field's source (host numpy).

    dist: (nx, ny) distance field (`distance_field`), metres; cost: its cost map; ij: (2,) int.
    Returns (i, j) of the neighbour n minimising w(ij, n) + dist[n], or None when ij is a
    source (dist[ij] is 0, or no neighbour explains its value: an initial distance).
    Raises ValueError when ij is outside the map, impassable or unreachable.
    """
    dist = np.asarray(dist)
    cost = np.asarray(cost)
    i, j = int(ij[0]), int(ij[1])
    nx, ny = cost.shape
    if not (0 <= i < nx and 0 <= j < ny) or not math.isfinite(float(dist[i, j])):
        raise ValueError(f"cell {(i, j)} is outside the map or unreachable in the field")
    here = float(dist[i, j])
    if here == 0.0:
        return None
    best, arg = math.inf, None
    for p, q in edge_offsets(connectivity).tolist():
        w = _edge_weight_host(cost, (i, j), p, q, cell)
        if math.isfinite(w):
            v = w + float(dist[i + p, j + q])
            if v < best:
                best, arg = v, (i + p, j + q)
    # float32 sums differ from the kernel's by a few ulps; a head start differs by >= one edge.
    if arg is None or best > here * (1.0 + 1e-5):
        return None
    return arg


def extract_path(dist, cost, goal_ij, *, cell: float, connectivity: int = 16) -> np.ndarray:
    """Shortest path from goal_ij back to the field's source, by descending the field.

    dist: (nx, ny) field (`distance_field`), metres; cost: (nx, ny) cost map it was computed
    on; goal_ij: (2,) int cell. Returns (k, 2) int64 cells, goal first, the source last; its
    `path_cost` equals dist[goal] (to float32 rounding). Raises ValueError if the goal is
    outside the map, impassable or unreachable.
    """
    dist = np.asarray(dist, np.float32)
    cost = np.asarray(cost, np.float32)
    cur = (int(goal_ij[0]), int(goal_ij[1]))
    nx, ny = cost.shape
    if not (0 <= cur[0] < nx and 0 <= cur[1] < ny):
        raise ValueError(f"goal_ij {cur} is outside the map [0, {nx}) x [0, {ny})")
    if not (math.isfinite(float(cost[cur])) and math.isfinite(float(dist[cur]))):
        raise ValueError(f"goal_ij {cur} is impassable or unreachable from the field's sources")
    path = [cur]
    for _ in range(cost.size):
        nxt = next_step(dist, cost, cur, cell=cell, connectivity=connectivity)
        if nxt is None:
            return np.array(path, np.int64)
        if not dist[nxt] < dist[cur]:  # cannot happen with cost > 0; guards a cycle
            raise RuntimeError(f"extract_path: the field does not decrease at {cur}")
        cur = nxt
        path.append(cur)
    raise RuntimeError("extract_path: no source reached after every cell was visited")


def path_cost(path_cells, cost, *, cell: float) -> float:
    """Summed edge weights of a cell path, metres (inf if a move is not an edge of the graph).

    path_cells: (k, 2) int cells; consecutive cells must differ by a king or knight move
    (ValueError otherwise); cost: (nx, ny) cost map; cell: metres.
    """
    pc = np.asarray(path_cells, np.int64).reshape(-1, 2)
    cost = np.asarray(cost, np.float32)
    total = 0.0
    for a, b in zip(pc[:-1], pc[1:], strict=True):
        p, q = (int(v) for v in b - a)
        if (p, q) not in _ALL_MOVES:
            raise ValueError(f"path_cost: step {tuple(a.tolist())} -> {tuple(b.tolist())} is "
                             "not a king or knight move")
        if not (math.isfinite(float(cost[tuple(a)])) and math.isfinite(float(cost[tuple(b)]))):
            return math.inf
        total += _edge_weight_host(cost, a, p, q, cell)
    return total


def to_csgraph(cost, *, cell: float, connectivity: int = 16):
    """The kernel's graph as a scipy.sparse csr_matrix (for scipy.sparse.csgraph).

    cost: (nx, ny) float, metres per metre. Returns an (nx * ny, nx * ny) float64 csr_matrix,
    node i * ny + j; entry (a, b) the weight of the edge a -> b (both directions stored);
    impassable cells have no edges. The weights are computed in float32 like the kernel's.
    """
    connectivity = _check_connectivity(connectivity)
    cell = _check_cell(cell)
    g = _graph(_check_cost(cost), cell, connectivity)
    g.data[~np.isfinite(g.data)] = 0.0  # the slots that are not edges
    g.eliminate_zeros()  # every weight of an edge is > 0
    return g


@functools.lru_cache(maxsize=8)
def _structure(nx: int, ny: int, connectivity: int):
    """The map's edge slots, sorted by start node: (src, dst, side_a, side_b, length_cells,
    indptr); every in-bounds move is a slot (its weight is inf when it is not an edge), so one
    CSR structure serves every cost map of this shape."""
    idx = np.arange(nx * ny).reshape(nx, ny)
    parts = []
    for p, q in _OFFSETS_8 if connectivity == 8 else _OFFSETS_16:
        i0, i1 = max(0, -p), nx - max(0, p)
        j0, j1 = max(0, -q), ny - max(0, q)
        if i0 >= i1 or j0 >= j1:
            continue
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        ii, jj = ii.ravel(), jj.ravel()
        sides = _side_cells(p, q) or ((0, 0), (0, 0))
        parts.append((idx[ii, jj], idx[ii + p, jj + q],
                      idx[ii + sides[0][0], jj + sides[0][1]],
                      idx[ii + sides[1][0], jj + sides[1][1]],
                      np.full(ii.size, math.hypot(p, q), np.float32)))
    src, dst, sa, sb, ln = (np.concatenate(x) for x in zip(*parts, strict=True))
    order = np.argsort(src, kind="stable")
    src, dst, sa, sb, ln = src[order], dst[order], sa[order], sb[order], ln[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=nx * ny))])
    return src, dst, sa, sb, ln, indptr


def _graph(c: np.ndarray, cell: float, connectivity: int):
    """The graph as a csr_matrix over `_structure`'s slots: the edge weights of
    `_edge_weights` (float32, the same operations), inf on the slots that are not edges."""
    from scipy import sparse

    nx, ny = c.shape
    src, dst, sa, sb, ln, indptr = _structure(nx, ny, connectivity)
    flat = c.reshape(-1)
    scale = ln * np.float32(cell) * np.float32(0.5)
    with np.errstate(invalid="ignore"):
        w = scale * (flat[src] + flat[dst])
    w[~(np.isfinite(flat[sa]) & np.isfinite(flat[sb]))] = np.inf
    return sparse.csr_matrix((w.astype(np.float64), dst, indptr), shape=(nx * ny, nx * ny))


def _dijkstra(c: np.ndarray, sources: np.ndarray, cell: float, connectivity: int,
              limit: float = np.inf):
    """(k, nx * ny) float64 Dijkstra distances from each flat source index (scipy), on the
    graph of `to_csgraph` (the inf slots are never relaxed through)."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(_graph(c, cell, connectivity), directed=True, indices=sources,
                    limit=limit)
