"""Benchmark: how well a far-field DEM's horizon mask restores the shadows cast from beyond the
target area, against the DEM's posting (issue 22, item 4).

The `polar` preset's scene (an 80 m crater's raised rim in a 600 m terrain square, a 120 m
target box), its 240 x 240 = 57,600 surface cells (points 1 m up), suns at the given
elevations from 8 azimuths. The peer is the whole-scene truth (`truth_shadow_map` against the
whole mesh); the near field alone is the box-only truth (occluders inside the grid's box);
for each posting the box-only truth plus the horizon mask of the DEM beyond the box
(`horizon.horizon_mask`, 8 sectors at the sun azimuths) is scored against the peer: lit share,
false light (lit in the map, shadow in truth) and false shadow, each as a share of the cells,
with the time of the mask (compile included on the first posting).

Usage: JAX_PLATFORMS=cpu .venv/bin/python experiments/bench_far_field.py [--postings 5 2 1]
    [--elevations 0.5 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from skylight_jax.experiment import presets
from skylight_jax.raycast.bvh import LazyBvh
from skylight_jax.scene.generate import make_scene
from skylight_jax.terrain import hazards, horizon, illumination
from skylight_jax.voxels import truth


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--postings", type=float, nargs="+", default=[5.0, 2.0, 1.0])
    ap.add_argument("--elevations", type=float, nargs="+", default=[0.5, 1.0])
    args = ap.parse_args()
    cfg = presets.preset("polar")
    scene = make_scene(cfg.scene)
    grid, _ = truth.ground_truth(scene, voxel_size=cfg.voxel_size)
    bvh = LazyBvh(scene.mesh.vertices, scene.mesh.faces)
    frame = hazards.MapFrame.from_grid(grid)
    height, _ = hazards.surface_from_scene(scene, frame)
    pts = illumination.cell_points(height, frame, cfg.shadows.offset_m)
    el = np.asarray(args.elevations)
    az = 45.0 * np.arange(8)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    suns = illumination.sun_direction(aa.ravel(), ee.ravel())
    t0 = time.perf_counter()
    whole = illumination.truth_shadow_map(bvh, pts, suns)
    box = illumination.truth_shadow_map(bvh, pts, suns, within=grid)
    t_truth = time.perf_counter() - t0

    def per_el(mask):
        return 100 * mask.reshape(len(el), len(az), -1).mean(axis=(1, 2))

    print(f"polar: {pts.shape[0]} cells, suns at {el.tolist()} deg x 8 azimuths; truths "
          f"(both, one cast each) {t_truth:.1f} s")
    print("| map | " + " | ".join(f"lit {e:g} deg | false lit | false shadow" for e in el)
          + " | mask s |")
    print("|---|" + "---|---|---|" * len(el) + "---|")

    def row(label, m, secs="-"):
        cols = []
        for a, b, c in zip(per_el(m == 1), per_el((m == 1) & (whole == 0)),
                           per_el((m == 0) & (whole == 1)), strict=True):
            cols += [f"{a:.1f}%", f"{b:.2f}", f"{c:.3f}"]
        print(f"| {label} | " + " | ".join(cols) + f" | {secs} |")

    row("truth, whole scene (peer)", whole)
    row("truth, box only", box)
    near = (grid.lower[:2], grid.upper[:2])
    for post in args.postings:
        t0 = time.perf_counter()
        dem = horizon.far_field_dem(scene, post)
        mask = horizon.horizon_mask(dem, pts, 8, exclude=near)
        secs = time.perf_counter() - t0
        row(f"box + far field, {post:g} m DEM", illumination.with_horizon(box,
                                                                          mask.shadowed(suns)),
            f"{secs:.1f}")


if __name__ == "__main__":
    main()
