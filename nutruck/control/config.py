"""The controllers' parameters: ``controllers.yaml`` (one section per controller, every entry ``{value, unit,
note}``) is their one home; :func:`controller_params` reads a section into the controller's parameter
dataclass, with overrides (``key=value`` strings from the command line, or values).
"""

from __future__ import annotations

import dataclasses
import typing
from functools import lru_cache
from pathlib import Path

import yaml

CONFIG_PATH = Path(__file__).with_name("controllers.yaml")


class ControllerConfigError(ValueError):
    """A controller parameter that does not exist, or a value of the wrong kind."""


@lru_cache(maxsize=4)
def _sections(path: str) -> dict[str, dict]:
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ControllerConfigError(f"{path}: cannot read the controller parameters: {e}") from e
    if not isinstance(raw, dict):
        raise ControllerConfigError(f"{path}: expected one mapping per controller")
    out = {}
    for name, entries in raw.items():
        if not isinstance(entries, dict):
            raise ControllerConfigError(f"{path}: section {name!r} must map parameter names to {{value, unit, note}}")
        for key, entry in entries.items():
            if not isinstance(entry, dict) or "value" not in entry:
                raise ControllerConfigError(f"{path}: {name}.{key} must be a mapping with a 'value' (and 'unit')")
        out[name] = {k: e["value"] for k, e in entries.items()}
    return out


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """``["q=1,2,3", "horizon=5"]`` -> ``{"q": "1,2,3", "horizon": "5"}`` (values converted later, by type)."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ControllerConfigError(f"controller parameter {item!r}: expected key=value")
        out[key.strip()] = value.strip()
    return out


def _convert(name: str, key: str, value, kind):
    """``value`` (a YAML value, or a string from the command line) as the field's type ``kind``."""
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    try:
        if origin is tuple:
            items = value.split(",") if isinstance(value, str) else list(value)
            if len(args) != len(items) and not (len(args) == 2 and args[1] is Ellipsis):
                raise ValueError(f"expected {len(args)} comma-separated values, got {len(items)}")
            return tuple(float(x) for x in items)
        if origin is typing.Union or (origin is not None and type(None) in args):  # float | None
            if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
                return None
            return float(value)
        if kind is int:
            f = float(value)
            if f != int(f):
                raise ValueError("expected an integer")
            return int(f)
        if kind is float:
            return float(value)
    except (TypeError, ValueError) as e:
        raise ControllerConfigError(f"{name}.{key}: bad value {value!r} ({e})") from e
    raise ControllerConfigError(f"{name}.{key}: unsupported parameter type {kind}")


def controller_params(name: str, cls, overrides: dict | None = None, path: Path | str | None = None):
    """Controller ``name``'s section of ``controllers.yaml`` (or ``path``) as its parameter dataclass ``cls``,
    with ``overrides``."""
    sections = _sections(str(path or CONFIG_PATH))
    if name not in sections:
        raise ControllerConfigError(f"no parameters for controller {name!r} in {path or CONFIG_PATH}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    values = dict(sections[name])
    missing = sorted(fields - set(values))
    extra = sorted(set(values) - fields)
    if missing or extra:
        raise ControllerConfigError(f"{path or CONFIG_PATH}: section {name!r}: missing {missing}, unknown {extra}")
    unknown = sorted(set(overrides or {}) - fields)
    if unknown:
        raise ControllerConfigError(f"unknown parameter(s) {unknown} of controller {name!r}; known: {sorted(fields)}")
    values.update(overrides or {})
    return cls(**{k: _convert(name, k, v, hints[k]) for k, v in values.items()})
