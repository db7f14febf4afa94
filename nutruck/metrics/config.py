"""Every threshold and switch of the metrics, in one dataclass.

The defaults are nuPlan's closed-loop values (``nuplan/planning/script/config/common/simulation_metric``);
``s_safe`` and ``s_max`` are the paper's NRS parameters.  See ``docs/metrics.md``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MetricConfig:
    # no_ego_at_fault_collisions
    stopped_speed_threshold: float = 5e-2
    """m/s: at or below it the ego / a track counts as stopped (collision type)."""
    max_violation_threshold_vru: int = 0
    max_violation_threshold_vehicle: int = 0
    max_violation_threshold_object: int = 1
    behind_angle_deg: float = 150.0
    """A track is behind the rear axle when its relative angle exceeds this."""
    ahead_angle_deg: float = 30.0
    """A track is ahead of the rear axle when its relative angle is below this (TTC track selection)."""
    # drivable_area_compliance
    drivable_max_violation: float = 0.3
    """m: an outside corner farther than this from the centre's lane and from the drivable area violates."""
    # driving_direction_compliance
    direction_compliance_threshold: float = 2.0
    direction_violation_threshold: float = 6.0
    direction_time_horizon: float = 1.0
    # ego_progress_along_expert_route / ego_is_making_progress
    score_progress_threshold: float = 2.0
    min_progress_ratio: float = 0.2
    # time_to_collision_within_bound
    ttc_time_step: float = 0.1
    ttc_time_horizon: float = 3.0
    least_min_ttc: float = 0.95
    ttc_stopped_speed_threshold: float = 5e-3
    # speed_limit_compliance
    max_overspeed_value_threshold: float = 2.23
    use_default_speed_limits: bool = False
    """False (nuPlan): lanes whose limit is a default (the map had none) are not checked, like nuPlan's None."""
    # ego_is_comfortable: strict bounds lo < x < hi, and the savgol filters
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    accel_window: int = 8
    jerk_window: int = 15
    yaw_window: int = 5
    comfort_decimals: int = 8
    # map association
    connector_proximity: float = 5.0
    """m: get_route keeps the previous lane connector while the pose stays this close to it."""
    # NRS (paper Sec. III-E)
    s_safe: float = 0.5
    s_max: float = 0.9
    # scenario score weights (nuPlan's closed-loop aggregator)
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_speed_limit: float = 4.0
    weight_comfort: float = 2.0
    # parity
    nuplan_parity: bool | None = None
    """Reproduce the devkit's sample bookkeeping: the ego history ends one sample before the expert
    trajectory (the last simulated sample is dropped from every metric).  None: on for vehicle 'car',
    off for the truck."""
    nuplan_lateral_acceleration: bool | None = None
    """Use nuPlan's closed-loop lateral acceleration (zero after the first sample, the bicycle-model quirk)
    instead of the simulated one.  None: on for vehicle 'car', off for the truck."""

    def parity_for(self, vehicle: str) -> bool:
        return (vehicle == "car") if self.nuplan_parity is None else bool(self.nuplan_parity)

    def nuplan_lat_for(self, vehicle: str) -> bool:
        return (vehicle == "car") if self.nuplan_lateral_acceleration is None else bool(self.nuplan_lateral_acceleration)
