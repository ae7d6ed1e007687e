"""Greedy next-best-view selection and the scoring kernel against Python references."""

import numpy as np
import pytest

from skylight_jax import paths, planning

N_VOX = 500


def _synthetic(seed, p=30, v=4, m=12, fill=0.3):
    """Random per-view ids with overlaps (ids < N_VOX) and misses (-1)."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, N_VOX // 3, (p, v, m)).astype(np.int32)
    ids[rng.random((p, v, m)) < fill] = -1
    pos = rng.uniform(-50, 50, (p, 2)).astype(np.float32)
    return ids, pos


def _reference_greedy(ids_pv, pos, start, min_gain, dmin, dist_fn, max_steps=10_000):
    """Plain-Python greedy over sets (the paper's section 3.3 loop)."""
    sets = [set(int(i) for i in row.ravel() if i >= 0) for row in ids_pv]
    marked, cur, out = set(), np.asarray(start, np.float64), []
    for _ in range(max_steps):
        gains = np.array([len(s - marked) for s in sets])
        d = np.array([dist_fn(cur, q) for q in pos])
        metric = np.where(gains >= min_gain, gains / np.maximum(d, dmin), -np.inf)
        best = int(np.argmax(metric))
        if gains[best] < min_gain:
            break
        out.append((best, int(gains[best]), float(metric[best]), float(d[best])))
        marked |= sets[best]
        cur = pos[best].astype(np.float64)
    return out, marked


def _run(ids_pv, pos, start, min_gain=1, dmin=1.0, max_steps=64, keepout=False,
         center=(0.0, 0.0), radius=0.0):
    ids, view_of = planning.position_voxel_ids(ids_pv)
    return planning.greedy_select(
        ids, view_of, pos, np.asarray(start, np.float32), np.asarray(center, np.float32),
        np.float32(radius), min_gain, dmin, n_voxels=N_VOX, n_views=ids_pv.shape[1],
        max_steps=max_steps, keepout=keepout)


def test_position_voxel_ids_match_numpy_unique():
    ids_pv, _ = _synthetic(0, p=9)
    ids, view_of = map(np.asarray, planning.position_voxel_ids(ids_pv))
    for p in range(ids_pv.shape[0]):
        ref = np.unique(ids_pv[p][ids_pv[p] >= 0])
        got = ids[p][ids[p] >= 0]
        np.testing.assert_array_equal(got, ref)  # distinct, sorted, nothing lost
        for i, vv in zip(got, view_of[p][ids[p] >= 0], strict=True):
            assert vv == np.nonzero((ids_pv[p] == i).any(axis=1))[0].min()
        assert np.all(view_of[p][ids[p] < 0] == -1)


@pytest.mark.parametrize("seed,min_gain", [(1, 1), (2, 5)])
def test_greedy_matches_python_reference(seed, min_gain):
    ids_pv, pos = _synthetic(seed)
    start = np.array([60.0, 0.0])
    res = _run(ids_pv, pos, start, min_gain=min_gain)
    ref, marked = _reference_greedy(ids_pv, pos, start, min_gain, 1.0,
                                    lambda a, b: np.linalg.norm(a - b))
    n = int(res.n_steps)
    assert n == len(ref) and n > 3
    np.testing.assert_array_equal(np.asarray(res.chosen[:n]), [r[0] for r in ref])
    np.testing.assert_array_equal(np.asarray(res.gain[:n]), [r[1] for r in ref])
    np.testing.assert_allclose(np.asarray(res.metric[:n]), [r[2] for r in ref], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(res.distance[:n]), [r[3] for r in ref], rtol=1e-5)
    assert np.all(np.asarray(res.chosen[n:]) == -1)
    assert not bool(res.overflow)
    np.testing.assert_array_equal(np.nonzero(np.asarray(res.marked))[0], sorted(marked))
    # Per-view gains partition the step's gain.
    np.testing.assert_array_equal(np.asarray(res.view_gain[:n]).sum(1), np.asarray(res.gain[:n]))


def test_greedy_stops_when_nothing_unseen_is_visible():
    ids_pv, pos = _synthetic(3)
    res = _run(ids_pv, pos, np.zeros(2))
    everything = np.unique(ids_pv[ids_pv >= 0])
    # Stopped by exhaustion: every visible voxel is marked, and no position has gain left.
    np.testing.assert_array_equal(np.nonzero(np.asarray(res.marked))[0], everything)
    assert int(res.n_steps) < 64 and not bool(res.overflow)
    # With nothing visible at all the loop takes no step.
    empty = _run(np.full_like(ids_pv, -1), pos, np.zeros(2))
    assert int(empty.n_steps) == 0 and np.all(np.asarray(empty.chosen) == -1)


def test_greedy_budget_sets_overflow():
    ids_pv, pos = _synthetic(4)
    res = _run(ids_pv, pos, np.zeros(2), max_steps=2)
    assert int(res.n_steps) == 2 and bool(res.overflow)


def test_greedy_keepout_distance_matches_reference():
    ids_pv, pos = _synthetic(5)
    pos = pos[np.linalg.norm(pos, axis=1) > 12]
    ids_pv = ids_pv[: len(pos)]
    center, radius = np.zeros(2, np.float32), np.float32(10.0)
    res = _run(ids_pv, pos, np.array([45.0, 0.0]), keepout=True, center=center, radius=radius)
    ref, _ = _reference_greedy(
        ids_pv, pos, np.array([45.0, 0.0]), 1, 1.0,
        lambda a, b: float(paths.path_length(a, b, center, radius)))
    n = int(res.n_steps)
    np.testing.assert_array_equal(np.asarray(res.chosen[:n]), [r[0] for r in ref])
    np.testing.assert_allclose(np.asarray(res.distance[:n]), [r[3] for r in ref], rtol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="PlannerConfig.grid_spacing_m"):
        planning.PlannerConfig(grid_spacing_m=0.0)
    with pytest.raises(ValueError, match="PlannerConfig.gain"):
        planning.PlannerConfig(gain="entropy")
    with pytest.raises(ValueError, match="PlannerConfig.depth"):
        planning.PlannerConfig(gain="first", depth=3)
    with pytest.raises(ValueError, match="PlannerConfig.tilts_deg"):
        planning.PlannerConfig(tilts_deg=(-100.0,))
    assert planning.PlannerConfig().n_views == 16
