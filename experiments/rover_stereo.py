"""Sensors compared under light (issue 22, items 1-2): LIDAR, stereo and both on the rovers.

At `mission` scale (the paper's 600 m scene and sensors, the rover planned and driven on
terrain): the naive rover's views (case 2, the rover alone) and the informed rover's (case 3,
on top of the lander's model) are taken again with

* the rover LIDAR (128 x 128, 45 deg) at each power-limited range (default 120, 60, 30 m),
* the stereo pair (`sensing.stereo`: 45 deg, 0.3 m baseline, SGBM) at each sun elevation
  (default 3, 10, 30, 60 deg, from the south),

and the models LIDAR only, stereo only and LIDAR + stereo are scored: coverage, pit floor
and wall coverage, surface accuracy of the OCCUPIED voxels, false-occupied share, and the
appearance coverage (share of the true surface imaged lit at <= 0.2 / 0.5 / 1 m per pixel).
The stereo table runs at `--resolution` (default 256 px: the 4 x 716 pairs at the paper's
1000 px would take hours on the 2-core CPU); then `--timing-views` informed views are taken at
the paper's 1000 px (sun 30 deg) for the targets: disparity within 1 px of the ray caster's,
depth error against ``sigma_z = z**2 sigma_d / (f b)``, and the time of stereo against the
LIDAR scans of the same views (and extrapolated to all informed views).

Writes rover_stereo.json and rover_stereo.md into --out and prints the tables.

    .venv/bin/python experiments/rover_stereo.py --out runs/rover-stereo [--preset mission]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import numpy as np

from skylight_jax.core import files
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import presets, scenarios
from skylight_jax.raycast.bvh import LazyBvh
from skylight_jax.scene.generate import make_scene
from skylight_jax.sensing import camera, stereo
from skylight_jax.studies import light
from skylight_jax.terrain import illumination
from skylight_jax.voxels import traversal, truth


def _rover_views(cfg, scene, grid, gt, bvh):
    scfg = cfg.scenario
    keys = scenarios.stage_keys(None)
    t0 = time.perf_counter()
    lander = scenarios.run_lander_only(scene, bvh, grid, gt, scfg, key=keys.lander)
    landing = lander.mission["lander"].landing_site[:2]
    rover = scenarios.run_rover_only(scene, bvh, grid, gt, scfg, key=keys.rover, start=landing)
    informed = scenarios.run_informed(scene, bvh, grid, gt, scfg, key=keys.informed,
                                      lander=lander)
    print(f"scenarios: {time.perf_counter() - t0:.1f} s; coverage lander "
          f"{lander.coverage:.3f}, naive rover {rover.coverage:.3f}, informed "
          f"{informed.coverage:.3f}")
    sel = np.flatnonzero(np.asarray(informed.source) == 1)
    heads = jax.tree_util.tree_map(lambda x: np.asarray(x)[sel], informed.poses)
    return ({"naive": (rover.poses, None), "informed": (heads, lander.model)},
            {"lander": lander.coverage, "naive": rover.coverage, "informed": informed.coverage,
             "informed_rover_scan_s": informed.timings.get("rover_scan_s"),
             "informed_carve_s": informed.timings.get("carve_s")})


def _timing(bvh, scene, grid, gt, heads, n, sun_el, azimuth, lidar, baseline_m):
    """The paper's 1000 px pair on the first n informed views, against the LIDAR's."""
    cfg = stereo.StereoConfig(baseline_m=baseline_m)
    surface = camera.make_surface(scene, bvh, stereo.ROVER_ALBEDO)
    sub = jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], heads)
    sun = illumination.sun_direction(azimuth, sun_el)
    t0 = time.perf_counter()
    lscans = scenarios.scan_frames(bvh, sub, lidar)
    t1 = time.perf_counter()
    jax.block_until_ready(traversal.carve(grid, lscans[0], lscans[1], valid=lscans[2]))
    t2 = time.perf_counter()
    checks = light.StereoChecks()
    t_render = t_sgbm = t_carve = 0.0
    for s in range(0, n, 4):
        part = jax.tree_util.tree_map(lambda x, s=s: np.asarray(x)[s:s + 4], sub)
        a = time.perf_counter()
        fr = stereo.render_pairs(bvh, surface, part, cfg, sun, jax.random.PRNGKey(s))
        b = time.perf_counter()
        disp = stereo.disparity(fr.left, fr.right, cfg)
        o, p, v = stereo.points_from_disparity(part, disp, cfg)
        c = time.perf_counter()
        jax.block_until_ready(traversal.carve(grid, o, p, valid=v))
        d = time.perf_counter()
        t_render += b - a
        t_sgbm += c - b
        t_carve += d - c
        truth_d, both = stereo.true_disparity(bvh, part, fr.depth, cfg)
        checks.add(disp, truth_d, both, fr.radiance, fr.left,
                   cfg.focal_px * cfg.baseline_m / truth_d, np.isfinite(disp) & both, cfg)
    return {"views": n, "resolution": cfg.camera.resolution, "sun_elevation_deg": sun_el,
            "lidar_scan_s": t1 - t0, "lidar_carve_s": t2 - t1, "stereo_render_s": t_render,
            "stereo_sgbm_points_s": t_sgbm, "stereo_carve_s": t_carve,
            "ratio": (t_render + t_sgbm + t_carve) / (t2 - t0), "checks": checks.record(cfg)}


def _pct(v):
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:.1f}"


def _table(res) -> str:
    rows = ["| rover | sensors | LIDAR range m | sun el deg | coverage % | pit floor % | "
            "pit wall % | RMS m | p95 m | false occ. % |", "|" + "---|" * 10]
    for name, r in res["rovers"].items():
        for rng, m in r["lidar"].items():
            rows.append(f"| {name} | LIDAR | {rng} | any | {_pct(m['coverage'])} | "
                        f"{_pct(m.get('coverage_pit_floor'))} | "
                        f"{_pct(m.get('coverage_pit_wall'))} | {m['rms_m']:.3f} | "
                        f"{m['p95_m']:.3f} | {_pct(m['false_occupied'])} |")
        for el, m in r["stereo"].items():
            rows.append(f"| {name} | stereo | - | {el} | {_pct(m['coverage'])} | "
                        f"{_pct(m.get('coverage_pit_floor'))} | "
                        f"{_pct(m.get('coverage_pit_wall'))} | {m['rms_m']:.3f} | "
                        f"{m['p95_m']:.3f} | {_pct(m['false_occupied'])} |")
        for rng, per in r["both"].items():
            for el, m in per.items():
                rows.append(f"| {name} | both | {rng} | {el} | {_pct(m['coverage'])} | "
                            f"{_pct(m.get('coverage_pit_floor'))} | "
                            f"{_pct(m.get('coverage_pit_wall'))} | {m['rms_m']:.3f} | "
                            f"{m['p95_m']:.3f} | {_pct(m['false_occupied'])} |")
    rows += ["", "| rover | sun el deg | appearance <= 0.2 / 0.5 / 1 m/px % | the same at "
                 "1000 px % | disparity within 1 px % | matched % | stereo scan s |",
             "|" + "---|" * 7]
    for name, r in res["rovers"].items():
        for el, m in r["stereo"].items():
            a, b, c = m["appearance"], m["appearance_1000px"], m["checks"]
            rows.append(f"| {name} | {el} | {_pct(a['0.2'])} / {_pct(a['0.5'])} / "
                        f"{_pct(a['1.0'])} | {_pct(b['0.2'])} / {_pct(b['0.5'])} / "
                        f"{_pct(b['1.0'])} | {_pct(c['within_1px'])} | {_pct(c['matched'])} | "
                        f"{m['stereo_scan_s']:.1f} |")
    t = res.get("timing")
    if t:
        c = t["checks"]
        rows += ["", f"1000 px on {t['views']} informed views (sun {t['sun_elevation_deg']} "
                     f"deg): disparity within 1 px on {_pct(c['within_1px'])} % of lit, "
                     f"textured pixels seen by both cameras ({_pct(c['matched'])} % matched); "
                     f"stereo {t['stereo_render_s']:.1f} s render + "
                     f"{t['stereo_sgbm_points_s']:.1f} s SGBM and points + "
                     f"{t['stereo_carve_s']:.1f} s carve, LIDAR {t['lidar_scan_s']:.2f} s scan"
                     f" + {t['lidar_carve_s']:.2f} s carve: stereo / LIDAR = "
                     f"{t['ratio']:.0f} x", "",
                 "| depth m | n | model sigma m | RMS m | robust sigma m | bias m | RMS / model "
                 "| robust / model |", "|" + "---|" * 8]
        for b in c["depth_bins"]:
            rows.append(f"| {b['z_m'][0]:g}-{b['z_m'][1]:g} | {b['n']} | "
                        f"{b['model_sigma_m']:.3f} | {b['rms_m']:.3f} | "
                        f"{b['robust_sigma_m']:.3f} | {b['bias_m']:+.3f} | "
                        f"{b['rms_over_model']:.2f} | {b['robust_over_model']:.2f} |")
    return "\n".join(rows) + "\n"


def _keys_to_str(x):
    if isinstance(x, dict):
        return {str(k): _keys_to_str(v) for k, v in x.items()}
    return x


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", default="mission")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--elevations", type=float, nargs="+", default=light.SUN_ELEVATIONS_DEG)
    ap.add_argument("--ranges", type=float, nargs="+", default=light.LIDAR_RANGES_M)
    ap.add_argument("--azimuth", type=float, default=180.0)
    ap.add_argument("--baseline", type=float, default=stereo.StereoConfig().baseline_m,
                    help="stereo baseline, metres (> 0)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--timing-views", type=int, default=16)
    ap.add_argument("--rovers", nargs="+", default=["naive", "informed"])
    ap.add_argument("--no-checks", action="store_true",
                    help="no check against the ray caster in the table's pass")
    ap.add_argument("--timing-only", action="store_true",
                    help="only the 1000 px views of the targets, no table")
    args = ap.parse_args(argv)
    # Bad settings fail here, before any work: one line naming the field, exit 2.
    scfg = stereo.StereoConfig(camera=dataclasses.replace(stereo.ROVER_STEREO_CAMERA,
                                                          resolution=args.resolution),
                               baseline_m=args.baseline)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    cfg = presets.preset(args.preset)
    scene = make_scene(cfg.scene)
    grid, gt = truth.ground_truth(scene, voxel_size=cfg.voxel_size)
    bvh = LazyBvh(scene.mesh.vertices, scene.mesh.faces)
    rovers, base = _rover_views(cfg, scene, grid, gt, bvh)
    rovers = {k: v for k, v in rovers.items() if k in args.rovers}
    masks = traversal.region_masks(grid, float(scene.pit_radius), float(scene.pit_depth),
                                   cfg.rover.keepout_width_m,
                                   tuple(np.asarray(scene.pit_center)[:2]),
                                   undercut=float(scene.config.pit_undercut))
    masks = {k: masks[k] for k in ("pit_floor", "pit_wall") if k in masks}
    res = {"rovers": {}} if args.timing_only else light.compare_sensors(
        scene, bvh, grid, gt, rovers, scfg, lidar=cfg.rover_lidar, ranges_m=tuple(args.ranges),
        elevations_deg=tuple(args.elevations), azimuth_deg=args.azimuth, masks=masks,
        batch=args.batch, check=not args.no_checks)
    res["scenarios"] = base
    if args.timing_views > 0 and "informed" in rovers:
        res["timing"] = _timing(bvh, scene, grid, gt, rovers["informed"][0],
                                min(args.timing_views,
                                    int(np.shape(rovers["informed"][0].pan)[0])),
                                30.0, args.azimuth, cfg.rover_lidar, args.baseline)
    res["preset"] = args.preset
    res["total_s"] = time.perf_counter() - t_all
    res = _keys_to_str(res)
    text = _table(res)
    (out / "rover_stereo.json").write_text(json.dumps(files._jsonable(res), indent=2))
    (out / "rover_stereo.md").write_text(text)
    print(text)
    return res


if __name__ == "__main__":
    try:
        main()
    except ConfigError as e:
        print(f"rover_stereo: {e}", file=sys.stderr)
        raise SystemExit(2) from None
