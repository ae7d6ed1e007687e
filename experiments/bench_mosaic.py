"""Benchmark: Fig. 4's mosaic by our features pipeline vs OpenCV's cv2.Stitcher (SCANS mode).

The same frames (the first pit-raster cycle of the paper preset's descent, rendered by
`sensing.camera`) are stitched by `localization.features` (SIFT, RANSAC homographies on a
spanning tree of overlapping pairs) and by ``cv2.Stitcher_create(cv2.Stitcher_SCANS)``.
Prints both: time, frames placed, canvas size, and for ours the per-pair error against the
true plane homographies (the Stitcher exposes no per-pair homography to score).

    .venv/bin/python experiments/bench_mosaic.py [--resolution 384] [--out DIR]
"""

from __future__ import annotations

import argparse
import pathlib
import time

import cv2
import numpy as np

from skylight_jax.localization import features
from skylight_jax.missions import trajectories
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import camera, sensors
from skylight_jax.terrain import illumination


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=camera.CameraConfig().resolution)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    scene = make_scene(SceneConfig())
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    mission = trajectories.lander_flyover(scene, trajectories.LanderConfig())
    aims = np.asarray(mission.aims)[:, :2]
    on = np.hypot(*aims.T) < 60.0
    first = next(k for k in range(len(on) - 8) if on[k:k + 9].all())
    idx = list(range(first, first + 9))
    poses = sensors.Pose(*(np.asarray(x)[idx] for x in mission.poses))
    cam = camera.CameraConfig(resolution=args.resolution)
    frames = camera.render_frames(bvh, camera.make_surface(scene, bvh), poses, cam,
                                  illumination.sun_direction(180.0, 30.0))
    K = camera.intrinsics(cam.fov_deg, cam.spec.shape)

    t0 = time.perf_counter()
    feats = [features.detect(img) for img in frames.image]
    Hs, pairs = features.chain_homographies(feats, K, cam.spec.shape, poses, frames.depth,
                                            list(range(9)), 4)
    ours, _ = features.mosaic(list(frames.image), Hs)
    t_ours = time.perf_counter() - t0

    t0 = time.perf_counter()
    stitcher = cv2.Stitcher_create(cv2.Stitcher_SCANS)
    status, theirs = stitcher.stitch([cv2.cvtColor(i, cv2.COLOR_GRAY2BGR) for i in frames.image])
    t_cv = time.perf_counter() - t0
    ok = status == cv2.Stitcher_OK
    placed_cv = len(stitcher.component()) if ok else 0

    good = [p for _, _, p in pairs if p.H is not None]
    print(f"frames {idx}, {cam.resolution} px")
    print("| method | time s | frames placed | canvas | pair reproj px (median) | "
          "pair corner px vs true H (median / max) |")
    print("|---|---|---|---|---|---|")
    print(f"| ours (SIFT + RANSAC tree) | {t_ours:.2f} | {sum(h is not None for h in Hs)}/9 | "
          f"{ours.shape[1]}x{ours.shape[0]} | "
          f"{np.median([p.reproj_px for p in good]):.2f} | "
          f"{np.median([p.corner_px for p in good]):.2f} / "
          f"{np.max([p.corner_px for p in good]):.2f} |")
    shape = f"{theirs.shape[1]}x{theirs.shape[0]}" if ok else f"failed (status {status})"
    print(f"| cv2.Stitcher SCANS | {t_cv:.2f} | {placed_cv}/9 | {shape} | - | - |")
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out / "mosaic_ours.png"), ours)
        if ok:
            cv2.imwrite(str(out / "mosaic_stitcher.png"), theirs)


if __name__ == "__main__":
    main()
