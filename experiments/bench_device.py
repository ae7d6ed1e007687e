"""Device benchmark: the kernels and the paper preset on whatever JAX runs on, one JSON object.

    .venv/bin/python experiments/bench_device.py            # paper preset (< 5 min on one GPU)
    .venv/bin/python experiments/bench_device.py --small    # quick preset (~2 min on a CPU)
    JAX_PLATFORMS=cuda .venv/bin/python experiments/bench_device.py > device.json

Prints one JSON object (and nothing else on stdout) with:

- ``device``: platform, device kind and count, JAX version, the execution policy used
  (`runtime.policy()`: lanes, chunks, dealing, compile trick);
- ``preset``: wall seconds of `runner.run` at the preset, first run (compiles) and second
  (cached), and the three coverages;
- ``ray_kernel``: rays/s of the JAX BVH kernel (`caster.cast_rays(backend="jax")`) on frames
  of the naive rover pass of the preset's scene, on one device and on all devices;
- ``carve``: voxel steps/s of `traversal.carve` on every ray of the naive rover pass (steps
  counted by the traversal itself: voxels visited inside the grid up to the first OCCUPIED
  one), one device and all devices;
- ``scoring``: candidate views/s of `score_views` on the lander model;
- ``sensitivity``: seconds of a 64-member `sensitivity.sensitivity` batch (range noise x seeds; the
  members share one cast of the run's frames), first call (compiles) and second;
- ``targets``: the GPU targets of issue 12 and whether this run met them (meaningful on an
  accelerator only);
- ``wall_s`` and ``peak_rss_mb`` of the whole command.

Timings are the best of ``--repeats`` after a compile on the same shapes. On a CPU the host
cores are JAX devices (`runtime.use_host_cores`, as the CLI does).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import time

from skylight_jax.core import runtime

runtime.use_host_cores()  # before JAX starts; a no-op for the GPU's devices

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from skylight_jax.core import runtime  # noqa: E402
from skylight_jax.experiment import (  # noqa: E402
    presets,
    runner,  # noqa: E402
)
from skylight_jax.planning.candidates import candidate_poses  # noqa: E402
from skylight_jax.planning.scoring import score_views, scoring_spec  # noqa: E402
from skylight_jax.raycast import caster  # noqa: E402
from skylight_jax.sensing import sensors  # noqa: E402
from skylight_jax.studies import sensitivity  # noqa: E402
from skylight_jax.voxels import traversal  # noqa: E402

TARGETS = {"ray_rays_per_s": 2e8, "carve_steps_per_s": 2e9, "paper_preset_s": 60.0}


def _best(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile on these shapes
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _count_until_occupied(n, visit):
    return n + 1, visit.state == traversal.OCCUPIED


def carve_steps(grid, origins, points, valid) -> int:
    """Voxels the carving walk visits: inside the grid, up to the first OCCUPIED voxel."""
    occ = traversal.occupancy(grid, points, valid)
    d = np.where(valid[:, None], points - origins, 0.0).astype(np.float32)
    chunk = runtime.policy().carve_chunk
    count = jax.jit(lambda o, dd, m: traversal.traverse_batch(
        grid, o, dd, 1.0, _count_until_occupied, jnp.int32(0), model=m, chunk_size=chunk)[0])
    return int(jnp.sum(count(origins, d, occ)))


def bench_preset(cfg, runs: int):
    walls, res = [], None
    for _ in range(runs):
        t = time.perf_counter()
        res = runner.run(cfg, progress=False)
        walls.append(time.perf_counter() - t)
    cov = {k: round(v["coverage"], 4) for k, v in res.scenarios.items()}
    return res, dict(name=cfg.name, first_s=round(walls[0], 2),
                     second_s=round(walls[-1], 2) if runs > 1 else None, coverage=cov)


def bench_rays(res, frames: int, repeats: int):
    bvh = res.artifacts["bvh"]
    spec = res.config.rover_lidar
    poses = res.artifacts["rover"].poses
    m = int(np.shape(poses.pan)[0])
    sel = np.unique(np.linspace(0, m - 1, min(frames, m)).round().astype(int))
    sub = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[sel], poses)
    d = jax.vmap(sensors.ray_directions, in_axes=(0, None))(sub, spec)
    o = jnp.broadcast_to(sub.position[:, None, :], d.shape)
    o, d = np.asarray(o).reshape(-1, 3), np.asarray(d).reshape(-1, 3)
    out = dict(frames=len(sel), rays=len(o))
    for name, dev in (("1dev", 1), ("all", None)):
        t = _best(lambda dev=dev: caster.cast_rays(bvh, o, d, spec.max_range, backend="jax",
                                                    devices=dev).t, repeats)
        out[f"s_{name}"] = round(t, 4)
        out[f"rays_per_s_{name}"] = round(len(o) / t)
    return out


def bench_carve(res, repeats: int):
    grid = res.artifacts["grid"]
    o, p, v = res.artifacts["rover"].scans
    steps = carve_steps(grid, o, p, v)
    out = dict(rays=len(o), steps=steps)
    for name, dev in (("1dev", 1), ("all", None)):
        t = _best(lambda dev=dev: traversal.carve(grid, o, p, valid=v, devices=dev), repeats)
        out[f"s_{name}"] = round(t, 4)
        out[f"steps_per_s_{name}"] = round(steps / t)
    return out


def bench_scoring(res, repeats: int):
    cfg, grid = res.config, res.artifacts["grid"]
    pcfg = cfg.planner
    model = res.artifacts["lander"].model
    cand = res.artifacts["plan"].candidates  # the run's own candidate positions
    poses = candidate_poses(cand, pcfg)
    n = cand.shape[0] * pcfg.n_views
    flat = jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[2:]), poses)
    sspec = scoring_spec(cfg.rover_lidar, pcfg)
    t = _best(lambda: score_views(model, flat, grid=grid, spec=sspec, gain=pcfg.gain,
                                           depth=pcfg.depth), repeats)
    return dict(views=n, rays_per_view=sspec.n_rays, s=round(t, 4), views_per_s=round(n / t))


def bench_sensitivity(res, members: int, max_frames):
    params = sensitivity.batch_params(members, range_std=np.linspace(0.0, 0.5, members),
                                 seed=np.arange(members))
    times = []
    for _ in range(2):
        t = time.perf_counter()
        out = sensitivity.sensitivity(res, params, max_frames=max_frames)
        times.append(time.perf_counter() - t)
    return dict(members=members, max_frames=max_frames, first_s=round(times[0], 2),
                second_s=round(times[1], 2),
                combined_coverage_mean=round(float(np.mean(out["combined_coverage"])), 4))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true",
                    help="the quick preset, fewer frames and repeats (~2 min on a CPU)")
    ap.add_argument("--preset", default=None, help="preset name (default: paper; --small: quick)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--ray-frames", type=int, default=None,
                    help="rover frames cast for the ray kernel (default 64; --small 16)")
    ap.add_argument("--members", type=int, default=64)
    ap.add_argument("--max-frames", type=int, default=None,
                    help="frames per source in the sensitivity batch (default all)")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    preset = args.preset or ("quick" if args.small else "paper")
    repeats = args.repeats or (2 if args.small else 3)
    frames = args.ray_frames or (16 if args.small else 64)
    cfg = presets.apply_set(presets.preset(preset), "figures=false")
    cfg = presets.apply_set(cfg, "exports=false")
    dev = jax.devices()[0]
    out = {"device": dict(platform=jax.default_backend(),
                          kind=getattr(dev, "device_kind", dev.platform),
                          count=len(jax.devices()), jax=jax.__version__,
                          cpu_cores=os.cpu_count(),
                          policy=dataclasses.asdict(runtime.policy()))}
    res, out["preset"] = bench_preset(cfg, 1 if args.small else 2)
    out["ray_kernel"] = bench_rays(res, frames, repeats)
    out["carve"] = bench_carve(res, repeats)
    out["scoring"] = bench_scoring(res, repeats)
    out["sensitivity"] = bench_sensitivity(res, args.members, args.max_frames)
    preset_s = out["preset"]["second_s"] or out["preset"]["first_s"]
    out["targets"] = dict(
        TARGETS,
        met=dict(ray=out["ray_kernel"]["rays_per_s_all"] >= TARGETS["ray_rays_per_s"],
                 carve=out["carve"]["steps_per_s_all"] >= TARGETS["carve_steps_per_s"],
                 paper_preset=preset == "paper" and preset_s <= TARGETS["paper_preset_s"]))
    out["wall_s"] = round(time.perf_counter() - t_all, 1)
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    out["load_average"] = round(os.getloadavg()[0], 2)
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
