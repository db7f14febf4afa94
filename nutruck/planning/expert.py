"""The log-replay (expert) planner: the recorded ego's future, placed with the simulated ego's footprint.

At log index t it returns the recorded poses at ``t + 1 .. t + H`` (``Observation.expert_*``: the recorded
ego moved to the simulated ego's box centre, see :mod:`nutruck.sim.placement`).  Past the last valid
recorded sample, and across gaps, the last valid pose is extended at its constant velocity (heading held).
"""

from __future__ import annotations

import torch

from ..scenario.batch import ScenarioBatch
from ..sim.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner


class ExpertPlanner(TrajectoryPlanner):
    """Replays the expert; ``horizon`` poses at 0.1 s (default 80 = 8 s)."""

    def __init__(self, horizon: int = MIN_HORIZON):
        if horizon < MIN_HORIZON:
            raise ValueError(f"horizon must be at least {MIN_HORIZON} poses (8 s), got {horizon}")
        self.horizon = horizon
        self._last_valid = None

    def reset(self, batch: ScenarioBatch) -> None:
        self._last_valid = None

    def _previous_valid(self, valid: torch.Tensor) -> torch.Tensor:
        """``(B, T)`` index of the last valid sample at or before each t (0 where there is none)."""
        T = valid.shape[1]
        idx = torch.arange(T, device=valid.device).expand_as(valid)
        return torch.where(valid, idx, torch.zeros_like(idx)).cummax(dim=1).values

    def plan(self, obs: Observation) -> torch.Tensor:
        if self._last_valid is None or self._last_valid.shape != obs.expert_valid.shape:
            self._last_valid = self._previous_valid(obs.expert_valid)
        B, T = obs.expert_valid.shape
        t = obs.log_index[:, None] + torch.arange(1, self.horizon + 1, device=obs.log_index.device)  # (B, H)
        src = self._last_valid.gather(1, t.clamp_max(T - 1))  # last valid sample at or before t
        src_xy = obs.expert_xy.gather(1, src[..., None].expand(B, self.horizon, 2))
        src_h = obs.expert_heading.gather(1, src)
        src_v = obs.expert_vel.gather(1, src[..., None].expand(B, self.horizon, 2))
        dt = ((t - src).to(src_xy.dtype) * 0.1)[..., None]
        xy = src_xy + dt * src_v
        return torch.cat([xy, src_h[..., None]], dim=-1)
