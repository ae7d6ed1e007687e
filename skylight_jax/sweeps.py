"""Sweeps: shape-changing parameters as an outer loop, shape-preserving ones as one vmapped,
sharded batch.

- `outer_sweep` runs the whole experiment once per point of a parameter grid (voxel size, grid
  spacing, sensor resolution: anything that changes array shapes and so recompiles). Each point
  is its own run directory, written atomically; a rerun into the same sweep directory skips the
  points already done (resume). One aggregated table and plot summarise them.
- `sensitivity` evaluates many members of a shape-preserving family (LIDAR noise, dropout,
  pointing offsets, seeds) as one `jax.vmap` batch inside one jitted call, sharded over every
  device (`skylight_jax.parallel`).
"""

from __future__ import annotations

import itertools
import pathlib
import re

import numpy as np

from skylight_jax import io
from skylight_jax.config import ConfigError


def _point_name(assign: dict[str, str]) -> str:
    text = ",".join(f"{k}={v}" for k, v in assign.items())
    return re.sub(r"[^A-Za-z0-9_.=,+-]", "_", text)


def _grid_points(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*grid.values())]


def outer_sweep(base_cfg, grid: dict[str, list[str]], out, *, progress=True, overwrite=False):
    """Runs `experiment.run` for every point of `grid`; returns the aggregated markdown table.

    grid: config key -> list of values (strings as typed, or numbers).
    out: sweep directory; existing points (``points/<name>/results.json``) are skipped unless
      `overwrite`, which starts the sweep afresh.
    """
    from skylight_jax import experiment

    if not grid:
        raise ConfigError("a sweep needs at least one --param")
    points = _grid_points({k: [str(v) for v in vs] for k, vs in grid.items()})
    # resolve every point first: a bad value anywhere fails before any work is done
    cfgs = []
    for assign in points:
        cfg = base_cfg
        for key, value in assign.items():
            cfg = experiment.apply_set(cfg, f"{key}={value}")
        cfgs.append(cfg)
    out = pathlib.Path(out)
    if out.exists() and overwrite:
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_json(out / "sweep.json", {"grid": grid, "base": experiment.config_dict(base_cfg)})
    rows = []
    for assign, cfg in zip(points, cfgs, strict=True):
        pdir = out / "points" / _point_name(assign)
        if (pdir / "results.json").is_file():
            res = io.read_json(pdir / "results.json")
            status = "resumed"
        else:
            results = experiment.run(cfg, progress=progress)
            experiment.write_run(results, pdir, overwrite=True)
            res = io.read_json(pdir / "results.json")
            status = "ran"
        rows.append((assign, res, status))
    table = _sweep_table(rows)
    io.write_atomic(out / "table.md", table + "\n")
    _sweep_figure(rows, list(grid)[0], out / "figures" / "sweep.png")
    return table


def _sweep_table(rows) -> str:
    keys = list(rows[0][0])
    head = keys + ["lander cov %", "rover cov %", "combined cov %", "naive path m",
                   "informed path m", "wall s", "status"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for assign, res, status in rows:
        sc = res["scenarios"]
        vals = [assign[k] for k in keys] + [
            f"{100 * sc['lander']['coverage']:.1f}", f"{100 * sc['rover']['coverage']:.1f}",
            f"{100 * sc['combined']['coverage']:.1f}", f"{sc['rover']['path_length_m']:.0f}",
            f"{sc['combined']['path_length_m']:.0f}",
            f"{res['timings_s'].get('total', float('nan')):.1f}", status]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _sweep_figure(rows, key, path):
    from skylight_jax import plots

    try:
        xs = [float(a[key]) for a, _, _ in rows]
    except ValueError:
        xs = list(range(len(rows)))
    order = np.argsort(xs)
    series = {name: [rows[i][1]["scenarios"][name]["coverage"] for i in order]
              for name in ("lander", "rover", "combined")}
    return plots.sweep_plot([xs[i] for i in order], series, path, xlabel=key,
                            title=f"Coverage against {key}")
