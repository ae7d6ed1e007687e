"""The models on estimated poses (experiment/localized.py, issue 21 parts 4-5): the pose
source, the rovers' drift and registration in the loop, the config section and its errors,
results.json and the figures of an estimated-pose tiny run."""

import json

import jax
import numpy as np
import pytest
from conftest import tiny_config

from skylight_jax import cli
from skylight_jax.core import config, files
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import localized, outputs, presets, runner
from skylight_jax.localization import registration
from skylight_jax.sensing import camera
from skylight_jax.voxels import traversal

# An estimated-pose run costs minutes on 2 cores: part of make test, not of make test-fast.
pytestmark = pytest.mark.slow

# An estimated-pose tiny run: a 128 px camera and registration off keep it to seconds of
# work beyond the tiny run (registration is tested on its own below).
ESTIMATED = ["localization.poses=estimated", "localization.camera.resolution=128",
             "localization.register=false"]


@pytest.fixture(scope="module")
def estimated_results():
    return runner.run(tiny_config(*ESTIMATED), progress=False)


def test_truth_poses_add_nothing_and_estimated_keeps_the_truth_scenarios(tiny_results,
                                                                        estimated_results):
    # poses=truth: no localization stage, record or timing
    assert tiny_results.config.localization.poses == "truth"
    assert tiny_results.summary["localization"] is None
    assert not any(k.startswith("localization") for k in tiny_results.summary["timings_s"])
    # the estimated stage runs after the truth-pose scenarios and changes none of them
    for key in ("lander", "rover", "combined"):
        np.testing.assert_array_equal(estimated_results.artifacts[key].model,
                                      tiny_results.artifacts[key].model)
        assert (estimated_results.summary["scenarios"][key]
                == tiny_results.summary["scenarios"][key])
    table = estimated_results.summary["localization"]["models"]
    for key in ("lander", "rover", "combined"):
        assert table[key]["truth"]["coverage"] == pytest.approx(
            tiny_results.summary["scenarios"][key]["coverage"])


def test_true_poses_placed_as_estimates_give_the_truth_model(tiny_results):
    """The estimated-pose path with zero error reproduces the truth model exactly: the lander
    returns moved from their true camera poses to the same poses, and a rover that drives
    without drift or start error (registration off)."""
    art = tiny_results.artifacts
    grid, lander = art["grid"], art["lander"]
    lo, lp, lv = lander.scans
    R, C = camera.world_to_camera(lander.mission["lander"].poses)
    o2, p2 = localized.place_frames(lp, R, C, R, C)
    np.testing.assert_allclose(p2, lp, atol=1e-4)
    model = np.asarray(traversal.merge(grid, (o2, p2, lv)))
    assert np.mean(model != lander.model) < 1e-4
    cfg = tiny_config("localization.poses=estimated", "localization.register=false")
    rover = art["rover"]
    sub = jax.tree_util.tree_map(lambda x: np.asarray(x)[:40], rover.poses)
    drive = localized.drive_estimated(art["scene"], art["bvh"], cfg, sub, 100.0, np.zeros(3),
                                      jax.random.PRNGKey(0), None, register=False)
    n = cfg.rover_lidar.n_rays * 40
    np.testing.assert_allclose(drive["scans"][1], rover.scans[1][:n], atol=1e-3)
    assert float(np.max(drive["error_registered_m"])) < 1e-3


def test_registration_in_the_loop_recovers_an_injected_rover_drift(tiny_results):
    art = tiny_results.artifacts
    scene, grid, truth = art["scene"], art["grid"], art["truth"]
    lander = art["lander"]
    cfg = tiny_config("localization.poses=estimated", "localization.drift_pos_sigma=0.02",
                      "localization.drift_heading_sigma_deg=0.05")
    ref_kw, _ = localized._registration_settings(cfg.voxel_size)
    ref = registration.build_reference(lander.points, **ref_kw)
    views = art["plan"].views  # the informed rover's views: they look into the pit
    start = np.array([0.9, -0.7, 0.0])  # the landing site's error: metres
    out = {}
    for reg in (False, True):
        d = localized.drive_estimated(scene, art["bvh"], cfg, views, 300.0, start,
                                      jax.random.PRNGKey(3), ref, register=reg)
        model = np.asarray(traversal.merge(grid, d["scans"]))
        out[reg] = (d, localized.model_accuracy({"m": model}, grid, truth, scene)["m"])
    (plain, acc0), (fit, acc1) = out[False], out[True]
    assert set(plain["status"]) == {localized.REGISTRATION_STATUS.index("off")}
    registered = fit["status"] == localized.REGISTRATION_STATUS.index("registered")
    assert registered.mean() > 0.2
    # registered frames are placed better; the others keep their odometry pose exactly
    assert (np.mean(fit["error_registered_m"][registered])
            < np.mean(fit["error_drifted_m"][registered]))
    np.testing.assert_allclose(fit["error_registered_m"][~registered],
                               fit["error_drifted_m"][~registered], atol=1e-4)
    assert np.all(np.isfinite(fit["scans"][1]))
    assert acc1["surface_rms_m"] < acc0["surface_rms_m"]
    assert acc1["coverage"] > acc0["coverage"]


def test_a_frame_without_returns_falls_back_and_is_counted(tiny_results):
    art = tiny_results.artifacts
    ref = registration.build_reference(art["lander"].points, spacing=0.5, cell_size=1.5,
                                       normal_radius=1.5)
    _, reg_cfg = localized._registration_settings(1.0)
    pts = np.zeros((2, 64, 3), np.float32)
    valid = np.zeros((2, 64), bool)
    rv, tr, status, residual = localized._register(ref, pts, valid, reg_cfg)
    assert [localized.REGISTRATION_STATUS[s] for s in status] == ["few_inliers"] * 2
    assert np.all(rv == 0) and np.all(tr == 0) and np.all(np.isnan(residual))


def test_a_non_finite_track_frame_is_replaced_by_dead_reckoning():
    m = 3
    Rc = np.repeat(np.eye(3)[None], m, 0)
    Cc = np.array([[0.0, 0, 100], [10, 0, 90], [20, 0, 80]])
    from skylight_jax.localization.features import Track

    z = np.zeros(m, np.int64)
    C = Cc + 0.5
    C[1] = np.nan
    track = Track(Rc.copy(), C, z, z, z, z, z, z, np.zeros(m))
    R2, C2, fixed = localized._finite_track(track, Rc, Cc)
    assert fixed == 1 and np.all(np.isfinite(C2))
    np.testing.assert_allclose(C2[1], Cc[1] + 0.5)


def test_the_section_round_trips_through_set_and_keys(capsys):
    cfg = presets.resolve("small", sets=[
        "localization.poses=estimated", "localization.features.detector=orb",
        "localization.camera.resolution=96", "localization.anchor_m=0.25",
        "localization.drift_pos_sigma=0.01", "localization.register=false",
        "localization.landing_fix_m=1.5"])
    lc = cfg.localization
    assert (lc.poses, lc.features.detector, lc.camera.resolution, lc.anchor_m,
            lc.drift_pos_sigma, lc.register, lc.landing_fix_m) == (
        "estimated", "orb", 96, 0.25, 0.01, False, 1.5)
    assert presets.config_from_dict(json.loads(json.dumps(presets.config_dict(cfg)))) == cfg
    assert cli.main(["keys", "--preset", "small"]) == 0
    text = capsys.readouterr().out
    for key in ("localization.poses = 'truth'", "localization.features.detector = 'sift'",
                "localization.camera.resolution = ", "localization.register = True",
                "localization.drift_pos_sigma = 0.0"):
        assert key in text
    est = presets.preset("estimated")
    assert est.localization.poses == "estimated" and est.scene == presets.preset("paper").scene
    assert presets.preset("paper").localization.poses == "truth"
    assert presets.preset("quick").localization == localized.LocalizationConfig()


@pytest.mark.parametrize("assignment, field", [
    ("localization.features.detector=surf", "FeatureConfig.detector"),
    ("localization.camera.resolution=0", "CameraConfig.resolution"),
    ("localization.camera.photometry=phong", "CameraConfig.photometry"),
    ("localization.camera.fov_deg=20", "localization.camera.fov_deg"),
    ("localization.poses=guessed", "LocalizationConfig.poses"),
    ("localization.drift_pos_sigma=-1", "LocalizationConfig.drift_pos_sigma"),
])
def test_bad_settings_are_one_line_errors_naming_the_field(assignment, field, tmp_path,
                                                           capsys):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")) as e:
        presets.resolve("small", sets=[assignment])
    assert "\n" not in str(e.value)
    assert cli.main(["run", "--preset", "small", "--set", assignment, "--out",
                     str(tmp_path / "r")]) == 2
    assert field in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_estimated_run_validates_and_writes_every_new_figure(estimated_results, tmp_path):
    import jsonschema

    loc = estimated_results.summary["localization"]
    tr = loc["lander_track"]
    assert tr["frames"] == len(tr["status"]) and tr["status"][0] == "anchor"
    assert tr["pnp_frames"] + tr["fallbacks"] == tr["frames"] - 1
    assert all(np.isfinite(tr["position_error_m"]))
    for key in ("lander", "rover", "combined"):
        est = loc["models"][key]["estimated"]
        assert 0 < est["coverage"] <= 1 and est["surface_rms_m"] > 0
    assert "Models on estimated poses" in estimated_results.table_markdown()
    out = outputs.write_run(estimated_results, tmp_path / "run")
    jsonschema.validate(files.read_json(out / "results.json"), outputs.results_schema())
    for name in ("fig4_lander_mosaic.png", "lander_trajectory_error.png",
                 "surface_error_map.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    saved = files.read_json(out / "config.json")
    assert config.get_path(presets.config_from_dict(saved), "localization.poses") == "estimated"
