"""Conventions of the public API (in the spirit of dm_pix's api_test)."""

import dataclasses
import inspect

import pytest

import skylight_jax as sj
from skylight_jax.sensing import noise


def test_all_names_resolve():
    for name in sj.__all__:
        assert hasattr(sj, name), name
    assert len(set(sj.__all__)) == len(sj.__all__)


CONFIGS = [sj.SceneConfig, sj.LanderConfig, sj.NaiveRoverConfig, sj.PlannerConfig,
           sj.ScenarioConfig, sj.ExperimentConfig, noise.NoiseConfig, sj.RegistrationConfig,
           sj.TerrainConfig, sj.ShadowConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_configs_are_frozen_and_hashable(cls):
    cfg = cls()
    assert dataclasses.is_dataclass(cfg)
    hash(cfg)
    field = dataclasses.fields(cfg)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cfg, field, getattr(cfg, field))


def test_random_functions_take_key_first():
    for fn in (noise.range_noise, noise.dropout_mask, noise.pointing_noise,
               noise.perturb_pointing, noise.odometry_drift, noise.lander_pose_error,
               noise.apply_lidar_noise, noise.drift_scans):
        assert next(iter(inspect.signature(fn).parameters)) == "key", fn.__name__
    for fn in (sj.scan, sj.scan_many):
        assert "key" in inspect.signature(fn).parameters


def test_public_callables_have_docstrings():
    for name in sj.__all__:
        obj = getattr(sj, name)
        if callable(obj) and not isinstance(obj, int):
            assert inspect.getdoc(obj), name


def test_voxel_states_order_supports_max_scatter():
    assert sj.UNSEEN < sj.EMPTY < sj.OCCUPIED
