"""The lander camera along the descent: Fig. 4's mosaic and the trajectory from the images.

Paper section 4.3 and Fig. 4 (beyond it: the poses are estimated, and scored against truth).
At paper scale (the 600 m scene, the paper preset's lander trajectory, the 15 deg camera
co-located with the 128 x 128 flash LIDAR and pointed with it):

1. Render the camera's frames (`sensing.camera`: procedural albedo, lunar-Lambert, 8 bits)
   and the LIDAR's range images.
2. Fig. 4: SIFT (or ORB) features of the last raster cycle over the pit, RANSAC homographies
   on a spanning tree of overlapping pairs, stitched into one mosaic; per pair: matches,
   inliers, reprojection error and the corner error against the true plane homography.
3. The trajectory: PnP on LIDAR-backed features, chained from a terrain-relative-navigation
   fix at frame 0 (residual `--anchor-m`, `--anchor-deg`), optionally with a landing-point
   fix (`--landing-m`); per-frame position and attitude error, drift per 100 m flown.

Writes fig4_lander_mosaic.png, lander_trajectory_error.png and lander_camera.json into --out
and prints the tables.

    .venv/bin/python experiments/lander_camera.py --out runs/lander-camera [--detector orb]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from skylight_jax.experiment.localized import anchor_fix, mosaic_frames, pose_at  # noqa: E402
from skylight_jax.localization import features  # noqa: E402
from skylight_jax.missions import trajectories  # noqa: E402
from skylight_jax.raycast.bvh import build_bvh  # noqa: E402
from skylight_jax.scene.generate import SceneConfig, make_scene  # noqa: E402
from skylight_jax.sensing import camera, sensors  # noqa: E402
from skylight_jax.terrain import illumination  # noqa: E402

# Assumptions (the paper gives neither): the sun 30 deg up in the south (the lander flies
# east, so the sun is to its right); the TRN fix at frame 0 is good to 0.5 m and 0.02 deg
# (the paper's 30 m is how closely the lander follows its intended trajectory, not how well
# it knows its pose).
SUN_AZIMUTH_DEG, SUN_ELEVATION_DEG = 180.0, 30.0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--detector", default="sift", choices=features.DETECTORS)
    ap.add_argument("--resolution", type=int, default=camera.CameraConfig().resolution)
    ap.add_argument("--anchor-m", type=float, default=0.5)
    ap.add_argument("--anchor-deg", type=float, default=0.02)
    ap.add_argument("--landing-m", type=float, default=None,
                    help="residual of a landing-point fix, metres (default: no fix)")
    ap.add_argument("--depth", default="lidar", choices=("lidar", "camera"),
                    help="PnP depths: the 128 x 128 LIDAR's ranges, or the ray-cast depth of "
                    "every camera pixel (an ideal co-registered depth)")
    ap.add_argument("--scene-size", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t = {}

    t0 = time.perf_counter()
    scene = make_scene(SceneConfig(terrain_size=args.scene_size))
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    surface = camera.make_surface(scene, bvh)
    mission = trajectories.lander_flyover(scene, trajectories.LanderConfig())
    t["scene_bvh_albedo_s"] = time.perf_counter() - t0
    cam = camera.CameraConfig(resolution=args.resolution)
    sun = illumination.sun_direction(SUN_AZIMUTH_DEG, SUN_ELEVATION_DEG)
    poses = mission.poses
    m = int(np.shape(poses.position)[0])

    t0 = time.perf_counter()
    frames = camera.render_frames(bvh, surface, poses, cam, sun)
    t["render_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scan = sensors.scan_many(bvh, poses, sensors.LANDER_LIDAR)
    lidar_res = sensors.LANDER_LIDAR.shape
    ranges = np.asarray(scan.range).reshape(m, *lidar_res)
    t["lidar_s"] = time.perf_counter() - t0

    fcfg = features.FeatureConfig(detector=args.detector)
    t0 = time.perf_counter()
    feats = [features.detect(img, fcfg) for img in frames.image]
    t["features_s"] = time.perf_counter() - t0
    K = camera.intrinsics(cam.fov_deg, cam.spec.shape)
    shape = cam.spec.shape

    # Fig. 4: the mosaic of the last raster cycle over the pit.
    t0 = time.perf_counter()
    mf = mosaic_frames(mission.aims, scene.pit_center, 60.0)
    root = mf[len(mf) // 2]
    Hs, pairs = features.chain_homographies(feats, K, shape, poses, frames.depth, mf, root,
                                            fcfg)
    canvas, count = features.mosaic([frames.image[i] for i in mf], Hs)
    t["mosaic_s"] = time.perf_counter() - t0
    plt.imsave(out / "fig4_lander_mosaic.png", canvas, cmap="gray", vmin=0, vmax=255)

    # The trajectory.
    t0 = time.perf_counter()
    anchor = anchor_fix(pose_at(poses, 0), args.anchor_m, args.anchor_deg, args.seed)
    fix = None
    if args.landing_m is not None:
        rng = np.random.default_rng(args.seed + 1)
        d = rng.normal(size=3)
        fix = np.asarray(poses.position, np.float64)[-1] + args.landing_m * d / np.linalg.norm(d)
    depth = ranges if args.depth == "lidar" else frames.depth
    track = features.track_descent(frames.image, depth, poses, anchor, fcfg,
                                   fov_deg=cam.fov_deg, landing_fix=fix, features=feats)
    t["poses_s"] = time.perf_counter() - t0
    err = features.pose_errors(track, poses)
    t["camera_path_s"] = t["render_s"] + t["lidar_s"] + t["features_s"] + t["poses_s"]

    # Per tracked pair: the homography of (reference -> frame) against its truth.
    track_pairs = []
    for k in range(1, m):
        j = int(track.reference[k])
        if j >= 0:
            st = features.pair_stats(feats[j], feats[k], fcfg, K, pose_at(poses, j),
                                     pose_at(poses, k), frames.depth[j], shape)
            track_pairs.append((j, k, st))
    consecutive = [features.overlap(K, shape, pose_at(poses, k), frames.depth[k],
                                    pose_at(poses, k + 1)) for k in range(m - 1)]

    path = err["path_m"]
    drift = (err["position_m"][-1] - err["position_m"][0]) / max(path[-1], 1e-9) * 100.0
    slope = float(np.polyfit(path, err["position_m"], 1)[0] * 100.0)
    status = [features.STATUS[s] for s in track.status]
    reasons = [features.REASONS[r] for r in track.reason]
    summary = {
        "frames": m, "resolution": cam.resolution, "detector": args.detector,
        "depth": args.depth,
        "sun_deg": [SUN_AZIMUTH_DEG, SUN_ELEVATION_DEG],
        "anchor": {"position_m": args.anchor_m, "attitude_deg": args.anchor_deg,
                   "landing_fix_m": args.landing_m},
        "timings_s": {k: round(v, 2) for k, v in t.items()},
        "mosaic": {"frames": mf, "root": root, "placed": int(sum(h is not None for h in Hs)),
                   "pairs": [dict(i=i, j=j, matches=s.matches, inliers=s.inliers,
                                  reproj_px=s.reproj_px, corner_px=s.corner_px)
                             for i, j, s in pairs]},
        "track_pairs": [dict(ref=j, frame=k, matches=s.matches, inliers=s.inliers,
                             reproj_px=s.reproj_px, corner_px=s.corner_px)
                        for j, k, s in track_pairs],
        "consecutive_overlap": consecutive,
        "trajectory": {
            "status": status, "reason": reasons, "reference": track.reference.tolist(),
            "features": track.features.tolist(), "pnp_inliers": track.inliers.tolist(),
            "pnp_reproj_px": [None if not np.isfinite(v) else float(v)
                              for v in track.reproj_px],
            "position_error_m": err["position_m"].tolist(),
            "attitude_error_deg": err["attitude_deg"].tolist(), "path_m": path.tolist(),
            "final_position_error_m": float(err["position_m"][-1]),
            "final_attitude_error_deg": float(err["attitude_deg"][-1]),
            "max_position_error_m": float(err["position_m"].max()),
            "max_attitude_error_deg": float(err["attitude_deg"].max()),
            "drift_m_per_100m": float(drift), "drift_slope_m_per_100m": slope,
            "fallbacks": int(sum(s == "dead_reckoning" for s in status)),
        },
    }
    (out / "lander_camera.json").write_text(json.dumps(summary, indent=1))

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(path, err["position_m"], "o-", ms=3)
    fb = np.asarray([s == "dead_reckoning" for s in status])
    ax[0].plot(path[fb], err["position_m"][fb], "rx", label="dead reckoning")
    ax[0].set_ylabel("position error, m")
    ax[0].legend(loc="upper left")
    ax[1].plot(path, err["attitude_deg"], "o-", ms=3)
    ax[1].set_ylabel("attitude error, deg")
    ax[1].set_xlabel("distance flown, m")
    fig.suptitle(f"Lander trajectory from its images ({args.detector}, {cam.resolution} px)")
    fig.tight_layout()
    fig.savefig(out / "lander_trajectory_error.png", dpi=120)
    plt.close(fig)
    _print(summary)
    return summary


def _stats(rows, key):
    v = np.array([r[key] for r in rows], float)
    f = v[np.isfinite(v)]
    return (f"median {np.median(f):.2f}, max {np.max(f):.2f} ({len(f)}/{len(v)} finite)"
            if len(f) else "none")


def _print(s):
    print(f"frames {s['frames']}, {s['resolution']} px, {s['detector']}, {s['depth']} depth; "
          f"anchor {s['anchor']}; timings "
          f"{s['timings_s']}")
    mo = s["mosaic"]
    print(f"\nFig. 4 mosaic: frames {mo['frames']} into frame {mo['root']}, placed "
          f"{mo['placed']}/{len(mo['frames'])}")
    print("| pair | matches | inliers | reproj px (median) | corner px vs true H |")
    print("|---|---|---|---|---|")
    for p in mo["pairs"]:
        print(f"| {p['i']}->{p['j']} | {p['matches']} | {p['inliers']} | "
              f"{p['reproj_px']:.2f} | {p['corner_px']:.2f} |")
    tp = s["track_pairs"]
    print(f"\nTracking pairs ({len(tp)}): matches {_stats(tp, 'matches')}; inliers "
          f"{_stats(tp, 'inliers')}; reproj px {_stats(tp, 'reproj_px')}; corner px "
          f"{_stats(tp, 'corner_px')}")
    co = np.asarray(s["consecutive_overlap"])
    print(f"consecutive frames that overlap (> 10 %): {(co > 0.1).sum()}/{len(co)}")
    tr = s["trajectory"]
    print("\n| frame | path m | status | ref | inliers | reproj px | pos err m | att err deg |")
    print("|---|---|---|---|---|---|---|---|")
    for k in range(s["frames"]):
        rp = tr["pnp_reproj_px"][k]
        st = tr["status"][k] + (f" ({tr['reason'][k]})" if tr["reason"][k] else "")
        print(f"| {k} | {tr['path_m'][k]:.0f} | {st} | {tr['reference'][k]} | "
              f"{tr['pnp_inliers'][k]} | {'-' if rp is None else f'{rp:.2f}'} | "
              f"{tr['position_error_m'][k]:.3f} | {tr['attitude_error_deg'][k]:.4f} |")
    print(f"\nfinal position error {tr['final_position_error_m']:.3f} m (max "
          f"{tr['max_position_error_m']:.3f}), final attitude error "
          f"{tr['final_attitude_error_deg']:.4f} deg (max {tr['max_attitude_error_deg']:.4f});"
          f" drift {tr['drift_m_per_100m']:.3f} m per 100 m (slope "
          f"{tr['drift_slope_m_per_100m']:.3f}); fallbacks {tr['fallbacks']}")


if __name__ == "__main__":
    main()
