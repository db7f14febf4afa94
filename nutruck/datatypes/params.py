"""Parameter files: YAML with one section per component (a controller, a planner) and every entry ``{value, unit,
note}``, so that a value never travels without its unit.  :func:`section_params` reads a section into the
component's parameter dataclass, with overrides (``key=value`` strings from the command line, or values) converted
to the fields' types.  ``nutruck/control/controllers.yaml`` and ``nutruck/planning/planners.yaml`` are read so.
"""

from __future__ import annotations

import dataclasses
import typing
from functools import lru_cache
from pathlib import Path

import yaml


class ParamsError(ValueError):
    """A parameter that does not exist, a value of the wrong kind, or a parameter file that cannot be read."""


@lru_cache(maxsize=8)
def _sections(path: str) -> dict[str, dict]:
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ParamsError(f"{path}: cannot read the parameters: {e}") from e
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: expected one mapping per section")
    out = {}
    for name, entries in raw.items():
        if not isinstance(entries, dict):
            raise ParamsError(f"{path}: section {name!r} must map parameter names to {{value, unit, note}}")
        for key, entry in entries.items():
            if not isinstance(entry, dict) or "value" not in entry:
                raise ParamsError(f"{path}: {name}.{key} must be a mapping with a 'value' (and 'unit')")
        out[name] = {k: e["value"] for k, e in entries.items()}
    return out


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """``["q=1,2,3", "horizon=5"]`` -> ``{"q": "1,2,3", "horizon": "5"}`` (values converted later, by type)."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParamsError(f"parameter {item!r}: expected key=value")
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
        if kind is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
                return value.lower() in ("true", "1", "yes")
            raise ValueError("expected true or false")
        if kind is int:
            f = float(value)
            if f != int(f):
                raise ValueError("expected an integer")
            return int(f)
        if kind is float:
            return float(value)
        if kind is str:
            return str(value)
    except (TypeError, ValueError) as e:
        raise ParamsError(f"{name}.{key}: bad value {value!r} ({e})") from e
    raise ParamsError(f"{name}.{key}: unsupported parameter type {kind}")


def section_params(path: Path | str, name: str, cls, overrides: dict | None = None, what: str = "section"):
    """Section ``name`` of the parameter file ``path`` as the dataclass ``cls``, with ``overrides``; ``what`` names
    the kind of component in the errors ("controller", "planner")."""
    sections = _sections(str(path))
    if name not in sections:
        raise ParamsError(f"no parameters for {what} {name!r} in {path}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    values = dict(sections[name])
    missing = sorted(fields - set(values))
    extra = sorted(set(values) - fields)
    if missing or extra:
        raise ParamsError(f"{path}: section {name!r}: missing {missing}, unknown {extra}")
    unknown = sorted(set(overrides or {}) - fields)
    if unknown:
        raise ParamsError(f"unknown parameter(s) {unknown} of {what} {name!r}; known: {sorted(fields)}")
    values.update(overrides or {})
    return cls(**{k: _convert(name, k, v, hints[k]) for k, v in values.items()})
