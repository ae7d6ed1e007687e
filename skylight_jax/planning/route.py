"""The route of a plan: distances between picks, the tour (nearest neighbour or
optimised), the budget cut, and the waypoints, views and polyline in visiting order.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np

from skylight_jax.planning import tours
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.terrain import driving, paths

__all__ = ["budget_keep", "pick_distances", "prefix_lengths", "route_order", "route_views",
           "tour_length_m", "tour_order"]


def pick_distances(geo, chosen) -> np.ndarray:
    """(k + 1, k + 1) float64 planning distances, metres, between the start (row 0) and the
    candidates `chosen` (k,) in that order: keep-out-aware legs, or the terrain geodesics."""
    cand, start, center, radius, on_terrain = geo
    chosen = np.asarray(chosen, np.int64)
    if on_terrain is None:
        pts = np.concatenate([start[None, :2], cand[chosen, :2]]).astype(np.float64)
        return np.asarray(paths.pairwise_path_lengths(pts, center.astype(np.float64),
                                                      np.float64(radius)))
    sel = np.concatenate([[0], chosen + 1])
    return np.asarray(on_terrain["dmat"], np.float64)[np.ix_(sel, sel)]


def prefix_lengths(dmat: np.ndarray, mode: str, order=None) -> np.ndarray:
    """(k,) metres: the route length, along the planning distances, of the first j picks,
    j = 1..k, over a `pick_distances` matrix (picks in greedy order), for the route's tour
    `mode` (`PlannerConfig.tour`). "nn": the nearest-neighbour tour of those j picks, the
    route of a plan that keeps them. "opt": the optimized tour of all k picks (`order`,
    start first; default `route_order`'s) with the later picks left out: one tour search,
    not one per prefix (k searches cost ~100 times the route's own at paper scale); on
    distances that obey the triangle inequality it never shrinks as picks are added, and
    its last entry is the length of the route's tour."""
    k = dmat.shape[0] - 1
    if mode == "nn":
        return np.asarray([tour_length_m(dmat[: j + 1, : j + 1], "nn")
                           for j in range(1, k + 1)], np.float64)
    order = np.asarray(route_order(dmat, mode) if order is None else order, np.int64)
    return np.asarray([tours.tour_length(dmat, order[order <= j]) for j in range(1, k + 1)],
                      np.float64)


def tour_length_m(dmat: np.ndarray, mode: str) -> float:
    """Metres: the route's tour (`route_order`) from row 0 over a distance matrix."""
    return float(tours.tour_length(dmat, route_order(dmat, mode)))


# (solver, shape, digest of the matrix) -> `tours.optimize`'s result. fast-tsp's search is
# time-budgeted, so two searches of one matrix may differ on a busy machine: a plan's prefix
# lengths, budget cut and route must all see the same tour (and pay for one search).
_SEARCHES: dict = {}
_SEARCHES_MAX = 16


def _search(dmat: np.ndarray, mode: str):
    """`tours.optimize` over a (n, n) distance matrix for ``mode == "opt"`` (once per matrix
    in this process); None where the route's tour is nearest neighbour ("nn", or fewer than
    4 nodes)."""
    if mode == "nn" or len(dmat) < 4:
        return None
    d = np.ascontiguousarray(dmat, np.float64)
    key = (tours.tour_solver(), d.shape, hashlib.sha256(d.tobytes()).digest())
    best = _SEARCHES.get(key)
    if best is None:
        if len(_SEARCHES) >= _SEARCHES_MAX:
            _SEARCHES.clear()
        best = _SEARCHES[key] = tours.optimize(d, 0)
    return best


def route_order(dmat: np.ndarray, mode: str) -> np.ndarray:
    """The route's visiting order (start first) over a (n, n) distance matrix: the order
    `tour_order` gives, without its record (no fast-tsp reference)."""
    best = _search(dmat, mode)
    if best is None:
        return paths.nearest_neighbour_order(dmat, 0)
    return np.asarray(best["optimized"].order)


def budget_keep(prefix_m: np.ndarray, budget: float | None) -> int:
    """Greedy picks kept under a route budget: the sequence stops before the first pick whose
    prefix route (`prefix_lengths`) would exceed `budget` metres (None: all)."""
    over = np.flatnonzero(np.asarray(prefix_m) > budget) if budget is not None else []
    return int(over[0]) if len(over) else len(prefix_m)


def route_views(seq: dict, poses, geo, cfg: PlannerConfig) -> dict:
    """The visiting order, views and route of the greedy picks `seq` (records in greedy
    order): {"waypoints", "views", "view_waypoint", "view_index" (flat candidate view
    index of each view), "path", "path_length_m", "greedy_length_m", "tour", "terrain"}."""
    cand, start, center, radius, on_terrain = geo
    chosen = np.asarray(seq["position"], np.int64)
    n, v = len(chosen), cfg.n_views
    dmat = pick_distances(geo, chosen)
    pts = np.concatenate([start[None], cand[chosen]])
    # Reorder from the start: nearest neighbour (the paper), optionally improved.
    order, tour = tour_order(dmat, cfg.tour)
    tour["points"] = pts[:, :2].astype(np.float64)
    order = order[1:] - 1
    waypoints = cand[chosen[order]]
    view_gain = np.asarray(seq["view_gain"]).reshape(n, v)[order]
    keep = view_gain > 0 if cfg.views == "seeing" else np.ones_like(view_gain, bool)
    wp_idx, view_idx = np.nonzero(keep)
    pos_idx = chosen[order][wp_idx]
    views = jax.tree_util.tree_map(lambda x: x[pos_idx, view_idx], poses)
    route = np.concatenate([start[None], waypoints])
    if on_terrain is None:
        path = paths.route_polyline(route, center, float(radius))
        path_length = paths.route_length(route, center, float(radius))
        greedy_length = paths.route_length(np.concatenate([start[None], cand[chosen]]),
                                           center, float(radius))
        terrain_info = None
    else:
        hmap, frame, tcfg = on_terrain["map"], on_terrain["frame"], on_terrain["config"]
        planned = driving.drive(start[:2], waypoints[:, :2], hmap, hmap, frame, tcfg,
                                 planned_path=np.zeros((0, 2)))
        path, path_length = planned.path, planned.path_length_m
        greedy_length = float(np.sum(dmat[np.arange(n), np.arange(1, n + 1)])) if n else 0.0
        terrain_info = {k: on_terrain[k] for k in ("map", "frame", "config", "dropped",
                                                    "snapped")}
    return {"waypoints": waypoints, "views": views, "view_waypoint": wp_idx.astype(np.int32),
            "view_index": (pos_idx * v + view_idx).astype(np.int64), "path": path,
            "path_length_m": float(path_length), "greedy_length_m": float(greedy_length),
            "tour": tour, "terrain": terrain_info}


def tour_order(dmat: np.ndarray, mode: str) -> tuple[np.ndarray, dict]:
    """The visiting order (start first) and the tour record over a (n, n) distance matrix:
    {"nn_m", "optimized_m" (the route's tour), "jax_m" (the JAX 2-opt + Or-opt search's),
    "reference_m" (fast-tsp's), metres or None where not computed, "solver" (which found the
    route's tour: "jax" or "fast-tsp"; None for nearest neighbour), "orders"}."""

    nn = paths.nearest_neighbour_order(dmat, 0)
    record = {"nn_m": tours.tour_length(dmat, nn), "optimized_m": None, "jax_m": None,
              "reference_m": None, "solver": None, "orders": {"nn": nn}}
    best = _search(dmat, mode)
    if best is None:
        return nn, record
    record.update(optimized_m=float(best["optimized"].length),
                  jax_m=float(best["jax"].length), solver=best["solver"])
    record["orders"]["optimized"] = np.asarray(best["optimized"].order)
    if best["fast_tsp"] is not None:
        record["reference_m"] = float(best["fast_tsp"].length)
    elif tours.fast_tsp_available():  # the JAX search chose (an accelerator): the peer anyway
        record["reference_m"] = float(tours.reference(dmat, 0).length)
    return np.asarray(best["optimized"].order), record
