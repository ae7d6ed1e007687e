"""Device benchmark: every ray caster, carving and (optionally) the paper preset on whatever JAX
runs on, in one JSON object.

    .venv/bin/python experiments/bench_device.py --out device.json           # paper scene
    .venv/bin/python experiments/bench_device.py --small --out cpu.json      # quick scene, CPU
    .venv/bin/python experiments/bench_device.py --run-preset --out X.json   # + preset wall time
    JAX_PLATFORMS=cuda .venv/bin/python experiments/bench_device.py --out gpu.json

Without ``--run-preset`` it takes a minute or two: it builds the preset's scene, ground truth
and BVH, casts frames of the naive rover's coverage path (the planned poses) and carves them,
without running the experiment's stages. Keys of the JSON object:

- ``device``: platform, device kind and count, JAX / Warp / embreex versions, CPU cores,
  load average at the start, the execution policy (`runtime.policy()`);
- ``scene``: the preset, faces, voxels, BVH build seconds;
- ``rays``: per backend that can run here (``jax`` on one and on all devices, ``warp`` on
  the default device where warp-lang is installed, ``embree`` on the CPU where embreex is),
  rays/s (best of ``--repeats`` after a warm-up call on the same shapes) and the share of rays
  whose hit triangle equals the JAX kernel's; a backend that cannot run says why;
- ``carve``: voxel steps/s of `traversal.carve` on those rays (steps counted by the traversal
  itself: voxels visited inside the grid up to the first OCCUPIED one), one and all devices;
- ``preset`` (``--run-preset``): wall seconds of `runner.run` at the preset, first run
  (compiles) and second, the in-run stage timings and the coverages; then ``scoring`` (views/s
  of `score_views` on the lander model) and ``sensitivity`` (a ``--members`` batch);
- ``targets``: the GPU targets of issue 12 and whether this run met them (meaningful on an
  accelerator only);
- ``wall_s``, ``peak_rss_mb`` and ``load_average`` (at the end) of the whole command.

On a CPU the host cores are JAX devices (`runtime.use_host_cores`, as the CLI does). Timings
on a machine shared with other work are upper bounds: the load averages say how shared.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.metadata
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
from skylight_jax.core.errors import ConfigError  # noqa: E402
from skylight_jax.experiment import presets, runner  # noqa: E402
from skylight_jax.missions import trajectories  # noqa: E402
from skylight_jax.planning.candidates import candidate_poses  # noqa: E402
from skylight_jax.planning.scoring import score_views, scoring_spec  # noqa: E402
from skylight_jax.raycast import caster  # noqa: E402
from skylight_jax.raycast.bvh import LazyBvh  # noqa: E402
from skylight_jax.scene.generate import make_scene  # noqa: E402
from skylight_jax.sensing import sensors  # noqa: E402
from skylight_jax.studies import sensitivity  # noqa: E402
from skylight_jax.voxels import traversal, truth  # noqa: E402

TARGETS = {"ray_rays_per_s": 2e8, "carve_steps_per_s": 2e9, "paper_preset_s": 60.0}


def _best(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile on these shapes
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _version(dist: str):
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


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


def rover_rays(scene, cfg, frames: int):
    """(origins, directions) (n, 3) float32 of `frames` frames spread along the naive rover's
    planned coverage path, and the number of frames."""
    scfg = cfg.scenario
    start = trajectories.lander_flyover(scene, scfg.lander).landing_site[:2]
    poses = trajectories.naive_rover_path(scene, scfg.rover_lidar, start, scfg.rover).poses
    m = int(np.shape(poses.pan)[0])
    sel = np.unique(np.linspace(0, m - 1, min(frames, m)).round().astype(int))
    sub = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[sel], poses)
    d = jax.vmap(sensors.ray_directions, in_axes=(0, None))(sub, scfg.rover_lidar)
    o = jnp.broadcast_to(sub.position[:, None, :], d.shape)
    return (np.asarray(o, np.float32).reshape(-1, 3), np.asarray(d, np.float32).reshape(-1, 3),
            len(sel))


def bench_rays(bvh, o, d, max_range: float, repeats: int):
    """rays/s of each backend that can run here, and its agreement with the JAX kernel."""
    out = {}
    ref = None
    runs = [("jax_1dev", "jax", 1), ("jax_all", "jax", None), ("warp", "warp", None),
            ("embree", "embree", None)]
    for name, backend, dev in runs:
        try:
            caster.resolve_backend(backend)
        except ConfigError as e:
            out[name] = dict(skipped=str(e))
            continue
        kw = dict(backend=backend, devices=dev) if backend == "jax" else dict(backend=backend)
        # Embree runs on the host: on an accelerator machine its program goes to the CPU.
        host = backend == "embree" and jax.default_backend() != "cpu"
        place = jax.default_device(jax.devices("cpu")[0]) if host else contextlib.nullcontext()
        with place:
            t0 = time.perf_counter()
            hits = caster.cast_rays(bvh, o, d, max_range, **kw)
            jax.block_until_ready(hits)
            first = time.perf_counter() - t0
            t = _best(lambda kw=kw: caster.cast_rays(bvh, o, d, max_range, **kw).t, repeats)
        tri = np.asarray(hits.triangle)
        if ref is None:
            ref = tri
        out[name] = dict(on="host CPU" if host else jax.default_backend(),
                         first_call_s=round(first, 3), s=round(t, 4),
                         rays_per_s=round(len(o) / t),
                         same_triangle_as_jax=round(float(np.mean(tri == ref)), 6))
        out["_hits"] = hits  # the last backend's hits (all equal the kernel's but for ties)
    return out


def bench_carve(grid, o, hits, repeats: int):
    p = np.asarray(hits.point, np.float32)
    v = np.asarray(hits.triangle) >= 0
    steps = carve_steps(grid, o, p, v)
    out = dict(rays=len(o), steps=steps)
    for name, dev in (("1dev", 1), ("all", None)):
        t = _best(lambda dev=dev: traversal.carve(grid, o, p, valid=v, devices=dev), repeats)
        out[f"s_{name}"] = round(t, 4)
        out[f"steps_per_s_{name}"] = round(steps / t)
    return out


def bench_preset(cfg, runs: int):
    walls, res = [], None
    for _ in range(runs):
        t = time.perf_counter()
        res = runner.run(cfg, progress=False)
        walls.append(time.perf_counter() - t)
    cov = {k: round(v["coverage"], 4) for k, v in res.scenarios.items()}
    stages = {k: round(v, 2) for k, v in res.summary["timings_s"].items()
              if isinstance(v, int | float)}
    return res, dict(name=cfg.name, backend=caster.resolve_backend(cfg.backend),
                     first_s=round(walls[0], 2),
                     second_s=round(walls[-1], 2) if runs > 1 else None,
                     timings_s=stages, coverage=cov)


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
    ap.add_argument("--out", default=None, help="write the JSON object here (default stdout)")
    ap.add_argument("--small", action="store_true",
                    help="the quick preset's scene, fewer frames and repeats (a CPU)")
    ap.add_argument("--preset", default=None, help="preset name (default: paper; --small: quick)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None,
                    help="rover frames cast and carved (default 64; --small 16)")
    ap.add_argument("--run-preset", action="store_true",
                    help="also run the preset end to end (twice; minutes), then scoring and a "
                         "sensitivity batch on its results")
    ap.add_argument("--members", type=int, default=64)
    ap.add_argument("--max-frames", type=int, default=None,
                    help="frames per source in the sensitivity batch (default all)")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    preset = args.preset or ("quick" if args.small else "paper")
    repeats = args.repeats or (2 if args.small else 3)
    frames = args.frames or (16 if args.small else 64)
    cfg = presets.apply_set(presets.preset(preset), "figures=false")
    cfg = presets.apply_set(cfg, "exports=false")
    dev = jax.devices()[0]
    out = {"device": dict(platform=jax.default_backend(),
                          kind=getattr(dev, "device_kind", dev.platform),
                          count=len(jax.devices()), jax=jax.__version__,
                          warp=_version("warp-lang"), embreex=_version("embreex"),
                          cpu_cores=os.cpu_count(), load_average=round(os.getloadavg()[0], 2),
                          policy=dataclasses.asdict(runtime.policy()))}

    scene = make_scene(cfg.scene)
    grid, _ = truth.ground_truth(scene, voxel_size=cfg.voxel_size)
    bvh = LazyBvh(scene.mesh.vertices, scene.mesh.faces)
    bvh.get()
    o, d, n_frames = rover_rays(scene, cfg, frames)
    out["scene"] = dict(preset=preset, faces=int(bvh.n_faces), voxels=int(np.prod(grid.shape)),
                        bvh_build_s=round(bvh.build_s, 2), frames=n_frames, rays=len(o))
    rays = bench_rays(bvh, o, d, float(cfg.rover_lidar.max_range), repeats)
    hits = rays.pop("_hits")
    out["rays"] = rays
    out["carve"] = bench_carve(grid, o, hits, repeats)

    preset_s = None
    if args.run_preset:
        res, out["preset"] = bench_preset(cfg, 2)
        preset_s = out["preset"]["second_s"]
        out["scoring"] = bench_scoring(res, repeats)
        out["sensitivity"] = bench_sensitivity(res, args.members, args.max_frames)
    fastest = max((r.get("rays_per_s", 0) for r in rays.values()), default=0)
    out["targets"] = dict(
        TARGETS,
        met=dict(ray=fastest >= TARGETS["ray_rays_per_s"],
                 carve=out["carve"]["steps_per_s_all"] >= TARGETS["carve_steps_per_s"],
                 paper_preset=(None if preset_s is None else
                               preset == "paper" and preset_s <= TARGETS["paper_preset_s"])))
    out["wall_s"] = round(time.perf_counter() - t_all, 1)
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    out["load_average"] = round(os.getloadavg()[0], 2)
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text + "\n")


if __name__ == "__main__":
    main()
