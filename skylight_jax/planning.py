"""Informed next-best-view rover planning from a prior (lander) voxel model.

Paper sections 3.3 and 4.5. The pipeline, one stage per function:

1. `candidate_positions` (host): a square grid of rover positions over the area of interest,
   without the pit and its keep-out ring; `candidate_poses`: 8 pans x 2 tilts at each.
2. `score_views` (host wrapper over the jitted `score_views_jit`, chunked with `lax.map`):
   for every candidate view, the flat ids of the voxels it would newly see, from ONE call per
   chunk into `voxels.visible_unseen_jit` (the traversal kernel of the voxel module; this
   module never walks voxels itself).
3. `position_voxel_ids` (jitted): each position's ids over its views, deduplicated, in a
   padded (P, K) array, with the view that first sees each id.
4. `greedy_select` (jitted `lax.while_loop`): take the position maximising
   gain / distance, mark its voxels seen, repeat until no position has `min_gain` unseen
   voxels or the static `max_steps` budget runs out (then `overflow` is set).
5. `plan_rover_views` (host driver): the stages above, then the nearest-neighbour reordering
   of the chosen positions from the start, the keep-out-aware route and its length.

Beyond the paper (issue 14): ``mode="closed"`` re-plans after every waypoint (`_closed_loop`:
the rover's real scans there are carved into the model and the candidates re-scored before
the next greedy choice), and ``max_path_m`` stops the greedy sequence before the first
waypoint whose route would exceed the budget (`_budget_keep`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax import execution, paths, sensors, voxels
from skylight_jax.checks import budget, choice, number
from skylight_jax.errors import ConfigError
from skylight_jax.grid import VoxelGrid

__all__ = [
    "PlannerConfig",
    "GreedyResult",
    "RoverPlan",
    "candidate_positions",
    "candidate_count",
    "candidate_poses",
    "scoring_model",
    "scoring_spec",
    "score_views",
    "score_views_jit",
    "score_views_loop",
    "position_voxel_ids",
    "greedy_select",
    "plan_rover_views",
]

_GAINS = ("first", "depth")
_DISTANCES = ("straight", "keepout", "terrain")
_TOURS = ("nn", "opt")
_VIEW_RULES = ("seeing", "all")
_MODES = ("open", "closed")
_RESCORES = ("changed", "all")
_UPDATES = ("returns", "carve")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Informed rover planning settings; defaults are the paper's where it gives them.

    grid_spacing_m: candidate rover grid step, metres (section 4.5: 5 m squares).
    n_pans: pans per position, evenly covering the circle (section 4.5: 8 with a 45 deg FOV).
    tilts_deg: sensor elevations per pan, degrees (section 4.5 says 2 tilts but not which;
        assumption: -10 deg, which looks across the pit at the far wall and the terrain
        beyond, and -30 deg, which looks at the near ground and down the near rim).
    The rover's mast height and keep-out width are the vehicle's (`missions.NaiveRoverConfig`),
    passed to `candidate_positions` / `plan_rover_views` as `rover`.
    score_resolution: rays per image side used for scoring (the lidar has 128; scoring a
        subsampled square of the same FOV is the usual next-best-view shortcut, Kruse et al.
        section 2: "a relatively small number of rays").
    gain: "first" (the paper: a ray's first non-EMPTY voxel counts when it is UNSEEN) or
        "depth" (the literature alternative: the UNSEEN voxels along the ray, up to `depth`
        of them, until it reaches an OCCUPIED voxel).
    depth: voxels per ray for gain="depth" (must be 1 for "first").
    min_gain: a position is taken only while it would see at least this many unseen
        voxels (1 = the paper's "until there are no rover positions for which previously
        unseen voxels are visible").
    min_distance_m: distance floor in the metric gain / distance, metres, so a candidate at
        the current position does not divide by zero.
    distance: "straight" (the paper's metric: straight-line distance), "keepout" (the
        tangent-arc-tangent path length around the keep-out disk) or "terrain" (beyond the
        paper: geodesic distance on the prior model's hazard map, `hazards` and `geodesic`;
        candidates are moved to the nearest passable, reachable cell within
        `TerrainConfig.snap_radius_m` or dropped, and score from the model's surface height
        there plus the mast; the route follows the geodesics).
    tour: "nn" (the paper: the chosen positions in greedy nearest-neighbour order from the
        start) or "opt" (that order improved by 2-opt and Or-opt, `tours.optimize`, on the
        same distances).
    views: "seeing" (keep a chosen position's views that contribute at least one newly seen
        voxel) or "all" (keep all 16).
    max_steps: static budget of greedy steps (the loop's fixed output size); hitting it with
        gain left sets `overflow`.
    chunk_size: views scored per `lax.map` step (bounds memory; results do not depend on it).
    ray_chunk: rays the voxel traversal steps in lockstep (performance only; results do not
        depend on it); 0 = auto: the execution policy's choice for the machine
        (`execution.Policy.score_chunk_for` the rays of one scoring view).
    ring_spacing_m: beyond the paper: also offer candidates on a circle just outside the
        keep-out disk, this far apart along it, metres (0 = off, the paper's grid only). The
        grid's cells nearest the disk lie up to a cell beyond its edge, from where less of
        the far wall shows over the near rim.
    mode: "open" (the paper: planned once from the lander model) or "closed" (beyond the
        paper: after each chosen waypoint the rover's real scans there are carved into the
        model and the remaining candidates re-scored before the next greedy choice).
    rescore: closed loop only: "changed" (re-score only the views whose predicted voxels
        changed state, and re-check the chosen position exactly before taking it: the same
        choices as "all", see `_closed_loop`) or "all" (re-score every view after each step).
    closed_update: closed loop only: how the real scans enter the planner's model:
        "returns" (their returns are binned OCCUPIED, nothing is carved) or "carve" (as
        `voxels.carve`: also EMPTY along each ray). Carving looks like the natural choice,
        but the rover's grazing rays across the rim and the terrain carve surface voxels
        they pass before their return, and the gain (the first non-EMPTY voxel) never
        counts those again: on the `paper` preset "carve" stops after 9 waypoints at
        88.4 % combined coverage, "returns" after 64 at 90.9 %.
    max_path_m: route budget, metres; ``inf`` (stored as None, the default) is unlimited, as
        for ``trade --budgets``: the greedy sequence stops before
        the first waypoint whose route (nearest-neighbour tour of the waypoints so far,
        along the planning distances) would exceed it; the executed drive is cut the same way
        where the plan is executed on the true terrain.
    surface_unknown: beyond the paper: score on a model where EMPTY voxels with an OCCUPIED
        horizontal neighbour count as UNSEEN (`scoring_model`). A prior's grazing rays
        carve surface voxels they pass through before their return, and the paper's gain
        (the first non-EMPTY voxel) can never count those again (5.9 % of the truth voxels
        of the `paper` preset's lander model are EMPTY). There the open loop then reaches
        93.1 % (99.5 % of the achievable bound) on a 1065 m route, 93.0 % within 716 m. In
        closed mode an EMPTY voxel can turn UNSEEN after each scan, so every view is
        re-scored each step (slow at paper scale).
    oracle: compute the achievable bound in the run (`scenarios.oracle_bound`: the lander
        model plus every candidate view at full lidar resolution).
    """

    grid_spacing_m: float = 5.0  # section 4.5
    n_pans: int = 8  # section 4.5
    tilts_deg: tuple[float, ...] = (-10.0, -30.0)  # assumption, see above
    score_resolution: int = 32
    gain: str = "first"  # section 3.3
    depth: int = 1
    min_gain: int = 1  # section 3.3
    min_distance_m: float = 1.0
    distance: str = "straight"  # section 3.3
    views: str = "seeing"
    max_steps: int = 256
    chunk_size: int = 128
    ray_chunk: int = 0
    ring_spacing_m: float = 0.0
    tour: str = "nn"  # section 3.3: nearest neighbour
    mode: str = "open"  # section 3.3: planned once from the lander model
    rescore: str = "changed"
    closed_update: str = "returns"
    max_path_m: float | None = None
    surface_unknown: bool = False
    oracle: bool = True

    def __post_init__(self):
        c = "PlannerConfig"
        object.__setattr__(self, "tilts_deg", tuple(
            number(c, f"tilts_deg[{i}]", t, -90.0, 90.0, unit="degrees")
            for i, t in enumerate(self.tilts_deg)))
        number(c, "grid_spacing_m", self.grid_spacing_m, 0, lo_open=True, unit="metres")
        number(c, "min_distance_m", self.min_distance_m, 0, lo_open=True, unit="metres")
        number(c, "ring_spacing_m", self.ring_spacing_m, 0, unit="metres")
        number(c, "ray_chunk", self.ray_chunk, 0, integer=True)
        for name in ("n_pans", "score_resolution", "max_steps", "chunk_size", "depth",
                     "min_gain"):
            number(c, name, getattr(self, name), 1, integer=True)
        if not self.tilts_deg:
            raise ConfigError("PlannerConfig.tilts_deg must be 1+ angles in [-90, 90] degrees, "
                              "got ()")
        choice(c, "gain", self.gain, _GAINS)
        if self.gain == "first" and self.depth != 1:
            raise ConfigError(f"PlannerConfig.depth must be 1 when gain='first', got "
                              f"{self.depth}")
        choice(c, "distance", self.distance, _DISTANCES)
        choice(c, "views", self.views, _VIEW_RULES)
        choice(c, "tour", self.tour, _TOURS)
        choice(c, "mode", self.mode, _MODES)
        choice(c, "rescore", self.rescore, _RESCORES)
        choice(c, "closed_update", self.closed_update, _UPDATES)
        limit = budget(c, "max_path_m", self.max_path_m)
        # unlimited (inf as typed, or None) is stored as None, the default
        object.__setattr__(self, "max_path_m", None if math.isinf(limit) else limit)
        for name in ("oracle", "surface_unknown"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"PlannerConfig.{name} must be true or false, got "
                                  f"{getattr(self, name)!r}")

    @property
    def n_views(self) -> int:
        """Views per candidate position: pans x tilts."""
        return self.n_pans * len(self.tilts_deg)


# --------------------------------------------------------------------------------------------
# 1. candidates (host)


def candidate_positions(scene, cfg: PlannerConfig, *, rover=None) -> np.ndarray:
    """Candidate rover sensor positions over the target area, outside the keep-out disk.

    The grid has `cfg.grid_spacing_m` squares centred in the target area
    (`scene.target_bounds`); positions with r < pit_radius + keepout_width from the pit
    centre are dropped. With `cfg.ring_spacing_m` > 0, positions on a circle just outside
    the keep-out disk follow the grid's. z is the terrain height plus the mast height.
    rover: the vehicle, `missions.NaiveRoverConfig` (keepout_width_m, mast_height_m); default
    its defaults. Returns (P, 3) float32, metres.
    """
    rover = _rover(rover)
    xy = _candidate_xy(scene, cfg, rover)
    z = np.asarray(scene.terrain_height(xy), np.float64) + rover.mast_height_m
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


def _grid_axis(lo: float, hi: float, s: float) -> tuple[int, float]:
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
    nx, ox = _grid_axis(xmin, xmax, s)
    ny, oy = _grid_axis(ymin, ymax, s)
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
    rover = _rover(rover)
    (xmin, ymin), (xmax, ymax) = scene.target_bounds
    s = cfg.grid_spacing_m
    nx, ox = _grid_axis(xmin, xmax, s)
    ny, oy = _grid_axis(ymin, ymax, s)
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


def _rover(rover):
    """The rover vehicle config (`missions.NaiveRoverConfig`; None: its defaults)."""
    from skylight_jax import missions

    return missions.NaiveRoverConfig() if rover is None else rover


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


def scoring_model(model, cfg: PlannerConfig) -> np.ndarray:
    """The model the views are scored on (host): `model` itself, or with
    ``cfg.surface_unknown`` its EMPTY voxels that have an OCCUPIED x or y neighbour set
    UNSEEN. model: (nx, ny, nz) uint8. Returns (nx, ny, nz) uint8."""
    model = np.asarray(model, np.uint8)
    if not cfg.surface_unknown:
        return model
    occ = np.pad(model == voxels.OCCUPIED, ((1, 1), (1, 1), (0, 0)))
    near = occ[:-2, 1:-1] | occ[2:, 1:-1] | occ[1:-1, :-2] | occ[1:-1, 2:]
    return np.where((model == voxels.EMPTY) & near, voxels.UNSEEN, model).astype(np.uint8)


def scoring_spec(spec, cfg: PlannerConfig):
    """The rover lidar spec with `cfg.score_resolution` rays per side (same FOV, range)."""
    return dataclasses.replace(spec, resolution=cfg.score_resolution)


# --------------------------------------------------------------------------------------------
# 2. the scoring kernel


def _bundle(pose, spec):
    """Origins and unit directions of ONE view's rays: two (n_rays, 3) float32 arrays."""
    dirs = sensors.ray_directions(pose, spec)
    return jnp.broadcast_to(pose.position, dirs.shape), dirs


def _view_ids(model, pose, *, grid, spec, gain, depth, ray_chunk):
    """Flat ids of the unseen voxels ONE view would see: (n_rays * depth,) int32, -1 = none."""
    origins, dirs = _bundle(pose, spec)
    ids, _ = voxels.visible_unseen_jit(model, grid, origins, dirs, spec.max_range, gain=gain,
                                       depth=depth, chunk_size=ray_chunk)
    return ids.reshape(-1)


def _ray_chunk(ray_chunk, spec) -> int:
    if ray_chunk is None:
        return execution.policy().score_chunk_for(spec.n_rays)
    if not (isinstance(ray_chunk, int) and ray_chunk >= 1):
        raise ValueError(f"ray_chunk must be an integer >= 1 or None, got {ray_chunk!r}")
    return ray_chunk


def score_views(model, poses, *, grid: VoxelGrid, spec, gain: str = "first", depth: int = 1,
                chunk_size: int = 64, ray_chunk: int | None = None):
    """Newly visible voxel ids for a batch of views, all at once (host wrapper).

    model: (nx, ny, nz) uint8 voxel states; poses: `sensors.Pose` with leading shape (n,).
    spec: the (subsampled) lidar spec whose rays are cast; gain/depth: see `PlannerConfig`.
    Returns (n, n_rays * depth) int32 flat voxel ids, -1 where a ray sees nothing new.
    chunk_size: views per `lax.map` step (bounds memory). ray_chunk: rays the traversal steps
    in lockstep (None: the execution policy's `score_chunk_for(spec.n_rays)`). Results do not
    depend on either. Compiled once per signature through `execution.compiled`; with traced
    arguments (inside jit) it raises TypeError: call `score_views_jit` there.
    """
    execution.host_only("planning.score_views", "planning.score_views_jit", model, poses)
    kw = dict(grid=grid, spec=spec, gain=gain, depth=depth, chunk_size=chunk_size,
              ray_chunk=_ray_chunk(ray_chunk, spec))
    return execution.compiled(score_views_jit, model, poses, **kw)(model, poses, **kw)


@functools.partial(jax.jit, static_argnames=("grid", "spec", "gain", "depth", "chunk_size",
                                             "ray_chunk"))
def score_views_jit(model, poses, *, grid: VoxelGrid, spec, gain: str, depth: int,
                    chunk_size: int, ray_chunk: int):
    """Jittable `score_views`: the same result, with `chunk_size` (views per `lax.map` step)
    and `ray_chunk` (rays in lockstep) explicit static ints.

    The ray bundles of `chunk_size` views (vmapped) go through `voxels.visible_unseen_jit`
    as one batch per `lax.map` step. Views are grouped by tilt before chunking (and put back
    in order after): rays of one tilt end after similar numbers of voxel steps, so fewer
    lockstep steps are wasted.
    """
    n = poses.pan.shape[0]
    c = max(1, min(chunk_size, n))
    n_chunks = -(-n // c)
    pad = n_chunks * c - n
    order = jnp.argsort(poses.tilt, stable=True)
    inverse = jnp.zeros_like(order).at[order].set(jnp.arange(n, dtype=order.dtype))
    grouped = jax.tree_util.tree_map(lambda x: x[order], poses)
    padded = jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x, grouped)
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((n_chunks, c) + x.shape[1:]), padded)

    def one_chunk(ch):
        origins, dirs = jax.vmap(_bundle, in_axes=(0, None))(ch, spec)  # (c, n_rays, 3)
        ids, _ = voxels.visible_unseen_jit(model, grid, origins.reshape(-1, 3),
                                           dirs.reshape(-1, 3), spec.max_range, gain=gain,
                                           depth=depth, chunk_size=ray_chunk)
        return ids.reshape(c, -1)

    out = jax.lax.map(one_chunk, chunks)
    return out.reshape((n_chunks * c,) + out.shape[2:])[:n][inverse]


@functools.partial(jax.jit, static_argnames=("grid", "spec", "gain", "depth", "ray_chunk"))
def _one_view_jit(model, pose, *, grid, spec, gain, depth, ray_chunk):
    return _view_ids(model, pose, grid=grid, spec=spec, gain=gain, depth=depth,
                     ray_chunk=ray_chunk)


def score_views_loop(model, poses, *, grid: VoxelGrid, spec, gain: str = "first",
                     depth: int = 1, ray_chunk: int | None = None) -> np.ndarray:
    """Reference / baseline: a Python loop over views, one compiled call per view.

    Same inputs and output as `score_views`, as numpy (compiled through `execution.compiled`
    like `score_views`, so the comparison is fair).
    """
    n = poses.pan.shape[0]
    kw = dict(grid=grid, spec=spec, gain=gain, depth=depth,
              ray_chunk=_ray_chunk(ray_chunk, spec))
    rows = []
    for i in range(n):
        pose = jax.tree_util.tree_map(lambda x, i=i: x[i], poses)
        rows.append(np.asarray(execution.compiled(_one_view_jit, model, pose, **kw)(
            model, pose, **kw)))
    return np.stack(rows)


# --------------------------------------------------------------------------------------------
# 3. ids per position


@jax.jit
def position_voxel_ids(view_ids):
    """Each position's distinct voxel ids over its views, and the first view that sees each.

    view_ids: (P, V, M) int32 flat ids per view (-1 = none).
    Returns (ids (P, V*M) int32, view_of (P, V*M) int32): per row the distinct ids in
    increasing order after the -1 padding (duplicates and misses are -1), and for each the
    lowest view index that sees it (-1 where the id is -1).
    """
    p, v, m = view_ids.shape
    flat = view_ids.reshape(p, v * m)
    view = jnp.broadcast_to(jnp.repeat(jnp.arange(v, dtype=jnp.int32), m), (p, v * m))
    # A stable sort by id keeps equal ids in view order, so the first of a run is the
    # lowest view that sees the voxel.
    order = jnp.argsort(flat, axis=1, stable=True)
    ids = jnp.take_along_axis(flat, order, axis=1)
    view = jnp.take_along_axis(view, order, axis=1)
    first = jnp.concatenate([jnp.ones((p, 1), bool), ids[:, 1:] != ids[:, :-1]], axis=1)
    keep = first & (ids >= 0)
    return jnp.where(keep, ids, -1), jnp.where(keep, view, -1)


# --------------------------------------------------------------------------------------------
# 4. greedy selection


class GreedyResult(NamedTuple):
    """Output of `greedy_select`; arrays have the static `max_steps` length, padded.

    chosen: (S,) int32 position index per step, -1 after the last step.
    gain: (S,) int32 unseen voxels the step's position newly sees.
    metric: (S,) float32 gain / max(distance, min_distance_m).
    distance: (S,) float32 metres from the previous position (the start for step 0).
    view_gain: (S, V) int32 newly seen voxels per view, attributing each voxel to the
        lowest view of the position that sees it.
    n_steps: int32 scalar; overflow: bool, the budget ran out with gain left.
    marked: (n_voxels,) bool, the voxels predicted seen after the last step.
    """

    chosen: jax.Array
    gain: jax.Array
    metric: jax.Array
    distance: jax.Array
    view_gain: jax.Array
    n_steps: jax.Array
    overflow: jax.Array
    marked: jax.Array


@functools.partial(jax.jit, static_argnames=("n_voxels", "n_views", "max_steps", "keepout"))
def greedy_select(ids, view_of, positions, start, center, radius, min_gain, min_distance,
                  dist_rows=None, *, n_voxels: int, n_views: int, max_steps: int,
                  keepout: bool = False):
    """Greedy next-best-view selection over padded per-position voxel ids.

    ids: (P, K) int32 distinct flat voxel ids per position (-1 = padding), ids < n_voxels.
    view_of: (P, K) int32 view index of each id (-1 for padding).
    positions: (P, 2+) float, metres; start: (2+,) float, metres, the rover's position.
    center (2,), radius: the keep-out disk, used when `keepout` (else straight distances).
    min_gain: int, stop when no position newly sees this many voxels.
    min_distance: float, metres, the distance floor of the metric.
    dist_rows: optional (P + 1, P) float distances, metres: row 0 from the start, row i + 1
        from position i (e.g. geodesics on a hazard map, `geodesic.distance_matrix`); used
        instead of straight / keep-out distances when given. +inf: unreachable (never chosen).
    Returns a `GreedyResult`.
    """
    p, _ = ids.shape
    pos = jnp.asarray(positions, jnp.float32)[:, :2]
    safe = jnp.where(ids >= 0, ids, n_voxels)  # padding points at an always-marked slot
    vsafe = jnp.where(view_of >= 0, view_of, 0)
    marked0 = jnp.zeros(n_voxels + 1, bool).at[n_voxels].set(True)

    def gains(marked):
        return jnp.sum(~marked[safe], axis=1, dtype=jnp.int32)

    def dists(cur, row):
        if dist_rows is not None:
            return jnp.asarray(dist_rows, jnp.float32)[row]
        if keepout:
            return paths.path_lengths_from(cur, pos, center, radius)
        return jnp.linalg.norm(pos - cur, axis=1)

    def cond(state):
        step, _, _, _, done, _ = state
        return (step < max_steps) & ~done

    def body(state):
        step, marked, cur, row, _, rec = state
        g = gains(marked)
        d = dists(cur, row)
        metric = g / jnp.maximum(d, min_distance)
        metric = jnp.where((g >= min_gain) & jnp.isfinite(d), metric, -jnp.inf)
        best = jnp.argmax(metric)
        ok = (g[best] >= min_gain) & jnp.isfinite(metric[best])
        new = ~marked[safe[best]]
        view_gain = jnp.zeros(n_views, jnp.int32).at[vsafe[best]].add(new.astype(jnp.int32))
        marked = marked.at[safe[best]].set(marked[safe[best]] | ok)
        rec = (
            rec[0].at[step].set(jnp.where(ok, best, -1).astype(jnp.int32)),
            rec[1].at[step].set(jnp.where(ok, g[best], 0)),
            rec[2].at[step].set(jnp.where(ok, metric[best], 0.0)),
            rec[3].at[step].set(jnp.where(ok, d[best], 0.0)),
            rec[4].at[step].set(jnp.where(ok, view_gain, 0)),
        )
        cur = jnp.where(ok, pos[best], cur)
        row = jnp.where(ok, best + 1, row).astype(jnp.int32)
        return step + ok.astype(jnp.int32), marked, cur, row, ~ok, rec

    rec0 = (
        jnp.full(max_steps, -1, jnp.int32),
        jnp.zeros(max_steps, jnp.int32),
        jnp.zeros(max_steps, jnp.float32),
        jnp.zeros(max_steps, jnp.float32),
        jnp.zeros((max_steps, n_views), jnp.int32),
    )
    state = (jnp.int32(0), marked0, jnp.asarray(start, jnp.float32)[:2], jnp.int32(0),
             jnp.bool_(p == 0), rec0)
    step, marked, _, _, _, rec = jax.lax.while_loop(cond, body, state)
    overflow = (step >= max_steps) & (jnp.max(gains(marked), initial=0) >= min_gain)
    return GreedyResult(rec[0], rec[1], rec[2], rec[3], rec[4], step, overflow,
                        marked[:n_voxels])


# --------------------------------------------------------------------------------------------
# 5. the driver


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
    closed: the closed loop's record (`_closed_loop` info) or None.
    open_records: in closed mode, the open-loop greedy records on the same lander model
        (as `records`, unbudgeted), else None.
    view_index: (m,) int64 flat candidate view (position * n_views + view) of each view.
    records also hold "view_gain" (steps, n_views) and "prefix_path_m" (steps,): the
    nearest-neighbour tour length of the first j picks, the length the budget is held to.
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
    (`missions.NaiveRoverConfig`: mast height, keep-out width; default its defaults).
    terrain: `hazards.TerrainConfig` for ``cfg.distance == "terrain"`` (default its
    defaults); hazard_map: the planning `hazards.HazardMap` (default: the model's,
    `hazards.model_hazard_map`).
    Returns a `RoverPlan`; its `tour` holds the tour lengths {"nn_m", "optimized_m",
    "reference_m"} (metres on the planning distances; None where not computed) and
    "orders" {"nn", "optimized"}: permutations of [start, greedy picks...]; and, in
    terrain mode, `terrain` holds {"map", "frame", "dropped", "snapped", "route"}.
    observe: for ``cfg.mode == "closed"`` (required there): the rover's real scans of some
    candidate views, ``observe(poses) -> (origins (r, 3), points (r, 3), valid (r,))`` for a
    `sensors.Pose` (k,) of one waypoint's views, k * n_rays rays in view order (e.g. cast
    against the true mesh, `scenarios`).
    """
    cfg = PlannerConfig() if cfg is None else cfg
    if cfg.mode == "closed" and observe is None:
        raise ValueError("plan_rover_views: mode='closed' needs observe (the rover's real "
                         "scans)")
    spec = sensors.ROVER_LIDAR if spec is None else spec
    rover = _rover(rover)
    model = jnp.asarray(model)
    if model.shape != tuple(grid.shape):
        raise ValueError(f"model must have the grid's shape {grid.shape}, got {model.shape}")
    start = np.asarray(start, np.float32).reshape(-1)
    if start.shape[0] not in (2, 3) or not np.all(np.isfinite(start)):
        raise ValueError(f"start must be 2 or 3 finite numbers, got {start!r}")
    if start.shape[0] == 2:
        z = float(np.asarray(scene.terrain_height(start[None].astype(np.float64)))[0])
        start = np.array([start[0], start[1], z + rover.mast_height_m], np.float32)
    timings = {}
    t0 = time.perf_counter()
    cand = candidate_positions(scene, cfg, rover=rover)
    center = np.asarray(scene.pit_center, np.float32)[:2]
    radius = np.float32(paths.keepout_radius(float(scene.pit_radius), rover.keepout_width_m))
    on_terrain = None
    if not len(cand):
        raise ConfigError(_no_candidates(cfg, rover, float(radius), None))
    if cfg.distance == "terrain":
        on_terrain = _terrain_candidates(model, grid, scene, start, cand, rover, terrain,
                                         hazard_map, center, float(radius))
        cand = on_terrain["candidates"]
        timings["terrain_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    if not len(cand):
        raise ConfigError(_no_candidates(cfg, rover, float(radius), on_terrain))
    p, v = cand.shape[0], cfg.n_views
    poses = candidate_poses(cand, cfg)
    flat_poses = jax.tree_util.tree_map(lambda x: x.reshape((p * v,) + x.shape[2:]), poses)
    sspec = scoring_spec(spec, cfg)
    if p:
        view_ids = score_views(jnp.asarray(scoring_model(model, cfg)), flat_poses, grid=grid,
                               spec=sspec, gain=cfg.gain,
                               depth=cfg.depth, chunk_size=cfg.chunk_size,
                               ray_chunk=cfg.ray_chunk or None)
        view_ids.block_until_ready()
    else:
        view_ids = jnp.full((0, sspec.n_rays * cfg.depth), -1, jnp.int32)
    timings["score_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ids, view_of = position_voxel_ids(view_ids.reshape(p, v, -1))
    rows = None if on_terrain is None else on_terrain["dmat"][:, 1:]
    res = greedy_select(ids, view_of, cand, start, center, radius, cfg.min_gain,
                        cfg.min_distance_m, rows, n_voxels=grid.size, n_views=v,
                        max_steps=cfg.max_steps, keepout=cfg.distance == "keepout")
    res = jax.tree_util.tree_map(np.asarray, res)
    timings["greedy_s"] = time.perf_counter() - t0
    geo = (cand, start, center, radius, on_terrain)
    n = int(res.n_steps)
    seq = {"position": res.chosen[:n], "gain": res.gain[:n], "metric": res.metric[:n],
           "distance_m": res.distance[:n], "view_gain": res.view_gain[:n]}
    overflow, closed, open_seq = bool(res.overflow), None, None
    if cfg.mode == "closed":
        t0 = time.perf_counter()
        open_seq = seq
        seq, closed = _closed_loop(model, grid, flat_poses, view_ids, geo, rows, cfg, sspec,
                                   observe)
        overflow = closed.pop("overflow")
        timings["closed_s"] = time.perf_counter() - t0
        timings.update({f"closed_{k}": s for k, s in closed.pop("timings").items()})
    t0 = time.perf_counter()
    for s in (seq, open_seq):
        if s is not None:
            s["prefix_path_m"] = _prefix_lengths(_pick_dmat(geo, s["position"]))
    n_all = len(seq["position"])
    keep = _budget_keep(seq["prefix_path_m"], cfg.max_path_m)
    while True:
        kept = {k: a[:keep] for k, a in seq.items()}
        route = _route(kept, poses, geo, cfg)
        if cfg.max_path_m is None or route["path_length_m"] <= cfg.max_path_m or keep == 0:
            break
        keep -= 1  # the route came out longer than its tour estimate: drop the last pick
    timings["tour_s"] = time.perf_counter() - t0
    budget = None
    if cfg.max_path_m is not None:
        stopped = keep < n_all or bool(closed and closed["budget_stopped"])
        budget = {"max_path_m": float(cfg.max_path_m), "stopped": stopped,
                  "waypoints_unbudgeted": n_all, "waypoints": keep}
    plan = RoverPlan(
        waypoints=route["waypoints"],
        views=route["views"],
        view_waypoint=route["view_waypoint"],
        start=start,
        path=route["path"],
        path_length_m=float(route["path_length_m"]),
        greedy_path_length_m=float(route["greedy_length_m"]),
        records={k: kept[k] for k in ("position", "gain", "metric", "distance_m",
                                      "view_gain", "prefix_path_m")},
        candidates=cand,
        n_candidate_views=p * v,
        predicted_seen=int(np.sum(kept["gain"])),
        overflow=overflow,
        timings=timings,
        tour=route["tour"],
        terrain=route["terrain"],
        mode=cfg.mode,
        budget=budget,
        closed=closed,
        open_records=open_seq,
        view_index=route["view_index"],
    )
    timings["route_s"] = time.perf_counter() - t0
    return plan


def _no_candidates(cfg: PlannerConfig, rover, radius: float, on_terrain) -> str:
    """One line: why `plan_rover_views` has no candidate position, naming the keys."""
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


def _pick_dmat(geo, chosen) -> np.ndarray:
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


def _prefix_lengths(dmat: np.ndarray) -> np.ndarray:
    """(k,) metres: the nearest-neighbour tour length from the start of the first j picks,
    j = 1..k, over a `_pick_dmat` matrix (picks in greedy order)."""
    k = dmat.shape[0] - 1
    return np.asarray([_nn_length(dmat[: j + 1, : j + 1]) for j in range(1, k + 1)],
                      np.float64)


def _nn_length(dmat: np.ndarray) -> float:
    """Metres: the nearest-neighbour tour from row 0 over a distance matrix."""
    from skylight_jax import tours

    return float(tours.tour_length(dmat, paths.nearest_neighbour_order(dmat, 0)))


def _budget_keep(prefix_m: np.ndarray, budget: float | None) -> int:
    """Greedy picks kept under a route budget: the sequence stops before the first pick whose
    prefix tour (`_prefix_lengths`) would exceed `budget` metres (None: all)."""
    over = np.flatnonzero(np.asarray(prefix_m) > budget) if budget is not None else []
    return int(over[0]) if len(over) else len(prefix_m)


def _route(seq: dict, poses, geo, cfg: PlannerConfig) -> dict:
    """The visiting order, views and route of the greedy picks `seq` (records in greedy
    order): {"waypoints", "views", "view_waypoint", "view_index" (flat candidate view
    index of each view), "path", "path_length_m", "greedy_length_m", "tour", "terrain"}."""
    cand, start, center, radius, on_terrain = geo
    chosen = np.asarray(seq["position"], np.int64)
    n, v = len(chosen), cfg.n_views
    dmat = _pick_dmat(geo, chosen)
    pts = np.concatenate([start[None], cand[chosen]])
    # Reorder from the start: nearest neighbour (the paper), optionally improved.
    order, tour = _tour(dmat, cfg.tour)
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
        from skylight_jax import driving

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
        i, w = position_voxel_ids(jnp.asarray(block))
        ids[part] = np.asarray(i)[:len(part)]
        view_of[part] = np.asarray(w)[:len(part)]


def _closed_loop(model, grid, flat_poses, view_ids, geo, rows, cfg, sspec, observe):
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
    cand, start, center, radius, on_terrain = geo
    p, v = cand.shape[0], cfg.n_views
    kw = dict(grid=grid, spec=sspec, gain=cfg.gain, depth=cfg.depth,
              chunk_size=cfg.chunk_size, ray_chunk=cfg.ray_chunk or None)
    model = jnp.asarray(model)
    smodel = jnp.asarray(scoring_model(model, cfg))  # what the views are scored on
    vids = np.array(view_ids)
    m = vids.shape[1]
    ids, view_of = (np.array(a) for a in position_voxel_ids(jnp.asarray(vids.reshape(p, v, m))))
    visited = np.zeros(p, bool)
    tried = np.zeros(grid.size + 1, bool)  # predicted seen by a visited position's views
    tried[grid.size] = True
    fresh = np.ones(p * v, bool)  # views whose ids are exact for the current model
    cur, row = start, 0
    seq = {k: [] for k in ("position", "gain", "metric", "distance_m", "view_gain")}
    info = {"steps": 0, "rescore": cfg.rescore, "rescored_views": 0, "rechecked_positions": 0,
            "rechecks_changed": 0, "changed_voxels": 0, "budget_stopped": False,
            "overflow": False}
    t = {"select_s": 0.0, "observe_s": 0.0, "carve_s": 0.0, "rescore_s": 0.0}
    n_rays = None
    while True:
        t0 = time.perf_counter()
        while True:
            live = np.where(visited[:, None] | tried[np.where(ids >= 0, ids, grid.size)], -1,
                            ids)
            step = greedy_select(live, view_of, cand, cur,
                                 center, radius, cfg.min_gain, cfg.min_distance_m,
                                 None if rows is None else rows[row:row + 1],
                                 n_voxels=grid.size, n_views=v, max_steps=1,
                                 keepout=cfg.distance == "keepout")
            best = int(step.chosen[0]) if int(step.n_steps) else None
            if best is None or fresh[best * v:(best + 1) * v].all():
                break
            # Stale gains are upper bounds: re-check the chosen position exactly.
            info["rechecked_positions"] += 1
            own = np.arange(best * v, (best + 1) * v)
            new = _score_subset(smodel, flat_poses, own, kw, v)
            fresh[own] = True
            if np.array_equal(new, vids[own]):
                break
            info["rechecks_changed"] += 1
            vids[own] = new
            _update_rows(ids, view_of, vids, [best], v)
        t["select_s"] += time.perf_counter() - t0
        if best is None:
            break
        if info["steps"] == cfg.max_steps:
            info["overflow"] = True
            break
        if cfg.max_path_m is not None:
            picks = np.asarray(seq["position"] + [best])
            if _nn_length(_pick_dmat(geo, picks)) > cfg.max_path_m:
                info["budget_stopped"] = True
                break
        vg = np.asarray(step.view_gain[0])
        for k, val in (("position", best), ("gain", step.gain[0]), ("metric", step.metric[0]),
                       ("distance_m", step.distance[0]), ("view_gain", vg)):
            seq[k].append(np.asarray(val))
        info["steps"] += 1
        t0 = time.perf_counter()
        taken = np.flatnonzero(vg > 0) if cfg.views == "seeing" else np.arange(v)
        o, pts, ok = observe(_take(flat_poses, best * v + taken))
        t["observe_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        n_rays = len(ok) // max(len(taken), 1) if n_rays is None else n_rays
        o, pts, ok = _pad_rays(o, pts, ok, v * n_rays)  # one carve shape for every step
        old = np.asarray(smodel)
        if cfg.closed_update == "returns":
            o = pts  # zero-length rays: the returns are binned OCCUPIED, nothing is carved
        model = voxels.carve(grid, o, pts, model=model, valid=ok)
        smodel = jnp.asarray(scoring_model(model, cfg))
        changed = np.flatnonzero((np.asarray(smodel) != old).reshape(-1))
        info["changed_voxels"] += len(changed)
        t["carve_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        visited[best] = True
        tried[ids[best][ids[best] >= 0]] = True
        cur, row = cand[best], best + 1
        # With surface_unknown an EMPTY voxel can turn UNSEEN, which can add ids anywhere:
        # stale gains are no upper bounds then, so every view is re-scored.
        back = cfg.surface_unknown and (np.asarray(smodel).reshape(-1)[changed]
                                        == voxels.UNSEEN).any()
        if cfg.rescore == "all" or back:
            vids = np.array(score_views(smodel, flat_poses, **kw))
            ids, view_of = (np.array(a) for a in position_voxel_ids(
                jnp.asarray(vids.reshape(p, v, m))))
            info["rescored_views"] += p * v
            fresh[:] = True
        else:
            mask = np.zeros(grid.size + 1, bool)
            mask[changed] = True
            hit = mask[np.where(vids >= 0, vids, grid.size)].any(axis=1)
            hit &= ~np.repeat(visited, v)
            idx = np.flatnonzero(hit)
            if len(idx):
                vids[idx] = _score_subset(smodel, flat_poses, idx, kw, cfg.chunk_size)
                _update_rows(ids, view_of, vids, np.unique(idx // v), v)
            info["rescored_views"] += len(idx)
            if (old.reshape(-1)[changed] == voxels.EMPTY).any():  # EMPTY -> OCCUPIED
                fresh[:] = False
            fresh[idx] = True
        t["rescore_s"] += time.perf_counter() - t0
    seq = {k: np.asarray(a) for k, a in seq.items()}
    if not info["steps"]:
        seq = {"position": np.zeros(0, np.int32), "gain": np.zeros(0, np.int32),
               "metric": np.zeros(0, np.float32), "distance_m": np.zeros(0, np.float32),
               "view_gain": np.zeros((0, v), np.int32)}
    info["timings"] = t
    return seq, info


def _pad_rays(origins, points, valid, n: int):
    """Pads a scan to `n` rays with copies of its last ray (carving is idempotent and does
    not depend on ray order, so copies change nothing)."""
    k = len(valid)
    if k >= n or k == 0:
        return origins, points, valid
    rep = np.concatenate([np.arange(k), np.full(n - k, k - 1)])
    return (np.asarray(origins, np.float32)[rep], np.asarray(points, np.float32)[rep],
            np.asarray(valid, bool)[rep])


def _tour(dmat: np.ndarray, mode: str) -> tuple[np.ndarray, dict]:
    """The visiting order (start first) and the tour record {"nn_m", "optimized_m",
    "reference_m"} over a (n, n) distance matrix, metres."""
    from skylight_jax import tours

    nn = paths.nearest_neighbour_order(dmat, 0)
    record = {"nn_m": tours.tour_length(dmat, nn), "optimized_m": None, "reference_m": None,
              "orders": {"nn": nn}}
    if mode == "nn" or len(dmat) < 4:
        return nn, record
    best = tours.optimize(dmat, 0)
    record["optimized_m"] = float(best["optimized"].length)
    record["orders"]["optimized"] = np.asarray(best["optimized"].order)
    try:
        record["reference_m"] = float(tours.reference(dmat, 0).length)
    except ImportError:  # fast-tsp missing: the reference is optional at run time
        pass
    return np.asarray(best["optimized"].order), record


def _terrain_candidates(model, grid, scene, start, cand, rover, terrain, hazard_map, center,
                        radius):
    """Candidates where the rover can stand on the model's hazard map, and the geodesic
    distance matrix between the start and them (the "terrain" distance)."""
    from skylight_jax import driving, geodesic, hazards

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


