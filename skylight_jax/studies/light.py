"""Sensors compared under light: LIDAR, stereo and both, at several suns and LIDAR ranges.

The paper's claim (section 3.1): "active sensing is needed to peer into shadowed regions,
but active sensors are range-limited by available power and lack the high resolution of
cameras". `compare_sensors` measures it on the views a rover took (the naive path's, the
informed plan's): the rover's LIDAR rescanned at each power-limited range, its stereo pair
(`sensing.stereo`) rendered at each sun elevation, each carved by THE traversal
(`traversal.carve`), and three models per (range, sun): LIDAR only, stereo only, LIDAR +
stereo, each on top of a prior model (the lander's, for the informed rover). The models of
two sensors are merged by the voxel states' maximum: the OCCUPIED set is the union of the
two sensors' returns, exactly what one joint carve gives, so coverage and the accuracy of
OCCUPIED voxels do not depend on the merge (only EMPTY voxels behind a return may differ).

Per model: coverage (the paper's metric), coverage of the pit's floor and walls, surface
accuracy of the OCCUPIED voxels (RMS and 95th percentile distance of their centres to the
true mesh; `accuracy.surface_error`) and the false-occupied share (`accuracy.
false_occupied_rate`). Per sun, **appearance coverage**: for each true surface voxel the
finest ground sample distance at which a camera of the pair (the left one) imaged it while
it was lit, GSD = range x the pixel's angle (m / pixel across the ray; `pixel_gsd`), reported
as the share of the true surface imaged at <= each of `GSD_THRESHOLDS_M`. Per sun, the
stereo checks against the ray caster: the share of lit, textured pixels that both cameras
see whose SGBM disparity is within 1 px of the true one, and the measured depth error against
the model ``sigma_z = z**2 sigma_d / (f b)`` per depth bin.

Host functions; the casting, carving and distances go through the package's kernels.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.experiment.scenarios import scan_frames
from skylight_jax.localization import accuracy
from skylight_jax.sensing import camera, sensors, stereo
from skylight_jax.terrain import illumination
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

__all__ = [
    "SUN_ELEVATIONS_DEG",
    "LIDAR_RANGES_M",
    "GSD_THRESHOLDS_M",
    "DEPTH_BINS_M",
    "pixel_gsd",
    "finest_gsd",
    "appearance_shares",
    "model_metrics",
    "voxel_distances",
    "StereoChecks",
    "compare_sensors",
]

# Issue 22: suns from the polar grazing 3 deg to a high 60 deg; the rover LIDAR's 120 m
# assumption (`sensors.ROVER_LIDAR`) and shorter, power-limited ranges.
SUN_ELEVATIONS_DEG = (3.0, 10.0, 30.0, 60.0)
LIDAR_RANGES_M = (120.0, 60.0, 30.0)
GSD_THRESHOLDS_M = (0.2, 0.5, 1.0)
DEPTH_BINS_M = (2.0, 5.0, 10.0, 20.0, 40.0)


def pixel_gsd(depth, fov_deg: float, cols: int):
    """Ground sample distance (m / pixel across the ray) of pixels at range `depth` metres
    of a pinhole camera with `cols` columns over `fov_deg` degrees: depth x pixel angle."""
    return np.asarray(depth, np.float64) * (2.0 * math.tan(math.radians(fov_deg) / 2.0) / cols)


def finest_gsd(grid: VoxelGrid, points, gsd, keep, out=None) -> np.ndarray:
    """The finest GSD per voxel: (grid.size,) float32 m / pixel, inf where never imaged.

    points: (n, 3) metres, the surface points pixels imaged; gsd: (n,) their GSD; keep: (n,)
    bool, the pixels that count (lit, on the surface). out: a previous result to update.
    """
    out = np.full(grid.size, np.inf, np.float32) if out is None else out
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    keep = np.asarray(keep, bool).reshape(-1) & np.all(np.isfinite(pts), axis=1)
    ijk = grid.index(pts[keep])
    inside = grid.inside(ijk)
    ids = grid.flat(ijk[inside])
    np.minimum.at(out, ids, np.asarray(gsd, np.float32).reshape(-1)[keep][inside])
    return out


def appearance_shares(finest, truth, thresholds=GSD_THRESHOLDS_M) -> dict:
    """{threshold: share of the true surface voxels imaged lit at GSD <= threshold}."""
    t = np.asarray(truth, bool).reshape(-1)
    f = np.asarray(finest).reshape(-1)[t]
    return {float(g): float(np.mean(f <= g)) if f.size else 0.0 for g in thresholds}


def model_metrics(model, truth, grid: VoxelGrid, scene, masks: dict | None = None,
                  distances=None) -> dict:
    """Coverage (and per region of `masks`), surface accuracy of the OCCUPIED voxels (RMS and
    p95 distance of their centres to the true mesh, metres, capped at 4 voxels) and the
    false-occupied share.

    distances: optional (ids (k,) sorted flat voxel ids, d (k,) metres) of a superset of the
    OCCUPIED voxels (`voxel_distances`), so that many models of one scene share one search.
    """
    model = np.asarray(model)
    out = {"coverage": float(traversal.coverage(model, truth))}
    for name, m in (masks or {}).items():
        out[f"coverage_{name}"] = float(traversal.coverage(model, truth, m))
    occ = np.flatnonzero(model.reshape(-1) == traversal.OCCUPIED)
    if len(occ):
        ids, dist = voxel_distances(grid, scene, occ) if distances is None else distances
        d = dist[np.searchsorted(ids, occ)]
        out.update(rms_m=float(np.sqrt(np.mean(d * d))), p95_m=float(np.percentile(d, 95)))
    else:
        out.update(rms_m=float("nan"), p95_m=float("nan"))
    out["false_occupied"] = float(accuracy.false_occupied_rate(model, truth))
    out["occupied_voxels"] = int(len(occ))
    return out


def voxel_distances(grid: VoxelGrid, scene, ids) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique ids (k,), distances (k,) metres) from the centres of the flat voxel ids
    to the true mesh (`accuracy.surface_distances`, capped at 4 voxels)."""
    ids = np.unique(np.asarray(ids, np.int64))
    if ids.size == 0:
        return ids, np.zeros(0)
    centres = grid.voxel_centers(grid.unflat(ids))
    return ids, accuracy.surface_distances(centres, scene.mesh.vertices, scene.mesh.faces,
                                           max_dist=4.0 * grid.voxel_size)


@dataclasses.dataclass
class StereoChecks:
    """The stereo pair against the ray caster, accumulated over views (one sun).

    pixels: lit, textured pixels both cameras see with a true disparity in SGBM's range;
    within_1px: of those, with an SGBM disparity within 1 px of the truth; matched: with any
    disparity. depth samples (every `stride`-th valid return): true depth z and error.
    """

    stride: int = 7
    pixels: int = 0
    within_1px: int = 0
    matched: int = 0
    z: list = dataclasses.field(default_factory=list)
    err: list = dataclasses.field(default_factory=list)

    def add(self, disp, truth, both, radiance, left, depth_z, valid_z, cfg):
        cols = cfg.camera.spec.shape[1]
        sel = ((radiance > 0) & stereo.texture_mask(left, cfg) & both
               & (truth < cfg.num_disparities)
               & (np.arange(cols)[None, None, :] >= cfg.num_disparities))
        ok = sel & np.isfinite(disp)
        self.pixels += int(sel.sum())
        self.matched += int(ok.sum())
        self.within_1px += int((np.abs(np.where(ok, disp - truth, np.inf)) <= 1.0).sum())
        zt = depth_z.reshape(-1)
        v = valid_z.reshape(-1) & np.isfinite(zt)
        zm = cfg.focal_px * cfg.baseline_m / np.where(v, disp.reshape(-1), 1.0)
        idx = np.flatnonzero(v)[::self.stride]
        self.z.append(zt[idx])
        self.err.append(zm[idx] - zt[idx])

    def record(self, cfg) -> dict:
        z = np.concatenate(self.z) if self.z else np.zeros(0)
        e = np.concatenate(self.err) if self.err else np.zeros(0)
        bins = []
        for lo, hi in zip(DEPTH_BINS_M[:-1], DEPTH_BINS_M[1:], strict=True):
            m = (z >= lo) & (z < hi)
            if m.sum() < 20:
                continue
            model = float(np.sqrt(np.mean(stereo.depth_sigma(z[m], cfg) ** 2)))
            rms = float(np.sqrt(np.mean(e[m] ** 2)))
            robust = float(1.4826 * np.median(np.abs(e[m] - np.median(e[m]))))
            bins.append({"z_m": [lo, hi], "n": int(m.sum()), "model_sigma_m": model,
                         "rms_m": rms, "robust_sigma_m": robust, "bias_m": float(np.median(e[m])),
                         "rms_over_model": rms / model, "robust_over_model": robust / model})
        share = self.within_1px / self.pixels if self.pixels else float("nan")
        return {"pixels": self.pixels, "within_1px": share,
                "matched": self.matched / self.pixels if self.pixels else float("nan"),
                "depth_bins": bins}


def _subset(poses, idx):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], poses)


def _stereo_pass(bvh, surface, grid, heads, cfg: stereo.StereoConfig, sun, key, *, backend,
                 batch, timings, check: bool = True):
    """All views of one rover at one sun: the stereo model, the finest-GSD field and the
    checks against the ray caster."""
    m = int(np.shape(heads.pan)[0])
    model = None
    finest = None
    checks = StereoChecks()
    rows, cols = cfg.camera.spec.shape
    t_scan = t_carve = t_check = 0.0
    for c, s in enumerate(range(0, m, batch)):
        sub = _subset(heads, np.arange(s, min(m, s + batch)))
        t0 = time.perf_counter()
        sc = stereo.scan_stereo(bvh, surface, sub, cfg, sun, jax.random.fold_in(key, c),
                                backend=backend, pairs_per_call=batch)
        t1 = time.perf_counter()
        model = traversal.carve(grid, sc.origins, sc.points, model=model, valid=sc.valid)
        jax.block_until_ready(model)
        t2 = time.perf_counter()
        fr = sc.frames
        left, _ = stereo.pair_poses(sub, cfg)
        d = np.asarray(jax.vmap(lambda p: sensors.ray_directions(p, cfg.camera.spec))(left),
                       np.float64)
        t = fr.depth.reshape(d.shape[:2]).astype(np.float64)
        pts = np.asarray(left.position, np.float64)[:, None, :] + np.where(
            np.isfinite(t), t, 0.0)[..., None] * d
        gsd = pixel_gsd(t, cfg.camera.fov_deg, cols)
        finest = finest_gsd(grid, pts.reshape(-1, 3), gsd, (fr.radiance > 0).reshape(-1),
                            finest)
        if check:
            truth_d, both = stereo.true_disparity(bvh, sub, fr.depth, cfg, backend=backend)
            z = cfg.focal_px * cfg.baseline_m / truth_d
            checks.add(sc.disparity, truth_d, both, fr.radiance, fr.left, z,
                       np.isfinite(sc.disparity) & both, cfg)
        t_check += time.perf_counter() - t2
        t_scan += t1 - t0
        t_carve += t2 - t1
    timings.update(stereo_scan_s=t_scan, stereo_carve_s=t_carve, checks_s=t_check)
    if model is None:
        model = np.zeros(grid.shape, np.uint8)
        finest = np.full(grid.size, np.inf, np.float32)
    return np.asarray(model), finest, checks.record(cfg)


def compare_sensors(scene, bvh, grid: VoxelGrid, truth, rovers: dict, cfg: stereo.StereoConfig,
                    *, lidar: sensors.LidarSpec = sensors.ROVER_LIDAR,
                    ranges_m=LIDAR_RANGES_M, elevations_deg=SUN_ELEVATIONS_DEG,
                    azimuth_deg: float = 180.0, albedo: camera.AlbedoConfig = stereo.ROVER_ALBEDO,
                    masks: dict | None = None, backend: str = "auto", batch: int = 16,
                    key=None, check: bool = True, progress=print) -> dict:
    """The sensor comparison for each rover: {"rovers": {name: {"lidar": {range: {metrics,
    "scan_s", "carve_s"}}, "stereo": {elevation: {metrics, "appearance", "checks",
    timings}}, "both": {range: {elevation: metrics}}, "views": m}}, "settings": ...}.

    rovers: {name: (head poses (m,), prior model (nx, ny, nz) uint8 or None)}: the views
    (LIDAR and stereo share the pan-tilt head's pose) and the model the rover's data add to
    (the lander's for an informed rover). ranges_m: LIDAR max ranges; elevations_deg: suns,
    all from azimuth_deg (degrees clockwise from north). masks: regions for coverage
    (`traversal.region_masks`). key: the cameras' noise (None: ``PRNGKey(cfg.seed)``).
    check: also check every pair against the ray caster (`StereoChecks`; one more cast per
    pixel). "appearance_1000px" scales the GSDs to the paper's 1000 px camera (the voxels
    those pixels saw, at 1000 px's finer GSD: what a run at a lower resolution stands for).
    """
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    surface = camera.make_surface(scene, bvh, albedo)
    out = {}
    for r_i, (name, (heads, prior)) in enumerate(rovers.items()):
        prior = np.zeros(grid.shape, np.uint8) if prior is None else np.asarray(prior)
        m = int(np.shape(heads.pan)[0])
        rec = {"views": m, "lidar": {}, "stereo": {}, "both": {}}
        lidar_models, stereo_models = {}, {}
        for rng in ranges_m:
            spec = dataclasses.replace(lidar, max_range=float(rng))
            t0 = time.perf_counter()
            scans = scan_frames(bvh, heads, spec, backend=backend)
            t1 = time.perf_counter()
            mod = np.asarray(traversal.carve(grid, scans[0], scans[1], valid=scans[2]))
            t2 = time.perf_counter()
            lidar_models[rng] = np.maximum(mod, prior)
            rec["lidar"][rng] = {"scan_s": t1 - t0, "carve_s": t2 - t1}
            progress(f"{name}: lidar {rng:g} m: {m} views ({t1 - t0:.1f} s scan, "
                     f"{t2 - t1:.1f} s carve)")
        for e_i, el in enumerate(elevations_deg):
            sun = illumination.sun_direction(azimuth_deg, el)
            timings = {}
            smod, finest, checks = _stereo_pass(
                bvh, surface, grid, heads, cfg, sun, jax.random.fold_in(key, 100 * r_i + e_i),
                backend=backend, batch=batch, timings=timings, check=check)
            stereo_models[el] = np.maximum(smod, prior)
            scale = cfg.camera.spec.shape[1] / stereo.ROVER_STEREO_CAMERA.spec.shape[1]
            rec["stereo"][el] = {"appearance": appearance_shares(finest, truth),
                                 "appearance_1000px": appearance_shares(finest * scale, truth),
                                 "checks": checks, **timings}
            progress(f"{name}: stereo sun {el:g} deg: within 1 px "
                     f"{checks['within_1px']:.3f} ({timings['stereo_scan_s']:.1f} s scan)")
        t0 = time.perf_counter()
        union = np.zeros(grid.size, bool)
        for mod in (*lidar_models.values(), *stereo_models.values()):
            union |= mod.reshape(-1) == traversal.OCCUPIED
        dist = voxel_distances(grid, scene, np.flatnonzero(union))
        for rng, mod in lidar_models.items():
            rec["lidar"][rng].update(model_metrics(mod, truth, grid, scene, masks, dist))
        for el, mod in stereo_models.items():
            rec["stereo"][el].update(model_metrics(mod, truth, grid, scene, masks, dist))
            for rng, lmod in lidar_models.items():
                rec["both"].setdefault(rng, {})[el] = model_metrics(
                    np.maximum(lmod, mod), truth, grid, scene, masks, dist)
        rec["metrics_s"] = time.perf_counter() - t0
        progress(f"{name}: metrics {rec['metrics_s']:.1f} s")
        out[name] = rec
    settings = {"resolution": cfg.camera.resolution, "fov_deg": cfg.camera.fov_deg,
                "baseline_m": cfg.baseline_m, "focal_px": cfg.focal_px,
                "num_disparities": cfg.num_disparities, "mode": cfg.mode,
                "block_size": cfg.block_size, "sigma_d_px": cfg.sigma_d_px,
                "range_m": [cfg.min_range_m, cfg.max_range_m], "azimuth_deg": azimuth_deg,
                "lidar_resolution": lidar.shape[1], "albedo_detail_octaves": albedo.detail_octaves}
    return {"rovers": out, "settings": settings}
