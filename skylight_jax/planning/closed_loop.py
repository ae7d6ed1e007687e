"""Closed-loop planning (beyond the paper): after each waypoint its views are really
scanned, put into the model, and the views re-scored before the next greedy choice.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.planning.greedy import greedy_select
from skylight_jax.planning.route import pick_distances, tour_length_m
from skylight_jax.planning.scoring import position_voxel_ids, score_views, scoring_model
from skylight_jax.voxels import traversal

__all__ = ["closed_loop_plan"]


def _take(poses, idx):
    """The views `idx` (k,) of flat (n,) poses, as numpy."""
    idx = np.asarray(idx, np.int64)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[idx], poses)


def _score_subset(model, flat_poses, idx, kw, block: int) -> np.ndarray:
    """`score_views` of the flat views `idx` (k,), `block` views per call (the last call
    padded with its last view), so every call has one shape: (k, M) int32."""
    out = []
    for s in range(0, len(idx), block):
        part = np.asarray(idx[s:s + block], np.int64)
        padded = np.concatenate([part, np.repeat(part[-1:], block - len(part))])
        out.append(np.asarray(score_views(model, _take(flat_poses, padded), **kw))[:len(part)])
    return np.concatenate(out) if out else np.zeros((0, 0), np.int32)


_ROW_BLOCK = 8  # positions per `position_voxel_ids` call when only some are re-scored


def _update_rows(ids, view_of, vids, rows, v):
    """Recomputes `ids` / `view_of` rows (in place) of the positions `rows` from the view ids
    `vids` (P*V, M), `_ROW_BLOCK` positions per call (one compiled shape)."""
    rows = np.asarray(rows, np.int64)
    m = vids.shape[1]
    for s in range(0, len(rows), _ROW_BLOCK):
        part = rows[s:s + _ROW_BLOCK]
        padded = np.concatenate([part, np.repeat(part[-1:], _ROW_BLOCK - len(part))])
        block = vids.reshape(-1, v, m)[padded]
        i, w = runtime.call(position_voxel_ids, jnp.asarray(block))
        ids[part] = np.asarray(i)[:len(part)]
        view_of[part] = np.asarray(w)[:len(part)]


def closed_loop_plan(model, grid, flat_poses, view_ids, geo, rows, cfg, sspec, observe):
    """Closed-loop greedy planning (beyond the paper): after each chosen waypoint its views
    are really scanned (`observe`), put into the model (their returns, or carved:
    `PlannerConfig.closed_update`), and the views re-scored.

    Each step takes the position maximising gain / distance (`greedy_select` for one step,
    so the metric and its ties are the open loop's) among those not yet visited, on the
    current model, counting only voxels no visited position's views were predicted to see
    (as the open loop marks them: a voxel the real scan did not reach stays UNSEEN, and
    without this every position that predicts it would be chased for it). So the closed loop
    differs from the open one only by what the carving changed, and with scans that see
    exactly what was predicted it makes the open loop's choices.
    With ``cfg.rescore == "all"`` every view is re-scored after each carve. With "changed"
    only the views holding a voxel whose state changed are: a view's ids can change
    otherwise only when an EMPTY voxel on a ray before its stop became OCCUPIED, which only
    removes ids, so the stale gains are upper bounds; after such a transition the views are
    marked stale and the chosen position's views are re-scored before it is taken (a
    lazy-greedy check). Both give the same choices.
    Returns (seq, info): seq the greedy records (as in the open loop, numpy), info
    {"steps", "rescore", "rescored_views", "rechecked_positions", "rechecks_changed",
    "changed_voxels", "budget_stopped", "overflow", "timings"}.
    """
    st = _LoopState(model, grid, view_ids, geo, cfg, sspec)
    seq = {k: [] for k in ("position", "gain", "metric", "distance_m", "view_gain")}
    cur, row = geo.start, 0
    while True:
        t0 = time.perf_counter()
        best, step = _select(st, flat_poses, cur, rows, row)
        st.t["select_s"] += time.perf_counter() - t0
        if best is None:
            break
        if st.info["steps"] == cfg.max_steps:
            st.info["overflow"] = True
            break
        if cfg.max_path_m is not None:
            picks = np.asarray(seq["position"] + [best])
            if tour_length_m(pick_distances(geo, picks), cfg.tour) > cfg.max_path_m:
                st.info["budget_stopped"] = True
                break
        vg = np.asarray(step.view_gain[0])
        for k, val in (("position", best), ("gain", step.gain[0]), ("metric", step.metric[0]),
                       ("distance_m", step.distance[0]), ("view_gain", vg)):
            seq[k].append(np.asarray(val))
        st.info["steps"] += 1
        old, changed = _observe_and_update(st, flat_poses, best, vg, observe)
        t0 = time.perf_counter()
        st.visited[best] = True
        st.tried[st.ids[best][st.ids[best] >= 0]] = True
        cur, row = geo.positions[best], best + 1
        _rescore(st, flat_poses, old, changed)
        st.t["rescore_s"] += time.perf_counter() - t0
    v = cfg.n_views
    seq = {k: np.asarray(a) for k, a in seq.items()}
    if not st.info["steps"]:
        seq = {"position": np.zeros(0, np.int32), "gain": np.zeros(0, np.int32),
               "metric": np.zeros(0, np.float32), "distance_m": np.zeros(0, np.float32),
               "view_gain": np.zeros((0, v), np.int32)}
    st.info["timings"] = st.t
    return seq, st.info


class _LoopState:
    """The closed loop's state between steps (host arrays, updated in place)."""

    def __init__(self, model, grid, view_ids, geo, cfg, sspec):
        p, v = geo.positions.shape[0], cfg.n_views
        self.grid, self.geo, self.cfg, self.p, self.v = grid, geo, cfg, p, v
        self.kw = dict(grid=grid, spec=sspec, gain=cfg.gain, depth=cfg.depth)
        self.model = jnp.asarray(model)
        self.smodel = jnp.asarray(scoring_model(self.model, cfg))  # what views are scored on
        self.vids = np.array(view_ids)
        self.m = self.vids.shape[1]
        ids = runtime.call(position_voxel_ids, jnp.asarray(self.vids.reshape(p, v, self.m)))
        self.ids, self.view_of = (np.array(a) for a in ids)
        self.visited = np.zeros(p, bool)
        self.tried = np.zeros(grid.size + 1, bool)  # predicted seen by a visited position
        self.tried[grid.size] = True
        self.fresh = np.ones(p * v, bool)  # views whose ids are exact for the current model
        self.n_rays = None
        self.info = {"steps": 0, "rescore": cfg.rescore, "rescored_views": 0,
                     "rechecked_positions": 0, "rechecks_changed": 0, "changed_voxels": 0,
                     "budget_stopped": False, "overflow": False}
        self.t = {"select_s": 0.0, "observe_s": 0.0, "carve_s": 0.0, "rescore_s": 0.0}


def _select(st: _LoopState, flat_poses, cur, rows, row):
    """The next greedy pick (None when no position has gain left) and its `greedy_select`
    step, re-checking a pick whose gains are stale (upper bounds) until it is exact."""
    cfg, geo, grid, v = st.cfg, st.geo, st.grid, st.v
    while True:
        live = np.where(st.visited[:, None] | st.tried[np.where(st.ids >= 0, st.ids,
                                                                 grid.size)], -1, st.ids)
        step = runtime.call(greedy_select, live, st.view_of, geo.positions, cur, geo.center,
                            geo.radius, cfg.min_gain, cfg.min_distance_m,
                            None if rows is None else rows[row:row + 1],
                            n_voxels=grid.size, n_views=v, max_steps=1,
                            keepout=cfg.distance == "keepout")
        best = int(step.chosen[0]) if int(step.n_steps) else None
        if best is None or st.fresh[best * v:(best + 1) * v].all():
            return best, step
        st.info["rechecked_positions"] += 1
        own = np.arange(best * v, (best + 1) * v)
        new = _score_subset(st.smodel, flat_poses, own, st.kw, v)
        st.fresh[own] = True
        if np.array_equal(new, st.vids[own]):
            return best, step
        st.info["rechecks_changed"] += 1
        st.vids[own] = new
        _update_rows(st.ids, st.view_of, st.vids, [best], v)


def _observe_and_update(st: _LoopState, flat_poses, best, vg, observe):
    """Scans the pick's views (`observe`) and puts them into the model (returns binned, or
    carved: `PlannerConfig.closed_update`). Returns (the scoring model before, the flat ids
    of the voxels whose scoring state changed)."""
    cfg, v = st.cfg, st.v
    t0 = time.perf_counter()
    taken = np.flatnonzero(vg > 0) if cfg.views == "seeing" else np.arange(v)
    o, pts, ok = observe(_take(flat_poses, best * v + taken))
    st.t["observe_s"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    st.n_rays = len(ok) // max(len(taken), 1) if st.n_rays is None else st.n_rays
    o, pts, ok = _pad_rays(o, pts, ok, v * st.n_rays)  # one carve shape for every step
    old = np.asarray(st.smodel)
    if cfg.closed_update == "returns":
        o = pts  # zero-length rays: the returns are binned OCCUPIED, nothing is carved
    st.model = traversal.carve(st.grid, o, pts, model=st.model, valid=ok)
    st.smodel = jnp.asarray(scoring_model(st.model, cfg))
    changed = np.flatnonzero((np.asarray(st.smodel) != old).reshape(-1))
    st.info["changed_voxels"] += len(changed)
    st.t["carve_s"] += time.perf_counter() - t0
    return old, changed


def _rescore(st: _LoopState, flat_poses, old, changed):
    """Re-scores the views the changed voxels can affect (every view with ``rescore="all"``
    or when a voxel turned UNSEEN), and marks stale what may hold upper bounds."""
    cfg, grid, p, v = st.cfg, st.grid, st.p, st.v
    # With surface_unknown an EMPTY voxel can turn UNSEEN, which can add ids anywhere:
    # stale gains are no upper bounds then, so every view is re-scored.
    back = cfg.surface_unknown and (np.asarray(st.smodel).reshape(-1)[changed]
                                    == traversal.UNSEEN).any()
    if cfg.rescore == "all" or back:
        st.vids = np.array(score_views(st.smodel, flat_poses, **st.kw))
        ids = runtime.call(position_voxel_ids, jnp.asarray(st.vids.reshape(p, v, st.m)))
        st.ids, st.view_of = (np.array(a) for a in ids)
        st.info["rescored_views"] += p * v
        st.fresh[:] = True
        return
    mask = np.zeros(grid.size + 1, bool)
    mask[changed] = True
    hit = mask[np.where(st.vids >= 0, st.vids, grid.size)].any(axis=1)
    hit &= ~np.repeat(st.visited, v)
    idx = np.flatnonzero(hit)
    if len(idx):
        st.vids[idx] = _score_subset(st.smodel, flat_poses, idx, st.kw,
                                     runtime.policy().view_chunk)
        _update_rows(st.ids, st.view_of, st.vids, np.unique(idx // v), v)
    st.info["rescored_views"] += len(idx)
    if (old.reshape(-1)[changed] == traversal.EMPTY).any():  # EMPTY -> OCCUPIED
        st.fresh[:] = False
    st.fresh[idx] = True


def _pad_rays(origins, points, valid, n: int):
    """Pads a scan to `n` rays with copies of its last ray (carving is idempotent and does
    not depend on ray order, so copies change nothing)."""
    k = len(valid)
    if k >= n or k == 0:
        return origins, points, valid
    rep = np.concatenate([np.arange(k), np.full(n - k, k - 1)])
    return (np.asarray(origins, np.float32)[rep], np.asarray(points, np.float32)[rep],
            np.asarray(valid, bool)[rep])
