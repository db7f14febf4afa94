"""PDM-Closed's parameters: the ``pdm-closed`` section of ``nutruck/planning/planners.yaml`` (their one home)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import yaml

CONFIG_PATH = Path(__file__).resolve().parent.parent / "planners.yaml"
SECTION = "pdm-closed"


@dataclass(frozen=True)
class PDMParams:
    trajectory_poses: int
    proposal_poses: int
    speed_limit_fraction: tuple[float, ...]
    fallback_target_velocity: float
    min_gap_to_lead_agent: float
    headway_time: float
    accel_max: float
    decel_max: float
    acceleration_exponent: float
    lateral_offsets: tuple[float, ...]
    map_radius: float
    leading_agent_update_rate: int
    observation_sample_res: int
    max_vehicles: int
    max_pedestrians: int
    max_bicycles: int
    max_static: int
    search_depth: int
    route_search_depth_backward: int
    route_search_depth_forward: int
    brake_time_to_collision: float
    brake_max_ego_speed: float
    brake_max_long_accel: float
    brake_min_long_accel: float
    simulate_with_det: bool

    @property
    def num_paths(self) -> int:
        return 1 + len(self.lateral_offsets)

    @property
    def num_policies(self) -> int:
        return len(self.speed_limit_fraction)

    @property
    def num_proposals(self) -> int:
        return self.num_paths * self.num_policies


def load_params(path: Path | str = CONFIG_PATH, **overrides) -> PDMParams:
    """The ``pdm-closed`` section (entries ``{value, unit, note}`` or plain values), with ``overrides``."""
    raw = yaml.safe_load(Path(path).read_text()) or {}
    if SECTION not in raw:
        raise KeyError(f"{path}: no {SECTION!r} section")
    values = {k: (e["value"] if isinstance(e, dict) else e) for k, e in raw[SECTION].items()}
    values.update(overrides)
    names = {f.name for f in dataclasses.fields(PDMParams)}
    unknown = set(values) - names
    missing = names - set(values)
    if unknown or missing:
        raise KeyError(f"{path}: {SECTION}: unknown {sorted(unknown)}, missing {sorted(missing)}")
    for k in ("speed_limit_fraction", "lateral_offsets"):
        values[k] = tuple(float(x) for x in values[k])
    return PDMParams(**values)
