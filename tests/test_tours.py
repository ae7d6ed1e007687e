"""Open tours: the move kernel against explicitly applied moves, local optimality checked by
an independent numpy enumeration, brute force on small cases, fast-tsp on random instances
(plain and with a keep-out disk), degenerate inputs and bad input."""

import itertools

import jax
import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.planning import tours
from skylight_jax.terrain import paths


def _euclid(pts):
    return np.linalg.norm(pts[:, None] - pts[None], axis=-1)


def _uniform(n, seed):
    return _euclid(np.random.default_rng(seed).uniform(0.0, 100.0, (n, 2)))


def _clustered(n, seed):
    """Points in 6 Gaussian clusters (sigma 4 m) in a 100 m square: long jumps between tight
    groups, where the order of the groups matters most."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(10.0, 90.0, (6, 2))
    return _euclid(centres[rng.integers(0, 6, n)] + rng.normal(0.0, 4.0, (n, 2)))


def _disk(n, seed):
    """Points in a 100 m square outside a disk of radius 15 m at the centre, and their
    keep-out path lengths (tangent-arc-tangent where the straight leg crosses the disk)."""
    rng = np.random.default_rng(seed)
    center, radius = np.array([50.0, 50.0]), 15.0
    pts = np.zeros((0, 2))
    while len(pts) < n:
        p = rng.uniform(0.0, 100.0, (2 * n, 2))
        pts = np.concatenate([pts, p[np.linalg.norm(p - center, axis=1) > radius + 0.5]])
    pts = pts[:n]
    d = np.asarray(paths.pairwise_path_lengths(pts, center, radius), np.float64)
    return d


def _brute(d):
    n = d.shape[0]
    return min(tours.tour_length(d, (0,) + p) for p in itertools.permutations(range(1, n)))


def _neighbours(order):
    """Every tour one 2-opt or Or-opt move (segments of 1-3, both ways) away, numpy."""
    o = list(order)
    n = len(o)
    for i in range(1, n):
        for j in range(i + 1, n):
            yield o[:i] + o[i:j + 1][::-1] + o[j + 1:]
    for seg in (1, 2, 3):
        for s in range(1, n - seg + 1):
            piece = o[s:s + seg]
            rest = o[:s] + o[s + seg:]
            for g in range(1, len(rest) + 1):      # insert before rest[g] (g = len: the end)
                for pc in (piece, piece[::-1]):
                    yield rest[:g] + pc + rest[g:]


def test_tour_length_by_hand():
    d = np.array([[0, 3, 4, 9], [3, 0, 5, 7], [4, 5, 0, 2], [9, 7, 2, 0]], float)
    assert tours.tour_length(d, [0, 1, 2, 3]) == 3 + 5 + 2
    assert tours.tour_length(d, [0, 2, 3, 1]) == 4 + 2 + 7
    assert tours.tour_length(d, [2]) == 0.0


def test_move_deltas_match_applied_moves():
    """Every valid entry of the (7, m, m) delta array equals the length change of the move
    applied by `_apply_move`, which itself is a permutation that keeps position 0."""
    n = 11
    d = _uniform(n, 3)
    m = tours.bucket_size(n)
    padded = np.zeros((m, m), np.float32)
    padded[:n, :n] = d
    order = np.concatenate([[0], 1 + np.random.default_rng(0).permutation(n - 1)])
    t = np.concatenate([order, np.arange(n, m)]).astype(np.int32)
    deltas = np.asarray(tours._move_deltas(padded[t][:, t]) + tours._move_mask(m, n))
    base = tours.tour_length(d, order)
    apply = jax.jit(tours._apply_move)
    checked = 0
    for kind, a, b in zip(*np.nonzero(np.isfinite(deltas)), strict=True):
        new = np.asarray(apply(t, kind, a, b))
        assert new[0] == order[0] and sorted(new[:n]) == list(range(n))
        assert np.array_equal(new[n:], np.arange(n, m))
        assert deltas[kind, a, b] == pytest.approx(tours.tour_length(d, new[:n]) - base,
                                                   abs=1e-3)
        checked += 1
    # 2-opt: C(n-1, 2); Or-opt: as enumerated by `_neighbours` minus in-place re-insertions.
    assert checked == (n - 1) * (n - 2) // 2 + 2 * sum(
        (n - seg) * (n - seg - 1) for seg in (1, 2, 3)) - (n - 1) * (n - 2)


def test_plain_local_search_is_a_local_optimum():
    d = _uniform(14, 5)
    nn = paths.nearest_neighbour_order(d, 0)
    out = tours.improve(d, nn, kicks=0)
    for nb in _neighbours(out.order):
        assert tours.tour_length(d, nb) >= out.length - 1e-4


@pytest.mark.parametrize("n", [4, 5, 6, 7, 8])
def test_small_cases_are_optimal(n):
    for seed in range(4):
        d = _uniform(n, 10 * n + seed) if seed % 2 else _disk(n, 10 * n + seed)
        best = _brute(d)
        res = tours.optimize(d, solver="jax")
        assert res["optimized"].length == pytest.approx(best, rel=1e-9)
        assert tours.reference(d, duration_s=0.05).length == pytest.approx(best, rel=1e-9)


def test_never_longer_than_nn_and_a_permutation():
    rng = np.random.default_rng(7)
    for k in range(24):
        n = int(rng.integers(3, 24))
        pts = rng.uniform(0, 100, (n, 2))
        if k % 3 == 0:                                  # clusters and duplicates
            pts = np.round(pts / 40) * 40
        d = _euclid(pts)
        res = tours.optimize(d, solver="jax")
        o = res["optimized"].order
        assert o.dtype == np.int64 and o[0] == 0 and sorted(o) == list(range(n))
        assert res["optimized"].length <= res["nn"].length
        assert res["optimized"].length == pytest.approx(tours.tour_length(d, o))
        assert np.array_equal(res["nn"].order, paths.nearest_neighbour_order(d, 0))


@pytest.mark.parametrize("n", [20, 60, 100, 200])
@pytest.mark.parametrize("kind", ["uniform", "clustered", "disk"])
def test_within_two_percent_of_fast_tsp(n, kind):
    make = {"uniform": _uniform, "clustered": _clustered, "disk": _disk}[kind]
    nn_ratios = []
    for seed in range(2):
        d = make(n, seed)
        res = tours.optimize(d, solver="jax")
        ref = tours.reference(d, duration_s=0.3)
        assert ref.order[0] == 0 and sorted(ref.order) == list(range(n))
        o = res["optimized"].order
        assert o[0] == 0 and sorted(o) == list(range(n))
        assert res["optimized"].length <= res["nn"].length
        assert res["optimized"].length <= 1.02 * ref.length, (n, kind, seed)
        nn_ratios.append(res["nn"].length / ref.length)
    # Nearest neighbour alone misses the bound here, so the check above can fail.
    assert max(nn_ratios) > 1.02


def test_neighbour_moves_are_exact_and_complete():
    """The neighbour-list search after a kick: its best move is a valid move of the full
    (7, m, m) arrays with the same delta, and with every node a neighbour it finds the full
    search's best delta."""
    n = 11
    d = _uniform(n, 4)
    m = tours.bucket_size(n)
    padded = np.zeros((m, m), np.float32)
    padded[:n, :n] = d
    best_move = jax.jit(tours._neighbour_best_move)
    for seed in range(12):
        order = np.concatenate([[0], 1 + np.random.default_rng(seed).permutation(n - 1)])
        t = np.concatenate([order, np.arange(n, m)]).astype(np.int32)
        full = np.asarray(tours._move_deltas(padded[t][:, t]) + tours._move_mask(m, n))
        for k, complete in ((n - 1, True), (3, False)):
            nbr = tours._neighbour_lists(padded, n, k)
            delta, kind, a, b = (np.asarray(v) for v in best_move(padded, t, n, nbr))
            assert full[kind, a, b] == pytest.approx(float(delta), abs=1e-4)
            new = np.asarray(tours._apply_move(t, kind, a, b))
            assert tours.tour_length(d, new[:n]) - tours.tour_length(d, order) == \
                pytest.approx(float(delta), abs=1e-3)
            if complete:
                assert float(delta) == pytest.approx(full.min(), abs=1e-4)


def test_other_start():
    d = _uniform(9, 2)
    res = tours.optimize(d, start=4, solver="jax")
    assert res["optimized"].order[0] == 4 and res["nn"].order[0] == 4
    best = min(tours.tour_length(d, (4,) + p)
               for p in itertools.permutations([k for k in range(9) if k != 4]))
    assert res["optimized"].length == pytest.approx(best)
    assert tours.reference(d, 4, duration_s=0.05).length == pytest.approx(best)


def test_degenerate():
    one = tours.optimize(np.zeros((1, 1)), solver="jax")
    assert list(one["optimized"].order) == [0] and one["optimized"].length == 0.0
    two = tours.optimize(np.array([[0.0, 5.0], [5.0, 0.0]]), solver="jax")
    assert list(two["optimized"].order) == [0, 1] and two["optimized"].length == 5.0
    three = _euclid(np.array([[0.0, 0.0], [10.0, 0.0], [4.0, 0.0]]))
    assert list(tours.optimize(three, solver="jax")["optimized"].order) == [0, 2, 1]
    assert list(tours.improve(three, [0, 1, 2]).order) == [0, 2, 1]
    dup = _euclid(np.array([[0.0, 0.0], [5.0, 5.0], [5.0, 5.0], [0.0, 0.0], [9.0, 9.0]]))
    res = tours.optimize(dup, solver="jax")
    assert res["optimized"].length == pytest.approx(9 * np.sqrt(2))
    assert tours.reference(dup).length == pytest.approx(9 * np.sqrt(2))


def test_unpadded_kernel_equals_padded():
    n = 13
    d = _uniform(n, 11)
    nn = paths.nearest_neighbour_order(d, 0)
    o1, l1, i1 = tours.improve_jit(d, nn, max_iters=100)
    assert o1.shape == (n,) and int(i1) > 0
    assert float(l1) == pytest.approx(tours.tour_length(d, np.asarray(o1)), rel=1e-5)
    assert list(np.asarray(o1)) == list(tours.improve(d, nn, kicks=0).order)
    jitted = jax.jit(tours.improve_jit, static_argnames=("max_iters", "kicks"))
    assert list(np.asarray(jitted(d, nn, max_iters=100)[0])) == list(np.asarray(o1))


def test_one_compile_per_bucket():
    tours.improve(_uniform(10, 0))
    before = tours._search._cache_size()
    for n in (9, 11, 12, 15):
        tours.improve(_uniform(n, n))
    assert tours._search._cache_size() == before


@pytest.mark.parametrize("bad, word", [
    (np.array([[0.0, np.inf], [np.inf, 0.0]]), "dist must be finite"),
    (np.array([[0.0, np.nan], [np.nan, 0.0]]), "dist must be finite"),
    (np.zeros((2, 3)), "dist must be a non-empty square"),
    (np.zeros((0, 0)), "dist must be a non-empty square"),
    (np.array([[0.0, 1.0], [2.0, 0.0]]), "dist must be symmetric"),
    (np.array([[0.0, -1.0], [-1.0, 0.0]]), "dist must be >= 0"),
])
def test_bad_dist(bad, word):
    for fn in (tours.optimize, tours.improve, tours.reference):
        with pytest.raises(ConfigError, match=word) as e:
            fn(bad)
        assert "\n" not in str(e.value)


def test_bad_order_and_start():
    d = _uniform(5, 0)
    with pytest.raises(ConfigError, match="order must be"):
        tours.improve(d, [0, 1, 2, 3, 3])
    with pytest.raises(ConfigError, match="order must be"):
        tours.improve(d, [0, 1, 2])
    for start in (5, -1, 1.5, True):
        for fn in (tours.optimize, tours.reference):
            with pytest.raises(ConfigError, match="start must be an integer in") as e:
                fn(d, start)
            assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="kicks must be"):
        tours.optimize(d, kicks=-1)
    with pytest.raises(ConfigError, match="scale must be"):
        tours.reference(d, scale=1e9)


def test_solver_choice_and_fallback(monkeypatch):
    """'auto' is fast-tsp on a CPU host with fast-tsp installed and the JAX search on an
    accelerator or without fast-tsp; an unknown solver, or fast-tsp asked for without the
    package, is a one-line ConfigError."""
    import sys
    import types

    from skylight_jax.core import runtime

    assert tours.fast_tsp_available()  # a main dependency
    assert tours.tour_solver() == "fast-tsp" == tours.tour_solver("fast-tsp")
    assert tours.tour_solver("jax") == "jax"
    with pytest.raises(ConfigError, match="solver must be one of"):
        tours.tour_solver("lkh")
    with monkeypatch.context() as m:
        m.setattr(runtime, "policy", lambda *a, **k: types.SimpleNamespace(platform="gpu"))
        assert tours.tour_solver() == "jax"
    d = _uniform(30, 1)
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "fast_tsp", None)  # `import fast_tsp` raises ImportError
        assert not tours.fast_tsp_available() and tours.tour_solver() == "jax"
        res = tours.optimize(d)
        assert res["solver"] == "jax" and res["fast_tsp"] is None
        assert res["optimized"] is res["jax"]
        with pytest.raises(ConfigError, match="needs the fast-tsp package"):
            tours.optimize(d, solver="fast-tsp")
    both = tours.optimize(d, duration_s=0.1)
    assert both["fast_tsp"] is not None
    assert both["jax"].length == pytest.approx(res["jax"].length, rel=1e-12)  # deterministic


def test_fast_tsp_open_tour_from_the_start_never_longer_than_jax():
    """fast-tsp's tour is an open tour from node 0 (the landing site) over every node; the
    route's tour is the shorter of it and the JAX search's, and says which found it."""
    d = _clustered(200, 2)  # where the JAX search stays ~3.5 % above fast-tsp (DEFAULT_KICKS)
    res = tours.optimize(d, duration_s=0.3)
    for tour in (res["fast_tsp"], res["optimized"]):
        assert tour.order[0] == 0 and sorted(tour.order) == list(range(200))
        assert tour.length == pytest.approx(tours.tour_length(d, tour.order), rel=1e-12)
    assert res["solver"] == "fast-tsp" and res["optimized"] is res["fast_tsp"]
    assert res["optimized"].length < res["jax"].length <= res["nn"].length
    for seed in range(6):                    # whoever wins, never longer than the JAX search
        d = _disk(24, seed)
        res = tours.optimize(d, duration_s=0.05)
        assert res["optimized"].length <= res["jax"].length
        assert res["optimized"] is (res["fast_tsp"] if res["solver"] == "fast-tsp"
                                    else res["jax"])
        assert res["fast_tsp"].order[0] == 0
    small = _uniform(8, 3)                   # both optimal: a tie keeps the JAX tour
    res = tours.optimize(small)
    assert res["solver"] == "jax" and res["optimized"].length == pytest.approx(_brute(small))


def test_route_tour_record_and_one_search_per_matrix(monkeypatch):
    """The route's tour record names the solver and both searches' lengths, and
    `route_order` gives the order `tour_order` does: one search per matrix (fast-tsp's
    time-budgeted search may differ between two calls on a busy machine)."""
    from skylight_jax.planning import route

    d = _disk(30, 4)
    calls = []
    real = tours.optimize
    monkeypatch.setattr(tours, "optimize", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(route, "_SEARCHES", {})
    order, rec = route.tour_order(d, "opt")
    assert rec["solver"] in ("jax", "fast-tsp") and rec["reference_m"] is not None
    assert rec["optimized_m"] == pytest.approx(tours.tour_length(d, order))
    assert rec["optimized_m"] <= rec["jax_m"] <= rec["nn_m"]
    assert rec["optimized_m"] == min(rec["jax_m"], rec["reference_m"])
    assert np.array_equal(route.route_order(d, "opt"), order) and calls == [1]
    nn_order, nn_rec = route.tour_order(d, "nn")
    assert nn_rec["solver"] is None and nn_rec["optimized_m"] is None and calls == [1]
