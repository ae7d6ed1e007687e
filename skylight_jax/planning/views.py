"""Informed next-best-view rover planning from a prior (lander) voxel model (paper sections
3.3 and 4.5), as one straight line of stages, each in its own module:

1. `candidates`: a square grid of rover positions over the area of interest, without the pit
   and its keep-out ring (snapped to passable cells in terrain mode); 8 pans x 2 tilts each.
2. `scoring`: for every candidate view, the flat ids of the voxels it would newly see, from
   the one traversal kernel (`traversal.visible_unseen_jit`), then each position's ids over
   its views, deduplicated, with the view that first sees each id.
3. `greedy`: the position maximising gain / distance, as one jitted `lax.while_loop`.
4. `closed_loop` (``mode="closed"``, beyond the paper): re-plan after every waypoint on the
   model its real scans updated.
5. `route`: the budget cut (``max_path_m``), the tour from the start and the route.

`plan_rover_views` composes them and returns a `RoverPlan`.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.planning.candidates import (
    Candidates,
    candidate_poses,
    candidate_positions,
    no_candidates_message,
    rover_config,
    terrain_candidates,
)
from skylight_jax.planning.closed_loop import closed_loop_plan
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.planning.greedy import greedy_select
from skylight_jax.planning.route import budget_keep, pick_distances, prefix_lengths, route_views
from skylight_jax.planning.scoring import (
    position_voxel_ids,
    score_views,
    scoring_model,
    scoring_spec,
)
from skylight_jax.sensing import sensors
from skylight_jax.terrain import paths
from skylight_jax.voxels.grid import VoxelGrid

__all__ = ["RoverPlan", "plan_rover_views"]


class RoverPlan(NamedTuple):
    """An informed rover plan (host values; `views` is a `sensors.Pose`).

    waypoints: (n, 3) float32 chosen sensor positions in visiting order, metres.
    views: `sensors.Pose` (m,) the views to capture, grouped by waypoint in visiting order.
    view_waypoint: (m,) int32 index into `waypoints` of each view.
    start: (3,) float32 the start position (the landing site), metres.
    path: (k, 2) float64 route polyline start -> waypoints, metres (for plots).
    path_length_m: float, the route length along the keep-out-aware legs.
    greedy_path_length_m: float, the same route in greedy (unreordered) order.
    records: dict of (steps,) numpy arrays per greedy step, in greedy order:
        "position" (index into candidates), "gain", "metric", "distance_m".
    candidates: (P, 3) float32 candidate positions; n_candidate_views: int.
    predicted_seen: int, voxels predicted newly seen by the plan.
    overflow: bool, the greedy budget ran out with gain left.
    timings: dict of stage seconds.
    tour: the tour record (`plan_rover_views`); terrain: the terrain-mode record.
    mode: "open" or "closed" (`PlannerConfig.mode`).
    budget: None without `PlannerConfig.max_path_m`, else {"max_path_m", "stopped" (the
        budget cut the greedy sequence), "waypoints_unbudgeted", "waypoints"}.
    closed: the closed loop's record (`closed_loop_plan` info) or None.
    open_records: in closed mode, the open-loop greedy records on the same lander model
        (as `records`, unbudgeted), else None.
    view_index: (m,) int64 flat candidate view (position * n_views + view) of each view.
    records also hold "view_gain" (steps, n_views) and "prefix_path_m" (steps,): the route
    length of the first j picks along the planning distances in the tour the route takes
    (`route.prefix_lengths`), the length the budget is held to; its last entry is the
    route's tour.
    """

    waypoints: np.ndarray
    views: object
    view_waypoint: np.ndarray
    start: np.ndarray
    path: np.ndarray
    path_length_m: float
    greedy_path_length_m: float
    records: dict
    candidates: np.ndarray
    n_candidate_views: int
    predicted_seen: int
    overflow: bool
    timings: dict
    tour: dict | None = None
    terrain: dict | None = None
    mode: str = "open"
    budget: dict | None = None
    closed: dict | None = None
    open_records: dict | None = None
    view_index: np.ndarray | None = None


def plan_rover_views(model, grid: VoxelGrid, scene, start, cfg: PlannerConfig | None = None,
                     *, spec=None, rover=None, terrain=None, hazard_map=None,
                     observe=None) -> RoverPlan:
    """Plan rover waypoints and views that fill the holes of a prior voxel model.

    model: (nx, ny, nz) uint8 voxel states (UNSEEN / EMPTY / OCCUPIED), e.g. the lander's.
    grid: its `VoxelGrid`; scene: the `Scene` (target bounds, pit, terrain height).
    start: (2,) or (3,) float, metres, where the rover starts (the landing site).
    cfg: `PlannerConfig`; spec: the rover lidar (default `sensors.ROVER_LIDAR`); scoring uses
    it subsampled to `cfg.score_resolution` rays per side. rover: the vehicle
    (`trajectories.NaiveRoverConfig`: mast height, keep-out width; default its defaults).
    terrain: `hazards.TerrainConfig` for ``cfg.distance == "terrain"`` (default its
    defaults); hazard_map: the planning `hazards.HazardMap` (default: the model's,
    `hazards.model_hazard_map`).
    Returns a `RoverPlan`; its `tour` holds the tour lengths {"nn_m", "optimized_m",
    "jax_m", "reference_m"} (metres on the planning distances; None where not computed),
    "solver" (`route.tour_order`) and "orders" {"nn", "optimized"}: permutations of [start,
    greedy picks...]; and, in terrain mode, `terrain` holds {"map", "frame", "dropped",
    "snapped", "route"}.
    observe: for ``cfg.mode == "closed"`` (required there): the rover's real scans of some
    candidate views, ``observe(poses) -> (origins (r, 3), points (r, 3), valid (r,))`` for a
    `sensors.Pose` (k,) of one waypoint's views, k * n_rays rays in view order (e.g. cast
    against the true mesh, `scenarios`).
    """
    cfg = PlannerConfig() if cfg is None else cfg
    spec = sensors.ROVER_LIDAR if spec is None else spec
    rover = rover_config(rover)
    model, start = _checked_inputs(model, grid, scene, start, cfg, rover, observe)
    clock = _Clock()
    geo = _candidate_set(model, grid, scene, start, cfg, rover, (terrain, hazard_map), clock)
    p, v = geo.positions.shape[0], cfg.n_views
    poses = candidate_poses(geo.positions, cfg)
    flat_poses = jax.tree_util.tree_map(lambda x: x.reshape((p * v,) + x.shape[2:]), poses)
    sspec = scoring_spec(spec, cfg)
    view_ids = clock("score_s", _score_all, model, grid, flat_poses, sspec, cfg, p)
    rows = None if geo.terrain is None else geo.terrain["dmat"][:, 1:]
    seq, overflow = clock("greedy_s", _greedy_sequence, view_ids, geo, rows, grid, cfg)
    closed, open_seq = None, None
    if cfg.mode == "closed":
        open_seq = seq
        seq, closed = clock("closed_s", closed_loop_plan, model, grid, flat_poses, view_ids,
                            geo, rows, cfg, sspec, observe)
        overflow = closed.pop("overflow")
        clock.timings.update({f"closed_{k}": s for k, s in closed.pop("timings").items()})
    kept, route, budget = clock("tour_s", _budgeted_route, seq, open_seq, closed, poses, geo,
                                cfg)
    plan = RoverPlan(
        waypoints=route["waypoints"], views=route["views"],
        view_waypoint=route["view_waypoint"], start=start, path=route["path"],
        path_length_m=float(route["path_length_m"]),
        greedy_path_length_m=float(route["greedy_length_m"]),
        records={k: kept[k] for k in ("position", "gain", "metric", "distance_m",
                                      "view_gain", "prefix_path_m")},
        candidates=geo.positions, n_candidate_views=p * v,
        predicted_seen=int(np.sum(kept["gain"])), overflow=overflow, timings=clock.timings,
        tour=route["tour"], terrain=route["terrain"], mode=cfg.mode, budget=budget,
        closed=closed, open_records=open_seq, view_index=route["view_index"])
    clock.timings["route_s"] = clock.since_last()
    return plan


class _Clock:
    """Seconds per named stage, into `timings`."""

    def __init__(self):
        self.timings: dict[str, float] = {}
        self._last = time.perf_counter()

    def since_last(self) -> float:
        now = time.perf_counter()
        out, self._last = now - self._last, now
        return out

    def __call__(self, name, fn, *args):
        self.since_last()
        out = fn(*args)
        self.timings[name] = self.since_last()
        return out


def _checked_inputs(model, grid, scene, start, cfg, rover, observe):
    """The model as a jax array and the start as (3,) float32 at mast height; ValueError on
    API misuse."""
    if cfg.mode == "closed" and observe is None:
        raise ValueError("plan_rover_views: mode='closed' needs observe (the rover's real "
                         "scans)")
    model = jnp.asarray(model)
    if model.shape != tuple(grid.shape):
        raise ValueError(f"model must have the grid's shape {grid.shape}, got {model.shape}")
    start = np.asarray(start, np.float32).reshape(-1)
    if start.shape[0] not in (2, 3) or not np.all(np.isfinite(start)):
        raise ValueError(f"start must be 2 or 3 finite numbers, got {start!r}")
    if start.shape[0] == 2:
        z = float(np.asarray(scene.terrain_height(start[None].astype(np.float64)))[0])
        start = np.array([start[0], start[1], z + rover.mast_height_m], np.float32)
    return model, start


def _candidate_set(model, grid, scene, start, cfg, rover, on_map, clock) -> Candidates:
    """The candidate positions (on the terrain's passable cells in terrain mode; on_map:
    (`hazards.TerrainConfig` or None, the planning `HazardMap` or None))."""
    terrain, hazard_map = on_map
    cand = candidate_positions(scene, cfg, rover=rover)
    center = np.asarray(scene.pit_center, np.float32)[:2]
    radius = np.float32(paths.keepout_radius(float(scene.pit_radius), rover.keepout_width_m))
    on_terrain = None
    if not len(cand):
        raise ConfigError(no_candidates_message(cfg, rover, float(radius), None))
    if cfg.distance == "terrain":
        on_terrain = terrain_candidates(model, grid, scene, start, cand, rover, terrain,
                                        hazard_map, center, float(radius))
        cand = on_terrain["candidates"]
        clock.timings["terrain_s"] = clock.since_last()
        if not len(cand):
            raise ConfigError(no_candidates_message(cfg, rover, float(radius), on_terrain))
    return Candidates(cand, start, center, radius, on_terrain)


def _score_all(model, grid, flat_poses, sspec, cfg, p):
    """(P * V, M) int32 view ids of every candidate view on the scoring model."""
    if not p:
        return jnp.full((0, sspec.n_rays * cfg.depth), -1, jnp.int32)
    view_ids = score_views(jnp.asarray(scoring_model(model, cfg)), flat_poses, grid=grid,
                           spec=sspec, gain=cfg.gain, depth=cfg.depth)
    return view_ids.block_until_ready()


def _greedy_sequence(view_ids, geo: Candidates, rows, grid, cfg):
    """The open-loop greedy records (numpy, greedy order) and the overflow flag."""
    p, v = geo.positions.shape[0], cfg.n_views
    ids, view_of = runtime.call(position_voxel_ids, view_ids.reshape(p, v, -1))
    res = runtime.call(greedy_select, ids, view_of, geo.positions, geo.start, geo.center,
                       geo.radius, cfg.min_gain, cfg.min_distance_m, rows, n_voxels=grid.size,
                       n_views=v, max_steps=cfg.max_steps,
                       keepout=cfg.distance == "keepout")
    res = jax.tree_util.tree_map(np.asarray, res)
    n = int(res.n_steps)
    seq = {"position": res.chosen[:n], "gain": res.gain[:n], "metric": res.metric[:n],
           "distance_m": res.distance[:n], "view_gain": res.view_gain[:n]}
    return seq, bool(res.overflow)


def _budgeted_route(seq, open_seq, closed, poses, geo: Candidates, cfg):
    """The picks kept under `cfg.max_path_m` and their route: (kept records, route, budget
    record or None). The cut uses the prefix tour estimate, then drops picks while the real
    route still exceeds the budget."""
    for s in (seq, open_seq):
        if s is not None:
            s["prefix_path_m"] = prefix_lengths(pick_distances(geo, s["position"]), cfg.tour)
    n_all = len(seq["position"])
    keep = budget_keep(seq["prefix_path_m"], cfg.max_path_m)
    while True:
        kept = {k: a[:keep] for k, a in seq.items()}
        route = route_views(kept, poses, geo, cfg)
        if cfg.max_path_m is None or route["path_length_m"] <= cfg.max_path_m or keep == 0:
            break
        keep -= 1  # the route came out longer than its tour estimate: drop the last pick
    if cfg.tour == "opt":  # the kept picks' route is their own tour: measure along it
        orders = route["tour"]["orders"]
        kept["prefix_path_m"] = prefix_lengths(pick_distances(geo, kept["position"]), "opt",
                                               orders.get("optimized", orders["nn"]))
    budget = None
    if cfg.max_path_m is not None:
        stopped = keep < n_all or bool(closed and closed["budget_stopped"])
        budget = {"max_path_m": float(cfg.max_path_m), "stopped": stopped,
                  "waypoints_unbudgeted": n_all, "waypoints": keep}
    return kept, route, budget
