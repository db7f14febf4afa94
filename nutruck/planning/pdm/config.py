"""PDM-Closed's parameters: the ``pdm-closed`` section of ``nutruck/planning/planners.yaml`` (their one home)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ...datatypes.params import section_params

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
    simulate: str
    """``bicycle`` (tuplan_garage: nuPlan's LQR tracker and the kinematic bicycle) or ``det`` (the DET and
    ``det_controller``, :func:`.simulation.simulate_det`; the truck only)."""
    det_controller: str
    """The tracking controller of ``simulate: det``: ``ilqr`` or ``ilqr-s`` (``controllers.yaml``)."""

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
    """The ``pdm-closed`` section, with ``overrides`` (values, or ``key=value`` strings' values)."""
    return section_params(path, SECTION, PDMParams, overrides, what="planner")
