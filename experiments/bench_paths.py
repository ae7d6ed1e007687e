"""Benchmark of the geodesic distance field and matrix (geodesic.py) beside scipy and scikit-fmm.

The map: the paper scene's true hazard map over the 100 m target area at 0.5 m (200 x 200
cells; `hazards.truth_hazard_map` with the default `TerrainConfig`, the keep-out disk of the
pit rim plus 7.5 m), or with ``--synthetic`` clustered random obstacles plus the keep-out disk.
The source is the passable cell nearest the middle of the map's south edge.

Prints, measured in the same run on the same map:

1. the distance field: ours (`distance_field_jit`, 8 and 16 neighbours; first call with
   compile, then best-of-N steady state) against `scipy.sparse.csgraph.dijkstra` on the same
   graph (`to_csgraph`; one source, graph build timed separately) and their agreement; also
   the wrappers' own scipy backend (``backend="scipy"``, what the CPU policy uses);
2. scikit-fmm's `travel_time` (speed = 1 / cost, impassable cells masked): the continuous
   (eikonal) version of the same field, its time and its difference to ours;
3. the distance matrix between the candidates of the paper's 5 m grid over the target
   (`candidate_positions`, 228; those on impassable cells moved to the nearest
   passable cell), ours (`distance_matrix`) against
   scipy's dijkstra with ``indices`` = those cells;
4. the issue's targets with PASS / FAIL, and the peak RSS.

Usage: python experiments/bench_paths.py [--quick] [--synthetic]
Timings are wall clock on whatever machine runs it (noisy on a shared CPU).
"""

from __future__ import annotations

import argparse
import platform
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.planning.candidates import candidate_positions
from skylight_jax.planning.config import PlannerConfig
from skylight_jax.terrain import geodesic

CELL = 0.5  # metres, the paper's voxel size
N = 200  # cells per side: the 100 m target area
FIELD_TARGET_S = 0.050  # issue 13: field <= 50 ms steady state (and <= scipy's Dijkstra)
MATRIX_TARGET_S = 5.0  # issue 13: the candidates' distance matrix <= 5 s
SYNTH_KEEPOUT_M = 37.5  # the paper's keep-out radius: 30 m pit + 7.5 m ring (section 4.4)


def _best(fn, repeats):
    """(first call seconds, best of `repeats` further calls seconds, last result)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return first, best, out


def _scene_map():
    """(cost (N, N) float32, frame, scene, description) of the paper scene's true terrain."""
    from skylight_jax.missions import trajectories
    from skylight_jax.scene.generate import SceneConfig, make_scene
    from skylight_jax.terrain import hazards, paths

    scene = make_scene(SceneConfig())
    (xmin, ymin), _ = scene.target_bounds
    frame = hazards.MapFrame(xmin + CELL / 2, ymin + CELL / 2, CELL, N, N)
    radius = paths.keepout_radius(float(scene.pit_radius), trajectories.NaiveRoverConfig()
                                  .keepout_width_m)
    hm = hazards.truth_hazard_map(scene, frame, hazards.TerrainConfig(),
                                  keepout_center=np.asarray(scene.pit_center)[:2],
                                  keepout_radius=radius)
    return (np.asarray(hm.cost, np.float32), frame, scene,
            f"paper scene, true hazard map (keep-out radius {radius:g} m)")


def _synthetic_map(seed=0):
    """(cost, frame, None, description): clustered obstacles and the keep-out disk."""
    from skylight_jax.terrain import hazards

    rng = np.random.default_rng(seed)
    frame = hazards.MapFrame(-50 + CELL / 2, -50 + CELL / 2, CELL, N, N)
    xy = frame.centers()
    cost = 1.0 + 0.3 * rng.random((N, N))
    blocked = np.hypot(xy[..., 0], xy[..., 1]) < SYNTH_KEEPOUT_M
    for cx, cy in rng.uniform(-50, 50, (40, 2)):  # clusters of rocks around 40 centres
        for rx, ry in rng.normal((cx, cy), 2.0, (15, 2)):
            blocked |= np.hypot(xy[..., 0] - rx, xy[..., 1] - ry) < rng.uniform(0.3, 1.0)
    cost[blocked] = np.inf
    return cost.astype(np.float32), frame, None, "synthetic: 40 rock clusters + keep-out disk"


def _source(cost, frame):
    """(1, 2) the passable cell nearest the middle of the south edge."""
    ij = np.argwhere(np.isfinite(cost))
    target = frame.cell_of(np.array([frame.x0 + (frame.nx - 1) * frame.cell / 2, frame.y0]))
    return ij[np.argmin(np.abs(ij - target).sum(1))][None]


def _candidates(cost, frame, scene):
    """(n, 2) cells of the paper's 5 m candidate grid, those on impassable cells moved to the
    nearest passable cell (as the terrain planner snaps them); and how many were moved."""
    if scene is not None:

        xy = candidate_positions(scene, PlannerConfig())[:, :2]
    else:
        s = np.arange(2.5, 100, 5.0) - 50
        xy = np.stack(np.meshgrid(s, s, indexing="ij"), -1).reshape(-1, 2)
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) >= SYNTH_KEEPOUT_M]  # as candidate_positions
    ij = frame.cell_of(xy)
    bad = ~np.isfinite(cost[ij[:, 0], ij[:, 1]])
    free = np.argwhere(np.isfinite(cost))
    for k in np.nonzero(bad)[0]:
        ij[k] = free[np.argmin(((free - ij[k]) ** 2).sum(1))]
    return np.unique(ij, axis=0), int(bad.sum()), len(xy)


def _rel(ours, ref):
    """Max relative difference where both are finite, and whether the inf patterns agree."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    same_inf = bool(np.array_equal(np.isinf(ours), np.isinf(ref)))
    fin = np.isfinite(ours) & np.isfinite(ref) & (ref > 0)
    return float(np.max(np.abs(ours[fin] - ref[fin]) / ref[fin])), same_inf


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--synthetic", action="store_true",
                    help="clustered random obstacles instead of the paper scene's hazard map")
    args = ap.parse_args(argv)
    reps = 3 if args.quick else 10
    mreps = 1 if args.quick else 3

    from scipy.sparse import csgraph

    t = time.perf_counter()
    cost, frame, scene, what = _synthetic_map() if args.synthetic else _scene_map()
    t_map = time.perf_counter() - t
    src = _source(cost, frame)
    print(f"# bench_paths: {platform.machine()}, {jax.default_backend()} "
          f"({jax.devices()[0].device_kind}), jax {jax.__version__}, repeats {reps}")
    print(f"map: {what}; {N} x {N} cells at {CELL} m, {np.isinf(cost).mean():.1%} impassable, "
          f"built in {t_map:.1f} s; source cell {tuple(src[0].tolist())}")

    init = np.full(cost.shape, np.inf, np.float32)
    init[src[0, 0], src[0, 1]] = 0.0
    cost_j, init_j = jnp.asarray(cost), jnp.asarray(init)
    idx = int(src[0, 0]) * N + int(src[0, 1])

    print("\n## distance field (one source)")
    print(f"{'method':44s} {'first s':>9s} {'steady ms':>10s}  notes")
    rows = {}
    for conn in (8, 16):
        first, best, d = _best(lambda c=conn: geodesic.distance_field_jit(
            cost_j, init_j, cell=CELL, connectivity=c).block_until_ready(), reps)
        d = np.asarray(d)
        _, t_graph, graph = _best(lambda c=conn: geodesic.to_csgraph(cost, cell=CELL,
                                                                      connectivity=c), mreps)
        _, t_sp, ref = _best(lambda g=graph: csgraph.dijkstra(g, directed=True, indices=idx),
                             reps)
        rel, same_inf = _rel(d.ravel(), ref)
        _, t_be, dbe = _best(lambda c=conn: geodesic.distance_field(
            cost, src, cell=CELL, connectivity=c, backend="scipy"), reps)
        rows[conn] = {"ours": best, "scipy": t_sp, "field": d, "backend": t_be}
        print(f"{f'ours distance_field_jit, {conn}-conn':44s} {first:9.2f} {best * 1e3:10.2f}"
              f"  first call = compile + one run")
        print(f"{f'scipy dijkstra, {conn}-conn (graph prebuilt)':44s} {'':9s} "
              f"{t_sp * 1e3:10.2f}  graph build {t_graph:.2f} s steady ({graph.nnz} edges); "
              f"max rel diff to ours {rel:.1e}, same inf cells: {same_inf}")
        print(f"{f'distance_field(backend=scipy), {conn}-conn':44s} {'':9s} "
              f"{t_be * 1e3:10.2f}  the package's CPU backend, graph from a cached structure "
              f"included; max rel diff to ours {_rel(dbe, d)[0]:.1e}")

    try:
        import skfmm
    except ImportError:
        skfmm = None
    if skfmm is None:
        print("scikit-fmm not installed: continuous peer skipped")
    else:
        blocked = ~np.isfinite(cost)
        phi = np.ma.MaskedArray(np.ones(cost.shape), mask=blocked)
        phi[src[0, 0], src[0, 1]] = -1.0
        speed = 1.0 / np.where(blocked, 1.0, cost)  # masked cells: any positive value
        _, t_fmm, tt = _best(lambda: skfmm.travel_time(phi, speed, dx=CELL), reps)
        tt = np.ma.filled(tt, np.inf)
        # the zero contour lies half a cell from the source: compare beyond 5 m
        print(f"{'scikit-fmm travel_time (order 2, masked)':44s} {'':9s} {t_fmm * 1e3:10.2f}"
              f"  continuous (eikonal) peer")
        for conn in (8, 16):
            d = rows[conn]["field"].astype(np.float64)
            far = np.isfinite(d) & np.isfinite(tt) & (d > 5.0)
            r = d[far] / tt[far] - 1.0
            print(f"    ours {conn}-conn / fmm - 1 beyond 5 m: median {np.median(r):+.2%}, "
                  f"p5 {np.percentile(r, 5):+.2%}, p95 {np.percentile(r, 95):+.2%}; cells "
                  f"reached only by ours {int((np.isfinite(d) & ~np.isfinite(tt)).sum())}, "
                  f"only by fmm {int((~np.isfinite(d) & np.isfinite(tt)).sum())}")

    cells, moved, total = _candidates(cost, frame, scene)
    n = len(cells)
    print(f"\n## distance matrix: {n} cells, the {total} candidates of the 5 m grid "
          f"({moved} on impassable cells moved to the nearest passable one), 16-conn, "
          f"batch {geodesic.default_batch()}")
    first, best, dm = _best(lambda: geodesic.distance_matrix(cost, cells, cell=CELL), mreps)
    graph = geodesic.to_csgraph(cost, cell=CELL, connectivity=16)
    cidx = cells[:, 0] * N + cells[:, 1]
    _, t_spm, refm = _best(lambda: csgraph.dijkstra(graph, directed=True, indices=cidx), mreps)
    rel, same_inf = _rel(dm, refm[:, cidx])
    _, t_bem, dbem = _best(lambda: geodesic.distance_matrix(cost, cells, cell=CELL,
                                                            backend="scipy"), mreps)
    print(f"{'ours distance_matrix':44s} {first:9.2f} {best * 1e3:10.1f}")
    print(f"{'scipy dijkstra, indices = the candidates':44s} {'':9s} {t_spm * 1e3:10.1f}"
          f"  max rel diff to ours {rel:.1e}, same inf pairs: {same_inf}")
    print(f"{'distance_matrix(backend=scipy)':44s} {'':9s} {t_bem * 1e3:10.1f}"
          f"  the package's CPU backend; max rel diff to ours {_rel(dbem, dm)[0]:.1e}")

    print("\n## targets (issue 13; steady state, this machine)")
    for conn in (16, 8):
        o, s = rows[conn]["ours"], rows[conn]["scipy"]
        ok = o <= FIELD_TARGET_S and o <= s
        print(f"field {conn}-conn <= {FIELD_TARGET_S * 1e3:.0f} ms and <= scipy: ours "
              f"{o * 1e3:.2f} ms, scipy {s * 1e3:.2f} ms -> {'PASS' if ok else 'FAIL'}"
              f"{'  (16 is the default)' if conn == 16 else ''}")
    print(f"matrix ({n} cells) <= {MATRIX_TARGET_S:.0f} s: ours {best:.2f} s steady "
          f"({first:.2f} s with compile), scipy {t_spm:.2f} s -> "
          f"{'PASS' if best <= MATRIX_TARGET_S else 'FAIL'}")
    print(f"(for reference, the scipy backend of the wrappers: field 16-conn "
          f"{rows[16]['backend'] * 1e3:.2f} ms, matrix {t_bem:.2f} s; the targets above are "
          f"the JAX kernel's)")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss:.0f} MB")


if __name__ == "__main__":
    main()
