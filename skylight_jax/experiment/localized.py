"""The models on estimated poses (issue 21, parts 4-5; beyond the paper, whose section 7
names localization as future work).

With ``localization.poses = "estimated"`` the runner adds one stage, `run_estimated`, after
the three scenarios on ground-truth poses, and builds the same three models again from what
the robots would know of their poses:

1. The lander: its camera's frames on the true descent (`camera.render_frames`, co-located
   with the flash LIDAR and pointed with it), its trajectory from them
   (`features.track_descent`: PnP on LIDAR-backed features from a terrain-relative-navigation
   fix of frame 0, dead reckoning where a frame has no usable reference, the reason
   recorded) and Fig. 4's mosaic of the first raster cycle over the pit. The lander model is
   carved from the same LIDAR returns placed with the ESTIMATED poses.
2. The rovers believe they stand where they planned to; they really stand there less their
   dead-reckoning error: the lander's landing-site error at the start (they deploy from it),
   then `noise.odometry_drift` along the traverse. Their scans are cast from the true poses,
   placed with the believed ones and, with ``register``, registered one by one to the
   estimated lander model's LIDAR returns (`registration.register_sequence`) before carving.
   The naive rover drives the ground-truth run's path; the informed rover's plan is made on
   the estimated lander model from the estimated landing site.
3. Per model (lander, naive rover, lander + informed rover), ground-truth poses beside
   estimated ones: coverage, the distance of the OCCUPIED voxel centres to the true mesh (RMS,
   95th percentile; a perfect model's is that of points spread over a voxel, ~0.3 voxel) and
   the false-occupied share (OCCUPIED farther than one voxel from the truth).

A frame that cannot be localized (too few features, a failed PnP, a registration that does
not converge or diverges) keeps a finite pose by a stated fallback and is counted, never an
exception or a NaN pose. Host code calling the jitted kernels of `voxels`, `localization`
and `planning`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core.checks import NOISE_BOUNDS, SEED_MAX, choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import plots
from skylight_jax.experiment.scenarios import scan_frames
from skylight_jax.localization import accuracy, features, registration
from skylight_jax.planning import views as planning
from skylight_jax.sensing import camera, noise, sensors
from skylight_jax.terrain import illumination
from skylight_jax.voxels import traversal
from skylight_jax.voxels.traversal import OCCUPIED

__all__ = [
    "POSE_SOURCES",
    "REGISTRATION_STATUS",
    "LocalizationConfig",
    "check",
    "anchor_fix",
    "mosaic_frames",
    "pose_at",
    "frame_distances",
    "place_frames",
    "drive_estimated",
    "model_accuracy",
    "run_estimated",
    "table_lines",
    "write_figures",
]

POSE_SOURCES = ("truth", "estimated")
# Per rover frame: registered (converged: the correction is applied) or a fallback to the
# odometry pose: not_converged (the iteration budget ran out), few_inliers (too few
# correspondences), rejected (a correction beyond the odometry's plausible drift) or
# diverged (non-finite); "off" without registration.
REGISTRATION_STATUS = ("registered", "not_converged", "few_inliers", "rejected", "diverged",
                       "off")


@dataclasses.dataclass(frozen=True)
class LocalizationConfig:
    """Where the models' poses come from, and the sensors that estimate them.

    poses: "truth" (the paper's perfect poses; no localization stage runs) or "estimated"
        (the three models are also built on estimated poses, beside the truth-pose ones).
    camera: the lander camera (`camera.CameraConfig`); its fov_deg must be the lander
        LIDAR's (the two are co-located and pointed together).
    features: the feature detector ("sift" or "orb"), matcher and robust fits
        (`features.FeatureConfig`).
    sun_azimuth_deg: the sun's azimuth for the camera, degrees clockwise from north
        (assumption: 180, the south; the lander flies east).
    sun_elevation_deg: the sun's elevation, degrees in (0, 90] (assumption: 30).
    anchor_m: residual of the terrain-relative-navigation fix of the first frame, metres
        (assumption: 0.5; the paper's 30 m is trajectory following, not knowledge).
    anchor_deg: its attitude residual, degrees (assumption: 0.02).
    landing_fix_m: residual of a landing-point fix of the last frame, metres (None: no fix).
    drift_pos_sigma: the rovers' odometry position random walk, m / sqrt(m) per axis.
    drift_heading_sigma_deg: their heading random walk, deg / sqrt(m).
    register: register every rover scan to the estimated lander model before it is carved.
    seed: seed of the anchor errors, the rovers' drift and the camera noise, an integer in
        [0, 2**31 - 1] (the run's `seed` draws the LIDAR noise only).
    """

    poses: str = "truth"
    camera: camera.CameraConfig = camera.CameraConfig()
    features: features.FeatureConfig = features.FeatureConfig()
    sun_azimuth_deg: float = 180.0
    sun_elevation_deg: float = 30.0
    anchor_m: float = 0.5
    anchor_deg: float = 0.02
    landing_fix_m: float | None = None
    drift_pos_sigma: float = 0.0
    drift_heading_sigma_deg: float = 0.0
    register: bool = True
    seed: int = 0

    def __post_init__(self):
        c = "LocalizationConfig"
        choice(c, "poses", self.poses, POSE_SOURCES)
        for name, cls in (("camera", camera.CameraConfig), ("features", features.FeatureConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{c}.{name} must be a {cls.__name__}, got "
                                  f"{type(getattr(self, name)).__name__}")
        number(c, "sun_azimuth_deg", self.sun_azimuth_deg, 0.0, 360.0, unit="degrees")
        number(c, "sun_elevation_deg", self.sun_elevation_deg, 0.0, 90.0, lo_open=True,
               unit="degrees")
        number(c, "anchor_m", self.anchor_m, 0.0, 100.0, unit="metres")
        number(c, "anchor_deg", self.anchor_deg, 0.0, 10.0, unit="degrees")
        if self.landing_fix_m is not None:
            number(c, "landing_fix_m", self.landing_fix_m, 0.0, 100.0, unit="metres")
        for name, key in (("drift_pos_sigma", "odo_pos_sigma"),
                          ("drift_heading_sigma_deg", "odo_heading_sigma_deg")):
            lo, hi, unit = NOISE_BOUNDS[key]
            number(c, name, getattr(self, name), lo, hi, unit=unit)
        if not isinstance(self.register, bool):
            raise ConfigError(f"{c}.register must be true or false, got {self.register!r}")
        number(c, "seed", self.seed, 0, SEED_MAX, integer=True)


def check(cfg) -> None:
    """Refuses an `ExperimentConfig` whose localization cannot run (one-line ConfigError)."""
    lc = cfg.localization
    if lc.camera.fov_deg != cfg.lander_lidar.fov_deg:
        raise ConfigError(f"localization.camera.fov_deg must equal lander_lidar.fov_deg "
                          f"({cfg.lander_lidar.fov_deg:g}: the camera is co-located with the "
                          f"flash LIDAR), got {lc.camera.fov_deg:g}")
    if lc.poses == "estimated" and (cfg.planner.mode != "open" or cfg.terrain.execute):
        raise ConfigError("localization.poses=estimated needs planner.mode=open and "
                          "terrain.execute=false (the estimated-pose rovers are not driven "
                          f"on terrain nor re-planned), got planner.mode={cfg.planner.mode}, "
                          f"terrain.execute={str(cfg.terrain.execute).lower()}")


# ----------------------------------------------------------------------------------------------
# Helpers (also used by experiments/lander_camera.py and experiments/localization.py)
# ----------------------------------------------------------------------------------------------


def _rotation(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def anchor_fix(true_pose, pos_m: float, att_deg: float, seed: int) -> sensors.Pose:
    """The terrain-relative-navigation fix of one pose: position off by `pos_m` metres and
    attitude by `att_deg` degrees, in seeded random directions (host)."""
    rng = np.random.default_rng(seed)
    R, C = camera.world_to_camera(true_pose)
    dp = rng.normal(size=3)
    dr = _rotation(rng.normal(size=3), math.radians(att_deg))
    return camera.pose_from_camera(R @ dr, C + pos_m * dp / np.linalg.norm(dp))


def pose_at(poses, i) -> sensors.Pose:
    """Frame i of a `sensors.Pose` (m,), as numpy values."""
    return sensors.Pose(*(np.asarray(x)[i] for x in poses))


def mosaic_frames(aims, center, radius: float, n: int = 9) -> list[int]:
    """Fig. 4's frames: the first run of `n` consecutive frames aimed within `radius` metres
    of `center` (the pit raster: the highest such frames have the largest footprints, so
    neighbouring aims overlap most); the longest run if none is that long.

    aims: (m, 2) or (m, 3) metres, each frame's aim point; center: (2,) metres.
    """
    aims = np.asarray(aims, np.float64)[:, :2]
    on = np.linalg.norm(aims - np.asarray(center, np.float64)[:2], axis=1) < radius
    best, run = [], []
    for k in range(len(aims)):
        run = run + [k] if on[k] else []
        if len(run) > len(best):
            best = list(run)
        if len(best) == n:
            break
    return best


def frame_distances(positions, path_length: float) -> np.ndarray:
    """(m,) metres travelled up to each frame: straight legs between frame positions (m, 2+),
    scaled so the total equals the mission's keep-out-aware path length (the legs that skirt
    the pit are longer than their chords)."""
    positions = np.asarray(positions, np.float64)
    legs = np.r_[0.0, np.linalg.norm(np.diff(positions, axis=0), axis=1)]
    total = legs.sum()
    scale = path_length / total if total > 0 and path_length > 0 else 1.0
    return np.cumsum(legs) * scale


def place_frames(points, R_true, C_true, R_est, C_est):
    """A scan's frames as placed with estimated poses: each frame's returns moved rigidly
    from its true camera pose to its estimated one (numpy); the sensor sits at the camera
    centre.

    points: (m * n, 3) metres, frames in order (an invalid ray's point is its origin);
    R_*: (m, 3, 3) world-to-camera rotations; C_*: (m, 3) camera centres.
    Returns (origins, points) (m * n, 3) float32.
    """
    m = len(C_true)
    p = np.asarray(points, np.float64).reshape(m, -1, 3)
    M = np.einsum("kji,kjl->kil", R_est, R_true)  # R_est^T R_true
    placed = np.einsum("kij,knj->kni", M, p - C_true[:, None]) + C_est[:, None]
    o = np.broadcast_to(C_est[:, None], placed.shape)
    return o.reshape(-1, 3).astype(np.float32), placed.reshape(-1, 3).astype(np.float32)


def _finite_track(track: features.Track, Rc, Cc) -> tuple[np.ndarray, np.ndarray, int]:
    """(R, C, fixed): the track with any non-finite frame replaced by the frame before it
    moved by the commanded motion (`track_descent` promises none; this keeps the promise
    for the models whatever happens upstream)."""
    R, C = track.R.copy(), track.C.copy()
    fixed = 0
    for k in range(len(C)):
        if np.all(np.isfinite(R[k])) and np.all(np.isfinite(C[k])):
            continue
        fixed += 1
        if k == 0:
            R[k], C[k] = Rc[0], Cc[0]
        else:
            R[k] = Rc[k] @ Rc[k - 1].T @ R[k - 1]
            C[k] = C[k - 1] + Cc[k] - Cc[k - 1]
    return R, C, fixed


# ----------------------------------------------------------------------------------------------
# The stage
# ----------------------------------------------------------------------------------------------


def _registration_settings(voxel_size: float, gate_m: float = math.inf):
    """(reference keywords, `RegistrationConfig`) scaled to the voxel. Settings of
    experiments/localization.py's study: a reference coarser than the lander returns'
    spacing, a per-frame budget of 512 points and 8 associations, and an odometry prior,
    because a frame of flat ground cannot fix the along-ground position; gate_m: the largest
    correction accepted (`RegistrationConfig.max_correction`)."""
    cell = max(1.5, 1.5 * voxel_size)
    ref_kw = dict(spacing=voxel_size / 2, cell_size=cell, normal_radius=cell)
    return ref_kw, registration.RegistrationConfig(
        max_dist=cell, min_inliers=100, max_points=512, max_outer=8, inner_steps=6,
        tol_trans=2e-3, tol_rot_deg=0.01, prior_weight=1e-2, min_inlier_fraction=0.5,
        max_correction=gate_m)


def _gate(cfg, path_length: float, start_error) -> float:
    """The largest plausible dead-reckoning error of a traverse, metres: 3 sigma of the
    position walk in 3-D over the whole path, the heading walk's 3 sigma turned over the
    rover lidar's range, the start error and one voxel."""
    lc = cfg.localization
    walk = 3.0 * lc.drift_pos_sigma * math.sqrt(3.0 * max(path_length, 0.0))
    turn = 3.0 * math.radians(lc.drift_heading_sigma_deg) * math.sqrt(max(path_length, 0.0))
    return (walk + turn * cfg.rover_lidar.max_range + float(np.linalg.norm(start_error))
            + cfg.voxel_size)


def _stats(err) -> dict:
    err = np.asarray(err, np.float64)
    if not err.size:
        return {"mean": None, "rms": None, "p95": None, "max": None, "final": None}
    return {"mean": float(err.mean()), "rms": float(np.sqrt(np.mean(err ** 2))),
            "p95": float(np.percentile(err, 95)), "max": float(err.max()),
            "final": float(err[-1])}


def _register(ref, points, valid, reg_cfg):
    """Each frame registered on its own from its odometry pose, with the fallbacks:
    (rotvec (m, 3), translation (m, 3), status (m,) int into REGISTRATION_STATUS, residual
    (m,) metres). Only a converged correction is applied; any other frame keeps its
    odometry pose (a zero correction), so one bad frame never carries into the next."""
    valid = np.asarray(valid, bool)
    m = len(valid)
    rv, tr = np.zeros((m, 3)), np.zeros((m, 3))
    conv, inliers, residual = np.zeros(m, bool), np.zeros(m, np.int64), np.full(m, np.nan)
    some = np.flatnonzero(valid.sum(axis=1) >= reg_cfg.resolved().min_inliers)
    if len(some):  # a frame with too few returns is not registered at all (few_inliers)
        fit = registration.register_many(ref, np.asarray(points)[some], valid[some],
                                         config=reg_cfg)
        rv[some] = np.asarray(fit.rotvec, np.float64)
        tr[some] = np.asarray(fit.translation, np.float64)
        conv[some] = np.asarray(fit.converged, bool)
        inliers[some] = np.asarray(fit.inliers)
        residual[some] = np.asarray(fit.residual, np.float64)
    few = inliers < reg_cfg.resolved().min_inliers
    finite = np.all(np.isfinite(rv), axis=1) & np.all(np.isfinite(tr), axis=1)
    moved = np.linalg.norm(rv, axis=1) + np.linalg.norm(tr, axis=1) > 0
    status = np.select([~finite, conv, few, ~moved], [REGISTRATION_STATUS.index(s) for s in (
        "diverged", "registered", "few_inliers", "rejected")],
        REGISTRATION_STATUS.index("not_converged")).astype(np.int64)
    keep = (conv & finite)[:, None]
    return (np.where(keep, rv, 0.0), np.where(keep, tr, 0.0), status,
            np.where(np.isfinite(residual), residual, np.nan))


def drive_estimated(scene, bvh, cfg, believed, path_length: float, start_error, key, ref,
                    *, register: bool, scan_key=None):
    """One rover traverse on estimated poses.

    believed: `sensors.Pose` (m,) where the rover believes each view is taken (its plan).
    The true poses are those less the dead-reckoning error e (start_error (3,) metres at the
    start plus `noise.odometry_drift` along the traverse with the config's sigmas; key draws
    it), at the true ground height plus the mast. The scans, cast from the true poses
    (scan_key for a noisy rover lidar), are placed with the believed poses and, with
    `register`, registered to `ref` (a `registration.Reference`) and corrected.
    Returns {"scans": (origins, points, valid) flat, as carved; "drifted": the same before
    registration; "status" (m,); "residual_m" (m,); "true_positions" (m, 3);
    "error_drifted_m" (m,), "error_registered_m" (m,)}.
    """
    lc = cfg.localization
    pos = np.asarray(believed.position, np.float64).reshape(-1, 3)
    m, n = len(pos), cfg.rover_lidar.n_rays
    if m == 0:
        empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, bool))
        return {"scans": empty, "drifted": empty, "status": np.zeros(0, np.int64),
                "residual_m": np.zeros(0), "true_positions": np.zeros((0, 3)),
                "error_drifted_m": np.zeros(0), "error_registered_m": np.zeros(0)}
    dpos, dh = noise.odometry_drift(key, pos, lc.drift_pos_sigma,
                                    math.radians(lc.drift_heading_sigma_deg),
                                    distances=frame_distances(pos, path_length))
    e = np.asarray(dpos, np.float64) + np.asarray(start_error, np.float64)[None]
    dh = np.asarray(dh, np.float64)
    true_xy = pos[:, :2] - e[:, :2]
    true_z = np.asarray(scene.terrain_height(true_xy), np.float64) + cfg.rover.mast_height_m
    true_pos = np.concatenate([true_xy, true_z[:, None]], axis=1)
    e[:, 2] = pos[:, 2] - true_z  # the rover believes it stands exactly at its view
    true = believed._replace(position=jnp.asarray(true_pos, jnp.float32),
                             pan=jnp.asarray(np.asarray(believed.pan) - dh, jnp.float32))
    o, p, v = scan_frames(bvh, true, cfg.rover_lidar, backend=cfg.backend, key=scan_key)
    o_d, p_d = jax.vmap(noise.rigid_displace)(
        jnp.asarray(o.reshape(m, n, 3)), jnp.asarray(p.reshape(m, n, 3)),
        jnp.asarray(e, jnp.float32), jnp.asarray(dh, jnp.float32))
    v = v.reshape(m, n)
    o_d, p_d = np.asarray(o_d), np.asarray(p_d)
    if register:
        reg_cfg = _registration_settings(cfg.voxel_size,
                                         _gate(cfg, path_length, start_error))[1]
        rv, tr, status, residual = _register(ref, p_d, v, reg_cfg)
        move = jax.vmap(registration.apply_transform)
        rv, tr = jnp.asarray(rv, jnp.float32), jnp.asarray(tr, jnp.float32)
        o_c, p_c = (np.asarray(move(rv, tr, jnp.asarray(a))) for a in (o_d, p_d))
    else:
        status = np.full(m, REGISTRATION_STATUS.index("off"), np.int64)
        residual = np.full(m, np.nan)
        o_c, p_c = o_d, p_d
    flat = (lambda a: a.reshape(-1, 3))
    return {"scans": (flat(o_c), flat(p_c), v.reshape(-1)),
            "drifted": (flat(o_d), flat(p_d), v.reshape(-1)),
            "status": status, "residual_m": residual, "true_positions": true_pos,
            "error_drifted_m": np.linalg.norm(o_d[:, 0] - true_pos, axis=1),
            "error_registered_m": np.linalg.norm(o_c[:, 0] - true_pos, axis=1)}


def model_accuracy(models: dict, grid, truth, scene) -> dict:
    """Per model: coverage, surface error of its OCCUPIED voxel centres (RMS, 95th percentile,
    mean, share beyond the search reach of max(2 m, 3 voxels)), false-occupied share and
    OCCUPIED count; and "centres" (k, 3), "distances_m" (k,). The distances of every model
    are computed in one call (one compile).

    models: {name: (nx, ny, nz) uint8}. Returns {name: dict}.
    """
    reach = max(2.0, 3.0 * grid.voxel_size)
    ijk = {k: np.argwhere(np.asarray(v) == OCCUPIED) for k, v in models.items()}
    centres = {k: np.asarray(grid.voxel_centers(v), np.float64).reshape(-1, 3)
               for k, v in ijk.items()}
    flat = np.concatenate(list(centres.values()))
    d_all = (accuracy.surface_distances(flat, scene.mesh.vertices, scene.mesh.faces,
                                        max_dist=reach) if len(flat) else np.zeros(0))
    out, start = {}, 0
    for name, model in models.items():
        d = d_all[start:start + len(centres[name])]
        start += len(d)
        rec = {"coverage": float(traversal.coverage(model, truth)),
               "false_occupied": float(accuracy.false_occupied_rate(model, truth)),
               "occupied_voxels": int(len(d)), "surface_rms_m": None, "surface_p95_m": None,
               "surface_mean_m": None, "surface_beyond": None,
               "centres": centres[name], "distances_m": d}
        if len(d):
            rec.update(surface_rms_m=float(np.sqrt(np.mean(d * d))),
                       surface_p95_m=float(np.percentile(d, 95)),
                       surface_mean_m=float(d.mean()), surface_beyond=float(np.mean(d >= reach)))
        out[name] = rec
    return out


def _track_record(track, err, fixed) -> dict:
    status = [features.STATUS[s] for s in track.status]
    reasons = [features.REASONS[r] for r in track.reason]
    fb = [r for s, r in zip(status, reasons, strict=True) if s == "dead_reckoning"]
    path = err["path_m"]
    return {
        "frames": len(status), "status": status, "reason": reasons,
        "reference": track.reference.tolist(), "features": track.features.tolist(),
        "inliers": track.inliers.tolist(),
        "reproj_px": [float(v) if np.isfinite(v) else None for v in track.reproj_px],
        "path_m": path.tolist(), "position_error_m": err["position_m"].tolist(),
        "attitude_error_deg": err["attitude_deg"].tolist(),
        "pnp_frames": int(sum(s == "pnp" for s in status)),
        "fallbacks": len(fb), "fallback_reasons": {r: fb.count(r) for r in sorted(set(fb))},
        "nonfinite_fixed": int(fixed),
        "position_m": _stats(err["position_m"]), "attitude_deg": _stats(err["attitude_deg"]),
        "drift_m_per_100m": float((err["position_m"][-1] - err["position_m"][0])
                                  / max(float(path[-1]), 1e-9) * 100.0),
    }


def _mosaic_record(frames, root, Hs, pairs) -> dict:
    rows = [{"i": int(i), "j": int(j), "matches": int(s.matches), "inliers": int(s.inliers),
             "reproj_px": float(s.reproj_px), "corner_px": float(s.corner_px)}
            for i, j, s in pairs]
    ok = [r for r in rows if math.isfinite(r["reproj_px"])]
    corner = [r["corner_px"] for r in ok if math.isfinite(r["corner_px"])]
    return {"frames": [int(f) for f in frames], "root": int(root),
            "placed": int(sum(h is not None for h in Hs)), "pairs": rows,
            "median_reproj_px": float(np.median([r["reproj_px"] for r in ok])) if ok else None,
            "median_corner_px": float(np.median(corner)) if corner else None}


def _rover_record(drive) -> dict:
    st = [REGISTRATION_STATUS[s] for s in drive["status"]]
    res = drive["residual_m"]
    return {"frames": len(st), "status": st,
            "counts": {s: st.count(s) for s in REGISTRATION_STATUS if st.count(s)},
            "fallbacks": int(sum(s not in ("registered", "off") for s in st)),
            "residual_m": [float(r) if np.isfinite(r) else None for r in res],
            "position_error_drifted_m": _stats(drive["error_drifted_m"]),
            "position_error_registered_m": _stats(drive["error_registered_m"])}


class _LanderTrack(NamedTuple):
    """The lander's camera stage: its frames, their features, the track and its errors."""

    frames: camera.CameraFrames
    feats: list
    track: features.Track
    err: dict
    fixed: int
    true_pose: tuple  # (R, C) world-to-camera of the true poses
    est_pose: tuple  # (R, C) of the estimated ones


def _track_lander(scene, bvh, cfg, lander, key, timings) -> _LanderTrack:
    """Renders the descent's frames and tracks the lander from them (PnP on LIDAR-backed
    features, `features.track_descent`)."""
    lc = cfg.localization
    poses = lander.mission["lander"].poses
    m = int(np.shape(poses.pan)[0])
    lo, lp, lv = (np.asarray(a) for a in lander.scans)
    ranges = np.where(lv, np.linalg.norm(lp - lo, axis=1), np.inf).reshape(
        m, *cfg.lander_lidar.shape)
    t0 = time.perf_counter()
    surface = camera.make_surface(scene, bvh)
    sun = illumination.sun_direction(lc.sun_azimuth_deg, lc.sun_elevation_deg)
    frames = camera.render_frames(bvh, surface, poses, lc.camera, sun,
                                  key=key if lc.camera.noisy else None, backend=cfg.backend)
    timings["render_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    feats = [features.detect(img, lc.features) for img in frames.image]
    anchor = anchor_fix(pose_at(poses, 0), lc.anchor_m, lc.anchor_deg, lc.seed)
    Rt, Ct = camera.world_to_camera(poses)
    fix = None
    if lc.landing_fix_m is not None:
        d = np.random.default_rng(lc.seed + 1).normal(size=3)
        fix = Ct[-1] + lc.landing_fix_m * d / np.linalg.norm(d)
    track = features.track_descent(frames.image, ranges, poses, anchor, lc.features,
                                   fov_deg=lc.camera.fov_deg, landing_fix=fix, features=feats)
    R_est, C_est, fixed = _finite_track(track, Rt, Ct)
    track = track._replace(R=R_est, C=C_est)
    err = features.pose_errors(track, poses)
    timings["track_s"] = time.perf_counter() - t0
    return _LanderTrack(frames, feats, track, err, fixed, (Rt, Ct), (R_est, C_est))


def _lander_mosaic(scene, cfg, lander, lt: _LanderTrack, timings):
    """Fig. 4: the first raster cycle's frames stitched by features: (mosaic (h, w) uint8,
    its results.json record or None when no frame looks at the pit)."""
    t0 = time.perf_counter()
    lc = cfg.localization
    mission = lander.mission["lander"]
    shape = lc.camera.spec.shape
    K = camera.intrinsics(lc.camera.fov_deg, shape)
    mf = mosaic_frames(mission.aims, scene.pit_center,
                       cfg.lander.raster_half_width_m * math.sqrt(2) + 1.0)
    mosaic, record = np.zeros((1, 1), np.uint8), None
    if mf:
        root = mf[len(mf) // 2]
        Hs, pairs = features.chain_homographies(lt.feats, K, shape, mission.poses,
                                                lt.frames.depth, mf, root, lc.features)
        mosaic, _ = features.mosaic([lt.frames.image[i] for i in mf], Hs)
        record = _mosaic_record(mf, root, Hs, pairs)
    timings["mosaic_s"] = time.perf_counter() - t0
    return mosaic, record


def _estimated_rovers(scene, bvh, grid, cfg, lander, rover, lander_est, ref, keys, timings):
    """The naive and informed rovers on estimated poses: (naive drive, rover model, the
    estimated-pose plan, informed drive, combined model).

    lander_est: (l_scans, lander_model, start_error) of the estimated-pose lander; keys:
    (naive, informed, scan) PRNG keys."""
    lc = cfg.localization
    l_scans, lander_model, start_error = lander_est
    k_naive, k_informed, k_scan = keys
    noisy = cfg.rover_lidar.noisy
    k_sn, k_si = jax.random.split(k_scan)
    t0 = time.perf_counter()
    naive = drive_estimated(scene, bvh, cfg, rover.poses, rover.path_length_m, start_error,
                            k_naive, ref, register=lc.register,
                            scan_key=k_sn if noisy else None)
    rover_model = np.asarray(traversal.merge(grid, naive["scans"]))
    timings["naive_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    site = np.asarray(lander.mission["lander"].landing_site, np.float64)[:2]
    plan = planning.plan_rover_views(lander_model, grid, scene, site + start_error[:2],
                                     cfg.planner, spec=cfg.rover_lidar, rover=cfg.rover,
                                     terrain=cfg.terrain)
    timings["plan_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    inf = drive_estimated(scene, bvh, cfg, plan.views, plan.path_length_m, start_error,
                          k_informed, ref, register=lc.register,
                          scan_key=k_si if noisy else None)
    combined_model = np.asarray(traversal.merge(grid, l_scans, inf["scans"]))
    timings["informed_s"] = time.perf_counter() - t0
    return naive, rover_model, plan, inf, combined_model


def _accuracy_table(grid, truth, scene, truth_models: dict, est_models: dict):
    """{scenario: {"truth": accuracy, "estimated": accuracy}} and the estimated combined
    model's surface points ({"centres", "distances_m"}, for the figure)."""
    acc = model_accuracy({**truth_models, **{f"{k}_est": v for k, v in est_models.items()}},
                         grid, truth, scene)
    combined_surface = {k: acc["combined_est"][k] for k in ("centres", "distances_m")}
    for rec in acc.values():
        rec.pop("centres"), rec.pop("distances_m")
    return {k: {"truth": acc[k], "estimated": acc[f"{k}_est"]} for k in truth_models}, \
        combined_surface


def run_estimated(scene, bvh, grid, truth, cfg, lander, rover, informed) -> dict:
    """The localization stage: the three models on estimated poses (module doc).

    lander, rover, informed: the ground-truth-pose `scenarios.ScenarioResult`s of the run
    (their scans kept). Returns {"record": results.json's ``localization``, "mosaic": (h, w)
    uint8, "models": {"lander", "rover", "combined"}: estimated-pose models,
    "combined_surface": {"centres", "distances_m"}, "plan": the estimated-pose `RoverPlan`}.
    """
    lc = cfg.localization
    if lander.scans is None:
        raise ValueError("run_estimated needs the lander scenario's scans (keep_scans)")
    timings = {}
    k_cam, *k_rovers = jax.random.split(jax.random.PRNGKey(lc.seed), 4)
    lt = _track_lander(scene, bvh, cfg, lander, k_cam, timings)
    mosaic, mosaic_rec = _lander_mosaic(scene, cfg, lander, lt, timings)

    t0 = time.perf_counter()
    _, lp, lv = (np.asarray(a) for a in lander.scans)
    (Rt, Ct), (R_est, C_est) = lt.true_pose, lt.est_pose
    l_scans = (*place_frames(lp, Rt, Ct, R_est, C_est), lv)
    lander_model = np.asarray(traversal.merge(grid, l_scans))
    ref_kw, _ = _registration_settings(cfg.voxel_size)
    ref = registration.build_reference(l_scans[1][lv], **ref_kw) if lc.register else None
    start_error = C_est[-1] - Ct[-1]
    start_error[2] = 0.0
    timings["lander_model_s"] = time.perf_counter() - t0

    naive, rover_model, plan, inf, combined_model = _estimated_rovers(
        scene, bvh, grid, cfg, lander, rover, (l_scans, lander_model, start_error), ref,
        k_rovers, timings)

    t0 = time.perf_counter()
    est = {"lander": lander_model, "rover": rover_model, "combined": combined_model}
    table, combined_surface = _accuracy_table(
        grid, truth, scene, {"lander": lander.model, "rover": rover.model,
                             "combined": informed.model}, est)
    timings["accuracy_s"] = time.perf_counter() - t0
    record = {
        "poses": lc.poses, "register": lc.register,
        "lander_track": _track_record(lt.track, lt.err, lt.fixed),
        "mosaic": mosaic_rec,
        "rovers": {"naive": _rover_record(naive), "combined": _rover_record(inf)},
        "start_error_m": start_error.tolist(),
        "plan": {"waypoints": int(len(plan.waypoints)),
                 "views": int(np.shape(plan.views.pan)[0]),
                 "path_length_m": float(plan.path_length_m)},
        "models": table,
        "timings_s": timings,
    }
    return {"record": record, "mosaic": mosaic, "plan": plan, "models": est,
            "combined_surface": combined_surface}


# ----------------------------------------------------------------------------------------------
# table.md and figures
# ----------------------------------------------------------------------------------------------


def _num(v, fmt) -> str:
    return "-" if v is None else format(v, fmt)


def table_lines(record: dict | None) -> list[str]:
    """table.md's paragraph on the models on estimated poses (none for ground-truth poses)."""
    if not record:
        return []
    names = {"lander": "1. lander only", "rover": "2. rover only (naive path)",
             "combined": "3. lander + informed rover"}
    lines = ["", "Models on estimated poses (lander: trajectory from its camera; rovers: "
             "odometry drift" + (", each scan registered to the lander model" if
                                 record["register"] else ", not registered")
             + "). Surface error: distance of the OCCUPIED voxel centres to the true mesh.",
             "", "| scenario | poses | coverage | surface RMS m | surface p95 m | "
             "false-occupied |", "|---|---|---|---|---|---|"]
    for key, label in names.items():
        for poses in ("truth", "estimated"):
            r = record["models"][key][poses]
            lines.append(f"| {label} | {poses} | {100 * r['coverage']:.1f}% | "
                         f"{_num(r['surface_rms_m'], '.3f')} | "
                         f"{_num(r['surface_p95_m'], '.3f')} | "
                         f"{100 * r['false_occupied']:.2f}% |")
    tr = record["lander_track"]
    why = ", ".join(f"{k} {v}" for k, v in tr["fallback_reasons"].items())
    lines += ["", f"Lander trajectory: {tr['frames']} frames, {tr['pnp_frames']} by PnP, "
              f"{tr['fallbacks']} by dead reckoning" + (f" ({why})" if why else "")
              + f"; position error final {tr['position_m']['final']:.2f} m, RMS "
              f"{tr['position_m']['rms']:.2f} m, max {tr['position_m']['max']:.2f} m; "
              f"attitude final {tr['attitude_deg']['final']:.3f} deg."]
    mo = record.get("mosaic")
    if mo:
        lines.append(f"Fig. 4 mosaic: {mo['placed']}/{len(mo['frames'])} frames placed; "
                     f"median pair reprojection {_num(mo['median_reproj_px'], '.2f')} px, "
                     f"corner error vs the true homography "
                     f"{_num(mo['median_corner_px'], '.2f')} px.")
    for key, label in (("naive", "Naive rover"), ("combined", "Informed rover")):
        r = record["rovers"][key]
        counts = ", ".join(f"{k} {v}" for k, v in r["counts"].items()) or "no frames"
        lines.append(f"{label}: {r['frames']} frames ({counts}); position error mean "
                     f"{_num(r['position_error_drifted_m']['mean'], '.2f')} m drifted, "
                     f"{_num(r['position_error_registered_m']['mean'], '.2f')} m as carved.")
    return lines


def write_figures(loc, grid, scene, fdir) -> list:
    """fig4_lander_mosaic.png, lander_trajectory_error.png and surface_error_map.png of a
    localization stage's output (`run_estimated`; none when it did not run)."""
    if not loc:
        return []
    out = [plots.image(np.asarray(loc["mosaic"], np.float64) / 255.0,
                       fdir / "fig4_lander_mosaic.png",
                       title="Lander mosaic of the pit raster (SIFT, RANSAC homographies)")]
    tr = loc["record"]["lander_track"]
    fallback = np.array([s == "dead_reckoning" for s in tr["status"]])
    out.append(plots.trajectory_error(
        tr["path_m"], tr["position_error_m"], tr["attitude_error_deg"], fallback,
        fdir / "lander_trajectory_error.png",
        title="Lander trajectory from its images: error along the descent"))
    surf = loc["combined_surface"]
    if len(surf["centres"]):
        err, extent = _column_error(grid, surf["centres"], surf["distances_m"])
        out.append(plots.surface_error_map(
            err, extent, fdir / "surface_error_map.png", pit_radius=scene.pit_radius,
            title="Combined model on estimated poses: distance of occupied voxels to the "
                  "true surface (column max)"))
    return out


def _column_error(grid, centres, distances):
    """((ny, nx) max distance per voxel column, NaN where none; imshow extent)."""
    ijk = grid.index(np.asarray(centres, np.float32))
    nx, ny = grid.shape[:2]
    err = np.full((nx, ny), -np.inf)
    np.maximum.at(err, (ijk[:, 0], ijk[:, 1]), np.asarray(distances, np.float64))
    err = np.where(np.isfinite(err), err, np.nan)
    lo, hi = grid.lower, grid.upper
    return err.T, (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
