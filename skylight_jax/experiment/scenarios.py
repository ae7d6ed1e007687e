"""The paper's three mission scenarios, end to end (section 4.1).

1. `run_lander_only`: the lander's flyover scans alone (section 4.3, result 5.1).
2. `run_rover_only`: the rover alone on the naive full-coverage path (4.4, result 5.2).
3. `run_informed`: the lander flyover, then a rover whose waypoints and views are planned
   from the holes of the lander model (3.3, 4.5, result 5.3); its scans are merged with the
   lander's. With ``planner.mode = "closed"`` the planner carves the rover's real scans at
   each chosen waypoint before choosing the next (`_observer`).

`oracle_bound` (beyond the paper, issue 14): the coverage of the lander model plus every
candidate view of the planner's grid at full rover-lidar resolution, the most any plan on
that grid can reach.

Each takes ``(scene, bvh, grid, truth, cfg)`` and returns a `ScenarioResult` with the model,
coverage (overall and by region), the rover path length and what the figures need. Stages
are plain host-side calls into the jitted kernels of `sensors`, `voxels` and `planning`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import choice
from skylight_jax.core.errors import ConfigError
from skylight_jax.missions import trajectories
from skylight_jax.planning import views as planning
from skylight_jax.planning.candidates import candidate_poses
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.raycast import caster
from skylight_jax.sensing import sensors
from skylight_jax.terrain import driving, hazards, paths
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

__all__ = [
    "ScenarioConfig",
    "ScenarioResult",
    "scan_frames",
    "run_lander_only",
    "run_rover_only",
    "run_informed",
    "run_all",
    "oracle_bound",
    "stage_keys",
    "informed_keys",
]


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Settings of all three scenarios (each part's defaults are the paper's).

    lander, rover, planner: the mission configs. lander_lidar, rover_lidar: sensor specs
    (section 4.3: 15 deg 128 x 128; 4.4: 45 deg 128 x 128).
    backend: ray-casting backend for `sensors.scan_many` (one of `caster.BACKENDS`).
    keep_scans: keep every frame's rays in the result (for figures and for reusing case 1
    in case 3; ~28 bytes a ray).
    The rover vehicle (mast height, keep-out width) is `rover`'s: the naive path, the informed
    planner and the "rim" region of the coverage table all use it. Validation checks that
    the rover's desired resolution can be reached with its mast and lidar
    (`trajectories.rover_footprint`), so a bad combination fails here, not mid-run.
    terrain: the rover on terrain (`hazards.TerrainConfig`): hazard thresholds, the
    geodesic graph, and with ``terrain.execute`` the drive of both rovers' plans on the true
    terrain (`driving.drive`), whose views are then the ones scanned.
    """

    lander: trajectories.LanderConfig = trajectories.LanderConfig()
    rover: trajectories.NaiveRoverConfig = trajectories.NaiveRoverConfig()
    planner: PlannerConfig = PlannerConfig()
    lander_lidar: sensors.LidarSpec = sensors.LANDER_LIDAR
    rover_lidar: sensors.LidarSpec = sensors.ROVER_LIDAR
    backend: str = "auto"
    keep_scans: bool = True
    terrain: hazards.TerrainConfig = hazards.TerrainConfig()

    def __post_init__(self):
        types = (("lander", trajectories.LanderConfig), ("rover", trajectories.NaiveRoverConfig),
                 ("planner", PlannerConfig), ("lander_lidar", sensors.LidarSpec),
                 ("rover_lidar", sensors.LidarSpec), ("terrain", hazards.TerrainConfig))
        for name, cls in types:
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"ScenarioConfig.{name} must be a {cls.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")
        choice("ScenarioConfig", "backend", self.backend, caster.BACKENDS)
        trajectories.rover_footprint(self.rover_lidar, self.rover.mast_height_m,
                                 self.rover.desired_resolution_m)

    @classmethod
    def small(cls, **overrides) -> ScenarioConfig:
        """Settings scaled to `SceneConfig.small()` (60 m target area, 10 m pit) for tests.

        The lander lands 45 m past the pit from a 150 m start; lidars are 32 x 32 (rover)
        and 48 x 48 (lander) so a scenario runs in seconds on a CPU.
        """
        params = dict(
            lander=trajectories.LanderConfig(start_altitude_m=150.0, landing_offset_m=45.0,
                                         hover_altitude_m=25.0, scan_start_m=120.0,
                                         final_altitude_m=8.0, raster_half_width_m=15.0,
                                         landing_half_width_m=8.0, pit_aim_depth_m=6.0),
            rover=trajectories.NaiveRoverConfig(keepout_width_m=3.0, desired_resolution_m=1.0),
            planner=PlannerConfig(score_resolution=16, grid_spacing_m=6.0),
            lander_lidar=sensors.LidarSpec(fov_deg=15.0, resolution=48, max_range=1000.0),
            rover_lidar=sensors.LidarSpec(fov_deg=45.0, resolution=32, max_range=60.0),
        )
        params.update(overrides)
        return cls(**params)


class ScenarioResult(NamedTuple):
    """One scenario's outcome (host values).

    name: "lander", "rover" or "combined". model: (nx, ny, nz) uint8 voxel states.
    coverage: float, fraction of truth voxels OCCUPIED in the model (section 4.1).
    coverage_by_region: dict region -> float (`traversal.region_masks` regions plus "all").
    path_length_m: rover path length (0.0 for the lander alone).
    poses: `sensors.Pose` (m,) of every frame taken (lander and rover frames for case 3).
    source: (m,) int8, 0 for a lander frame, 1 for a rover frame.
    path: (k, 2) rover route polyline (empty for the lander alone), metres.
    waypoints: (n, 3) rover stops in order (empty for the lander alone), metres.
    plan: `planning.RoverPlan` for case 3, else None. mission: the `missions` mission(s):
        a dict with "lander" and/or "rover".
    scans: (origins (r, 3), points (r, 3), valid (r,)) numpy arrays of every ray, frames in
        the order of `poses`, or None unless keep_scans.
    timings: dict of stage seconds.
    execution: with ``terrain.execute``, the drive on the true terrain: {"drive":
        `driving.Drive`, "predicted_coverage": coverage the plan's own views give (scanned
        as planned), "views_skipped": int, "planned_poses": the plan's views, "plan_map",
        "true_map": `hazards.HazardMap`}; `poses`, `path`, `path_length_m` and the model
        are then the executed ones. None otherwise.
    """

    name: str
    model: np.ndarray
    coverage: float
    coverage_by_region: dict
    path_length_m: float
    poses: object
    source: np.ndarray
    path: np.ndarray
    waypoints: np.ndarray
    plan: object
    mission: dict
    scans: tuple | None
    timings: dict
    execution: dict | None = None

    @property
    def points(self) -> np.ndarray:
        """(q, 3) float32 valid lidar returns, metres (empty without scans)."""
        if self.scans is None:
            return np.zeros((0, 3), np.float32)
        return self.scans[1][self.scans[2]]


class StageKeys(NamedTuple):
    """The PRNG keys of a run's scanning stages (`stage_keys`); None where scans are
    noise-free."""

    lander: object
    rover: object
    informed: object
    oracle: object


def stage_keys(key) -> StageKeys:
    """The keys of the stages that scan, from a run's root key (None: all None).

    ``jax.random.split(key, 4)`` in the order lander (case 1), naive rover (case 2),
    informed rover (case 3, split again by `informed_keys`) and the achievable bound
    (`oracle_bound`). The runner's root key is ``PRNGKey(seed)`` (`experiment.run_key`);
    the trade study derives its designs' keys the same way, so its preset design scans as
    the run does.
    """
    if key is None:
        return StageKeys(None, None, None, None)
    return StageKeys(*jax.random.split(key, 4))


_INFORMED_KEYS = ("lander", "rover", "observe", "predicted")
_ROVER_KEYS = ("scan", "predicted")


def _purpose_keys(key, names) -> dict:
    """{name: key} splitting one stage's key by what it scans (all None without a key)."""
    if key is None:
        return dict.fromkeys(names)
    return dict(zip(names, jax.random.split(key, len(names)), strict=True))


def informed_keys(key) -> dict:
    """The informed rover stage's keys: {"lander" (rescanning case 1 when it kept no scans),
    "rover" (the plan's views), "observe" (the closed loop's real scans, call j uses
    ``fold_in(observe, j)``), "predicted" (the planned views an executed plan moved or
    skipped)}: ``jax.random.split(key, 4)`` in that order, or all None."""
    return _purpose_keys(key, _INFORMED_KEYS)


def scan_frames(bvh, poses, spec: sensors.LidarSpec, *, frames_per_call: int | None = None,
                backend: str = "auto", key=None, frame_keys=None):
    """Scan every pose, `frames_per_call` frames at a time (None: the execution policy's
    `frames_per_call`; results do not depend on it).

    poses: `sensors.Pose` (m,). Returns (origins (m*n, 3), points (m*n, 3), valid (m*n,))
    numpy arrays, n = spec.n_rays. The last batch is padded with copies of its last pose so
    every call has the same shape (no retrace).
    key: for a noisy spec, frame i uses ``jax.random.split(key, m)[i]``; frame_keys: (m, 2)
    keys, one a frame, given instead (a slice of a larger split, so that a frame's noise does
    not depend on the call that scans it).
    """
    m = int(np.shape(poses.pan)[0])
    n = spec.n_rays
    origins = np.empty((m * n, 3), np.float32)
    points = np.empty((m * n, 3), np.float32)
    valid = np.empty((m * n,), bool)
    if key is not None and frame_keys is not None:
        raise TypeError("scan_frames: give key or frame_keys, not both")
    if frame_keys is not None:
        keys = jnp.asarray(frame_keys)
        if keys.shape[0] != m:
            raise ValueError(f"scan_frames: frame_keys must hold one key a frame ({m}), got "
                             f"{keys.shape[0]}")
    else:
        keys = None if key is None else jax.random.split(key, max(m, 1))
    if frames_per_call is None:
        frames_per_call = runtime.policy().frames_per_call
    c = max(1, min(frames_per_call, m))
    for s in range(0, m, c):
        e = min(s + c, m)
        idx = np.minimum(np.arange(s, s + c), e - 1)
        batch = jax.tree_util.tree_map(lambda x, idx=idx: jnp.asarray(x)[idx], poses)
        if keys is None:
            out = sensors.scan_many(bvh, batch, spec, backend=backend)
        else:
            # Frame i always uses keys[i], whatever the batching.
            frames = [sensors.scan(bvh, jax.tree_util.tree_map(lambda x, i=i: x[i], batch),
                                   spec, keys[idx[i]], backend=backend) for i in range(e - s)]
            out = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)
        k = e - s
        origins[s * n:e * n] = np.asarray(out.origins[:k]).reshape(-1, 3)
        points[s * n:e * n] = np.asarray(out.points[:k]).reshape(-1, 3)
        valid[s * n:e * n] = np.asarray(out.valid[:k]).reshape(-1)
    return origins, points, valid


def _region_masks(scene, grid: VoxelGrid, keepout_width: float):
    undercut = float(getattr(getattr(scene, "config", None), "pit_undercut", 0.0) or 0.0)
    return traversal.region_masks(grid, float(scene.pit_radius), float(scene.pit_depth),
                               keepout_width, tuple(np.asarray(scene.pit_center)[:2]),
                               undercut=undercut)


def _finish(name, scene, grid, truth, cfg, sources, poses, source_ids, *, path, waypoints,
            path_length, plan, mission, timings, execution=None):
    t0 = time.perf_counter()
    model = np.asarray(traversal.merge(grid, *sources))
    timings["carve_s"] = time.perf_counter() - t0
    masks = _region_masks(scene, grid, cfg.rover.keepout_width_m)
    by_region = traversal.coverage_by_region(model, truth, masks)
    scans = None
    if cfg.keep_scans:
        scans = sources[0] if len(sources) == 1 else tuple(
            np.concatenate([src[i] for src in sources]) for i in range(3))
    return ScenarioResult(
        name=name, model=model, coverage=float(by_region["all"]),
        coverage_by_region={k: float(v) for k, v in by_region.items()},
        path_length_m=float(path_length), poses=poses, source=source_ids,
        path=path, waypoints=waypoints, plan=plan, mission=mission, scans=scans,
        timings=timings, execution=execution)


def _cat_poses(*poses):
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate([jnp.asarray(x) for x in xs]),
                                  *poses)


def _check_inputs(grid, truth):
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    if tuple(np.shape(truth)) != grid.shape:
        raise ValueError(f"truth must have the grid shape {grid.shape}, got {np.shape(truth)}")


def _lander_scans(scene, bvh, cfg, key, timings):
    t0 = time.perf_counter()
    mission = trajectories.lander_flyover(scene, cfg.lander)
    scans = scan_frames(bvh, mission.poses, cfg.lander_lidar,
                        backend=cfg.backend, key=key)
    timings["lander_scan_s"] = time.perf_counter() - t0
    return mission, scans


def run_lander_only(scene, bvh, grid: VoxelGrid, truth, cfg: ScenarioConfig | None = None,
                    *, key=None) -> ScenarioResult:
    """Case 1: the model from the lander's flyover scans alone."""
    cfg = ScenarioConfig() if cfg is None else cfg
    _check_inputs(grid, truth)
    timings = {}
    mission, scans = _lander_scans(scene, bvh, cfg, key, timings)
    m = int(np.shape(mission.poses.pan)[0])
    return _finish("lander", scene, grid, truth, cfg, [scans], mission.poses,
                   np.zeros(m, np.int8), path=np.zeros((0, 2)), waypoints=np.zeros((0, 3)),
                   path_length=0.0, plan=None, mission={"lander": mission}, timings=timings)


def run_rover_only(scene, bvh, grid: VoxelGrid, truth, cfg: ScenarioConfig | None = None,
                   *, key=None, start=None) -> ScenarioResult:
    """Case 2: the rover alone on the naive coverage path from the landing site.

    start: (2,) the rover's start; default the lander's landing site of `cfg.lander`.
    """
    cfg = ScenarioConfig() if cfg is None else cfg
    _check_inputs(grid, truth)
    keys = _purpose_keys(key, _ROVER_KEYS)
    timings = {}
    t0 = time.perf_counter()
    if start is None:
        start = trajectories.lander_flyover(scene, cfg.lander).landing_site[:2]
    mission = trajectories.naive_rover_path(scene, cfg.rover_lidar, start, cfg.rover)
    timings["path_s"] = time.perf_counter() - t0
    poses, path, path_length, waypoints = (mission.poses, mission.path,
                                           mission.path_length_m, mission.stops)
    execution = None
    if cfg.terrain.execute:
        t0 = time.perf_counter()
        stops = np.asarray(mission.stops, np.float64)[1:, :2]
        fxy = np.asarray(mission.poses.position, np.float64)[:, :2]
        stop_of = _stop_of_frames(fxy, stops)
        frame, center, radius = _map_geometry(scene, grid, cfg, start)
        plan_map = hazards.unknown_map(frame, cfg.terrain, keepout_center=center,
                                       keepout_radius=radius)
        execution = _execute(scene, grid, cfg, start, stops, mission.poses, stop_of, plan_map,
                             mission.path, bvh=bvh)
        poses, path, path_length, waypoints = _driven(scene, cfg, start, execution)
        timings["drive_s"] = time.perf_counter() - t0
    scans = _scan_rover(bvh, grid, truth, cfg, poses, keys, execution, mission.poses, [],
                        timings)
    m = int(np.shape(poses.pan)[0])
    return _finish("rover", scene, grid, truth, cfg, [scans], poses,
                   np.ones(m, np.int8), path=path, waypoints=waypoints,
                   path_length=path_length, plan=None, mission={"rover": mission},
                   timings=timings, execution=execution)


def _stop_of_frames(fxy: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """(m,) int: the stop each frame of the naive path is taken at. Frames and stops are both
    in driving order, so each frame takes the first stop at its position at or after the
    previous frame's (the path passes some positions twice: nearest-position matching would
    give a late frame an early stop)."""
    out = np.zeros(len(fxy), np.int64)
    if not len(stops):
        return out
    j = 0
    for k, p in enumerate(fxy):
        d = np.linalg.norm(stops[j:] - p, axis=1)
        at = np.flatnonzero(d < 1e-6)
        j = j + int(at[0] if len(at) else np.argmin(d))
        out[k] = j
    return out


def _map_geometry(scene, grid, cfg, start):
    """The rover's map frame (the target area and the start) and the keep-out disk
    (centre (2,), radius metres)."""

    center = np.asarray(scene.pit_center, np.float64)[:2]
    radius = paths.keepout_radius(float(scene.pit_radius), cfg.rover.keepout_width_m)
    frame = driving.rover_frame(grid, np.asarray(start, np.float64).reshape(1, -1))
    return frame, center, radius


def _execute(scene, grid, cfg, start, waypoints_xy, poses, pose_waypoint, plan_map,
             planned_path, bvh=None):
    """Drives the waypoints on the true terrain; the views of each reached waypoint move to
    where the rover stopped (true height plus the mast), the others are skipped."""

    frame, center, radius = _map_geometry(scene, grid, cfg, start)
    tcfg = cfg.terrain.resolved()
    true_map = hazards.truth_hazard_map(scene, frame, tcfg, keepout_center=center,
                                        keepout_radius=radius)
    if tcfg.shadow_elevation_deg is not None:  # a solar rover: true shadows are hazards
        true_map = hazards.with_shadows(true_map, driving.truth_shadow(scene, bvh, frame, tcfg))
    drive = driving.drive(np.asarray(start, np.float64)[:2], waypoints_xy, plan_map, true_map,
                           frame, tcfg, planned_path=planned_path)
    pose_waypoint = np.asarray(pose_waypoint, np.int64)
    taken = drive.reached[pose_waypoint] if len(pose_waypoint) else np.zeros(0, bool)
    sel = np.nonzero(taken)[0]
    executed = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[sel]), poses)
    executed = _on_ground(scene, cfg, executed, drive.stops[pose_waypoint[taken]])
    return {"drive": drive, "poses": executed, "views_skipped": int((~taken).sum()),
            "planned_poses": poses, "plan_map": plan_map, "true_map": true_map, "frame": frame,
            "pose_waypoint": pose_waypoint[taken]}


def _execute_within(scene, grid, cfg, plan, plan_map, bvh):
    """`_execute` of an informed plan; with ``planner.max_path_m`` the drive stops at the
    last waypoint reached within the budget (the drive of a prefix of the waypoints is the
    prefix of the drive: nothing ahead is known), and `execution["budget_stopped"]` records
    whether it had to."""
    budget = cfg.planner.max_path_m
    n = len(plan.waypoints)
    while True:
        sel = plan.view_waypoint < n
        views = jax.tree_util.tree_map(lambda x, sel=sel: np.asarray(x)[sel], plan.views)
        ex = _execute(scene, grid, cfg, plan.start, plan.waypoints[:n, :2], views,
                      plan.view_waypoint[sel], plan_map, plan.path, bvh=bvh)
        d = ex["drive"]
        if budget is None or d.path_length_m <= budget or n == 0:
            ex["budget_stopped"] = n < len(plan.waypoints)
            ex["waypoints_driven"] = n
            return ex
        within = np.asarray(d.stop_distance_m) <= budget  # nan (not reached): False
        over = np.flatnonzero(~within & np.asarray(d.reached))
        n = min(n - 1, int(over[0])) if len(over) else n - 1


def _observer(scene, bvh, cfg, key=None):
    """The closed loop's `observe`: the rover's real scans of some candidate views, cast
    against the true mesh from the true ground height plus the mast (as the executed plan's
    views are, `_execute`), with the rover lidar's noise: call j scans with
    ``fold_in(key, j)`` (key: `informed_keys`'s "observe"; None for a noise-free lidar)."""
    calls = [0]

    def observe(poses):
        poses = _on_ground(scene, cfg, poses, np.asarray(poses.position)[:, :2])
        k = None if key is None else jax.random.fold_in(key, calls[0])
        calls[0] += 1
        return scan_frames(bvh, poses, cfg.rover_lidar, backend=cfg.backend, key=k)

    return observe


def _on_ground(scene, cfg, poses, xy):
    """`poses` moved to `xy` (k, 2) metres at the true terrain height plus the mast."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    z = np.asarray(scene.terrain_height(xy), np.float64) + cfg.rover.mast_height_m
    return poses._replace(position=jnp.asarray(np.concatenate([xy, z[:, None]], 1),
                                               jnp.float32))


def _driven(scene, cfg, start, execution):
    """(executed poses, path, path length, stops (n + 1, 3)) of an `_execute` result."""
    d = execution["drive"]
    return execution["poses"], d.path, d.path_length_m, _stops3(scene, cfg, start, d)


def _scan_rover(bvh, grid, truth, cfg, poses, keys, execution, planned, prior, timings):
    """Scans the rover's (executed) poses; for an executed plan also records the coverage
    its planned views would have given (`_predicted`) in `execution`.

    keys: {"scan" or "rover": the poses' key, "predicted": the moved and skipped planned
    views' key} (None each for a noise-free lidar)."""
    t0 = time.perf_counter()
    key = keys["rover"] if "rover" in keys else keys["scan"]
    scans = scan_frames(bvh, poses, cfg.rover_lidar,
                        backend=cfg.backend, key=key)
    timings["rover_scan_s"] = time.perf_counter() - t0
    if execution is not None:
        execution["predicted_coverage"] = _predicted(bvh, grid, truth, cfg, planned, prior,
                                                     timings, executed=(poses, scans),
                                                     key=keys["predicted"])
    return scans


def _stops3(scene, cfg, start, drive):
    """(n + 1, 3) the start and the reached stops at the mast height, metres."""
    xy = np.concatenate([np.asarray(start, np.float64)[None, :2], drive.stops[drive.reached]])
    z = np.asarray(scene.terrain_height(xy), np.float64) + cfg.rover.mast_height_m
    return np.concatenate([xy, z[:, None]], axis=1)


def _same_views(planned, executed, tol_m: float = 1e-3) -> np.ndarray:
    """(m_planned,) int index of an executed view identical to each planned one (same pan and
    tilt, position within tol_m), -1 where there is none."""
    pp = np.asarray(planned.position, np.float64)
    ep = np.asarray(executed.position, np.float64)
    out = np.full(len(pp), -1, np.int64)
    if not len(pp) or not len(ep):
        return out
    same = ((np.linalg.norm(pp[:, None] - ep[None], axis=2) <= tol_m)
            & (np.asarray(planned.pan)[:, None] == np.asarray(executed.pan)[None])
            & (np.asarray(planned.tilt)[:, None] == np.asarray(executed.tilt)[None]))
    hit = same.any(axis=1)
    out[hit] = np.argmax(same[hit], axis=1)
    return out


def _predicted(bvh, grid, truth, cfg, planned_poses, prior_scans, timings, executed=None,
               key=None):
    """Coverage the plan's own views would give (scanned as planned, with `prior_scans`).

    executed: (poses, scans) of the executed views: a planned view the rover took unchanged
    (`_same_views`) reuses that frame instead of being scanned again (same pose, same rays);
    only the moved and skipped views are scanned (with `key` for a noisy lidar: planned view
    i uses ``jax.random.split(key, m)[i]``).
    """
    t0 = time.perf_counter()
    m = int(np.shape(planned_poses.pan)[0])
    sources = list(prior_scans)
    if m:
        n = cfg.rover_lidar.n_rays
        same = _same_views(planned_poses, executed[0]) if executed is not None else \
            np.full(m, -1, np.int64)
        if (same >= 0).any():
            rows = (same[same >= 0][:, None] * n + np.arange(n)[None]).reshape(-1)
            sources.append(tuple(np.asarray(a)[rows] for a in executed[1]))
        rest = np.nonzero(same < 0)[0]
        if len(rest):  # the moved and skipped views
            moved = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[rest]),
                                           planned_poses)
            keys = None if key is None else jax.random.split(key, m)[rest]
            sources.append(scan_frames(bvh, moved, cfg.rover_lidar,
                                       backend=cfg.backend, frame_keys=keys))
    model = np.asarray(traversal.merge(grid, *sources))
    timings["predicted_s"] = time.perf_counter() - t0
    return float(traversal.coverage(model, truth))


def run_informed(scene, bvh, grid: VoxelGrid, truth, cfg: ScenarioConfig | None = None,
                 *, key=None, lander: ScenarioResult | None = None) -> ScenarioResult:
    """Case 3: plan the rover from the case-1 model, scan the plan, merge with the lander.

    lander: a case-1 result to reuse (its model plans the rover; its frames are rescanned
    only if it kept no scans). Default: run case 1 first.
    """
    cfg = ScenarioConfig() if cfg is None else cfg
    _check_inputs(grid, truth)
    keys = informed_keys(key)
    k_lander = keys["lander"]
    timings = {}
    if lander is None:
        lander = run_lander_only(scene, bvh, grid, truth, cfg, key=k_lander)
    lmission = lander.mission["lander"]
    t0 = time.perf_counter()
    if lander.scans is not None:
        lscans = lander.scans
    else:
        lscans = scan_frames(bvh, lmission.poses, cfg.lander_lidar,
                             backend=cfg.backend,
                             key=k_lander)
    timings["lander_scan_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    observe = (_observer(scene, bvh, cfg, keys["observe"]) if cfg.planner.mode == "closed"
               else None)
    plan = planning.plan_rover_views(lander.model, grid, scene, lmission.landing_site[:2],
                                     cfg.planner, spec=cfg.rover_lidar, rover=cfg.rover,
                                     terrain=cfg.terrain, observe=observe)
    timings["plan_s"] = time.perf_counter() - t0
    timings.update({f"plan_{k}": v for k, v in plan.timings.items()})
    views, path, path_length = plan.views, plan.path, plan.path_length_m
    waypoints = np.concatenate([plan.start[None], plan.waypoints])
    execution = None
    if cfg.terrain.execute:
        t0 = time.perf_counter()
        if plan.terrain is not None:
            plan_map = plan.terrain["map"]
        else:
            frame, center, radius = _map_geometry(scene, grid, cfg, plan.start)
            plan_map = driving.model_map(lander.model, grid, frame, cfg.terrain.resolved(),
                                         keepout_center=center, keepout_radius=radius)
        execution = _execute_within(scene, grid, cfg, plan, plan_map, bvh)
        views, path, path_length, waypoints = _driven(scene, cfg, plan.start, execution)
        timings["drive_s"] = time.perf_counter() - t0
    rscans = _scan_rover(bvh, grid, truth, cfg, views, keys, execution, plan.views,
                         [lscans], timings)
    ml = int(np.shape(lmission.poses.pan)[0])
    mr = int(np.shape(views.pan)[0])
    poses = _cat_poses(lmission.poses, views) if mr else lmission.poses
    source = np.concatenate([np.zeros(ml, np.int8), np.ones(mr, np.int8)])
    return _finish("combined", scene, grid, truth, cfg, [lscans, rscans], poses, source,
                   path=path, waypoints=waypoints, path_length=path_length,
                   plan=plan, mission={"lander": lmission}, timings=timings,
                   execution=execution)


def oracle_bound(scene, bvh, grid: VoxelGrid, truth, cfg: ScenarioConfig, lander, plan, *,
                 views_per_call: int | None = None, key=None) -> dict | None:
    """The achievable bound: the lander model plus EVERY candidate view of the plan's grid.

    Every candidate view of `plan` (`planning.RoverPlan`: its candidate positions, the
    terrain-snapped ones where planned on terrain, and `cfg.planner`'s pans and tilts) is
    cast at full `cfg.rover_lidar` resolution against the true mesh from the true ground
    height plus the mast, `views_per_call` views at a time (default: the execution
    policy's `frames_per_call`; only the voxel ids of each block's returns are kept, so
    memory stays bounded). Coverage is the share of truth voxels holding a return (of the
    lander or of any view): carving only ever writes EMPTY to voxels without one, so it is
    the coverage of
    ``traversal.merge(lander scans, all candidate scans)`` without carving 10^7-10^8 rays.
    Where the backend casts in one call (Embree on the CPU, Warp: `caster.one_call_scene`),
    each block is cast and binned in one program (`_view_truth_voxels`) with the library's
    own distances, so a return within float rounding of a voxel face may fall on the other
    side of it than in the rover's own scans (on the quick preset a few views' ids moved, the
    coverage not at all: docs/BENCHMARKS.md); the JAX kernel's path scans with `scan_frames`
    as the stages do.
    lander: the case-1 result. key: for a noisy rover lidar (`stage_keys`'s "oracle"): flat
    view i uses ``jax.random.split(key, n_views)[i]``, whatever `views_per_call`.
    Returns None when ``cfg.planner.oracle`` is off, else
    {"coverage", "coverage_by_region", "n_positions", "n_views", "rays_per_view",
    "truth_voxels_seen", "time_s", "scan_s" (of it, casting and binning), "view_truth_ids": (CSR ids
    (q,) int64 of the truth voxels each view returns from, offsets (n_views + 1,) int64;
    flat view = position * n_views + view), "lander_truth_ids": (q_l,) int64}; the last
    two are for `evaluation`'s curves.
    """
    if not cfg.planner.oracle:
        return None
    t0 = time.perf_counter()
    cand = np.asarray(plan.candidates)
    p, v = len(cand), cfg.planner.n_views
    poses = candidate_poses(cand, cfg.planner)
    flat = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape((p * v,) + x.shape[2:]),
                                  poses)
    flat = _on_ground(scene, cfg, flat, flat.position[:, :2])
    truth_flat = np.asarray(truth, bool).reshape(-1)
    n = cfg.rover_lidar.n_rays
    block = runtime.policy().frames_per_call if views_per_call is None else int(views_per_call)
    view_keys = None if key is None else jax.random.split(key, max(p * v, 1))
    target = caster.jit_scene(bvh, caster.resolve_backend(cfg.backend))
    one_call = caster.one_call_scene(target)
    truth_dev = jnp.asarray(truth_flat) if one_call else None
    ids, offsets, base, scan_s = [], [np.zeros(1, np.int64)], 0, 0.0
    for s in range(0, p * v, block):
        e = min(s + block, p * v)
        t1 = time.perf_counter()
        if one_call:
            # Every call the same shape: the last block padded with its last view.
            take = np.minimum(np.arange(s, s + block), e - 1)
            part = jax.tree_util.tree_map(lambda x, take=take: jnp.asarray(x[take]), flat)
            vox = np.asarray(runtime.call(
                _view_truth_voxels, target, truth_dev, part,
                None if view_keys is None else view_keys[take], grid=grid,
                spec=cfg.rover_lidar))[:e - s].reshape(-1)
            view = np.repeat(np.arange(s, e), n)[vox >= 0]
            vox = vox[vox >= 0].astype(np.int64)
        else:
            part = jax.tree_util.tree_map(lambda x, s=s, e=e: x[s:e], flat)
            _, pts, ok = scan_frames(bvh, part, cfg.rover_lidar, backend=cfg.backend,
                                     frame_keys=None if view_keys is None else view_keys[s:e])
            vox, view = _truth_ids(grid, truth_flat, pts, ok, np.repeat(np.arange(s, e), n))
        scan_s += time.perf_counter() - t1
        key = np.unique(view * grid.size + vox)  # sorted by view, then voxel
        ids.append(key % grid.size)
        offsets.append(base + np.searchsorted(key // grid.size, np.arange(s, e), side="right"))
        base += len(key)
    ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    offsets = np.concatenate(offsets).astype(np.int64)
    lander_ids = np.flatnonzero((np.asarray(lander.model) == traversal.OCCUPIED).reshape(-1)
                                & truth_flat)
    model = np.zeros(grid.size, np.uint8)
    model[lander_ids] = traversal.OCCUPIED
    model[ids] = traversal.OCCUPIED
    model = model.reshape(grid.shape)
    by_region = traversal.coverage_by_region(model, truth, _region_masks(scene, grid,
                                                                      cfg.rover.keepout_width_m))
    return {"coverage": float(by_region["all"]),
            "coverage_by_region": {k: float(x) for k, x in by_region.items()},
            "n_positions": int(p), "n_views": int(p * v), "rays_per_view": int(n),
            "truth_voxels_seen": int(np.sum(model == traversal.OCCUPIED)),
            "time_s": time.perf_counter() - t0, "scan_s": scan_s,
            "view_truth_ids": (ids, offsets), "lander_truth_ids": lander_ids}


@functools.partial(runtime.jit, static_argnames=("grid", "spec"))
def _view_truth_voxels(scene, truth_flat, poses, keys, *, grid: VoxelGrid,
                       spec: sensors.LidarSpec):
    """(m, n) int32: the flat id of the truth voxel each ray of m views returns from, -1 for
    none (no return, outside the grid, or not a truth voxel). One program per block of views
    for a scene cast in one call (`caster.one_call_scene`: Embree, Warp): its rays reach the
    library at once, and only these ids come back to the host, not the scans.

    The distances are the library's own (``exact_t=False``, skipping the kernel's triangle
    test on each hit face, which was most of the bound's cost after Embree itself): they
    agree with the test's to ~1e-6 relative on the same face, so a return changes voxel only
    within float rounding of a voxel face; the bound moves by far less than 0.1 point
    (measured in docs/BENCHMARKS.md, tested against the exact merge).
    truth_flat: (grid.size,) bool; poses: `sensors.Pose` (m,); keys: (m, 2) or None.
    """
    scan_fn = sensors.make_scanner(spec, chunk_size=1, exact_t=False)
    if keys is None:
        scans = jax.vmap(lambda pose: scan_fn(scene, pose))(poses)
    else:
        scans = jax.vmap(lambda pose, k: scan_fn(scene, pose, k))(poses, keys)
    ijk = grid.index(scans.points)
    ok = scans.valid & grid.inside(ijk)
    vox = jnp.where(ok, grid.flat(ijk), 0)
    return jnp.where(ok & truth_flat[vox], vox, -1).astype(jnp.int32)


def _truth_ids(grid, truth_flat, points, valid, tag):
    """Flat ids of the truth voxels holding the valid `points`, with each one's `tag`."""
    ijk = grid.index(np.asarray(points, np.float32))
    ok = np.asarray(valid, bool) & grid.inside(ijk)
    vox = np.zeros(len(ok), np.int64)
    vox[ok] = grid.flat(ijk[ok])
    ok &= truth_flat[vox]
    return vox[ok], np.asarray(tag)[ok]


def run_all(scene, bvh, grid: VoxelGrid, truth, cfg: ScenarioConfig | None = None, *,
            key=None) -> dict[str, ScenarioResult]:
    """All three cases; case 3 reuses case 1. Returns {"lander", "rover", "combined"}."""
    cfg = ScenarioConfig() if cfg is None else cfg
    keys = stage_keys(key)
    lander = run_lander_only(scene, bvh, grid, truth, cfg, key=keys.lander)
    rover = run_rover_only(scene, bvh, grid, truth, cfg, key=keys.rover)
    informed = run_informed(scene, bvh, grid, truth, cfg, key=keys.informed, lander=lander)
    return {"lander": lander, "rover": rover, "combined": informed}
