"""Nested frozen-dataclass configs: dict round trips, dotted-key overrides, file loading.

Every stage's config is a frozen dataclass that validates itself in ``__post_init__``. This
module only moves values in and out of them, so a bad value is always reported by the class
that owns the field, and an unknown key is reported here with the keys that are allowed.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import pathlib
import re
import tomllib
import types
import typing
from typing import Any

from skylight_jax.core.errors import ConfigError, one_line


def _fields(cls_or_obj) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls_or_obj) if f.init}


def to_dict(cfg) -> dict[str, Any]:
    """A JSON-ready nested dict of a (nested) config dataclass."""
    def leaf(value):
        if dataclasses.is_dataclass(value):
            return to_dict(value)
        if isinstance(value, float) and not math.isfinite(value):
            return str(value)  # JSON has no inf; from_dict parses it back
        return value

    out = {}
    for name in _fields(cfg):
        value = getattr(cfg, name)
        out[name] = [leaf(v) for v in value] if isinstance(value, tuple) else leaf(value)
    return out


def _resolved_hints(cls) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # unresolvable forward refs: fall back to the current values' types
        return {}


def _coerce(path: str, value: Any, current: Any, hint: Any = None) -> Any:
    """Converts `value` (from JSON, TOML or a --set string) to the type of `current`."""
    optional = current is None or _hint_allows_none(hint)
    if optional and (value is None or (isinstance(value, str)
                                       and value.strip().lower() in ("none", "null"))):
        return None
    if dataclasses.is_dataclass(current):
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a table of keys, got {value!r}")
        return from_dict(type(current), value, base=current, prefix=path)
    if isinstance(current, bool):
        if isinstance(value, str):
            low = value.strip().lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path} must be true or false, got {value!r}")
    if isinstance(value, bool) and _wants_number(current, hint):
        # not 1 / 0: passed on as it is, so the field's validator (`checks.number`, which
        # takes no bool for a number) refuses it with the field's range
        return value
    if isinstance(current, int) and not _hint_allows_float(hint):
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{path} must be an integer, got {value!r}") from None
        if not f.is_integer():
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return int(f)
    if isinstance(current, float) or _hint_allows_float(hint):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{path} must be a number, got {value!r}") from None
    if isinstance(current, tuple):
        if isinstance(value, str):  # "1,2,3", "1;2;3", "[1, 2, 3]" or "(1, 2, 3)"
            text = value.strip()
            if text[:1] + text[-1:] in ("[]", "()"):
                text = text[1:-1]
            value = [v for v in text.replace(";", ",").split(",") if v.strip() != ""]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path} must be a list, got {value!r}")
        proto = current[0] if current else 0.0
        return tuple(_coerce(f"{path}[{i}]", v, proto) for i, v in enumerate(value))
    if current is None and _hint_allows_tuple(hint):  # an optional list, now None
        return _coerce(path, value, (0.0,), tuple)
    if current is None:
        if _hint_allows_float(hint):
            try:
                return float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"{path} must be a number or none, got {value!r}") from None
        return value
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    return value


def _wants_number(current: Any, hint: Any) -> bool:
    """Whether a field holding `current` (type hint `hint`) takes a number."""
    if isinstance(current, bool):
        return False
    return isinstance(current, int | float) or _hint_allows_float(hint)


def _hint_allows_none(hint) -> bool:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return type(None) in typing.get_args(hint)
    return False


def _hint_allows_tuple(hint) -> bool:
    if hint is tuple or typing.get_origin(hint) is tuple:
        return True
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(a is tuple or typing.get_origin(a) is tuple for a in typing.get_args(hint))
    return False


def _hint_allows_float(hint) -> bool:
    if hint is float:
        return True
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return float in typing.get_args(hint)
    return False


def from_dict(cls, data: dict, *, base=None, prefix: str = ""):
    """Builds `cls` from a nested dict, starting from `base` (default: `cls()`).

    Unknown keys raise `ConfigError` naming the key and the allowed ones; bad values raise the
    `ValueError` of the dataclass that owns the field.
    """
    if not isinstance(data, dict):
        where = f"{prefix} must be" if prefix else "a configuration must be"
        raise ConfigError(f"{where} a table of keys, got {type(data).__name__} {data!r:.60}")
    base = cls() if base is None else base
    fields = _fields(cls)
    hints = _resolved_hints(cls)
    changes = {}
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            raise ConfigError(f"unknown config key {path!r}; allowed: {', '.join(sorted(fields))}")
        changes[key] = _coerce(path, value, getattr(base, key), hints.get(key))
    try:
        return dataclasses.replace(base, **changes)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(one_line(e)) from None


def override(cfg, dotted: str, value: Any):
    """Returns `cfg` with the field at `dotted` (e.g. ``planner.grid_spacing``) set to `value`.

    `value` may be a string as typed on the command line; it is converted to the field's type.
    """
    return from_dict(type(cfg), nested(dotted, value), base=cfg)


def nested(dotted: str, value: Any) -> dict[str, Any]:
    """``nested("a.b.c", v) == {"a": {"b": {"c": v}}}``."""
    out: Any = value
    for part in reversed(dotted.split(".")):
        out = {part: out}
    return out


def merge(base: dict, new: dict) -> dict:
    """A new nested dict: `new` over `base`, table by table (`new` wins for the same key)."""
    out = dict(base)
    for key, value in new.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_assignment(text: str) -> tuple[str, str]:
    """Splits ``key.path=value`` as given to ``--set``."""
    if "=" not in text:
        raise ConfigError(f"--set expects key.path=value, got {text!r}")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set expects key.path=value, got {text!r}")
    return key, value.strip()


def load_file(path: str | pathlib.Path) -> dict:
    """Reads a TOML or JSON config file into a nested dict."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} is not a file")
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".json"):
        raise ConfigError(f"config file {str(path)!r} must end in .toml or .json")
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except OSError as e:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {e.strerror}") from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {str(path)!r} is not valid: {one_line(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a table of keys at the top "
                          f"level, got a {type(data).__name__}")
    return data


def leaf_paths(cfg, prefix: str = "") -> list[str]:
    """Every dotted key of a nested config (for help texts and error messages)."""
    out = []
    for name in _fields(cfg):
        value = getattr(cfg, name)
        path = f"{prefix}.{name}" if prefix else name
        if dataclasses.is_dataclass(value):
            out.extend(leaf_paths(value, path))
        else:
            out.append(path)
    return out


_DOC_ENTRY = re.compile(r"^(\w+(?:, \w+)*): (.*)$")
_SENTENCE_END = re.compile(r"\.\s+(?=[^a-z\s])")  # ". " before a capital, quote, digit...
HELP_CHARS = 200  # a key's help text in `key_help`: its first sentence, at most this long


def field_docs(cls) -> dict[str, str]:
    """Field name -> its description in the class docstring, on one line: the project's
    ``name: text`` entries (``a, b: text`` for two fields), continuation lines indented."""
    out: dict[str, str] = {}
    names: list[str] = []
    for line in (inspect.getdoc(cls) or "").splitlines():
        m = _DOC_ENTRY.match(line)
        if m:
            names = m[1].split(", ")
            for n in names:
                out[n] = m[2].strip()
        elif names and line.startswith(" ") and line.strip():
            for n in names:
                out[n] += " " + line.strip()
        else:
            names = []
    fields = _fields(cls)
    return {n: text for n, text in out.items() if n in fields}


def key_help(cfg, prefix: str = "") -> dict[str, str]:
    """Dotted key -> the help text of every key whose config class documents it: the first
    sentence of its `field_docs` entry, cut at `HELP_CHARS`; for ``skylight-jax keys``."""
    out = {}
    docs = field_docs(type(cfg))
    for name in _fields(cfg):
        value = getattr(cfg, name)
        path = f"{prefix}.{name}" if prefix else name
        if dataclasses.is_dataclass(value):
            out.update(key_help(value, path))
        elif name in docs:
            text = _SENTENCE_END.split(docs[name], maxsplit=1)[0].rstrip(".") + "."
            out[path] = text if len(text) <= HELP_CHARS else text[:HELP_CHARS - 3] + "..."
    return out


def get_path(cfg, dotted: str):
    """The value at a dotted key, or ConfigError naming the allowed keys."""
    obj = cfg
    walked = []
    for part in dotted.split("."):
        fields = _fields(obj) if dataclasses.is_dataclass(obj) else {}
        if part not in fields:
            where = ".".join(walked) or "the config"
            raise ConfigError(
                f"unknown config key {dotted!r}: {where} has {', '.join(sorted(fields))}")
        obj = getattr(obj, part)
        walked.append(part)
    return obj
