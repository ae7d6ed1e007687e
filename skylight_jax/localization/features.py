"""Lander images to homographies, mosaics and poses (paper section 4.3 and Fig. 4).

Host code on OpenCV (numpy in, numpy out):

* `detect` / `match`: SIFT (the paper's choice) or ORB (the fast option) keypoints, a
  brute-force matcher and Lowe's ratio test.
* `fit_homography`: RANSAC homography of a pair, with its inliers and their reprojection
  error; `plane_homography` is the homography two calibrated cameras induce for a world
  plane (x2 ~ K2 (R + t n1^T / d1) K1^-1 x1, with R, t taking camera-1 coordinates to
  camera 2 and n1 . X1 = d1 the plane in camera 1), the truth an estimate is scored against
  (`corner_error`: the mean distance, in pixels of image 2, between the image-1 corners
  mapped by the two homographies).
* `mosaic`: images warped into one reference frame by their homographies, averaged.
* `track_descent`: the lander's trajectory from its own images and its co-located flash
  LIDAR. A feature of an earlier frame j is back-projected through j's estimated pose with the
  LIDAR range at that pixel (bilinear in the range image, refused at depth edges), matched
  into frame k, and `cv2.solvePnPRansac` gives frame k's pose. The reference j is the earlier
  frame that frame k's predicted pose overlaps most (the lander's raster pointing leaves many
  consecutive frames without overlap); the prediction is dead reckoning, the previous estimate
  moved by the commanded relative motion. Frame 0 is the terrain-relative-navigation fix; a
  landing-point fix, when given, spreads the final position error back along the path. A
  frame without a usable reference (too few features, no overlap, a failed or implausible
  PnP) falls back to dead reckoning, and the reason is recorded: never an exception, never a
  NaN pose.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import cv2
import numpy as np

from skylight_jax.core.checks import choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.sensing import camera

__all__ = [
    "DETECTORS",
    "FeatureConfig",
    "Features",
    "HomographyFit",
    "PairStats",
    "Track",
    "STATUS",
    "detect",
    "match",
    "fit_homography",
    "plane_homography",
    "fit_plane",
    "corner_error",
    "project",
    "backproject",
    "pair_stats",
    "mosaic",
    "overlap",
    "chain_homographies",
    "pnp_pose",
    "track_descent",
    "pose_errors",
]

DETECTORS = ("sift", "orb")
# Per-frame outcome of `track_descent`.
STATUS = ("anchor", "pnp", "dead_reckoning")
# Why a frame fell back (`Track.reason`).
REASONS = ("", "few_features", "no_overlap", "few_matches", "few_depths", "pnp_failed",
           "implausible")


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Feature detection, matching and the robust fits.

    detector: "sift" (section 4.3) or "orb".
    max_features: keypoints per image (the strongest).
    ratio: Lowe's ratio test threshold, in (0, 1].
    ransac_px: RANSAC inlier threshold of homographies and PnP, pixels.
    min_inliers: fewest inliers for an accepted homography or PnP pose.
    min_overlap: fewest share of a reference frame's surface predicted inside the new frame
        for it to be tried as a reference, in [0, 1].
    max_references: reference frames per frame, best predicted overlap first; the
        correspondences of all of them go into one PnP.
    depth_edge_m: a LIDAR depth is refused where its four neighbours span more than this
        (metres) plus 2 % of the range: a depth edge.
    gate_m, gate_deg: a PnP pose farther than this from the dead-reckoned prediction is
        implausible (a fallback), metres and degrees.
    """

    detector: str = "sift"  # section 4.3
    max_features: int = 2000
    ratio: float = 0.8
    ransac_px: float = 2.0
    min_inliers: int = 15
    min_overlap: float = 0.1
    max_references: int = 4
    depth_edge_m: float = 0.5
    gate_m: float = 20.0
    gate_deg: float = 5.0

    def __post_init__(self):
        c = "FeatureConfig"
        choice(c, "detector", self.detector, DETECTORS)
        number(c, "max_features", self.max_features, 8, 1_000_000, integer=True)
        number(c, "ratio", self.ratio, 0.0, 1.0, lo_open=True)
        number(c, "ransac_px", self.ransac_px, 0.0, 100.0, lo_open=True, unit="pixels")
        number(c, "min_inliers", self.min_inliers, 6, 100_000, integer=True)
        number(c, "min_overlap", self.min_overlap, 0.0, 1.0)
        number(c, "max_references", self.max_references, 1, 1000, integer=True)
        number(c, "depth_edge_m", self.depth_edge_m, 0.0, lo_open=True, unit="metres")
        number(c, "gate_m", self.gate_m, 0.0, lo_open=True, unit="metres")
        number(c, "gate_deg", self.gate_deg, 0.0, 180.0, lo_open=True, unit="degrees")


class Features(NamedTuple):
    """Keypoints of one image: xy (n, 2) float64 pixels (OpenCV: column, row); descriptors
    (n, d) (float32 for SIFT, uint8 for ORB; None when n == 0)."""

    xy: np.ndarray
    descriptors: np.ndarray | None


def _check_config(cfg) -> FeatureConfig:
    if cfg is None:
        return FeatureConfig()
    if not isinstance(cfg, FeatureConfig):
        raise ConfigError(f"features.cfg must be a FeatureConfig, got {type(cfg).__name__}")
    return cfg


def _check_image(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ConfigError(f"features.image must be a (rows, cols) uint8 array, got "
                          f"{image.shape} {image.dtype}")
    return image


def detect(image, cfg: FeatureConfig | None = None) -> Features:
    """Keypoints and descriptors of a (rows, cols) uint8 image."""
    cfg = _check_config(cfg)
    image = _check_image(image)
    if cfg.detector == "sift":
        det = cv2.SIFT_create(nfeatures=cfg.max_features)
    else:
        det = cv2.ORB_create(nfeatures=cfg.max_features)
    kp, desc = det.detectAndCompute(image, None)
    if not kp or desc is None:
        return Features(np.zeros((0, 2)), None)
    return Features(np.array([k.pt for k in kp], np.float64), desc)


def match(a: Features, b: Features, cfg: FeatureConfig | None = None):
    """Ratio-test matches a -> b: (ia (n,), ib (n,)) int64 indices (one match per b point)."""
    cfg = _check_config(cfg)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if a.descriptors is None or b.descriptors is None or len(a.xy) < 2 or len(b.xy) < 2:
        return empty
    norm = cv2.NORM_L2 if cfg.detector == "sift" else cv2.NORM_HAMMING
    pairs = cv2.BFMatcher(norm).knnMatch(a.descriptors, b.descriptors, k=2)
    ia, ib = [], []
    for p in pairs:
        if len(p) == 2 and p[0].distance < cfg.ratio * p[1].distance:
            ia.append(p[0].queryIdx)
            ib.append(p[0].trainIdx)
    if not ia:
        return empty
    ia, ib = np.asarray(ia, np.int64), np.asarray(ib, np.int64)
    # Keep the first match of each b point (a many-to-one match is ambiguous).
    _, first = np.unique(ib, return_index=True)
    keep = np.sort(first)
    return ia[keep], ib[keep]


class HomographyFit(NamedTuple):
    """A RANSAC homography H (3, 3) (image 1 -> image 2, None when it failed), its inlier mask
    (n,) bool over the matches, and the inliers' median transfer error, pixels (inf if none)."""

    H: np.ndarray | None
    inliers: np.ndarray
    reproj_px: float


def _transfer(H, xy):
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    w = p[:, 2:3]
    w = np.where(np.abs(w) > 1e-12, w, 1e-12)
    return p[:, :2] / w


def fit_homography(xy1, xy2, cfg: FeatureConfig | None = None) -> HomographyFit:
    """RANSAC homography of matched points (n, 2) -> (n, 2) pixels."""
    cfg = _check_config(cfg)
    xy1 = np.asarray(xy1, np.float64).reshape(-1, 2)
    xy2 = np.asarray(xy2, np.float64).reshape(-1, 2)
    none = HomographyFit(None, np.zeros(len(xy1), bool), math.inf)
    if len(xy1) < max(4, cfg.min_inliers):
        return none
    H, mask = cv2.findHomography(xy1, xy2, cv2.RANSAC, cfg.ransac_px, maxIters=4000,
                                 confidence=0.999)
    if H is None or not np.all(np.isfinite(H)):
        return none
    inl = mask.ravel().astype(bool)
    if inl.sum() < cfg.min_inliers:
        return HomographyFit(None, inl, math.inf)
    err = np.linalg.norm(_transfer(H, xy1[inl]) - xy2[inl], axis=1)
    return HomographyFit(H / H[2, 2], inl, float(np.median(err)))


def fit_plane(points) -> tuple[np.ndarray, float]:
    """Least-squares plane n . X = d of points (n, 3): (n (3,) unit, pointing up, d)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    c = p.mean(axis=0)
    n = np.linalg.svd(p - c, full_matrices=False)[2][-1]
    n = -n if n[2] < 0 else n
    return n, float(n @ c)


def plane_homography(K1, R1, C1, K2, R2, C2, normal, offset) -> np.ndarray:
    """The homography (3, 3) image 1 -> image 2 of the world plane normal . X = offset.

    K: (3, 3) intrinsics; R: (3, 3) world-to-camera rotations; C: (3,) camera centres, metres
    (`camera.world_to_camera`).
    """
    R1, R2 = np.asarray(R1, np.float64), np.asarray(R2, np.float64)
    C1, C2 = np.asarray(C1, np.float64), np.asarray(C2, np.float64)
    n_w = np.asarray(normal, np.float64)
    n1 = R1 @ n_w
    d1 = float(offset - n_w @ C1)
    R = R2 @ R1.T
    t = R2 @ (C1 - C2)
    H = np.asarray(K2) @ (R + np.outer(t, n1) / d1) @ np.linalg.inv(K1)
    return H / H[2, 2]


def corner_error(H_est, H_true, shape) -> float:
    """Mean distance (pixels of image 2) between image 1's corners mapped by two
    homographies; inf when H_est is None."""
    if H_est is None:
        return math.inf
    rows, cols = shape
    corners = np.array([[0, 0], [cols - 1, 0], [cols - 1, rows - 1], [0, rows - 1]], float)
    return float(np.mean(np.linalg.norm(_transfer(H_est, corners) - _transfer(H_true, corners),
                                        axis=1)))


def project(K, R, C, X):
    """Pixels (n, 2) of world points X (n, 3) and whether each is in front of the camera."""
    Xc = (np.asarray(X, np.float64) - C) @ np.asarray(R).T
    front = Xc[:, 2] > 1e-6
    z = np.where(front, Xc[:, 2], 1.0)
    uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return uv, front


def _rays(K, xy):
    """Unit camera-frame rays (n, 3) of pixels (n, 2)."""
    d = np.c_[(xy - K[:2, 2]) / np.array([K[0, 0], K[1, 1]]), np.ones(len(xy))]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sample_range(rng_img, uv, scale, edge_m):
    """Bilinear range (n,) at camera pixels uv of a range image (r, c) whose pixel pitch is
    `scale` camera pixels; NaN off the image, where a neighbour is a miss or at a depth edge."""
    r, c = rng_img.shape
    x = (uv[:, 0] + 0.5) / scale - 0.5
    y = (uv[:, 1] + 0.5) / scale - 0.5
    ok = (x >= 0) & (y >= 0) & (x <= c - 1) & (y <= r - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(c - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(r - 2, 0))
    tx, ty = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, c - 1), np.minimum(y0 + 1, r - 1)
    q = np.stack([rng_img[y0, x0], rng_img[y0, x1], rng_img[y1, x0], rng_img[y1, x1]], 1)
    finite = np.all(np.isfinite(q), axis=1)
    qf = np.where(np.isfinite(q), q, 0.0)
    spread = qf.max(axis=1) - qf.min(axis=1)
    val = (qf[:, 0] * (1 - tx) * (1 - ty) + qf[:, 1] * tx * (1 - ty)
           + qf[:, 2] * (1 - tx) * ty + qf[:, 3] * tx * ty)
    good = ok & finite & (spread <= edge_m + 0.02 * val)
    return np.where(good, val, np.nan)


def backproject(K, R, C, xy, range_image, shape, edge_m: float = 0.5):
    """World points (n, 3) of camera pixels xy (n, 2) at the range image's ranges (NaN rows
    where there is no usable range). range_image: (r, c) metres along each unit ray (inf: no
    return), co-located with the camera and of the same field of view; shape: the camera's
    (rows, cols)."""
    rng = np.asarray(range_image, np.float64)
    scale = shape[1] / rng.shape[1]
    rr = _sample_range(rng, np.asarray(xy, np.float64), scale, edge_m)
    Xc = _rays(K, xy) * rr[:, None]
    return Xc @ np.asarray(R) + C


class PairStats(NamedTuple):
    """One image pair's homography: matches, inliers, median reprojection px of the inliers,
    mean corner error px against the true plane homography (inf where there is none)."""

    matches: int
    inliers: int
    reproj_px: float
    corner_px: float
    H: np.ndarray | None


def _true_plane(K, R1, C1, R2, C2, depth1, shape, step: int = 16):
    """The plane fitted to image 1's true surface points (from its depth) that image 2 sees;
    None when fewer than 10."""
    rows, cols = shape
    g = np.stack(np.meshgrid(np.arange(step // 2, cols, step), np.arange(step // 2, rows, step)),
                 -1).reshape(-1, 2).astype(np.float64)
    t = depth1[g[:, 1].astype(int), g[:, 0].astype(int)]
    ok = np.isfinite(t)
    X = (_rays(K, g[ok]) * t[ok, None]) @ R1 + C1
    uv, front = project(K, R2, C2, X)
    inside = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= cols - 1) & \
        (uv[:, 1] <= rows - 1)
    if inside.sum() < 10:
        return None
    return fit_plane(X[inside])


def pair_stats(f1: Features, f2: Features, cfg: FeatureConfig, K, pose1, pose2, depth1,
               shape) -> PairStats:
    """Match two images' features, fit a homography and score it against the true one
    (the plane fitted to image 1's surface seen by image 2, true poses)."""
    ia, ib = match(f1, f2, cfg)
    fit = fit_homography(f1.xy[ia], f2.xy[ib], cfg)
    R1, C1 = camera.world_to_camera(pose1)
    R2, C2 = camera.world_to_camera(pose2)
    plane = _true_plane(K, R1, C1, R2, C2, np.asarray(depth1), shape)
    if plane is None or fit.H is None:
        corner = math.inf
    else:
        corner = corner_error(fit.H, plane_homography(K, R1, C1, K, R2, C2, *plane), shape)
    return PairStats(len(ia), int(fit.inliers.sum()), fit.reproj_px, corner, fit.H)


def mosaic(images, homographies, *, max_side: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Warp images into a reference frame and average them: (canvas uint8, coverage count).

    images: sequence of (rows, cols) uint8. homographies: one (3, 3) per image, image ->
    reference pixels (None: left out). The canvas spans the warped images, scaled down if a
    side would exceed `max_side`. Sky (zero) pixels do not count.
    """
    corners, used = [], []
    for img, H in zip(images, homographies, strict=True):
        if H is None:
            continue
        r, c = img.shape
        q = _transfer(np.asarray(H, np.float64),
                      np.array([[0, 0], [c - 1, 0], [c - 1, r - 1], [0, r - 1]], float))
        corners.append(q)
        used.append((img, np.asarray(H, np.float64)))
    if not used:
        return np.zeros((1, 1), np.uint8), np.zeros((1, 1), np.int32)
    q = np.concatenate(corners)
    lo, hi = q.min(axis=0), q.max(axis=0)
    s = min(1.0, max_side / max(float(np.max(hi - lo)), 1.0))
    T = np.array([[s, 0, -s * lo[0]], [0, s, -s * lo[1]], [0, 0, 1.0]])
    w, h = (int(math.ceil(s * (hi[0] - lo[0]))) + 1, int(math.ceil(s * (hi[1] - lo[1]))) + 1)
    acc = np.zeros((h, w), np.float64)
    cnt = np.zeros((h, w), np.int32)
    for img, H in used:
        warped = cv2.warpPerspective(img, T @ H, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective((img > 0).astype(np.uint8), T @ H, (w, h),
                                   flags=cv2.INTER_NEAREST) > 0
        acc[mask] += warped[mask]
        cnt[mask] += 1
    out = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8), cnt


def overlap(K, shape, pose_j, depth_j, pose_k, samples: int = 16) -> float:
    """Share of frame j's surface (its depth image, `samples` x `samples` pixels) that lies
    inside frame k's image when both have these poses; 0 when frame j sees no surface."""
    rows, cols = shape
    Rj, Cj = camera.world_to_camera(pose_j)
    Rk, Ck = camera.world_to_camera(pose_k)
    depth_j = np.asarray(depth_j)
    dr, dc = depth_j.shape
    step = max(1, dc // samples)
    g = np.stack(np.meshgrid(np.arange(step // 2, dc, step), np.arange(step // 2, dr, step)),
                 -1).reshape(-1, 2)
    t = depth_j[g[:, 1], g[:, 0]]
    ok = np.isfinite(t)
    if not ok.any():
        return 0.0
    uv = (g[ok].astype(np.float64) + 0.5) * (cols / dc) - 0.5
    X = (_rays(K, uv) * t[ok, None]) @ Rj + Cj
    p, front = project(K, Rk, Ck, X)
    inside = front & (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] <= cols - 1) & \
        (p[:, 1] <= rows - 1)
    return float(inside.mean())


def chain_homographies(feats, K, shape, poses, depths, frames, root: int,
                       cfg: FeatureConfig | None = None):
    """Homographies of `frames` into the `root` frame's image, by a spanning tree of pairs.

    feats: `Features` per frame; poses: `sensors.Pose` (m,) used only to choose pairs (the
    predicted overlap) and to score each pair against its true homography; depths: (m, r, c)
    metres. Greedily, the unplaced frame that overlaps a placed one most is matched to it, its
    homography to the root is the product along the tree. Returns (H list (one per frame of
    `frames`, None where unplaced), [(i, j, PairStats)] of the accepted and failed pairs).
    """
    cfg = _check_config(cfg)
    frames = [int(f) for f in frames]
    if root not in frames:
        raise ConfigError(f"chain_homographies.root {root} must be one of frames {frames}")

    def pose(i):
        return type(poses)(*(np.asarray(x)[i] for x in poses))

    ov = {(i, j): overlap(K, shape, pose(i), depths[i], pose(j)) for i in frames for j in frames
          if i != j}
    to_root = {root: np.eye(3)}
    pairs, failed = [], set()
    while True:
        best = max(((ov[i, j], i, j) for i in frames if i not in to_root for j in to_root
                    if (i, j) not in failed and ov[i, j] > 0), default=None)
        if best is None:
            break
        _, i, j = best
        st = pair_stats(feats[i], feats[j], cfg, K, pose(i), pose(j), depths[i], shape)
        pairs.append((i, j, st))
        if st.H is None:
            failed.add((i, j))
            continue
        to_root[i] = to_root[j] @ st.H
    return [to_root.get(f) for f in frames], pairs


def _angle_deg(Ra, Rb) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def pnp_pose(K, X, xy, cfg: FeatureConfig, guess=None):
    """Camera pose from world points X (n, 3) seen at pixels xy (n, 2): (R, C, inliers (n,)
    bool) or None. RANSAC (`cv2.solvePnPRansac`, EPnP) then Levenberg-Marquardt on the
    inliers; `guess` (R, C) seeds the refinement when RANSAC's pose is worse."""
    X = np.asarray(X, np.float64)
    xy = np.asarray(xy, np.float64)
    if len(X) < max(6, cfg.min_inliers):
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, xy, K, None, iterationsCount=500,
                                             reprojectionError=cfg.ransac_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < cfg.min_inliers:
        return None
    idx = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[idx], xy[idx], K, None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    C = -R.T @ tvec.ravel()
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(C))):
        return None
    mask = np.zeros(len(X), bool)
    mask[idx] = True
    return R, C, mask


class Track(NamedTuple):
    """The descent's trajectory estimated from its images (m frames, numpy).

    R: (m, 3, 3) world-to-camera rotations; C: (m, 3) camera centres, metres (estimates).
    status: (m,) int, index into `STATUS`. reason: (m,) int, index into `REASONS` ("" for a
    frame that did not fall back). reference: (m,) int, the frame the pose was chained from
    (-1: none). matches, inliers: (m,) int of the PnP that was accepted (0 otherwise).
    features: (m,) int keypoints per frame. reproj_px: (m,) median PnP reprojection error of
    the inliers (nan where none).
    """

    R: np.ndarray
    C: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    reference: np.ndarray
    matches: np.ndarray
    inliers: np.ndarray
    features: np.ndarray
    reproj_px: np.ndarray


def _prior(R_prev, C_prev, Rc_prev, Cc_prev, Rc, Cc):
    """Dead reckoning: the previous estimate moved by the commanded relative motion."""
    return (Rc @ Rc_prev.T) @ R_prev, C_prev + (Cc - Cc_prev)


class _Descent(NamedTuple):
    """A descent's checked inputs for `track_descent`."""

    images: np.ndarray  # (m, rows, cols) uint8
    ranges: np.ndarray  # (m, r, c) float64
    Rc: np.ndarray  # (m, 3, 3) commanded world-to-camera rotations
    Cc: np.ndarray  # (m, 3) commanded camera centres
    K: np.ndarray  # (3, 3) intrinsics
    feats: list  # `Features` per frame


def _check_descent(images, ranges, commanded, fov_deg, features, cfg) -> _Descent:
    images = np.asarray(images)
    if images.ndim != 3 or images.dtype != np.uint8:
        raise ConfigError(f"track_descent.images must be (m, rows, cols) uint8, got "
                          f"{images.shape} {images.dtype}")
    m, rows, cols = images.shape
    ranges = np.asarray(ranges, np.float64)
    if ranges.ndim != 3 or ranges.shape[0] != m:
        raise ConfigError(f"track_descent.ranges must be (m={m}, r, c), got {ranges.shape}")
    Rc, Cc = camera.world_to_camera(commanded)
    if Rc.shape != (m, 3, 3):
        raise ConfigError(f"track_descent.commanded must hold {m} poses, got {Rc.shape[:-2]}")
    feats = [detect(img, cfg) for img in images] if features is None else list(features)
    if len(feats) != m:
        raise ConfigError(f"track_descent.features must hold {m} frames, got {len(feats)}")
    return _Descent(images, ranges, Rc, Cc, camera.intrinsics(fov_deg, (rows, cols)), feats)


def _references(ds: _Descent, k: int, R, C, prior_pose, cfg) -> list[tuple[float, int]]:
    """Earlier frames j < k whose LIDAR footprint frame k's prior pose overlaps, as
    (overlap, j), most overlap first (ties: the latest frame)."""
    shape = ds.images.shape[1:]
    cands = []
    for j in range(k):
        if len(ds.feats[j].xy) < cfg.min_inliers:
            continue
        ov = overlap(ds.K, shape, camera.pose_from_camera(R[j], C[j]), ds.ranges[j],
                     prior_pose)
        if ov >= max(cfg.min_overlap, 1e-9):
            cands.append((ov, j))
    cands.sort(key=lambda c: (-c[0], -c[1]))
    return cands


def _locate(ds: _Descent, k: int, refs, R, C, prior, cfg):
    """Frame k's pose by one PnP on the correspondences of every tried reference (more
    points, and errors of the references' own poses average rather than add):
    (solution (R, C, inliers) or None, reason, matches, X, xy)."""
    shape = ds.images.shape[1:]
    Xs, xys, n_match, reason = [], [], 0, "few_matches"
    for j in refs[:cfg.max_references]:
        ia, ib = match(ds.feats[j], ds.feats[k], cfg)
        if len(ia) < cfg.min_inliers:
            continue
        X = backproject(ds.K, R[j], C[j], ds.feats[j].xy[ia], ds.ranges[j], shape,
                        cfg.depth_edge_m)
        good = np.all(np.isfinite(X), axis=1)
        n_match += len(ia)
        Xs.append(X[good])
        xys.append(ds.feats[k].xy[ib][good])
    n_points = sum(len(x) for x in Xs)
    if n_match and n_points < cfg.min_inliers:
        reason = "few_depths"
    if not (Xs and n_points >= cfg.min_inliers):
        return None, reason, n_match, None, None
    X, xy = np.concatenate(Xs), np.concatenate(xys)
    sol = pnp_pose(ds.K, X, xy, cfg)
    if sol is None:
        return None, "pnp_failed", n_match, X, xy
    Rp, Cp = prior
    if np.linalg.norm(sol[1] - Cp) > cfg.gate_m or _angle_deg(sol[0], Rp) > cfg.gate_deg:
        return None, "implausible", n_match, X, xy
    return sol, "", n_match, X, xy


def _spread_fix(C, landing_fix):
    """Centres C (m, 3) with the last frame moved onto `landing_fix` and the correction
    spread back linearly in the distance flown."""
    fix = np.asarray(landing_fix, np.float64)
    if fix.shape != (3,) or not np.all(np.isfinite(fix)):
        raise ConfigError(f"track_descent.landing_fix must be a finite (3,) position, got "
                          f"{landing_fix!r}")
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))]
    w = s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(C))
    return C + w[:, None] * (fix - C[-1])


def track_descent(images, ranges, commanded, anchor, cfg: FeatureConfig | None = None, *,
                  fov_deg: float, landing_fix=None, features=None) -> Track:
    """Poses of every frame of a descent from its images and LIDAR ranges.

    images: (m, rows, cols) uint8 camera frames. ranges: (m, r, c) float metres, the
    co-located LIDAR's range images (inf: no return; any resolution, the camera's field of
    view). commanded: a `sensors.Pose` (m,), the
    guidance's poses (their relative motion is the dead reckoning). anchor: `sensors.Pose` of
    frame 0 as the terrain-relative-navigation fix gives it. fov_deg: the camera's (and
    LIDAR's) field of view. landing_fix: optional (3,) metres, the last frame's position from a
    landing-point fix; the position error it reveals is spread back linearly in the distance
    flown. features: optional precomputed `detect` results, one per frame.
    """
    cfg = _check_config(cfg)
    ds = _check_descent(images, ranges, commanded, fov_deg, features, cfg)
    m = len(ds.images)
    R, C = np.zeros((m, 3, 3)), np.zeros((m, 3))
    R[0], C[0] = camera.world_to_camera(anchor)
    out = {k: np.zeros(m, np.int64) for k in ("status", "reason", "matches", "inliers")}
    out["reference"] = np.full(m, -1, np.int64)
    reproj = np.full(m, np.nan)
    for k in range(1, m):
        Rp, Cp = _prior(R[k - 1], C[k - 1], ds.Rc[k - 1], ds.Cc[k - 1], ds.Rc[k], ds.Cc[k])
        R[k], C[k] = Rp, Cp
        out["status"][k] = STATUS.index("dead_reckoning")
        if len(ds.feats[k].xy) < cfg.min_inliers:
            out["reason"][k] = REASONS.index("few_features")
            continue
        cands = _references(ds, k, R, C, camera.pose_from_camera(Rp, Cp), cfg)
        if not cands:
            out["reason"][k] = REASONS.index("no_overlap")
            continue
        sol, reason, n_match, X, xy = _locate(ds, k, [j for _, j in cands], R, C, (Rp, Cp),
                                              cfg)
        if sol is None:
            out["reason"][k] = REASONS.index(reason)
            continue
        R[k], C[k], inl = sol
        uv, _ = project(ds.K, R[k], C[k], X[inl])
        out["status"][k] = STATUS.index("pnp")
        out["reason"][k] = 0
        out["reference"][k] = cands[0][1]
        out["matches"][k] = n_match
        out["inliers"][k] = int(inl.sum())
        reproj[k] = float(np.median(np.linalg.norm(uv - xy[inl], axis=1)))
    if landing_fix is not None:
        C = _spread_fix(C, landing_fix)
    out["status"][0] = STATUS.index("anchor")
    return Track(R=R, C=C, status=out["status"], reason=out["reason"],
                 reference=out["reference"], matches=out["matches"], inliers=out["inliers"],
                 features=np.array([len(f.xy) for f in ds.feats]), reproj_px=reproj)


def pose_errors(track: Track, truth) -> dict[str, np.ndarray]:
    """Per-frame errors of a `Track` against true poses (m,): position_m (m,) metres,
    attitude_deg (m,) degrees (the angle of R_est R_true^T), and path_m (m,) the true
    distance flown up to each frame."""
    Rt, Ct = camera.world_to_camera(truth)
    pos = np.linalg.norm(track.C - Ct, axis=1)
    att = np.array([_angle_deg(a, b) for a, b in zip(track.R, Rt, strict=True)])
    path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(Ct, axis=0), axis=1))]
    return {"position_m": pos, "attitude_deg": att, "path_m": path}
