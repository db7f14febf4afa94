"""The controllers' parameters: ``controllers.yaml`` (one section per controller, every entry ``{value, unit,
note}``) is their one home; :func:`controller_params` reads a section into the controller's parameter
dataclass, with overrides (the file format and the conversions: :mod:`nutruck.datatypes.params`).
"""

from __future__ import annotations

from pathlib import Path

from ..datatypes.params import ParamsError, parse_overrides, section_params

CONFIG_PATH = Path(__file__).with_name("controllers.yaml")

ControllerConfigError = ParamsError
"""A controller parameter that does not exist, or a value of the wrong kind (the parameter files' one error)."""


def controller_params(name: str, cls, overrides: dict | None = None, path: Path | str | None = None):
    """Controller ``name``'s section of ``controllers.yaml`` (or ``path``) as its parameter dataclass ``cls``,
    with ``overrides``."""
    return section_params(path or CONFIG_PATH, name, cls, overrides, what="controller")


__all__ = ["CONFIG_PATH", "ControllerConfigError", "controller_params", "parse_overrides"]
