"""Study: coverage and accuracy against odometry drift, naive vs informed, with and without
registration to the lander model (beyond the paper; its section 7 names this future work).

Stages (the small scene and `ScenarioConfig.small()` settings, so it runs in minutes on a CPU):

1. The three scenarios with perfect poses (`scenarios.run_all`): the lander flyover, the naive
   rover path, the informed rover path. Their true scans are kept.
2. A registration reference from the lander's LIDAR returns (the lander is assumed localized).
3. For each drift rate and seed: the rover frames are placed with dead-reckoned poses
   (`noise.drift_scans`: a random walk per metre travelled in position, sigma m/sqrt(m), and
   in heading, the same number in deg/sqrt(m)); models are carved from the drifted frames
   (no registration) and from the frames corrected by `registration.register_sequence`
   against the lander reference. The informed models include the lander scans; the naive
   model is rover-only as in the paper, but its registration also uses the lander reference.
4. Metrics per model: coverage (paper section 4.1), `accuracy.false_occupied_rate`, surface
   error of (a random subset of) the rover returns against the true mesh, and pose errors of
   the frames along the traverse.

Writes ``localization.md`` (a table), ``localization.json`` and ``localization.png`` into --out.

    .venv/bin/python experiments/localization.py --out runs/localization [--drifts 0 0.02 0.05]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import numpy as np

from skylight_jax.experiment import scenarios
from skylight_jax.experiment.localized import frame_distances
from skylight_jax.localization import accuracy, registration
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import noise
from skylight_jax.voxels import traversal
from skylight_jax.voxels.truth import default_grid, voxelize_surface

DEFAULT_DRIFTS = (0.0, 0.01, 0.02, 0.05, 0.1)


def _rover_frames(result: scenarios.ScenarioResult, n_rover: int, n_lander: int):
    """Split a result's rays: rover frames (m, n_rover, ...) and the lander rays (flat).

    Frames are stored in pose order, lander frames (source 0) first (scenarios contract)."""
    origins, points, valid = result.scans
    source = np.asarray(result.source)
    n_l = int(np.sum(source == 0)) * n_lander
    m = int(np.sum(source == 1))
    if origins.shape[0] != n_l + m * n_rover or np.any(np.diff(source) < 0):
        raise ValueError("scenario scans do not match its frames (lander first, then rover)")
    lander = (origins[:n_l], points[:n_l], valid[:n_l])
    rover = (origins[n_l:].reshape(m, n_rover, 3), points[n_l:].reshape(m, n_rover, 3),
             valid[n_l:].reshape(m, n_rover))
    return rover, lander


def _metrics(scene, grid, truth, model, rover_points, rover_valid, true_origins, est_origins,
             rng, n_surface):
    flat_p = rover_points.reshape(-1, 3)
    flat_v = rover_valid.reshape(-1)
    idx = np.flatnonzero(flat_v)
    if idx.size > n_surface:
        idx = rng.choice(idx, n_surface, replace=False)
    surf = accuracy.surface_error(flat_p[idx], scene.mesh.vertices, scene.mesh.faces,
                                  max_dist=3.0)
    pose = accuracy.pose_error_stats(true_origins, est_origins)
    return dict(coverage=float(traversal.coverage(model, truth)),
                false_occupied=accuracy.false_occupied_rate(model, truth),
                surf_mean=surf.mean, surf_p95=surf.p95, surf_beyond=surf.beyond,
                pose_mean=pose.pos_mean, pose_p95=pose.pos_p95, pose_final=pose.pos_final)


def run(drifts, seeds, out: pathlib.Path, n_surface: int = 20_000):
    t_start = time.perf_counter()
    scene = make_scene(SceneConfig.small())
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    grid = default_grid(scene, 1.0)
    truth = voxelize_surface(scene.mesh, grid)
    cfg = scenarios.ScenarioConfig.small()
    base = scenarios.run_all(scene, bvh, grid, truth, cfg)
    print("scenarios (perfect poses): " + ", ".join(
        f"{k} coverage {v.coverage:.3f} path {v.path_length_m:.0f} m"
        for k, v in base.items()) + f"  [{time.perf_counter() - t_start:.0f} s]")
    n_rays = cfg.rover_lidar.n_rays
    ref = registration.build_reference(base["lander"].points, spacing=0.5, cell_size=1.5,
                                       normal_radius=1.5)
    # Study settings: a coarser reference (the lander returns are ~0.5 m apart), a small
    # per-frame budget (512 points, 8 associations) so 400+ frames register in ~40 s, and an
    # odometry prior: most naive frames see flat ground near the rover, which cannot fix the
    # along-ground position; without the prior such frames wander and the chained initial
    # guess carries the error on (prior_weight 1e-3 still diverged on the naive path).
    # max_correction is not used: in a chain, once a few frames are rejected the drift they
    # missed exceeds the gate and every later frame is rejected too (tried at 1 m: coverage
    # fell to 0.55 at 0.05 m/sqrt(m)).
    reg_cfg = registration.RegistrationConfig(max_dist=1.5, min_inliers=100, max_points=512,
                                              max_outer=8, inner_steps=6, tol_trans=2e-3,
                                              tol_rot_deg=0.01, prior_weight=1e-2,
                                              min_inlier_fraction=0.5)
    print(f"reference: {ref.points.shape[0]} lander points, "
          f"{float(np.mean(np.asarray(ref.normal_ok))):.2f} with normals")
    rows = []
    rng = np.random.default_rng(0)
    for path_name in ("naive", "informed"):
        res = base["rover" if path_name == "naive" else "combined"]
        (o, p, v), lander = _rover_frames(res, n_rays, cfg.lander_lidar.n_rays)
        dist = frame_distances(o[:, 0], res.path_length_m)
        for drift in drifts:
            for seed in seeds:
                t0 = time.perf_counter()
                key = jax.random.fold_in(jax.random.key(seed), int(round(drift * 1e6)))
                o_d, p_d, _, _ = noise.drift_scans(key, o, p, drift, np.radians(drift),
                                                   distances=dist)
                o_d, p_d = np.asarray(o_d), np.asarray(p_d)
                t_reg = time.perf_counter()
                fit = registration.register_sequence(ref, p_d, v, config=reg_cfg)
                o_c, p_c = (np.asarray(a) for a in registration.apply_corrections(fit, o_d, p_d))
                t_reg = time.perf_counter() - t_reg
                for mode, (oo, pp) in (("drifted", (o_d, p_d)), ("registered", (o_c, p_c))):
                    sources = [(oo.reshape(-1, 3), pp.reshape(-1, 3), v.reshape(-1))]
                    if path_name == "informed":
                        sources.insert(0, lander)
                    model = np.asarray(traversal.merge(grid, *sources))
                    row = dict(path=path_name, drift=drift, seed=seed, mode=mode,
                               path_length_m=res.path_length_m, frames=int(o.shape[0]))
                    row.update(_metrics(scene, grid, truth, model, pp, v, o[:, 0], oo[:, 0],
                                        rng, n_surface))
                    if mode == "registered":
                        row["converged"] = float(np.mean(np.asarray(fit.converged)))
                        row["register_s"] = t_reg
                    rows.append(row)
                print(f"{path_name:8s} drift {drift:5.3f} seed {seed}: "
                      f"drifted cov {rows[-2]['coverage']:.3f} pose {rows[-2]['pose_mean']:.2f} m"
                      f" | registered cov {rows[-1]['coverage']:.3f} pose "
                      f"{rows[-1]['pose_mean']:.2f} m, converged {rows[-1]['converged']:.2f}"
                      f"  [{time.perf_counter() - t0:.0f} s]")
    out.mkdir(parents=True, exist_ok=True)
    (out / "localization.json").write_text(json.dumps(rows, indent=1))
    table = _table(rows)
    (out / "localization.md").write_text(table)
    _figure(rows, out / "localization.png")
    print(table)
    print(f"total {time.perf_counter() - t_start:.0f} s; wrote {out}")
    return rows


def _mean_rows(rows):
    keys = sorted({(r["path"], r["mode"], r["drift"]) for r in rows},
                  key=lambda k: (k[0], k[2], k[1]))
    out = []
    for k in keys:
        group = [r for r in rows if (r["path"], r["mode"], r["drift"]) == k]
        m = {f: float(np.mean([g[f] for g in group])) for f in group[0]
             if isinstance(group[0][f], float) and f != "drift"}
        m.update(path=k[0], mode=k[1], drift=k[2], n=len(group), frames=group[0]["frames"])
        out.append(m)
    return out


def _table(rows) -> str:
    lines = ["| path | length m | frames | drift m/sqrt(m) | mode | coverage | false occ. | "
             "surface mean m | surface p95 m | pose mean m | pose final m | converged |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in _mean_rows(rows):
        conv = f"{m['converged']:.2f}" if "converged" in m else ""
        lines.append(f"| {m['path']} | {m['path_length_m']:.0f} | {m['frames']} | "
                     f"{m['drift']:.3f} | {m['mode']} | {m['coverage']:.3f} | "
                     f"{m['false_occupied']:.3f} | {m['surf_mean']:.3f} | {m['surf_p95']:.3f} | "
                     f"{m['pose_mean']:.3f} | {m['pose_final']:.3f} | {conv} |")
    return "\n".join(lines) + "\n"


def _figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = _mean_rows(rows)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    panels = (("coverage", "coverage"), ("false_occupied", "false-occupied rate"),
              ("surf_p95", "rover returns' surface error p95 (m, capped at 3)"),
              ("pose_mean", "frame position error, mean (m)"))
    styles = {("naive", "drifted"): ("tab:red", "--"), ("naive", "registered"): ("tab:red", "-"),
              ("informed", "drifted"): ("tab:blue", "--"),
              ("informed", "registered"): ("tab:blue", "-")}
    for ax, (field, label) in zip(axes, panels, strict=True):
        for (pth, mode), (color, ls) in styles.items():
            sel = sorted((m for m in means if m["path"] == pth and m["mode"] == mode),
                         key=lambda m: m["drift"])
            if sel:
                ax.plot([m["drift"] for m in sel], [m[field] for m in sel], ls, color=color,
                        marker="o", label=f"{pth}, {mode}")
        ax.set_xlabel("odometry drift (m/sqrt(m); deg/sqrt(m) in heading)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--drifts", type=float, nargs="+", default=list(DEFAULT_DRIFTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--surface-points", type=int, default=20_000)
    args = ap.parse_args(argv)
    if any(not (0 <= d <= 10) for d in args.drifts):
        raise SystemExit("--drifts must lie in [0, 10] m/sqrt(m)")
    if any(s < 0 for s in args.seeds) or args.surface_points < 1:
        raise SystemExit("--seeds must be >= 0 and --surface-points >= 1")
    run(args.drifts, args.seeds, args.out, args.surface_points)


if __name__ == "__main__":
    main()
