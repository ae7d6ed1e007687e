"""Driving a plan on the true terrain: a rover that detects hazards as it goes and re-routes.

A plan is made on a map the rover believes (the lander model's hazard map for the informed
rover; for the naive rover, which has no prior, a map that holds every cell passable). The
drive happens on the ground-truth map (`hazards.truth_hazard_map`, from the true terrain):

1. The rover starts at the landing site and sees the true map within
   `TerrainConfig.detection_range_m` of where it stands (a disk of cells, updated at every
   cell it enters): its known map is the planning map with those cells replaced by truth.
2. For each waypoint in the plan's order it plans the shortest path on its known map
   (`geodesic.distance_field` from the waypoint, followed downhill) and drives it cell by
   cell. When a newly seen hazard blocks the rest of that path, it re-plans from where it
   stands (a *re-route*, counted, and its position recorded).
3. A waypoint whose cell turns out impassable is moved to the nearest passable, reachable
   cell within `TerrainConfig.snap_radius_m` (counted as *snapped*); if there is none, or
   the waypoint cannot be reached on the known map, it is skipped with its views (counted:
   never a silent drop, never an infinite path).
4. The views of a reached waypoint are taken where the rover really stops, at the true
   terrain height plus the mast: the waypoint itself when its own cell was reached (the
   rover drives the last fraction of a cell to it; the path's vertices are cell centres, so
   its length leaves out that <= 0.36 m), the centre of the cell it was snapped to otherwise.

Every move is between cells the rover has seen (the detection range is larger than a
move), so the executed path crosses no true hazard cell; `hazard_cells_crossed` counts them
on the truth map anyway, as a check, for executed and planned paths alike. The cells are
tested where the rover's centre goes; each cell's flags stand for its footprint window
(`hazards` module doc, step item 5: what that misses, and why).

Host-side (numpy) control flow around the jitted distance-field kernel: a drive has a
data-dependent number of moves and re-plans, like a real rover's loop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.terrain import geodesic, hazards, illumination

__all__ = ["Drive", "drive", "rover_frame", "model_map", "polyline_cells",
           "hazard_cells_crossed", "nearest_cell"]

# Cells of map kept around points outside the target area (the landing site), metres.
FRAME_MARGIN_M = 5.0


def rover_frame(grid, points=(), margin_m: float = FRAME_MARGIN_M):
    """The map the rover drives on: the voxel grid's x-y columns (the target area), grown on
    the same cell lattice to hold `points` (e.g. the landing site, which lies outside the
    target area in the paper's geometry) with `margin_m` metres around them.

    grid: `grid.VoxelGrid`; points: (k, 2+) metres. Returns a `hazards.MapFrame`.
    """

    base = hazards.MapFrame.from_grid(grid)
    pts = np.asarray(points, np.float64).reshape(-1, np.shape(points)[-1] if len(
        np.shape(points)) else 2)[:, :2]
    if not len(pts):
        return base
    c = base.cell
    lo = np.minimum([base.x0, base.y0], pts.min(axis=0) - margin_m)
    hi = np.maximum([base.x0 + (base.nx - 1) * c, base.y0 + (base.ny - 1) * c],
                    pts.max(axis=0) + margin_m)
    di = np.ceil((np.array([base.x0, base.y0]) - lo) / c - 1e-9).astype(int)
    dj = np.ceil((hi - np.array([base.x0 + (base.nx - 1) * c, base.y0 + (base.ny - 1) * c]))
                 / c - 1e-9).astype(int)
    return hazards.MapFrame(base.x0 - di[0] * c, base.y0 - di[1] * c, c,
                            int(base.nx + di[0] + dj[0]), int(base.ny + di[1] + dj[1]))


def model_map(model, grid, frame, cfg, *, keepout_center, keepout_radius):
    """The hazard map of a voxel model on a (possibly larger) rover frame: the model's
    surface (`hazards.surface_from_model`) placed in the frame, unknown outside the grid,
    heights quantized to the voxel (`hazards.hazard_map`)."""

    base = hazards.MapFrame.from_grid(grid)
    height, known = (np.asarray(a) for a in runtime.call(hazards.surface_from_model, model, grid))
    oi = int(round((base.x0 - frame.x0) / frame.cell))
    oj = int(round((base.y0 - frame.y0) / frame.cell))
    h = np.full(frame.shape, np.nan, np.float32)
    k = np.zeros(frame.shape, bool)
    h[oi:oi + base.nx, oj:oj + base.ny] = height
    k[oi:oi + base.nx, oj:oj + base.ny] = known
    hm = hazards.hazard_map(h, k, frame, cfg, keepout_center=keepout_center,
                            keepout_radius=keepout_radius, quantization_m=grid.voxel_size)
    if cfg.shadow_elevation_deg is None:
        return hm

    sun = illumination.sun_direction(cfg.shadow_azimuth_deg, cfg.shadow_elevation_deg)
    ok = k & np.isfinite(h)
    shadow = np.zeros(frame.shape, bool)
    if ok.any():
        pts = np.concatenate([frame.centers()[ok], (h[ok] + cfg.panel_height_m)[:, None]],
                             axis=1)
        pred = illumination.model_shadow_map(model, grid, pts, sun,
                                             offset=cfg.panel_height_m, unseen="unknown")
        shadow[ok] = pred[0] == illumination.SHADOW
    return hazards.with_shadows(hm, shadow)


def truth_shadow(scene, bvh, frame, cfg) -> np.ndarray:
    """(nx, ny) bool: the frame's cells in the mesh's shadow at the drive-time sun
    (`TerrainConfig.shadow_elevation_deg`; rays from the panel height above the true
    surface, against the whole scene)."""

    height, _ = hazards.surface_from_scene(scene, frame)
    pts = illumination.cell_points(height, frame, cfg.panel_height_m)
    sun = illumination.sun_direction(cfg.shadow_azimuth_deg, cfg.shadow_elevation_deg)
    lit = illumination.truth_shadow_map(bvh, pts, sun)
    return (lit[0] == illumination.SHADOW).reshape(frame.shape)


class Drive(NamedTuple):
    """One executed drive (host numpy values; xy in metres).

    path: (k, 2) float64 the executed polyline (cell centres where the heading changes,
        the start first). path_length_m: its length, metres (horizontal).
    planned_path: (q, 2) float64 the plan's route on the planning map, metres;
        planned_length_m its length (the route as planned, before anything was seen).
    stops: (n, 2) float64 where each waypoint's views were taken (nan for a skipped one).
    stop_distance_m: (n,) float64 metres driven when each waypoint was reached (nan if not).
    reached: (n,) bool per waypoint. snapped: (n,) bool, the waypoint was moved (to the
        nearest safe cell, or to the map's border cell when it lies off the map).
    reroutes: int, re-plans because a newly seen hazard blocked the path.
    reroute_xy: (r, 2) float64 where they happened. moves: int, cells entered.
    hazard_cells_crossed: int, cells of the executed path impassable on the truth map.
    start_in_hazard: bool, the landing site's own cell is a true hazard (the rover leaves it;
        that cell is not counted as crossed).
    fields: int, distance fields computed (a leg whose straight line is clear needs none).
    """

    path: np.ndarray
    path_length_m: float
    planned_path: np.ndarray
    planned_length_m: float
    stops: np.ndarray
    stop_distance_m: np.ndarray
    reached: np.ndarray
    snapped: np.ndarray
    reroutes: int
    reroute_xy: np.ndarray
    moves: int
    hazard_cells_crossed: int
    start_in_hazard: bool
    fields: int = 0


def _disk(radius_cells: float) -> np.ndarray:
    r = int(math.floor(radius_cells))
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    keep = di * di + dj * dj <= radius_cells * radius_cells
    return np.stack([di[keep], dj[keep]], axis=1)


def nearest_cell(ok: np.ndarray, ij, radius_cells: float):
    """The nearest True cell of `ok` ((nx, ny) bool) within `radius_cells` of ij, as an
    (i, j) tuple (ties: the first in row-major order), or None if there is none."""
    offs = _disk(radius_cells)
    order = np.argsort(np.hypot(offs[:, 0], offs[:, 1]), kind="stable")
    cells = np.asarray(ij, np.int64)[None] + offs[order]
    inside = ((cells[:, 0] >= 0) & (cells[:, 0] < ok.shape[0]) & (cells[:, 1] >= 0)
              & (cells[:, 1] < ok.shape[1]))
    cells = cells[inside]
    hit = np.flatnonzero(ok[cells[:, 0], cells[:, 1]])
    return None if not len(hit) else (int(cells[hit[0], 0]), int(cells[hit[0], 1]))


def _length(poly: np.ndarray) -> float:
    if len(poly) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))


def polyline_cells(poly, frame) -> np.ndarray:
    """The distinct cells (m, 2) int64 a polyline (k, 2) metres passes, sampled every
    quarter cell along each segment (so a diagonal step's corner cells are not counted)."""
    p = np.asarray(poly, np.float64).reshape(-1, 2)
    if len(p) == 0:
        return np.zeros((0, 2), np.int64)
    pts = [p[:1]]
    for a, b in zip(p[:-1], p[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / (frame.cell / 4))))
        t = (np.arange(1, n + 1) / n)[:, None]
        pts.append(a + t * (b - a))
    ij = frame.cell_of(np.concatenate(pts))
    return np.unique(ij, axis=0)


def hazard_cells_crossed(poly, frame, true_cost, *, skip_first: bool = False) -> int:
    """Number of distinct cells on a polyline that the truth map holds impassable."""
    cells = polyline_cells(poly, frame)
    if skip_first and len(poly):
        first = frame.cell_of(np.asarray(poly, np.float64)[:1])[0]
        cells = cells[np.any(cells != first, axis=1)]
    cost = np.asarray(true_cost)
    return int(np.sum(~np.isfinite(cost[cells[:, 0], cells[:, 1]])))


def _line_cells(a, b) -> list[tuple[int, int]]:
    """The cells a straight drive from the centre of cell a to that of cell b passes, in
    order (sampled every quarter cell; a and b included)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    n = max(1, int(math.ceil(4 * np.max(np.abs(b - a)))))
    t = np.arange(n + 1)[:, None] / n
    ij = np.floor(a + t * (b - a) + 0.5).astype(np.int64)
    keep = np.concatenate([[True], np.any(np.diff(ij, axis=0) != 0, axis=1)])
    return [(int(i), int(j)) for i, j in ij[keep]]


class _Rover:
    """The driving state: the known map, where the rover is, what it has done.

    The rover drives straight lines between the vertices of its route: a route is the
    geodesic cell path (`geodesic.extract_path`) pulled taut (a vertex is kept only where the
    straight drive to a later one would touch an impassable cell), and the rover enters
    every cell on those lines in order, seeing around it at each.
    """

    def __init__(self, start_ij, plan_cost, true_cost, frame, cfg, connectivity):
        self.frame = frame
        self.cell = float(frame.cell)
        self.conn = int(connectivity)
        self.truth = np.asarray(true_cost, np.float32)
        self.known = np.array(plan_cost, np.float32, copy=True)
        self.cur = (int(start_ij[0]), int(start_ij[1]))
        self.disk = _disk(cfg.detection_range_m / self.cell)
        self.start_in_hazard = not np.isfinite(self.truth[self.cur])
        self.visited = [self.cur]
        self.vertices = [self.cur]
        self.driven = 0.0
        self.fields = 0
        self.reroute_xy: list[np.ndarray] = []
        self.reveal()

    def reveal(self) -> None:
        i = self.disk[:, 0] + self.cur[0]
        j = self.disk[:, 1] + self.cur[1]
        ok = (i >= 0) & (i < self.known.shape[0]) & (j >= 0) & (j < self.known.shape[1])
        self.known[i[ok], j[ok]] = self.truth[i[ok], j[ok]]

    def vertex(self) -> None:
        """Marks the rover's cell as a vertex of the driven polyline."""
        last = self.vertices[-1]
        if last != self.cur:
            self.driven += self.cell * math.hypot(self.cur[0] - last[0], self.cur[1] - last[1])
            self.vertices.append(self.cur)

    def cost_for_paths(self) -> np.ndarray:
        """The known map, with the rover's own cell passable (it is standing there)."""
        c = self.known
        if not np.isfinite(c[self.cur]):
            c = c.copy()
            c[self.cur] = 1.0
        return c

    def clear(self, cells) -> bool:
        c = np.asarray(cells[1:], np.int64).reshape(-1, 2)
        return bool(np.all(np.isfinite(self.known[c[:, 0], c[:, 1]])))

    def settle(self, goal, radius_cells):
        """The goal itself if passable on the known map, else the nearest passable cell
        within the snap radius (None if there is none)."""
        return nearest_cell(np.isfinite(self.known), goal, radius_cells)

    def route(self, goal):
        """(cells from the rover to `goal`, rover first; the set of vertex cells) on the
        known map, or None if the goal cannot be reached there."""
        line = _line_cells(self.cur, goal)
        if self.clear(line):
            return line, {goal}
        cost = self.cost_for_paths()
        # A search bounded by twice the straight distance plus 20 m (half way round the
        # keep-out disk is ~1.6x its diameter) keeps short legs cheap on the big map; only when
        # the rover lies beyond it is the whole field computed.
        bound = 2.0 * self.cell * math.hypot(goal[0] - self.cur[0], goal[1] - self.cur[1]) + 20.0
        dist = None
        for limit in (bound, None):
            self.fields += 1
            dist = np.asarray(geodesic.distance_field(cost, np.asarray([goal]), cell=self.cell,
                                                      connectivity=self.conn, backend=None,
                                                      limit=limit))
            if np.isfinite(dist[self.cur]):
                break
        if not np.isfinite(dist[self.cur]):
            return None
        path = [tuple(int(v) for v in c) for c in geodesic.extract_path(
            dist, cost, self.cur, cell=self.cell, connectivity=self.conn)]
        if path[0] != self.cur:
            path = path[::-1]
        cells, verts, a = [self.cur], set(), 0
        while a < len(path) - 1:
            b = a + 1
            seg = _line_cells(path[a], path[b])
            while b + 1 < len(path):
                nxt = _line_cells(path[a], path[b + 1])
                if not self.clear(nxt):
                    break
                b, seg = b + 1, nxt
            cells.extend(seg[1:])
            verts.add(path[b])
            a = b
        return cells, verts

    def blocked(self, route, k) -> bool:
        rest = np.asarray(route[k:])
        return bool(np.any(~np.isfinite(self.known[rest[:, 0], rest[:, 1]])))


def _drive_to(rover: _Rover, target, snap_cells: float, frame) -> tuple:
    """Drives `rover` cell by cell toward the map cell `target` (snapped to a passable cell
    within `snap_cells`), re-planning whenever what it sees moves the goal or blocks the
    route. Returns (the goal it ended at or None when none is reachable, reroutes)."""
    reroutes = 0
    goal = rover.settle(target, snap_cells)
    found = None if goal is None else rover.route(goal)
    k = 0
    while found is not None and rover.cur != goal:
        route, verts = found
        k += 1
        rover.cur = route[k]
        rover.visited.append(rover.cur)
        rover.reveal()
        if rover.cur == goal:
            break
        if rover.cur in verts:
            rover.vertex()
        new_goal = rover.settle(target, snap_cells)
        if new_goal != goal or rover.blocked(route, k):
            rover.vertex()
            goal = new_goal
            found = None if goal is None else rover.route(goal)
            if found is not None:
                reroutes += 1
                rover.reroute_xy.append(frame.to_xy(np.asarray(rover.cur)))
            k = 0
    return goal, reroutes


def drive(start_xy, waypoints_xy, plan_map, true_map, frame, cfg, *,
          connectivity: int | None = None, planned_path=None) -> Drive:
    """Executes a tour of waypoints on the true terrain (module docstring).

    start_xy: (2,) metres, the landing site. waypoints_xy: (n, 2+) metres, in visiting order.
    plan_map, true_map: `hazards.HazardMap` (only `.cost` is used) of the planning map and of
    the truth, on `frame` (`hazards.MapFrame`). cfg: `hazards.TerrainConfig`
    (detection_range_m, snap_radius_m, connectivity). planned_path: (q, 2) metres, the
    plan's own route (default: the same drive on the planning map with nothing revealed).
    Raises `ConfigError` if the start lies outside the map.
    """
    conn = cfg.connectivity if connectivity is None else connectivity
    start_xy = np.asarray(start_xy, np.float64).reshape(-1)[:2]
    if not (np.all(np.isfinite(start_xy)) and bool(frame.inside(start_xy[None])[0])):
        raise ConfigError(f"terrain: the rover's start {start_xy.tolist()} lies outside the "
                          "hazard map (the target area)")
    wp = np.asarray(waypoints_xy, np.float64).reshape(-1, np.shape(waypoints_xy)[-1])[:, :2]
    plan_cost = np.asarray(plan_map.cost, np.float32)
    true_cost = np.asarray(true_map.cost, np.float32)
    start_ij = tuple(int(v) for v in frame.cell_of(start_xy[None])[0])
    rover = _Rover(start_ij, plan_cost, true_cost, frame, cfg, conn)
    snap_cells = cfg.snap_radius_m / frame.cell
    n = len(wp)
    stops = np.full((n, 2), np.nan)
    stop_distance = np.full(n, np.nan)
    reached = np.zeros(n, bool)
    snapped = np.zeros(n, bool)
    reroutes = 0
    inside = frame.inside(wp) if n else np.zeros(0, bool)
    for w in range(n):
        target = tuple(int(v) for v in frame.cell_of(wp[w][None])[0])
        goal, rerouted = _drive_to(rover, target, snap_cells, frame)
        reroutes += rerouted
        if goal is not None and rover.cur == goal:
            rover.vertex()
            reached[w] = True
            # A waypoint off the map (the naive lanes run past the target area) is driven to
            # the map's border cell: moved, so counted as snapped.
            exact = goal == target and bool(inside[w])
            snapped[w] = not exact
            stops[w] = wp[w] if exact else frame.to_xy(np.asarray(goal))
            stop_distance[w] = rover.driven
    cells = np.asarray(rover.visited, np.int64)
    path = frame.to_xy(np.asarray(rover.vertices, np.int64))
    crossed = int(np.sum(~np.isfinite(true_cost[cells[1:, 0], cells[1:, 1]]))) if len(
        cells) > 1 else 0
    if planned_path is None:
        planned = drive(start_xy, wp, plan_map, plan_map, frame, cfg, connectivity=conn,
                        planned_path=np.zeros((0, 2)))
        planned_path = planned.path
    planned_path = np.asarray(planned_path, np.float64).reshape(-1, 2)
    return Drive(
        path=path, path_length_m=_length(path), planned_path=planned_path,
        planned_length_m=_length(planned_path), stops=stops, stop_distance_m=stop_distance,
        reached=reached, snapped=snapped, reroutes=int(reroutes),
        reroute_xy=np.asarray(rover.reroute_xy, np.float64).reshape(-1, 2),
        moves=int(len(cells) - 1), hazard_cells_crossed=crossed,
        start_in_hazard=bool(rover.start_in_hazard), fields=int(rover.fields))
