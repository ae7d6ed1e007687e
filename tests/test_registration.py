"""Registration: recovers a known perturbation of a real rover scan, leaves a true one in place,
vmap == loop, chunk invariance, exact neighbour search, clear errors on degenerate input."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from skylight_jax.localization import registration
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import sensors
from skylight_jax.voxels.grid import VoxelGrid


def _rotvec_np(rv):
    """exp of the skew matrix by its Taylor series (an independent Rodrigues reference)."""
    x, y, z = rv
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=np.float64)
    out, term = np.eye(3), np.eye(3)
    for n in range(1, 30):
        term = term @ k / n
        out = out + term
    return out


def _angle_deg(r):
    return np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))) if np.trace(
        r) < 2.999 else np.degrees(np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0],
                                                   r[1, 0] - r[0, 1]]) / 2)


@pytest.fixture(scope="module")
def world():
    """A rover scan across the pit of the small scene, and a reference of true-mesh samples."""
    scene = make_scene(SceneConfig.small())
    bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
    pos = np.array([-16.0, -3.0, 0.0])
    pos[2] = scene.terrain_height(pos[:2]) + 1.5
    pose = sensors.make_pose(pos, 10.0, -20.0)
    scan = sensors.scan(bvh, pose, sensors.ROVER_LIDAR)
    samples, _ = trimesh.sample.sample_surface(scene.mesh, 300_000, seed=0)
    samples = samples[np.abs(samples[:, :2]).max(axis=1) < 45]
    ref = registration.build_reference(samples)
    return dict(scene=scene, pose=pose, origin=pos, scan=scan, ref=ref)


def _perturb(points, origin, rotvec, shift):
    r = _rotvec_np(rotvec)
    return ((np.asarray(points, np.float64) - origin) @ r.T + origin + shift).astype(np.float32)


@pytest.fixture(scope="module")
def batch(world):
    """[perturbed (0.5 m, 2 deg about the sensor), unperturbed], registered in one call."""
    axis = np.array([0.3, -0.4, 0.866])
    rotvec = np.radians(2.0) * axis / np.linalg.norm(axis)
    shift = np.array([0.3, -0.4, 0.0])
    scan = world["scan"]
    pts = np.stack([_perturb(scan.points, world["origin"], rotvec, shift),
                    np.asarray(scan.points)])
    valid = np.stack([np.asarray(scan.valid)] * 2)
    out = registration.register_many(world["ref"], pts, valid, chunk_size=2)
    return dict(points=pts, valid=valid, out=out, rotvec=rotvec, shift=shift)


def test_rotvec_matches_series_and_is_smooth_at_zero():
    rng = np.random.default_rng(0)
    rvs = np.stack([rng.normal(size=3) * s for s in (1e-6, 1e-3, 0.1, 1.0, 3.0)])
    mats = np.asarray(jax.jit(registration.rotvec_to_matrix)(jnp.asarray(rvs, jnp.float32)))
    for rv, m in zip(rvs, mats, strict=True):
        np.testing.assert_allclose(m, _rotvec_np(rv), atol=1e-5)
    g = jax.grad(lambda w: registration.rotvec_to_matrix(w)[0, 1])(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.0, -1.0], atol=1e-6)


def test_nearest_points_matches_brute_force():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (3000, 3)).astype(np.float32)
    grid = registration.build_bucket_grid(pts, pts, 1.0)
    assert int(grid.dropped) == 0
    q = rng.uniform(-6, 6, (500, 3)).astype(np.float32)
    ids, d = registration.nearest_points(jnp.asarray(pts), grid, jnp.asarray(q), chunk_size=128)
    ids, d = np.asarray(ids), np.asarray(d)
    dist = np.linalg.norm(q[:, None] - pts[None], axis=-1)
    best = dist.argmin(1)
    near = dist.min(1) <= 1.0  # exact within one cell; farther ones may or may not be found
    np.testing.assert_array_equal(ids[near], best[near])
    np.testing.assert_allclose(d[near], dist.min(1)[near], rtol=1e-5)
    found = ids >= 0
    np.testing.assert_allclose(d[found], dist[found, ids[found]], rtol=1e-5)


def test_bucket_grid_reports_overflow_and_files_boxes():
    pts = np.zeros((10, 3)) + 0.5
    with pytest.warns(UserWarning, match="dropped 6"):
        g = registration.build_bucket_grid(pts, pts, 1.0, bucket_size=4)
    assert int(g.dropped) == 6
    # A box is filed in every cell it touches: a query two cells away from its centre sees it.
    g = registration.build_bucket_grid(np.array([[0.1, 0.1, 0.1]]), np.array([[4.9, 0.2, 0.2]]),
                                       1.0)
    c = np.asarray(registration.bucket_candidates(g, jnp.array([4.5, 0.5, 0.5])))
    assert 0 in c.tolist()
    c = np.asarray(registration.bucket_candidates(g, jnp.array([7.5, 0.5, 0.5])))
    assert 0 not in c.tolist()


def test_recovers_known_perturbation(world, batch):
    out = batch["out"]
    assert bool(out.converged[0])
    rc = _rotvec_np(np.asarray(out.rotvec[0], np.float64))
    total = rc @ _rotvec_np(batch["rotvec"])
    assert _angle_deg(total) < 0.2
    o = world["origin"]
    o_corr = rc @ (o + batch["shift"]) + np.asarray(out.translation[0])
    assert np.linalg.norm(o_corr - o) < 0.05
    corr = np.asarray(registration.apply_transform(out.rotvec[0], out.translation[0],
                                                   jnp.asarray(batch["points"][0])))
    err = np.linalg.norm(corr - np.asarray(world["scan"].points), axis=1)[batch["valid"][0]]
    o_all, p_all = registration.apply_corrections(out, batch["points"], batch["points"])
    np.testing.assert_allclose(np.asarray(p_all[0]), corr, atol=1e-5)
    np.testing.assert_allclose(np.asarray(o_all), np.asarray(p_all), atol=0)
    assert np.percentile(err, 95) < 0.05
    assert float(out.residual[0]) < 0.05 and float(out.inlier_fraction[0]) > 0.9


def test_unperturbed_scan_stays_in_place(world, batch):
    out = batch["out"]
    assert bool(out.converged[1])
    # In place up to the reference's own noise (voxel-averaged samples, PCA normals).
    assert np.degrees(np.linalg.norm(np.asarray(out.rotvec[1]))) < 0.05
    moved = np.asarray(registration.apply_transform(out.rotvec[1], out.translation[1],
                                                    jnp.asarray(batch["points"][1])))
    shift = np.linalg.norm(moved - batch["points"][1], axis=1)[batch["valid"][1]]
    assert np.percentile(shift, 95) < 0.03 and shift.max() < 0.06
    o = world["origin"]
    o_moved = _rotvec_np(np.asarray(out.rotvec[1], np.float64)) @ o + np.asarray(
        out.translation[1])
    assert np.linalg.norm(o_moved - o) < 0.02
    assert np.all(np.isfinite(np.asarray(out.rotvec))) and np.all(
        np.isfinite(np.asarray(out.translation)))


def _same(a, b):
    # The loop stops when one outer step moves the pose by less than the tolerances (5e-4 m,
    # 5e-3 deg = 8.7e-5 rad), so float reassociation under vmap can end it a step apart:
    # poses agree to two steps of the tolerance (seen: 1.1e-4 rad, 6.7e-4 m), flags exactly.
    cfg = registration.RegistrationConfig()
    np.testing.assert_allclose(np.asarray(a.rotvec), np.asarray(b.rotvec),
                               atol=2 * np.deg2rad(cfg.tol_rot_deg))
    np.testing.assert_allclose(np.asarray(a.translation), np.asarray(b.translation),
                               atol=2 * cfg.tol_trans)
    np.testing.assert_allclose(np.asarray(a.residual), np.asarray(b.residual), atol=1e-3)
    np.testing.assert_array_equal(np.asarray(a.converged), np.asarray(b.converged))


def test_vmap_matches_loop_and_chunk_invariance(world, batch):
    loop = [registration.register(world["ref"], batch["points"][i], batch["valid"][i])
            for i in range(2)]
    _same(jax.tree.map(lambda *x: jnp.stack(x), *loop), batch["out"])
    chunked = registration.register_many(world["ref"], batch["points"], batch["valid"],
                                         chunk_size=1)
    _same(chunked, batch["out"])


def test_no_retrace_per_call(world, batch):
    registration.register(world["ref"], batch["points"][0], batch["valid"][0])
    before = registration._register_jit._cache_size()
    registration.register(world["ref"], batch["points"][1] + 0.01, batch["valid"][1])
    assert registration._register_jit._cache_size() == before


def test_sequence_chains_the_previous_correction(world, batch):
    pts = np.stack([batch["points"][0]] * 2)
    valid = np.stack([batch["valid"][0]] * 2)
    seq = registration.register_sequence(world["ref"], pts, valid)
    # Loop reference: the second scan starts where the first ended.
    first = registration.register(world["ref"], pts[0], valid[0])
    second = registration.register(world["ref"], pts[1], valid[1],
                                   init=(first.rotvec, first.translation))
    _same(seq, jax.tree.map(lambda *x: jnp.stack(x), first, second))
    assert int(seq.iterations[1]) < int(seq.iterations[0])


def test_correct_pose_moves_the_sensor_frame(world):
    rng = np.random.default_rng(3)
    pose = sensors.make_pose(np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 1.0]]), [30.0, -120.0],
                             [-20.0, 10.0], [0.0, 15.0])
    rv = rng.normal(size=(2, 3)) * 0.1
    tr = rng.normal(size=(2, 3))
    new = jax.jit(registration.correct_pose)(pose, jnp.asarray(rv, jnp.float32),
                                             jnp.asarray(tr, jnp.float32))
    f0, r0, _ = (np.asarray(a) for a in sensors.pose_axes(pose))
    f1, r1, _ = (np.asarray(a) for a in sensors.pose_axes(new))
    for i in range(2):
        r = _rotvec_np(rv[i])
        np.testing.assert_allclose(f1[i], r @ f0[i], atol=1e-5)
        np.testing.assert_allclose(r1[i], r @ r0[i], atol=1e-5)
        np.testing.assert_allclose(np.asarray(new.position[i]),
                                   r @ np.asarray(pose.position[i]) + tr[i], atol=1e-5)


def test_reference_from_voxel_model(world):
    grid = VoxelGrid((-20.0, -20.0, -15.0), 0.5, (80, 80, 40))
    pts = np.asarray(world["ref"].points)
    ijk = np.asarray(grid.index(pts))
    ok = np.asarray(grid.inside(ijk))
    model = np.zeros(grid.shape, np.uint8)
    model[tuple(ijk[ok].T)] = 2
    ref = registration.reference_from_model(model, grid)
    assert ref.points.shape[0] == len(np.unique(ijk[ok], axis=0))
    assert float(ref.grid.cell_size) >= 1.0
    with pytest.raises(ValueError, match="no OCCUPIED"):
        registration.reference_from_model(np.ones(grid.shape, np.uint8), grid)


def test_bad_inputs_raise(world, batch):
    ref = world["ref"]
    pts, valid = batch["points"][0], batch["valid"][0]
    with pytest.raises(ValueError, match="no valid points"):
        registration.register(ref, pts, np.zeros_like(valid))
    with pytest.raises(ValueError, match=r"scan\(s\) \[1\]"):
        registration.register_many(ref, batch["points"], np.stack([valid, valid & False]))
    with pytest.raises(ValueError, match="max_dist"):
        registration.register(ref, pts, valid, config=registration.RegistrationConfig(
            max_dist=5.0))
    with pytest.raises(ValueError, match="valid must be bool"):
        registration.register(ref, pts, valid.astype(np.int32))
    with pytest.raises(ValueError, match="build_reference.points"):
        registration.build_reference(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="build_reference.points"):
        registration.build_reference(np.full((20, 3), np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="planar"):
            registration.build_reference(np.random.default_rng(0).uniform(0, 100, (50, 3)))
    with pytest.raises(ValueError, match="chunk_size"):
        registration.register_many(ref, batch["points"], batch["valid"], chunk_size=0)


@pytest.mark.parametrize("field,value", [("max_points", 0), ("max_dist", -1.0),
                                         ("huber_delta", float("inf")), ("inner_steps", 1.5),
                                         ("min_inliers", 10_000),
                                         ("min_inlier_fraction", 1.5), ("prior_weight", -1.0),
                                         ("max_correction", 0.0)])
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=f"RegistrationConfig.{field}"):
        registration.RegistrationConfig(**{field: value})


def test_prior_holds_unobservable_directions_and_gate_rejects_outside_scans():
    # Flat ground constrains z, tilt and roll only; the prior keeps x, y and yaw at the guess.
    rng = np.random.default_rng(5)
    g = np.stack(np.meshgrid(np.arange(-20, 20, 0.25), np.arange(-20, 20, 0.25)), -1)
    ref = registration.build_reference(np.c_[g.reshape(-1, 2), np.zeros(g.size // 2)])
    xy = rng.uniform(-10, 10, (3000, 2))
    flat = np.c_[xy, np.full(3000, 0.4)] + [0.3, -0.2, 0.0]
    outside = np.c_[xy * 0.2 + 60.0, np.zeros(3000)]  # beyond the reference: no inliers
    outside[:1000] = flat[:1000]  # a third inside: under the 0.5 inlier-fraction gate
    cfg = registration.RegistrationConfig(prior_weight=1e-2, min_inlier_fraction=0.5)
    out = registration.register_many(ref, np.stack([flat, outside]).astype(np.float32),
                                     np.ones((2, 3000), bool), config=cfg)
    np.testing.assert_allclose(np.asarray(out.translation[0]), [0.0, 0.0, -0.4], atol=0.01)
    assert np.degrees(np.linalg.norm(np.asarray(out.rotvec[0]))) < 0.05
    assert bool(out.converged[0]) and not bool(out.converged[1])
    np.testing.assert_array_equal(np.asarray(out.translation[1]), np.zeros(3))
    np.testing.assert_array_equal(np.asarray(out.rotvec[1]), np.zeros(3))
    assert 0.3 < float(out.inlier_fraction[1]) < 0.4
    # A correction larger than max_correction is rejected: the initial guess is kept.
    capped = registration.register_many(
        ref, np.stack([flat, flat]).astype(np.float32), np.ones((2, 3000), bool),
        init=(np.zeros(3), np.array([0.0, 0.0, -0.35])),
        config=registration.RegistrationConfig(prior_weight=1e-2, max_correction=0.02))
    np.testing.assert_allclose(np.asarray(capped.translation), [[0.0, 0.0, -0.35]] * 2,
                               atol=1e-6)
    assert not np.any(np.asarray(capped.converged))


def test_window_scans_groups_consecutive_frames():
    pts = np.arange(6 * 4 * 3, dtype=np.float32).reshape(6, 4, 3)
    valid = np.arange(24).reshape(6, 4) % 3 > 0
    wp, wv = registration.window_scans(pts, valid, 2)
    assert wp.shape == (3, 8, 3) and wv.shape == (3, 8)
    np.testing.assert_array_equal(np.asarray(wp[1]), np.concatenate([pts[2], pts[3]]))
    np.testing.assert_array_equal(np.asarray(wv[2]), np.concatenate([valid[4], valid[5]]))
    with pytest.raises(ValueError, match="window"):
        registration.window_scans(pts, valid, 4)
