"""skylight_jax: lander flyover + rover reconnaissance of planetary point features in JAX.

The pipeline, one module per stage (see docs/DESIGN.md):

    scene -> truth -> raycast/sensors -> voxels -> missions/planning -> scenarios -> experiment

Frame: x east, y north, z up, metres, the pit centre at x = y = 0. Angles are radians inside
and degrees at the config edge (fields named ``*_deg``).
"""

__version__ = "0.1.0"

# First, before anything imports JAX: in the skylight-jax command this takes over SIGINT and
# SIGTERM, so that a Ctrl-C during the imports ends the run too (interrupts.py; a no-op in
# every other program).
from skylight_jax import interrupts  # noqa: F401

# isort: split

from skylight_jax import (  # modules; render.render and render.sun_direction draw images
    accuracy,
    driving,
    export,
    geodesic,
    hazards,
    illumination,
    noise,
    registration,
    render,
    tours,
)
from skylight_jax.accuracy import false_occupied_rate, pose_error_stats, surface_error
from skylight_jax.experiment import ExperimentConfig, Results, preset, run, write_run
from skylight_jax.grid import VoxelGrid
from skylight_jax.hazards import HazardMap, MapFrame, TerrainConfig
from skylight_jax.illumination import ShadowConfig
from skylight_jax.missions import (
    LanderConfig,
    NaiveRoverConfig,
    lander_flyover,
    naive_rover_path,
)
from skylight_jax.noise import NoiseConfig
from skylight_jax.planning import PlannerConfig, RoverPlan, plan_rover_views
from skylight_jax.raycast import Bvh, RayHits, build_bvh, cast_rays, trace
from skylight_jax.registration import (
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
from skylight_jax.scenarios import (
    ScenarioConfig,
    ScenarioResult,
    run_all,
    run_informed,
    run_lander_only,
    run_rover_only,
)
from skylight_jax.scene import Scene, SceneConfig, make_scene
from skylight_jax.sensors import (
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
from skylight_jax.sweeps import batch_params, sensitivity
from skylight_jax.truth import default_grid, ground_truth, voxelize_surface
from skylight_jax.voxels import (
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

__all__ = [
    "CameraSpec", "LidarSpec", "LANDER_CAMERA", "LANDER_LIDAR", "ROVER_CAMERA", "ROVER_LIDAR",
    "Pose", "Scan", "make_pose", "make_scanner", "ray_directions", "scan", "scan_many",
    "Bvh", "RayHits", "build_bvh", "cast_rays", "trace", "render",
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
