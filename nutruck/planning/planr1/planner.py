"""Plan-R1 in the closed loop: ``nutruck benchmark --planner planr1 --checkpoint FILE --controller ilqr``.

What one plan step does, for the whole batch at once (the original's ``simulation/planr1_planner.py``):

1. the features from the **observation** (the simulated ego and agents, not the log): the last 2 s at 10 Hz
   (K = 21 samples) of the ego, its poses at the rear axle (the box centre moved back by
   ``obs.rear_axle_to_center``) with the simulated ego's box (``obs.ego_size``: the truck's), and of the
   ``MAX_AGENTS_SIM`` (60) vehicles, pedestrians and bicycles nearest to it now (:func:`observed_agents`, the same
   selection as :func:`nutruck.features.planr1.agents_at` on the log); the map polygons of the batch are built
   once at :meth:`PlanR1Planner.reset` and selected around the ego every step (the original's simulation query);
2. the anchored tokens of the 4 history intervals (:mod:`.encode`);
3. the 16-token autoregressive rollout with the key/value cache (:func:`.rollout.rollout`): the ego from
   ``plan``, every other agent from ``pred``, both argmax (the original's ``plan_inference`` with
   ``plan_top_k = pred_top_k = 1``; ``mode="pred"`` drives the ego with ``pred`` too, its ``model_mode``);
4. the ego's 16 poses at 0.5 s (rear axle, decoded from the tokens) with the ego's pose now in front, linearly
   interpolated to 0.1 s as nuPlan's ``InterpolatedTrajectory`` does (heading unwrapped), then moved to the
   box centre: the :data:`MIN_HORIZON` (80) poses the interface asks for, in the batch's frame.

``replan_every = n > 1`` plans at every n-th step only and returns the last plan shifted in between (its poses
past 8 s continue the last 0.5 s at constant velocity).  A row whose plan is not finite fails that scenario
only (the engine's rule for a non-finite row).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from ...datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ...features import planr1 as features
from ...scenario.batch import ScenarioBatch
from .convert import load_checkpoint
from .encode import pack, tokenize_agents
from .inputs import PlanR1Inputs
from .layers import wrap_angle
from .model import PlanR1, PlanR1Config
from .rollout import rollout
from .tokens import MotionVocabulary

TOKEN_SECONDS = 0.5
"""s per motion token."""
STEP_SECONDS = 0.1
"""s per simulation step."""


def observed_agents(obs: Observation, max_agents: int = features.MAX_AGENTS_SIM) -> features.AgentSamples:
    """The ego (row 0) and the ``max_agents`` nearest agents over the observation's last 2 s (K = 21 samples),
    as :func:`nutruck.features.planr1.agents_at` builds them from the log: the observation's history is read
    as a 21-sample log whose current sample is the last.  The ego box is the simulated ego's (``obs.ego_size``,
    ``obs.rear_axle_to_center``); an agent's box is its recorded size at the first sample it is seen (the
    original's rule; the engine's agents keep their recorded boxes).  Positions relative to the ego's rear
    axle now (batch frame)."""
    b = obs.batch
    B, A, K = obs.agent_history_valid.shape
    if K != features.HISTORY_STEPS + 1:
        raise ValueError(f"Plan-R1 needs the 2 s agent history (K = {features.HISTORY_STEPS + 1}), the observation has {K}")
    T = b.agent_size.shape[2]
    j = (obs.log_index[:, None] - (K - 1) + torch.arange(K, device=obs.log_index.device)).clamp(0, T - 1)
    size = b.agent_size.gather(2, j[:, None, :, None].expand(B, A, K, 3))
    hist = replace(b, ego_xy=obs.ego_history_xy, ego_heading=obs.ego_history_heading, ego_vel=obs.ego_history_vel,
                   ego_valid=obs.ego_history_valid, agent_xy=obs.agent_history_xy, agent_heading=obs.agent_history_heading,
                   agent_vel=obs.agent_history_vel, agent_size=size, agent_valid=obs.agent_history_valid)
    length, width = float(obs.ego_size[0, 0]), float(obs.ego_size[0, 1])
    rac = float(obs.rear_axle_to_center[0])
    now = torch.full((B,), K - 1, dtype=torch.long, device=obs.log_index.device)
    return features.agents_at(hist, now, length, width, rac, max_agents=max_agents, future=0)


def observed_inputs(obs: Observation, polys: features.MapPolygons, vocab: MotionVocabulary,
                    max_agents: int = features.MAX_AGENTS_SIM) -> tuple[PlanR1Inputs, features.AgentSamples]:
    """Plan-R1's inputs (4 history intervals) from the observation: :func:`observed_agents`, their tokens, and
    the polygons of the original's simulation query about the ego (static objects and lights of now)."""
    agents = observed_agents(obs, max_agents)
    tok = tokenize_agents(vocab, agents)
    polygons = features.select_polygons(obs.batch, polys, obs.log_index, agents, simulation=True)
    return pack(agents, tok, polygons), agents


def interpolate_plan(now_xy: torch.Tensor, now_heading: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor,
                     rear_axle_to_center: torch.Tensor, horizon: int, dt: float = STEP_SECONDS,
                     interval: float = TOKEN_SECONDS) -> torch.Tensor:
    """Box-centre poses ``(B, horizon, 3)`` at ``dt * (j + 1)`` from rear-axle poses ``xy`` ``(B, F, 2)``,
    ``heading`` ``(B, F)`` at ``interval * (i + 1)`` and the rear-axle pose now ``now_xy`` ``(B, 2)``,
    ``now_heading`` ``(B,)``: linear in time (heading unwrapped along the plan), past the last pose at the last
    interval's velocity; each pose then moved ``rear_axle_to_center`` ``(B,)`` forward along its heading."""
    B, F = heading.shape
    pts = torch.cat([now_xy[:, None], xy], 1)                                   # (B, F + 1, 2)
    dh = wrap_angle(torch.cat([now_heading[:, None], heading], 1).diff(dim=1))
    h = torch.cat([now_heading[:, None], now_heading[:, None] + dh.cumsum(1)], 1)
    t = torch.arange(1, horizon + 1, device=xy.device, dtype=xy.dtype) * (dt / interval)   # in intervals
    i0 = t.floor().long().clamp(max=F - 1)
    w = (t - i0.to(t.dtype))[None, :, None]
    p = pts[:, i0] + w * (pts[:, i0 + 1] - pts[:, i0])
    hh = h[:, i0] + w[..., 0] * (h[:, i0 + 1] - h[:, i0])
    centre = p + rear_axle_to_center[:, None, None] * torch.stack([torch.cos(hh), torch.sin(hh)], -1)
    return torch.cat([centre, wrap_angle(hh)[..., None]], -1)


def load_planr1(path: str | Path, device: str | torch.device = "cpu") -> tuple[PlanR1, dict]:
    """A :class:`PlanR1` pair from any of the three files: nuTruck's checkpoint (:func:`.convert.save_checkpoint`),
    the original's Lightning checkpoint, or stage 1's single network (``nutruck.learning.planr1_il.save_model``:
    ``config``, ``state_dict`` of ``pred``, ``vocabulary``), whose ``plan`` starts as a copy of ``pred``.  Returns
    the model (eval mode) and the file's dict (its ``vocabulary`` where it holds one)."""
    try:
        return load_checkpoint(path, device)
    except ValueError:
        blob = torch.load(path, map_location=device, weights_only=False)
        if not (isinstance(blob, dict) and {"config", "state_dict"} <= set(blob)):
            raise
    model = PlanR1(PlanR1Config(**blob["config"]))
    model.pred.load_state_dict(blob["state_dict"])
    model.init_plan_from_pred()
    return model.to(device).eval(), blob


class PlanR1Planner(TrajectoryPlanner):
    """``PlanR1Planner(checkpoint)``: a checkpoint of :func:`.convert.save_checkpoint` (nuTruck's, with its
    vocabulary), stage 1's model file, or the original's Lightning checkpoint with ``vocabulary`` (its
    ``tokens_1024.pt``); see :func:`load_planr1`.

    Options: ``replan_every`` (steps between plans, 1 as nuPlan's simulation), ``mode`` (``plan``: the ego from
    the ``plan`` network, the original's default; ``pred``: from ``pred``), ``max_agents`` (60, the original's
    simulation), ``device`` (of the network; the observation's tensors are moved there and back)."""

    needs_options = True  # the benchmark refuses `--planner planr1` without --checkpoint

    def __init__(self, checkpoint: str | Path | None = None, vocabulary: str | Path | None = None, replan_every: int = 1,
                 mode: str = "plan", max_agents: int = features.MAX_AGENTS_SIM, device: str | torch.device | None = None):
        if checkpoint is None:
            raise ValueError("the planr1 planner needs a model: --checkpoint FILE (nutruck train planr1 writes them)")
        path = Path(checkpoint)
        if not path.is_file():
            raise ValueError(f"{path}: no such checkpoint file")
        try:
            model, blob = load_planr1(path, device or "cpu")
        except (OSError, RuntimeError, KeyError, EOFError, ValueError) as e:
            raise ValueError(f"{path}: cannot read the Plan-R1 checkpoint ({e})") from e
        if vocabulary is not None:
            vocab = MotionVocabulary.load(vocabulary)
        elif "vocabulary" in blob:
            vocab = MotionVocabulary.from_dict(blob["vocabulary"])
        else:
            raise ValueError(f"{path}: the checkpoint holds no vocabulary; give the planner's vocabulary option (tokens_1024.pt)")
        self._setup(model, vocab, replan_every, mode, max_agents, device)
        self.checkpoint = str(path)

    @classmethod
    def from_model(cls, model: PlanR1, vocab: MotionVocabulary, replan_every: int = 1, mode: str = "plan",
                   max_agents: int = features.MAX_AGENTS_SIM, device: str | torch.device | None = None) -> "PlanR1Planner":
        """The planner of a model in memory (tests, the RL stage's evaluations)."""
        self = cls.__new__(cls)
        self._setup(model, vocab, replan_every, mode, max_agents, device)
        self.checkpoint = None
        return self

    def _setup(self, model: PlanR1, vocab: MotionVocabulary, replan_every: int, mode: str, max_agents: int, device) -> None:
        if mode not in ("plan", "pred"):
            raise ValueError(f"mode must be 'plan' or 'pred', got {mode!r}")
        if int(replan_every) < 1:
            raise ValueError(f"replan_every must be a positive number of steps, got {replan_every}")
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model = model.to(self.device).eval()
        self.vocab = vocab.to(self.device)
        self.replan_every, self.mode, self.max_agents = int(replan_every), mode, int(max_agents)
        self.horizon = MIN_HORIZON
        self.polys: features.MapPolygons | None = None

    def reset(self, batch: ScenarioBatch) -> None:
        self.polys = features.map_polygons(batch.to("cpu")).to(batch.ego_xy.device)
        self._last: torch.Tensor | None = None
        self._last_step = 0

    def inputs(self, obs: Observation) -> tuple[PlanR1Inputs, features.AgentSamples]:
        """The network's inputs of this step (:func:`observed_inputs`) and the agent samples."""
        return observed_inputs(obs, self.polys, self.vocab.to(obs.ego_xy.device), self.max_agents)

    def plan(self, obs: Observation) -> torch.Tensor:
        if self._last is not None and obs.step - self._last_step < self.replan_every:
            k = obs.step - self._last_step
            return self._last[:, k : k + self.horizon]
        inputs, agents = self.inputs(obs)
        m = self.model
        with torch.no_grad():
            out = rollout(m.pred, inputs.to(self.device), self.vocab.table, plan=m.plan if self.mode == "plan" else None)
        f = dict(dtype=obs.ego_xy.dtype, device=obs.ego_xy.device)
        centre = agents.center.to(**f)
        xy = out.position[:, 0].to(**f) + centre[:, None]
        heading = out.heading[:, 0].to(**f)
        rac = obs.rear_axle_to_center.to(**f)
        now = obs.ego_xy - rac[:, None] * torch.stack([torch.cos(obs.ego_heading), torch.sin(obs.ego_heading)], -1)
        plan = interpolate_plan(now, obs.ego_heading, xy, heading, rac, self.horizon + self.replan_every - 1)
        self._last, self._last_step = plan, obs.step
        return plan[:, : self.horizon]


__all__ = ["PlanR1Planner", "interpolate_plan", "load_planr1", "observed_agents", "observed_inputs"]
