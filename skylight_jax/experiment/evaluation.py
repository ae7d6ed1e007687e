"""Evaluation of a run: the scenarios' numbers, coverage-vs-path curves, the plan record and
the results table beside the paper's; with the achievable bound (`scenarios.oracle_bound`)
each scenario's share of it and the coverage-vs-budget curves (`budget_curve`)."""

from __future__ import annotations

import numpy as np

from skylight_jax.experiment.localized import table_lines as _localization_lines
from skylight_jax.missions import trajectories
from skylight_jax.terrain import driving, hazards, paths
from skylight_jax.voxels.traversal import OCCUPIED, f_score, precision

# Paper section 5 (Results) and section 6: coverage fractions and rover path lengths.
PAPER = {
    "lander": {"coverage": 0.46},
    "rover": {"coverage": 0.85, "path_length_m": 2152.0},
    "combined": {"coverage": 0.92, "path_length_m": 1281.0},
}


def _cumulative_length(start, positions, center, radius) -> np.ndarray:
    """(m,) keep-out-aware distance driven from `start` to each of `positions` in order."""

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


def evaluate(scene, grid, truth, cfg, lander, rover, informed, *, oracle=None) -> dict:
    """The results table's numbers, coverage curves and the plan record (JSON-ready)."""
    radius = paths.keepout_radius(scene.pit_radius, cfg.rover.keepout_width_m)
    center = np.asarray(scene.pit_center, np.float64)
    landing = lander.mission["lander"].landing_site
    terrain, paths_out = _terrain_record(scene, grid, cfg, rover, informed)
    scen = _scenario_numbers(truth, cfg, lander, rover, informed, terrain)
    if oracle is not None:
        scen["oracle"] = {k: v for k, v in oracle.items()
                          if k not in ("view_truth_ids", "lander_truth_ids")}
        for key in ("lander", "rover", "combined"):
            scen[key]["of_oracle"] = scen[key]["coverage"] / max(oracle["coverage"], 1e-12)
    curves = _coverage_curves(grid, truth, cfg, rover, informed, (landing, center, radius))
    if oracle is not None:
        curves["budget"] = _budget_curves(truth, cfg, informed.plan, oracle, curves)
    return {"scenarios": scen, "curves": curves, "plan": _plan_record(informed),
            "paths": paths_out}


def _scenario_numbers(truth, cfg, lander, rover, informed, terrain) -> dict:
    """Per scenario: coverage (by region), OCCUPIED voxels, frames, path length; precision
    and F-score when noise is on; the rovers' terrain record; the lander's delta-v; the
    informed plan's counts."""
    scen = {}
    for key, res in (("lander", lander), ("rover", rover), ("combined", informed)):
        occupied = np.asarray(res.model) == OCCUPIED
        scen[key] = {"coverage": res.coverage, "coverage_by_region": res.coverage_by_region,
                     "occupied_voxels": int(occupied.sum()),
                     "frames": int(np.shape(res.poses.pan)[0])}
        if cfg.noisy:  # coverage alone rises as noise smears returns into the truth's
            # neighbours; precision at tolerance 0 counts those voxels as wrong
            p = precision(res.model, truth, tolerance=0)
            scen[key].update(precision=p, f_score=float(f_score(res.coverage, p)))
        if key != "lander":
            scen[key]["path_length_m"] = res.path_length_m
    for key in ("rover", "combined"):
        scen[key].update(terrain[key])
    fuel = trajectories.lander_delta_v(cfg.lander)
    scen["lander"]["delta_v_mps"] = fuel["delta_v_mps"]
    scen["lander"]["fuel"] = fuel
    scen["combined"]["rover_frames"] = int(np.sum(informed.source == 1))
    scen["combined"]["waypoints"] = int(len(informed.plan.waypoints))
    return scen


def _coverage_curves(grid, truth, cfg, rover, informed, route_geometry) -> dict:
    """Coverage against metres driven, per frame, for the naive and informed rovers;
    route_geometry: (landing site, keep-out centre, keep-out radius)."""
    landing, center, radius = route_geometry
    curves = {}
    if rover.scans is None or informed.scans is None:
        return curves
    n_r = cfg.rover_lidar.n_rays
    rpos = np.asarray(rover.poses.position)
    _, p, v = rover.scans
    lengths, cov = coverage_curve(grid, truth, p, v, np.arange(len(v)) // n_r,
                                  _view_distances(rover, landing, rpos, center, radius))
    curves["naive"] = {"length_m": lengths, "coverage": cov}
    ipos = np.asarray(informed.plan.views.position).reshape(-1, 3)
    _, p, v = informed.scans
    n_lander_rays = int(np.sum(informed.source == 0)) * cfg.lander_lidar.n_rays
    frame = np.concatenate([np.full(n_lander_rays, -1),
                            np.arange(len(v) - n_lander_rays) // n_r])
    lengths, cov = coverage_curve(grid, truth, p, v, frame,
                                  _view_distances(informed, landing, ipos, center, radius))
    curves["combined"] = {"length_m": lengths, "coverage": cov}
    return curves


def _budget_curves(truth, cfg, plan, oracle, curves) -> dict:
    """Coverage against the route budget: the naive rover's curve, and the open (and closed)
    greedy sequences' from the bound's per-view returns (`budget_curve`)."""
    n_truth = int(np.asarray(truth, bool).sum())
    budget = {}
    if "naive" in curves:
        budget["naive"] = {"budget_m": curves["naive"]["length_m"],
                           "coverage": curves["naive"]["coverage"]}
    seqs = {plan.mode: plan.records}
    if plan.open_records is not None:
        seqs["open"] = plan.open_records
    for name in ("open", "closed"):
        if name in seqs:
            b, c = budget_curve(seqs[name], oracle, n_truth, cfg.planner.n_views,
                                cfg.planner.views)
            budget[name] = {"budget_m": b, "coverage": c}
    return budget


def _plan_record(informed) -> dict:
    """The results.json record of the informed plan."""
    plan = informed.plan
    out = {
        "waypoints": np.asarray(plan.waypoints).tolist(),
        "views": int(np.shape(plan.views.pan)[0]),
        "candidates": int(len(plan.candidates)), "candidate_views": int(plan.n_candidate_views),
        "predicted_seen_voxels": int(plan.predicted_seen), "overflow": bool(plan.overflow),
        "path_length_m": float(plan.path_length_m),
        "greedy_order_path_length_m": float(plan.greedy_path_length_m),
        "records": {k: np.asarray(v).tolist() for k, v in plan.records.items()},
        "mode": plan.mode,
        "budget": _budget_record(plan, informed),
        "closed": plan.closed,
        "open_loop": None if plan.open_records is None else {
            "waypoints": int(len(plan.open_records["position"])),
            "path_length_m": (float(plan.open_records["prefix_path_m"][-1])
                              if len(plan.open_records["position"]) else 0.0),
            "predicted_seen_voxels": int(np.sum(plan.open_records["gain"]))},
    }
    if plan.terrain is not None:
        out["terrain"] = {"candidates_dropped": plan.terrain["dropped"],
                          "candidates_snapped": plan.terrain["snapped"]}
    return out


def budget_curve(records: dict, oracle: dict, n_truth: int, n_views: int,
                 views: str = "seeing") -> tuple[np.ndarray, np.ndarray]:
    """Coverage of the lander model plus a greedy sequence's first j picks, j = 0..n, against
    the route budget that keeps exactly them.

    records: the plan's greedy records ("position", "view_gain" (n, V), "prefix_path_m");
    the views a pick takes follow `views` ("seeing": those with a predicted gain). Their
    real returns are the oracle's (`scenarios.oracle_bound`: every candidate view cast at
    full resolution, the truth voxels each returns from), so this needs no casting. The
    sequence stops before the first pick whose prefix tour exceeds the budget
    (`planning.PlannerConfig.max_path_m`), so the budget that keeps j picks is the running
    maximum of the prefix routes (in the plan's tour, nearest neighbour or optimized).
    Returns (budget_m (n + 1,), coverage (n + 1,)) fractions; the first point is the lander
    alone at 0 m, the last the plan's route on the planning distances (its path length, but
    for terrain distances, which are the cost-weighted geodesics the budget is held to).
    Exact for plans not executed on terrain, up to returns within float rounding of a voxel
    face where the bound binned the library's own distances (`scenarios.oracle_bound`).
    """
    ids, offsets = oracle["view_truth_ids"]
    seen = np.zeros(int(max(ids.max(initial=0), oracle["lander_truth_ids"].max(initial=0)))
                    + 1, bool)
    seen[oracle["lander_truth_ids"]] = True
    count = int(seen.sum())
    budget, cov = [0.0], [count / max(n_truth, 1)]
    running = 0.0
    for j, pos in enumerate(np.asarray(records["position"], np.int64)):
        gains = np.asarray(records["view_gain"][j])
        for w in (np.flatnonzero(gains > 0) if views == "seeing" else range(n_views)):
            f = pos * n_views + w
            new = ids[offsets[f]:offsets[f + 1]]
            count += int(np.count_nonzero(~seen[new]))
            seen[new] = True
        running = max(running, float(records["prefix_path_m"][j]))
        budget.append(running)
        cov.append(count / max(n_truth, 1))
    return np.asarray(budget), np.asarray(cov)


def _budget_record(plan, informed) -> dict | None:
    """The results.json budget record: None without a budget."""
    if plan.budget is None:
        return None
    out = dict(plan.budget)
    ex = informed.execution
    out["executed_stopped"] = None if ex is None else bool(ex.get("budget_stopped", False))
    out["path_length_m"] = float(informed.path_length_m)
    return out


def _view_distances(res, start, positions, center, radius) -> np.ndarray:
    """Metres driven at each rover view: along the executed drive when there is one, else
    along the keep-out-aware legs between the view positions."""
    ex = res.execution
    if ex is None:
        return _cumulative_length(start, positions, center, radius)
    return np.asarray(ex["drive"].stop_distance_m, np.float64)[ex["pose_waypoint"]]


def _terrain_record(scene, grid, cfg, rover, informed):
    """Per rover scenario: the planned and executed path facts of the terrain-aware rover
    (issue 13), and the polylines: executed (or planned) by scenario, and the planned ones
    under "planned". Plans that were not executed are
    still checked against the true hazard map: `hazard_cells_crossed` then counts the true
    hazard cells the paper's straight legs run through."""

    center = np.asarray(scene.pit_center, np.float64)[:2]
    radius = paths.keepout_radius(float(scene.pit_radius), cfg.rover.keepout_width_m)
    frame = driving.rover_frame(grid, rover.path[:1])
    true_map = None
    out, polylines, planned = {}, {}, {}
    for key, res in (("rover", rover), ("combined", informed)):
        ex = res.execution
        rec = {}
        planned[key] = res.path  # the plan's own route (the executed one when not driven)
        if ex is not None:
            d = ex["drive"]
            planned[key] = d.planned_path
            true_map = ex["true_map"]
            rec.update(planned_path_length_m=d.planned_length_m,
                       predicted_coverage=ex["predicted_coverage"],
                       hazard_cells_crossed=d.hazard_cells_crossed, reroutes=d.reroutes,
                       views_skipped=ex["views_skipped"],
                       waypoints_snapped=int(d.snapped.sum()),
                       waypoints_skipped=int((~d.reached).sum()),
                       start_in_hazard=d.start_in_hazard, executed=True)
        else:
            if true_map is None:
                true_map = hazards.truth_hazard_map(scene, frame, cfg.terrain.resolved(),
                                                    keepout_center=center,
                                                    keepout_radius=radius)
            rec.update(planned_path_length_m=res.path_length_m,
                       predicted_coverage=res.coverage,
                       hazard_cells_crossed=driving.hazard_cells_crossed(
                           res.path, frame, true_map.cost, skip_first=True),
                       reroutes=0, views_skipped=0, waypoints_snapped=0,
                       waypoints_skipped=0, executed=False)
        tour = res.plan.tour if res.plan is not None else None
        rec["tour"] = ({k: tour.get(k) for k in ("nn_m", "optimized_m", "jax_m", "reference_m",
                                                 "solver")} if tour else None)
        out[key] = rec
        polylines[key] = np.asarray(res.path, np.float64).round(3).tolist()
    polylines["planned"] = {k: np.asarray(v, np.float64).round(3).tolist()
                            for k, v in planned.items()}
    return out, polylines


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _shadow_lines(sh) -> list[str]:
    """The shadow table of `results_table` (empty without a shadow record)."""
    if not sh or not sh.get("models"):
        return []
    el = sh["elevations_deg"]
    k = el.index(sh["figure_sun"]["elevation_deg"])
    labels = {"lander": "lander model", "rover": "naive rover model",
              "combined": "combined model"}
    lines = ["", f"Shadows at {el[k]:g} deg sun ({len(sh['azimuths_deg'])} azimuths, "
             f"{sh['cells']} surface cells, points {sh['offset_m']:g} m above the surface; "
             f"truth lit share {_pct(sh['truth_lit_share'][k])}):", "",
             "| model | false-lit rate (UNSEEN unknown) | false-lit (UNSEEN empty) | "
             "shadow IoU (unknown) | accuracy (unknown) | unknown share |",
             "|---|---|---|---|---|---|"]
    for name, pol in sh["models"].items():
        u, e = pol["unknown"], pol["empty"]
        lines.append(f"| {labels.get(name, name)} | {_pct(u['false_lit_rate'][k])} | "
                     f"{_pct(e['false_lit_rate'][k])} | {_pct(u['iou'][k])} | "
                     f"{_pct(u['accuracy'][k])} | {_pct(u['unknown_share'][k])} |")
    return lines + _lit_share_lines(sh, labels)


def _clock_lines(ck) -> list[str]:
    """The mission clock table of `results_table` (empty without a clock record)."""
    if not ck or not ck.get("scenarios"):
        return []
    site = ck["site"]
    lines = ["", f"Mission clock (site {site['latitude_deg']:g} deg latitude, "
                 f"{site['longitude_deg']:g} deg longitude, {site['sun_model']} sun):", "",
             "| rover | duration | drive | stops | views | sun elevation | dark views | "
             "lit share of what a view saw | pit floor returns lit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, c in ck["scenarios"].items():
        el = [e for e in c["per_view"]["sun_elevation_deg"] if e is not None]
        sun = f"{min(el):.1f}-{max(el):.1f} deg" if el else "-"
        lines.append(f"| {name} | {c['duration_h']:.2f} h | {c['drive_m']:.0f} m | "
                     f"{c['stops']} | {c['views']} | {sun} | {c['dark_views']} | "
                     f"{_pct(c['mean_lit_share'])} | {_pct(c['floor_lit_share'])} |")
        w = c.get("waiting")
        if w:
            lines.append(f"| {name}, waiting rule ({w['stops_waited']} stops waited, "
                         f"{w['wait_s'] / 3600:.0f} h) | {w['duration_s'] / 3600:.2f} h | - | - "
                         f"| - | - | - | - | {_pct(w['floor_lit_share'])} |")
    rule = next((c["waiting"]["rule"] for c in ck["scenarios"].values() if c.get("waiting")),
                None)
    return lines + ([] if rule is None else ["", f"Waiting rule: {rule}."])


def _lit_share_lines(sh, labels) -> list[str]:
    """Lit share per sun elevation: both truths, and each model without and with the far
    field (UNSEEN unknown: unknown cells are not lit)."""
    el, far = sh["elevations_deg"], sh.get("far_field")
    occ = sh.get("truth_lit_share_by_occluders")
    if not occ:
        return []
    head = " | ".join(f"{e:g} deg" for e in el)
    lines = ["", f"Lit share of the surface cells per sun elevation (mean over the azimuths; "
                 f"models scored against the {sh['truth']} truth, UNSEEN unknown"
                 + ("" if far is None else f"; far field: a {far['posting_m']:g} m DEM, "
                                           f"{far['sectors']} horizon sectors") + "):", "",
             f"| map | {head} |", "|---|" + "---|" * len(el)]

    def row(label, vals):
        lines.append(f"| {label} | " + " | ".join(_pct(v) for v in vals) + " |")

    row("truth, whole scene", occ["scene"])
    row("truth, grid box only", occ["box"])
    if far is not None:
        row("truth, grid box + far field", far["truth_box_lit_share"])
    for name, pol in sh["models"].items():
        row(labels.get(name, name), pol["unknown"]["lit_share"])
        if far is not None and name in far["models"]:
            row(f"{labels.get(name, name)} + far field",
                far["models"][name]["unknown"]["lit_share"])
    return lines


def results_table(summary: dict) -> str:
    """The three-scenario table, ours beside the paper's (markdown), then one paragraph per
    extra record the run has (noise, bound, fuel, budget, terrain, tour, shadows)."""
    sc = summary["scenarios"]
    plan = summary.get("plan") or {}
    rows = [
        ("1. lander only", "lander", False),
        ("2. rover only (naive path)", "rover", True),
        ("3. lander + informed rover", "combined", True),
    ]
    if plan.get("mode", "open") != "open":
        rows[2] = (f"3. lander + informed rover ({plan['mode']}-loop)", "combined", True)
    lines = _main_table(summary, rows)
    if "precision" in sc["lander"]:
        lines += _noise_lines(sc, rows)
    lines += _bound_fuel_budget_lines(sc, plan)
    lines += _terrain_lines(sc, lines)
    tour = sc["combined"].get("tour") or {}
    if tour.get("optimized_m") is not None:
        ref = tour.get("reference_m")
        jax_m = tour.get("jax_m")
        lines += ["", f"Informed tour: nearest neighbour {tour['nn_m']:.0f} m, optimized "
                  f"{tour['optimized_m']:.0f} m ({tour.get('solver') or 'jax'})"
                  + (f"; 2-opt + Or-opt {jax_m:.0f} m" if jax_m is not None else "")
                  + (f", fast-tsp {ref:.0f} m" if ref is not None else "")
                  + " (planning distances)."]
    lines += _shadow_lines(summary.get("shadows"))
    lines += _clock_lines(summary.get("clock"))
    lines += _localization_lines(summary.get("localization"))
    if sc["rover"].get("path_length_m"):
        ratio = sc["combined"]["path_length_m"] / sc["rover"]["path_length_m"]
        lines.append("")
        lines.append(f"Informed / naive path length: {ratio:.2f} (paper: "
                     f"{PAPER['combined']['path_length_m'] / PAPER['rover']['path_length_m']:.2f})")
    return "\n".join(lines)


def _main_table(summary, rows) -> list[str]:
    sc, meta = summary["scenarios"], summary.get("meta", {})
    oracle = sc.get("oracle")
    lines = [
        f"Preset `{summary['config'].get('name', '?')}`, voxel "
        f"{summary['config'].get('voxel_size')} m; {meta.get('date', '')} on "
        f"{meta.get('machine', '')}",
        "",
        "| scenario | coverage (paper) | coverage (ours) | path m (paper) | path m (ours) |"
        + (" of the bound |" if oracle else ""),
        "|---|---|---|---|---|" + ("---|" if oracle else ""),
    ]
    for label, key, has_path in rows:
        ours = sc[key]
        paper = PAPER[key]
        lines.append(
            f"| {label} | {100 * paper['coverage']:.0f}% | {100 * ours['coverage']:.1f}% | "
            + (f"{paper['path_length_m']:.0f} | {ours['path_length_m']:.0f} |" if has_path
               else "- | - |")
            + (f" {_pct(ours.get('of_oracle'))} |" if oracle else ""))
    return lines


def _noise_lines(sc, rows) -> list[str]:
    lines = ["", "LIDAR noise is on: coverage counts every truth voxel holding a return, "
             "so returns smeared into a true voxel's neighbours raise it. Precision: the "
             "share of OCCUPIED voxels that are truth voxels (tolerance 0); F-score: the "
             "harmonic mean of the two.", "",
             "| scenario | coverage | precision (tolerance 0) | F-score |",
             "|---|---|---|---|"]
    for label, key, _ in rows:
        lines.append(f"| {label} | {_pct(sc[key]['coverage'])} | "
                     f"{_pct(sc[key]['precision'])} | {_pct(sc[key]['f_score'])} |")
    return lines


def _bound_fuel_budget_lines(sc, plan) -> list[str]:
    lines = []
    oracle = sc.get("oracle")
    if oracle:
        reg = oracle["coverage_by_region"]
        lines += ["", f"Achievable bound (lander + all {oracle['n_views']} candidate views at "
                  f"{oracle['rays_per_view']} rays): {_pct(oracle['coverage'])} (pit floor "
                  f"{_pct(reg.get('pit_floor'))}, walls {_pct(reg.get('pit_wall'))}, rim "
                  f"{_pct(reg.get('rim'))}, terrain {_pct(reg.get('terrain'))})."]
    fuel = sc["lander"].get("fuel")
    if fuel:
        lines += ["", f"Lander delta-v over the final descent: {fuel['delta_v_mps']:.1f} m/s "
                  f"({fuel['flight_time_s']:.0f} s of flight at constant velocity; propellant "
                  f"{100 * fuel['propellant_fraction']:.2f} % of the start mass at Isp "
                  f"{fuel['isp_s']:.0f} s)."]
    if plan.get("budget"):
        b = plan["budget"]
        lines += ["", f"Route budget {b['max_path_m']:.0f} m: {b['waypoints']} of "
                  f"{b['waypoints_unbudgeted']} greedy waypoints kept, path "
                  f"{b['path_length_m']:.0f} m."]
    return lines


def _terrain_lines(sc, table) -> list[str]:
    """The executed drives' table (and the main table's header says so), or the hazard
    cells the planned paths cross."""
    executed = bool(sc["rover"].get("executed") or sc["combined"].get("executed"))
    if executed:
        table[2] = table[2].replace("| scenario |", "| scenario (rovers executed on the true "
                                                    "terrain) |")
        lines = ["", "| rover | planned path m | executed path m | predicted coverage | "
                 "executed coverage | hazard cells crossed | re-routes | views skipped |",
                 "|---|---|---|---|---|---|---|---|"]
        for label, key in (("naive rover", "rover"),
                           ("informed rover (planned on the lander model)", "combined")):
            r = sc[key]
            lines.append(f"| {label} | {r['planned_path_length_m']:.0f} | "
                         f"{r['path_length_m']:.0f} | {100 * r['predicted_coverage']:.1f}% | "
                         f"{100 * r['coverage']:.1f}% | {r['hazard_cells_crossed']} | "
                         f"{r['reroutes']} | {r['views_skipped']} |")
        return lines
    if "hazard_cells_crossed" in sc["rover"]:
        return ["", "True hazard cells the planned paths cross (a point rover on a plane, "
                f"not executed): naive {sc['rover']['hazard_cells_crossed']}, informed "
                f"{sc['combined']['hazard_cells_crossed']}."]
    return []
