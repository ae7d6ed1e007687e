"""Benchmark: shadow maps of the paper-scale target area for a batch of low suns.

The `paper` preset's scene, its ground-truth voxels at 0.5 m (the model; running the
scenarios is not needed to time the kernel: every voxel is known, so the walk is the longest
a model can give, up to its first OCCUPIED voxel), the 200 x 200 = 40,000 surface cells of
the 100 m target area, and 64 suns at 1-15 deg elevation around the compass:

* model: `illumination.model_shadow_map` (the voxel traversal kernel, one call, all suns);
  the first call includes the compile, timed apart;
* truth: `illumination.truth_shadow_map` through `caster.cast_rays` with backend "auto"
  (Embree on the CPU when installed), the same rays, in the same run.

Also printed: the mismatch of the ground-truth voxels against the truth (clipped to the grid)
per elevation band, and the peak RSS (resource.getrusage). ``--quick``: 8 suns.

Usage: JAX_PLATFORMS=cpu .venv/bin/python experiments/bench_shadows.py [--quick]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from skylight_jax.experiment import presets
from skylight_jax.raycast.bvh import build_bvh


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 suns instead of 64")
    ap.add_argument("--suns", type=int, default=None, help="number of suns (default 64)")
    ap.add_argument("--offset", type=float, default=0.5,
                    help="height of the cells' points above the surface, metres")
    ap.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
    args = ap.parse_args()
    m = args.suns or (8 if args.quick else 64)

    import jax

    from skylight_jax.raycast import caster
    from skylight_jax.scene.generate import make_scene
    from skylight_jax.terrain import hazards, illumination
    from skylight_jax.voxels import truth

    t0 = time.perf_counter()
    cfg = presets.preset("paper")
    scene = make_scene(cfg.scene)
    grid, gt = truth.ground_truth(scene, voxel_size=0.5)
    frame = hazards.MapFrame.from_grid(grid)
    height, _ = hazards.surface_from_scene(scene, frame)
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    pts = illumination.cell_points(height, frame, args.offset)
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    el = np.linspace(1.0, 15.0, m)
    az = rng.uniform(0.0, 360.0, m)
    suns = illumination.sun_direction(az, el)
    print(f"backend {jax.default_backend()}, devices {jax.local_device_count()}; scene "
          f"{scene.mesh.faces.shape[0]} triangles, grid {grid.shape}, {pts.shape[0]} cells, "
          f"{m} suns ({m * pts.shape[0]:,} rays); setup {setup:.1f} s")

    t = time.perf_counter()
    model_map = illumination.model_shadow_map(gt, grid, pts, suns, offset=args.offset)
    first = time.perf_counter() - t
    model_s = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        model_map = illumination.model_shadow_map(gt, grid, pts, suns, offset=args.offset)
        model_s.append(time.perf_counter() - t)

    backend = caster.resolve_backend("auto")
    truth_s = []
    for _ in range(1 + args.repeats):
        t = time.perf_counter()
        truth_map = illumination.truth_shadow_map(bvh, pts, suns, within=grid, backend="auto")
        truth_s.append(time.perf_counter() - t)

    print()
    print("| what | first call, s | best of later calls, s | rays / s |")
    print("|---|---|---|---|")
    n_rays = m * pts.shape[0]
    print(f"| model: voxel traversal (ground-truth voxels), one call | {first:.2f} | "
          f"{min(model_s):.2f} | {n_rays / min(model_s):,.0f} |")
    print(f"| truth: cast_rays backend auto ({backend}), within the grid | {truth_s[0]:.2f} | "
          f"{min(truth_s[1:]):.2f} | {n_rays / min(truth_s[1:]):,.0f} |")
    print(f"\npeak RSS {_rss_mb():.0f} MB")

    met = illumination.shadow_metrics(model_map, truth_map)
    print(f"\nground-truth voxels vs truth (offset {args.offset} m):")
    print("| sun elevation, deg | suns | truth shadow share | mismatch | false-lit rate | "
          "false-shadow rate |")
    print("|---|---|---|---|---|---|")
    for lo, hi in ((1, 3), (3, 6), (6, 10), (10, 15.01)):
        sel = (el >= lo) & (el < hi)
        if not sel.any():
            continue
        print(f"| {lo}-{min(hi, 15):g} | {int(sel.sum())} | "
              f"{np.mean(1 - met['truth_lit_share'][sel]):.3f} | "
              f"{np.mean(1 - met['accuracy'][sel]):.3f} | "
              f"{np.nanmean(met['false_lit_rate'][sel]):.3f} | "
              f"{np.nanmean(met['false_shadow_rate'][sel]):.3f} |")


if __name__ == "__main__":
    main()
