"""The ``skylight-jax`` command line: run, sweep, sensitivity, trade, keys.

Every command resolves its whole configuration first (`presets.resolve`: the preset, the
``--config`` files, then every ``--set``, validated once), then checks the output location by
creating its staging directory, and only then starts any JAX work.

Exit status:
  0    done.
  2    a user error (`errors.ConfigError`: an unknown key, a bad value, a refused or
       unwritable output location, a bad option): one line on stderr, nothing written.
  130  interrupted by SIGINT (Ctrl-C); 143 by SIGTERM, at any moment (imports and XLA's
       work included; `interrupts`). No partial output is left.
  141  stdout was closed early (``skylight-jax keys | head -3``): quietly, the status of a
       program stopped by SIGPIPE, so a pipeline under ``set -o pipefail`` sees the cut.
  1    anything else: a bug, shown with its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import pathlib
import re
import sys
import time

import jax
import numpy as np

from skylight_jax.core import config, files, interrupts, parallel
from skylight_jax.core.errors import ConfigError, OutputExistsError, one_line
from skylight_jax.core.interrupts import PROG
from skylight_jax.experiment import outputs, plots, presets, resources, runner
from skylight_jax.missions import trajectories
from skylight_jax.studies import sensitivity, trade

_PRESET_HELP = " | ".join(presets.PRESETS)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a usage error is a user error like any other: one line
        raise ConfigError(f"{message} (see {self.prog} --help)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Lander flyover + rover reconnaissance of a lunar "
                "skylight (JAX).", epilog="Exit status: 0 done, 2 user error (one line), "
                "130/143 interrupted, 141 stdout closed, 1 a bug (traceback).")
    sub = p.add_subparsers(dest="command", required=True)

    def config_options(sp):
        sp.add_argument("--preset", default="quick",
                        help=f"{_PRESET_HELP} (default: quick)")
        sp.add_argument("--config", action="append", default=[], metavar="FILE",
                        help="a .toml or .json file of overrides (repeatable; applied before "
                             "--set)")
        sp.add_argument("--set", dest="sets", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override one config key, e.g. --set planner.grid_spacing_m=10 "
                             "(repeatable, any order; see the keys command)")

    def output_options(sp, what):
        sp.add_argument("--out", required=True, help=f"{what} directory (must not exist, be "
                        "empty, or be one this program wrote)")
        sp.add_argument("--overwrite", action="store_true",
                        help=f"replace an existing {what} directory written by this program "
                             "(never anything else)")
        sp.add_argument("--quiet", action="store_true", help="no progress bars")

    r = sub.add_parser("run", help="run the three scenarios and write a run directory")
    config_options(r)
    output_options(r, "run")

    s = sub.add_parser("sweep", help="outer-loop sweep over config keys (resumable)")
    config_options(s)
    output_options(s, "sweep")
    s.add_argument("--param", action="append", required=True, metavar="KEY",
                   help="config key to sweep (repeat for a grid)")
    s.add_argument("--values", action="append", required=True, metavar="V1,V2,...",
                   help="comma-separated values, one --values per --param")

    v = sub.add_parser("sensitivity",
                       help="vmapped + sharded batch over shape-preserving parameters")
    config_options(v)
    output_options(v, "sensitivity")
    v.add_argument("--param", action="append", required=True, metavar="NAME",
                   help=f"a batch parameter: {', '.join(sensitivity.BATCH_PARAMS)}")
    v.add_argument("--values", action="append", required=True, metavar="V1,V2,...",
                   help="comma-separated numbers, one --values per --param (negative ones "
                        "too: --values -1,0.1)")
    v.add_argument("--seeds", type=int, default=1, help="random seeds per parameter point")

    t = sub.add_parser("trade", help="lander designs x rover budgets: delta-v against "
                       "coverage (resumable)")
    config_options(t)
    output_options(t, "trade")
    t.add_argument("--speeds", default="5,7.5,10,15,20,30", metavar="V1,V2,...",
                   help="along-track speeds, m/s (default: %(default)s)")
    t.add_argument("--pass-altitudes", default=None, metavar="H1,H2,...",
                   help="altitudes over the pit centre, m (default: those of 60,102,150,200 "
                        "the preset's lander can fly, at most lander.start_altitude_m: "
                        "60,102,150 on small)")
    t.add_argument("--aims", default=",".join(trajectories.AIM_PATTERNS), metavar="A1,A2,...",
                   help=f"aim patterns: {', '.join(trajectories.AIM_PATTERNS)} (default: all)")
    t.add_argument("--budgets", default="250,500,1000,inf", metavar="B1,B2,...",
                   help="rover path budgets, m; inf: unlimited, the whole plan (as "
                        "planner.max_path_m=inf) (default: %(default)s)")
    t.add_argument("--fixed-descent-rate", action="store_true",
                   help="keep the preset's descent rate (default: scale it with the speed, "
                        "the same approach path flown faster or slower)")
    t.add_argument("--isp", type=float, default=320.0, help="engine Isp, s (default 320)")
    t.add_argument("--frame-bucket", type=int, default=8,
                   help="pad designs to a multiple of this many frames (default 8)")

    k = sub.add_parser("keys", help="list every config key of a preset with its value (and "
                       "its help text where the config documents it)")
    config_options(k)
    return p


def normalize_argv(argv: list[str]) -> list[str]:
    """``--values -1,0.1`` -> ``--values=-1,0.1``: argparse takes a dash-led value for an
    option, and leaves a lone negative number alone but not a list of them."""
    out = []
    it = iter(argv)
    for tok in it:
        if tok == "--values":
            nxt = next(it, None)
            if nxt is None:
                out.append(tok)
            elif nxt.startswith("-") and not nxt.startswith("--"):
                out.append(f"--values={nxt}")
            else:
                out += [tok, nxt]
        else:
            out.append(tok)
    return out


def _parse_values(text: str) -> list[str]:
    vals = [v.strip() for v in text.split(",") if v.strip()]
    if not vals:
        raise ConfigError(f"--values must list at least one value, got {text!r}")
    return vals


def _grid(args) -> dict[str, list[str]]:
    if len(args.param) != len(args.values):
        raise ConfigError("give one --values for each --param")
    if len(set(args.param)) != len(args.param):
        raise ConfigError("each --param may be given once")
    return {p: _parse_values(v) for p, v in zip(args.param, args.values, strict=True)}


def _grid_points(grid: dict[str, list[str]]) -> list[dict[str, str]]:
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*grid.values())]


def _point_name(assign: dict[str, str]) -> str:
    text = ",".join(f"{k}={v}" for k, v in assign.items())
    return re.sub(r"[^A-Za-z0-9_.=,+-]", "_", text)


def check_fits(cfg) -> None:
    """Refuses a configuration that cannot fit memory or int32 indices (`resources.check`)
    before anything is staged."""

    resources.check(cfg)


# ------------------------------------------------------------------ commands


def _keys(args) -> int:
    cfg = presets.resolve(args.preset, args.config, args.sets)
    helps = config.key_help(cfg)  # from the config classes' docstrings
    for key in config.leaf_paths(cfg):
        line = f"{key} = {config.get_path(cfg, key)!r}"
        print(f"{line}  # {helps[key]}" if key in helps else line)
    return 0


def _run(args) -> int:
    cfg = presets.resolve(args.preset, args.config, args.sets)
    check_fits(cfg)
    with files.staged_dir(args.out, overwrite=args.overwrite, kind="run") as stage:
        results = runner.run(cfg, progress=not args.quiet)
        outputs.write_run(results, stage=stage)
    print(results.table_markdown())
    print(f"\nrun directory: {args.out}  (results.json, table.md, figures/, models/)")
    return 0


def _sweep(args) -> int:

    parallel.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    table = outer_sweep(_grid(args), args.out, preset=args.preset, config_files=args.config,
                        sets=args.sets, progress=not args.quiet, overwrite=args.overwrite)
    print(table)
    print(f"\nsweep directory: {args.out}")
    return 0


def _sensitivity(args) -> int:

    parallel.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    cfg = presets.resolve(args.preset, args.config, args.sets)
    table = sensitivity_cli(cfg, _grid(args), args.out, seeds=args.seeds,
                            progress=not args.quiet, overwrite=args.overwrite)
    print(table)
    print(f"\nsensitivity directory: {args.out}")
    return 0


def _numbers(option: str, text: str) -> list[float]:
    out = []
    for v in _parse_values(text):
        try:
            out.append(float(v))
        except ValueError:
            raise ConfigError(f"{option} values must be numbers, got {v!r}") from None
    return out


def _trade(args) -> int:

    parallel.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    cfg = presets.resolve(args.preset, args.config, args.sets)
    tc = trade.TradeConfig(
        speeds_mps=tuple(_numbers("--speeds", args.speeds)),
        pass_altitudes_m=(None if args.pass_altitudes is None else
                          tuple(_numbers("--pass-altitudes", args.pass_altitudes))),
        aim_patterns=tuple(_parse_values(args.aims)),
        budgets_m=tuple(_numbers("--budgets", args.budgets)),
        keep_glide_slope=not args.fixed_descent_rate, isp_s=args.isp,
        frame_bucket=args.frame_bucket)
    res = trade.run_trade(cfg, tc, args.out, progress=not args.quiet,
                          overwrite=args.overwrite)
    print(res["table"])
    print(f"\n{res['summary']['designs']} designs in {res['wall_s']:.1f} s; trade directory: "
          f"{args.out}  (table.md, table.csv, summary.json, figures/pareto.png)")
    return 0


# ------------------------------------------------------------------ outer sweep


def _comparable(cfg) -> dict:
    """A config as its run directory's config.json holds it (JSON types)."""
    return json.loads(json.dumps(files._jsonable(config.to_dict(cfg))))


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
        diff = _differences(stored, _comparable(cfg))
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
    sweep.json, table.md and the figure (`parallel.process_share`, `parallel.barrier`).
    """
    if not grid:
        raise ConfigError("a sweep needs at least one --param")
    grid = {k: [str(v) for v in vs] for k, vs in grid.items()}
    for key, vs in grid.items():
        if not vs:
            raise ConfigError(f"--param {key} needs at least one value")
    base = presets.resolve(preset, config_files, sets)
    points = _grid_points(grid)
    names = [_point_name(a) for a in points]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(f"two sweep points share the directory name {dup!r}; give each "
                          "value once")
    cfgs = [presets.resolve(preset, config_files,
                            [*sets, *(f"{k}={v}" for k, v in a.items())]) for a in points]
    for cfg in cfgs:
        check_fits(cfg)
    path = files.check_output_dir(out, overwrite=True, kind="sweep")
    resume = _resume_plan(path, names, cfgs, overwrite) if path.is_dir() else [False] * len(
        names)

    # Under jax.distributed: every process checks the directory before process 0 opens it
    # (a half-written marker reads as a foreign directory), every process runs points
    # i % n == its index into it, and process 0 writes the table once all of them exist.
    parallel.barrier("sweep:checked")
    if parallel.is_first_process():
        path, _ = files.open_dir(out, kind="sweep")
        files.write_json(path / "sweep.json", {
            "grid": grid, "preset": preset, "config_files": [str(f) for f in config_files],
            "sets": list(sets), "base": config.to_dict(base),
            "points": dict(zip(names, points, strict=True))})
    parallel.barrier("sweep:opened")
    for i in parallel.process_share(len(points)):
        if not resume[i]:
            with files.staged_dir(path / "points" / names[i], overwrite=True, kind="run") as stage:
                outputs.write_run(runner.run(cfgs[i], progress=progress), stage=stage)
    parallel.barrier("sweep:points")
    rows = [(assign, files.read_json(path / "points" / name / "results.json"),
             "resumed" if reuse else "ran")
            for assign, name, reuse in zip(points, names, resume, strict=True)]
    table = _sweep_table(rows)
    if parallel.is_first_process():
        files.write_atomic(path / "table.md", table + "\n")
        _sweep_figure(rows, list(grid)[0], path / "figures" / "sweep.png")
    parallel.barrier("sweep:written")
    return table


def _sweep_table(rows) -> str:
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


# ------------------------------------------------------------------ sensitivity


def sensitivity_cli(cfg, grid: dict[str, list[str]], out, *, seeds=1, progress=True,
                    overwrite=False) -> str:
    """``skylight-jax sensitivity``: the base run, then every grid point x seed as one batch;
    written atomically to the sensitivity directory `out` (checked before the base run)."""


    for name in grid:
        if name not in sensitivity.BATCH_PARAMS:
            raise ConfigError(f"unknown sensitivity parameter {name!r}; allowed: "
                              f"{', '.join(sensitivity.BATCH_PARAMS)}")
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ConfigError(f"--seeds must be an integer >= 1, got {seeds!r}")
    points = _grid_points(grid)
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
    params = sensitivity.batch_params(len(seed_col), **{k: np.asarray(v) for k, v in cols.items()})
    check_fits(cfg)
    with files.staged_dir(out, overwrite=overwrite, kind="sensitivity") as stage:
        base = runner.run(cfg, progress=progress)
        t0 = time.perf_counter()
        res = sensitivity.sensitivity(base, params)
        wall = time.perf_counter() - t0
        keys = list(grid)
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
                f"{100 * row[m]:.1f}" for m in ("lander_coverage", "rover_coverage",
                                                "combined_coverage",
                                                "combined_false_occupied",
                                                "combined_precision", "combined_f_score")])
                + " |")
        table = "\n".join(lines)
        table += ("\n\nfalse-occ: OCCUPIED voxels farther than one voxel from the truth; "
                  "precision: OCCUPIED voxels that are truth voxels (tolerance 0); F: the "
                  "harmonic mean of coverage and precision. Range noise smears returns into "
                  "the truth's neighbours: coverage can rise with it, precision and F fall.")
        table += (f"\n\n{len(seed_col)} members in one vmapped call over "
                  f"{len(jax.devices())} device(s): {wall:.1f} s")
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
                  f"batch of {len(seed_col)})")
    return table


# ------------------------------------------------------------------ entry points


def _say(text: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        print(f"{PROG}: {text}", file=sys.stderr)


def _discard_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the final flush is quiet too."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    interrupts.progress_line = not getattr(args, "quiet", True)
    code = {"keys": _keys, "run": _run, "sweep": _sweep, "sensitivity": _sensitivity,
            "trade": _trade}[args.command](args)
    sys.stdout.flush()  # a closed pipe shows here, where it is handled, not at exit
    return code


def main(argv=None) -> int:
    """Console entry point; returns the exit status (see the module docstring)."""
    argv = normalize_argv(list(sys.argv[1:] if argv is None else argv))
    # SIGINT / SIGTERM end the process from a watcher thread (cleaned up, exit 130 / 143);
    # the skylight-jax command installed it before importing JAX, an in-process call here.
    installed = interrupts.install()
    try:
        parallel.use_host_cores()  # every CPU core a JAX device (carving, sweeps)
        return _main(argv)
    except ConfigError as e:
        _say(f"error: {one_line(e)}")
        return 2
    except KeyboardInterrupt:  # not from a signal (those never raise); e.g. interrupt_main
        _say("interrupted; no partial output was left")
        return 130
    except BrokenPipeError:
        _discard_stdout()
        return 141
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0
    finally:
        if installed:
            interrupts.uninstall()


def script_main(param: str, default_values: str, default_out: str, argv=None) -> int:
    """The body of the experiments/sweep_*.py scripts: one swept key, CLI-style options."""
    p = argparse.ArgumentParser(description=f"Outer-loop sweep of {param} (resumable).")
    p.add_argument("--preset", default="quick")
    p.add_argument("--values", default=default_values)
    p.add_argument("--out", default=default_out)
    argv = normalize_argv(list(sys.argv[1:] if argv is None else argv))
    a, rest = p.parse_known_args(argv)
    return main(["sweep", "--preset", a.preset, "--param", param, "--values", a.values,
                 "--out", a.out, *rest])


if __name__ == "__main__":
    sys.exit(main())
