"""Benchmark scan-to-model registration (skylight_jax.localization.registration).

Registers 128 x 128 rover LIDAR scans of the small scene, each perturbed by a known rigid error
(0.5 m and 2 degrees about the sensor), against a reference built from true-mesh samples, and
prints a table: one scan per call, a Python loop over single calls (the peer), and one
vmapped call over the whole batch (chunked with lax.map), with the recovery errors.

    .venv/bin/python experiments/bench_registration.py [--scans 64] [--chunk 8] [--repeat 2]

Timings are wall clock after a warm-up (compile) call; say which machine they came from.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from skylight_jax.localization import registration
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import sensors


def _rot(rv):
    return np.asarray(registration.rotvec_to_matrix(jnp.asarray(rv, jnp.float32)), np.float64)


def make_batch(n_scans: int, seed: int = 0):
    """Rim poses looking across the pit, their scans, known perturbations and a reference."""
    scene = make_scene(SceneConfig.small())
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, n_scans)
    rad = rng.uniform(14.0, 20.0, n_scans)
    xy = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    pos = np.c_[xy, scene.terrain_height(xy) + 1.5]
    pan = np.degrees(ang + np.pi) + rng.uniform(-25, 25, n_scans)
    tilt = rng.uniform(-25, -12, n_scans)
    poses = sensors.make_pose(pos, pan, tilt)
    scans = sensors.scan_many(bvh, poses, sensors.ROVER_LIDAR)
    axes = rng.normal(size=(n_scans, 3))
    rotvecs = np.radians(2.0) * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    shifts = rng.normal(size=(n_scans, 3))
    shifts = 0.5 * shifts / np.linalg.norm(shifts, axis=1, keepdims=True)
    pts = np.asarray(scans.points, np.float64)
    pert = np.stack([(pts[i] - pos[i]) @ _rot(rotvecs[i]).T + pos[i] + shifts[i]
                     for i in range(n_scans)]).astype(np.float32)
    samples, _ = trimesh.sample.sample_surface(scene.mesh, 300_000, seed=seed)
    samples = samples[np.abs(samples[:, :2]).max(axis=1) < 50]
    t0 = time.perf_counter()
    ref = registration.build_reference(samples)
    jax.block_until_ready(ref)
    build_s = time.perf_counter() - t0
    return dict(ref=ref, points=pert, valid=np.asarray(scans.valid), origins=pos,
                rotvecs=rotvecs, shifts=shifts, build_s=build_s, n_ref=int(ref.points.shape[0]))


def errors(batch, out):
    """Sensor-origin position error (m) and rotation error (deg) of each corrected scan."""
    pos_err, ang_err = [], []
    for i in range(len(batch["shifts"])):
        rc = _rot(np.asarray(out.rotvec[i]))
        o = batch["origins"][i]
        pos_err.append(np.linalg.norm(rc @ (o + batch["shifts"][i]) + np.asarray(
            out.translation[i]) - o))
        total = rc @ _rot(batch["rotvecs"][i])
        ang_err.append(np.degrees(np.linalg.norm([total[2, 1] - total[1, 2],
                                                  total[0, 2] - total[2, 0],
                                                  total[1, 0] - total[0, 1]]) / 2))
    return np.array(pos_err), np.array(ang_err)


def _time(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.scans < 1 or args.chunk < 1 or args.repeat < 1:
        raise SystemExit("--scans, --chunk and --repeat must be >= 1")
    cfg = registration.RegistrationConfig()
    b = make_batch(args.scans, args.seed)
    ref, pts, valid = b["ref"], b["points"], b["valid"]
    print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}  "
          f"scan: {pts.shape[1]} rays (128 x 128), {cfg.max_points} used  "
          f"reference: {b['n_ref']} points, built in {b['build_s']:.2f} s")

    t0 = time.perf_counter()
    jax.block_until_ready(registration.register(ref, pts[0], valid[0], config=cfg))
    compile_one = time.perf_counter() - t0
    one = _time(lambda: registration.register(ref, pts[0], valid[0], config=cfg), args.repeat)

    def loop():
        return [registration.register(ref, pts[i], valid[i], config=cfg)
                for i in range(len(pts))]

    loop_s = _time(loop, 1)
    t0 = time.perf_counter()
    out = registration.register_many(ref, pts, valid, config=cfg, chunk_size=args.chunk)
    jax.block_until_ready(out)
    compile_many = time.perf_counter() - t0
    many = _time(lambda: registration.register_many(ref, pts, valid, config=cfg,
                                                    chunk_size=args.chunk), args.repeat)
    pe, ae = errors(b, out)
    m = len(pts)
    print()
    print("| method | calls | total s | s per scan |")
    print("|---|---|---|---|")
    print(f"| register (one scan, jit) | 1 | {one:.3f} | {one:.3f} |")
    print(f"| Python loop of register (peer) | {m} | {loop_s:.3f} | {loop_s / m:.3f} |")
    print(f"| register_many (vmap, chunk {args.chunk}) | 1 | {many:.3f} | {many / m:.3f} |")
    print(f"\ncompile: register {compile_one:.1f} s (incl. first run), register_many "
          f"{compile_many:.1f} s")
    print(f"recovery of 0.5 m + 2 deg over {m} scans: converged {int(np.sum(out.converged))}"
          f"/{m}; origin error median {np.median(pe) * 100:.2f} cm, p95 "
          f"{np.percentile(pe, 95) * 100:.2f} cm, max {pe.max() * 100:.2f} cm; rotation error "
          f"median {np.median(ae):.3f} deg, p95 {np.percentile(ae, 95):.3f} deg, max "
          f"{ae.max():.3f} deg; within 5 cm and 0.2 deg: {int(np.sum((pe < 0.05) & (ae < 0.2)))}"
          f"/{m}; outer iterations median {int(np.median(out.iterations))}")


if __name__ == "__main__":
    main()
