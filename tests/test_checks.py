"""The shared validators: messages name the field and the range; derived values are listed."""

import math

import numpy as np
import pytest

from skylight_jax.core import checks
from skylight_jax.core.errors import ConfigError


@pytest.mark.parametrize("value,kw,message", [
    (-1.0, dict(lo=0.05, hi=10, unit="metres"), "C.f must be in [0.05, 10] metres, got -1.0"),
    (0.0, dict(lo=0, lo_open=True), "C.f must be > 0, got 0.0"),
    (1.0, dict(lo=0, hi=1, hi_open=True), "C.f must be in [0, 1), got 1.0"),
    (math.nan, dict(lo=0), "C.f must be >= 0, got nan"),
    (math.inf, dict(), "C.f must be a finite number, got inf"),
    (2.5, dict(lo=1, integer=True), "C.f must be an integer >= 1, got 2.5"),
    (True, dict(lo=0), "C.f must be >= 0, got True"),
    ("3", dict(), "C.f must be a finite number, got '3'"),
    (7, dict(hi=5, unit="(max_points)", integer=True), "C.f must be an integer <= 5 (max_points)"),
])
def test_number_rejects_with_one_line_naming_field_and_range(value, kw, message):
    with pytest.raises(ConfigError) as e:
        checks.number("C", "f", value, **kw)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)
    assert isinstance(e.value, ValueError)


def test_number_accepts_and_converts():
    assert checks.number("C", "f", 3, 0, 5) == 3.0 and isinstance(checks.number("C", "f", 3), float)
    assert checks.number("C", "f", np.int64(4), 1, integer=True) == 4
    assert checks.number("C", "f", np.float32(0.5), 0, 1) == 0.5
    assert checks.number("C", "f", 0.0, 0, 1) == 0.0 and checks.number("C", "f", 1.0, 0, 1) == 1


def test_choice():
    assert checks.choice("C", "mode", "a", ("a", "b")) == "a"
    with pytest.raises(ConfigError, match="C.mode must be one of 'a', 'b', got 'c'"):
        checks.choice("C", "mode", "c", ("a", "b"))


def test_derived_lists_the_nested_none_fields_with_their_values():
    from skylight_jax.experiment import presets

    cfg = presets.apply_set(presets.preset("paper"), "scene.terrain_size=200")
    d = checks.derived(cfg)
    assert d["scene.crater_d_max"] == pytest.approx(71.2)
    assert d["lander.hover_altitude_m"] == 60.0 and d["lander.final_altitude_m"] == 10.0
    assert all(v is not None for v in d.values())
    # an explicit value is not derived
    assert "scene.crater_d_max" not in checks.derived(
        presets.apply_set(cfg, "scene.crater_d_max=50"))


def test_noise_bounds_are_shared_by_the_noise_config_and_the_sensitivity_batch():
    from skylight_jax.sensing.noise import NoiseConfig
    from skylight_jax.studies import sensitivity

    for name, (lo, hi, unit) in checks.NOISE_BOUNDS.items():
        NoiseConfig(**{name: hi})
        with pytest.raises(ConfigError, match=f"NoiseConfig.{name} must be in"):
            NoiseConfig(**{name: hi * 1.5 + 1})
        if name in sensitivity.BATCH_PARAMS:
            assert sensitivity.BATCH_PARAMS[name][:3] == (lo, hi, unit)
