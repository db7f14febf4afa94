"""A trained CaRL policy as an action planner: ``nutruck benchmark --planner carl --checkpoint FILE``.

It builds the observation the policy was trained on (:class:`nutruck.features.builder.ObservationBuilder`, the
same code as the training environment's), takes the Beta mode (deterministic) and returns the action pattern's
physical action (:func:`nutruck.vehicle.actions.scale_action`), which the engine expands to the 12 wheel controls.
The critic-only inputs are not needed to act and are given as zeros.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ...datatypes.interfaces import ActionPlanner, Observation
from ...features.builder import ObservationBuilder
from ...scenario.batch import ScenarioBatch
from ...vehicle.actions import ACTION_DIMS, scale_action
from .network import load_policy


class CaRLPlanner(ActionPlanner):
    """``CaRLPlanner(checkpoint)``: a policy file of :func:`nutruck.planning.carl.network.save_policy` or a training
    checkpoint (``nutruck train carl`` writes both)."""

    needs_options = True  # the benchmark refuses `--planner carl` without --checkpoint

    def __init__(self, checkpoint: str | Path | None = None, device: str | torch.device | None = None):
        if checkpoint is None:
            raise ValueError("the carl planner needs a trained policy: --checkpoint FILE (nutruck train carl writes them)")
        path = Path(checkpoint)
        if not path.is_file():
            raise ValueError(f"{path}: no such checkpoint file")
        try:
            self.model, self.meta = load_policy(path, device or "cpu")
        except (OSError, RuntimeError, KeyError, EOFError) as e:
            raise ValueError(f"{path}: cannot read the policy ({e})") from e
        self.pattern = self.meta["pattern"]
        if self.pattern not in ACTION_DIMS or ACTION_DIMS[self.pattern] != self.meta["action_dim"]:
            raise ValueError(f"{path}: action pattern {self.pattern!r} with {self.meta['action_dim']} dimensions is not one of nuTruck's")
        self._setup(str(path))

    @classmethod
    def from_model(cls, model, pattern: str, obs_kind: str) -> "CaRLPlanner":
        """The planner of a network in memory (the training loop's evaluations)."""
        self = cls.__new__(cls)
        self.model, self.meta, self.pattern = model, {"pattern": pattern, "obs_kind": obs_kind, "action_dim": ACTION_DIMS[pattern]}, pattern
        self._setup(None)
        return self

    def _setup(self, checkpoint: str | None) -> None:
        self.kind = self.meta["obs_kind"]
        self.checkpoint = checkpoint
        self.builder: ObservationBuilder | None = None

    def reset(self, batch: ScenarioBatch) -> None:
        self.batch = batch
        self._path = None
        self.builder = None  # built at the first step, from the vehicle's parameters

    def act(self, obs: Observation) -> torch.Tensor:
        p = obs.vehicle_params
        B, k = obs.batch_size, ACTION_DIMS[self.pattern]
        f = dict(dtype=obs.ego_xy.dtype, device=obs.ego_xy.device)
        if self.builder is None:
            self.builder = ObservationBuilder(self.kind, k, p.mass * p.gravity / 6)
            self.builder.prepare(self.batch)
            self.last_action = torch.zeros(B, k, **f)
            self.prev_steer = torch.zeros(B, **f)
            batch = self.batch
            steps = batch.sim_steps.to(obs.ego_xy.device)
            self._path = self.builder.paths(obs.expert_xy, obs.expert_valid, batch.sim_start, steps, int(steps.max().item()) + 1)
        feats = self.builder(obs, self.last_action, self.prev_steer, torch.zeros(B, 4, **f), self._path)
        dev = next(self.model.parameters()).device
        with torch.no_grad():
            a = self.model.act_deterministic({n: v.to(dev) for n, v in feats.items()}).to(**f)
        a = torch.where(obs.active[:, None], a, torch.zeros_like(a))
        self.prev_steer = obs.control_prev[:, 6:8].mean(-1)
        self.last_action = a
        return scale_action(self.pattern, a, p.torque_drive_max, p.torque_brake_max)
