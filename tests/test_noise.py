"""Noise models: stated statistics on large samples, exact zero-noise identity, vmap."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skylight_jax.sensing import noise

N = 200_000


class _Pose(NamedTuple):  # the sensors.Pose layout (DESIGN.md); noise only needs _replace
    position: jax.Array
    pan: jax.Array
    tilt: jax.Array
    roll: jax.Array


def _bits(a):
    return np.asarray(a).view(np.uint8)


def _sigma_ok(sample, sigma, n):
    # The sample std of n Gaussians has relative standard error 1/sqrt(2n); allow 5 of them.
    return abs(np.std(sample) / sigma - 1.0) < 5.0 / np.sqrt(2 * n)


def test_range_noise_constant_and_proportional():
    key = jax.random.key(1)
    r = jnp.full((N,), 40.0, jnp.float32)
    const = np.asarray(noise.range_noise(key, r, 0.05, 0.0)) - 40.0
    assert _sigma_ok(const, 0.05, N)
    assert abs(const.mean()) < 5 * 0.05 / np.sqrt(N)
    prop = np.asarray(noise.range_noise(key, r, 0.0, 0.01)) - 40.0
    assert _sigma_ok(prop, 0.4, N)
    both = np.asarray(noise.range_noise(key, r, 0.3, 0.01)) - 40.0
    assert _sigma_ok(both, 0.5, N)  # independent parts add in quadrature: sqrt(0.3^2 + 0.4^2)


def test_range_noise_zero_is_bit_exact_and_misses_stay():
    key = jax.random.key(2)
    r = jnp.asarray(np.r_[np.random.default_rng(0).uniform(0, 100, 999), np.inf], jnp.float32)
    assert np.array_equal(_bits(noise.range_noise(key, r, 0.0, 0.0)), _bits(r))
    out = np.asarray(noise.range_noise(key, r, 0.1, 0.01))
    assert np.isinf(out[-1]) and np.all(out >= 0) and np.all(np.isfinite(out[:-1]))
    assert not np.array_equal(out[:-1], np.asarray(r[:-1]))


def test_dropout_rate():
    key = jax.random.key(3)
    keep = np.asarray(noise.dropout_mask(key, (N,), 0.3))
    p = 0.3
    assert abs((~keep).mean() - p) < 5 * np.sqrt(p * (1 - p) / N)
    assert np.asarray(noise.dropout_mask(key, (1000,), 0.0)).all()


def test_pointing_noise_stats_and_zero():
    key = jax.random.key(4)
    pan = jnp.zeros((N,))
    tilt = jnp.full((N,), -0.3)
    p2, t2 = noise.pointing_noise(key, pan, tilt, 0.01)
    dp, dt = np.asarray(p2), np.asarray(t2) + 0.3
    assert _sigma_ok(dp, 0.01, N) and _sigma_ok(dt, 0.01, N)
    assert abs(np.corrcoef(dp, dt)[0, 1]) < 5 / np.sqrt(N)
    z = noise.pointing_noise(key, pan + 0.7, tilt, 0.0)
    assert np.array_equal(_bits(z[0]), _bits(pan + 0.7)) and np.array_equal(_bits(z[1]),
                                                                             _bits(tilt))


def _walks(sp, sh, n_walks=4000, k=21, step=2.0):
    positions = np.c_[np.arange(k) * step, np.zeros(k)]
    keys = jax.random.split(jax.random.key(5), n_walks)
    f = jax.vmap(lambda kk: noise.odometry_drift(kk, positions, sp, sh))
    dpos, dh = f(keys)
    return np.asarray(dpos), np.asarray(dh), np.arange(k) * step


def test_odometry_random_walk_variance_grows_with_distance():
    dpos, dh, s = _walks(0.05, 0.002)
    assert np.all(dpos[:, 0] == 0) and np.all(dh[:, 0] == 0)
    for i in (5, 20):
        assert _sigma_ok(dh[:, i], 0.002 * np.sqrt(s[i]), dh.shape[0])
        # z is untouched by the heading error: a pure random walk.
        assert _sigma_ok(dpos[:, i, 2], 0.05 * np.sqrt(s[i]), dpos.shape[0])
    # Increments are independent: the variance is linear in distance, not quadratic.
    dpos0, dh0, s = _walks(0.05, 0.0)
    for i in (5, 20):
        for ax in range(3):
            assert _sigma_ok(dpos0[:, i, ax], 0.05 * np.sqrt(s[i]), dpos0.shape[0])


def test_odometry_heading_turns_the_displacement():
    # Heading noise only: the position error is the sum of each step turned by the heading
    # error held at its start (a Python loop reference).
    positions = np.c_[np.cumsum(np.r_[0, np.full(9, 3.0)]), np.linspace(0, 5, 10)]
    dpos, dh = noise.odometry_drift(jax.random.key(6), positions, 0.0, 0.01)
    dpos, dh = np.asarray(dpos, np.float64), np.asarray(dh, np.float64)
    est = [positions[0]]
    for i in range(1, 10):
        c, s = np.cos(dh[i - 1]), np.sin(dh[i - 1])
        d = positions[i] - positions[i - 1]
        est.append(est[-1] + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]]))
    np.testing.assert_allclose(positions + dpos[:, :2], np.array(est), atol=1e-4)
    assert np.all(dpos[:, 2] == 0)


def test_odometry_zero_and_distances():
    positions = np.random.default_rng(1).uniform(-50, 50, (30, 3)).astype(np.float32)
    dpos, dh = noise.odometry_drift(jax.random.key(7), positions, 0.0, 0.0)
    assert np.array_equal(_bits(positions + np.asarray(dpos)), _bits(positions))
    assert np.array_equal(_bits(np.asarray(dh) + np.float32(0.3)), _bits(np.float32(0.3) +
                                                                         np.zeros(30, np.float32)))
    # Path length, not straight-line distance, sets the variance when given.
    keys = jax.random.split(jax.random.key(8), 4000)
    pos = np.zeros((3, 2))
    f = jax.vmap(lambda kk: noise.odometry_drift(kk, pos, 0.1, 0.0,
                                                 distances=jnp.array([0.0, 4.0, 16.0])))
    d, _ = f(keys)
    assert _sigma_ok(np.asarray(d)[:, 2, 0], 0.4, 4000)
    with pytest.raises(ValueError, match="positions"):
        noise.odometry_drift(jax.random.key(0), np.zeros((4, 4)), 0.1, 0.1)
    with pytest.raises(ValueError, match="distances"):
        noise.odometry_drift(jax.random.key(0), np.zeros((4, 2)), 0.1, 0.1,
                             distances=np.zeros(3))


def test_vmap_over_parameters_matches_loop():
    key = jax.random.key(9)
    r = jnp.linspace(1.0, 80.0, 500)
    stds = jnp.array([0.0, 0.02, 0.1])
    fracs = jnp.array([0.0, 0.001, 0.01])
    batched = jax.vmap(lambda s, f: noise.range_noise(key, r, s, f))(stds, fracs)
    for i in range(3):
        np.testing.assert_array_equal(batched[i], noise.range_noise(key, r, stds[i], fracs[i]))
    np.testing.assert_array_equal(_bits(batched[0]), _bits(r))
    pos = np.c_[np.arange(8.0), np.zeros(8)]
    sig = jnp.array([0.0, 0.05])
    bp, bh = jax.vmap(lambda s: noise.odometry_drift(key, pos, s, s * 0.1))(sig)
    for i in range(2):
        lp, lh = noise.odometry_drift(key, pos, sig[i], sig[i] * 0.1)
        np.testing.assert_array_equal(bp[i], lp)
        np.testing.assert_array_equal(bh[i], lh)


def test_lander_pose_error_stats_and_zero():
    k = 50_000
    pose = _Pose(jnp.tile(jnp.array([10.0, -5.0, 300.0]), (k, 1)), jnp.full((k,), 0.5),
                 jnp.full((k,), -1.0), jnp.zeros((k,)))
    out = noise.lander_pose_error(jax.random.key(10), pose, 2.0, 0.001)
    dp = np.asarray(out.position) - np.asarray(pose.position)
    for ax in range(3):
        assert _sigma_ok(dp[:, ax], 2.0, k)
    for f in ("pan", "tilt", "roll"):
        assert _sigma_ok(np.asarray(getattr(out, f)) - np.asarray(getattr(pose, f)), 0.001, k)
    same = noise.lander_pose_error(jax.random.key(10), pose, 0.0, 0.0)
    for a, b in zip(same, pose, strict=True):
        assert np.array_equal(_bits(a), _bits(b))
    pp = noise.perturb_pointing(jax.random.key(1), pose, 0.0)
    assert np.array_equal(_bits(pp.pan), _bits(pose.pan))


def test_rigid_displace_matches_numpy_and_zero():
    rng = np.random.default_rng(2)
    o = np.tile(rng.normal(size=3), (100, 1)).astype(np.float32)
    p = (o + rng.normal(size=(100, 3)) * 10).astype(np.float32)
    no, npnt = noise.rigid_displace(o, p, np.array([0.5, -0.2, 0.1]), 0.05)
    c, s = np.cos(0.05), np.sin(0.05)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(npnt), o + (p - o) @ rz.T + [0.5, -0.2, 0.1],
                               atol=1e-4)
    np.testing.assert_allclose(np.asarray(no), o + [0.5, -0.2, 0.1], atol=1e-6)
    zo, zp = noise.rigid_displace(o, p, np.zeros(3), 0.0)
    assert np.array_equal(_bits(zo), _bits(o)) and np.array_equal(_bits(zp), _bits(p))


def test_apply_lidar_noise_zero_exact_and_on_rays():
    rng = np.random.default_rng(3)
    o = np.tile([1.0, 2.0, 3.0], (2000, 1)).astype(np.float32)
    p = (o + rng.normal(size=(2000, 3)) * 20).astype(np.float32)
    valid = rng.uniform(size=2000) > 0.1
    p[~valid] = o[~valid]
    zp, zv = noise.apply_lidar_noise(jax.random.key(0), o, p, valid)
    assert np.array_equal(_bits(zp), _bits(p)) and np.array_equal(np.asarray(zv), valid)
    npnt, nv = noise.apply_lidar_noise(jax.random.key(0), o, p, valid, 0.05, 0.0, 0.25)
    npnt, nv = np.asarray(npnt), np.asarray(nv)
    assert not np.any(nv & ~valid)
    assert abs((valid & ~nv).sum() / valid.sum() - 0.25) < 0.05
    d0, d1 = p[nv] - o[nv], npnt[nv] - o[nv]
    cosang = np.sum(d0 * d1, 1) / np.linalg.norm(d0, axis=1) / np.linalg.norm(d1, axis=1)
    assert np.all(cosang > 1 - 1e-5)  # moved along the ray only
    dr = np.linalg.norm(d1, axis=1) - np.linalg.norm(d0, axis=1)
    assert 0.04 < dr.std() < 0.06
    assert np.array_equal(npnt[~nv], o[~nv])


@pytest.mark.parametrize("field,value", [("range_std", -0.1), ("dropout", 1.0),
                                         ("odo_pos_sigma", float("nan")),
                                         ("pointing_std_deg", 45.0), ("range_frac", "x")])
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=f"NoiseConfig.{field}"):
        noise.NoiseConfig(**{field: value})


def test_config_defaults_off():
    cfg = noise.NoiseConfig()
    assert cfg.is_zero
    c2 = noise.NoiseConfig(odo_heading_sigma_deg=1.0, pointing_std_deg=2.0)
    assert not c2.is_zero
    assert abs(c2.odo_heading_sigma - np.radians(1.0)) < 1e-12
    assert abs(c2.pointing_std - np.radians(2.0)) < 1e-12


def test_drift_scans_is_odometry_plus_rigid_displace():
    rng = np.random.default_rng(4)
    o = np.repeat(np.cumsum(rng.uniform(1, 5, (6, 1, 3)), axis=0), 20, axis=1).astype(np.float32)
    p = (o + rng.normal(size=(6, 20, 3)) * 10).astype(np.float32)
    dist = np.cumsum(rng.uniform(1, 9, 6)).astype(np.float32)
    key = jax.random.key(11)
    o2, p2, dpos, dh = noise.drift_scans(key, o, p, 0.05, 0.01, distances=dist)
    want_dpos, want_dh = noise.odometry_drift(key, o[:, 0], 0.05, 0.01, distances=dist)
    np.testing.assert_array_equal(np.asarray(dpos), np.asarray(want_dpos))
    for i in range(6):
        wo, wp = noise.rigid_displace(o[i], p[i], want_dpos[i], want_dh[i])
        np.testing.assert_allclose(np.asarray(o2[i]), np.asarray(wo), atol=1e-5)
        np.testing.assert_allclose(np.asarray(p2[i]), np.asarray(wp), atol=1e-5)
    z = noise.drift_scans(key, o, p, 0.0, 0.0)
    assert np.array_equal(_bits(z[0]), _bits(o)) and np.array_equal(_bits(z[1]), _bits(p))
    with pytest.raises(ValueError, match="drift_scans"):
        noise.drift_scans(key, o[0], p[0], 0.1, 0.1)
