"""Run directories: config.json, results.json, table.md, models/ and figures/, written
atomically through `files.staged_dir`."""

from __future__ import annotations

import importlib.resources
import json
import pathlib
from typing import Any

import numpy as np

from skylight_jax.core import config as _config
from skylight_jax.core import files
from skylight_jax.experiment import localized, plots
from skylight_jax.experiment.evaluation import PAPER
from skylight_jax.sensing.render import render
from skylight_jax.sensing.sensors import LANDER_CAMERA, ROVER_CAMERA, make_pose
from skylight_jax.terrain.illumination import sun_direction
from skylight_jax.voxels import export
from skylight_jax.voxels.traversal import OCCUPIED


def results_schema() -> dict:
    """The JSON Schema of results.json (experiment/results_schema.json; its ``$id`` is the
    version the run marker names, `files.RESULTS_SCHEMA`)."""
    text = importlib.resources.files("skylight_jax.experiment").joinpath(
        "results_schema.json").read_text()
    return json.loads(text)


def write_run(results, out=None, *, overwrite: bool = False, stage=None) -> pathlib.Path:
    """Writes a run directory: config.json, results.json, table.md, models/, figures/.

    out: the run directory, written atomically (`files.staged_dir`: staged, then renamed into
      place; an existing one is replaced only with `overwrite` and only if this program
      wrote it). Returns `out`.
    stage: instead of `out`, an open ``files.staged_dir(..., kind="run")`` to write into; the
      caller's ``with`` block commits it (so the location is checked before the run starts).
      Returns `stage`.
    """
    if (out is None) == (stage is None):
        raise TypeError("write_run needs exactly one of out or stage")
    if stage is None:
        with files.staged_dir(out, overwrite=overwrite, kind="run") as new_stage:
            write_run(results, stage=new_stage)
        return pathlib.Path(out)
    stage = pathlib.Path(stage)
    cfg = results.config
    files.write_json(stage / "config.json", _config.to_dict(cfg))
    files.write_atomic(stage / "results.json", results.to_json() + "\n")
    files.write_atomic(stage / "table.md", results.table_markdown() + "\n")
    art = results.artifacts
    if art and cfg.exports:
        _write_models(stage / "models", art)
    if art and cfg.figures:
        write_figures(results, stage / "figures")
    return stage


def _write_models(mdir: pathlib.Path, art: dict[str, Any]) -> None:

    grid = art["grid"]
    for name in ("lander", "rover", "combined"):
        model = np.asarray(art[name].model)
        export.save_model_npz(mdir / f"{name}.npz", model, grid, scenario=name)
        export.save_ply(mdir / f"{name}.ply", model, grid)
    truth = np.where(art["truth"], OCCUPIED, 0).astype(np.uint8)
    export.save_model_npz(mdir / "truth.npz", truth, grid, scenario="truth")
    export.save_ply(mdir / "truth.ply", truth, grid)


def write_figures(results, fdir) -> list[pathlib.Path]:
    """Every figure of the run directory (paper Figs. 3, 5-8 and the coverage curves)."""

    fdir = pathlib.Path(fdir)
    art, cfg, s = results.artifacts, results.config, results.summary
    scene, grid = art["scene"], art["grid"]
    crater = scene.config.pit_undercut < 0  # a bowl crater (the polar preset), not a pit
    lander, rover, plan, combined = art["lander"], art["rover"], art["plan"], art["combined"]
    out = []
    xs, ys, z = scene.heightmap(spacing=max(1.0, scene.config.spacing))
    out.append(plots.scene_top_view(
        xs, ys, z, scene.target_bounds, scene.pit_radius, fdir / "fig3_scene_top.png",
        keepout_width=cfg.rover.keepout_width_m,
        landing_site=np.asarray(lander.mission["lander"].landing_site)))
    executed = rover.execution is not None
    out.append(plots.path_over_model(
        rover.model, grid, rover.path, np.asarray(rover.poses.position)[:, :2],
        fdir / "fig6_naive_path.png",
        title=(f"Naive rover path ({rover.path_length_m:.0f} m"
               + (", executed on the true terrain" if executed else "")
               + ") over the rover model"),
        pit_radius=scene.pit_radius, keepout_width=cfg.rover.keepout_width_m,
        positions_label="scan positions"))
    out.append(plots.path_over_model(
        lander.model, grid, plan.path, np.asarray(plan.waypoints)[:, :2],
        fdir / "fig7_planned_path.png",
        title=f"Planned rover path ({plan.path_length_m:.0f} m) over the lander model",
        view_arrows=_view_arrows(plan), positions_label="waypoints",
        pit_radius=scene.pit_radius, keepout_width=cfg.rover.keepout_width_m,
        order_labels=True))
    out.append(plots.point_clouds(
        {"flyover (lander)": lander.model, "rover (naive)": rover.model,
         "flyover + informed rover": combined.model}, grid, fdir / "fig8_point_clouds.png"))
    curves = s["curves"]
    out.append(plots.coverage_curves(
        {"naive rover": (curves["naive"]["length_m"], curves["naive"]["coverage"]),
         "lander + informed rover": (curves["combined"]["length_m"],
                                     curves["combined"]["coverage"])},
        fdir / "coverage_vs_path.png",
        paper_points=None if crater else {
            "naive rover": (PAPER["rover"]["path_length_m"], PAPER["rover"]["coverage"]),
            "lander + informed rover": (PAPER["combined"]["path_length_m"],
                                        PAPER["combined"]["coverage"])}))
    out += _budget_figure(plots, fdir, s)
    out += _terrain_figures(plots, fdir, art, cfg, scene, grid)
    out += _shadow_figures(plots, fdir, art, results.summary.get("shadows"), scene)
    out += localized.write_figures(art.get("localization"), grid, scene, fdir)
    # Fig. 5: a rover's-eye camera image of the skylight edge, and a lander view. The sun is
    # 25 deg up in the east-north-east, behind the rover (which looks west across the pit),
    # so the far wall is lit down to where the near rim's shadow falls.

    bvh, sun = art["bvh"], sun_direction(70.0, 25.0)  # azimuth clockwise from north
    r_edge = scene.pit_radius + cfg.rover.keepout_width_m
    z_edge = float(scene.terrain_height(np.array([[r_edge, 0.0]]))[0]) + cfg.rover.mast_height_m
    pose = make_pose([r_edge, 0.0, z_edge], 180.0, -12.0)
    img = render(bvh, pose, ROVER_CAMERA, sun, resolution=400, backend=cfg.backend)
    out.append(plots.image(img, fdir / "fig5_rover_view.png",
                           title=f"Rover's-eye view of the {'crater' if crater else 'skylight'}"
                                 " edge (Lambertian, shadows)"))
    lmission = lander.mission["lander"]
    poses = lmission.poses
    i = int(np.argmin(np.linalg.norm(np.asarray(lmission.aims)[:, :2], axis=1)
                      + 1e-3 * np.arange(len(lmission.aims))))
    pose = type(poses)(*(np.asarray(f)[i] for f in poses))
    img = render(bvh, pose, LANDER_CAMERA, sun, resolution=400, backend=cfg.backend)
    out.append(plots.image(img, fdir / "lander_view.png",
                           title=f"Lander camera view, frame {i} (15 deg FOV)"))
    return out


def _budget_figure(plots, fdir, summary) -> list[pathlib.Path]:
    """budget.png: coverage within a route budget for the naive rover (alone) and the
    open- and closed-loop informed plans (with the lander), with the lander alone and the
    achievable bound (needs the oracle stage)."""
    curves = summary["curves"].get("budget")
    if not curves:
        return []
    labels = {"naive": "naive rover (rover alone)",
              "open": "lander + informed rover, open loop (paper)",
              "closed": "lander + informed rover, closed loop"}
    sc = summary["scenarios"]
    levels = {"lander alone": (sc["lander"]["coverage"], "tab:gray"),
              "achievable bound (all candidate views)": (sc["oracle"]["coverage"], "k")}
    budget = (summary["plan"].get("budget") or {}).get("max_path_m")
    informed = [c for k, c in curves.items() if k != "naive"]
    zoom = None
    if informed:
        x1 = 1.05 * max(max(c["budget_m"]) for c in informed) + 1.0
        y0 = 100 * sc["lander"]["coverage"] - 2.0
        zoom = ((0.0, x1), (y0, min(100.0, 100 * sc["oracle"]["coverage"] + 2.0)))
    return [plots.budget_curves(
        {labels.get(k, k): (c["budget_m"], c["coverage"]) for k, c in curves.items()},
        fdir / "budget.png", levels=levels, zoom=zoom,
        title="Coverage against the rover's route budget (planned routes)"
        + (f"; this run's budget: {budget:.0f} m" if budget is not None else ""))]


def _view_arrows(plan) -> tuple[np.ndarray, np.ndarray]:
    """((v, 2) origins, (v, 2) unit pan directions) of the plan's views, for arrows.

    Views that differ only in tilt share an arrow.
    """
    xy = np.asarray(plan.views.position, dtype=np.float64).reshape(-1, 3)[:, :2]
    pan = np.asarray(plan.views.pan, dtype=np.float64).reshape(-1)
    if not len(pan):
        return np.zeros((0, 2)), np.zeros((0, 2))
    key = np.round(np.column_stack([xy, np.cos(pan), np.sin(pan)]), 4)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    return xy[first], np.column_stack([np.cos(pan[first]), np.sin(pan[first])])


def _shadow_figures(plots, fdir, art, record, scene) -> list[pathlib.Path]:
    """shadows.png (truth vs each model at the figure sun) and false_lit.png."""
    sh = art.get("shadows")
    if not sh or not record:
        return []
    names = {"truth": "truth (mesh)", "lander": "lander model", "rover": "naive rover model",
             "combined": "combined model"}
    fs = record["figure_sun"]
    out = [plots.shadow_maps(
        {names.get(k, k): v for k, v in sh["maps"].items()}, sh["extent"],
        fdir / "shadows.png", pit_radius=scene.pit_radius,
        title=f"Shadows at sun elevation {fs['elevation_deg']:g} deg, azimuth "
              f"{fs['azimuth_deg']:g} deg, truth: {record.get('truth', 'box')} (models: UNSEEN "
              f"voxels as unknown)")]
    styles = {"lander": "C0", "rover": "C1", "combined": "C2"}
    curves = {}
    for name, pol in record["models"].items():
        c = styles.get(name, "C3")
        curves[f"{names.get(name, name)}, UNSEEN unknown"] = (pol["unknown"]["false_lit_rate"],
                                                              f"{c}-")
        curves[f"{names.get(name, name)}, UNSEEN empty"] = (pol["empty"]["false_lit_rate"],
                                                            f"{c}--")
        far = (record.get("far_field") or {}).get("models", {}).get(name)
        if far is not None:
            curves[f"{names.get(name, name)} + far field, UNSEEN unknown"] = (
                far["unknown"]["false_lit_rate"], f"{c}:")
    out.append(plots.false_lit_curve(
        record["elevations_deg"], curves, fdir / "false_lit.png",
        title=f"Shadow predicted lit, mean over {len(record['azimuths_deg'])} azimuths"))
    return out


def _terrain_figures(plots, fdir, art, cfg, scene, grid) -> list[pathlib.Path]:
    """The terrain-aware rover's figures: each executed drive over its planning hazard map
    (true hazards found on the ground marked), and the tour before / after optimisation."""
    out = []
    for key, label in (("combined", "Informed rover, planned on the lander model's hazard "
                                    "map"),
                       ("rover", "Naive rover (no prior map)")):
        ex = art[key].execution
        if ex is None:
            continue
        d = ex["drive"]
        pm, tm = ex["plan_map"], ex["true_map"]
        classes = plots.hazard_classes(pm.flags, pm.cost, tm.cost)
        f = ex["frame"]
        extent = (f.x0 - f.cell / 2, f.x0 + (f.nx - 0.5) * f.cell, f.y0 - f.cell / 2,
                  f.y0 + (f.ny - 0.5) * f.cell)
        out.append(plots.hazard_drive(
            classes, extent, fdir / f"terrain_{'informed' if key == 'combined' else 'naive'}"
            ".png", planned=d.planned_path, executed=d.path, reroutes=d.reroute_xy,
            stops=d.stops, title=f"{label}: planned vs executed ({d.hazard_cells_crossed} "
            "true hazard cells crossed)"))
    tour = art["plan"].tour
    if tour and "optimized" in tour.get("orders", {}):
        solver = "fast-tsp" if tour.get("solver") == "fast-tsp" else "2-opt + Or-opt"
        orders = {"nearest neighbour (paper)": (tour["orders"]["nn"], tour["nn_m"]),
                  f"optimized ({solver})": (tour["orders"]["optimized"], tour["optimized_m"])}
        ref = tour.get("reference_m")
        out.append(plots.tour_plot(
            tour["points"], orders, fdir / "tour.png",
            title="Informed rover tour before / after optimisation"
            + (f" (fast-tsp: {ref:.0f} m)" if ref is not None else "")
            + "\nlegs drawn straight, lengths along the planning map's geodesics",
            pit_radius=scene.pit_radius, keepout_width=cfg.rover.keepout_width_m))
    return out
