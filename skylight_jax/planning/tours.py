"""Open rover tours: nearest neighbour, then 2-opt + Or-opt local search in JAX.

The rover leaves the landing site (a fixed start node) and visits every waypoint once; it
does not come back, so the tour is *open*: its length is the sum of its n - 1 legs and the
last node is free. The paper orders its waypoints greedily by nearest neighbour
(`paths.nearest_neighbour_order`); `improve` makes that order shorter.

The local search evaluates every move at once as arrays and applies the best one per
iteration (best improvement), in one `lax.while_loop`:

- 2-opt: reverse positions i..j (1 <= i < j <= n - 1), an (m, m) array of deltas;
- Or-opt: move a segment of 1, 2 or 3 consecutive nodes, forward or reversed, into any other
  gap, the open end included, a (3, 2, m, m) array of deltas (segment start x gap).

The open end is a free edge: the tour array carries a dummy node after the last real one, at
distance 0 from every node, so "reverse up to the last node" and "move to the end" are the
same formulas as everywhere else. Node 0 of the tour (position 0) never moves.

Local search from nearest neighbour stops a few per cent above the best tour (1-5 % above
fast-tsp at 50-200 points). Iterated local search closes most of that gap: `kicks` times, the
best tour so far is perturbed by a random segment swap (a "double bridge": A B C D -> A C B D,
which 2-opt and Or-opt cannot undo in one move), searched again, and kept if shorter. For
buckets above 96 the search after a kick only tries moves that add an edge to one of a
node's `NEIGHBOURS` nearest nodes (14 x m x 11 candidates instead of 7 x m x m: about 7 x
faster per kick at 200 points); a last full search makes the result a local optimum of the
whole neighbourhood.

Jittable pieces take zero-padded arrays of a static size m (a bucket, `bucket_size`), and the
number of real nodes n as a traced scalar, so tours of different n reuse one compiled kernel
per bucket. Host wrappers (`improve`, `optimize`, `reference`) validate, pad and unpad.

`reference` is the peer: fast-tsp (MIT) on the same matrix, its closed tour turned into an
open one from the start. `optimize` (the route's ``tour = "opt"``) uses it too on a CPU
host where fast-tsp is installed (`tour_solver`): there both searches run and the shorter
tour is kept, so the result is never longer than the JAX search's (issue 23: the JAX search
was over 2 % longer than fast-tsp on 3 of 12 bench instances of 400 points). The JAX search
stays the one for `jit` / `vmap` and accelerators. fast-tsp's search is time-budgeted
(`FAST_TSP_S`): a tour of more than 19 nodes (start included) may come out differently on a
busy machine; up to 19, plus the dummy, fast-tsp solves it exactly.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.terrain import paths

__all__ = [
    "Tour",
    "tour_length",
    "bucket_size",
    "improve_jit",
    "improve",
    "optimize",
    "reference",
    "fast_tsp_available",
    "tour_solver",
    "DEFAULT_KICKS",
    "FAST_TSP_S",
    "SOLVERS",
    "MAX_NODES",
]

# Stop when the best move gains less than this fraction of the tour length (the issue's
# tolerance); a float32 floor on top keeps rounding noise from looking like a gain.
REL_TOL = 1e-7
# Perturbation rounds of the iterated local search used by `improve` / `optimize` by default:
# within 2 % of fast-tsp on 35 of 36 bench instances of 20-200 points (uniform, clustered,
# keep-out disk; mean 0.4 %), about 0.05 s at 60 points on the CPU. The exception: 200
# clustered points, seed 2, 3.5 % (still 2.7 % with 1024 kicks); see experiments/bench_tours.py.
DEFAULT_KICKS = 256
# Largest tour the padded kernel accepts: its move arrays are 7 x m x m float32 per iteration.
MAX_NODES = 2047
# Near neighbours per node searched after a kick (plus the open-end dummy), for buckets
# larger than _DENSE_KICK_MAX; smaller buckets search every move after a kick too (measured
# faster there on the CPU: 35 vs 65 ms for 256 kicks at 60 points).
NEIGHBOURS = 10
_DENSE_KICK_MAX = 96
_MIN_BUCKET = 16
# `optimize`'s solvers: "auto" (fast-tsp on a CPU host where it is installed, else JAX),
# "jax" (the local search above) or "fast-tsp" (both, the shorter kept).
SOLVERS = ("auto", "jax", "fast-tsp")
# fast-tsp's time budget per `optimize` call, seconds (the `reference` default).
FAST_TSP_S = 1.0


class Tour(NamedTuple):
    """An open tour.

    order: (n,) int64 permutation of range(n), beginning with the start node.
    length: float, metres: the sum of the n - 1 legs (float64, host).
    """

    order: np.ndarray
    length: float


# ----------------------------------------------------------------------------- host checks


def _check_dist(dist) -> np.ndarray:
    """dist as a float64 (n, n) symmetric, finite, non-negative matrix, or ConfigError."""
    try:
        d = np.asarray(dist, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"dist must be a numeric (n, n) matrix, got {type(dist).__name__}"
                          ) from e
    if d.ndim != 2 or d.shape[0] != d.shape[1] or d.shape[0] == 0:
        raise ConfigError(f"dist must be a non-empty square (n, n) matrix, got shape {d.shape}")
    n = d.shape[0]
    if n > MAX_NODES:
        raise ConfigError(f"dist must have at most {MAX_NODES} nodes, got {n}")
    off = ~np.eye(n, dtype=bool)
    if not np.all(np.isfinite(d[off])):
        raise ConfigError("dist must be finite between every pair of nodes (an unreachable "
                          f"waypoint has inf), got {int(np.sum(~np.isfinite(d[off])))} "
                          "non-finite entries")
    if np.any(d[off] < 0):
        raise ConfigError(f"dist must be >= 0 metres, got min {float(d[off].min())!r}")
    scale = max(float(d[off].max(initial=0.0)), 1e-300)
    if np.max(np.abs(d - d.T)[off], initial=0.0) > 1e-6 * scale:
        raise ConfigError("dist must be symmetric (to 1e-6 of its largest entry), got "
                          f"max |dist - dist.T| = {float(np.max(np.abs(d - d.T)[off])):.3g}")
    d = 0.5 * (d + d.T)
    np.fill_diagonal(d, 0.0)
    return d


def _check_order(order, n: int) -> np.ndarray:
    o = np.asarray(order)
    if (o.shape != (n,) or not np.issubdtype(o.dtype, np.integer)
            or not np.array_equal(np.sort(o), np.arange(n))):
        raise ConfigError(f"order must be an integer permutation of range({n}), got "
                          f"shape {o.shape} dtype {o.dtype}")
    return o.astype(np.int64)


def tour_length(dist, order) -> float:
    """Open tour length, metres: sum of dist[order[k], order[k + 1]] in float64 (host).

    dist: (n, n) float, metres; order: (k,) int indices into dist (k <= n). 0 for k <= 1.
    """
    d = np.asarray(dist, np.float64)
    o = np.asarray(order, np.int64)
    if o.size < 2:
        return 0.0
    return float(np.sum(d[o[:-1], o[1:]]))


def bucket_size(n: int) -> int:
    """Static padded size m for n nodes: the smallest of 16, 24, 32, 48, 64, ... (powers of
    two and 1.5 x powers of two) that holds the n nodes plus the open-end dummy."""
    m = _MIN_BUCKET
    while m < n + 1:
        m = m * 3 // 2 if m & (m - 1) == 0 else m * 4 // 3
    return m


# ------------------------------------------------------------------------- jitted kernels


def _move_mask(m: int, n):
    """(7, m, m) float32: 0 where a move of `_move_deltas` is valid for n real nodes, else inf.

    [0, i, j]: 2-opt reversing positions i..j, 1 <= i < j <= n - 1. [1 + 2 (L - 1) + r, s, k]:
    Or-opt moving positions s..s+L-1 (reversed if r) into the gap after position k, where
    1 <= s, s + L - 1 <= n - 1 and k is outside the segment and its two own gaps (k <= s - 2
    or s + L <= k <= n - 1); reversing a single node is no move.
    """
    pos = jnp.arange(m)
    i, j = pos[:, None], pos[None, :]
    ok = [(i >= 1) & (i < j) & (j <= n - 1)]
    for seg in (1, 2, 3):
        valid = (i >= 1) & (i + seg - 1 <= n - 1) & ((j <= i - 2) | ((j >= i + seg) & (j <= n - 1)))
        ok += [valid, valid & (seg > 1)]
    return jnp.where(jnp.stack(ok), 0.0, jnp.inf).astype(jnp.float32)


def _move_deltas(p):
    """All move deltas (before masking) for the tour whose permuted distance matrix is p.

    p: (m, m) float32, p[a, b] = dist[t[a], t[b]] for the padded tour t (t[n] is the
    open-end dummy, at distance 0 from all). Returns (7, m, m) float32 laid out as in
    `_move_mask`; add the mask before taking a minimum.
    """
    p_next = jnp.roll(p, -1, axis=1)                    # p[a, b + 1]
    edge = jnp.diagonal(p_next)                         # edge[k] = p[k, k + 1]
    edge_prev = jnp.roll(edge, 1)                       # edge[k - 1]
    # 2-opt i..j: p[i-1, j] + p[i, j+1] - edge[i-1] - edge[j].
    out = [jnp.roll(p, 1, axis=0) + p_next - edge_prev[:, None] - edge[None, :]]
    # p[s - 1, s + L] for the removal of a segment of length L at s.
    p_prev = jnp.roll(p, 1, axis=0)
    for seg in (1, 2, 3):
        last = seg - 1
        removal = edge_prev + jnp.roll(edge, -last) - jnp.diagonal(jnp.roll(p_prev, -seg, 1))
        base = removal[:, None] + edge[None, :]
        p_last = jnp.roll(p, -last, axis=0)             # p[s + L - 1, k]
        p_last_next = jnp.roll(p_next, -last, axis=0)   # p[s + L - 1, k + 1]
        out.append(p + p_last_next - base)              # k -> s ... s+L-1 -> k+1
        out.append(p_last + p_next - base)              # k -> s+L-1 ... s -> k+1
    return jnp.stack(out)


def _best_move(deltas):
    """(delta, kind, a, b) of the smallest entry of (7, m, m) deltas, via row minima (XLA's
    argmin over a large flat array is several times slower than a min reduction)."""
    rows = jnp.min(deltas, axis=-1)
    kind, a = jnp.unravel_index(jnp.argmin(rows.reshape(-1)), rows.shape)
    b = jnp.argmin(deltas[kind, a])
    return deltas[kind, a, b], kind, a, b


def _apply_move(t, move, a, b):
    """The tour t (m,) after move kind `move` (0..6, as in `_move_deltas`) at [a, b]."""
    pos = jnp.arange(t.shape[0])
    # 2-opt: reverse a..b.
    src_two = jnp.where((pos >= a) & (pos <= b), a + b - pos, pos)
    seg = (move - 1) // 2 + 1
    rev = (move - 1) % 2 == 1
    s, k = a, b
    # Segment moved back to the gap after k < s: [..k] seg [k+1..s-1] [s+L..].
    idx_b = pos - (k + 1)
    src_back = jnp.where(pos <= k, pos,
                         jnp.where(pos <= k + seg,
                                   jnp.where(rev, s + seg - 1 - idx_b, s + idx_b),
                                   jnp.where(pos <= s + seg - 1, pos - seg, pos)))
    # Segment moved forward to the gap after k >= s+L: [..s-1] [s+L..k] seg [k+1..].
    idx_f = pos - (k - seg + 1)
    src_fwd = jnp.where(pos < s, pos,
                        jnp.where(pos <= k - seg, pos + seg,
                                  jnp.where(pos <= k,
                                            jnp.where(rev, s + seg - 1 - idx_f, s + idx_f),
                                            pos)))
    src_or = jnp.where(k < s, src_back, src_fwd)
    return t[jnp.where(move == 0, src_two, src_or)]


def _open_length(dist, t, n):
    pos = jnp.arange(t.shape[0])
    legs = dist[t, jnp.roll(t, -1)]
    return jnp.sum(jnp.where(pos < n - 1, legs, 0.0))


def _neighbour_lists(dist, n, k: int):
    """(m, k + 1) int32: for every node the open-end dummy (node n, at distance 0 from all)
    and then its k nearest real nodes (fewer real ones, padded with farther nodes, if n is
    small: those only add candidates that `_neighbour_best_move` masks or evaluates exactly).

    dist: (m, m) float32 padded matrix; n: int32 scalar, the number of real nodes.
    """
    m = dist.shape[0]
    idx = jnp.arange(m)
    real = (idx[None, :] < n) & (idx[None, :] != idx[:, None])
    key = jnp.where(real, dist, jnp.inf)
    near = jnp.argsort(key, axis=1)[:, :k].astype(jnp.int32)
    dummy = jnp.full((m, 1), n, jnp.int32)
    return jnp.concatenate([dummy, near], axis=1)


def _neighbour_best_move(dist, t, n, nbr):
    """(delta, kind, a, b) of the best move that adds an edge from a node to one of its
    neighbours `nbr`, in the (kind, a, b) layout of `_move_mask` (so `_apply_move` applies it).

    The same moves as the full (7, m, m) search, restricted to those that create at least one
    edge (u, v) with v in nbr[u]: 14 x m x (k + 1) candidates instead of 7 x m x m, exact
    deltas. dist: (m, m) float32; t: (m,) int32 padded tour; nbr: (m, k + 1) int32.
    """
    m = t.shape[0]
    pos = jnp.arange(m, dtype=jnp.int32)
    inv = jnp.zeros(m, jnp.int32).at[t].set(pos)
    edge = dist[t, jnp.roll(t, -1)]                      # edge[x] = d(t[x], t[x + 1])

    def d(x, y):                                         # d(t[x], t[y]) for positions
        return dist[t[jnp.clip(x, 0, m - 1)], t[jnp.clip(y, 0, m - 1)]]

    def e(x):
        return edge[jnp.clip(x, 0, m - 1)]

    x = pos[:, None]                                     # (m, 1) position of node u = t[x]
    q = inv[nbr[t]]                                      # (m, k+1) positions of neighbours
    lo, hi = jnp.minimum(x, q), jnp.maximum(x, q)
    cands = []                                           # (delta, kind, a, b) arrays
    # 2-opt creating (t[lo], t[hi]) and removing the edges after lo and hi: reverse lo+1..hi.
    ok = (hi >= lo + 2) & (hi <= n - 1)
    dl = d(lo, hi) + d(lo + 1, hi + 1) - e(lo) - e(hi)
    cands.append((jnp.where(ok, dl, jnp.inf), 0, lo + 1, hi))
    # ... removing the edges before lo and hi: reverse lo..hi-1 (hi = n: the open end).
    ok = (lo >= 1) & (hi >= lo + 2) & (hi <= n)
    dl = d(lo, hi) + d(lo - 1, hi - 1) - e(lo - 1) - e(hi - 1)
    cands.append((jnp.where(ok, dl, jnp.inf), 0, lo, hi - 1))
    # Or-opt of the segment s..s+L-1 into the gap after g; x is the segment's first or last
    # position and q the node next to it on the new edge, before (gap g = q) or after
    # (g = q - 1) the inserted segment.
    for seg in (1, 2, 3):
        for at_start in (True, False):
            s = x if at_start else x - (seg - 1)
            last = s + seg - 1
            removal = d(s - 1, last + 1) - e(s - 1) - e(last)
            for before in (True, False):
                g = q if before else q - 1
                # x at the start joins t[g] when forward (before) and t[g+1] when reversed.
                rev = (not before) if at_start else before
                if rev and seg == 1:
                    continue
                first, end = (last, s) if rev else (s, last)   # order after insertion
                dl = d(g, first) + d(end, g + 1) - e(g) + removal
                ok = ((s >= 1) & (last <= n - 1)
                      & ((g <= s - 2) | ((g >= last + 1) & (g <= n - 1))) & (g >= 0))
                kind = 1 + 2 * (seg - 1) + int(rev)
                cands.append((jnp.where(ok, dl, jnp.inf), kind, s, g))
    shape = q.shape
    deltas = jnp.stack([c[0] for c in cands])
    kinds = jnp.stack([jnp.full(shape, c[1], jnp.int32) for c in cands])
    aa = jnp.stack([jnp.broadcast_to(c[2], shape).astype(jnp.int32) for c in cands])
    bb = jnp.stack([jnp.broadcast_to(c[3], shape).astype(jnp.int32) for c in cands])
    best = jnp.argmin(deltas.reshape(-1))
    return (deltas.reshape(-1)[best], kinds.reshape(-1)[best], aa.reshape(-1)[best],
            bb.reshape(-1)[best])


def _local_search(dist, t, n, max_iters, nbr=None):
    """Best-improvement 2-opt + Or-opt from t until no move gains; (t, length, iterations).

    nbr None: every move (the (7, m, m) arrays); nbr (m, k + 1) int32: only the moves that
    add an edge to a near neighbour (`_neighbour_best_move`), far cheaper per iteration.
    """
    floor = 4.0 * jnp.finfo(jnp.float32).eps * jnp.max(dist)
    mask = _move_mask(t.shape[0], n) if nbr is None else None

    def cond(c):
        _, _, it, go = c
        return go & (it < max_iters)

    def body(c):
        t, length, it, _ = c
        if nbr is None:
            p = jnp.take(jnp.take(dist, t, axis=0), t, axis=1)
            best, move, a, b = _best_move(_move_deltas(p) + mask)
        else:
            best, move, a, b = _neighbour_best_move(dist, t, n, nbr)
        gain = best < -jnp.maximum(REL_TOL * length, floor)
        t = jnp.where(gain, _apply_move(t, move, a, b), t)
        length = jnp.where(gain, length + best, length)
        return t, length, it + gain.astype(jnp.int32), gain

    t, length, it, _ = jax.lax.while_loop(
        cond, body, (t, _open_length(dist, t, n), jnp.int32(0), jnp.bool_(True)))
    return t, _open_length(dist, t, n), it


def _double_bridge(key, t, n):
    """t with two adjacent segments [a, b) and [b, c) of positions 1..n-1 swapped
    (A B C D -> A C B D; D may be empty: the open end).

    Half the kicks are local (each segment up to ~n/4 nodes from a random a); the other
    half cut at three uniform positions, which can swap the tour's two halves: the only way
    out of a tour that leaves the start in the wrong direction (the open tour's typical trap).
    """
    pos = jnp.arange(t.shape[0])
    ka, kb, kc, kd, kw = jax.random.split(key, 5)
    span = jnp.maximum((n - 1) // 4, 1)
    a = jax.random.randint(ka, (), 1, jnp.maximum(n - 1, 2))
    b = jnp.minimum(a + jax.random.randint(kb, (), 1, span + 1), n - 1)
    c = jnp.minimum(b + jax.random.randint(kc, (), 1, span + 1), n)
    cuts = jnp.sort(jax.random.randint(kd, (3,), 1, n + 1))
    wide = jax.random.bernoulli(kw)
    a, b, c = (jnp.where(wide, cuts[0], a), jnp.where(wide, cuts[1], b),
               jnp.where(wide, cuts[2], c))
    src = jnp.where((pos >= a) & (pos < a + (c - b)), b + (pos - a),
                    jnp.where((pos >= a + (c - b)) & (pos < c), a + (pos - a - (c - b)), pos))
    return t[src]


@functools.partial(jax.jit, static_argnames=("max_iters", "kicks"))
def _search(dist, t, n, key, *, max_iters: int, kicks: int):
    t, length, it = _local_search(dist, t, n, max_iters)
    if kicks == 0:
        return t, length, it
    # Neighbour lists pay off from m = 128 on; below, the full arrays are cheaper per move.
    nbr = _neighbour_lists(dist, n, NEIGHBOURS) if t.shape[0] > _DENSE_KICK_MAX else None

    def kick(_, c):
        best_t, best_len, total, key = c
        key, sub = jax.random.split(key)
        t2, len2, it2 = _local_search(dist, _double_bridge(sub, best_t, n), n, max_iters, nbr)
        better = len2 < best_len - REL_TOL * best_len
        return (jnp.where(better, t2, best_t), jnp.where(better, len2, best_len),
                total + it2, key)

    t, length, it, _ = jax.lax.fori_loop(0, kicks, kick, (t, length, it, key))
    # The kicks search near neighbours only; one full pass makes the result a local optimum
    # of the whole neighbourhood.
    t, length, it2 = _local_search(dist, t, n, max_iters)
    return t, length, it + it2


def improve_jit(dist, order, *, max_iters: int, n_nodes=None, kicks: int = 0, key=None):
    """2-opt + Or-opt local search of an open tour (jittable; best move per iteration).

    Two calling forms:

    - unpadded: dist (n, n) float32 metres, order (n,) int32 beginning with the start node,
      n_nodes None; compiles per n;
    - padded (what `improve` does, one compiled kernel per bucket): dist (m, m) with
      m = `bucket_size(n)` and zeros outside [:n, :n], order (m,) int32 = the tour then
      n, n + 1, ..., m - 1, and n_nodes = n (an int32 scalar, may be traced).

    max_iters: static budget of improving moves per local search. kicks: static number of
    perturbation rounds of the iterated local search (0: plain local search from `order`).
    key: PRNG key of the perturbations (default PRNGKey(0); unused if kicks == 0).
    Returns (order, length, iterations): the improved order in the input's layout (int32),
    its float32 open length in metres, and the int32 number of improving moves applied
    (summed over all rounds).
    """
    dist = jnp.asarray(dist, jnp.float32)
    order = jnp.asarray(order, jnp.int32)
    key = jax.random.PRNGKey(0) if key is None else key
    if n_nodes is None:
        n = order.shape[0]
        padded = jnp.pad(dist, ((0, 1), (0, 1)))
        t = jnp.concatenate([order, jnp.array([n], jnp.int32)])
        t, length, it = _search(padded, t, jnp.int32(n), key, max_iters=max_iters, kicks=kicks)
        return t[:n], length, it
    return _search(dist, order, jnp.asarray(n_nodes, jnp.int32), key,
                   max_iters=max_iters, kicks=kicks)


# ----------------------------------------------------------------------------- host wrappers


def _improve_checked(d: np.ndarray, order: np.ndarray, max_iters, kicks, key) -> Tour:
    n = d.shape[0]
    if n <= 2:
        return Tour(order.copy(), tour_length(d, order))
    m = bucket_size(n)
    padded = np.zeros((m, m), np.float32)
    padded[:n, :n] = d
    t = np.concatenate([order, np.arange(n, m)]).astype(np.int32)
    # The default budget depends on the bucket, not n, so one compile serves the bucket.
    iters = 4 * m if max_iters is None else max_iters
    t_out, _, _ = improve_jit(padded, t, max_iters=int(iters), n_nodes=n,
                              kicks=int(kicks), key=key)
    out = np.asarray(t_out, np.int64)[:n]
    return Tour(out, tour_length(d, out))


def improve(dist, order=None, *, max_iters: int | None = None, kicks: int = DEFAULT_KICKS,
            key=None) -> Tour:
    """The open tour `order` (default: nearest neighbour from node 0) after local search.

    dist: (n, n) float, metres, symmetric, finite off the diagonal (inf -> ConfigError).
    order: (n,) int permutation; its first node is the fixed start. max_iters: improving
    moves per local search (default 4 m, m = `bucket_size(n)`). kicks: perturbation rounds
    (0: plain 2-opt + Or-opt). key: PRNG key of the perturbations (default PRNGKey(0):
    deterministic).
    Returns a `Tour` whose length is the float64 sum of its legs; never longer than `order`
    (the input is returned if float32 rounding made the search's result longer).
    """
    d = _check_dist(dist)
    n = d.shape[0]
    o = paths.nearest_neighbour_order(d, 0) if order is None else _check_order(order, n)
    if max_iters is not None and (not isinstance(max_iters, int) or max_iters < 0):
        raise ConfigError(f"max_iters must be an integer >= 0, got {max_iters!r}")
    if not isinstance(kicks, int) or kicks < 0:
        raise ConfigError(f"kicks must be an integer >= 0, got {kicks!r}")
    before = Tour(o.copy(), tour_length(d, o))
    after = _improve_checked(d, o, max_iters, kicks, key)
    return after if after.length <= before.length else before


def fast_tsp_available() -> bool:
    """Whether the fast-tsp package can be imported."""
    try:
        import fast_tsp  # noqa: F401
    except ImportError:
        return False
    return True


def tour_solver(solver: str = "auto") -> str:
    """'auto' | 'jax' | 'fast-tsp' -> 'jax' or 'fast-tsp' (auto: fast-tsp where the program
    runs on the CPU, the execution policy's platform, and fast-tsp is installed; else jax).
    ConfigError for anything else, or for 'fast-tsp' without the package."""
    if solver not in SOLVERS:
        raise ConfigError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if solver == "auto":
        on_host = runtime.policy().platform == "cpu"
        return "fast-tsp" if on_host and fast_tsp_available() else "jax"
    if solver == "fast-tsp" and not fast_tsp_available():
        raise ConfigError("solver='fast-tsp' needs the fast-tsp package (pip install fast-tsp)")
    return solver


def optimize(dist, start: int = 0, *, kicks: int = DEFAULT_KICKS, key=None,
             solver: str = "auto", duration_s: float = FAST_TSP_S) -> dict:
    """The paper's nearest-neighbour tour from `start` and the best open tour found from it.

    dist: (n, n) float, metres; start: the fixed first node (the landing site). kicks, key:
    the JAX search's (`improve`). solver: `tour_solver`'s choice; with fast-tsp, its open tour
    (`reference`, `duration_s` seconds) is searched beside the JAX one and kept where shorter.
    Returns {"nn": Tour, "jax": Tour (the nearest-neighbour tour improved, `improve`),
    "fast_tsp": Tour or None (not run), "optimized": the shortest of them, "solver": "jax" or
    "fast-tsp" (which found it; "jax" on a tie)}; optimized.length <= jax.length <= nn.length
    always, and every order begins with `start`.
    """
    d = _check_dist(dist)
    n = d.shape[0]
    if isinstance(start, bool) or not isinstance(start, int | np.integer) or not 0 <= start < n:
        raise ConfigError(f"start must be an integer in [0, {n}), got {start!r}")
    chosen = tour_solver(solver)
    nn_order = paths.nearest_neighbour_order(d, int(start))
    nn = Tour(nn_order, tour_length(d, nn_order))
    local = improve(d, nn_order, kicks=kicks, key=key)
    out = {"nn": nn, "jax": local, "fast_tsp": None, "optimized": local, "solver": "jax"}
    if chosen == "fast-tsp":
        peer = reference(d, int(start), duration_s=duration_s)
        out["fast_tsp"] = peer
        if peer.length < local.length:
            out["optimized"], out["solver"] = peer, "fast-tsp"
    return out


# fast-tsp takes integer distances in [0, 65535] (uint16); real legs are scaled to at most
# this, leaving room for the +M that forces the start next to the dummy end.
_FAST_TSP_MAX = 2**16 - 1
_LEG_MAX = (_FAST_TSP_MAX - 1) // 2


def reference(dist, start: int = 0, *, duration_s: float = 1.0, scale: float | None = None,
              ) -> Tour:
    """fast-tsp's tour on `dist`, as an open tour from `start` with a free end (the peer).

    The open problem is a closed one on n + 1 nodes: a dummy node at distance 0 from all,
    and M added to every edge at `start` except the one to the dummy, so the closed tour
    uses start - dummy (any tour that does not is at least M - max leg longer after one
    2-opt move). Metres are scaled to integers (`scale` units per metre; default: the
    largest leg becomes 32767, about 1 cm per 330 m) because fast-tsp works in uint16.
    dist: (n, n) float, metres. Returns the open order beginning at `start` and its true
    float64 length.
    """
    try:
        import fast_tsp
    except ImportError as e:  # pragma: no cover - a main dependency of skylight-jax
        raise ImportError("tours.reference needs fast-tsp (pip install fast-tsp; "
                          "skylight-jax depends on it)") from e
    d = _check_dist(dist)
    n = d.shape[0]
    if isinstance(start, bool) or not isinstance(start, int | np.integer) or not 0 <= start < n:
        raise ConfigError(f"start must be an integer in [0, {n}), got {start!r}")
    if not (isinstance(duration_s, int | float) and np.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"duration_s must be a number > 0 seconds, got {duration_s!r}")
    if n <= 2:
        o = np.array([start] + [k for k in range(n) if k != start], np.int64)
        return Tour(o, tour_length(d, o))
    dmax = float(d.max())
    if scale is None:
        scale = _LEG_MAX / dmax if dmax > 0 else 1.0
    elif not (isinstance(scale, int | float) and np.isfinite(scale) and scale > 0
              and scale * dmax <= _LEG_MAX):
        raise ConfigError(f"scale must be a number in (0, {_LEG_MAX / max(dmax, 1e-300):.6g}] "
                          f"units per metre (largest leg {dmax:.6g} m <= {_LEG_MAX}), "
                          f"got {scale!r}")
    ints = np.zeros((n + 1, n + 1), np.int64)
    ints[:n, :n] = np.rint(d * scale)
    big = int(ints.max()) + 1
    ints[start, :n] += big
    ints[:n, start] += big
    ints[start, start] = 0
    tour = list(fast_tsp.find_tour(ints.astype(np.int64), float(duration_s)))
    k = tour.index(start)
    tour = tour[k:] + tour[:k]
    if tour[1] == n:                  # the dummy follows start: walk the other way
        tour = [start] + tour[1:][::-1]
    o = np.array([v for v in tour if v != n], np.int64)
    return Tour(o, tour_length(d, o))
