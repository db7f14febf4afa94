"""The constant-velocity planner: the ego's current velocity held for the whole horizon, heading unchanged."""

from __future__ import annotations

import torch

from ..datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ..scenario.schema import DT


class ConstantVelocityPlanner(TrajectoryPlanner):
    """Poses ``x + v (j + 1) 0.1``, heading held (the simplest baseline, and a check of the tracking loop)."""

    def __init__(self, horizon: int = MIN_HORIZON):
        if horizon < MIN_HORIZON:
            raise ValueError(f"horizon must be at least {MIN_HORIZON} poses ({MIN_HORIZON * DT:g} s), got {horizon}")
        self.horizon = horizon

    def plan(self, obs: Observation) -> torch.Tensor:
        tau = torch.arange(1, self.horizon + 1, dtype=obs.ego_xy.dtype, device=obs.ego_xy.device) * DT  # (H,)
        xy = obs.ego_xy[:, None, :] + tau[None, :, None] * obs.ego_vel[:, None, :]
        h = obs.ego_heading[:, None].expand(-1, self.horizon)
        return torch.cat([xy, h[..., None]], dim=-1)
