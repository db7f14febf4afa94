"""The log-replay (expert) planner: the recorded ego's future, placed with the simulated ego's footprint.

At log index t it returns the recorded poses at ``t + 1 .. t + H`` (``Observation.expert_*``: the recorded
ego moved to the simulated ego's box centre, see :mod:`nutruck.datatypes.placement`).  Past the last valid
recorded sample, and across gaps, the last valid pose is extended at its constant velocity (heading held).

The pose at a log index depends only on the record, so the poses at every index a batch's episode can ask
for are computed once (:meth:`ExpertPlanner._poses` over the whole log and a horizon past it); a step
gathers its ``H`` rows from that table.
"""

from __future__ import annotations

import torch

from ..datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ..datatypes.placement import log_offset
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import DT


class ExpertPlanner(TrajectoryPlanner):
    """Replays the expert; ``horizon`` poses at 0.1 s (default :data:`~nutruck.datatypes.interfaces.MIN_HORIZON`, 8 s)."""

    def __init__(self, horizon: int = MIN_HORIZON, sample_every: int = 1):
        if horizon < MIN_HORIZON:
            raise ValueError(f"horizon must be at least {MIN_HORIZON} poses ({MIN_HORIZON * DT:g} s), got {horizon}")
        if sample_every < 1 or horizon % sample_every:
            raise ValueError(f"sample_every must be a positive divisor of the horizon {horizon}, got {sample_every}")
        self.horizon = horizon
        self.sample_every = sample_every
        self._last_valid = None
        self._table = None  # (B, L, 3) poses at log indices 0 .. L - 1
        self._table_of = None  # the expert_xy tensor the table (and _last_valid) were built from

    def reset(self, batch: ScenarioBatch) -> None:
        self._last_valid = None
        self._table = self._table_of = None

    def _previous_valid(self, valid: torch.Tensor) -> torch.Tensor:
        """``(B, T)`` index of the last valid sample at or before each t (0 where there is none)."""
        T = valid.shape[1]
        idx = torch.arange(T, device=valid.device).expand_as(valid)
        return torch.where(valid, idx, torch.zeros_like(idx)).cummax(dim=1).values

    def _poses(self, obs: Observation, t: torch.Tensor) -> torch.Tensor:
        """``(B, M, 3)`` expert poses at log indices ``t`` ``(B, M)`` (any ``t >= 0``)."""
        B, T = obs.expert_valid.shape
        M = t.shape[1]
        src = self._last_valid.gather(1, t.clamp_max(T - 1))  # last valid sample at or before t
        src_xy = obs.expert_xy.gather(1, src[..., None].expand(B, M, 2))
        src_h = obs.expert_heading.gather(1, src)
        src_v = obs.expert_vel.gather(1, src[..., None].expand(B, M, 2))
        dt = ((t - src).to(src_xy.dtype) * DT)[..., None]
        xy = src_xy + dt * src_v
        return torch.cat([xy, src_h[..., None]], dim=-1)

    def anchor(self, obs: Observation) -> torch.Tensor:
        """The recorded pose at the current log index (nuPlan's log-future planner starts there too)."""
        b = torch.arange(obs.batch_size, device=obs.log_index.device)
        t = obs.log_index.clamp_max(obs.expert_xy.shape[1] - 1)
        return torch.cat([obs.expert_xy[b, t], obs.expert_heading[b, t, None]], -1)

    def plan(self, obs: Observation) -> torch.Tensor:
        if self._table_of is not obs.expert_xy or self._last_valid is None or self._last_valid.shape != obs.expert_valid.shape:
            self._last_valid = self._previous_valid(obs.expert_valid)
            self._table, self._table_of = None, obs.expert_xy
        B, T = obs.expert_valid.shape
        H, dev = self.horizon, obs.log_index.device
        t = obs.log_index[:, None] + torch.arange(1, H + 1, device=dev)  # (B, H)
        last = int(obs.log_index.max()) + H if B else H
        if self._table is None or last >= self._table.shape[1]:
            # every index an engine episode of this batch reaches: the log, and the horizon past the last
            # step of the longest window from the latest start
            end = int(obs.batch.sim_start.max()) + int(obs.batch.sim_steps.max()) + H if B else 0
            L = max(T, last, end) + 1
            self._table = self._poses(obs, torch.arange(L, device=dev).expand(B, L))
        poses = self._table.gather(1, t[..., None].expand(B, H, 3))
        if self.sample_every > 1:
            poses = self._resampled(obs, poses)
        return poses

    def _resampled(self, obs: Observation, poses: torch.Tensor) -> torch.Tensor:
        """The plan as nuPlan's log-future planner gives it to a tracker: the recorded poses every
        ``sample_every`` samples (from the pose now), linearly interpolated in between, positions of the
        recorded rear axle and headings (``InterpolatedTrajectory``), the simulated vehicle placed on them."""
        m = self.sample_every
        knots = torch.cat([self.anchor(obs)[:, None], poses[:, m - 1 :: m]], 1)  # (B, H / m + 1, 3)
        d = (log_offset(obs.batch, obs.vehicle, obs.rear_axle_to_center.to(poses.dtype)) + obs.batch.ego_rear_axle_to_center.to(poses.dtype))
        u = torch.stack([torch.cos(knots[..., 2]), torch.sin(knots[..., 2])], -1)
        rear = knots[..., :2] - d[:, None, None] * u
        w = torch.arange(1, m + 1, dtype=poses.dtype, device=poses.device) / m  # (m,)
        lerp = lambda a: a[:, :-1, None] + w[None, None, :, None] * (a[:, 1:, None] - a[:, :-1, None])  # noqa: E731
        r = lerp(rear).reshape(poses.shape[0], -1, 2)
        h = lerp(knots[..., 2:]).reshape(poses.shape[0], -1)
        xy = r + d[:, None, None] * torch.stack([torch.cos(h), torch.sin(h)], -1)
        return torch.cat([xy, h[..., None]], -1)


class LogFuturePlanner(ExpertPlanner):
    """The expert as nuPlan's ``LogFuturePlanner`` hands it to a tracker with its default configuration (16 poses
    over 8 s): the recorded poses every 0.5 s, linearly interpolated in between (``sample_every = 5``).  What the
    devkit's closed loop with its log-future planner tracks (docs/parity.md)."""

    def __init__(self, horizon: int = MIN_HORIZON):
        super().__init__(horizon, sample_every=5)
