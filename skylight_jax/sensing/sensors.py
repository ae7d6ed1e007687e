"""Sensor models: poses, pinhole ray bundles, flash-LIDAR scans (paper sections 4.2-4.4).

Frame and angles follow docs/DESIGN.md: x east, y north, z up, metres; radians inside,
degrees only in `*_deg` fields and arguments. A `Pose` is a position plus pan (yaw of the
boresight, counter-clockwise from east), tilt (elevation, -pi/2 = nadir) and roll.

Pure, jittable pieces: `ray_directions`, `make_scanner(spec)` (returns
``scan_fn(bvh, pose, key=None) -> Scan`` using the JAX ray caster; vmap it over poses or over
anything else). Host conveniences: `scan` and `scan_many`, which pick a ray-casting backend
('auto' = Embree on the CPU when installed, else JAX) and give the same `Scan` either way,
because noise and dropout are applied by the same JAX code after the cast.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import NOISE_BOUNDS, number
from skylight_jax.raycast import caster
from skylight_jax.sensing import noise

__all__ = [
    "Pose",
    "make_pose",
    "LidarSpec",
    "CameraSpec",
    "LANDER_LIDAR",
    "LANDER_CAMERA",
    "ROVER_LIDAR",
    "ROVER_CAMERA",
    "Scan",
    "ray_directions",
    "pose_axes",
    "make_scanner",
    "scan",
    "scan_many",
]


class Pose(NamedTuple):
    """A sensor pose (float32 jax arrays, any common leading batch shape ``...``).

    position: (..., 3) metres. pan: (...) rad, yaw of the boresight counter-clockwise from
    +x (east). tilt: (...) rad, elevation of the boresight (0 horizontal, -pi/2 nadir).
    roll: (...) rad, turns the image about the boresight (positive turns the image's right
    axis toward its up axis).
    """

    position: jax.Array
    pan: jax.Array
    tilt: jax.Array
    roll: jax.Array


def make_pose(position, pan_deg, tilt_deg, roll_deg=0.0) -> Pose:
    """A `Pose` from degrees; position (..., 3) and the angles broadcast together.

    position: (..., 3) metres; pan_deg, tilt_deg, roll_deg: (...) degrees.
    """
    position = jnp.asarray(position, jnp.float32)
    if position.ndim < 1 or position.shape[-1] != 3:
        raise ValueError(f"make_pose.position must have shape (..., 3), got {position.shape}")
    angles = [jnp.deg2rad(jnp.asarray(a, jnp.float32)) for a in (pan_deg, tilt_deg, roll_deg)]
    try:
        batch = jnp.broadcast_shapes(position.shape[:-1], *(a.shape for a in angles))
    except ValueError:
        raise ValueError(
            "make_pose: position (..., 3) and the angles must broadcast, got "
            f"{position.shape}, {[a.shape for a in angles]}"
        ) from None
    return Pose(
        position=jnp.broadcast_to(position, batch + (3,)),
        pan=jnp.broadcast_to(angles[0], batch),
        tilt=jnp.broadcast_to(angles[1], batch),
        roll=jnp.broadcast_to(angles[2], batch),
    )


def _resolution_shape(name: str, resolution) -> tuple[int, int]:
    if isinstance(resolution, int | np.integer) and not isinstance(resolution, bool):
        rows = cols = int(resolution)
    elif (
        isinstance(resolution, tuple)
        and len(resolution) == 2
        and all(isinstance(v, int | np.integer) for v in resolution)
    ):
        rows, cols = (int(v) for v in resolution)
    else:
        raise ValueError(
            f"{name}.resolution must be an int or (rows, cols) ints, got {resolution!r}"
        )
    if rows < 1 or cols < 1 or rows * cols > 2**28:
        raise ValueError(
            f"{name}.resolution must be >= 1 per side and <= 2**28 pixels, got {resolution!r}"
        )
    return rows, cols


def _check_fov(name: str, fov_deg) -> None:
    number(name, "fov_deg", fov_deg, 0, 180, lo_open=True, hi_open=True, unit="degrees")


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera with square pixels.

    fov_deg: horizontal field of view (across columns), degrees, in (0, 180); the vertical one
        follows from the aspect ratio (equal for square images, as in the paper).
    resolution: int (square) or (rows, cols).
    """

    fov_deg: float
    resolution: int | tuple[int, int]

    def __post_init__(self):
        _check_fov(type(self).__name__, self.fov_deg)
        _resolution_shape(type(self).__name__, self.resolution)
        object.__setattr__(self, "fov_deg", float(self.fov_deg))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the image."""
        return _resolution_shape(type(self).__name__, self.resolution)

    @property
    def n_rays(self) -> int:
        rows, cols = self.shape
        return rows * cols


@dataclasses.dataclass(frozen=True)
class LidarSpec(CameraSpec):
    """A flash LIDAR: a pinhole ray bundle with a range limit and optional error models.

    fov_deg, resolution: as `CameraSpec`.
    max_range: metres, > 0; returns beyond it are invalid.
    range_noise_std: metres, in [0, 100] (`checks.NOISE_BOUNDS`, as the sensitivity batch), std
        of Gaussian noise added to valid ranges (needs a key).
    dropout: probability in [0, 1) that a valid return is dropped (needs a key).
    """

    max_range: float = 1000.0
    range_noise_std: float = 0.0
    dropout: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        c = type(self).__name__
        number(c, "max_range", self.max_range, 0, lo_open=True, unit="metres")
        lo, hi, _ = NOISE_BOUNDS["range_std"]
        number(c, "range_noise_std", self.range_noise_std, lo, hi, unit="metres")
        number(c, "dropout", self.dropout, 0, 1, hi_open=True)
        for name in ("max_range", "range_noise_std", "dropout"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def noisy(self) -> bool:
        return self.range_noise_std > 0 or self.dropout > 0


# Paper section 4.3: lander camera 15 x 15 deg, 1944 x 1944; flash LIDAR 15 deg, 128 x 128,
# co-located. The paper gives no lander LIDAR range; 1000 m covers the final 500 m of descent.
LANDER_LIDAR = LidarSpec(fov_deg=15.0, resolution=128, max_range=1000.0)
LANDER_CAMERA = CameraSpec(fov_deg=15.0, resolution=1944)
# Paper section 4.4: rover flash LIDAR 45 deg, 128 x 128; stereo cameras 45 deg, 1000 x 1000,
# on a pan-tilt head. The paper gives no rover LIDAR range; 120 m is our assumption (typical
# of short-range flash LIDARs, and beyond the 100 m target area seen from its edge).
ROVER_LIDAR = LidarSpec(fov_deg=45.0, resolution=128, max_range=120.0)
ROVER_CAMERA = CameraSpec(fov_deg=45.0, resolution=1000)


class Scan(NamedTuple):
    """One or more LIDAR frames (leading batch axes ``...`` for `scan_many`).

    origins: (..., n, 3) float32 metres, the sensor position for every ray.
    points: (..., n, 3) float32 metres, the (noisy) return of each valid ray; for an invalid
        ray (a miss, beyond max_range, or dropped) it equals the origin.
    valid: (..., n) bool.
    range: (..., n) float32 metres along the unit ray, inf where invalid.
    """

    origins: jax.Array
    points: jax.Array
    valid: jax.Array
    range: jax.Array


def pose_axes(pose: Pose):
    """Boresight f, image right r and image up u of a pose (after roll), each (..., 3) unit.

    f = (cos t cos p, cos t sin p, sin t), r = (sin p, -cos p, 0), u = r x f (docs/DESIGN.md);
    roll turns (r, u) about f.
    """
    p, t, k = pose.pan, pose.tilt, pose.roll
    f = jnp.stack([jnp.cos(t) * jnp.cos(p), jnp.cos(t) * jnp.sin(p), jnp.sin(t)], axis=-1)
    r = jnp.stack([jnp.sin(p), -jnp.cos(p), jnp.zeros_like(p)], axis=-1)
    u = jnp.cross(r, f)
    ck, sk = jnp.cos(k)[..., None], jnp.sin(k)[..., None]
    return f, ck * r + sk * u, ck * u - sk * r


def _pixel_tangents(spec: CameraSpec):
    """Image-plane coordinates (n,) x and y of the pixel centres, row-major, row 0 on top."""
    rows, cols = spec.shape
    half = math.tan(math.radians(spec.fov_deg) / 2)
    x = ((np.arange(cols) + 0.5) / cols * 2 - 1) * half
    y = (1 - (np.arange(rows) + 0.5) / rows * 2) * half * rows / cols
    xx, yy = np.meshgrid(x, y)  # (rows, cols)
    return jnp.asarray(xx.ravel(), jnp.float32), jnp.asarray(yy.ravel(), jnp.float32)


def ray_directions(pose: Pose, spec: CameraSpec):
    """Unit ray directions of every pixel, world frame: (..., n_rays, 3) float32.

    Pixel (row, col) is ray ``row * cols + col``; row 0 is the top of the image, column 0 its
    left. Pure JAX: jittable and vmappable over poses.
    """
    f, r, u = pose_axes(pose)
    x, y = _pixel_tangents(spec)
    d = f[..., None, :] + x[:, None] * r[..., None, :] + y[:, None] * u[..., None, :]
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def _finish(spec: LidarSpec, origin, directions, t, key) -> Scan:
    """Turn first-hit distances of one frame into a `Scan`, applying noise and dropout.

    origin: (3,); directions: (n, 3) unit; t: (n,) metres (inf = no return).
    """
    n = directions.shape[0]
    valid = jnp.isfinite(t)
    rng = jnp.where(valid, t, 0.0)
    if spec.noisy:  # the error models of `noise`, so scans and sensitivity batches agree
        k_noise, k_drop = jax.random.split(key)
        if spec.range_noise_std > 0:
            rng = noise.range_noise(k_noise, rng, spec.range_noise_std, 0.0)
        if spec.dropout > 0:
            valid = valid & noise.dropout_mask(k_drop, (n,), spec.dropout)
    origins = jnp.broadcast_to(origin, (n, 3))
    points = jnp.where(valid[:, None], origins + rng[:, None] * directions, origins)
    return Scan(
        origins=origins,
        points=points,
        valid=valid,
        range=jnp.where(valid, rng, jnp.inf).astype(jnp.float32),
    )


def _check_key(spec: LidarSpec, key, where: str) -> None:
    if spec.noisy and key is None:
        raise ValueError(
            f"{where}.key is required when LidarSpec.range_noise_std > 0 or dropout > 0"
        )


def _check_spec(spec, where: str) -> None:
    if not isinstance(spec, LidarSpec):
        raise ValueError(f"{where}.spec must be a LidarSpec, got {type(spec).__name__}")


def make_scanner(spec: LidarSpec, *, chunk_size: int | None = None, exact_t: bool = True):
    """A pure scan function for one LIDAR spec (JAX ray caster; jit and vmap it freely).

    Returns ``scan_fn(bvh, pose, key=None) -> Scan`` for one pose (position (3,), scalar
    angles); ``key`` is needed when the spec has noise or dropout. ``chunk_size`` (static) is
    the lane count of the caster's refilled pool (`caster.trace`; default the execution
    policy's `ray_lanes`); results do not depend on it. ``bvh`` may also be an
    `EmbreeScene` (Embree through a host callback, for programs run on the CPU) or a
    `WarpScene` (Warp on a CUDA GPU or the CPU), from `caster.jit_scene`; ``exact_t`` False
    takes those libraries' own distances (`caster.trace`).
    """
    _check_spec(spec, "make_scanner")
    chunk = chunk_size or caster.default_chunk_size()

    def scan_fn(bvh, pose: Pose, key=None) -> Scan:
        _check_key(spec, key, "scan_fn")
        d = ray_directions(pose, spec)
        o = jnp.broadcast_to(pose.position, d.shape)
        hits = caster.trace(bvh, o, d, spec.max_range, chunk_size=chunk, exact_t=exact_t)
        return _finish(spec, pose.position, d, hits.t, key)

    return scan_fn


@functools.partial(runtime.jit, static_argnames=("spec",))
def _finish_many(spec, origins, directions, t, keys):
    if keys is None:
        return jax.vmap(lambda o, d, tt: _finish(spec, o, d, tt, None))(origins, directions, t)
    return jax.vmap(lambda o, d, tt, k: _finish(spec, o, d, tt, k))(origins, directions, t, keys)


_directions_jit = runtime.jit(ray_directions, static_argnames=("spec",))


def _check_pose(pose, where: str, batched: bool) -> None:
    if not isinstance(pose, Pose):
        raise ValueError(f"{where}.pose must be a sensors.Pose (see make_pose), got {type(pose)}")
    shape = np.shape(pose.position)
    if not batched and shape != (3,):
        raise ValueError(f"{where}.pose must be a single pose (position (3,)), got {shape}")
    if batched and (len(shape) < 2 or shape[-1] != 3):
        raise ValueError(
            f"{where}.poses must have position (..., 3) with a batch axis, got {shape}"
        )


def _scan_frames(bvh, flat: Pose, spec: LidarSpec, keys, backend: str) -> Scan:
    """Frames for m poses (leading axis m), keys (m, ...) or None; one chunked cast."""
    m = flat.position.shape[0]
    n = spec.n_rays
    d = runtime.call(_directions_jit, flat, spec)  # (m, n, 3)
    o = jnp.broadcast_to(flat.position[:, None, :], (m, n, 3))
    # All frames' rays in one call, with the policy's lanes (on an accelerator one big pool).
    hits = caster.cast_rays(bvh, o.reshape(-1, 3), d.reshape(-1, 3), spec.max_range,
                             backend=backend)
    return runtime.call(_finish_many, spec, flat.position, d, hits.t.reshape(m, n), keys)


def scan(bvh, pose: Pose, spec: LidarSpec, key=None, *, backend: str = "auto") -> Scan:
    """Simulate one LIDAR frame from one pose.

    bvh: `Bvh` or `LazyBvh` of the scene (`caster.cast_rays`). pose: one `Pose`. spec:
    `LidarSpec`. key: jax PRNG key, required when the spec has range noise or dropout.
    backend: 'jax' | 'embree' | 'warp' | 'auto' (`caster.resolve_backend`).
    Returns a `Scan` with n = spec.n_rays rays in row-major pixel order.
    """
    _check_spec(spec, "scan")
    _check_pose(pose, "scan", batched=False)
    _check_key(spec, key, "scan")
    # Both backends share the chunked cast (compiled once per ray count, whatever the spec)
    # and the same JAX noise and dropout code.
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], pose)
    keys = None if key is None else jnp.asarray(key)[None]
    out = _scan_frames(bvh, one, spec, keys, caster.resolve_backend(backend))
    return jax.tree_util.tree_map(lambda x: x[0], out)


def scan_many(bvh, poses: Pose, spec: LidarSpec, key=None, *, backend: str = "auto") -> Scan:
    """Simulate one LIDAR frame per pose; poses have leading batch shape (...).

    Frame i (in C order of the batch) uses ``jax.random.split(key, m)[i]`` as its key, so it
    equals ``scan(bvh, pose_i, spec, keys[i])``. All frames' rays are cast in one chunked call,
    each frame's rays contiguous. Returns a `Scan` with leading shape (..., n_rays).
    """
    _check_spec(spec, "scan_many")
    _check_pose(poses, "scan_many", batched=True)
    _check_key(spec, key, "scan_many")
    batch = tuple(np.shape(poses.position)[:-1])
    m = math.prod(batch)
    flat = Pose(
        position=jnp.reshape(jnp.asarray(poses.position, jnp.float32), (m, 3)),
        pan=jnp.reshape(jnp.asarray(poses.pan, jnp.float32), (m,)),
        tilt=jnp.reshape(jnp.asarray(poses.tilt, jnp.float32), (m,)),
        roll=jnp.reshape(jnp.asarray(poses.roll, jnp.float32), (m,)),
    )
    keys = None if key is None else jax.random.split(key, m)
    out = _scan_frames(bvh, flat, spec, keys, caster.resolve_backend(backend))
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)
