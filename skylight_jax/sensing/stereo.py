"""The rover's stereo cameras (paper section 4.4): a calibrated pair, SGBM disparity, depth.

The pair sits on the pan-tilt head beside the LIDAR: two cameras of `camera.CameraConfig`
(45 deg, 1000 x 1000 by default, the paper's; a smaller resolution is a speed setting), their
centres `baseline_m` apart along the head's image-right axis and centred on the head's pose,
boresights parallel: an ideally rectified pair (stated assumption; the paper gives no
baseline, 0.3 m is typical of rover mast pairs, e.g. MER's Pancam 0.30 m). Calibration in
OpenCV's conventions (`calibration`: K, zero distortion, the right camera's R = I and
T = (-b, 0, 0) so that ``x_right = R x_left + T``, P1, P2 and the reprojection matrix Q of
`cv2.stereoRectify`).

Images come from the appearance model of `camera` (procedural albedo, lunar-Lambert
photometry, hard shadows, 8 bits, shot and read noise); both cameras share the left camera's
exposure. Disparity is OpenCV's `StereoSGBM` (semi-global block matching). A pixel gives no
disparity where the left image is dark (below `dark_level` counts: shadow or sky) or
textureless (grey-level standard deviation in the matching block below `texture_min`), and
where SGBM's uniqueness or left-right checks reject it. Depth ``z = f b / d`` along the
boresight, with the error model ``sigma_z = z**2 sigma_d / (f b)`` (`depth_sigma`), and the
returns limited to [min_range_m, `range_limit_m`] (at most max_range_m, and where sigma_z
<= max_sigma_m). `scan_stereo` gives the points as
(origins, points, valid), the same arrays as a LIDAR's `scenarios.scan_frames`, so they are
carved by the same traversal (`traversal.carve`).

The peer, `true_disparity`: the disparity the ray caster's depths give at every left pixel,
with the share of pixels the right camera also sees (projected inside its image, not
occluded).

Host functions (numpy, OpenCV); ray casting goes through `caster.cast_rays`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core.checks import choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import Bvh
from skylight_jax.sensing import camera, sensors

__all__ = [
    "SGBM_MODES",
    "ROVER_STEREO_CAMERA",
    "ROVER_ALBEDO",
    "StereoConfig",
    "StereoCalibration",
    "StereoFrames",
    "StereoScan",
    "calibration",
    "pair_poses",
    "render_pairs",
    "disparity",
    "texture_mask",
    "true_disparity",
    "depth_sigma",
    "points_from_disparity",
    "scan_stereo",
]

SGBM_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
              "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}
# Paper section 4.4: stereo cameras 45 deg, 1000 x 1000 on the pan-tilt head. Noise: a
# 20 ke- full well with shot noise and 10 e- read noise (assumption, a typical CMOS sensor).
ROVER_STEREO_CAMERA = camera.CameraConfig(fov_deg=45.0, resolution=1000, shot_noise=True,
                                          read_noise_e=10.0)
# The rover sees the ground from 2-40 m, where a 1000 px pixel is 2-30 mm. Regolith is
# textured down to its grains; the lander camera's albedo (4 hit-point octaves, persistence
# 0.7, contrast 0.4) leaves that ground smooth at 1000 px. The rover's cameras see the same
# procedural albedo with 8 hit-point octaves (to the lattice spacing / 128), persistence 0.9
# and full detail contrast (assumption). Measured on `mission` (2 views 1.5 m above the
# ground, 1000 px, sun 30 deg, SGBM "hh" 5 px): 76.4 % of lit, textured pixels within 1 px
# of the ray caster's disparity with the lander's albedo, 98.2 % with this one.
ROVER_ALBEDO = camera.AlbedoConfig(detail_octaves=8, detail_contrast=1.0, persistence=0.9)


@dataclasses.dataclass(frozen=True)
class StereoConfig:
    """The rover's stereo pair and its matcher.

    camera: each camera's `camera.CameraConfig` (field of view, resolution, photometry,
        exposure, noise); default 45 deg, 1000 x 1000 (section 4.4), shot and read noise.
    baseline_m: distance between the camera centres, metres, > 0 (assumption: 0.3 m).
    min_range_m: the nearest depth matched, metres: sets SGBM's disparity search range
        (``f b / min_range_m`` rounded up to a multiple of 16).
    max_range_m: the farthest depth returned, metres (sigma_z grows as z**2).
    max_sigma_m: return only depths whose model error sigma_z is at most this, metres
        (default 0.5, the paper's voxel; None: no limit): `range_limit_m`.
    sigma_d_px: disparity error (px, 1 sigma) of the error model (`depth_sigma`); the default
        0.13 px is the robust (MAD) error measured by `experiments/rover_stereo.py` at
        1000 px (`mission`, the first 16 informed views, sun 30 deg: 0.12-0.14 px in every
        depth bin from 2 to 40 m); 0.9 % gross mismatches come on top of it.
    block_size: SGBM's matching block, odd, 3-11 px. mode: one of `SGBM_MODES`; default
        "hh", the full 8-path SGBM (measured on `mission`, 256 px, 4 views, the lander's
        albedo with 4 hit-point octaves: 90.3 % of lit, textured
        pixels within 1 px of the truth, against 72.2 % for the 5-path "sgbm", whose
        disparities on the slanted ground near the rover are biased low by ~0.6 px).
    uniqueness: SGBM's uniqueness ratio, percent. disp12_max_diff: its left-right check, px.
    speckle_window, speckle_range: SGBM's speckle filter (pixels, disparity units).
    dark_level: left-image grey level (counts) below which a pixel is dark: no return.
    texture_min: grey-level standard deviation in the block below which a pixel is
        textureless: no return.
    seed: seed of the cameras' noise (`scan_stereo`'s default key).
    """

    camera: camera.CameraConfig = ROVER_STEREO_CAMERA
    baseline_m: float = 0.3
    min_range_m: float = 2.0
    max_range_m: float = 40.0
    max_sigma_m: float | None = 0.5
    sigma_d_px: float = 0.13
    block_size: int = 5
    mode: str = "hh"
    uniqueness: int = 10
    disp12_max_diff: int = 1
    speckle_window: int = 100
    speckle_range: int = 2
    dark_level: int = 3
    texture_min: float = 2.0
    seed: int = 0

    def __post_init__(self):
        c = "StereoConfig"
        if not isinstance(self.camera, camera.CameraConfig):
            raise ConfigError(f"{c}.camera must be a CameraConfig, got "
                              f"{type(self.camera).__name__}")
        number(c, "baseline_m", self.baseline_m, 0.0, 10.0, lo_open=True, unit="metres")
        number(c, "min_range_m", self.min_range_m, 0.0, 1000.0, lo_open=True, unit="metres")
        number(c, "max_range_m", self.max_range_m, self.min_range_m, 10000.0, lo_open=True,
               unit="metres (above min_range_m)")
        if self.max_sigma_m is not None:
            number(c, "max_sigma_m", self.max_sigma_m, 0.0, 1000.0, lo_open=True,
                   unit="metres")
        number(c, "sigma_d_px", self.sigma_d_px, 0.0, 10.0, lo_open=True, unit="pixels")
        number(c, "block_size", self.block_size, 3, 11, integer=True, unit="pixels")
        if self.block_size % 2 == 0:
            raise ConfigError(f"{c}.block_size must be odd, in [3, 11], got {self.block_size}")
        choice(c, "mode", self.mode, tuple(SGBM_MODES))
        number(c, "uniqueness", self.uniqueness, 0, 100, integer=True, unit="percent")
        number(c, "disp12_max_diff", self.disp12_max_diff, -1, 64, integer=True,
               unit="pixels (-1: off)")
        number(c, "speckle_window", self.speckle_window, 0, 10000, integer=True)
        number(c, "speckle_range", self.speckle_range, 0, 64, integer=True)
        number(c, "dark_level", self.dark_level, 0, 255, integer=True, unit="counts")
        number(c, "texture_min", self.texture_min, 0.0, 128.0, unit="counts")
        number(c, "seed", self.seed, 0, 2**31 - 1, integer=True)
        if self.num_disparities >= self.camera.spec.shape[1]:
            raise ConfigError(f"{c}.min_range_m must leave a disparity range below the image "
                              f"width ({self.camera.spec.shape[1]} px): f b / min_range_m = "
                              f"{self.focal_px * self.baseline_m / self.min_range_m:.0f} px")

    @property
    def focal_px(self) -> float:
        """The focal length in pixels (OpenCV's fx = fy)."""
        return float(camera.intrinsics(self.camera.fov_deg, self.camera.spec.shape)[0, 0])

    @property
    def range_limit_m(self) -> float:
        """The farthest depth returned: max_range_m, or nearer where the error model's
        sigma_z reaches max_sigma_m (``z = sqrt(max_sigma_m f b / sigma_d)``)."""
        if self.max_sigma_m is None:
            return float(self.max_range_m)
        z = math.sqrt(self.max_sigma_m * self.focal_px * self.baseline_m / self.sigma_d_px)
        return float(min(self.max_range_m, z))

    @property
    def num_disparities(self) -> int:
        """SGBM's search range: ``f b / min_range_m`` px rounded up to a multiple of 16."""
        d = self.focal_px * self.baseline_m / self.min_range_m
        return int(16 * math.ceil(d / 16.0))


class StereoCalibration(NamedTuple):
    """A rectified pair in OpenCV's conventions (float64 numpy).

    K1, K2: (3, 3) camera matrices. D1, D2: (5,) distortion (zero). R: (3, 3) right camera
    rotation from the left's (I). T: (3,) ``x_right = R x_left + T`` = (-b, 0, 0), metres.
    P1, P2: (3, 4) projection matrices (P2[0, 3] = -f b). Q: (4, 4) disparity-to-depth
    matrix of `cv2.reprojectImageTo3D`. size: (cols, rows). baseline_m, focal_px.
    """

    K1: np.ndarray
    K2: np.ndarray
    D1: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple
    baseline_m: float
    focal_px: float


def calibration(cfg: StereoConfig) -> StereoCalibration:
    """The pair's calibration (`StereoCalibration`, OpenCV conventions)."""
    rows, cols = cfg.camera.spec.shape
    k = camera.intrinsics(cfg.camera.fov_deg, (rows, cols))
    f, cx, cy, b = k[0, 0], k[0, 2], k[1, 2], cfg.baseline_m
    t = np.array([-b, 0.0, 0.0])
    p1 = np.hstack([k, np.zeros((3, 1))])
    p2 = np.hstack([k, (k @ t)[:, None]])
    q = np.array([[1.0, 0.0, 0.0, -cx], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f],
                  [0.0, 0.0, -1.0 / t[0], 0.0]])
    return StereoCalibration(k, k.copy(), np.zeros(5), np.zeros(5), np.eye(3), t, p1, p2, q,
                             (cols, rows), float(b), float(f))


def pair_poses(head: sensors.Pose, cfg: StereoConfig) -> tuple[sensors.Pose, sensors.Pose]:
    """The (left, right) camera poses of pan-tilt head poses (..., 3): centred on the head's
    position, +-baseline / 2 along its image-right axis, the same attitude."""
    _, right, _ = sensors.pose_axes(head)
    half = 0.5 * cfg.baseline_m * right
    pos = jnp.asarray(head.position, jnp.float32)
    return head._replace(position=pos - half), head._replace(position=pos + half)


class StereoFrames(NamedTuple):
    """Rendered pairs (numpy, m pairs).

    left, right: (m, rows, cols) uint8 images. radiance: (m, rows, cols) float32 the left
    camera's reflectance (0: shadow or sky). depth: (m, rows, cols) float32 metres along the
    left camera's unit rays (inf: sky). gain: (m,) the shared exposure.
    """

    left: np.ndarray
    right: np.ndarray
    radiance: np.ndarray
    depth: np.ndarray
    gain: np.ndarray


def render_pairs(bvh: Bvh, surface: camera.Surface, heads: sensors.Pose, cfg: StereoConfig,
                 sun_dir, key=None, *, backend: str = "auto") -> StereoFrames:
    """Render the pair from head poses (m,) with the appearance model of `camera` (host).

    key: PRNG key of the noise (None: ``PRNGKey(cfg.seed)``); pair i's left frame uses
    ``split(split(key)[0], m)[i]``, its right frame ``split(split(key)[1], m)[i]``.
    """
    left, right = pair_poses(heads, cfg)
    cam = cfg.camera
    rl, dl = camera.render_radiance(bvh, surface, left, cam, sun_dir, backend=backend)
    rr, _ = camera.render_radiance(bvh, surface, right, cam, sun_dir, backend=backend)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    kl, kr = jax.random.split(key)
    il, gain = camera.expose(rl, cam, kl)
    ir, _ = camera.expose(rr, cam, kr, gain=gain)
    return StereoFrames(il, ir, rl, dl, gain)


def texture_mask(images, cfg: StereoConfig) -> np.ndarray:
    """(m, rows, cols) bool: pixels bright enough (>= dark_level) and textured (block
    standard deviation >= texture_min) to be matched."""
    images = np.asarray(images)
    out = np.zeros(images.shape, bool)
    k = (cfg.block_size, cfg.block_size)
    for i, img in enumerate(images):
        x = img.astype(np.float32)
        mean = cv2.blur(x, k)
        var = np.maximum(cv2.blur(x * x, k) - mean * mean, 0.0)
        out[i] = (img >= cfg.dark_level) & (np.sqrt(var) >= cfg.texture_min)
    return out


def _matcher(cfg: StereoConfig):
    bs = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=cfg.num_disparities, blockSize=bs,
        P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=cfg.disp12_max_diff,
        uniquenessRatio=cfg.uniqueness, speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range, mode=SGBM_MODES[cfg.mode])


def disparity(left, right, cfg: StereoConfig) -> np.ndarray:
    """SGBM disparity of rectified pairs (m, rows, cols) uint8: (m, rows, cols) float32 pixels
    (x_left - x_right), NaN where there is none (SGBM's invalid, dark or textureless)."""
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 3:
        raise ConfigError(f"stereo.disparity: left and right must be (m, rows, cols) of one "
                          f"shape, got {left.shape} and {right.shape}")
    sgbm = _matcher(cfg)
    out = np.empty(left.shape, np.float32)
    for i in range(left.shape[0]):
        out[i] = sgbm.compute(left[i], right[i]).astype(np.float32) / 16.0
    ok = (out > 0) & texture_mask(left, cfg)
    return np.where(ok, out, np.nan).astype(np.float32)


def _unit_rays(heads: sensors.Pose, cfg: StereoConfig):
    """The left cameras' centres (m, 3), unit pixel rays (m, n, 3) and the rays' cosines to
    the boresight (m, n), numpy float64."""
    left, _ = pair_poses(heads, cfg)
    spec = cfg.camera.spec
    d = np.asarray(jax.vmap(lambda p: sensors.ray_directions(p, spec))(left), np.float64)
    f, _, _ = sensors.pose_axes(left)
    cos = np.einsum("mnk,mk->mn", d, np.asarray(f, np.float64))
    return np.asarray(left.position, np.float64), d, cos


def true_disparity(bvh: Bvh, heads: sensors.Pose, depth, cfg: StereoConfig, *,
                   backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """The ray caster's disparity at every left pixel and where the right camera sees it too.

    heads: head poses (m,); depth: (m, rows, cols) the left camera's ray-cast depths along
    its unit rays (`StereoFrames.depth`). Returns (disparity (m, rows, cols) float32 px, NaN
    on sky; both (m, rows, cols) bool: the point projects inside the right image and the
    right camera's ray to it reaches it unoccluded).
    """
    rows, cols = cfg.camera.spec.shape
    fb = cfg.focal_px * cfg.baseline_m
    c_left, d, cos = _unit_rays(heads, cfg)
    t = np.asarray(depth, np.float64).reshape(cos.shape)
    hit = np.isfinite(t)
    z = np.where(hit, t * cos, np.nan)
    disp = fb / z
    col = np.arange(rows * cols) % cols
    inside = hit & (col[None, :] - np.nan_to_num(disp) >= -0.5)
    _, right = pair_poses(heads, cfg)
    c_right = np.asarray(right.position, np.float64)
    p = c_left[:, None, :] + np.where(hit, t, 0.0)[..., None] * d
    v = p - c_right[:, None, :]
    dist = np.linalg.norm(v, axis=-1)
    o = np.broadcast_to(c_right[:, None, :], p.shape).reshape(-1, 3)
    dirs = (v / np.maximum(dist, 1e-12)[..., None]).reshape(-1, 3)
    hits = caster.cast_rays(bvh, jnp.asarray(o, jnp.float32), jnp.asarray(dirs, jnp.float32),
                            backend=backend)
    tr = np.asarray(hits.t, np.float64).reshape(dist.shape)
    seen = tr >= dist - (0.02 + 2e-3 * dist)
    shape = (-1, rows, cols)
    return disp.reshape(shape).astype(np.float32), (inside & seen).reshape(shape)


def depth_sigma(z, cfg: StereoConfig):
    """The stereo error model: ``sigma_z = z**2 sigma_d / (f b)`` metres at depth z metres."""
    return np.asarray(z, np.float64) ** 2 * cfg.sigma_d_px / (cfg.focal_px * cfg.baseline_m)


def points_from_disparity(heads: sensors.Pose, disp, cfg: StereoConfig):
    """Stereo returns of disparities (m, rows, cols): (origins (m*n, 3), points (m*n, 3),
    valid (m*n,)) numpy, as a LIDAR's `scenarios.scan_frames`; origins are the left camera
    centres, invalid rays (no disparity, depth outside [min_range_m, `range_limit_m`]) have
    the point at the origin."""
    c_left, d, cos = _unit_rays(heads, cfg)
    dd = np.asarray(disp, np.float64).reshape(cos.shape)
    ok = np.isfinite(dd) & (dd > 0)
    z = cfg.focal_px * cfg.baseline_m / np.where(ok, dd, 1.0)
    ok &= (z >= cfg.min_range_m) & (z <= cfg.range_limit_m)
    t = np.where(ok, z / np.maximum(cos, 1e-9), 0.0)
    origins = np.broadcast_to(c_left[:, None, :], d.shape)
    points = origins + t[..., None] * d
    return (origins.reshape(-1, 3).astype(np.float32), points.reshape(-1, 3).astype(np.float32),
            ok.reshape(-1))


class StereoScan(NamedTuple):
    """Stereo views (numpy): the returns and what made them.

    origins, points, valid: (m*n, 3), (m*n, 3), (m*n,), as `points_from_disparity`.
    frames: `StereoFrames`. disparity: (m, rows, cols) float32 px, NaN where none.
    """

    origins: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    frames: StereoFrames
    disparity: np.ndarray


def scan_stereo(bvh: Bvh, surface: camera.Surface, heads: sensors.Pose, cfg: StereoConfig,
                sun_dir, key=None, *, backend: str = "auto",
                pairs_per_call: int = 4) -> StereoScan:
    """Stereo views from head poses (m,): render, SGBM, depth (host; `pairs_per_call` pairs
    rendered at a time, for memory). key: as `render_pairs` (per call c of pairs, the key is
    ``fold_in(key, c)``)."""
    m = int(np.shape(heads.pan)[0]) if np.ndim(heads.pan) else 1
    if np.ndim(heads.pan) == 0:
        heads = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], heads)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    parts = []
    step = max(1, int(pairs_per_call))
    for c, s in enumerate(range(0, m, step)):
        sub = jax.tree_util.tree_map(lambda x, s=s: jnp.asarray(x)[s:s + step], heads)
        frames = render_pairs(bvh, surface, sub, cfg, sun_dir, jax.random.fold_in(key, c),
                              backend=backend)
        disp = disparity(frames.left, frames.right, cfg)
        parts.append((points_from_disparity(sub, disp, cfg), frames, disp))
    cat = np.concatenate
    origins, points, valid = (cat([p[0][i] for p in parts]) for i in range(3))
    frames = StereoFrames(*(cat([p[1][i] for p in parts]) for i in range(5)))
    return StereoScan(origins, points, valid, frames, cat([p[2] for p in parts]))
