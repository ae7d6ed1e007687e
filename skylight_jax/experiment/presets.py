"""The experiment's configuration: `ExperimentConfig`, the named presets and overrides.

`resolve(preset, config_files, sets)` merges every override (config files, then ``--set``
assignments; a later one wins for the same key) into one nested dict and builds the
configuration from it in one pass, so each section is validated once with all of its new
values and the order of overrides never matters. `apply_set` / `apply_file` apply one
override at a time (each result must be valid on its own).
"""

from __future__ import annotations

import dataclasses
import math
import os

from skylight_jax.core import config as _config
from skylight_jax.core.checks import SEED_MAX, budget, choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment.localized import LocalizationConfig
from skylight_jax.experiment.localized import check as _check_localization
from skylight_jax.experiment.scenarios import ScenarioConfig
from skylight_jax.missions import trajectories
from skylight_jax.missions.clock import ClockConfig
from skylight_jax.missions.trajectories import LanderConfig, NaiveRoverConfig
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.raycast.caster import BACKENDS
from skylight_jax.scene.generate import SceneConfig
from skylight_jax.sensing.sensors import LANDER_LIDAR, ROVER_LIDAR, LidarSpec
from skylight_jax.terrain.hazards import TerrainConfig, check_footprint
from skylight_jax.terrain.illumination import ShadowConfig
from skylight_jax.voxels.grid import VoxelGrid


def _floats(name, values, lo, hi, *, lo_open=False):
    vals = tuple(float(number("TradeConfig", name, v, lo, hi, lo_open=lo_open))
                 for v in values)
    if not vals:
        raise ConfigError(f"TradeConfig.{name} must list at least one value")
    if len(set(vals)) != len(vals):
        raise ConfigError(f"TradeConfig.{name} must not repeat a value, got {list(vals)}")
    return vals


@dataclasses.dataclass(frozen=True)
class TradeConfig:
    """The grid of the trade study (``skylight-jax trade``; the experiment's `trade` section,
    which a single run does not read).

    speeds_mps: along-track speeds of the glide, m/s (the paper flies 7.5).
    pass_altitudes_m: altitudes over the pit centre, metres (the paper preset: 102). None
        (the default): those of `trade.DEFAULT_PASS_ALTITUDES_M` that the lander can fly at
        every speed of the grid (`trade.default_pass_altitudes`; on `small`, whose descent starts at
        150 m, 200 m is left out). Values given are all flown, or refused.
    aim_patterns: `missions.AIM_PATTERNS` entries.
    budgets_m: rover path budgets, metres (inf: unlimited, the whole plan; `checks.budget`,
        as ``planner.max_path_m``).
    keep_glide_slope: scale the descent rate with the speed (`missions.lander_design`).
    isp_s: engine specific impulse for the mass ratio, seconds.
    frame_bucket: designs are padded to a multiple of this many frames so that more of them
        share a batch shape (a padding frame costs its ray cast and adds nothing).
    """

    speeds_mps: tuple = (5.0, 7.5, 10.0, 15.0, 20.0, 30.0)
    pass_altitudes_m: tuple | None = None
    aim_patterns: tuple = trajectories.AIM_PATTERNS
    budgets_m: tuple = (250.0, 500.0, 1000.0, math.inf)
    keep_glide_slope: bool = True
    isp_s: float = trajectories.DEFAULT_ISP_S
    frame_bucket: int = 8

    def __post_init__(self):
        fix = object.__setattr__
        fix(self, "speeds_mps", _floats("speeds_mps", self.speeds_mps, 0.0, 100.0,
                                        lo_open=True))
        if self.pass_altitudes_m is not None:
            fix(self, "pass_altitudes_m", _floats("pass_altitudes_m", self.pass_altitudes_m,
                                                  0.0, 10000.0, lo_open=True))
        budgets = tuple(budget("TradeConfig", f"budgets_m[{i}]", b)
                        for i, b in enumerate(self.budgets_m))
        if not budgets or len(set(budgets)) != len(budgets):
            raise ConfigError(f"TradeConfig.budgets_m must list distinct budgets >= 0 metres "
                              f"(inf: the whole plan), got {list(self.budgets_m)}")
        fix(self, "budgets_m", tuple(sorted(budgets)))
        aims = tuple(self.aim_patterns)
        for a in aims:
            if a not in trajectories.AIM_PATTERNS:
                raise ConfigError(f"TradeConfig.aim_patterns entries must be one of "
                                  f"{', '.join(trajectories.AIM_PATTERNS)}, got {a!r}")
        if not aims or len(set(aims)) != len(aims):
            raise ConfigError(f"TradeConfig.aim_patterns must list distinct patterns, got "
                              f"{list(aims)}")
        fix(self, "aim_patterns", aims)
        if not isinstance(self.keep_glide_slope, bool):
            raise ConfigError(f"TradeConfig.keep_glide_slope must be true or false, got "
                              f"{self.keep_glide_slope!r}")
        number("TradeConfig", "isp_s", self.isp_s, 0.0, lo_open=True, unit="seconds")
        number("TradeConfig", "frame_bucket", self.frame_bucket, 1, 1024, integer=True)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["budgets_m"] = [None if math.isinf(b) else b for b in self.budgets_m]
        return d


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Every parameter of one experiment; the defaults are the paper preset.

    voxel_size: metres, the model and ground-truth voxel (section 4.1: 0.5 m).
    backend: ray casting backend, "auto" (Embree on the CPU, Warp on a CUDA GPU, when
        installed; else JAX), "jax", "embree" or "warp" (the gpu extra); outputs are the
        same either way (`caster.cast_rays`).
    terrain: the rover on terrain (`hazards.TerrainConfig`): hazard thresholds, geodesic
        graph, detection range, and `execute` (drive both plans on the true terrain). Used
        by ``planner.distance = "terrain"`` and by ``terrain.execute``; the `paper` preset
        uses neither (the paper's point rover on a plane), `mission` both.
    shadows: the shadow evaluation (`illumination.ShadowConfig`): every model's shadow map of
        the target's surface cells at low suns against the true mesh (the whole scene by
        default), with and without the far field's horizon (results.json ``shadows``).
    trade: the grid of the trade study (`TradeConfig`; read by ``skylight-jax trade`` only,
        so a run or a sweep point does not depend on it: `run_settings`).
    seed: seed of the LIDARs' range noise and dropout only: on a noise-free configuration
        (every preset) it changes nothing; an integer in [0, 2**31 - 1] (`checks.SEED_MAX`);
        the scene's randomness is scene.seed.
    figures, exports: write figures/ and models/ in the run directory.
    localization: where the models' poses come from (`localized.LocalizationConfig`):
        ``poses = "truth"`` (every preset but `estimated`) or ``"estimated"`` (the models
        are also built on the poses the lander's camera and the rovers' odometry and
        registration give, results.json ``localization``).
    clock: the rovers' mission clock (`clock.ClockConfig`): drive speed, time per stop and
        per view, the start time and the site; the time, sun and lit share of every view
        (results.json ``clock``).
    """

    name: str = "paper"
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    voxel_size: float = 0.5  # section 4.1
    lander: LanderConfig = dataclasses.field(default_factory=LanderConfig)
    lander_lidar: LidarSpec = LANDER_LIDAR  # section 4.3
    rover: NaiveRoverConfig = dataclasses.field(default_factory=NaiveRoverConfig)
    rover_lidar: LidarSpec = ROVER_LIDAR  # section 4.4
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    terrain: TerrainConfig = dataclasses.field(default_factory=TerrainConfig)
    shadows: ShadowConfig = dataclasses.field(default_factory=ShadowConfig)
    trade: TradeConfig = dataclasses.field(default_factory=TradeConfig)
    backend: str = "auto"
    seed: int = 0
    figures: bool = True
    exports: bool = True
    localization: LocalizationConfig = dataclasses.field(default_factory=LocalizationConfig)
    clock: ClockConfig = dataclasses.field(default_factory=ClockConfig)

    def __post_init__(self):
        c = "ExperimentConfig"
        number(c, "voxel_size", self.voxel_size, 0.05, 10.0, unit="metres")
        choice(c, "backend", self.backend, BACKENDS)
        number(c, "seed", self.seed, 0, SEED_MAX, integer=True)
        # the keep-out disc (pit + ring) must leave some of the square target area outside
        number("NaiveRoverConfig", "keepout_width_m", self.rover.keepout_width_m, 0,
               self.scene.target_size / math.sqrt(2) - self.scene.pit_radius, hi_open=True,
               unit="metres (target_size / sqrt(2) - pit_radius: the keep-out disc must "
                    "leave part of the target area)")
        self.scenario  # noqa: B018 -- validates the combination (rover footprint, ...)
        # The rover's hazard maps hold at least the target area's voxel columns
        # (`truth.default_grid`, `driving.rover_frame`): its footprint window must fit them.
        half, v = self.scene.target_size / 2, self.voxel_size
        nx, ny = VoxelGrid.covering((-half, -half, 0.0), (half, half, v), v).shape[:2]
        check_footprint(self.terrain, nx, ny, v)
        if self.shadows.far_posting_m is not None:  # the far field: coarser than the model
            number("ShadowConfig", "far_posting_m", self.shadows.far_posting_m, v,
                   self.scene.terrain_size, unit="metres (between voxel_size and the scene's "
                                                 "terrain_size; null: no far field)")
        _check_localization(self)

    @property
    def noisy(self) -> bool:
        """Whether a LIDAR has range noise or dropout (then `seed` draws it, and the results
        report precision and F-score beside coverage)."""
        return self.lander_lidar.noisy or self.rover_lidar.noisy

    @property
    def scenario(self):
        """The `scenarios.ScenarioConfig` of this experiment."""

        return ScenarioConfig(lander=self.lander, rover=self.rover, planner=self.planner,
                              lander_lidar=self.lander_lidar, rover_lidar=self.rover_lidar,
                              backend=self.backend,
                              terrain=self.terrain)


def _quick() -> ExperimentConfig:
    """The same pipeline, coarser: minutes on a 2-core laptop CPU (compilation included)."""
    return ExperimentConfig(
        name="quick",
        scene=SceneConfig(terrain_size=300.0, spacing=1.0),
        voxel_size=1.0,
        lander=LanderConfig(frame_rate_hz=0.5),
        lander_lidar=dataclasses.replace(LANDER_LIDAR, resolution=64),
        rover_lidar=dataclasses.replace(ROVER_LIDAR, resolution=64),
        rover=NaiveRoverConfig(desired_resolution_m=1.0),
        planner=PlannerConfig(grid_spacing_m=10.0, score_resolution=16),
    )


def _small() -> ExperimentConfig:
    """A 120 m scene with a 10 m pit: seconds per stage; for tests and notebooks.

    Candidates also on the keep-out circle, 3 m apart (``planner.ring_spacing_m = 3``), so
    that the paper's ordering lander < rover alone < lander + informed rover holds (issue
    23): on the 6 m grid alone the cells nearest the 13 m keep-out disk lie up to a cell
    beyond its edge, where the 10 m pit's near wall hides under the rim, while the naive path
    runs along the edge; no plan on that grid beats the rover alone (combined 82.8 % < 86.5 %,
    docs/STUDIES.md). The paper-scale presets keep the paper's grid only.
    """

    sc = ScenarioConfig.small()
    return ExperimentConfig(
        name="small", scene=SceneConfig.small(), voxel_size=1.0, lander=sc.lander,
        lander_lidar=sc.lander_lidar, rover=sc.rover, rover_lidar=sc.rover_lidar,
        planner=dataclasses.replace(sc.planner, ring_spacing_m=3.0))


def _mission() -> ExperimentConfig:
    """The paper's scale and sensors with a rover that can really drive its plan: views
    planned on geodesics of the lander model's hazard map, the tour optimized
    (``planner.tour = "opt"``: 2-opt and Or-opt, or fast-tsp's where shorter on a CPU), and
    both rovers' plans executed on the true terrain (issue 13)."""
    base = ExperimentConfig()
    return dataclasses.replace(
        base, name="mission",
        planner=dataclasses.replace(base.planner, distance="terrain", tour="opt"),
        terrain=TerrainConfig(execute=True))


def _polar() -> ExperimentConfig:
    """A crater-rim site at high southern latitude (issue 15, item 4): an 80 m fresh simple
    crater with a raised rim and a small flat floor in a 120 m target, at polar sun
    elevations 0.5-5 deg from eight azimuths; the paper's sensors and voxel, terrain-aware
    rover planning and execution (the `mission` rover: the rim flank slopes).

    The crater (`scene.SceneConfig`, negative undercut and funnel depth): rim radius 40 m,
    floor radius 8 m, floor 12 m below the undisturbed terrain, rim crest 3 m above it
    (0.0375 D, Pike 1977's ~0.036 D^1.014 rim height is 2.8 m at D = 80 m) decaying as r^-3
    to 0 at 100 m (the stamped craters' `crater_profile` flank); rim-to-floor 15 m (d/D =
    0.19), a paraboloid bowl 38 deg steep at the crest, 9 deg at the floor's edge (a flat
    floor: Quaide & Oberbeck 1968, a crater reaching a harder layer under the regolith).
    This is a ~80 m crater's rim, not a km-scale one: the generator centres every feature on
    the target, and a rim site of a km-scale crater (e.g. Shackleton's) would need the target
    offset from the crater's centre (left for later).
    The target is 120 m, not the paper's 100 m: the rover's keep-out disc (rim + 7.5 m) would
    leave it only the corners of a 100 m square. The lander aims 6 m below the rim plane
    inside the crater (half the 12 m depth, as the paper's pit preset aims half its 40 m
    depth; measured lander coverage 88.9 %, 88.7 % with the default 20 m, which would aim
    below the floor) and keeps the paper's +-35 m raster (measured: 87.2, 88.2, 88.9, 88.9,
    88.5 % for +-25, 30, 35, 38, 42 m).
    The rover: planned as the paper's point rover on a plane (straight legs, no execution)
    its paths cross 1029 (naive) and 187 (informed) true hazard cells on the rim flank and
    its craters for the same coverage; planned on terrain and executed they cross none.
    Sun: latitude -85.5 deg (the sun's highest elevation there is 6.0 deg), elevations 0.5,
    1, 2, 3, 5 deg, azimuths every 45 deg; the shadow figure at 1 deg. The clock starts at
    264 h (the sun at 2.8 deg, azimuth 46 deg, longitude 0).
    """
    base = ExperimentConfig()
    return dataclasses.replace(
        base, name="polar",
        scene=SceneConfig(target_size=120.0, pit_radius=40.0, pit_depth=12.0,
                          pit_undercut=-32.0, undercut_lip=1.0, funnel_width_ratio=1.5,
                          funnel_depth_ratio=-0.25, mound_height=0.0),
        lander=dataclasses.replace(base.lander, pit_aim_depth_m=6.0),
        planner=dataclasses.replace(base.planner, distance="terrain", tour="opt"),
        terrain=TerrainConfig(execute=True),
        shadows=ShadowConfig(elevations_deg=(0.5, 1.0, 2.0, 3.0, 5.0),
                             azimuths_deg=tuple(45.0 * k for k in range(8)),
                             figure_elevation_deg=1.0, latitude_deg=-85.5),
        clock=ClockConfig(latitude_deg=-85.5, longitude_deg=0.0, start_h=264.0))


def _estimated() -> ExperimentConfig:
    """The paper preset with the models also built on estimated poses (issue 21): the lander's
    trajectory from its camera (SIFT, PnP on LIDAR-backed features from a TRN fix good to
    0.5 m and 0.02 deg, no landing fix), the camera with shot noise, the rovers' odometry
    drifting 0.02 m / sqrt(m) and 0.02 deg / sqrt(m) (a 700 m traverse: ~0.5 m and ~0.5 deg)
    and every rover scan registered to the lander model. The LIDARs stay noise-free, so the
    ground-truth-pose scenarios are the paper preset's."""
    base = ExperimentConfig()
    return dataclasses.replace(base, name="estimated", localization=LocalizationConfig(
        poses="estimated", camera=dataclasses.replace(base.localization.camera,
                                                      shot_noise=True),
        drift_pos_sigma=0.02, drift_heading_sigma_deg=0.02))


PRESETS = {"paper": ExperimentConfig, "quick": _quick, "small": _small, "mission": _mission,
           "polar": _polar, "estimated": _estimated}


def preset(name: str) -> ExperimentConfig:
    """A named preset: ``paper`` (the paper's parameters), ``quick`` (the same pipeline,
    coarser: minutes on a laptop CPU), ``small`` (a 10 m pit, for tests and notebooks) or
    ``mission`` (the paper's scale, the rover planned and driven on terrain) or ``polar``
    (an 80 m crater's raised rim at latitude -85.5 deg, suns 0.5-5 deg, the mission rover)
    or ``estimated`` (the paper's scale, the models also on estimated poses)."""
    if name not in PRESETS:
        raise ConfigError(
            f"unknown preset {name!r}; allowed: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


# Settings that were the experiment's and are now the runtime's (`runtime.Policy`): they
# change no result, so a sweep must not compare on them. An override of one names its
# environment variable; an old results.json that holds one still loads (`config_from_dict`).
RUNTIME_KEYS = {
    "frames_per_call": "SKYLIGHT_FRAMES_PER_CALL",
    "planner.chunk_size": "SKYLIGHT_VIEW_CHUNK",
    "planner.ray_chunk": "SKYLIGHT_SCORE_CHUNK and SKYLIGHT_SCORE_CHUNK_MIN",
}


def _runtime_keys(d: dict) -> list[str]:
    """The `RUNTIME_KEYS` present in the nested override dict `d`."""
    out = []
    for key in RUNTIME_KEYS:
        node = d
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            out.append(key)
    return out


def _refuse_runtime_keys(d: dict) -> dict:
    if keys := _runtime_keys(d):
        key = keys[0]
        raise ConfigError(f"{key} is a runtime setting now, not part of the experiment (it "
                          f"changes no result): set the environment variable "
                          f"{RUNTIME_KEYS[key]} (an integer >= 1) instead")
    return d


def drop_runtime_keys(d: dict) -> dict:
    """A copy of the nested config dict `d` without the `RUNTIME_KEYS` (a config stored
    before they moved to the runtime)."""
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    for key in _runtime_keys(d):
        *parents, leaf = key.split(".")
        node = d
        for part in parents:
            node = node[part]
        del node[leaf]
    return d


def overrides(config_files=(), sets=()) -> dict:
    """The nested dict of every override: the files' tables, then the ``--set`` assignments,
    merged key by key (a later one wins for the same key). Only the `RUNTIME_KEYS` are
    refused here (naming their environment variables); nothing else is validated yet."""
    if isinstance(config_files, str | os.PathLike):
        config_files = (config_files,)
    if isinstance(sets, str):
        sets = (sets,)
    merged: dict = {}
    for path in config_files:
        merged = _config.merge(merged, _config.load_file(path))
    for item in sets:
        key, value = _config.parse_assignment(item)
        merged = _config.merge(merged, _config.nested(key, value))
    return _refuse_runtime_keys(merged)


def resolve(preset_name: str = "quick", config_files=(), sets=()) -> ExperimentConfig:
    """The preset with every override applied at once (see `overrides`), validated once.

    config_files: paths of TOML / JSON files (nested tables = nested configs), in order.
    sets: ``key.path=value`` strings as given to ``--set``, applied after the files.
    Raises `errors.ConfigError` (one line) for an unknown preset, key or a bad value.
    """
    return _config.from_dict(ExperimentConfig, overrides(config_files, sets),
                             base=preset(preset_name))


def apply_set(cfg: ExperimentConfig, assignment: str) -> ExperimentConfig:
    """Applies one ``key.path=value`` override (as given to ``--set``)."""
    key, value = _config.parse_assignment(assignment)
    _refuse_runtime_keys(_config.nested(key, value))
    return _config.override(cfg, key, value)


def apply_file(cfg: ExperimentConfig, path) -> ExperimentConfig:
    """Applies the overrides of a TOML or JSON file (nested tables = nested configs)."""
    return _config.from_dict(ExperimentConfig, _refuse_runtime_keys(_config.load_file(path)),
                             base=cfg)


def config_dict(cfg: ExperimentConfig) -> dict:
    return _config.to_dict(cfg)


# Sections of the tree that one run does not read (the studies' own settings).
_STUDY_SECTIONS = ("trade",)


def run_settings(cfg: ExperimentConfig | dict) -> dict:
    """`config_dict` without what one run's results do not depend on: the sections it does not
    read (`trade`) and, in a dict stored by an older run, the `RUNTIME_KEYS`. What a sweep's
    resume and the trade study's design keys compare."""
    d = drop_runtime_keys(cfg) if isinstance(cfg, dict) else config_dict(cfg)
    for name in _STUDY_SECTIONS:
        d.pop(name, None)
    return d


def config_from_dict(d: dict) -> ExperimentConfig:
    """The configuration a results.json recorded (runtime settings an older run recorded in
    it, `RUNTIME_KEYS`, are dropped)."""
    return _config.from_dict(ExperimentConfig, drop_runtime_keys(d))
