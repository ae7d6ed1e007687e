"""The validators every config class uses, written once.

Each raises `errors.ConfigError` (a ValueError) with a one-line message that names the
field (``Class.field``) and what is allowed, e.g.
``SceneConfig.spacing must be in (0, 7.5] metres (pit_radius / 4 and pit_depth / 4), got 9.0``.

Derived defaults. A field whose valid range depends on other fields (a crater diameter that
must fit the terrain, a roughness below the mesh spacing, ...) defaults to ``None``, which
means "derived": the class documents the rule and its ``resolved()`` method returns a copy
with those values filled in; an explicit value is validated against the other fields. So
changing one field never makes an untouched default invalid. One mechanism serves every such
class (`DerivedDefaults`); `derived(cfg)` lists the values a (nested) config derived, for the
results record.
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Integral, Real
from typing import Any

from skylight_jax.core.errors import ConfigError

__all__ = ["NOISE_BOUNDS", "SEED_MAX", "DerivedDefaults", "budget", "choice", "derived",
           "number", "range_text"]

# Error magnitudes accepted by `noise.NoiseConfig` and the sensitivity batch
# (`sweeps.BATCH_PARAMS`): name -> (low, high, unit).
NOISE_BOUNDS = {
    "range_std": (0.0, 100.0, "m"),
    "range_frac": (0.0, 1.0, ""),
    "dropout": (0.0, 0.999, ""),
    "pointing_std_deg": (0.0, 30.0, "deg"),
    "odo_pos_sigma": (0.0, 10.0, "m/sqrt(m)"),
    "odo_heading_sigma_deg": (0.0, 30.0, "deg/sqrt(m)"),
    "lander_pos_std": (0.0, 100.0, "m"),
    "lander_att_std_deg": (0.0, 30.0, "deg"),
}


# The largest random seed: the sensitivity batch holds seeds as int32, and
# `jax.random.PRNGKey` takes 32-bit seeds (2**32 and up fold onto smaller ones without x64,
# or overflow).
SEED_MAX = 2**31 - 1


def _fmt(x: float) -> str:
    if float(x).is_integer() and abs(x) < 2**53:  # 2147483647, not 2.14748e+09
        return str(int(x))
    return f"{x:.6g}"


def range_text(lo=None, hi=None, *, lo_open=False, hi_open=False) -> str:
    """The allowed range in words: ``in [0, 1)``, ``>= 0``, ``<= 5`` or "" (no bound)."""
    if lo is not None and hi is not None:
        return (f"in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}"
                f"{')' if hi_open else ']'}")
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_fmt(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_fmt(hi)}"
    return ""


def number(cls_name: str, field: str, value, lo=None, hi=None, *, lo_open: bool = False,
           hi_open: bool = False, integer: bool = False, unit: str = ""):
    """Checks that `value` is a finite number (an integer if `integer`) in a range.

    lo, hi: bounds (None: unbounded); lo_open / hi_open exclude them. unit: words put after
    the range in the message ("metres", "degrees"). bool is not a number here.
    Returns the value as a Python float (int if `integer`); raises ConfigError
    ``"<cls_name>.<field> must be [an integer] <range> <unit>, got <v>"``, e.g.
    ``"ExperimentConfig.voxel_size must be in [0.05, 10] metres, got 0.01"``.
    """
    ok = isinstance(value, Real) and not isinstance(value, bool)
    if integer:
        ok = ok and isinstance(value, Integral)
    ok = ok and math.isfinite(float(value))
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        rng = range_text(lo, hi, lo_open=lo_open, hi_open=hi_open)
        kind = "an integer" if integer else ("" if rng else "a finite number")
        words = " ".join(w for w in (kind, rng, unit) if w)
        raise ConfigError(f"{cls_name}.{field} must be {words}, got {value!r}")
    return int(value) if integer else float(value)


def budget(cls_name: str, field: str, value, *, unit: str = "metres") -> float:
    """Checks a budget: a number >= 0, or ``inf`` for unlimited (None is taken the same way).

    Returns the budget as a float, ``math.inf`` when unlimited; raises ConfigError like
    `number`, e.g. ``"PlannerConfig.max_path_m must be >= 0 metres (inf: unlimited), got -1"``.
    """
    if value is None or (isinstance(value, Real) and not isinstance(value, bool)
                         and value == math.inf):
        return math.inf
    return number(cls_name, field, value, 0, unit=f"{unit} (inf: unlimited)")


def choice(cls_name: str, field: str, value, allowed) -> Any:
    """Checks that `value` is one of `allowed`; returns it."""
    if value not in tuple(allowed):
        raise ConfigError(f"{cls_name}.{field} must be one of "
                          f"{', '.join(repr(a) for a in allowed)}, got {value!r}")
    return value


class DerivedDefaults:
    """Base of the frozen config dataclasses with derived defaults (see the module doc).

    The class's ``__post_init__`` validates, works out the value of each field left None and
    hands them to `_set_derived` ({field: value}); `resolved` and `value_of` then serve them.
    """

    _derived: dict[str, Any] = {}

    def _set_derived(self, values: dict[str, Any]) -> None:
        object.__setattr__(self, "_derived",
                           {k: v for k, v in values.items() if getattr(self, k) is None})

    def resolved(self):
        """This config with every derived field (left None) set to its value."""
        return dataclasses.replace(self, **self._derived) if self._derived else self

    def value_of(self, name: str) -> Any:
        """Field `name`: its value, or the derived one where it was left None."""
        value = getattr(self, name)
        return self._derived.get(name) if value is None else value


def derived(cfg, prefix: str = "") -> dict[str, Any]:
    """{dotted key: value} of every field that `cfg` (a nested config) left None and derived.

    A config class takes part by deriving from `DerivedDefaults` (see the module doc).
    """
    out: dict[str, Any] = {}
    if not dataclasses.is_dataclass(cfg):
        return out
    resolved = cfg.resolved() if hasattr(cfg, "resolved") else cfg
    for f in dataclasses.fields(cfg):
        if not f.init:
            continue
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out.update(derived(value, key))
        elif value is None and getattr(resolved, f.name) is not None:
            out[key] = getattr(resolved, f.name)
    return out
