"""Finding and loading scenarios from any supported source by path.

Each reader module exposes ``read(path) -> list[Scenario]``; this module picks the reader from what the
path looks like, so that ``nutruck scenarios list data/`` works on a folder holding every source.
"""

from __future__ import annotations

from pathlib import Path

from .schema import Scenario, ScenarioError

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "data"
"""The real scenes shipped in the repository."""


def detect(path: Path) -> str | None:
    """The source kind of ``path``, or None if it is not a scenario file or folder."""
    if path.is_file():
        return {".pkl": "scenarionet", ".xml": "commonroad", ".db": "nuplan"}.get(path.suffix)
    if path.is_dir():
        if any(path.glob("annotations*.feather")) and (path / "city_SE3_egovehicle.feather").exists():
            return "av2-sensor"
        if any(path.glob("scenario_*.parquet")):
            return "av2-forecasting"
    return None


def find_sources(paths: list[Path]) -> list[tuple[str, Path]]:
    """Every (kind, path) under ``paths``, recursively, in sorted order."""
    found: list[tuple[str, Path]] = []
    for root in paths:
        root = Path(root)
        if not root.exists():
            raise ScenarioError(f"{root}: no such file or directory")
        kind = detect(root)
        if kind:
            found.append((kind, root))
            continue
        if root.is_dir():
            for p in sorted(root.rglob("*")):
                k = detect(p)
                if k and not any(str(p).startswith(str(q) + "/") for _, q in found):
                    found.append((k, p))
    return found


def read_source(kind: str, path: Path) -> list[Scenario]:
    if kind == "av2-sensor":
        from .av2 import read_av2_sensor as reader
    elif kind == "av2-forecasting":
        from .av2 import read_av2_forecasting as reader
    elif kind == "scenarionet":
        from .scenarionet import read_scenarionet as reader
    elif kind == "commonroad":
        from .commonroad import read_commonroad as reader
    elif kind == "nuplan":
        from .nuplan import read_nuplan as reader
    else:
        raise ScenarioError(f"{path}: unknown source kind {kind!r}")
    return reader(Path(path))


def load_scenarios(paths: list[Path] | None = None) -> list[Scenario]:
    """Load every scenario under ``paths`` (default: the shipped data); a bad file raises ScenarioError."""
    out: list[Scenario] = []
    for kind, p in find_sources(list(paths) if paths else [DEFAULT_DATA]):
        out.extend(read_source(kind, p))
    return out
