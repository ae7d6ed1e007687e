"""The ``skylight-jax`` command line: run, sweep, sensitivity.

Every user error (unknown key, bad value, existing output directory) is one line on stderr and
exit status 2, raised before any JAX work and before anything is written.
"""

from __future__ import annotations

import argparse
import sys

from skylight_jax.errors import ConfigError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="skylight-jax",
        description="Lander flyover + rover reconnaissance of a lunar skylight (JAX).")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp):
        sp.add_argument("--preset", default="quick", help="paper | quick (default: quick)")
        sp.add_argument("--config", help="a .toml or .json file of overrides")
        sp.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set planner.grid_spacing=10")
        sp.add_argument("--out", required=True, help="output directory")
        sp.add_argument("--overwrite", action="store_true",
                        help="replace an existing output directory")
        sp.add_argument("--quiet", action="store_true", help="no progress bars")

    r = sub.add_parser("run", help="run the three scenarios and write a run directory")
    common(r)

    s = sub.add_parser("sweep", help="outer-loop sweep over config keys (resumable)")
    common(s)
    s.add_argument("--param", action="append", required=True, metavar="KEY",
                   help="config key to sweep (repeat for a grid)")
    s.add_argument("--values", action="append", required=True, metavar="V1,V2,...",
                   help="comma-separated values, one --values per --param")

    v = sub.add_parser("sensitivity",
                       help="vmapped + sharded batch over shape-preserving parameters")
    common(v)
    v.add_argument("--param", action="append", required=True, metavar="NAME",
                   help="a batch parameter (see skylight_jax.sweeps.BATCH_PARAMS)")
    v.add_argument("--values", action="append", required=True, metavar="V1,V2,...")
    v.add_argument("--seeds", type=int, default=1, help="random seeds per parameter point")

    k = sub.add_parser("keys", help="list every config key of a preset with its value")
    k.add_argument("--preset", default="quick")
    return p


def _parse_values(text: str) -> list[str]:
    vals = [v.strip() for v in text.split(",") if v.strip()]
    if not vals:
        raise ConfigError(f"--values must list at least one value, got {text!r}")
    return vals


def _resolve(args):
    from skylight_jax import experiment

    cfg = experiment.preset(args.preset)
    if getattr(args, "config", None):
        cfg = experiment.apply_file(cfg, args.config)
    for item in getattr(args, "sets", []):
        cfg = experiment.apply_set(cfg, item)
    return cfg


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    if args.command == "sensitivity":
        from skylight_jax import parallel

        parallel.init_distributed()  # a no-op unless SKYLIGHT_COORDINATOR is set
    from skylight_jax import experiment, io, sweeps

    if args.command == "keys":
        from skylight_jax.config import get_path, leaf_paths

        cfg = experiment.preset(args.preset)
        for key in leaf_paths(cfg):
            print(f"{key} = {get_path(cfg, key)!r}")
        return 0

    cfg = _resolve(args)
    if args.command == "run":
        io.check_output_dir(args.out, args.overwrite)
        results = experiment.run(cfg, progress=not args.quiet)
        experiment.write_run(results, args.out, overwrite=args.overwrite)
        print(results.table_markdown())
        print(f"\nrun directory: {args.out}  (results.json, table.md, figures/, models/)")
        return 0

    if len(args.param) != len(args.values):
        raise ConfigError("give one --values for each --param")
    grid = {p: _parse_values(v) for p, v in zip(args.param, args.values, strict=True)}
    if args.command == "sweep":
        table = sweeps.outer_sweep(cfg, grid, args.out, progress=not args.quiet,
                                   overwrite=args.overwrite)
    else:
        table = sweeps.sensitivity_cli(cfg, grid, args.out, seeds=args.seeds,
                                       progress=not args.quiet, overwrite=args.overwrite)
    print(table)
    print(f"\nsweep directory: {args.out}")
    return 0


def main(argv=None) -> int:
    """Console entry point; returns the exit status (2 for any user error)."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        from skylight_jax import parallel

        parallel.use_host_cores()  # every CPU core a JAX device (carving, sweeps)
        return _main(argv)
    except (ConfigError, ValueError) as e:
        print(f"skylight-jax: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("skylight-jax: interrupted; no partial output was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
