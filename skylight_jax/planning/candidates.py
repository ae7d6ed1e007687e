"""Candidate rover views: a grid of positions around the pit (or snapped to the
terrain's passable cells) and the pan/tilt views at each (paper section 4.5).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from skylight_jax.core.errors import ConfigError
from skylight_jax.missions import trajectories
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.sensing import sensors
from skylight_jax.terrain import driving, geodesic, hazards, paths

__all__ = ["Candidates", "candidate_count", "candidate_poses", "candidate_positions", "grid_axis",
           "no_candidates_message", "rover_config", "terrain_candidates"]


class Candidates(NamedTuple):
    """The candidate set a plan is chosen from, and the geometry its distances use.

    positions: (P, 3) float32 sensor positions, metres; start: (3,) float32; center: (2,)
    float32 the keep-out disk's centre and radius: float32 its radius, metres; terrain: None
    (planar distances) or the terrain record of `candidates.terrain_candidates`.
    """

    positions: np.ndarray
    start: np.ndarray
    center: np.ndarray
    radius: np.float32
    terrain: dict | None



def candidate_positions(scene, cfg: PlannerConfig, *, rover=None) -> np.ndarray:
    """Candidate rover sensor positions over the target area, outside the keep-out disk.

    The grid has `cfg.grid_spacing_m` squares centred in the target area
    (`scene.target_bounds`); positions with r < pit_radius + keepout_width from the pit
    centre are dropped. With `cfg.ring_spacing_m` > 0, positions on a circle just outside
    the keep-out disk follow the grid's. z is the terrain height plus the mast height.
    rover: the vehicle, `trajectories.NaiveRoverConfig` (keepout_width_m, mast_height_m); default
    its defaults. Returns (P, 3) float32, metres.
    """
    rover = rover_config(rover)
    xy = _candidate_xy(scene, cfg, rover)
    z = np.asarray(scene.terrain_height(xy), np.float64) + rover.mast_height_m
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


def grid_axis(lo: float, hi: float, s: float) -> tuple[int, float]:
    """(cells, offset) of the candidate grid on [lo, hi]: cell i is centred at
    ``offset + (i + 0.5) * s``, so the grid is symmetric about the interval's centre."""
    n = max(1, int(math.floor((hi - lo) / s + 1e-9)))
    return n, lo + (hi - lo - n * s) / 2


def _ring_points(r_keep: float, cfg: PlannerConfig) -> tuple[float, int]:
    """(radius, points) of the candidate ring just outside the keep-out disk; 0 points when
    off. The count saturates at 2**62 (a spacing of 1e-300 m asks for ~1e302)."""
    if cfg.ring_spacing_m <= 0:
        return 0.0, 0
    r_ring = r_keep * (1 + 1e-4)
    n = 2 * math.pi * r_ring / cfg.ring_spacing_m
    return r_ring, max(3, math.ceil(n)) if n < 2**62 else 2**62


def _candidate_xy(scene, cfg: PlannerConfig, rover) -> np.ndarray:
    """(P, 2) float64 candidate positions of `candidate_positions`, metres."""
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    s = cfg.grid_spacing_m
    nx, ox = grid_axis(xmin, xmax, s)
    ny, oy = grid_axis(ymin, ymax, s)
    xs = ox + (np.arange(nx) + 0.5) * s
    ys = oy + (np.arange(ny) + 0.5) * s
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    center = np.asarray(scene.pit_center, np.float64)[:2]
    r_keep = paths.keepout_radius(float(scene.pit_radius), rover.keepout_width_m)
    xy = xy[np.linalg.norm(xy - center, axis=1) >= r_keep]
    r_ring, n = _ring_points(r_keep, cfg)
    if n:
        ang = 2 * math.pi * np.arange(n) / n
        ring = center + r_ring * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        inside = ((ring[:, 0] >= xmin) & (ring[:, 0] <= xmax) & (ring[:, 1] >= ymin)
                  & (ring[:, 1] <= ymax))
        xy = np.concatenate([xy, ring[inside]])
    return xy


# `candidate_count`: sets of up to _COUNT_EXACT points are built and counted; larger ones are
# counted over at most _COUNT_COLUMNS grid columns and _COUNT_ANGLES ring angles.
_COUNT_EXACT = 1 << 20
_COUNT_COLUMNS = 1 << 20
_COUNT_ANGLES = 1 << 16


def candidate_count(scene, cfg: PlannerConfig, *, rover=None) -> int:
    """How many positions `candidate_positions` gives, without building a large grid.

    scene: anything with target_bounds, pit_center and pit_radius (no terrain is read).
    Exact when the grid and the ring hold at most 2**20 points together (it builds them);
    beyond, counted in closed form per grid column (at most 2**20 columns, evenly sampled)
    and over 2**16 ring angles, within a fraction of a percent, in O(2**20) memory: the
    resource estimate of a 0.01 m grid (10**8 points on the paper's target area) takes
    milliseconds instead of gigabytes.
    """
    rover = rover_config(rover)
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    s = cfg.grid_spacing_m
    nx, ox = grid_axis(xmin, xmax, s)
    ny, oy = grid_axis(ymin, ymax, s)
    cx, cy = (float(v) for v in np.asarray(scene.pit_center, np.float64)[:2])
    r_keep = paths.keepout_radius(float(scene.pit_radius), rover.keepout_width_m)
    r_ring, n_ring = _ring_points(r_keep, cfg)
    if nx * ny + n_ring <= _COUNT_EXACT:
        return int(len(_candidate_xy(scene, cfg, rover)))
    cols = np.arange(nx) if nx <= _COUNT_COLUMNS else np.round(
        np.linspace(0, nx - 1, _COUNT_COLUMNS))
    dx = ox + (cols + 0.5) * s - cx
    h = np.sqrt(np.maximum(r_keep ** 2 - dx ** 2, 0.0))
    # rows j of a column inside the disk: |oy + (j + 0.5) s - cy| < h
    first = np.maximum(np.floor((cy - h - oy) / s - 0.5) + 1, 0)
    last = np.minimum(np.ceil((cy + h - oy) / s - 0.5) - 1, ny - 1)
    inside = np.where(h > 0, np.maximum(last - first + 1, 0), 0)
    kept = float(np.sum(ny - inside)) * (nx / len(cols))
    if n_ring:
        k = min(n_ring, _COUNT_ANGLES)
        ang = 2 * math.pi * np.arange(k) / k
        x, y = cx + r_ring * np.cos(ang), cy + r_ring * np.sin(ang)
        share = np.mean((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax))
        kept += float(share) * n_ring
    return int(round(kept))


def no_candidates_message(cfg: PlannerConfig, rover, radius: float, on_terrain) -> str:
    """One line: why a plan has no candidate position, naming the keys."""
    if on_terrain is None:
        return (f"planner.grid_spacing_m={cfg.grid_spacing_m:g} leaves no candidate rover "
                f"position: every cell centre of its grid over the target area lies inside "
                f"the keep-out disc (radius {radius:g} m: the pit plus "
                f"rover.keepout_width_m={rover.keepout_width_m:g}); a smaller "
                "planner.grid_spacing_m or planner.ring_spacing_m > 0 gives some")
    return (f"no candidate rover position on the lander model's hazard map: every one of the "
            f"planner.grid_spacing_m={cfg.grid_spacing_m:g} grid lies in a hazard or out of "
            "reach with no passable, reachable cell within terrain.snap_radius_m (see "
            "terrain.max_slope_deg, terrain.max_step_m); a larger terrain.snap_radius_m or "
            "planner.distance=keepout plans anyway")


def rover_config(rover):
    """The rover vehicle config (`trajectories.NaiveRoverConfig`; None: its defaults)."""

    return trajectories.NaiveRoverConfig() if rover is None else rover


def candidate_poses(positions, cfg: PlannerConfig):
    """The `cfg.n_views` views at each position: pans 0, 360/n, ... deg times the tilts.

    positions: (P, 3) float, metres. Returns a `sensors.Pose` with leading shape (P, V),
    view v = pan index (v // n_tilts), tilt index (v % n_tilts).
    """
    positions = np.asarray(positions, np.float32)
    pans = np.arange(cfg.n_pans) * (360.0 / cfg.n_pans)
    tilts = np.asarray(cfg.tilts_deg)
    pan_v = np.repeat(pans, len(tilts))
    tilt_v = np.tile(tilts, cfg.n_pans)
    p = positions.shape[0]
    return sensors.make_pose(
        np.broadcast_to(positions[:, None, :], (p, cfg.n_views, 3)),
        np.broadcast_to(pan_v, (p, cfg.n_views)),
        np.broadcast_to(tilt_v, (p, cfg.n_views)),
    )


def terrain_candidates(model, grid, scene, start, cand, rover, terrain, hazard_map, center,
                        radius):
    """Candidates where the rover can stand on the model's hazard map, and the geodesic
    distance matrix between the start and them (the "terrain" distance)."""

    tcfg = (hazards.TerrainConfig() if terrain is None else terrain).resolved()
    frame = driving.rover_frame(grid, start[None, :2])
    hmap = hazard_map if hazard_map is not None else driving.model_map(
        model, grid, frame, tcfg, keepout_center=center, keepout_radius=radius)
    cost = np.array(hmap.cost, np.float32)
    if np.hypot(*(start[:2] - center)) < radius:
        raise ConfigError(f"terrain: the rover's start {start[:2].tolist()} lies inside the "
                          f"keep-out disk (radius {radius:.1f} m); move the landing site "
                          "(lander.landing_offset_m)")
    s_ij = tuple(int(v) for v in frame.cell_of(start[None, :2])[0])
    if not np.isfinite(cost[s_ij]):  # the rover stands there: it can leave its own cell
        cost[s_ij] = 1.0
    field = np.asarray(geodesic.distance_field(cost, np.asarray([s_ij]), cell=frame.cell,
                                               connectivity=tcfg.connectivity, backend=None))
    ok = np.isfinite(field)
    cells = frame.cell_of(cand[:, :2].astype(np.float64))
    keep, snapped, out = [], 0, []
    taken = set()
    for c in cells:
        ij = (int(c[0]), int(c[1]))
        if not ok[ij]:
            ij = driving.nearest_cell(ok, ij, tcfg.snap_radius_m / frame.cell)
            snapped += ij is not None
        if ij is None or ij in taken or ij == s_ij:
            keep.append(False)
            continue
        taken.add(ij)
        keep.append(True)
        out.append(ij)
    keep = np.asarray(keep, bool)
    cells = np.asarray(out, np.int64).reshape(-1, 2)
    xy = frame.to_xy(cells) if len(cells) else np.zeros((0, 2))
    z = np.asarray(hmap.height, np.float64)[cells[:, 0], cells[:, 1]] if len(cells) else \
        np.zeros(0)
    missing = ~np.isfinite(z)
    if missing.any():  # no model surface near: the terrain height the scene was built on
        z[missing] = np.asarray(scene.terrain_height(xy[missing]), np.float64)
    new = np.concatenate([xy, (z + rover.mast_height_m)[:, None]], axis=1).astype(np.float32)
    dmat = geodesic.distance_matrix(cost, np.concatenate([np.asarray([s_ij]), cells]),
                                    cell=frame.cell, connectivity=tcfg.connectivity,
                                    backend=None)
    return {"candidates": new, "dmat": np.asarray(dmat, np.float32), "map": hmap,
            "frame": frame, "config": tcfg, "dropped": int((~keep).sum()),
            "snapped": int(snapped)}
