"""Studies over many runs of the experiment, written to one directory each.

`outer_sweep` runs the whole experiment for every point of a grid of shape-changing keys
(``skylight-jax sweep``: voxel size, grid spacing, resolutions), resumable: a point whose run
directory holds the same configuration is kept, one whose stored config differs is refused.
`run_sensitivity` runs one experiment and then a vmapped batch of shape-preserving
perturbations over it (``skylight-jax sensitivity``, `sensitivity.sensitivity`).
Across hosts, the points split over the processes of `jax.distributed`.
"""

from __future__ import annotations

import itertools
import json
import pathlib
import re
import time

import jax
import numpy as np

from skylight_jax.core import config, files, runtime
from skylight_jax.core.errors import ConfigError, OutputExistsError
from skylight_jax.experiment import outputs, plots, presets, resources, runner
from skylight_jax.studies import sensitivity

__all__ = ["comparable", "grid_points", "outer_sweep", "point_name", "run_sensitivity",
           "sweep_table"]


def grid_points(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*grid.values())]


def point_name(assign: dict[str, str]) -> str:
    text = ",".join(f"{k}={v}" for k, v in assign.items())
    return re.sub(r"[^A-Za-z0-9_.=,+-]", "_", text)


def comparable(cfg) -> dict:
    """What a point's results depend on, as its run directory's config.json holds it (JSON
    types; `presets.run_settings`: without the study sections)."""
    return json.loads(json.dumps(files._jsonable(presets.run_settings(cfg))))


def _differences(old, new, prefix: str = "") -> list[tuple[str, object, object]]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in list(old) + [k for k in new if k not in old]:
            path = f"{prefix}.{key}" if prefix else str(key)
            out += _differences(old.get(key, "<missing>"), new.get(key, "<missing>"), path)
        return out
    return [] if old == new else [(prefix, old, new)]


def _resume_plan(out: pathlib.Path, names, cfgs, overwrite: bool) -> list[bool]:
    """For each point: True when its finished run directory is reused. Raises before any
    work for a point directory this program did not write, or (without `overwrite`) one whose
    stored config differs from the point's config."""
    resume, mismatched = [], []
    for name, cfg in zip(names, cfgs, strict=True):
        pdir = out / "points" / name
        if not pdir.exists() or (pdir.is_dir() and not any(pdir.iterdir())):
            resume.append(False)
            continue
        if files.written_kind(pdir) != "run":
            raise OutputExistsError(
                f"sweep point directory {str(pdir)!r} holds files skylight-jax did not write; "
                "move it away or choose a new --out")
        if overwrite:
            resume.append(False)
            continue
        try:
            stored = files.read_json(pdir / "config.json")
        except (OSError, ValueError):
            stored = {"config.json": "<unreadable>"}
        if isinstance(stored, dict):  # as comparable(cfg): what the point's results depend on
            stored = presets.run_settings(stored)
        diff = _differences(stored, comparable(cfg))
        if diff:
            mismatched.append((name, diff))
        resume.append(not diff)
    if mismatched:
        name, diff = mismatched[0]
        shown = ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in diff[:4])
        more = f" and {len(diff) - 4} more keys" if len(diff) > 4 else ""
        others = (f"; {len(mismatched) - 1} more point(s) differ too"
                  if len(mismatched) > 1 else "")
        raise ConfigError(
            f"sweep point {name!r} in {str(out)!r} was run with other settings ({shown}{more})"
            f"{others}; pass --overwrite to rerun, or choose a new --out")
    return resume


def outer_sweep(grid: dict[str, list], out, *, preset: str = "quick", config_files=(),
                sets=(), progress: bool = True, overwrite: bool = False) -> str:
    """Runs `runner.run` for every point of `grid`; returns the aggregated markdown table.

    grid: config key -> list of values (strings as typed, or numbers); each point's config is
      the preset with `config_files`, `sets` and the point's assignments resolved together
      (`presets.resolve`).
    out: sweep directory, written in place (resumable): each point is a run directory
      ``points/<name>/`` (written atomically, with its config.json). A rerun reuses a point
      whose stored config equals the point's config, refuses one whose config differs
      (naming the keys) unless `overwrite`, which reruns every point of the grid. A directory
      this program did not write is refused. Everything is checked before any run starts.
    Under `jax.distributed` (every process calls this with the same arguments, `out` on a
    shared filesystem) process i runs the points j with j % n == i, and process 0 writes
    sweep.json, table.md and the figure (`runtime.process_share`, `runtime.barrier`).
    """
    if not grid:
        raise ConfigError("a sweep needs at least one --param")
    grid = {k: [str(v) for v in vs] for k, vs in grid.items()}
    for key, vs in grid.items():
        if not vs:
            raise ConfigError(f"--param {key} needs at least one value")
    base = presets.resolve(preset, config_files, sets)
    points = grid_points(grid)
    names = [point_name(a) for a in points]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(f"two sweep points share the directory name {dup!r}; give each "
                          "value once")
    cfgs = [presets.resolve(preset, config_files,
                            [*sets, *(f"{k}={v}" for k, v in a.items())]) for a in points]
    for cfg in cfgs:
        resources.check(cfg)
    path = files.check_output_dir(out, overwrite=True, kind="sweep")
    resume = _resume_plan(path, names, cfgs, overwrite) if path.is_dir() else [False] * len(
        names)

    # Under jax.distributed: every process checks the directory before process 0 opens it
    # (a half-written marker reads as a foreign directory), every process runs points
    # i % n == its index into it, and process 0 writes the table once all of them exist.
    runtime.barrier("sweep:checked")
    if runtime.is_first_process():
        path, _ = files.open_dir(out, kind="sweep")
        files.write_json(path / "sweep.json", {
            "grid": grid, "preset": preset, "config_files": [str(f) for f in config_files],
            "sets": list(sets), "base": config.to_dict(base),
            "points": dict(zip(names, points, strict=True))})
    runtime.barrier("sweep:opened")
    for i in runtime.process_share(len(points)):
        if not resume[i]:
            with files.staged_dir(path / "points" / names[i], overwrite=True, kind="run") as stage:
                outputs.write_run(runner.run(cfgs[i], progress=progress), stage=stage)
    runtime.barrier("sweep:points")
    rows = [(assign, files.read_json(path / "points" / name / "results.json"),
             "resumed" if reuse else "ran")
            for assign, name, reuse in zip(points, names, resume, strict=True)]
    table = sweep_table(rows)
    if runtime.is_first_process():
        files.write_atomic(path / "table.md", table + "\n")
        _sweep_figure(rows, list(grid)[0], path / "figures" / "sweep.png")
    runtime.barrier("sweep:written")
    return table


def sweep_table(rows) -> str:
    keys = list(rows[0][0])
    # points with LIDAR noise carry precision (tolerance 0) and F-score beside coverage
    noisy = any("precision" in res["scenarios"]["combined"] for _, res, _ in rows)
    head = keys + ["lander cov %", "rover cov %", "combined cov %"] + (
        ["combined precision %", "combined F %"] if noisy else []) + [
        "naive path m", "informed path m", "wall s", "status"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for assign, res, status in rows:
        sc = res["scenarios"]
        extra = [f"{100 * sc['combined'][m]:.1f}" if m in sc["combined"] else "-"
                 for m in ("precision", "f_score")] if noisy else []
        vals = [assign[k] for k in keys] + [
            f"{100 * sc['lander']['coverage']:.1f}", f"{100 * sc['rover']['coverage']:.1f}",
            f"{100 * sc['combined']['coverage']:.1f}", *extra,
            f"{sc['rover']['path_length_m']:.0f}",
            f"{sc['combined']['path_length_m']:.0f}",
            f"{res['timings_s'].get('total', float('nan')):.1f}", status]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _sweep_figure(rows, key, path):

    try:
        xs = [float(a[key]) for a, _, _ in rows]
    except ValueError:
        xs = list(range(len(rows)))
    order = np.argsort(xs)
    series = {name: [rows[i][1]["scenarios"][name]["coverage"] for i in order]
              for name in ("lander", "rover", "combined")}
    return plots.sweep_plot([xs[i] for i in order], series, path, xlabel=key,
                            title=f"Coverage against {key}")


def _sensitivity_params(grid: dict[str, list[str]], seeds) -> tuple[list[dict], dict]:
    """(the grid points, the batch's parameter columns: every point x seed), validated."""
    for name in grid:
        if name not in sensitivity.BATCH_PARAMS:
            raise ConfigError(f"unknown sensitivity parameter {name!r}; allowed: "
                              f"{', '.join(sensitivity.BATCH_PARAMS)}")
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ConfigError(f"--seeds must be an integer >= 1, got {seeds!r}")
    points = grid_points(grid)
    cols = {k: [] for k in grid}
    seed_col = []
    for assign in points:
        for s in range(seeds):
            for k, v in assign.items():
                try:
                    cols[k].append(float(v))
                except ValueError:
                    raise ConfigError(f"{k} values must be numbers, got {v!r}") from None
            seed_col.append(s)
    if "seed" not in cols:
        cols["seed"] = seed_col
    return points, sensitivity.batch_params(len(seed_col),
                                            **{k: np.asarray(v) for k, v in cols.items()})


_SENSITIVITY_METRICS = ("lander_coverage", "rover_coverage", "combined_coverage",
                        "combined_false_occupied", "combined_precision", "combined_f_score")


def _sensitivity_table(points, keys, seeds, res, members: int, wall: float):
    """(table.md's text, the per-point summary rows: the mean over seeds of every metric)."""
    head = keys + ["seeds", "lander cov %", "rover cov %", "combined cov %",
                   "combined false-occ %", "combined precision %", "combined F %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    summary = []
    for i, assign in enumerate(points):
        sl = slice(i * seeds, (i + 1) * seeds)
        row = {k: float(assign[k]) for k in keys}
        for m in res:
            row[m] = float(np.mean(res[m][sl]))
        summary.append(row)
        lines.append("| " + " | ".join([assign[k] for k in keys] + [str(seeds)] + [
            f"{100 * row[m]:.1f}" for m in _SENSITIVITY_METRICS]) + " |")
    table = "\n".join(lines)
    table += ("\n\nfalse-occ: OCCUPIED voxels farther than one voxel from the truth; "
              "precision: OCCUPIED voxels that are truth voxels (tolerance 0); F: the "
              "harmonic mean of coverage and precision. Range noise smears returns into "
              "the truth's neighbours: coverage can rise with it, precision and F fall.")
    table += (f"\n\n{members} members in one vmapped call over "
              f"{len(jax.devices())} device(s): {wall:.1f} s")
    return table, summary


def run_sensitivity(cfg, grid: dict[str, list[str]], out, *, seeds=1, progress=True,
                    overwrite=False) -> str:
    """``skylight-jax sensitivity``: the base run, then every grid point x seed as one batch;
    written atomically to the sensitivity directory `out` (checked before the base run)."""
    points, params = _sensitivity_params(grid, seeds)
    members = len(params["seed"])
    resources.check(cfg)
    with files.staged_dir(out, overwrite=overwrite, kind="sensitivity") as stage:
        base = runner.run(cfg, progress=progress)
        t0 = time.perf_counter()
        res = sensitivity.sensitivity(base, params)
        wall = time.perf_counter() - t0
        keys = list(grid)
        table, summary = _sensitivity_table(points, keys, seeds, res, members, wall)
        files.write_json(stage / "sensitivity.json", {
            "grid": grid, "seeds": seeds, "members": {k: v.tolist() for k, v in res.items()},
            "params": {k: v.tolist() for k, v in params.items()}, "summary": summary,
            "batch_wall_s": wall, "base": base.summary})
        files.write_atomic(stage / "table.md", table + "\n")
        xk = keys[0]
        xs = [r[xk] for r in summary]
        order = np.argsort(xs)
        plots.sweep_plot([xs[i] for i in order], {
            m.replace("_", " "): [summary[i][m] for i in order]
            for m in ("lander_coverage", "rover_coverage", "combined_coverage",
                      "combined_precision", "combined_f_score")},
            stage / "figures" / "sensitivity.png", xlabel=xk, ylabel="%",
            title=f"Coverage, precision (tolerance 0) and F-score against {xk} (vmapped "
                  f"batch of {members})")
    return table
