"""The paper's experiment as a straight line of pure stages, with presets and serialization.

    scene  -> ground truth -> BVH -> lander (case 1) -> naive rover (case 2)
           -> plan from the lander model -> informed rover + lander (case 3) -> evaluation

`run(config) -> Results` holds every stage's output; `write_run(results, out)` writes a run
directory atomically: config.json, results.json, table.md, figures/*.png, models/*.npz|ply.
The library does not jit at this level: each stage calls jitted kernels whose compiled
executables are cached at module level, so a second run in the same process reuses them.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import platform
import time
from typing import Any

import numpy as np

from skylight_jax import config as _config
from skylight_jax import io
from skylight_jax.missions import LanderConfig, NaiveRoverConfig
from skylight_jax.planning import PlannerConfig
from skylight_jax.scene import SceneConfig
from skylight_jax.sensors import LANDER_LIDAR, ROVER_LIDAR, LidarSpec

# Paper section 5 (Results) and section 6: coverage fractions and rover path lengths.
PAPER = {
    "lander": {"coverage": 0.46},
    "rover": {"coverage": 0.85, "path_length_m": 2152.0},
    "combined": {"coverage": 0.92, "path_length_m": 1281.0},
}
_BACKENDS = ("auto", "jax", "embree")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Every parameter of one experiment; the defaults are the paper preset.

    voxel_size: metres, the model and ground-truth voxel (section 4.1: 0.5 m).
    backend: ray casting backend, "auto" (JAX on GPU, Embree on CPU when installed),
        "jax" or "embree"; outputs are the same either way.
    frames_per_call: LIDAR frames cast per call (bounds memory).
    seed: seed of the random keys of noisy sensors (LidarSpec.range_noise_std / dropout);
        scene randomness is scene.seed.
    figures, exports: write figures/ and models/ in the run directory.
    """

    name: str = "paper"
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    voxel_size: float = 0.5  # section 4.1
    lander: LanderConfig = dataclasses.field(default_factory=LanderConfig)
    lander_lidar: LidarSpec = LANDER_LIDAR  # section 4.3
    rover: NaiveRoverConfig = dataclasses.field(default_factory=NaiveRoverConfig)
    rover_lidar: LidarSpec = ROVER_LIDAR  # section 4.4
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    backend: str = "auto"
    frames_per_call: int = 32
    seed: int = 0
    figures: bool = True
    exports: bool = True

    def __post_init__(self):
        if not (isinstance(self.voxel_size, int | float) and 0.05 <= self.voxel_size <= 10.0):
            raise ValueError(
                f"ExperimentConfig.voxel_size must be in [0.05, 10] metres, got "
                f"{self.voxel_size!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(f"ExperimentConfig.backend must be one of {_BACKENDS}, got "
                             f"{self.backend!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"ExperimentConfig.seed must be an integer >= 0, got {self.seed!r}")
        self.scenario  # noqa: B018 -- validates the combination (one keep-out zone, ...)

    @property
    def scenario(self):
        """The `scenarios.ScenarioConfig` of this experiment."""
        from skylight_jax.scenarios import ScenarioConfig

        return ScenarioConfig(lander=self.lander, rover=self.rover, planner=self.planner,
                              lander_lidar=self.lander_lidar, rover_lidar=self.rover_lidar,
                              frames_per_call=self.frames_per_call, backend=self.backend)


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
    """A 120 m scene with a 10 m pit: seconds per stage; for tests and notebooks."""
    from skylight_jax.scenarios import ScenarioConfig

    sc = ScenarioConfig.small()
    return ExperimentConfig(
        name="small", scene=SceneConfig.small(), voxel_size=1.0, lander=sc.lander,
        lander_lidar=sc.lander_lidar, rover=sc.rover, rover_lidar=sc.rover_lidar,
        planner=sc.planner)


PRESETS = {"paper": ExperimentConfig, "quick": _quick, "small": _small}


def preset(name: str) -> ExperimentConfig:
    """A named preset: ``paper`` (the paper's parameters), ``quick`` (the same pipeline,
    coarser: minutes on a laptop CPU) or ``small`` (a 10 m pit, for tests and notebooks)."""
    if name not in PRESETS:
        raise _config.ConfigError(
            f"unknown preset {name!r}; allowed: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


def apply_set(cfg: ExperimentConfig, assignment: str) -> ExperimentConfig:
    """Applies one ``key.path=value`` override (as given to ``--set``)."""
    key, value = _config.parse_assignment(assignment)
    return _config.override(cfg, key, value)


def apply_file(cfg: ExperimentConfig, path) -> ExperimentConfig:
    """Applies the overrides of a TOML or JSON file (nested tables = nested configs)."""
    return _config.from_dict(ExperimentConfig, _config.load_file(path), base=cfg)


def config_dict(cfg: ExperimentConfig) -> dict:
    return _config.to_dict(cfg)


def config_from_dict(d: dict) -> ExperimentConfig:
    return _config.from_dict(ExperimentConfig, d)


# ------------------------------------------------------------------------------- results


@dataclasses.dataclass
class Results:
    """What a run produced. `summary` is the JSON part; the rest are arrays for figures."""

    config: ExperimentConfig
    summary: dict
    artifacts: dict = dataclasses.field(default_factory=dict)

    @property
    def scenarios(self) -> dict:
        return self.summary["scenarios"]

    def to_json(self) -> str:
        return json.dumps(io._jsonable(self.summary), indent=2)

    @classmethod
    def from_json(cls, text: str) -> Results:
        summary = json.loads(text)
        return cls(config=config_from_dict(summary["config"]), summary=summary)

    @classmethod
    def load(cls, run_dir) -> Results:
        """Loads a run directory's results.json (and its models when present)."""
        run_dir = pathlib.Path(run_dir)
        res = cls.from_json((run_dir / "results.json").read_text())
        models = run_dir / "models"
        if models.is_dir():
            from skylight_jax import export

            for f in sorted(models.glob("*.npz")):
                model, grid, _ = export.load_model_npz(f)
                res.artifacts[f"model_{f.stem}"] = model
                res.artifacts["grid"] = grid
        return res

    def table_markdown(self) -> str:
        return results_table(self.summary)


def results_table(summary: dict) -> str:
    """The three-scenario table, ours beside the paper's (markdown)."""
    sc = summary["scenarios"]
    meta = summary.get("meta", {})
    rows = [
        ("1. lander only", "lander", False),
        ("2. rover only (naive path)", "rover", True),
        ("3. lander + informed rover", "combined", True),
    ]
    lines = [
        f"Preset `{summary['config'].get('name', '?')}`, voxel "
        f"{summary['config'].get('voxel_size')} m; {meta.get('date', '')} on "
        f"{meta.get('machine', '')}",
        "",
        "| scenario | coverage (paper) | coverage (ours) | path m (paper) | path m (ours) |",
        "|---|---|---|---|---|",
    ]
    for label, key, has_path in rows:
        ours = sc[key]
        paper = PAPER[key]
        lines.append(
            f"| {label} | {100 * paper['coverage']:.0f}% | {100 * ours['coverage']:.1f}% | "
            + (f"{paper['path_length_m']:.0f} | {ours['path_length_m']:.0f} |" if has_path
               else "- | - |"))
    if sc["rover"].get("path_length_m"):
        ratio = sc["combined"]["path_length_m"] / sc["rover"]["path_length_m"]
        lines.append("")
        lines.append(f"Informed / naive path length: {ratio:.2f} (paper: "
                     f"{PAPER['combined']['path_length_m'] / PAPER['rover']['path_length_m']:.2f})")
    return "\n".join(lines)


def versions() -> dict:
    import jax
    import matplotlib
    import trimesh

    import skylight_jax

    out = {"skylight_jax": skylight_jax.__version__, "jax": jax.__version__,
           "numpy": np.__version__, "trimesh": trimesh.__version__,
           "matplotlib": matplotlib.__version__, "python": platform.python_version()}
    try:
        from importlib.metadata import version

        import embreex  # noqa: F401

        out["embreex"] = version("embreex")
    except Exception:
        out["embreex"] = None
    return out


def machine() -> str:
    import os

    import jax

    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    return (f"{platform.machine()} {os.cpu_count()} CPU cores, JAX {jax.default_backend()} "
            f"({len(jax.devices())} x {kind})")


class _Stages:
    """Wall-clock timer per stage, with an optional tqdm bar over the stages."""

    def __init__(self, names, progress: bool):
        self.timings: dict[str, float] = {}
        self._bar = None
        if progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=len(names), desc="experiment", unit="stage")

    def __call__(self, name, fn, *args, **kwargs):
        if self._bar is not None:
            self._bar.set_postfix_str(name)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.timings[name] = time.perf_counter() - t0
        if self._bar is not None:
            self._bar.update(1)
        return out

    def close(self):
        if self._bar is not None:
            self._bar.close()


STAGES = ("scene", "truth", "bvh", "lander", "rover", "informed", "evaluate")


def run(cfg: ExperimentConfig, *, progress: bool = True) -> Results:
    """Runs the three scenarios of the paper for `cfg`; returns `Results`."""
    import jax

    from skylight_jax import raycast, scenarios, truth
    from skylight_jax.scene import make_scene

    t_start = time.perf_counter()
    scfg = cfg.scenario
    noisy = cfg.lander_lidar.noisy or cfg.rover_lidar.noisy
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), 3) if noisy else (None,) * 3
    st = _Stages(STAGES, progress)
    try:
        scene = st("scene", make_scene, cfg.scene)
        grid, gt = st("truth", truth.ground_truth, scene, voxel_size=cfg.voxel_size)
        bvh = st("bvh", raycast.build_bvh, scene.mesh.vertices, scene.mesh.faces)
        lander = st("lander", scenarios.run_lander_only, scene, bvh, grid, gt, scfg,
                    key=keys[0])
        landing = lander.mission["lander"].landing_site[:2]
        rover = st("rover", scenarios.run_rover_only, scene, bvh, grid, gt, scfg,
                   key=keys[1], start=landing)
        informed = st("informed", scenarios.run_informed, scene, bvh, grid, gt, scfg,
                      key=keys[2], lander=lander)
        evaluation = st("evaluate", evaluate, scene, grid, gt, cfg, lander, rover, informed)
    finally:
        st.close()
    timings = dict(st.timings)
    timings["total"] = time.perf_counter() - t_start
    for name, res in (("lander", lander), ("rover", rover), ("informed", informed)):
        for k, v in res.timings.items():
            timings[f"{name}.{k}"] = v
    summary = {
        "config": config_dict(cfg),
        "scenarios": evaluation["scenarios"],
        "paper": PAPER,
        "curves": evaluation["curves"],
        "plan": evaluation["plan"],
        "grid": grid.to_dict(),
        "scene": {"triangles": int(len(scene.mesh.faces)), "truth_voxels": int(gt.sum()),
                  "craters": int(len(scene.craters)), "rocks": int(len(scene.rocks))},
        "timings_s": timings,
        "versions": versions(),
        "meta": {"date": datetime.date.today().isoformat(), "machine": machine()},
    }
    artifacts = {"scene": scene, "grid": grid, "truth": gt, "bvh": bvh, "lander": lander,
                 "rover": rover, "combined": informed, "plan": informed.plan}
    return Results(config=cfg, summary=summary, artifacts=artifacts)


def _cumulative_length(start, positions, center, radius) -> np.ndarray:
    """(m,) keep-out-aware distance driven from `start` to each of `positions` in order."""
    from skylight_jax import paths

    pts = np.concatenate([np.asarray(start, np.float64)[None, :2],
                          np.asarray(positions, np.float64)[:, :2]])
    legs = paths.path_length(pts[:-1], pts[1:], np.asarray(center, np.float64), float(radius))
    return np.cumsum(legs)


def coverage_curve(grid, truth, points, valid, frame_of_ray, lengths):
    """Coverage after each frame of a traverse, from the frames' returns alone.

    Carving only ever adds EMPTY voxels, so a prefix's coverage is the share of truth voxels
    holding a return of one of its frames: each truth voxel's first frame is found once, and
    the curve is a cumulative count (no re-carving per prefix).
    points: (r, 3) metres; valid: (r,) bool; frame_of_ray: (r,) int, the traverse frame of
    each ray, or -1 for rays already in the model at the start (the lander's, for case 3).
    lengths: (m,) metres driven at each of the m traverse frames.
    Returns (length_m (m + 1,), coverage (m + 1,)): the first entry is the start.
    """
    truth = np.asarray(truth, bool).reshape(-1)
    ijk = grid.index(np.asarray(points, np.float32))
    ok = np.asarray(valid, bool) & grid.inside(ijk)
    ids = grid.flat(ijk[ok]).astype(np.int64)
    step = np.asarray(frame_of_ray, np.int64)[ok] + 1  # 0: in the model at the start
    never = np.iinfo(np.int64).max
    first = np.full(grid.size, never)
    np.minimum.at(first, ids, step)
    m = len(lengths)
    counts = np.cumsum(np.bincount(first[truth & (first < never)], minlength=m + 1)[: m + 1])
    cov = counts / max(int(truth.sum()), 1)
    return np.concatenate([[0.0], np.asarray(lengths, np.float64)]), cov


def evaluate(scene, grid, truth, cfg: ExperimentConfig, lander, rover, informed) -> dict:
    """The results table's numbers, coverage curves and the plan record (JSON-ready)."""
    from skylight_jax import paths

    radius = paths.keepout_radius(scene.pit_radius, cfg.rover.keepout_width_m)
    center = np.asarray(scene.pit_center, np.float64)
    landing = lander.mission["lander"].landing_site
    scen = {}
    for key, res in (("lander", lander), ("rover", rover), ("combined", informed)):
        occupied = np.asarray(res.model) == 2
        scen[key] = {"coverage": res.coverage, "coverage_by_region": res.coverage_by_region,
                     "occupied_voxels": int(occupied.sum()),
                     "frames": int(np.shape(res.poses.pan)[0])}
        if key != "lander":
            scen[key]["path_length_m"] = res.path_length_m
    scen["combined"]["rover_frames"] = int(np.sum(informed.source == 1))
    scen["combined"]["waypoints"] = int(len(informed.plan.waypoints))
    curves = {}
    if rover.scans is not None and informed.scans is not None:
        n_r = cfg.rover_lidar.n_rays
        rpos = np.asarray(rover.poses.position)
        o, p, v = rover.scans
        lengths, cov = coverage_curve(grid, truth, p, v, np.arange(len(v)) // n_r,
                                      _cumulative_length(landing, rpos, center, radius))
        curves["naive"] = {"length_m": lengths, "coverage": cov}
        ipos = np.asarray(informed.plan.views.position).reshape(-1, 3)
        o, p, v = informed.scans
        n_lander_rays = int(np.sum(informed.source == 0)) * cfg.lander_lidar.n_rays
        frame = np.concatenate([np.full(n_lander_rays, -1),
                                np.arange(len(v) - n_lander_rays) // n_r])
        lengths, cov = coverage_curve(grid, truth, p, v, frame,
                                      _cumulative_length(landing, ipos, center, radius))
        curves["informed"] = {"length_m": lengths, "coverage": cov}
    plan = informed.plan
    plan_summary = {
        "waypoints": np.asarray(plan.waypoints).tolist(),
        "views": int(np.shape(plan.views.pan)[0]),
        "candidates": int(len(plan.candidates)), "candidate_views": int(plan.n_candidate_views),
        "predicted_seen_voxels": int(plan.predicted_seen), "overflow": bool(plan.overflow),
        "path_length_m": float(plan.path_length_m),
        "greedy_order_path_length_m": float(plan.greedy_path_length_m),
        "records": {k: np.asarray(v).tolist() for k, v in plan.records.items()},
    }
    return {"scenarios": scen, "curves": curves, "plan": plan_summary}


def write_run(results: Results, out, *, overwrite: bool = False) -> pathlib.Path:
    """Writes a run directory atomically (staged, then renamed into place)."""
    cfg = results.config
    with io.staged_dir(out, overwrite=overwrite) as stage:
        io.write_json(stage / "config.json", config_dict(cfg))
        io.write_atomic(stage / "results.json", results.to_json() + "\n")
        io.write_atomic(stage / "table.md", results.table_markdown() + "\n")
        art = results.artifacts
        if art and cfg.exports:
            _write_models(stage / "models", art)
        if art and cfg.figures:
            write_figures(results, stage / "figures")
    return pathlib.Path(out)


def _write_models(mdir: pathlib.Path, art: dict[str, Any]) -> None:
    from skylight_jax import export

    grid = art["grid"]
    mdir.mkdir(parents=True, exist_ok=True)
    for name in ("lander", "rover", "combined"):
        model = np.asarray(art[name].model)
        export.save_model_npz(mdir / f"{name}.npz", model, grid, scenario=name)
        export.save_ply(mdir / f"{name}.ply", model, grid)
    export.save_model_npz(mdir / "truth.npz", np.where(art["truth"], 2, 0).astype(np.uint8),
                          grid, scenario="truth")


def write_figures(results: Results, fdir) -> list[pathlib.Path]:
    """Every figure of the run directory (paper Figs. 3, 5-8 and the coverage curves)."""
    from skylight_jax import plots
    from skylight_jax.render import render, sun_direction

    fdir = pathlib.Path(fdir)
    art, cfg, s = results.artifacts, results.config, results.summary
    scene, grid = art["scene"], art["grid"]
    lander, rover, plan, combined = art["lander"], art["rover"], art["plan"], art["combined"]
    out = []
    xs, ys, z = scene.heightmap(spacing=max(1.0, scene.config.spacing))
    out.append(plots.scene_top_view(
        xs, ys, z, scene.target_bounds, scene.pit_radius, fdir / "fig3_scene_top.png",
        keepout_width=cfg.rover.keepout_width_m,
        landing_site=np.asarray(lander.mission["lander"].landing_site)))
    naive = rover.mission["rover"]
    out.append(plots.path_over_model(
        rover.model, grid, naive.path, np.asarray(naive.poses.position)[:, :2],
        fdir / "fig6_naive_path.png",
        title=f"Naive rover path ({rover.path_length_m:.0f} m) over the rover model",
        pit_radius=scene.pit_radius, keepout_width=cfg.rover.keepout_width_m))
    out.append(plots.path_over_model(
        lander.model, grid, plan.path, np.asarray(plan.waypoints)[:, :2],
        fdir / "fig7_planned_path.png",
        title=f"Planned rover path ({plan.path_length_m:.0f} m) over the lander model",
        view_dirs=_first_view_dirs(plan),
        pit_radius=scene.pit_radius, keepout_width=cfg.rover.keepout_width_m,
        order_labels=True))
    out.append(plots.point_clouds(
        {"flyover (lander)": lander.model, "rover (naive)": rover.model,
         "flyover + informed rover": combined.model}, grid, fdir / "fig8_point_clouds.png"))
    curves = s["curves"]
    out.append(plots.coverage_curves(
        {"naive rover": (curves["naive"]["length_m"], curves["naive"]["coverage"]),
         "lander + informed rover": (curves["informed"]["length_m"],
                                     curves["informed"]["coverage"])},
        fdir / "coverage_vs_path.png",
        paper_points={"naive rover": (PAPER["rover"]["path_length_m"],
                                      PAPER["rover"]["coverage"]),
                      "lander + informed rover": (PAPER["combined"]["path_length_m"],
                                                  PAPER["combined"]["coverage"])}))
    # Fig. 5: a rover's-eye camera image of the skylight edge, and a lander view. The sun is
    # 25 deg up in the east-north-east, behind the rover (which looks west across the pit),
    # so the far wall is lit down to where the near rim's shadow falls.
    from skylight_jax.sensors import LANDER_CAMERA, ROVER_CAMERA, make_pose

    bvh, sun = art["bvh"], sun_direction(20.0, 25.0)
    r_edge = scene.pit_radius + cfg.rover.keepout_width_m
    z_edge = float(scene.terrain_height(np.array([[r_edge, 0.0]]))[0]) + cfg.rover.mast_height_m
    pose = make_pose([r_edge, 0.0, z_edge], 180.0, -12.0)
    img = render(bvh, pose, ROVER_CAMERA, sun, resolution=400, backend=cfg.backend)
    out.append(plots.image(img, fdir / "fig5_rover_view.png",
                           title="Rover's-eye view of the skylight edge (Lambertian, shadows)"))
    lmission = lander.mission["lander"]
    poses = lmission.poses
    i = int(np.argmin(np.linalg.norm(np.asarray(lmission.aims)[:, :2], axis=1)
                      + 1e-3 * np.arange(len(lmission.aims))))
    pose = type(poses)(*(np.asarray(f)[i] for f in poses))
    img = render(bvh, pose, LANDER_CAMERA, sun, resolution=400, backend=cfg.backend)
    out.append(plots.image(img, fdir / "lander_view.png",
                           title=f"Lander camera view, frame {i} (15 deg FOV)"))
    return out


def _first_view_dirs(plan) -> np.ndarray:
    """(n_waypoints, 2) unit pan direction of each waypoint's first view (for arrows)."""
    pan = np.asarray(plan.views.pan)
    wp = np.asarray(plan.view_waypoint)
    out = np.zeros((len(plan.waypoints), 2))
    for i in range(len(plan.waypoints)):
        sel = np.flatnonzero(wp == i)
        if len(sel):
            out[i] = [np.cos(pan[sel[0]]), np.sin(pan[sel[0]])]
    return out
