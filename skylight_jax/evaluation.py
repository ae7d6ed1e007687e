"""Evaluation of a run: the scenarios' numbers, coverage-vs-path curves, the plan record and
the results table beside the paper's."""

from __future__ import annotations

import numpy as np

from skylight_jax.voxels import OCCUPIED

# Paper section 5 (Results) and section 6: coverage fractions and rover path lengths.
PAPER = {
    "lander": {"coverage": 0.46},
    "rover": {"coverage": 0.85, "path_length_m": 2152.0},
    "combined": {"coverage": 0.92, "path_length_m": 1281.0},
}


def _cumulative_length(start, positions, center, radius) -> np.ndarray:
    """(m,) keep-out-aware distance driven from `start` to each of `positions` in order."""
    from skylight_jax import paths

    pts = np.concatenate([np.asarray(start, np.float64)[None, :2],
                          np.asarray(positions, np.float64)[:, :2]])
    legs = paths.path_length(pts[:-1], pts[1:], np.asarray(center, np.float64), float(radius))
    return np.cumsum(legs)


def coverage_curve(grid, truth, points, valid, frame_of_ray, lengths):
    """Coverage after each frame of a traverse, from the frames' returns alone.

    Carving only ever adds EMPTY voxels, so a prefix's coverage is the share of truth voxels
    holding a return of one of its frames: each truth voxel's first frame is found once, and
    the curve is a cumulative count (no re-carving per prefix).
    points: (r, 3) metres; valid: (r,) bool; frame_of_ray: (r,) int, the traverse frame of
    each ray, or -1 for rays already in the model at the start (the lander's, for case 3).
    lengths: (m,) metres driven at each of the m traverse frames.
    Returns (length_m (m + 1,), coverage (m + 1,)): the first entry is the start.
    """
    truth = np.asarray(truth, bool).reshape(-1)
    ijk = grid.index(np.asarray(points, np.float32))
    ok = np.asarray(valid, bool) & grid.inside(ijk)
    ids = grid.flat(ijk[ok]).astype(np.int64)
    step = np.asarray(frame_of_ray, np.int64)[ok] + 1  # 0: in the model at the start
    never = np.iinfo(np.int64).max
    first = np.full(grid.size, never)
    np.minimum.at(first, ids, step)
    m = len(lengths)
    counts = np.cumsum(np.bincount(first[truth & (first < never)], minlength=m + 1)[: m + 1])
    cov = counts / max(int(truth.sum()), 1)
    return np.concatenate([[0.0], np.asarray(lengths, np.float64)]), cov


def evaluate(scene, grid, truth, cfg, lander, rover, informed) -> dict:
    """The results table's numbers, coverage curves and the plan record (JSON-ready)."""
    from skylight_jax import paths

    radius = paths.keepout_radius(scene.pit_radius, cfg.rover.keepout_width_m)
    center = np.asarray(scene.pit_center, np.float64)
    landing = lander.mission["lander"].landing_site
    scen = {}
    for key, res in (("lander", lander), ("rover", rover), ("combined", informed)):
        occupied = np.asarray(res.model) == OCCUPIED
        scen[key] = {"coverage": res.coverage, "coverage_by_region": res.coverage_by_region,
                     "occupied_voxels": int(occupied.sum()),
                     "frames": int(np.shape(res.poses.pan)[0])}
        if key != "lander":
            scen[key]["path_length_m"] = res.path_length_m
    scen["combined"]["rover_frames"] = int(np.sum(informed.source == 1))
    scen["combined"]["waypoints"] = int(len(informed.plan.waypoints))
    curves = {}
    if rover.scans is not None and informed.scans is not None:
        n_r = cfg.rover_lidar.n_rays
        rpos = np.asarray(rover.poses.position)
        o, p, v = rover.scans
        lengths, cov = coverage_curve(grid, truth, p, v, np.arange(len(v)) // n_r,
                                      _cumulative_length(landing, rpos, center, radius))
        curves["naive"] = {"length_m": lengths, "coverage": cov}
        ipos = np.asarray(informed.plan.views.position).reshape(-1, 3)
        o, p, v = informed.scans
        n_lander_rays = int(np.sum(informed.source == 0)) * cfg.lander_lidar.n_rays
        frame = np.concatenate([np.full(n_lander_rays, -1),
                                np.arange(len(v) - n_lander_rays) // n_r])
        lengths, cov = coverage_curve(grid, truth, p, v, frame,
                                      _cumulative_length(landing, ipos, center, radius))
        curves["informed"] = {"length_m": lengths, "coverage": cov}
    plan = informed.plan
    plan_summary = {
        "waypoints": np.asarray(plan.waypoints).tolist(),
        "views": int(np.shape(plan.views.pan)[0]),
        "candidates": int(len(plan.candidates)), "candidate_views": int(plan.n_candidate_views),
        "predicted_seen_voxels": int(plan.predicted_seen), "overflow": bool(plan.overflow),
        "path_length_m": float(plan.path_length_m),
        "greedy_order_path_length_m": float(plan.greedy_path_length_m),
        "records": {k: np.asarray(v).tolist() for k, v in plan.records.items()},
    }
    return {"scenarios": scen, "curves": curves, "plan": plan_summary}


def results_table(summary: dict) -> str:
    """The three-scenario table, ours beside the paper's (markdown)."""
    sc = summary["scenarios"]
    meta = summary.get("meta", {})
    rows = [
        ("1. lander only", "lander", False),
        ("2. rover only (naive path)", "rover", True),
        ("3. lander + informed rover", "combined", True),
    ]
    lines = [
        f"Preset `{summary['config'].get('name', '?')}`, voxel "
        f"{summary['config'].get('voxel_size')} m; {meta.get('date', '')} on "
        f"{meta.get('machine', '')}",
        "",
        "| scenario | coverage (paper) | coverage (ours) | path m (paper) | path m (ours) |",
        "|---|---|---|---|---|",
    ]
    for label, key, has_path in rows:
        ours = sc[key]
        paper = PAPER[key]
        lines.append(
            f"| {label} | {100 * paper['coverage']:.0f}% | {100 * ours['coverage']:.1f}% | "
            + (f"{paper['path_length_m']:.0f} | {ours['path_length_m']:.0f} |" if has_path
               else "- | - |"))
    if sc["rover"].get("path_length_m"):
        ratio = sc["combined"]["path_length_m"] / sc["rover"]["path_length_m"]
        lines.append("")
        lines.append(f"Informed / naive path length: {ratio:.2f} (paper: "
                     f"{PAPER['combined']['path_length_m'] / PAPER['rover']['path_length_m']:.2f})")
    return "\n".join(lines)
