"""The vmapped sensitivity batch: zero noise reproduces the run, sharded == unsharded,
noise lowers coverage, parameters are validated."""

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.studies import sensitivity

# Runs experiments, processes or notebooks: the whole suite only (make test).
pytestmark = pytest.mark.slow

FRAMES = 12  # frames per source: a coarse study keeps the test quick


@pytest.fixture(scope="module")
def batch():
    return sensitivity.batch_params(4, range_std=[0.0, 0.0, 0.3, 0.0],
                               tilt_offset_deg=[0.0, 0.0, 0.0, 3.0], seed=[0, 1, 0, 0])


@pytest.fixture(scope="module")
def sharded(tiny_results, batch):
    return sensitivity.sensitivity(tiny_results, batch, sharded=True, max_frames=FRAMES)


def test_zero_noise_member_reproduces_the_scans(tiny_results, sharded):
    from skylight_jax.experiment import scenarios
    from skylight_jax.voxels import traversal

    art = tiny_results.artifacts
    cfg = tiny_results.config
    lander = sensitivity._thin(art["lander"].mission["lander"].poses, FRAMES)
    _, p, v = scenarios.scan_frames(art["bvh"], lander, cfg.lander_lidar, backend="jax")
    occ = traversal.occupancy(art["grid"], p, v)
    covered = int(((np.asarray(occ) == traversal.OCCUPIED) & art["truth"]).sum())
    assert sharded["lander_coverage"][0] * art["truth"].sum() == pytest.approx(covered, abs=1e-6)
    assert sharded["lander_occupied"][0] == int((np.asarray(occ) == traversal.OCCUPIED).sum())
    # no noise: the seed does not matter
    assert sharded["combined_coverage"][0] == sharded["combined_coverage"][1]


def test_sharded_equals_unsharded(tiny_results, batch, sharded):
    import jax

    assert len(jax.devices()) == 2
    single = sensitivity.sensitivity(tiny_results, batch, sharded=False, max_frames=FRAMES)
    for k in sharded:
        np.testing.assert_array_equal(sharded[k], single[k])


def test_errors_reduce_accuracy(sharded):
    # range noise (0.3 m, under the 1 m voxel) scatters returns into more voxels, all still
    # within a voxel of the surface
    assert sharded["combined_occupied"][2] > sharded["combined_occupied"][0]
    assert sharded["combined_false_occupied"][0] == 0.0
    # a 3 deg tilt bias misplaces the lander's returns by metres: most are off the surface,
    # and the coverage collapses
    assert sharded["lander_false_occupied"][3] > 0.3
    assert sharded["lander_coverage"][3] < 0.5 * sharded["lander_coverage"][0]


def test_batch_params_validation():
    p = sensitivity.batch_params(3, dropout=0.1)
    assert set(p) == set(sensitivity.BATCH_PARAMS) and p["dropout"].shape == (3,)
    with pytest.raises(ValueError, match="dropout must be in"):
        sensitivity.batch_params(2, dropout=1.5)
    with pytest.raises(ValueError, match="unknown sensitivity parameter 'noise'"):
        sensitivity.batch_params(2, noise=0.1)
    with pytest.raises(ConfigError):  # a user's value: one line and exit 2 from the CLI
        sensitivity.batch_params(2, range_std=-1)


def test_lidar_only_batch_shares_one_cast(tiny_results):
    """Members that do not move the sensors reuse the run's cast: a zero-noise member then
    reproduces the run's own coverage exactly; noise lowers nothing it should not."""
    p = sensitivity.batch_params(3, range_std=[0.0, 0.5, 0.0], dropout=[0.0, 0.0, 0.5])
    out = sensitivity.sensitivity(tiny_results, p)
    for name in ("lander", "rover", "combined"):
        assert out[f"{name}_coverage"][0] * tiny_results.artifacts["truth"].sum() == \
            pytest.approx(tiny_results.scenarios[name]["coverage"]
                          * tiny_results.artifacts["truth"].sum(), abs=0.01)
        assert out[f"{name}_occupied"][0] == tiny_results.scenarios[name]["occupied_voxels"]
    assert out["combined_occupied"][1] > out["combined_occupied"][0]  # noise scatters returns
    assert out["lander_occupied"][2] < out["lander_occupied"][0]  # dropout loses returns


def test_moving_sensor_members_cast_with_embree_as_with_jax(tiny_results):
    """Members that move the sensors cast their own rays: through the Embree host callback
    (the CPU default) or the JAX kernel, sharded over both host devices; the coverage
    statistics agree within the ray casting tolerance (>= 99.9 % of rays hit the same face)."""
    p = sensitivity.batch_params(3, pointing_std_deg=[0.5, 2.0, 0.0],
                                 lander_pos_std=[0.0, 0.0, 1.0], seed=[0, 1, 2])
    emb = sensitivity.sensitivity(tiny_results, p, max_frames=FRAMES, backend="embree")
    jx = sensitivity.sensitivity(tiny_results, p, max_frames=FRAMES, backend="jax")
    for k in emb:
        if k.endswith("_occupied") and not k.endswith("false_occupied"):
            np.testing.assert_allclose(emb[k], jx[k], rtol=2e-3, atol=2)
        else:
            np.testing.assert_allclose(emb[k], jx[k], atol=2e-3)
    assert np.all(emb["combined_coverage"] > 0.1)


def test_precision_and_f_score_show_what_range_noise_costs(tiny_results):
    """Issue 20, item 9.3: range noise smears returns into the truth's neighbours, so the
    coverage rises with it and the false-occupied share (1-voxel tolerance) stays 0; the
    precision at tolerance 0 and the F-score fall."""
    from skylight_jax.voxels import traversal as voxels

    out = sensitivity.sensitivity(tiny_results, sensitivity.batch_params(2, range_std=[0.0, 0.3]))
    truth = tiny_results.artifacts["truth"]
    n_truth = int(truth.sum())
    for name in ("lander", "rover", "combined"):
        cov, prec, f = (out[f"{name}_{m}"] for m in ("coverage", "precision", "f_score"))
        occupied = out[f"{name}_occupied"]
        # precision is the share of OCCUPIED voxels that are truth voxels (exact counts)
        np.testing.assert_allclose(prec * occupied, cov * n_truth, atol=1e-6)
        np.testing.assert_allclose(f, 2 * cov * prec / (cov + prec))
        # the noise-free member bins the run's own returns: the run model's precision
        model = np.asarray(tiny_results.artifacts[name].model) == voxels.OCCUPIED
        assert prec[0] == pytest.approx((model & truth).sum() / model.sum())
        assert prec[1] < prec[0] - 0.05 and f[1] < f[0]
    assert out["combined_coverage"][1] > out["combined_coverage"][0]  # what misled
    assert out["combined_false_occupied"][1] == 0.0


def test_f_score():
    from skylight_jax.voxels import traversal as voxels

    np.testing.assert_allclose(voxels.f_score([0.0, 1.0, 0.5, 0.0], [0.0, 1.0, 1.0, 1.0]),
                               [0.0, 1.0, 2 / 3, 0.0])
