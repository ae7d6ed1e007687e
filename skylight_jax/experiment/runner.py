"""The paper's experiment as a straight line of pure stages.

    scene  -> ground truth -> BVH -> lander (case 1) -> naive rover (case 2)
           -> plan from the lander model -> informed rover + lander (case 3)
           -> the achievable bound (every candidate view, `scenarios.oracle_bound`)
           -> evaluation -> shadows

`run(config) -> Results` holds every stage's output. The configuration and presets live in
`presets`, the numbers in `evaluation`, the run directory in `outputs` (`write_run`); their
public names are re-exported here. The library does not jit at this level: each stage calls
jitted kernels whose compiled executables are cached at module level, so a second run in the
same process reuses them.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import pathlib
import platform
import time

import jax
import numpy as np
import trimesh

from skylight_jax.core import checks, files, runtime
from skylight_jax.core.version import __version__
from skylight_jax.experiment import localized, resources, scenarios
from skylight_jax.experiment.evaluation import PAPER, evaluate, results_table
from skylight_jax.experiment.presets import (
    ExperimentConfig,
    config_dict,
    config_from_dict,
)
from skylight_jax.raycast.bvh import LazyBvh
from skylight_jax.scene.generate import make_scene
from skylight_jax.terrain import illumination
from skylight_jax.voxels import export, truth

__all__ = ["STAGES", "Results", "machine", "run", "run_key", "versions"]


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
        return json.dumps(files._jsonable(self.summary), indent=2)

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
            for f in sorted(models.glob("*.npz")):
                model, grid, _ = export.load_model_npz(f)
                res.artifacts[f"model_{f.stem}"] = model
                res.artifacts["grid"] = grid
        return res

    def table_markdown(self) -> str:
        return results_table(self.summary)


def versions() -> dict:
    import matplotlib

    out = {"skylight_jax": __version__, "jax": jax.__version__,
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


STAGES = ("scene", "truth", "bvh", "lander", "rover", "combined", "oracle", "evaluate",
          "shadows", "localization")


def _shadows(scene, bvh, grid, cfg, lander, rover, informed):
    """The shadow stage (`illumination.evaluate_shadows`), None when disabled."""

    if not cfg.shadows.enabled:
        return None
    models = {"lander": lander.model, "rover": rover.model, "combined": informed.model}
    return illumination.evaluate_shadows(scene, bvh, grid, cfg.shadows, models,
                                         backend=cfg.backend)


def run_key(cfg: ExperimentConfig):
    """The root PRNG key of a run of `cfg`, ``PRNGKey(cfg.seed)``, or None when neither lidar
    is noisy; every stage that scans takes its key from it (`scenarios.stage_keys`)."""

    noisy = cfg.lander_lidar.noisy or cfg.rover_lidar.noisy
    return jax.random.PRNGKey(cfg.seed) if noisy else None


def run(cfg: ExperimentConfig, *, progress: bool = True) -> Results:
    """Runs the three scenarios of the paper for `cfg`; returns `Results`.

    Raises `errors.ConfigError` before any work when `cfg` cannot fit int32 indices or the
    machine's memory (`resources.check`).
    """


    estimate = resources.check(cfg)
    t_start = time.perf_counter()
    scfg = cfg.scenario
    keys = scenarios.stage_keys(run_key(cfg))
    estimated = cfg.localization.poses == "estimated"
    st = _Stages(STAGES if estimated else STAGES[:-1], progress)
    try:
        scene = st("scene", make_scene, cfg.scene)
        grid, gt = st("truth", truth.ground_truth, scene, voxel_size=cfg.voxel_size)
        # Built only if a stage casts with the JAX kernel: Embree needs just the triangles.
        bvh = st("bvh", LazyBvh, scene.mesh.vertices, scene.mesh.faces)
        lander = st("lander", scenarios.run_lander_only, scene, bvh, grid, gt, scfg,
                    key=keys.lander)
        landing = lander.mission["lander"].landing_site[:2]
        rover = st("rover", scenarios.run_rover_only, scene, bvh, grid, gt, scfg,
                   key=keys.rover, start=landing)
        informed = st("combined", scenarios.run_informed, scene, bvh, grid, gt, scfg,
                      key=keys.informed, lander=lander)
        oracle = st("oracle", scenarios.oracle_bound, scene, bvh, grid, gt, scfg, lander,
                    informed.plan, key=keys.oracle)
        evaluation = st("evaluate", evaluate, scene, grid, gt, cfg, lander, rover, informed,
                        oracle=oracle)
        shadows = st("shadows", _shadows, scene, bvh, grid, cfg, lander, rover, informed)
        loc = (st("localization", localized.run_estimated, scene, bvh, grid, gt, cfg, lander,
                  rover, informed) if estimated else None)
    finally:
        st.close()
    timings = dict(st.timings)
    timings["total"] = time.perf_counter() - t_start
    timings["bvh.build_s"] = bvh.build_s  # inside the stage that first cast with JAX; 0: never
    for name, res in (("lander", lander), ("rover", rover), ("combined", informed)):
        for k, v in res.timings.items():
            timings[f"{name}.{k}"] = v
    for k, v in ({} if loc is None else loc["record"]["timings_s"]).items():
        timings[f"localization.{k}"] = v
    summary = {
        "config": config_dict(cfg),
        "derived": checks.derived(cfg),  # the values of the config's None (derived) fields
        "resources": estimate.to_dict(),
        "scenarios": evaluation["scenarios"],
        "paper": PAPER,
        "curves": evaluation["curves"],
        "plan": evaluation["plan"],
        "paths": evaluation["paths"],
        "shadows": None if shadows is None else shadows["record"],
        "localization": None if loc is None else loc["record"],
        "grid": grid.to_dict(),
        "scene": {"triangles": int(len(scene.mesh.faces)), "truth_voxels": int(gt.sum()),
                  "craters": int(len(scene.craters)), "rocks": int(len(scene.rocks))},
        "timings_s": timings,
        "versions": versions(),
        "meta": {"date": datetime.date.today().isoformat(), "machine": machine(),
                 "execution": dataclasses.asdict(runtime.policy())},
    }
    artifacts = {"scene": scene, "grid": grid, "truth": gt, "bvh": bvh, "lander": lander,
                 "rover": rover, "combined": informed, "plan": informed.plan,
                 "shadows": shadows, "oracle": oracle, "localization": loc}
    return Results(config=cfg, summary=summary, artifacts=artifacts)
