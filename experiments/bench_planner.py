"""Benchmark of the informed next-best-view planner at the paper's settings.

Prints three tables:

1. scoring throughput: all candidate views (positions x 8 pans x 2 tilts) scored by the
   vectorized kernel (`score_views`, chunked) against a Python loop over views
   (`score_views_loop`, one jitted call per view) in the same run, at several ray
   subsamplings of the 128 x 128 rover lidar;
2. the whole planning step (scoring + dedupe + greedy + reorder + route) per scoring
   resolution, and what the subsampling does to the chosen plan and to the coverage after
   the planned views are simulated at the full 128 x 128;
3. the three-scenario table beside the paper's numbers (section 5).

Usage: python experiments/bench_planner.py [--small] [--loop-views N] [--resolutions 16 32 64]
       [--json] [--repeats 3]
Timings are wall clock on whatever machine runs it (noisy on a shared CPU).

--json: only the paper planner's own scoring resolution: best-of-repeats seconds of scoring
every candidate view and of the whole planning step, one JSON line with the peak RSS. It uses
only API that older trees of the package also have (``PYTHONPATH=/path/to/old/tree`` times a
checkout before a refactor with the same command).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import time

import jax
import numpy as np

from skylight_jax.experiment import scenarios
from skylight_jax.planning import views
from skylight_jax.planning.candidates import candidate_poses, candidate_positions
from skylight_jax.planning.scoring import score_views, score_views_loop, scoring_spec
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene import generate as scene_mod
from skylight_jax.sensing import sensors
from skylight_jax.voxels import traversal
from skylight_jax.voxels import truth as truth_mod

PAPER = {"lander": (0.46, 0.0), "rover": (0.85, 2152.0), "informed": (0.92, 1281.0)}


def _block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready(), x)


def _ray_chunk(planner_cfg):
    # Older trees resolve the auto lockstep chunk in PlannerConfig.traversal_chunk or
    # ray_chunk; newer ones leave None to the execution policy (`runtime.Policy`).
    return (getattr(planner_cfg, "traversal_chunk", None)
            or getattr(planner_cfg, "ray_chunk", 0) or None)


def _best(fn, repeats):
    fn()  # compile
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def json_line(scene, bvh, grid, truth, cfg, lander, repeats):
    """Scoring and planning at the config's score_resolution: prints one JSON line."""
    model, spec, pcfg = lander.model, cfg.rover_lidar, cfg.planner
    cand = candidate_positions(scene, pcfg)
    poses = candidate_poses(cand, pcfg)
    p, v = cand.shape[0], pcfg.n_views
    flat = jax.tree_util.tree_map(lambda x: x.reshape((p * v,) + x.shape[2:]), poses)
    sspec = scoring_spec(spec, pcfg)
    kw = dict(grid=grid, spec=sspec, gain=pcfg.gain, depth=pcfg.depth,
              chunk_size=getattr(pcfg, "chunk_size", None), ray_chunk=_ray_chunk(pcfg))
    t_score = _best(lambda: _block(score_views(model, flat, **kw)), repeats)
    site = lander.mission["lander"].landing_site
    t_plan = _best(lambda: views.plan_rover_views(model, grid, scene, site, pcfg, spec=spec),
                   repeats)
    plan = views.plan_rover_views(model, grid, scene, site, pcfg, spec=spec)
    print(json.dumps(dict(
        bench="planner", platform=jax.default_backend(), devices=len(jax.local_devices()),
        views=p * v, rays_per_view=sspec.n_rays, score_s=round(t_score, 4),
        views_per_s=round(p * v / t_score), plan_s=round(t_plan, 4),
        waypoints=len(plan.waypoints), predicted_seen=int(plan.predicted_seen),
        path_m=round(float(plan.path_length_m), 1),
        peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        load_average=round(os.getloadavg()[0], 2))), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="SceneConfig.small() (quick check)")
    ap.add_argument("--loop-views", type=int, default=48,
                    help="views timed in the Python-loop baseline (rate extrapolated)")
    ap.add_argument("--resolutions", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--full-resolution", action="store_true",
                    help="also time scoring at the lidar's full 128 x 128 (slow on a CPU)")
    ap.add_argument("--skip-scenarios", action="store_true")
    ap.add_argument("--json", action="store_true",
                    help="scoring and planning at the config's resolution, one JSON line")
    ap.add_argument("--repeats", type=int, default=3, help="--json: best of this many")
    args = ap.parse_args(argv)
    if args.loop_views < 1 or any(r < 1 for r in args.resolutions):
        raise SystemExit("--loop-views and --resolutions must be >= 1")

    t0 = time.perf_counter()
    scfg = scene_mod.SceneConfig.small() if args.small else scene_mod.SceneConfig()
    cfg = scenarios.ScenarioConfig.small() if args.small else scenarios.ScenarioConfig()
    scene = scene_mod.make_scene(scfg)
    grid, truth = truth_mod.ground_truth(scene, voxel_size=0.5)
    bvh = build_bvh(np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces))
    print(f"device: {jax.devices()[0].device_kind} x{len(jax.devices())}; scene + truth + "
          f"bvh {time.perf_counter() - t0:.1f} s; grid {grid.shape}, {int(truth.sum())} "
          "truth voxels")

    t0 = time.perf_counter()
    lander = scenarios.run_lander_only(scene, bvh, grid, truth, cfg)
    print(f"lander model: {time.perf_counter() - t0:.1f} s, coverage {lander.coverage:.3f}")
    if args.json:
        json_line(scene, bvh, grid, truth, cfg, lander, max(1, args.repeats))
        return
    model = lander.model
    spec = cfg.rover_lidar

    # ------------------------------------------------------------------ 1. scoring
    cand = candidate_positions(scene, cfg.planner)
    poses = candidate_poses(cand, cfg.planner)
    p, v = cand.shape[0], cfg.planner.n_views
    flat = jax.tree_util.tree_map(lambda x: x.reshape((p * v,) + x.shape[2:]), poses)
    n_views = p * v
    # A random subset: a strided one can pick a single tilt (cheaper or dearer rays).
    idx = np.sort(np.random.default_rng(0).choice(n_views, min(args.loop_views, n_views),
                                                  replace=False))
    sub = jax.tree_util.tree_map(lambda x: x[idx], flat)
    print(f"\n1. scoring {n_views} candidate views ({p} positions x {v}); loop baseline on "
          f"{int(sub.pan.shape[0])} of them")
    print(f"{'rays/view':>10} {'vectorized s':>13} {'views/s':>9} {'Mrays/s':>8} "
          f"{'loop views/s':>13} {'speed-up':>9} {'equal':>6}")
    resolutions = list(args.resolutions) + ([128] if args.full_resolution else [])
    for res in resolutions:
        sspec = dataclasses.replace(spec, resolution=res)
        rc = _ray_chunk(dataclasses.replace(cfg.planner, score_resolution=res))
        kw = dict(grid=grid, spec=sspec, gain=cfg.planner.gain, depth=cfg.planner.depth)
        _block(score_views(model, flat, chunk_size=getattr(cfg.planner, "chunk_size", None),
                                    ray_chunk=rc, **kw))
        t = time.perf_counter()  # timed after a compile on the same shapes
        ids = _block(score_views(model, flat, chunk_size=getattr(cfg.planner, "chunk_size", None),
                                          ray_chunk=rc, **kw))
        t_vec = time.perf_counter() - t
        score_views_loop(model, jax.tree_util.tree_map(lambda x: x[:1], sub), **kw)
        t = time.perf_counter()
        loop = score_views_loop(model, sub, **kw)
        t_loop = time.perf_counter() - t
        same = bool(np.array_equal(np.asarray(ids)[idx], loop))
        vps, lps = n_views / t_vec, len(idx) / t_loop
        print(f"{res * res:>10} {t_vec:>13.2f} {vps:>9.0f} {vps * res * res / 1e6:>8.2f} "
              f"{lps:>13.1f} {vps / lps:>8.1f}x {str(same):>6}")

    # ------------------------------------------------------------------ 2. planning
    print("\n2. whole planning step per scoring resolution (simulated at 128 x 128)")
    print(f"{'rays/view':>10} {'plan s':>7} {'score s':>8} {'greedy s':>9} {'waypts':>7} "
          f"{'views':>6} {'path m':>8} {'pred. seen':>11} {'coverage':>9}")
    plans = {}
    for res in args.resolutions:
        pcfg = dataclasses.replace(cfg.planner, score_resolution=res)
        views.plan_rover_views(model, grid, scene, lander.mission["lander"].landing_site,
                                  pcfg, spec=spec)  # compile
        t = time.perf_counter()
        plan = views.plan_rover_views(model, grid, scene,
                                         lander.mission["lander"].landing_site, pcfg,
                                         spec=spec)
        t_plan = time.perf_counter() - t
        rs = scenarios.scan_frames(bvh, plan.views, spec,
                                   frames_per_call=getattr(cfg, "frames_per_call", None))
        merged = traversal.merge(grid, lander.scans, rs)
        cov = traversal.coverage(merged, truth)
        plans[res] = plan
        print(f"{res * res:>10} {t_plan:>7.1f} {plan.timings['score_s']:>8.1f} "
              f"{plan.timings['greedy_s']:>9.2f} {len(plan.waypoints):>7} "
              f"{len(plan.view_waypoint):>6} {plan.path_length_m:>8.0f} "
              f"{plan.predicted_seen:>11} {cov:>9.4f}")
    finest = plans[max(args.resolutions)]
    fin_set = {tuple(np.round(w[:2], 3)) for w in finest.waypoints}
    for res, plan in plans.items():
        mine = {tuple(np.round(w[:2], 3)) for w in plan.waypoints}
        share = len(mine & fin_set) / max(1, len(mine | fin_set))
        print(f"  waypoint-set overlap (Jaccard) of {res}x{res} with {max(args.resolutions)}x"
              f"{max(args.resolutions)}: {share:.2f}")

    if args.skip_scenarios:
        return
    # ------------------------------------------------------------------ 3. scenarios
    t0 = time.perf_counter()
    rover = scenarios.run_rover_only(scene, bvh, grid, truth, cfg)
    informed = scenarios.run_informed(scene, bvh, grid, truth, cfg, lander=lander)
    print(f"\n3. scenarios ({time.perf_counter() - t0:.0f} s for cases 2 and 3; planner "
          f"score_resolution {cfg.planner.score_resolution})")
    regions = ["pit_floor", "pit_wall", "rim", "terrain"]
    print(f"{'case':>9} {'coverage':>9} {'paper':>6} {'path m':>7} {'paper':>6} {'frames':>7} "
          + " ".join(f"{r:>9}" for r in regions))
    for name, r in (("lander", lander), ("rover", rover), ("informed", informed)):
        pc, pl = PAPER[name]
        frames = int(np.shape(r.poses.pan)[0])
        print(f"{name:>9} {r.coverage:>9.3f} {pc:>6.2f} {r.path_length_m:>7.0f} {pl:>6.0f} "
              f"{frames:>7} " + " ".join(f"{r.coverage_by_region[k]:>9.3f}" for k in regions))
    ratio = informed.path_length_m / max(rover.path_length_m, 1e-9)
    print(f"informed / naive path: {ratio:.2f} (paper 0.60)")
    _ = sensors  # the lidar specs used are printed by the configs above


if __name__ == "__main__":
    main()
