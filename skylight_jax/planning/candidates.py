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

__all__ = ["Candidates", "candidate_poses", "candidate_positions",
           "rover_config", "terrain_candidates"]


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
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    s = cfg.grid_spacing_m
    nx = max(1, int(math.floor((xmax - xmin) / s + 1e-9)))
    ny = max(1, int(math.floor((ymax - ymin) / s + 1e-9)))
    # Cell centres, so the grid is symmetric about the target area's centre.
    xs = xmin + (xmax - xmin - nx * s) / 2 + (np.arange(nx) + 0.5) * s
    ys = ymin + (ymax - ymin - ny * s) / 2 + (np.arange(ny) + 0.5) * s
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    center = np.asarray(scene.pit_center, np.float64)[:2]
    r_keep = paths.keepout_radius(float(scene.pit_radius), rover.keepout_width_m)
    xy = xy[np.linalg.norm(xy - center, axis=1) >= r_keep]
    if cfg.ring_spacing_m > 0:
        r_ring = r_keep * (1 + 1e-4)
        n = max(3, math.ceil(2 * math.pi * r_ring / cfg.ring_spacing_m))
        ang = 2 * math.pi * np.arange(n) / n
        ring = center + r_ring * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        inside = ((ring[:, 0] >= xmin) & (ring[:, 0] <= xmax) & (ring[:, 1] >= ymin)
                  & (ring[:, 1] <= ymax))
        xy = np.concatenate([xy, ring[inside]])
    z = np.asarray(scene.terrain_height(xy), np.float64) + rover.mast_height_m
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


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
