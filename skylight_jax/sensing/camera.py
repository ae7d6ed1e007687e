"""The lander camera: surface albedo, lunar photometry and 8-bit images (paper sections 4.2-4.3).

`render.render` shades bare geometry for figures; this module gives the surface an appearance
a feature detector can work on, and images a real camera would record:

* Albedo (`surface_albedo`, host): a per-vertex normal albedo of regolith, seeded from
  ``scene.config.seed``. Multi-scale variation is a few octaves of 3-D value noise (a hashed
  integer lattice, trilinearly interpolated with smoothstep weights) sampled at the mesh
  vertices; fresh craters (a seeded share of them) carry a bright ejecta blanket decaying as
  ``(r / R)**-3`` out to `generate.CRATER_EXTENT` radii, and rocks are brighter than the
  regolith around them. At a hit the vertex albedos are interpolated barycentrically and
  multiplied by finer octaves of the same noise evaluated at the hit point itself (below the
  mesh spacing, so low frames are textured too), each octave faded out where it is finer
  than two pixels (no aliasing).
* Photometry (`CameraConfig.photometry`): McEwen's lunar-Lambert function
  ``R = A [2 L(g) mu0 / (mu0 + mu) + (1 - L(g)) mu0]`` (mu0, mu the cosines of incidence and
  emission, g the phase angle), with ``L(g) = 1 - 0.019 g + 2.42e-4 g**2 - 1.46e-6 g**3``
  (g in degrees, clipped to [0, 1]): the cubic fit to lunar photometry quoted from McEwen
  (1996, LPSC XXVII) and used in lunar image processing; L = 1 is Lommel-Seeliger at zero
  phase, L = 0 Lambert. "lambert" (R = A mu0) and "lommel_seeliger" (L = 1) are the options.
  Cast shadows are hard (a shadow ray per lit pixel); the sky is black.
* Images (`render_frames`): exposure normalised (auto: a percentile of the surface radiance
  maps to a fixed level, or a fixed gain), optional Gaussian-approximated shot noise and read
  noise in electrons, quantised to 8 bits. Noise draws come from an explicit key.

Either ray-casting backend gives the same image (`caster.cast_rays`). OpenCV camera geometry
(`intrinsics`, `world_to_camera`, `pose_from_camera`): x right, y down, z along the boresight,
pixel (col, row) centres at integer coordinates; the package's pose convention is in
docs/DESIGN.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from skylight_jax.core import runtime
from skylight_jax.core.checks import choice, number
from skylight_jax.core.errors import ConfigError
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import Bvh
from skylight_jax.scene.generate import CRATER_EXTENT
from skylight_jax.sensing import sensors

__all__ = [
    "PHOTOMETRY",
    "PAPER_RESOLUTION",
    "AlbedoConfig",
    "CameraConfig",
    "Surface",
    "CameraFrames",
    "value_noise",
    "surface_albedo",
    "make_surface",
    "lunar_lambert_l",
    "reflectance",
    "render_radiance",
    "expose",
    "render_frames",
    "intrinsics",
    "world_to_camera",
    "pose_from_camera",
]

PHOTOMETRY = ("lunar_lambert", "lommel_seeliger", "lambert")
# Paper section 4.3: the lander camera is 15 x 15 deg, 1944 x 1944 pixels.
PAPER_RESOLUTION = 1944


@dataclasses.dataclass(frozen=True)
class AlbedoConfig:
    """The procedural albedo of the surface (assumptions; the paper textured its mesh by hand).

    mean: normal albedo of the regolith (mare soils are ~0.07-0.12).
    contrast: relative amplitude of the vertex octaves (albedo = mean * (1 + contrast * n),
        n in [-1, 1]).
    octaves, wavelength_m, persistence: vertex octaves of wavelength wavelength_m / 2**i,
        amplitude persistence**i.
    detail_octaves, detail_contrast: finer octaves evaluated at each hit point, starting at
        the scene's lattice spacing and halving; their relative amplitude.
    fresh_fraction: share of the craters with a bright (fresh) ejecta blanket.
    ejecta_gain: relative brightening at a fresh crater's rim (inside it too).
    rock_gain: relative brightening of rocks.
    """

    mean: float = 0.12
    contrast: float = 0.35
    octaves: int = 5
    wavelength_m: float = 32.0
    persistence: float = 0.7
    detail_octaves: int = 4
    detail_contrast: float = 0.4
    fresh_fraction: float = 0.3
    ejecta_gain: float = 0.6
    rock_gain: float = 0.8

    def __post_init__(self):
        c = "AlbedoConfig"
        number(c, "mean", self.mean, 0.0, 1.0, lo_open=True)
        number(c, "contrast", self.contrast, 0.0, 1.0)
        number(c, "octaves", self.octaves, 0, 12, integer=True)
        number(c, "wavelength_m", self.wavelength_m, 0.0, lo_open=True, unit="metres")
        number(c, "persistence", self.persistence, 0.0, 1.0, lo_open=True)
        number(c, "detail_octaves", self.detail_octaves, 0, 12, integer=True)
        number(c, "detail_contrast", self.detail_contrast, 0.0, 1.0)
        number(c, "fresh_fraction", self.fresh_fraction, 0.0, 1.0)
        number(c, "ejecta_gain", self.ejecta_gain, 0.0, 5.0)
        number(c, "rock_gain", self.rock_gain, 0.0, 5.0)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The lander camera and its image chain.

    fov_deg: field of view, degrees (section 4.3: 15 deg).
    resolution: pixels per side. The paper's camera is 1944 x 1944 (`PAPER_RESOLUTION`); the
        default 384 is a speed setting (stated assumption): the descent's 67 frames are 20 M
        rays with their shadow rays.
    photometry: one of `PHOTOMETRY` (default McEwen's lunar-Lambert).
    exposure: None (auto: the `auto_percentile` percentile of the frame's surface radiance maps
        to `auto_level` of full scale) or a fixed gain, full scale per unit reflectance.
    auto_percentile, auto_level: the auto exposure's percentile (in (0, 100]) and level (in
        (0, 1]).
    full_well_e: electrons at full scale (sets the shot noise).
    shot_noise: Poisson shot noise (Gaussian approximation, variance = electrons).
    read_noise_e: read noise, electrons rms (0: off).
    """

    fov_deg: float = 15.0  # section 4.3
    resolution: int = 384
    photometry: str = "lunar_lambert"
    exposure: float | None = None
    auto_percentile: float = 99.0
    auto_level: float = 0.9
    full_well_e: float = 20000.0
    shot_noise: bool = False
    read_noise_e: float = 0.0

    def __post_init__(self):
        c = "CameraConfig"
        number(c, "fov_deg", self.fov_deg, 0.0, 180.0, lo_open=True, hi_open=True,
               unit="degrees")
        number(c, "resolution", self.resolution, 8, 8192, integer=True)
        choice(c, "photometry", self.photometry, PHOTOMETRY)
        if self.exposure is not None:
            number(c, "exposure", self.exposure, 0.0, lo_open=True)
        number(c, "auto_percentile", self.auto_percentile, 0.0, 100.0, lo_open=True)
        number(c, "auto_level", self.auto_level, 0.0, 1.0, lo_open=True)
        number(c, "full_well_e", self.full_well_e, 1.0)
        if not isinstance(self.shot_noise, bool):
            raise ConfigError(f"CameraConfig.shot_noise must be true or false, got "
                              f"{self.shot_noise!r}")
        number(c, "read_noise_e", self.read_noise_e, 0.0, 1e6, unit="electrons")

    @property
    def spec(self) -> sensors.CameraSpec:
        return sensors.CameraSpec(fov_deg=self.fov_deg, resolution=int(self.resolution))

    @property
    def noisy(self) -> bool:
        return self.shot_noise or self.read_noise_e > 0


# --------------------------------------------------------------------------------------------
# Albedo


def _hash01(ix, iy, iz, seed):
    """A uniform number in [0, 1) per integer lattice point (murmur3's finaliser on a mix)."""
    u = jnp.uint32
    h = (ix.astype(u) * u(0x8DA6B343)) ^ (iy.astype(u) * u(0xD8163841)) \
        ^ (iz.astype(u) * u(0xCB1AB31F)) ^ (jnp.asarray(seed).astype(u) * u(0x165667B1))
    h = h ^ (h >> 16)
    h = h * u(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * u(0xC2B2AE35)
    h = h ^ (h >> 16)
    return (h >> 8).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))


def value_noise(points, wavelength, seed):
    """3-D value noise in [-1, 1]: (..., 3) metres -> (...,), lattice pitch `wavelength` m.

    Jittable; the same points, wavelength and seed give the same values everywhere.
    """
    q = jnp.asarray(points, jnp.float32) / wavelength
    i0 = jnp.floor(q)
    f = q - i0
    w = f * f * (3.0 - 2.0 * f)
    i0 = i0.astype(jnp.int32)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = _hash01(i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz, seed)
                wx = w[..., 0] if dx else 1.0 - w[..., 0]
                wy = w[..., 1] if dy else 1.0 - w[..., 1]
                wz = w[..., 2] if dz else 1.0 - w[..., 2]
                out = out + wx * wy * wz * h
    return 2.0 * out - 1.0


@runtime.jit
def _octaves(points, wavelengths, amps, seeds):
    """Sum of value-noise octaves, normalised by the amplitudes: (n, 3) -> (n,) in [-1, 1]."""
    total = jnp.zeros(points.shape[:-1], jnp.float32)
    for i in range(wavelengths.shape[0]):
        total = total + amps[i] * value_noise(points, wavelengths[i], seeds[i])
    return total / jnp.maximum(jnp.sum(amps), 1e-12)


def _seeds(scene_seed: int, salt: int, n: int) -> np.ndarray:
    return np.random.default_rng([int(scene_seed), salt]).integers(0, 2**31 - 1, n)


def surface_albedo(scene, cfg: AlbedoConfig | None = None) -> np.ndarray:
    """Normal albedo at every mesh vertex: (n_vertices,) float32 in [0.01, 0.9].

    scene: a `generate.Scene` (mesh vertices, craters, rocks, config.seed). Host function;
    deterministic in ``scene.config.seed``.
    """
    cfg = AlbedoConfig() if cfg is None else cfg
    v = np.asarray(scene.mesh.vertices, np.float64)
    seed = int(scene.config.seed)
    if cfg.octaves:
        wl = cfg.wavelength_m / 2.0 ** np.arange(cfg.octaves)
        amps = cfg.persistence ** np.arange(cfg.octaves)
        n = np.asarray(runtime.call(_octaves, jnp.asarray(v, jnp.float32),
                                    jnp.asarray(wl, jnp.float32), jnp.asarray(amps, jnp.float32),
                                    jnp.asarray(_seeds(seed, 1, cfg.octaves), jnp.uint32)))
    else:
        n = np.zeros(len(v))
    boost = np.zeros(len(v))
    tree = cKDTree(v[:, :2]) if len(v) else None
    craters = np.asarray(scene.craters, np.float64).reshape(-1, 3)
    if tree is not None and len(craters) and cfg.ejecta_gain > 0 and cfg.fresh_fraction > 0:
        fresh = np.random.default_rng([seed, 2]).random(len(craters)) < cfg.fresh_fraction
        for x, y, d in craters[fresh]:
            r0 = d / 2
            ids = np.asarray(tree.query_ball_point([x, y], CRATER_EXTENT * r0), np.int64)
            if ids.size:
                r = np.hypot(v[ids, 0] - x, v[ids, 1] - y)
                b = cfg.ejecta_gain * np.minimum(1.0, (np.maximum(r, 1e-9) / r0) ** -3)
                boost[ids] = np.maximum(boost[ids], b)
    rocks = np.asarray(scene.rocks, np.float64).reshape(-1, 3)
    if tree is not None and len(rocks) and cfg.rock_gain > 0:
        spacing = float(scene.config.lattice_spacing)
        for x, y, d in rocks:
            ids = np.asarray(tree.query_ball_point([x, y], max(0.6 * d, 0.75 * spacing)),
                             np.int64)
            boost[ids] = np.maximum(boost[ids], cfg.rock_gain)
    a = cfg.mean * (1.0 + cfg.contrast * n) * (1.0 + boost)
    return np.clip(a, 0.01, 0.9).astype(np.float32)


class Surface(NamedTuple):
    """What the camera needs of the scene's surface, per face (jax arrays).

    triangles: (n_faces, 3, 3) float32 vertices, metres. albedo: (n_faces, 3) float32, the
    vertex albedos of each face. normals: (n_faces, 3) float32 unit face normals.
    vertex_normals: (n_faces, 3, 3) float32 unit vertex normals of each face's vertices.
    detail: (k,) float32 wavelengths (metres) of the hit-point octaves; detail_amps (k,);
    detail_seeds (k,) uint32.
    """

    triangles: jax.Array
    albedo: jax.Array
    normals: jax.Array
    vertex_normals: jax.Array
    detail: jax.Array
    detail_amps: jax.Array
    detail_seeds: jax.Array
    detail_contrast: float


def make_surface(scene, bvh: Bvh, cfg: AlbedoConfig | None = None,
                 albedo: np.ndarray | None = None) -> Surface:
    """The `Surface` of a scene (host): its albedo (`surface_albedo`, or the per-vertex
    `albedo` (n_vertices,) given) gathered per face, and the detail octaves."""
    cfg = AlbedoConfig() if cfg is None else cfg
    faces = np.asarray(scene.mesh.faces, np.int64)
    verts = np.asarray(scene.mesh.vertices, np.float32)
    if albedo is None:
        albedo = surface_albedo(scene, cfg)
    albedo = np.asarray(albedo, np.float32)
    if albedo.shape != (len(verts),):
        raise ConfigError(f"make_surface.albedo must have shape ({len(verts)},), got "
                          f"{albedo.shape}")
    if bvh.n_faces != len(faces):
        raise ConfigError(f"make_surface.bvh has {bvh.n_faces} faces, the scene {len(faces)}")
    k = cfg.detail_octaves
    wl = float(scene.config.lattice_spacing) / 2.0 ** np.arange(k)
    return Surface(
        triangles=jnp.asarray(verts[faces]),
        albedo=jnp.asarray(albedo[faces]),
        normals=jnp.asarray(bvh.face_normals, jnp.float32),
        vertex_normals=jnp.asarray(np.asarray(scene.mesh.vertex_normals, np.float32)[faces]),
        detail=jnp.asarray(wl, jnp.float32),
        detail_amps=jnp.asarray(cfg.persistence ** np.arange(k), jnp.float32),
        detail_seeds=jnp.asarray(_seeds(int(scene.config.seed), 3, k), jnp.uint32),
        detail_contrast=float(cfg.detail_contrast),
    )


# --------------------------------------------------------------------------------------------
# Photometry


def lunar_lambert_l(phase_rad):
    """McEwen's L(g) of the lunar-Lambert function (cubic in degrees, clipped to [0, 1])."""
    g = jnp.rad2deg(phase_rad)
    return jnp.clip(1.0 - 0.019 * g + 2.42e-4 * g * g - 1.46e-6 * g * g * g, 0.0, 1.0)


def reflectance(photometry: str, albedo, mu0, mu, phase_rad):
    """Radiance factor of a surface element (unit sun), zero where unlit or unseen.

    photometry: one of `PHOTOMETRY`. albedo, mu0 (cos incidence), mu (cos emission),
    phase_rad: broadcastable arrays.
    """
    lit = (mu0 > 0) & (mu > 0)
    mu0c = jnp.where(lit, mu0, 0.0)
    if photometry == "lambert":
        r = albedo * mu0c
    else:
        ell = 1.0 if photometry == "lommel_seeliger" else lunar_lambert_l(phase_rad)
        ls = 2.0 * mu0c / jnp.where(lit, mu0c + mu, 1.0)
        r = albedo * (ell * ls + (1.0 - ell) * mu0c)
    return jnp.where(lit, r, 0.0)


@jax.jit
def _barycentric(tris, tri, point):
    """Barycentric weights (n, 3) of the hit points in their triangles."""
    f = jnp.maximum(tri, 0)
    a, b, c = tris[f, 0], tris[f, 1], tris[f, 2]
    e0, e1, ep = b - a, c - a, point - a
    d00 = jnp.sum(e0 * e0, -1)
    d01 = jnp.sum(e0 * e1, -1)
    d11 = jnp.sum(e1 * e1, -1)
    d20 = jnp.sum(ep * e0, -1)
    d21 = jnp.sum(ep * e1, -1)
    den = d00 * d11 - d01 * d01
    den = jnp.where(jnp.abs(den) > 0, den, 1.0)
    wb = jnp.clip((d11 * d20 - d01 * d21) / den, 0.0, 1.0)
    wc = jnp.clip((d00 * d21 - d01 * d20) / den, 0.0, 1.0 - wb)
    return jnp.stack([1.0 - wb - wc, wb, wc], axis=-1)


@jax.jit
def _detail(points, t, pixel_angle, wavelengths, amps, seeds):
    """Hit-point octaves (n,) in [-1, 1], each faded out where finer than 2-4 pixels."""
    footprint = jnp.where(jnp.isfinite(t), t, 0.0) * pixel_angle
    total = jnp.zeros(points.shape[:-1], jnp.float32)
    norm = jnp.zeros(points.shape[:-1], jnp.float32)
    for i in range(wavelengths.shape[0]):
        w = jnp.clip((wavelengths[i] / jnp.maximum(footprint, 1e-9) - 2.0) / 2.0, 0.0, 1.0)
        total = total + w * amps[i] * value_noise(points, wavelengths[i], seeds[i])
        norm = norm + amps[i]
    return total / jnp.maximum(norm, 1e-12)


@functools.partial(runtime.jit, static_argnames=("photometry",))
def _shade(surface: Surface, directions, t, tri, points, sun, pixel_angle, *, photometry):
    """Radiance factor before shadows, and the shadow rays (origins, directions)."""
    hit = tri >= 0
    f = jnp.maximum(tri, 0)
    w = _barycentric(surface.triangles, tri, points)
    nf = surface.normals[f]
    side = jnp.where(jnp.sum(nf * directions, -1, keepdims=True) > 0, -1.0, 1.0)
    nf = side * nf  # the side the ray sees, whatever the winding
    # Smooth shading: the vertex normals interpolated (the facets of the lattice would
    # otherwise dominate the image), kept on the seen side of the face.
    n = side * jnp.sum(w[..., None] * surface.vertex_normals[f], axis=-2)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n = jnp.where(jnp.sum(n * nf, -1, keepdims=True) > 0.05, n, nf)
    view = -directions
    mu0 = jnp.sum(n * sun, -1)
    mu = jnp.sum(n * view, -1)
    phase = jnp.arccos(jnp.clip(jnp.sum(view * sun, -1), -1.0, 1.0))
    albedo = jnp.sum(w * surface.albedo[f], axis=-1)
    if surface.detail.shape[0]:
        albedo = albedo * (1.0 + surface.detail_contrast * _detail(
            points, t, pixel_angle, surface.detail, surface.detail_amps, surface.detail_seeds))
    r = jnp.where(hit, reflectance(photometry, albedo, mu0, mu, phase), 0.0)
    # A smooth normal can face the sun where the face does not: such pixels are unlit.
    r = jnp.where(jnp.sum(nf * sun, -1) > 0, r, 0.0)
    eps = 1e-3 + 1e-6 * jnp.max(jnp.abs(points), axis=-1, keepdims=True)
    lit = r > 0
    return r, points + eps * nf, jnp.where(lit[:, None], sun[None, :], 0.0)


class CameraFrames(NamedTuple):
    """Camera frames (numpy).

    image: (m, rows, cols) uint8. radiance: (m, rows, cols) float32 reflectance before
    exposure. depth: (m, rows, cols) float32 metres along each pixel's unit ray (inf: sky).
    gain: (m,) float64 full scale per unit reflectance used. lit_fraction: (m,) share of
    pixels on a lit surface.
    """

    image: np.ndarray
    radiance: np.ndarray
    depth: np.ndarray
    gain: np.ndarray
    lit_fraction: np.ndarray


def _check_sun(sun_dir) -> np.ndarray:
    sun = np.asarray(sun_dir, np.float64)
    if sun.shape != (3,) or not np.all(np.isfinite(sun)) or np.linalg.norm(sun) == 0:
        raise ConfigError(f"render_frames.sun_dir must be a finite non-zero (3,) vector, got "
                          f"{sun_dir!r}")
    return sun / np.linalg.norm(sun)


def _expose(radiance, cfg: CameraConfig) -> float:
    if cfg.exposure is not None:
        return float(cfg.exposure)
    lit = radiance[radiance > 0]
    if lit.size == 0:
        return 1.0  # nothing lit: any gain gives a black frame
    return cfg.auto_level / max(float(np.percentile(lit, cfg.auto_percentile)), 1e-12)


def _check_poses(poses: sensors.Pose) -> sensors.Pose:
    pos = np.asarray(poses.position, np.float32)
    if pos.shape == (3,):
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], poses)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ConfigError(f"render_frames.poses must have position (m, 3), got {pos.shape}")
    return poses


def render_radiance(bvh: Bvh, surface: Surface, poses: sensors.Pose, cfg: CameraConfig,
                    sun_dir, *, backend: str = "auto",
                    frames_per_cast: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The scene as the camera sees it before exposure (host; casts through
    `caster.cast_rays`): (radiance (m, rows, cols) float32 reflectance, zero in shadow and
    sky; depth (m, rows, cols) float32 metres along each pixel's unit ray, inf: sky).

    Arguments as `render_frames`.
    """
    if not isinstance(cfg, CameraConfig):
        raise ConfigError(f"render_frames.cfg must be a CameraConfig, got {type(cfg).__name__}")
    sun = jnp.asarray(_check_sun(sun_dir), jnp.float32)
    poses = _check_poses(poses)
    pos = np.asarray(poses.position, np.float32)
    spec = cfg.spec
    rows, cols = spec.shape
    pixel_angle = jnp.float32(2 * math.tan(math.radians(cfg.fov_deg) / 2) / cols)
    m = pos.shape[0]
    radiance = np.zeros((m, rows, cols), np.float32)
    depth = np.zeros((m, rows, cols), np.float32)
    step = max(1, int(frames_per_cast))
    for s in range(0, m, step):
        sl = slice(s, min(m, s + step))
        sub = jax.tree_util.tree_map(lambda x, sl=sl: jnp.asarray(x, jnp.float32)[sl], poses)
        d = jax.vmap(lambda p: sensors.ray_directions(p, spec))(sub).reshape(-1, 3)
        o = jnp.repeat(jnp.asarray(pos[sl]), spec.n_rays, axis=0)
        hits = caster.cast_rays(bvh, o, d, backend=backend)
        r, so, sd = runtime.call(_shade, surface, d, hits.t, hits.triangle, hits.point, sun,
                                 pixel_angle, photometry=cfg.photometry)
        shadow = caster.cast_rays(bvh, so, sd, backend=backend)
        r = jnp.where(shadow.triangle < 0, r, 0.0)
        k = sl.stop - sl.start
        radiance[sl] = np.asarray(r).reshape(k, rows, cols)
        depth[sl] = np.asarray(hits.t).reshape(k, rows, cols)
    return radiance, depth


def expose(radiance, cfg: CameraConfig, key=None, *, gain=None) -> tuple[np.ndarray,
                                                                         np.ndarray]:
    """8-bit images from radiance (m, rows, cols): (image (m, rows, cols) uint8, gain (m,)
    float64 full scale per unit reflectance).

    gain: None (each frame's from `cfg`: fixed or auto exposure) or (m,) gains to use (a
    stereo pair shares its left camera's). key: PRNG key for shot / read noise (required when
    the config has noise; frame i uses ``jax.random.split(key, m)[i]``).
    """
    if cfg.noisy and key is None:
        raise ConfigError("render_frames.key is required when CameraConfig.shot_noise or "
                          "read_noise_e > 0")
    radiance = np.asarray(radiance, np.float32)
    m = radiance.shape[0]
    if gain is None:
        gain = np.array([_expose(radiance[i], cfg) for i in range(m)])
    gain = np.asarray(gain, np.float64).reshape(m)
    electrons = np.clip(radiance * gain[:, None, None], 0.0, None) * cfg.full_well_e
    if cfg.noisy:
        keys = jax.random.split(key, m)
        for i in range(m):
            ks, kr = jax.random.split(keys[i])
            e = jnp.asarray(electrons[i])
            if cfg.shot_noise:
                e = e + jnp.sqrt(e) * jax.random.normal(ks, e.shape)
            if cfg.read_noise_e > 0:
                e = e + cfg.read_noise_e * jax.random.normal(kr, e.shape)
            electrons[i] = np.asarray(e)
    image = np.clip(np.rint(electrons / cfg.full_well_e * 255.0), 0, 255).astype(np.uint8)
    return image, gain


def render_frames(bvh: Bvh, surface: Surface, poses: sensors.Pose, cfg: CameraConfig,
                  sun_dir, key=None, *, backend: str = "auto",
                  frames_per_cast: int = 8) -> CameraFrames:
    """Render the camera's frames from poses (m,) (host; casts through `caster.cast_rays`).

    bvh, surface: the scene (`make_surface`). poses: a `sensors.Pose` with position (m, 3)
    (or one pose, (3,)). cfg: `CameraConfig`. sun_dir: (3,) toward the sun (normalised here).
    key: PRNG key for shot / read noise (required when the config has noise; frame i uses
    ``jax.random.split(key, m)[i]``). frames_per_cast: frames per ray-casting call (memory).
    """
    if not isinstance(cfg, CameraConfig):
        raise ConfigError(f"render_frames.cfg must be a CameraConfig, got {type(cfg).__name__}")
    if cfg.noisy and key is None:
        raise ConfigError("render_frames.key is required when CameraConfig.shot_noise or "
                          "read_noise_e > 0")
    radiance, depth = render_radiance(bvh, surface, poses, cfg, sun_dir, backend=backend,
                                      frames_per_cast=frames_per_cast)
    image, gain = expose(radiance, cfg, key)
    lit = (radiance > 0).reshape(radiance.shape[0], -1).mean(axis=1)
    return CameraFrames(image, radiance, depth, gain, lit)


# --------------------------------------------------------------------------------------------
# OpenCV camera geometry


def intrinsics(fov_deg: float, shape) -> np.ndarray:
    """The pinhole matrix K (3, 3) float64 of `sensors.ray_directions`' camera, in OpenCV's
    pixel convention (the centre of pixel (col, row) at (col, row))."""
    rows, cols = shape
    f = cols / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, cols / 2.0 - 0.5], [0.0, f, rows / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def world_to_camera(pose: sensors.Pose) -> tuple[np.ndarray, np.ndarray]:
    """(R (..., 3, 3), C (..., 3)) float64: x_cam = R (x_world - C); rows of R are the image
    right, image down and boresight axes (OpenCV)."""
    f, r, u = (np.asarray(a, np.float64) for a in sensors.pose_axes(pose))
    return np.stack([r, -u, f], axis=-2), np.asarray(pose.position, np.float64)


def pose_from_camera(R, C) -> sensors.Pose:
    """The `sensors.Pose` of a camera with rotation R (3, 3) (world to camera) and centre C."""
    R = np.asarray(R, np.float64)
    f = R[2]
    pan = math.atan2(f[1], f[0])
    tilt = math.asin(float(np.clip(f[2], -1.0, 1.0)))
    r0 = np.array([math.sin(pan), -math.cos(pan), 0.0])
    u0 = np.cross(r0, f)
    roll = math.atan2(float(R[0] @ u0), float(R[0] @ r0))
    return sensors.Pose(jnp.asarray(np.asarray(C, np.float64), jnp.float32),
                        jnp.float32(pan), jnp.float32(tilt), jnp.float32(roll))
