"""The mission trade study: lander designs (speed, pass altitude, pointing) x rover budgets.

The paper's central argument (section 3.2): flying slowly over the pit gives the lander more
data and costs more fuel; flying fast saves fuel, and the rover fills in what the lander
missed. This module measures that trade on one scene:

    scene -> truth -> BVH -> every lander design's flyover (scan + carve, vmapped batches)
          -> per design: the informed rover plan from its lander model (host loop), the
             plan's views scanned, the combined coverage-vs-path curve
          -> per design and rover budget: lander delta-v, rover path, combined coverage
          -> table, Pareto set, figure

Designs (`trajectories.lander_design`): along-track speed x pass altitude x aim pattern, the
descent rate scaled with the speed (same approach path) unless ``keep_glide_slope`` is off,
plus the preset's own lander ("preset"). The delta-v is `trajectories.lander_delta_v`.
Designs whose flyovers have the same frame count, after padding to a multiple of
``frame_bucket`` frames (padding frames add no rays), run as one vmapped batch sharded over
the devices (`sensitivity.lander_design_member_fn`, `runtime.sharded_map`); the frame counts form
an outer loop. The rover part is a host loop over designs: `views.plan_rover_views` is a
host-driven greedy. A rover budget cuts the open-loop plan where its driven distance would
exceed the budget (the plan's coverage-vs-path curve read at the budget,
`evaluation.coverage_curve`), so no row's rover path exceeds its budget.

Output directory (resumable, `files.open_dir`): ``trade.json`` (the settings), one
``designs/<name>.json`` per design (written atomically; a rerun reuses designs whose stored
settings match), then ``table.md``, ``table.csv`` and ``figures/pareto.png``. Under
`jax.distributed` each process runs designs i % n == its index (`runtime.process_share`)
and process 0 writes the aggregate after every design exists (`runtime.barrier`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import files, runtime
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import evaluation, plots, presets, resources, runner, scenarios
from skylight_jax.experiment.presets import TradeConfig
from skylight_jax.missions import trajectories
from skylight_jax.planning import views
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import LazyBvh
from skylight_jax.scene.generate import make_scene
from skylight_jax.studies import sensitivity
from skylight_jax.terrain import paths
from skylight_jax.voxels import traversal, truth

__all__ = ["designs", "default_pass_altitudes", "run_designs_batched",
           "run_trade", "budget_rows", "pareto_mask", "trade_table", "trade_csv",
           "pareto_figure", "PAPER_LANDER_COVERAGE"]


PAPER_LANDER_COVERAGE = 0.46  # paper section 5.1: the lander alone
# The default pass altitudes, metres: round the paper preset's 102 m, those a preset's lander
# can fly (`TradeConfig.pass_altitudes_m`).
DEFAULT_PASS_ALTITUDES_M = (60.0, 102.0, 150.0, 200.0)


def _fmt(x: float) -> str:
    return f"{x:g}"


def _design(lander, trade, v, h, aim):
    return trajectories.lander_design(lander, along_track_speed_mps=v, pass_altitude_m=h,
                                  aim_pattern=aim, keep_glide_slope=trade.keep_glide_slope)


def default_pass_altitudes(lander: trajectories.LanderConfig, trade: TradeConfig) -> tuple:
    """The `DEFAULT_PASS_ALTITUDES_M` that `lander` can fly at every speed of `trade`: above
    the glide's drop from the pit to the hover point, at most its start altitude
    (`missions.lander_design`). Raises ConfigError when none can."""
    refused = []

    def flies(h):
        try:
            for v in trade.speeds_mps:
                _design(lander, trade, v, h, None)
        except ConfigError as e:
            refused.append(e)
            return False
        return True

    out = tuple(h for h in DEFAULT_PASS_ALTITUDES_M if flies(h))
    if not out:
        raise ConfigError("none of the default pass altitudes ("
                          f"{', '.join(_fmt(h) for h in DEFAULT_PASS_ALTITUDES_M)} m) can be "
                          f"flown by this lander at every speed ({refused[0]}); give "
                          "--pass-altitudes")
    return out


def designs(lander: trajectories.LanderConfig, trade: TradeConfig) -> list[tuple[str, object]]:
    """[(name, LanderConfig)]: the preset's own lander ("preset"), then the grid in the order
    speed, pass altitude, aim pattern. Raises ConfigError naming a grid point that cannot be
    flown (a pass altitude below the glide's drop to the hover point, or above the lander's
    start altitude); the default altitudes (None) are those it can fly."""
    alts = trade.pass_altitudes_m
    if alts is None:
        alts = default_pass_altitudes(lander, trade)
    out = [("preset", lander)]
    for v in trade.speeds_mps:
        for h in alts:
            for aim in trade.aim_patterns:
                name = f"v{_fmt(v)}_h{_fmt(h)}_{aim}"
                try:
                    cfg = _design(lander, trade, v, h, aim)
                except ConfigError as e:
                    raise ConfigError(f"trade design {name}: {e}") from None
                out.append((name, cfg))
    return out


def _knobs(cfg: trajectories.LanderConfig) -> dict:
    r = cfg.resolved()
    return {"speed_mps": r.along_track_speed_mps, "descent_mps": r.descent_speed_mps,
            "pass_altitude_m": trajectories.lander_pass_altitude(r),
            "hover_altitude_m": r.hover_altitude_m, "aim_pattern": r.aim_pattern}


# ------------------------------------------------------------------ the lander batch


def _padded_members(missions_list, bucket: int, key=None):
    """{frames: (indices, member arrays)}: designs grouped by frame count rounded up to
    `bucket`; each group's poses padded with copies of its last frame (frame_valid False).
    key: for a noisy lidar, every design's frame i gets ``jax.random.split(key, n)[i]``
    (n: its frames), as `scenarios.run_lander_only` scans it with `key` ("key" column)."""

    groups: dict[int, list[int]] = {}
    for i, m in enumerate(missions_list):
        n = int(np.shape(m.poses.pan)[0])
        groups.setdefault(max(bucket, -(-n // bucket) * bucket), []).append(i)
    out = {}
    for frames, idx in sorted(groups.items()):
        cols = {"position": [], "pan": [], "tilt": [], "frame_valid": []}
        if key is not None:
            cols["key"] = []
        for i in idx:
            p = missions_list[i].poses
            n = int(np.shape(p.pan)[0])
            take = np.minimum(np.arange(frames), n - 1)
            cols["position"].append(np.asarray(p.position, np.float32)[take])
            cols["pan"].append(np.asarray(p.pan, np.float32)[take])
            cols["tilt"].append(np.asarray(p.tilt, np.float32)[take])
            cols["frame_valid"].append(np.arange(frames) < n)
            if key is not None:
                cols["key"].append(np.asarray(jax.random.split(key, max(n, 1)))[take])
        out[frames] = (idx, {k: np.stack(v) for k, v in cols.items()})
    return out


def run_designs_batched(scene, bvh, grid, truth, landers, spec, *, backend="auto",
                        bucket: int = 8, mesh=None, sharded: bool = True, key=None):
    """Lander models of many designs: one vmapped (sharded) batch per padded frame count.

    landers: list of `LanderConfig`. spec: the lander lidar. backend: 'jax',
    'embree', 'warp' or 'auto' (`caster.resolve_backend`). mesh: the batch's device mesh
    (default this process's devices, `runtime.local_mesh`). sharded False: one device.
    key: required for a noisy spec: every design scans as `scenarios.run_lander_only` does
    with this key (the run's lander key, `scenarios.stage_keys`).
    Returns (missions, models (d, nx, ny, nz) uint8, covered (d,), occupied (d,), batches:
    [(frames, n_designs, seconds)]).
    """


    if spec.noisy and key is None:
        raise ValueError("run_designs_batched: a noisy lander lidar needs a key")
    flights = [trajectories.lander_flyover(scene, c) for c in landers]
    f = sensitivity.lander_design_member_fn(grid, spec)
    target = caster.jit_scene(bvh, caster.resolve_backend(backend))
    static = (target, jnp.asarray(np.asarray(truth, bool)))
    models = np.zeros((len(landers),) + tuple(grid.shape), np.uint8)
    covered = np.zeros(len(landers), np.int64)
    occupied = np.zeros(len(landers), np.int64)
    batches = []
    mesh = runtime.local_mesh() if mesh is None else mesh
    host_calls = caster.one_call_scene(target)  # Embree or Warp: a call per device's share
    for frames, (idx, members) in _padded_members(flights, bucket,
                                                  key if spec.noisy else None).items():
        t0 = time.perf_counter()
        if sharded:
            # One design at a time per device: its carving walk already fills a CPU core.
            batch = sensitivity.batch_fn(f, len(static), members_per_step=1,
                                    mesh=mesh if host_calls else None)
            out = runtime.sharded_map(batch, members, mesh=mesh, static=static)
        else:
            batch = sensitivity.batch_fn(f, len(static), members_per_step=1)
            out = jax.tree_util.tree_map(np.asarray, runtime.run_batch(batch, members, *static))
        if np.any(out["overflow"]):
            raise RuntimeError("lander design batch: a carving ray overflowed its step budget")
        models[idx] = out["model"]
        covered[idx] = out["covered"]
        occupied[idx] = out["occupied"]
        batches.append((frames, len(idx), time.perf_counter() - t0))
    return flights, models, covered, occupied, batches


# ------------------------------------------------------------------ the rover per design


def _rover_curve(scene, bvh, grid, truth, cfg, model, landing_xy, key=None):
    """The informed plan from one lander model and its combined coverage-vs-path curve:
    (plan, lengths (m + 1,), coverage (m + 1,)); the first entry is the lander alone.
    key: the plan's views' key for a noisy rover lidar (`scenarios.informed_keys`'s "rover",
    as case 3 of a run scans them)."""

    plan = views.plan_rover_views(model, grid, scene, landing_xy, cfg.planner,
                                     spec=cfg.rover_lidar, rover=cfg.rover, terrain=cfg.terrain)
    center = np.asarray(scene.pit_center, np.float64)[:2]
    radius = paths.keepout_radius(float(scene.pit_radius), cfg.rover.keepout_width_m)
    m = int(np.shape(plan.views.pan)[0])
    # The lander's OCCUPIED voxels enter the curve as returns present at the start.
    prior = grid.voxel_centers(np.argwhere(np.asarray(model) == traversal.OCCUPIED))
    prior = np.asarray(prior, np.float32).reshape(-1, 3)
    if m:
        _, pts, val = scenarios.scan_frames(bvh, plan.views, cfg.rover_lidar,
                                            backend=cfg.backend, key=key)
        wp = np.concatenate([np.asarray(plan.start, np.float64)[None, :2],
                             np.asarray(plan.waypoints, np.float64)[:, :2]])
        at_wp = np.concatenate([[0.0], np.cumsum(paths.path_length(wp[:-1], wp[1:], center,
                                                                   radius))])
        lengths = at_wp[1:][np.asarray(plan.view_waypoint, np.int64)]
    else:
        pts, val, lengths = np.zeros((0, 3), np.float32), np.zeros(0, bool), np.zeros(0)
    n = cfg.rover_lidar.n_rays
    frame = np.concatenate([np.full(len(prior), -1), np.arange(len(val)) // max(n, 1)])
    length, cov = evaluation.coverage_curve(
        grid, truth, np.concatenate([prior, pts]), np.concatenate([np.ones(len(prior), bool),
                                                                   val]), frame, lengths)
    return plan, length, cov


def budget_rows(length_m, coverage, budgets_m) -> list[dict]:
    """Coverage at each budget: the longest prefix of the plan whose driven distance is at
    most the budget. Returns [{"budget_m", "path_m", "coverage", "views"}]."""
    length_m = np.asarray(length_m, np.float64)
    rows = []
    for b in budgets_m:
        k = int(np.searchsorted(length_m, b, side="right")) - 1
        rows.append({"budget_m": float(b), "path_m": float(length_m[k]),
                     "coverage": float(coverage[k]), "views": k})
    return rows


# ------------------------------------------------------------------ the study


def _design_key(cfg, lander, trade) -> dict:
    """What a stored design result depends on (JSON types)."""

    return json.loads(json.dumps(files._jsonable({
        "experiment": presets.run_settings(cfg), "lander": dataclasses.asdict(lander),
        "isp_s": trade.isp_s})))


def _scene_stage(cfg):

    scene = make_scene(cfg.scene)
    grid, gt = truth.ground_truth(scene, voxel_size=cfg.voxel_size)
    bvh = LazyBvh(scene.mesh.vertices, scene.mesh.faces)
    return scene, grid, gt, bvh


def _compute(cfg, trade, todo, named, progress, write):
    """Runs the designs `todo` (indices into `named`), calling ``write(index, record)`` as
    each design finishes (so an interrupted study resumes from there); returns run facts."""

    t0 = time.perf_counter()
    scene, grid, gt, bvh = _scene_stage(cfg)
    landers = [named[i][1] for i in todo]
    # the keys of a run of `cfg`: every design's lander scans with the run's lander key and
    # its rover with the run's informed-rover key, so the preset design is case 1 and 3
    keys = scenarios.stage_keys(runner.run_key(cfg))
    k_rover = scenarios.informed_keys(keys.informed)["rover"]
    flights, models, covered, occupied, batches = run_designs_batched(
        scene, bvh, grid, gt, landers, cfg.lander_lidar, backend=cfg.backend,
        bucket=trade.frame_bucket, key=keys.lander)
    t_lander = time.perf_counter() - t0
    n_truth = max(int(np.asarray(gt).sum()), 1)
    landing = flights[0].landing_site[:2] if flights else None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="rover plans", unit="design")
    for j, i in enumerate(todo):
        t1 = time.perf_counter()
        plan, length, cov = _rover_curve(scene, bvh, grid, gt, cfg, models[j], landing,
                                         key=k_rover)
        write(i, {
            "name": named[i][0], "knobs": _knobs(named[i][1]),
            "fuel": trajectories.lander_delta_v(named[i][1], isp_s=trade.isp_s),
            "frames": int(np.shape(flights[j].poses.pan)[0]),
            "lander": {"coverage": int(covered[j]) / n_truth, "covered_voxels": int(covered[j]),
                       "occupied_voxels": int(occupied[j])},
            "plan": {"path_length_m": float(plan.path_length_m), "waypoints": int(len(
                plan.waypoints)), "views": int(np.shape(plan.views.pan)[0])},
            "curve": {"length_m": length.tolist(), "coverage": cov.tolist()},
            "timings_s": {"rover": time.perf_counter() - t1},
        })
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    meta = {"lander_batches": [{"frames": f, "designs": n, "seconds": s}
                               for f, n, s in batches],
            "lander_stage_s": t_lander, "machine": runner.machine()}
    return meta


def run_trade(cfg, trade: TradeConfig, out, *, progress: bool = True,
              overwrite: bool = False) -> dict:
    """Runs the trade study of `cfg` (an `ExperimentConfig`) over `trade`'s grid into `out`.

    Resumable: a design whose ``designs/<name>.json`` holds the same settings is reused; one
    with other settings is refused (ConfigError naming it) unless `overwrite` (which reruns
    every design). Under `jax.distributed` every process must call this with the same
    arguments. Returns {"table": markdown, "rows": [one dict per design x budget], "summary":
    {...} (the preset, the paper-equivalent lander, the goal, the Pareto rows), "wall_s": this
    process's compute seconds}.
    """

    named = designs(cfg.lander, trade)
    resources.check(cfg)
    keys = [_design_key(cfg, lander, trade) for _, lander in named]
    path = files.check_output_dir(out, overwrite=True, kind="trade")
    ddir = path / "designs"
    reuse = []
    for (name, _), key in zip(named, keys, strict=True):
        f = ddir / f"{name}.json"
        if not f.exists() or overwrite:
            reuse.append(False)
            continue
        try:
            stored = files.read_json(f).get("key")
        except (OSError, ValueError, AttributeError):
            stored = None
        if stored != key:
            raise ConfigError(f"trade design {name!r} in {str(out)!r} was run with other "
                              "settings; pass --overwrite to rerun, or choose a new --out")
        reuse.append(True)
    runtime.barrier("trade:checked")  # every process has read the directory before writes
    if runtime.is_first_process():
        path, _ = files.open_dir(out, kind="trade")
        files.write_json(path / "trade.json", {"trade": trade.to_dict(),
                                            "designs": [n for n, _ in named]})
    runtime.barrier("trade:opened")
    t0 = time.perf_counter()
    mine = [i for i in runtime.process_share(len(named)) if not reuse[i]]
    meta = {}
    if mine:
        meta = _compute(cfg, trade, mine, named, progress, lambda i, rec: files.write_json(
            ddir / f"{named[i][0]}.json", {"key": keys[i], **rec}))
    wall = time.perf_counter() - t0
    runtime.barrier("trade:designs")
    records = [files.read_json(ddir / f"{name}.json") for name, _ in named]
    rows = [dict(r, **b) for r in records for b in budget_rows(
        r["curve"]["length_m"], r["curve"]["coverage"], trade.budgets_m)]
    summary = _summary(records, rows)
    table = trade_table(rows, summary)
    if runtime.is_first_process():
        files.write_atomic(path / "table.md", table + "\n")
        files.write_atomic(path / "table.csv", trade_csv(rows))
        files.write_json(path / "summary.json", {**summary, "wall_s": wall, "run": meta,
                                              "resumed": int(sum(reuse))})
        pareto_figure(rows, summary, path / "figures" / "pareto.png")
    runtime.barrier("trade:written")
    return {"table": table, "rows": rows, "summary": summary, "wall_s": wall}


def pareto_mask(delta_v, path_m, coverage) -> np.ndarray:
    """(n,) bool: rows no other row dominates (delta-v and path no larger, coverage no
    smaller, one of them strictly better)."""
    dv, pm, cv = (np.asarray(x, np.float64) for x in (delta_v, path_m, coverage))
    le = (dv[None] <= dv[:, None]) & (pm[None] <= pm[:, None]) & (cv[None] >= cv[:, None])
    lt = (dv[None] < dv[:, None]) | (pm[None] < pm[:, None]) | (cv[None] > cv[:, None])
    return ~np.any(le & lt, axis=1)


def _summary(records, rows) -> dict:
    paper = records[0]
    full = [r for r in rows if math.isinf(r["budget_m"])] or rows
    equiv = min(records[1:] or records,
                key=lambda r: abs(r["lander"]["coverage"] - PAPER_LANDER_COVERAGE))
    best = {r["name"]: r for r in sorted(rows, key=lambda r: r["coverage"])}
    cheap = [r for r in rows if r["fuel"]["delta_v_mps"] <= paper["fuel"]["delta_v_mps"] + 1e-9]
    goal = [r for r in cheap if r["coverage"] >= 0.95]
    top = max(cheap, key=lambda r: (r["coverage"], -r["path_m"]))
    mask = pareto_mask([r["fuel"]["delta_v_mps"] for r in rows], [r["path_m"] for r in rows],
                       [r["coverage"] for r in rows])
    # A budget longer than the plan repeats the row of a smaller one: keep the first.
    seen = set()
    for i, r in enumerate(rows):
        if (r["name"], r["path_m"]) in seen:
            mask[i] = False
        seen.add((r["name"], r["path_m"]))

    def brief(r):
        return {"name": r["name"], "delta_v_mps": r["fuel"]["delta_v_mps"],
                "lander_coverage": r["lander"]["coverage"], "budget_m": r.get("budget_m"),
                "path_m": r.get("path_m"), "coverage": r.get("coverage")}

    return {
        "designs": len(records), "rows": len(rows),
        "preset": brief(best[paper["name"]]),
        "paper_equivalent": brief(best[equiv["name"]]),
        "best_at_or_below_preset_delta_v": brief(top),
        "goal_95_at_or_below_preset_delta_v": [brief(r) for r in goal],
        "pareto": [i for i, m in enumerate(mask) if m],
        "full_plan_rows": len(full),
    }


_COLS = ("design", "v m/s", "pass alt m", "aim", "frames", "delta-v m/s", "propellant %",
         "lander cov %", "budget m", "rover path m", "views", "combined cov %", "pareto")


def _cells(rows, summary):
    pareto = set(summary["pareto"])
    for i, r in enumerate(rows):
        k = r["knobs"]
        yield [r["name"], f"{k['speed_mps']:g}", f"{k['pass_altitude_m']:.0f}",
               k["aim_pattern"], str(r["frames"]), f"{r['fuel']['delta_v_mps']:.1f}",
               f"{100 * r['fuel']['propellant_fraction']:.2f}",
               f"{100 * r['lander']['coverage']:.1f}",
               "all" if math.isinf(r["budget_m"]) else f"{r['budget_m']:g}",
               f"{r['path_m']:.0f}", str(r["views"]), f"{100 * r['coverage']:.1f}",
               "*" if i in pareto else ""]


def trade_table(rows, summary) -> str:
    """The trade table (markdown): every design x budget, the Pareto rows starred, and the
    answers (the preset, the paper-equivalent lander, the 95 % goal)."""
    lines = ["| " + " | ".join(_COLS) + " |", "|" + "---|" * len(_COLS)]
    lines += ["| " + " | ".join(c) + " |" for c in _cells(rows, summary)]
    p, e, t = (summary[k] for k in ("preset", "paper_equivalent",
                                    "best_at_or_below_preset_delta_v"))
    goal = summary["goal_95_at_or_below_preset_delta_v"]
    lines += [
        "",
        f"{summary['designs']} designs x {summary['rows'] // max(summary['designs'], 1)} "
        f"budgets; * = Pareto set (lower delta-v, shorter rover path, higher coverage).",
        f"Preset lander: delta-v {p['delta_v_mps']:.1f} m/s, lander "
        f"{100 * p['lander_coverage']:.1f} %, combined {100 * p['coverage']:.1f} % at its "
        f"largest budget ({p['path_m']:.0f} m).",
        f"Paper-equivalent lander (lander coverage closest to the paper's 46 %): {e['name']}, "
        f"delta-v {e['delta_v_mps']:.1f} m/s, lander {100 * e['lander_coverage']:.1f} %, "
        f"combined {100 * e['coverage']:.1f} % ({e['path_m']:.0f} m).",
        f"Best combined coverage at no more delta-v than the preset: {t['name']} at "
        f"{t['delta_v_mps']:.1f} m/s, {100 * t['coverage']:.1f} % ({t['path_m']:.0f} m).",
        ("Goal (>= 95 % combined at <= the preset's delta-v): reached by "
         + ", ".join(sorted({g['name'] for g in goal})) + "." if goal else
         "Goal (>= 95 % combined at <= the preset's delta-v): not reached by any design."),
    ]
    return "\n".join(lines)


def trade_csv(rows) -> str:
    """The trade rows as CSV (full precision)."""
    head = ["design", "speed_mps", "descent_mps", "pass_altitude_m", "hover_altitude_m",
            "aim_pattern", "frames", "delta_v_mps", "flight_time_s", "mass_ratio",
            "propellant_fraction", "lander_coverage", "budget_m", "path_m", "views",
            "coverage"]
    lines = [",".join(head)]
    for r in rows:
        k, f = r["knobs"], r["fuel"]
        vals = [r["name"], k["speed_mps"], k["descent_mps"], k["pass_altitude_m"],
                k["hover_altitude_m"], k["aim_pattern"], r["frames"], f["delta_v_mps"],
                f["flight_time_s"], f["mass_ratio"], f["propellant_fraction"],
                r["lander"]["coverage"], "inf" if math.isinf(r["budget_m"]) else r["budget_m"],
                r["path_m"], r["views"], r["coverage"]]
        lines.append(",".join(str(v) for v in vals))
    return "\n".join(lines) + "\n"


def pareto_figure(rows, summary, path) -> pathlib.Path:
    """Combined coverage against lander delta-v (colour: rover path) and against rover path
    (the preset, the paper-equivalent lander and the best design at the preset's delta-v)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    dv = np.array([r["fuel"]["delta_v_mps"] for r in rows])
    pm = np.array([r["path_m"] for r in rows])
    cv = 100 * np.array([r["coverage"] for r in rows])
    par = np.zeros(len(rows), bool)
    par[summary["pareto"]] = True
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5), layout="constrained")
    sc = a1.scatter(dv, cv, c=pm, cmap="viridis", s=14, alpha=0.7)
    a1.scatter(dv[par], cv[par], facecolors="none", edgecolors="crimson", s=40, lw=1.0,
               label="Pareto set")
    fig.colorbar(sc, ax=a1, label="rover path (m)")
    p, e = summary["preset"], summary["paper_equivalent"]
    a1.axvline(p["delta_v_mps"], color="0.4", ls="--", lw=0.8)
    a1.axhline(95, color="0.4", ls=":", lw=0.8)
    a1.plot(p["delta_v_mps"], 100 * p["coverage"], "*", ms=15, color="orange", mec="k",
            label=f"preset ({100 * p['coverage']:.1f} %)")
    a1.plot(e["delta_v_mps"], 100 * e["coverage"], "D", ms=9, color="deepskyblue", mec="k",
            label=f"paper-equivalent {e['name']} ({100 * e['coverage']:.1f} %)")
    a1.set_xlabel("lander delta-v, final 500 m (m/s)")
    a1.set_ylabel("combined coverage (%)")
    a1.set_title("Combined coverage against lander fuel (every design x budget)")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8, loc="lower right")
    show = {p["name"]: "preset lander", e["name"]: "paper-equivalent",
            summary["best_at_or_below_preset_delta_v"]["name"]: "best at <= preset delta-v"}
    longest = 0.0
    for name, label in show.items():
        r = next(r for r in rows if r["name"] == name)
        longest = max(longest, r["curve"]["length_m"][-1])
        title = label if name == p["name"] else f"{label}: {name}"
        a2.step(r["curve"]["length_m"], 100 * np.asarray(r["curve"]["coverage"]),
                where="post", label=f"{title} (lander {r['fuel']['delta_v_mps']:.0f} m/s)")
    for b in sorted({r["budget_m"] for r in rows if math.isfinite(r["budget_m"])}):
        if b <= longest:
            a2.axvline(b, color="0.6", lw=0.7, ls=":")
    a2.axhline(95, color="0.4", ls=":", lw=0.8)
    a2.set_xlabel("rover path (m)")
    a2.set_ylabel("combined coverage (%)")
    a2.set_title("Combined coverage against rover path (open-loop plan; dotted: budgets)")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8, loc="lower right")
    return plots._save(fig, path)
