"""skylight_jax: lander flyover + rover reconnaissance of planetary point features in JAX.

The pipeline, one module per stage (see docs/DESIGN.md):

    scene -> truth -> raycast/sensors -> voxels -> missions/planning -> scenarios -> experiment

Frame: x east, y north, z up, metres, the pit centre at x = y = 0. Angles are radians inside
and degrees at the config edge (fields named ``*_deg``).
"""

# First, before anything imports JAX: in the skylight-jax command this takes over SIGINT and
# SIGTERM, so that a Ctrl-C during the imports ends the run too (core/interrupts.py; a no-op
# in every other program).
from skylight_jax.core import interrupts  # noqa: F401

# isort: split

from skylight_jax.core.version import __version__  # noqa: F401 (the public version)
from skylight_jax.experiment.outputs import write_run
from skylight_jax.experiment.presets import ExperimentConfig, preset
from skylight_jax.experiment.runner import Results, run
from skylight_jax.experiment.scenarios import (
    ScenarioConfig,
    ScenarioResult,
    run_all,
    run_informed,
    run_lander_only,
    run_rover_only,
)
from skylight_jax.localization import accuracy, registration
from skylight_jax.localization.accuracy import false_occupied_rate, pose_error_stats, surface_error
from skylight_jax.localization.registration import (
    Reference,
    Registration,
    RegistrationConfig,
    apply_corrections,
    build_reference,
    reference_from_model,
    register,
    register_many,
    register_sequence,
)
from skylight_jax.missions.trajectories import (
    LanderConfig,
    NaiveRoverConfig,
    lander_flyover,
    naive_rover_path,
)
from skylight_jax.planning import tours
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.planning.views import RoverPlan, plan_rover_views
from skylight_jax.raycast.bvh import Bvh, LazyBvh, build_bvh
from skylight_jax.raycast.caster import RayHits, cast_rays, trace
from skylight_jax.scene.generate import Scene, SceneConfig, make_scene
from skylight_jax.sensing import noise, render
from skylight_jax.sensing.noise import NoiseConfig
from skylight_jax.sensing.sensors import (
    LANDER_CAMERA,
    LANDER_LIDAR,
    ROVER_CAMERA,
    ROVER_LIDAR,
    CameraSpec,
    LidarSpec,
    Pose,
    Scan,
    make_pose,
    make_scanner,
    ray_directions,
    scan,
    scan_many,
)
from skylight_jax.studies.sensitivity import batch_params, sensitivity
from skylight_jax.terrain import driving, geodesic, hazards, illumination
from skylight_jax.terrain.hazards import HazardMap, MapFrame, TerrainConfig
from skylight_jax.terrain.illumination import ShadowConfig
from skylight_jax.voxels import export
from skylight_jax.voxels.grid import VoxelGrid
from skylight_jax.voxels.traversal import (
    EMPTY,
    OCCUPIED,
    UNSEEN,
    carve,
    carve_jit,
    coverage,
    coverage_by_region,
    merge,
    occupancy,
    precision,
    region_masks,
    traverse,
    traverse_batch,
    visible_unseen,
)
from skylight_jax.voxels.truth import default_grid, ground_truth, voxelize_surface

__all__ = [
    "CameraSpec", "LidarSpec", "LANDER_CAMERA", "LANDER_LIDAR", "ROVER_CAMERA", "ROVER_LIDAR",
    "Pose", "Scan", "make_pose", "make_scanner", "ray_directions", "scan", "scan_many",
    "Bvh", "LazyBvh", "RayHits", "build_bvh", "cast_rays", "trace", "render",
    "Scene", "SceneConfig", "make_scene",
    "VoxelGrid", "default_grid", "ground_truth", "voxelize_surface",
    "UNSEEN", "EMPTY", "OCCUPIED", "occupancy", "carve", "carve_jit", "merge", "visible_unseen",
    "traverse", "traverse_batch", "export",
    "coverage", "coverage_by_region", "region_masks", "precision",
    "LanderConfig", "NaiveRoverConfig", "lander_flyover", "naive_rover_path",
    "PlannerConfig", "RoverPlan", "plan_rover_views",
    "ScenarioConfig", "ScenarioResult", "run_all", "run_lander_only", "run_rover_only",
    "run_informed",
    "ExperimentConfig", "Results", "preset", "run", "write_run",
    "batch_params", "sensitivity",
    "accuracy", "noise", "registration", "NoiseConfig", "RegistrationConfig", "Registration",
    "Reference", "build_reference", "reference_from_model", "register", "register_many",
    "register_sequence", "apply_corrections", "false_occupied_rate", "surface_error",
    "pose_error_stats",
    "driving", "geodesic", "hazards", "tours", "TerrainConfig", "MapFrame", "HazardMap",
    "illumination", "ShadowConfig",
]
