"""Sensor and localization error models, all driven by explicit `jax.random` keys.

Beyond the paper, which assumed perfect poses and noise-free LIDAR (its section 7 names both as
future work). Every function is pure, takes the key first, and takes its noise magnitudes as
(traceable) arrays, so a sweep can `jax.vmap` over them. A magnitude of exactly zero returns
the input unchanged bit for bit: the noisy branch is chosen with `jnp.where`, never by adding a
zero-scaled sample, so ``NoiseConfig()`` reproduces the noise-free pipeline exactly.

Models:

- `range_noise`: Gaussian range error with standard deviation
  ``sqrt(std**2 + (frac * range)**2)`` (a constant floor and a range-proportional part,
  independent, so added in quadrature); misses (``inf``) stay misses; ranges stay >= 0.
- `dropout_mask`: each return independently lost with probability ``p``.
- `pointing_noise`: independent Gaussian errors on the commanded pan and tilt.
- `odometry_drift`: dead reckoning along the traverse. Heading error and a position error
  are random walks in distance travelled: after ``s`` metres their variances are
  ``sigma_heading**2 * s`` and (per axis) ``sigma_pos**2 * s``. The heading error also turns
  each later displacement, so position errors grow faster than ``sqrt(s)`` when it is on.
- `lander_pose_error`: independent Gaussian position and attitude errors per lander view.
- `rigid_displace`: what carving sees when a scan is placed with an erroneous pose estimate: the
  scan moved rigidly about its sensor origin.

Units: metres and radians inside; degrees only in `NoiseConfig` fields named ``*_deg``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from skylight_jax.core.checks import NOISE_BOUNDS, number

__all__ = [
    "NoiseConfig",
    "apply_lidar_noise",
    "drift_scans",
    "dropout_mask",
    "lander_pose_error",
    "odometry_drift",
    "perturb_pointing",
    "pointing_noise",
    "range_noise",
    "rigid_displace",
]


def range_noise(key, ranges, std, frac):
    """Add Gaussian range noise.

    key: a PRNG key. ranges: (...) float, metres (``inf`` for a miss).
    std: () metres, the constant part. frac: () dimensionless, the part proportional to range.
    Returns (...) noisy ranges, clipped at 0; misses and zero-noise entries are unchanged.
    """
    ranges = jnp.asarray(ranges)
    std = jnp.asarray(std, ranges.dtype)
    frac = jnp.asarray(frac, ranges.dtype)
    finite = jnp.isfinite(ranges)
    r = jnp.where(finite, ranges, 0.0)
    sigma = jnp.sqrt(std * std + (frac * r) ** 2)
    noisy = jnp.maximum(r + sigma * jax.random.normal(key, ranges.shape, ranges.dtype), 0.0)
    return jnp.where(finite & (sigma > 0), noisy, ranges)


def dropout_mask(key, shape, p):
    """Which returns survive a random dropout.

    key: a PRNG key. shape: the ray array's shape. p: () probability in [0, 1] that a return is
    lost. Returns a bool array of `shape`, True where the return is kept (all True at p = 0).
    """
    return jax.random.uniform(key, shape) >= jnp.asarray(p, jnp.float32)


def pointing_noise(key, pan, tilt, std_rad):
    """Perturb commanded pan and tilt angles.

    key: a PRNG key. pan, tilt: (...) radians. std_rad: () radians, the standard deviation of
    each angle's independent Gaussian error. Returns (pan, tilt), unchanged where std_rad == 0.
    """
    pan = jnp.asarray(pan)
    tilt = jnp.asarray(tilt)
    std = jnp.asarray(std_rad, pan.dtype)
    kp, kt = jax.random.split(key)
    dp = jax.random.normal(kp, jnp.broadcast_shapes(pan.shape, std.shape), pan.dtype)
    dt = jax.random.normal(kt, jnp.broadcast_shapes(tilt.shape, std.shape), tilt.dtype)
    on = std > 0
    return jnp.where(on, pan + std * dp, pan), jnp.where(on, tilt + std * dt, tilt)


def perturb_pointing(key, pose, std_rad):
    """`pointing_noise` applied to a `sensors.Pose` (any NamedTuple with pan and tilt)."""
    pan, tilt = pointing_noise(key, pose.pan, pose.tilt, std_rad)
    return pose._replace(pan=pan, tilt=tilt)


def odometry_drift(key, positions, sigma_pos, sigma_heading, *, distances=None):
    """Dead-reckoning errors along a traverse: random walks per metre travelled.

    key: a PRNG key. positions: (k, 2) or (k, 3) float, metres, the true poses in traverse
    order (the first is the known start, error zero). sigma_pos: () m / sqrt(m), per-axis
    position random walk (x, y and z). sigma_heading: () rad / sqrt(m), heading random walk.
    distances: optional (k,) metres, the path length travelled up to each pose (default: the
    cumulative straight-line distance between consecutive positions); it sets the variances.

    Returns (dpos (k, 3) metres, dheading (k,) radians): the estimated pose is the true one
    plus these. Segment ``i`` adds ``N(0, sigma_pos**2 * d_i)`` per axis and
    ``N(0, sigma_heading**2 * d_i)`` to the heading, and the heading error held at its start
    turns that segment's displacement (so estimated positions are the integral of turned
    steps, as in odometry).
    """
    positions = jnp.asarray(positions, jnp.float32)
    if positions.ndim != 2 or positions.shape[1] not in (2, 3):
        raise ValueError(f"odometry_drift.positions must be (k, 2) or (k, 3), got shape "
                         f"{positions.shape}")
    k = positions.shape[0]
    step_xy = jnp.diff(positions[:, :2], axis=0, prepend=positions[:1, :2])
    if distances is None:
        dstep = jnp.linalg.norm(jnp.diff(positions, axis=0, prepend=positions[:1]), axis=-1)
    else:
        distances = jnp.asarray(distances, jnp.float32)
        if distances.shape != (k,):
            raise ValueError(f"odometry_drift.distances must have shape ({k},), got "
                             f"{distances.shape}")
        dstep = jnp.maximum(jnp.diff(distances, prepend=distances[:1]), 0.0)
    sigma_pos = jnp.asarray(sigma_pos, jnp.float32)
    sigma_heading = jnp.asarray(sigma_heading, jnp.float32)
    kp, kh = jax.random.split(key)
    root = jnp.sqrt(dstep)
    dh_steps = jnp.where(sigma_heading > 0,
                         sigma_heading * root * jax.random.normal(kh, (k,)), 0.0)
    dheading = jnp.cumsum(dh_steps)
    # Heading error at the start of each segment turns that segment's displacement.
    held = jnp.concatenate([jnp.zeros((1,)), dheading[:-1]])
    c, s = jnp.cos(held), jnp.sin(held)
    turned = jnp.stack([(c - 1.0) * step_xy[:, 0] - s * step_xy[:, 1],
                        s * step_xy[:, 0] + (c - 1.0) * step_xy[:, 1]], -1)
    walk = jnp.where(sigma_pos > 0,
                     sigma_pos * root[:, None] * jax.random.normal(kp, (k, 3)), 0.0)
    dpos = jnp.cumsum(walk.at[:, :2].add(turned), axis=0)
    return dpos, dheading


def lander_pose_error(key, poses, pos_std, att_std):
    """Independent Gaussian pose errors for each lander view.

    key: a PRNG key. poses: a `sensors.Pose` (position (..., 3) m; pan, tilt, roll (...) rad).
    pos_std: () metres per axis. att_std: () radians on each of pan, tilt and roll.
    Returns a Pose of the same type, unchanged bit for bit where a std is zero.
    """
    position = jnp.asarray(poses.position)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    pos_std = jnp.asarray(pos_std, position.dtype)
    att_std = jnp.asarray(att_std, position.dtype)
    new_pos = jnp.where(pos_std > 0,
                        position + pos_std * jax.random.normal(k1, position.shape,
                                                               position.dtype), position)

    def turn(k, a):
        a = jnp.asarray(a)
        return jnp.where(att_std > 0, a + att_std * jax.random.normal(k, a.shape, a.dtype), a)

    return poses._replace(position=new_pos, pan=turn(k2, poses.pan), tilt=turn(k3, poses.tilt),
                          roll=turn(k4, poses.roll))


def rigid_displace(origins, points, dpos, dheading):
    """Place a scan with an erroneous pose: turn it about its origin by dheading, shift by dpos.

    origins: (n, 3) metres (one sensor origin repeated, or per ray); points: (n, 3) metres.
    dpos: (3,) metres; dheading: () radians, counter-clockwise about +z.
    Returns (origins, points) as the estimated pose places them; unchanged bit for bit when
    dpos and dheading are zero. Use `jax.vmap` for one error per scan.
    """
    origins = jnp.asarray(origins)
    points = jnp.asarray(points)
    dpos = jnp.asarray(dpos, points.dtype)
    dheading = jnp.asarray(dheading, points.dtype)
    c, s = jnp.cos(dheading), jnp.sin(dheading)
    rel = points - origins
    turned = jnp.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1],
                        rel[..., 2]], -1)
    new_points = jnp.where(dheading != 0, origins + turned, points)
    moved = jnp.any(dpos != 0)
    return (jnp.where(moved, origins + dpos, origins), jnp.where(moved, new_points + dpos,
                                                                  new_points))


def apply_lidar_noise(key, origins, points, valid, range_std=0.0, range_frac=0.0, dropout=0.0):
    """Range noise and dropout on one scan's returns.

    key: a PRNG key. origins, points: (n, 3) metres (invalid rays carry their origin, per the
    Scan contract); valid: (n,) bool. range_std: () m; range_frac: (); dropout: () in [0, 1].
    Returns (points, valid): returns moved along their rays, dropped ones marked invalid and
    placed at their origin. Unchanged bit for bit when all three are zero.
    """
    origins = jnp.asarray(origins)
    points = jnp.asarray(points)
    valid = jnp.asarray(valid)
    kr, kd = jax.random.split(key)
    d = points - origins
    rng = jnp.linalg.norm(d, axis=-1)
    noisy = range_noise(kr, rng, range_std, range_frac)
    scale = noisy / jnp.where(rng > 0, rng, 1.0)
    changed = valid & (noisy != rng) & (rng > 0)
    new_points = jnp.where(changed[:, None], origins + d * scale[:, None], points)
    keep = dropout_mask(kd, valid.shape, dropout)
    new_valid = valid & keep
    new_points = jnp.where((valid & ~keep)[:, None], origins, new_points)
    return new_points, new_valid


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """All error magnitudes in one static config; the defaults (all zero) mean "off".

    The paper assumed none of these (section 7 lists them as future work).

    range_std: metres, constant LIDAR range noise. range_frac: range-proportional part.
    dropout: probability in [0, 1) that a return is lost.
    pointing_std_deg: degrees, pan/tilt pointing noise of the rover head.
    odo_pos_sigma: metres per sqrt(metre) travelled, per-axis position random walk.
    odo_heading_sigma_deg: degrees per sqrt(metre) travelled, heading random walk.
    lander_pos_std: metres per axis, lander_att_std_deg: degrees, per lander view.
    The allowed ranges are `checks.NOISE_BOUNDS` (shared with `sweeps.BATCH_PARAMS`).
    """

    range_std: float = 0.0
    range_frac: float = 0.0
    dropout: float = 0.0
    pointing_std_deg: float = 0.0
    odo_pos_sigma: float = 0.0
    odo_heading_sigma_deg: float = 0.0
    lander_pos_std: float = 0.0
    lander_att_std_deg: float = 0.0

    def __post_init__(self):
        for name, (lo, hi, unit) in NOISE_BOUNDS.items():
            number("NoiseConfig", name, getattr(self, name), lo, hi, unit=unit)

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in dataclasses.fields(self))

    @property
    def pointing_std(self) -> float:
        """radians."""
        return math.radians(self.pointing_std_deg)

    @property
    def odo_heading_sigma(self) -> float:
        """radians per sqrt(metre)."""
        return math.radians(self.odo_heading_sigma_deg)

    @property
    def lander_att_std(self) -> float:
        """radians."""
        return math.radians(self.lander_att_std_deg)


def drift_scans(key, origins, points, sigma_pos, sigma_heading, *, distances=None):
    """Place a traverse's frames with dead-reckoned poses (`odometry_drift` + `rigid_displace`).

    key: a PRNG key. origins, points: (m, n, 3) metres, frames in traverse order (the sensor
    origin of frame i is origins[i, 0]). sigma_pos: () m / sqrt(m); sigma_heading: () rad /
    sqrt(m). distances: optional (m,) metres travelled up to each frame (default: straight
    lines between consecutive frame origins).
    Returns (origins, points, dpos (m, 3), dheading (m,)): the frames as carving would see them
    and the pose errors. Unchanged bit for bit when both sigmas are zero.
    """
    origins = jnp.asarray(origins)
    points = jnp.asarray(points)
    if origins.ndim != 3 or origins.shape[-1] != 3 or points.shape != origins.shape:
        raise ValueError(f"drift_scans: origins and points must both be (m, n, 3), got "
                         f"{origins.shape} and {points.shape}")
    dpos, dheading = odometry_drift(key, origins[:, 0], sigma_pos, sigma_heading,
                                    distances=distances)
    o2, p2 = jax.vmap(rigid_displace)(origins, points, dpos.astype(points.dtype),
                                      dheading.astype(points.dtype))
    return o2, p2, dpos, dheading
