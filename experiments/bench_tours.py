"""Benchmark of the open-tour optimizer (`skylight_jax.planning.tours`) against fast-tsp.

For n in (20, 60, 100, 200) random points (`--sizes`; uniform in a 100 m square, 6 Gaussian
clusters, and uniform outside a 15 m keep-out disk with tangent-arc path lengths), a few seeds
each, prints per (n, kind): the nearest-neighbour length, the JAX search's length (ours:
`tours.optimize(solver="jax")`) and fast-tsp's (`tours.reference`), the route's (the shorter
of the two, what ``planner.tour = "opt"`` takes on a CPU with fast-tsp: issue 23) (means over
seeds, metres), the worst ratio ours / fast-tsp, how many seeds fast-tsp won, our
steady-state time per call (after compile, median over seeds), the compile time of the
bucket (first call minus steady state) and fast-tsp's time (its budget), then the peak RSS.

Issue 13's targets: tour improvement for 60 points <= 0.5 s on the CPU, within 2 % of fast-tsp.

    JAX_PLATFORMS=cpu .venv/bin/python experiments/bench_tours.py [--quick] [--budget S]

--quick: only n = 60, uniform, 2 seeds (a few seconds).
"""

from __future__ import annotations

import argparse
import platform
import resource
import time

import jax
import numpy as np

from skylight_jax.planning import tours
from skylight_jax.terrain import paths


def _euclid(pts: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pts[:, None] - pts[None], axis=-1)


def uniform(n: int, seed: int) -> np.ndarray:
    """(n, n) float64 metres: Euclidean distances of n uniform points in a 100 m square."""
    return _euclid(np.random.default_rng(seed).uniform(0.0, 100.0, (n, 2)))


def clustered(n: int, seed: int) -> np.ndarray:
    """(n, n) float64 metres: n points in 6 Gaussian clusters (sigma 4 m)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(10.0, 90.0, (6, 2))
    return _euclid(centres[rng.integers(0, 6, n)] + rng.normal(0.0, 4.0, (n, 2)))


def disk(n: int, seed: int) -> np.ndarray:
    """(n, n) float64 metres: keep-out path lengths around a 15 m disk at (50, 50) between n
    uniform points outside it."""
    rng = np.random.default_rng(seed)
    centre, radius = np.array([50.0, 50.0]), 15.0
    pts = np.zeros((0, 2))
    while len(pts) < n:
        p = rng.uniform(0.0, 100.0, (2 * n, 2))
        pts = np.concatenate([pts, p[np.linalg.norm(p - centre, axis=1) > radius + 0.5]])
    return np.asarray(paths.pairwise_path_lengths(pts[:n], centre, radius), np.float64)


KINDS = {"uniform": uniform, "clustered": clustered, "disk": disk}


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only n = 60, uniform, 2 seeds")
    ap.add_argument("--budget", type=float, default=1.0, help="fast-tsp seconds per call")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per instance")
    ap.add_argument("--sizes", default="20,60,100,200", help="comma-separated point counts")
    args = ap.parse_args()
    sizes = (60,) if args.quick else tuple(int(s) for s in args.sizes.split(","))
    kinds = ("uniform",) if args.quick else tuple(KINDS)
    seeds = range(2 if args.quick else args.seeds)
    budget = 0.3 if args.quick and args.budget == 1.0 else args.budget

    print(f"# {platform.machine()} CPU, {jax.devices()[0].platform}, jax {jax.__version__}, "
          f"kicks={tours.DEFAULT_KICKS}, fast-tsp budget {budget:g} s per call")
    head = ("| n | kind | NN m | ours m | fast-tsp m | route m | worst ours/fast-tsp | "
            "fast-tsp shorter | NN/fast-tsp | ours steady s | compile s | fast-tsp s |")
    print(head)
    print("|---" * 12 + "|")
    for n in sizes:
        compiled = False
        for kind in kinds:
            nn, ours, ref, steady, ref_s, compile_s = [], [], [], [], [], None
            for seed in seeds:
                d = KINDS[kind](n, seed)
                res, first = _timed(tours.optimize, d, 0, solver="jax")
                times = [_timed(tours.optimize, d, 0, solver="jax")[1]
                         for _ in range(args.repeats)]
                steady.append(float(np.median(times)))
                if not compiled:                 # the first call of this n's bucket
                    compile_s, compiled = first - steady[-1], True
                peer, t_peer = _timed(tours.reference, d, 0, duration_s=budget)
                nn.append(res["nn"].length)
                ours.append(res["optimized"].length)
                ref.append(peer.length)
                ref_s.append(t_peer)
            nn, ours, ref = np.array(nn), np.array(ours), np.array(ref)
            comp = "(cached)" if compile_s is None else f"{compile_s:.2f}"
            route = np.minimum(ours, ref)
            print(f"| {n} | {kind} | {nn.mean():.1f} | {ours.mean():.1f} | {ref.mean():.1f} | "
                  f"{route.mean():.1f} | {np.max(ours / ref):.4f} | "
                  f"{int(np.sum(ref < ours))}/{len(ref)} | {np.mean(nn / ref):.3f} | "
                  f"{np.median(steady):.3f} | {comp} | {np.mean(ref_s):.2f} |", flush=True)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak RSS {rss:.0f} MiB")


if __name__ == "__main__":
    main()
