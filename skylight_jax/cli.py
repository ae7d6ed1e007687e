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
import os
import sys

from skylight_jax.core import config, files, interrupts, runtime
from skylight_jax.core.errors import ConfigError, one_line
from skylight_jax.core.interrupts import PROG
from skylight_jax.experiment import outputs, presets, resources, runner
from skylight_jax.missions import trajectories
from skylight_jax.raycast import caster
from skylight_jax.studies import sensitivity, sweep, trade

_PRESET_HELP = " | ".join(presets.PRESETS)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a usage error is a user error like any other: one line
        raise ConfigError(f"{message} (see {self.prog} --help)")


def _config_options(sp) -> None:
    sp.add_argument("--preset", default="quick",
                    help=f"{_PRESET_HELP} (default: quick)")
    sp.add_argument("--config", action="append", default=[], metavar="FILE",
                    help="a .toml or .json file of overrides (repeatable; applied before "
                         "--set)")
    sp.add_argument("--set", dest="sets", action="append", default=[],
                    metavar="KEY=VALUE",
                    help="override one config key, e.g. --set planner.grid_spacing_m=10 "
                         "(repeatable, any order; see the keys command)")


def _output_options(sp, what: str) -> None:
    sp.add_argument("--out", required=True, help=f"{what} directory (must not exist, be "
                    "empty, or be one this program wrote)")
    sp.add_argument("--overwrite", action="store_true",
                    help=f"replace an existing {what} directory written by this program "
                         "(never anything else)")
    sp.add_argument("--quiet", action="store_true", help="no progress bars")


def _sweep_parser(sub) -> None:
    """``sweep``: the outer-loop sweep's options."""
    s = sub.add_parser("sweep", help="outer-loop sweep over config keys (resumable)")
    _config_options(s)
    _output_options(s, "sweep")
    s.add_argument("--param", action="append", required=True, metavar="KEY",
                   help="config key to sweep (repeat for a grid)")
    s.add_argument("--values", action="append", required=True, metavar="V1,V2,...",
                   help="comma-separated values, one --values per --param")


def _sensitivity_parser(sub) -> None:
    """``sensitivity``: the vmapped batch's options."""
    v = sub.add_parser("sensitivity",
                       help="vmapped + sharded batch over shape-preserving parameters")
    _config_options(v)
    _output_options(v, "sensitivity")
    v.add_argument("--param", action="append", required=True, metavar="NAME",
                   help=f"a batch parameter: {', '.join(sensitivity.BATCH_PARAMS)}")
    v.add_argument("--values", action="append", required=True, metavar="V1,V2,...",
                   help="comma-separated numbers, one --values per --param (negative ones "
                        "too: --values -1,0.1)")
    v.add_argument("--seeds", type=int, default=1, help="random seeds per parameter point")


def _trade_parser(sub) -> None:
    """``trade``: shorthands for the config tree's `trade` section."""
    t = sub.add_parser("trade", help="lander designs x rover budgets: delta-v against "
                       "coverage (resumable)")
    _config_options(t)
    _output_options(t, "trade")
    # Shorthands for --set trade.<key>=...: the grid is the config tree's `trade` section
    # (`presets.TradeConfig`; `skylight-jax keys` lists it with its defaults).
    t.add_argument("--speeds", metavar="V1,V2,...",
                   help="along-track speeds, m/s (trade.speeds_mps; default 5,7.5,10,15,20,30)")
    t.add_argument("--pass-altitudes", metavar="H1,H2,...",
                   help="altitudes over the pit centre, m (trade.pass_altitudes_m; default: "
                        "those of 60,102,150,200 the preset's lander can fly, at most "
                        "lander.start_altitude_m: 60,102,150 on small)")
    t.add_argument("--aims", metavar="A1,A2,...",
                   help=f"aim patterns (trade.aim_patterns): "
                        f"{', '.join(trajectories.AIM_PATTERNS)} (default: all)")
    t.add_argument("--budgets", metavar="B1,B2,...",
                   help="rover path budgets, m (trade.budgets_m); inf: unlimited, the whole "
                        "plan (as planner.max_path_m=inf) (default 250,500,1000,inf)")
    t.add_argument("--fixed-descent-rate", action="store_true",
                   help="keep the preset's descent rate (trade.keep_glide_slope=false; "
                        "default: scale it with the speed, the same approach path flown "
                        "faster or slower)")
    t.add_argument("--isp", metavar="S", help="engine Isp, s (trade.isp_s; default 320)")
    t.add_argument("--frame-bucket", metavar="K",
                   help="pad designs to a multiple of this many frames (trade.frame_bucket; "
                        "default 8)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Lander flyover + rover reconnaissance of a lunar "
                "skylight (JAX).", epilog="Exit status: 0 done, 2 user error (one line), "
                "130/143 interrupted, 141 stdout closed, 1 a bug (traceback).")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the three scenarios and write a run directory")
    _config_options(r)
    _output_options(r, "run")
    _sweep_parser(sub)
    _sensitivity_parser(sub)
    _trade_parser(sub)
    k = sub.add_parser("keys", help="list every config key of a preset with its value (and "
                       "its help text where the config documents it)")
    _config_options(k)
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


def check_fits(cfg) -> None:
    """Refuses a configuration that cannot fit memory or int32 indices (`resources.check`),
    or whose ray-casting backend is not installed (`caster.check_backend`), before anything
    is staged."""

    caster.check_backend(cfg.backend)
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

    runtime.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    table = sweep.outer_sweep(_grid(args), args.out, preset=args.preset, config_files=args.config,
                        sets=args.sets, progress=not args.quiet, overwrite=args.overwrite)
    print(table)
    print(f"\nsweep directory: {args.out}")
    return 0


def _sensitivity(args) -> int:

    runtime.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    cfg = presets.resolve(args.preset, args.config, args.sets)
    table = sweep.run_sensitivity(cfg, _grid(args), args.out, seeds=args.seeds,
                            progress=not args.quiet, overwrite=args.overwrite)
    print(table)
    print(f"\nsensitivity directory: {args.out}")
    return 0


# trade's shorthand options -> the `trade` section's keys
_TRADE_OPTIONS = (("speeds", "speeds_mps"), ("pass_altitudes", "pass_altitudes_m"),
                  ("aims", "aim_patterns"), ("budgets", "budgets_m"), ("isp", "isp_s"),
                  ("frame_bucket", "frame_bucket"))


def _trade_sets(args) -> list[str]:
    """The ``--set trade.<key>=...`` assignments of trade's shorthand options, after the
    user's own --set (so an option given wins)."""
    out = [f"trade.{key}={getattr(args, opt)}" for opt, key in _TRADE_OPTIONS
           if getattr(args, opt) is not None]
    if args.fixed_descent_rate:
        out.append("trade.keep_glide_slope=false")
    return out


def _trade(args) -> int:

    runtime.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    cfg = presets.resolve(args.preset, args.config, [*args.sets, *_trade_sets(args)])
    tc = cfg.trade
    res = trade.run_trade(cfg, tc, args.out, progress=not args.quiet,
                          overwrite=args.overwrite)
    print(res["table"])
    print(f"\n{res['summary']['designs']} designs in {res['wall_s']:.1f} s; trade directory: "
          f"{args.out}  (table.md, table.csv, summary.json, figures/pareto.png)")
    return 0


# ------------------------------------------------------------------ outer sweep


# ------------------------------------------------------------------ sensitivity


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
        runtime.use_host_cores()  # every CPU core a JAX device (carving, sweeps)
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
