"""Benchmark: paper-scene build and ground-truth voxelization, with trimesh's voxelizer as peer.

Run: .venv/bin/python experiments/bench_scene.py [--undercut 15] [--skip-peer]

Prints the scene build time, the peak resident memory (resource.getrusage ru_maxrss), the
triangle count, and `voxelize_surface` times for the 100 m target at 0.5 m and 0.25 m. The
peer is trimesh's `voxelized` (subdivide-then-bin, a sampling method) on the same target
triangles, reported with its time and its agreement with the exact voxel set (voxels it
misses = holes, voxels it adds = not touched by the surface). Targets on a 2-core CPU:
build <= 30 s, ground truth at 0.5 m <= 10 s.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import trimesh

from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.voxels.truth import default_grid, voxelize_surface


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def target_submesh(scene, grid) -> trimesh.Trimesh:
    tri = scene.mesh.triangles
    lo, hi = grid.lower, grid.upper
    keep = np.all((tri.max(axis=1) >= lo) & (tri.min(axis=1) <= hi), axis=1)
    return trimesh.Trimesh(scene.mesh.vertices, scene.mesh.faces[keep], process=False)


def peer(sub: trimesh.Trimesh, grid, exact: np.ndarray):
    """trimesh's voxelizer on the grid's lattice; returns (seconds, missed, extra) counts."""
    s = grid.voxel_size
    # trimesh centres voxels on multiples of the pitch; shift so they land on our centres.
    shift = -(grid.lower + 0.5 * s)
    moved = sub.copy()
    moved.apply_translation(shift)
    t0 = time.perf_counter()
    vox = moved.voxelized(pitch=s)
    seconds = time.perf_counter() - t0
    pts = vox.points - shift
    ijk = grid.index(pts)
    ijk = ijk[grid.inside(ijk)]
    theirs = np.zeros(grid.shape, dtype=bool)
    theirs[tuple(ijk.T)] = True
    return seconds, int((exact & ~theirs).sum()), int((theirs & ~exact).sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--undercut", type=float, default=0.0, help="pit_undercut, metres")
    ap.add_argument("--skip-peer", action="store_true", help="do not run trimesh's voxelizer")
    args = ap.parse_args(argv)

    cfg = SceneConfig(pit_undercut=args.undercut)
    t0 = time.perf_counter()
    scene = make_scene(cfg)
    build_s = time.perf_counter() - t0
    mem_build = peak_mb()
    parts = scene.mesh.metadata["skylight_jax"]["parts"]
    print(f"paper scene (terrain {cfg.terrain_size:g} m at {cfg.lattice_spacing:g} m, "
          f"pit r={cfg.pit_radius:g} d={cfg.pit_depth:g} undercut={cfg.pit_undercut:g})")
    print(f"  build            {build_s:8.2f} s   (target <= 30 s)")
    print(f"  peak RSS         {mem_build:8.0f} MiB")
    print(f"  triangles        {len(scene.mesh.faces):8d}   "
          + ", ".join(f"{k} {v}" for k, v in parts.items()))
    print(f"  vertices         {len(scene.mesh.vertices):8d}")
    print(f"  craters / rocks  {len(scene.craters):8d} / {len(scene.rocks)}")

    results = []
    for vs in (0.5, 0.25):
        grid = default_grid(scene, vs)
        t0 = time.perf_counter()
        truth = voxelize_surface(scene.mesh, grid)
        results.append((vs, grid, truth, time.perf_counter() - t0))
    mem_truth = peak_mb()
    print()
    print(f"{'voxel':>6} {'grid':>16} {'filled':>9} {'exact s':>8} {'peer s':>8} "
          f"{'peer holes':>10} {'peer extra':>10}")
    for vs, grid, truth, exact_s in results:
        if args.skip_peer:
            peer_s, missed, extra = float("nan"), -1, -1
        else:
            peer_s, missed, extra = peer(target_submesh(scene, grid), grid, truth)
        shape = "x".join(str(n) for n in grid.shape)
        print(f"{vs:6.2f} {shape:>16} {int(truth.sum()):9d} {exact_s:8.2f} {peer_s:8.2f} "
              f"{missed:10d} {extra:10d}")
    print(f"\npeak RSS after the exact voxelizations: {mem_truth:.0f} MiB; "
          f"after the peer: {peak_mb():.0f} MiB (target <= 10 s for the 0.5 m ground truth)")


if __name__ == "__main__":
    main()
