"""What a configuration needs, known before any work: voxels, index ranges and peak memory.

`estimate(cfg)` works from the configuration alone (no scene, no JAX work; milliseconds):

- the ground-truth / model grid: x and y exactly as `truth.default_grid` makes them (the
  target area), z from the pit depth below the rim and the terrain's relief above it
  (3 x roughness_rms plus the tallest rock; a DEM's own relief is not known before loading
  it), with the same margins and snapping;
- the scene's triangles from its lattice (`SceneConfig.lattice`) plus the pit wall;
- the frames: the lander's exactly (`trajectories.lander_frame_times`), the naive rover's
  exactly (its path depends on the target area, the pit and the rover only, so it is
  planned on a flat stand-in scene), the informed rover's assumed equal to the naive
  rover's (it depends on the lander model; the greedy budget bounds it at
  ``planner.max_steps * planner.n_views``, and the index checks use that bound);
- the peak resident memory of a run, as the largest of four moments (building the ground
  truth, building the BVH, carving and planning, writing the run directory with its
  figures), from per-element costs calibrated against the measured peaks of real runs
  (`experiments/bench_resources.py`, docs/BENCHMARKS.md).

`check(cfg)` raises `errors.ConfigError` with one line (what does not fit, the estimate, the
nearest value of the responsible field that fits) when a configuration needs indices beyond
int32 (flat voxel ids with their spare slot, rays of one cast or carve call, the scoring ids,
BVH entries; the kernels index with int32, JAX's default) or more memory than the machine
has available (``MemAvailable`` of /proc/meminfo, or `memory_bytes`), or leaves the planner
no candidate position. Of the fields that can change a problem it names the one the user set
(a value that differs from the preset's), else the usual one. Nothing large is built: the
candidate grid is counted (`candidates.candidate_count`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import types

import numpy as np

from skylight_jax.core import config, runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import presets
from skylight_jax.missions import trajectories
from skylight_jax.planning.candidates import candidate_count, grid_axis
from skylight_jax.terrain import paths
from skylight_jax.voxels.grid import VoxelGrid
from skylight_jax.voxels.truth import DEFAULT_CHUNK, DEFAULT_MARGIN

__all__ = ["INT32_MAX", "Estimate", "available_memory", "check", "estimate"]

INT32_MAX = 2**31 - 1

# Per-element costs at the peak, bytes (calibrated, see the module doc). The process itself:
# Python, NumPy, JAX and the compiled kernels of one run.
BASE_BYTES = 650e6
# The scene while it is built (heightfields, FFT noise, mesh) and what stays of it.
SCENE_BUILD_PER_TRIANGLE = 145
SCENE_KEPT_PER_TRIANGLE = 75
# The BVH while it is built (host SAH builder) and what stays (JAX BVH + Embree scene).
BVH_BUILD_PER_TRIANGLE = 530
BVH_KEPT_PER_TRIANGLE = 165
# Model-sized (one byte a voxel) arrays alive while a scenario carves and plans: the truth,
# the finished models, each device's start model and loop buffers, the merge and its copy.
MODELS_HELD = 16.5
# A ray kept for figures and case 3 (origins, points float32, valid), and a ray in flight in
# one carve call (its segment, walk state and sort keys on the device).
KEPT_PER_RAY = 25
CARVE_PER_RAY = 130
# Writing the run directory: the figures (matplotlib) on top of the results it holds.
FIGURES_BYTES = 250e6
# Ground-truth voxelization: bytes per tested (triangle, voxel) pair of one chunk, and per
# triangle inside the grid (its vertices, index boxes and pair counts).
TRUTH_PER_PAIR = 350
TRUTH_PER_TRIANGLE = 250


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Resources one run of a configuration needs (see the module doc for how each is found).

    grid_shape: (nx, ny, nz) of the ground-truth / model grid; voxels: their product.
    model_bytes: one uint8 voxel model; models_held: model-sized arrays alive at the peak.
    truth_work_bytes: working memory of the ground-truth voxelization (beyond the result).
    triangles: scene triangles; scene_bytes, bvh_bytes: what the mesh and the BVHs keep.
    frames: (lander, naive rover, informed rover) frames (the last one assumed, see above).
    rays_per_call: rays of the largest cast call (the execution policy's frames_per_call
        frames of one lidar, or all of a scenario's frames if fewer).
    rays_per_carve: rays of the largest carve call (every frame of one scenario), expected;
        rays_per_carve_max: the same with the informed rover at its greedy budget.
    scoring_ids: entries of the planner's view-scoring output (views x rays x depth).
    candidate_views: the planner's candidate views (positions x pans x tilts; on terrain
        before the snapping, which can only drop some).
    bvh_entries: float32 entries of the BVH's leaf array.
    peak_bytes: the expected peak resident memory of the run, bytes.
    """

    grid_shape: tuple[int, int, int]
    voxels: int
    model_bytes: int
    models_held: float
    truth_work_bytes: int
    triangles: int
    scene_bytes: int
    bvh_bytes: int
    frames: tuple[int, int, int]
    rays_per_call: int
    rays_per_carve: int
    rays_per_carve_max: int
    scoring_ids: int
    candidate_views: int
    bvh_entries: int
    peak_bytes: int
    peak_parts: dict = dataclasses.field(default_factory=dict, compare=False, hash=False)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["grid_shape"] = list(self.grid_shape)
        d["frames"] = list(self.frames)
        return d

    def summary(self) -> str:
        """One line: the grid, the dominant memory terms and the peak."""
        nx, ny, nz = self.grid_shape
        parts = ", ".join(f"{k} {_gb(v)}" for k, v in self.peak_parts.items())
        return (f"grid {nx} x {ny} x {nz} = {self.voxels:,} voxels, {self.triangles:,} "
                f"triangles, {self.rays_per_carve:,} rays per carve call, peak ~"
                f"{_gb(self.peak_bytes)} ({parts})")


def _gb(n: float) -> str:
    """Bytes in words: MB below 1 GB, else GB with 3-4 digits."""
    if n < 1e9:
        return f"{n / 1e6:.0f} MB"
    return f"{n / 1e9:.2f} GB" if n < 1e11 else f"{n / 1e9:.0f} GB"


def _grid_shape(scene, voxel_size: float) -> tuple[int, int, int]:
    """`truth.default_grid`'s shape for a scene config, z from the relief (module doc)."""

    half = scene.target_size / 2
    z_lo = -scene.pit_depth - 4 * scene.floor_roughness
    z_hi = 3 * scene.roughness_rms + scene.rock_height_ratio * scene.rock_d_max
    v = float(voxel_size)
    lo = math.floor(z_lo / v - DEFAULT_MARGIN) * v
    hi = math.ceil(z_hi / v + DEFAULT_MARGIN) * v
    return VoxelGrid.covering((-half, -half, lo), (half, half, hi), v).shape


def _triangles(scene) -> int:
    """Scene triangles: the terrain lattice (two a cell, the far field every k-th post) plus
    the pit wall rings (the floor disc replaces about the cells cut out for the pit; a bowl's
    wall is its slope from the rim to the floor)."""
    n, h, k, f = scene.lattice
    cells = (2 * f) ** 2 + ((2 * n) ** 2 - (2 * f) ** 2) // (k * k)
    return int(2 * cells + 2 * _wall_cells(scene, h))


def _wall_slant(scene) -> float:
    """The wall's length from rim to floor (metres): its depth, or a bowl's slope."""
    return math.hypot(scene.pit_depth, scene.pit_radius - scene.floor_radius)


def _wall_cells(scene, h: float) -> int:
    """Cells of the wall's ring surface: angles around its widest ring x levels down it."""
    return math.ceil(2 * math.pi * scene.outer_radius / h) * math.ceil(_wall_slant(scene) / h)


def _flat_site(target_size: float, pit_radius: float):
    """A flat stand-in of a scene: the target area and the pit (centred), which is all the
    path and candidate planners read of it besides the terrain height (zero here: heights
    move poses, not their number)."""
    half = target_size / 2
    return types.SimpleNamespace(
        pit_center=np.zeros(2), pit_radius=pit_radius,
        target_bounds=((-half, -half), (half, half)),
        terrain_height=lambda xy: np.zeros(np.shape(xy)[:-1]))


def _frames(scene_key, lander, rover, rover_lidar, planner) -> tuple[int, int, int]:
    """(lander, naive rover, candidate views) counts; the scene enters by its target area and
    pit only (`scene_key`, see `_flat_site`). The candidates are counted, not built
    (`candidates.candidate_count`), so a fine grid costs no memory here."""
    return (*_mission_frames(scene_key, lander, rover, rover_lidar),
            _candidate_views(scene_key, rover, planner))


@functools.lru_cache(maxsize=64)
def _mission_frames(scene_key, lander, rover, rover_lidar) -> tuple[int, int]:
    """(lander, naive rover) frames (cached apart from the planner, which a refusal's search
    for a value that fits varies)."""
    n_lander = len(trajectories.lander_frame_times(lander)[0])
    heading = math.radians(lander.heading_deg)
    start = lander.landing_offset_m * np.array([math.cos(heading), math.sin(heading)])
    path = trajectories.naive_rover_path(_flat_site(*scene_key), rover_lidar, start, rover)
    return n_lander, int(np.shape(path.kind)[0])


@functools.lru_cache(maxsize=256)
def _candidate_views(scene_key, rover, planner) -> int:
    return candidate_count(_flat_site(*scene_key), planner, rover=rover) * \
        planner.n_views


def estimate(cfg) -> Estimate:
    """The `Estimate` of one run of `cfg` (a `presets.ExperimentConfig`); see the module doc."""
    scene = cfg.scene.resolved()
    shape = _grid_shape(scene, cfg.voxel_size)
    voxels = int(np.prod(shape, dtype=np.int64))
    tri = _triangles(scene)
    n_lander, n_rover, n_views = _frames(
        (scene.target_size, scene.pit_radius), cfg.lander, cfg.rover, cfg.rover_lidar,
        cfg.planner)
    n_informed = min(n_rover, cfg.planner.max_steps * cfg.planner.n_views)
    n_informed_max = cfg.planner.max_steps * cfg.planner.n_views
    r_lander, r_rover = cfg.lander_lidar.n_rays, cfg.rover_lidar.n_rays
    rays_kept = n_lander * r_lander + (n_rover + n_informed) * r_rover
    rays_carve = max(n_lander * r_lander, n_rover * r_rover,
                     n_lander * r_lander + n_informed * r_rover)
    rays_carve_max = max(rays_carve, n_lander * r_lander + n_informed_max * r_rover)
    # scan calls hold the runtime's frames_per_call frames, or all of a scenario's if fewer
    fpc = runtime.policy().frames_per_call
    rays_call = max(min(fpc, n_lander) * r_lander, min(fpc, max(n_rover, n_informed_max)) * r_rover)
    depth = cfg.planner.depth
    scoring_ids = n_views * cfg.planner.score_resolution ** 2 * depth
    # Ground truth: the target's triangles (terrain cells, wall, floor) and ~4 tested pairs
    # per surface voxel, at most one chunk of pairs at a time.

    h = scene.lattice_spacing
    tri_grid = 2 * (scene.target_size / h) ** 2 + 2 * _wall_cells(scene, h)
    surface = shape[0] * shape[1] * 1.5 + (2 * math.pi * scene.outer_radius * _wall_slant(scene)
                                           / cfg.voxel_size ** 2)
    truth_work = int(min(4 * surface, DEFAULT_CHUNK) * TRUTH_PER_PAIR
                     + tri_grid * TRUTH_PER_TRIANGLE)
    scene_kept = tri * SCENE_KEPT_PER_TRIANGLE
    bvh_kept = tri * BVH_KEPT_PER_TRIANGLE
    moments = {
        "truth": BASE_BYTES + scene_kept + voxels + truth_work,
        "bvh": BASE_BYTES + max(tri * SCENE_BUILD_PER_TRIANGLE,
                                scene_kept + voxels + tri * BVH_BUILD_PER_TRIANGLE),
        "carve": (BASE_BYTES + scene_kept + bvh_kept + rays_kept * KEPT_PER_RAY
                  + rays_carve * CARVE_PER_RAY + voxels * MODELS_HELD),
        # the run directory: the truth and three models, the kept rays, the figures
        "write": (BASE_BYTES + scene_kept + bvh_kept + rays_kept * KEPT_PER_RAY + 4 * voxels
                  + (FIGURES_BYTES if cfg.figures else 0)),
    }
    peak = max(moments.values())
    parts = {"process": BASE_BYTES, "voxels": voxels * MODELS_HELD,
             "scene+bvh": scene_kept + bvh_kept,
             "rays": rays_kept * KEPT_PER_RAY + rays_carve * CARVE_PER_RAY}
    if moments["bvh"] == peak:
        parts["bvh build"] = tri * BVH_BUILD_PER_TRIANGLE
    if moments["write"] == peak and cfg.figures:
        parts["figures"] = FIGURES_BYTES
    return Estimate(
        grid_shape=tuple(int(s) for s in shape), voxels=voxels, model_bytes=voxels,
        models_held=MODELS_HELD, truth_work_bytes=truth_work, triangles=tri,
        scene_bytes=int(scene_kept), bvh_bytes=int(bvh_kept),
        frames=(n_lander, n_rover, n_informed), rays_per_call=int(rays_call),
        rays_per_carve=int(rays_carve), rays_per_carve_max=int(rays_carve_max),
        scoring_ids=int(scoring_ids), candidate_views=int(n_views),
        bvh_entries=int(math.ceil(tri * 1.25) * 9),
        peak_bytes=int(peak), peak_parts={k: int(v) for k, v in parts.items()})


def available_memory() -> int:
    """Bytes of memory available to a new allocation now (``MemAvailable``, else the free
    physical pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


# The fields responsible for each kind of problem, the usual one first: a refusal names the
# first of them that the user set (`_user_keys`), else the first. A float field fits when
# larger (voxel, mesh and grid sizes), an integer field when smaller (resolutions, the greedy
# budget).
_VOXELS = ("voxel_size",)
_TRIANGLES = ("scene.spacing",)
_CALL = ("rover_lidar.resolution", "lander_lidar.resolution")
_SCORING = ("planner.score_resolution", "planner.grid_spacing_m", "planner.ring_spacing_m",
            "planner.n_pans", "planner.depth")
_RAYS = ("rover_lidar.resolution", "lander_lidar.resolution", "planner.max_steps")
_CANDIDATES = ("planner.grid_spacing_m", "rover.keepout_width_m")
# Upper limits of the float fields a refusal may suggest.
_FLOAT_LIMITS = {
    "voxel_size": lambda cfg: 10.0,
    "scene.spacing": lambda cfg: float(min(cfg.scene.pit_radius, cfg.scene.pit_depth) / 4),
    "planner.grid_spacing_m": lambda cfg: float(cfg.scene.target_size),
    "planner.ring_spacing_m": lambda cfg: 2 * math.pi * (cfg.scene.pit_radius
                                                         + cfg.rover.keepout_width_m),
}


def _problems(est: Estimate, memory_bytes: int) -> list[tuple[str, tuple[str, ...]]]:
    """What does not fit: [(reason, the fields that can change it)]; no candidate views at
    all comes first (reason None: `_no_candidates` words it)."""
    out = []
    if est.candidate_views == 0:
        out.append((None, _CANDIDATES))
    if est.voxels + 1 > INT32_MAX:  # flat ids in [0, voxels]: voxels is the spare slot
        out.append((f"{est.voxels:,} voxels (+1 spare) exceed the int32 voxel ids "
                    f"({INT32_MAX:,})", _VOXELS))
    if 3 * est.rays_per_call > INT32_MAX:
        out.append((f"{est.rays_per_call:,} rays per cast call exceed int32 indices "
                    f"(3 coordinates a ray)", _CALL))
    if 3 * est.rays_per_carve_max > INT32_MAX:
        out.append((f"up to {est.rays_per_carve_max:,} rays per carve call exceed int32 "
                    f"indices (3 coordinates a ray)", _RAYS))
    if est.scoring_ids > INT32_MAX:
        out.append((f"{est.scoring_ids:,} view-scoring ids exceed int32 indices", _SCORING))
    if est.bvh_entries > INT32_MAX:
        out.append((f"{est.bvh_entries:,} BVH entries exceed int32 indices", _TRIANGLES))
    if est.peak_bytes > memory_bytes:
        parts = dict(est.peak_parts)
        parts.pop("process", None)
        top = max(parts, key=parts.get)
        fields = {"voxels": _VOXELS, "scene+bvh": _TRIANGLES, "bvh build": _TRIANGLES,
                  "rays": _RAYS, "figures": _VOXELS}[top]
        out.append((f"~{_gb(est.peak_bytes)} of memory at the peak, more than the "
                    f"{_gb(memory_bytes)} available", fields))
    return out


def _user_keys(cfg) -> set[str]:
    """The keys whose values differ from those of the preset `cfg` is named after (the keys
    the user set); none when its name is not a preset's."""
    if cfg.name not in presets.PRESETS:
        return set()
    base = presets.preset(cfg.name)
    return {k for k in config.leaf_paths(cfg) if config.get_path(cfg, k) != config.get_path(
        base, k)}


def _no_candidates(cfg, key: str) -> str:
    """One line: why the planner has no candidate position, and what `key` must be."""
    p, r, t = cfg.planner, cfg.scene.pit_radius, cfg.scene.target_size
    w = cfg.rover.keepout_width_m
    r_keep = paths.keepout_radius(r, w)
    n, offset = grid_axis(-t / 2, t / 2, p.grid_spacing_m)
    why = (f"the planner's {n} x {n} grid of {p.grid_spacing_m:g} m cells over the {t:g} m "
           f"target area lies inside the keep-out disc (scene.pit_radius {r:g} + "
           f"rover.keepout_width_m {w:g} = {r_keep:g} m)")
    if key == "rover.keepout_width_m":  # the farthest cell centre must lie outside the disc
        far = math.hypot(*(2 * [abs(offset + 0.5 * p.grid_spacing_m)]))
        hint = f"{key} must be < {far - r:.4g} metres with this grid"
    else:  # in a grid of k cells the centres move out with the spacing: k = 1, 2, ...
        site = _flat_site(t, r)
        fits = next((t / k for k in range(1, 4097) if candidate_count(
            site, dataclasses.replace(p, grid_spacing_m=t / k), rover=cfg.rover)), None)
        hint = (f"{key} must be <= {fits:.4g} metres here (or planner.ring_spacing_m > 0)"
                if fits else "no grid spacing leaves one; reduce rover.keepout_width_m")
    return (f"{key}={config.get_path(cfg, key)} leaves no candidate rover position: {why}; "
            f"{hint}")


def _with(cfg, key: str, value):

    return config.override(cfg, key, value)


def _fits(cfg, memory_bytes: int) -> bool:
    return not _problems(estimate(cfg), memory_bytes)


def _nice_up(x: float) -> float:
    """x rounded up to two significant digits."""
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    return round(math.ceil(x / step - 1e-9) * step, 12)


def _nearest(cfg, key: str, memory_bytes: int):
    """The value of `key` nearest its current one with which `cfg` fits, or None."""

    current = config.get_path(cfg, key)

    def ok(value):
        try:
            return _fits(_with(cfg, key, value), memory_bytes)
        except ConfigError:  # the value is not allowed with the other fields
            return False

    if isinstance(current, tuple):  # (rows, cols) resolutions: scale both sides
        current = max(current)
    if isinstance(current, int):  # integers fit when smaller: halve until one fits
        hi = int(current)  # fails
        lo = hi // 2
        while lo >= 1 and not ok(lo):
            hi, lo = lo, lo // 2
        if lo < 1:
            return None
        while hi - lo > 1:  # lo fits, hi fails
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo
    # floats fit when larger (voxel, mesh and grid sizes): double until one fits, up to the
    # limit
    limit = _FLOAT_LIMITS[key](cfg)
    lo, hi = float(current), min(2 * float(current), limit)  # lo fails
    while not ok(hi):
        if hi >= limit:
            return None
        lo, hi = hi, min(2 * hi, limit)
    for _ in range(40):  # lo fails, hi fits
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
        if hi / lo < 1.001:
            break
    value = min(_nice_up(hi), limit)
    while not ok(value) and value < limit:  # the grid's z snapping is not monotone
        value = min(_nice_up(value * 1.01), limit)
    return value


def check(cfg, *, memory_bytes: int | None = None) -> Estimate:
    """Raise `ConfigError` (one line) unless `cfg` fits int32 indices and the memory.

    memory_bytes: the memory a run may use (default: `available_memory()` now).
    Returns the `Estimate` when it fits. The message names what does not fit, the estimate,
    and the nearest value of the responsible field that fits (checked with this function).
    The machine's runtime settings are checked first (`runtime.policy`: JAX_PLATFORMS and
    the SKYLIGHT_* variables), so a bad one is refused here too, before any work.
    """

    runtime.policy()
    memory_bytes = available_memory() if memory_bytes is None else int(memory_bytes)
    est = estimate(cfg)
    problems = _problems(est, memory_bytes)
    if not problems:
        return est

    reason, fields = problems[0]
    user = _user_keys(cfg)
    key = next((f for f in fields if f in user), fields[0])
    if reason is None:
        raise ConfigError(_no_candidates(cfg, key))
    current = config.get_path(cfg, key)
    fit = _nearest(cfg, key, memory_bytes)
    hint = (f"the nearest value that fits is {key}={fit}" if fit is not None else
            f"no value of {key} alone fits; reduce the target area, the lidars or the scene")
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    raise ConfigError(f"{key}={current} does not fit: {reason}{more}; estimate: "
                      f"{est.summary()}; {hint}")
