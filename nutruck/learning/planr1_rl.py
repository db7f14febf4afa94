"""Plan-R1's stage 2 in the closed loop: group-relative RL fine-tuning of ``plan`` in nuTruck's simulation.

The original (``model/PlanR1.py``: ``rollout``, ``reward_fn``, ``compute_ae_process_supervision``) fine-tunes on a
self-play token rollout over a static map; here the ego drives the DET through a controller in the batched
engine (:class:`nutruck.sim.engine.Simulation`), the other agents as the challenge gives them (the log replayed
by default), and the reward is computed from the **simulated** states.

One update (:func:`rl_update`):

1. **rollout**: ``G`` copies (:attr:`RLConfig.group_size`, 4) of every scenario window in one lockstep simulation
   (``B = scenes x G``, group-major rows: row ``g * S + s`` is copy ``g`` of scene ``s``, the original's layout).
   The ego decides every 0.5 s (:class:`GroupSampler`): the executed 0.5 s of every agent (the ego's simulated
   motion, the agents' simulated ones) is tokenised (anchored, as the data) and appended to the episode's token
   sequence through each network's key/value cache; the ego's next token is sampled from ``plan`` with top-k 50;
   the controller tracks that token followed by the argmax continuation to 8 s (the ego from ``plan``, the agents
   from ``pred``), decoded and interpolated as :class:`nutruck.planning.planr1.planner.PlanR1Planner` does.  The
   agent set and the map polygons are those of the window's first step (as the original keeps its scene's).
2. **reward** per 0.5 s interval (:func:`planr1_reward`, the original's terms on the simulated rear-axle poses at
   the interval ends, ``plan.yaml``'s weights): ``on_road x no obstacle collision x no agent collision x
   (2 comfort + 5 TTC + 2 speed limit + 1 progress) / 10``; the steps after the first collision or off-road step
   are masked (the original's shifted cumulative product); with :attr:`RLConfig.rollover` also the NRS factor
   from the truck's LTR over the interval.
3. **advantage** (:func:`process_advantages`): the group mean over the valid (sample, step) removed, divided by
   the fixed 0.1, undiscounted reward-to-go.
4. **gradient**: one teacher-forced causal forward of ``plan`` (with grad) and ``pred`` (without) over the
   executed token sequence gives the log-probabilities of the sampled tokens at every decision (equal to the
   ones at decision time: the cache holds the same causal computation); loss ``-mean(exp(logp - logp.detach())
   A) + beta k3-KL(plan || pred)`` over the valid decisions; AdamW.

Differences from the original, by necessity or on purpose (``docs/planr1_closed_loop.md``): the rollout runs in
eval mode (no dropout; the original samples with ``plan`` in train mode), so that the teacher-forced forward
reproduces the decision-time probabilities; the collisions are nuTruck's box-overlap tests (the original tests
the corners of each box inside the other, which misses crossing boxes) against every simulated object, not the
60 of the token sequence; the drivable area is nuTruck's (lanes, drivable areas, intersections).

The original's self-play token rollout on a static map is an option for comparison (``RLConfig.rollout =
"self-play"``, :func:`self_play_rollout`): the same reward (:func:`interval_reward`) on the token poses, the same
advantage, loss and update.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import torch
from torch.nn import functional as F

from ..control import build_controller
from ..datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ..datatypes.placement import log_offset, place_on_log
from ..features import planr1 as features
from ..geometry import box_corners, boxes_overlap, unit
from ..planning.planr1.convert import save_checkpoint
from ..planning.planr1.encode import TRUCK_BOX, build_inputs
from ..planning.planr1.inputs import PlanR1Inputs
from ..planning.planr1.layers import wrap_angle
from ..planning.planr1.model import BackboneCache, PlanR1
from ..planning.planr1.planner import TOKEN_SECONDS, interpolate_plan, load_planr1, observed_inputs
from ..planning.planr1.rollout import sample_top_k_top_p
from ..planning.planr1.tokens import INTERVAL_STEPS, MotionVocabulary, tokenize, transition
from ..scenario.batch import ScenarioBatch, collate, of_types, take_rows
from ..scenario.schema import AGENT_TYPES, STATIC_TYPES, Scenario
from ..sim.engine import Simulation
from .reward import in_drivable


@dataclass(frozen=True)
class RLConfig:
    """Stage 2's settings: the original's ``config/train/plan.yaml`` where it has them."""

    group_size: int = 4            # num_samples
    top_k: int = 50                # rollout_top_k
    beta: float = 0.1              # the k3-KL weight
    scaling_factor: float = 0.1    # the advantage's fixed scale
    lr: float = 4e-6
    weight_decay: float = 1e-4
    decisions: int = 16            # 0.5 s decisions per window (8 s)
    comfort_weight: float = 2.0
    ttc_weight: float = 5.0
    speed_limit_weight: float = 2.0
    progress_weight: float = 1.0
    # the terms' constants (rewards/*.py)
    min_lon_accel: float = -4.05   # m/s^2
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_yaw_accel: float = 1.93  # rad/s^2
    max_abs_yaw_rate: float = 0.95   # rad/s
    ttc_time: float = 0.95           # s: least_min_ttc
    max_overspeed: float = 2.23      # m/s
    progress_threshold: float = 2.0  # m
    rollover: bool = False
    """Multiply the reward by NRS's no-rollover factor ``1 - clip((max |LTR| - s_safe) / (s_max - s_safe), 0, 1)``
    over the interval (off: the paper's Plan-R1)."""
    s_safe: float = 0.5
    s_max: float = 0.9
    max_agents: int = features.MAX_AGENTS_SIM
    controller: str = "ilqr"
    challenge: str = "nonreactive"
    rollout: str = "closed-loop"
    """``closed-loop``: the ego drives the DET through ``controller`` in nuTruck's simulation (the paper's setting);
    ``self-play``: the original's token rollout over the static map (every agent moved by its token, the ego's
    sampled from ``plan``, the others' the argmax of ``pred``; no physics, no controller; no ``rollover``)."""

    def __post_init__(self):
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"unknown rollout {self.rollout!r}; choose one of {', '.join(ROLLOUTS)}")
        if self.rollout == "self-play" and self.rollover:
            raise ValueError("the rollover factor needs the truck's LTR: use the closed-loop rollout")


ROLLOUTS = ("closed-loop", "self-play")


# ---------------------------------------------------------------------------------------------------------
# the rollout's ego policy
# ---------------------------------------------------------------------------------------------------------
def _fork(state: BackboneCache) -> BackboneCache:
    """A copy of a cache that :meth:`Backbone.step` may advance without touching the original (its tensors are
    replaced, never written, by a step)."""
    return replace(state, temporal_kv=list(state.temporal_kv))


class TokenEpisode:
    """One rollout's token sequence (every agent's tokens and poses, one list entry per 0.5 s interval: the history's,
    then each executed one) and the ego's decisions: the sampled token and its decision-time log-probabilities
    under ``plan`` and ``pred`` ``(B,)`` per decision."""

    def __init__(self, inputs: PlanR1Inputs | None = None, agents: features.AgentSamples | None = None):
        self.inputs, self.agents = inputs, agents
        self.sequence: dict[str, list[torch.Tensor]] = {}
        if inputs is not None:
            self.sequence = {k: [getattr(inputs, k)[:, :, t] for t in range(inputs.num_intervals)] for k in SEQUENCE_FIELDS}
        self.sampled: list[torch.Tensor] = []
        self.logp_plan: list[torch.Tensor] = []
        self.logp_pred: list[torch.Tensor] = []

    def decide(self, logits_pred: torch.Tensor, logits_plan: torch.Tensor, top_k: int, generator: torch.Generator | None
               ) -> torch.Tensor:
        """Sample the ego's token ``(B,)`` from ``plan``'s logits ``(B, V)`` with top-k and record it."""
        ego = sample_top_k_top_p(logits_plan, top_k, generator=generator)
        self.sampled.append(ego)
        self.logp_plan.append(F.log_softmax(logits_plan, -1).gather(1, ego[:, None])[:, 0])
        self.logp_pred.append(F.log_softmax(logits_pred, -1).gather(1, ego[:, None])[:, 0])
        return ego

    def executed_inputs(self) -> PlanR1Inputs:
        """The episode's token sequence up to the last decision's interval: ``T = 4 + D - 1`` intervals."""
        d = len(self.sampled)
        cut = self.inputs.num_intervals + d - 1
        seq = {k: torch.stack(v[:cut], 2) for k, v in self.sequence.items()}
        return replace(self.inputs, **seq)


SEQUENCE_FIELDS = ("token", "token_valid", "position", "heading", "pose_valid")


class GroupSampler(TokenEpisode, TrajectoryPlanner):
    """The ego policy of an RL rollout: a new token every ``INTERVAL_STEPS`` steps (0.5 s), sampled from
    ``plan`` with top-k; in between the last plan shifted.  Keeps the episode's token sequence and, per
    decision, the sampled token and its decision-time log-probabilities under ``plan`` and ``pred``."""

    def __init__(self, model: PlanR1, vocab: MotionVocabulary, top_k: int = 50, max_agents: int = features.MAX_AGENTS_SIM,
                 generator: torch.Generator | None = None, decisions: int = 16):
        super().__init__()
        self.model, self.vocab, self.top_k, self.max_agents = model, vocab, top_k, max_agents
        self.generator, self.decisions = generator, decisions
        self.horizon = MIN_HORIZON

    def reset(self, batch: ScenarioBatch) -> None:
        self.polys = features.map_polygons(batch.to("cpu")).to(batch.ego_xy.device)
        TokenEpisode.__init__(self)
        self._plan: torch.Tensor | None = None

    # the executed interval -------------------------------------------------------------------------------
    def _current(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every row's pose now in the scene frame ``(B, N, 2)``, ``(B, N)`` and whether it is seen: the ego's
        rear axle, each agent's simulated box centre (its track slot)."""
        a = self.agents
        rear = obs.ego_xy - obs.rear_axle_to_center[:, None] * unit(obs.ego_heading)
        slot = a.track.clamp(min=0)
        if obs.agent_xy.shape[1]:
            xy = obs.agent_xy.gather(1, slot[..., None].expand(*slot.shape, 2))
            head = obs.agent_heading.gather(1, slot)
            seen = obs.agent_valid.gather(1, slot) & (a.track >= 0)
        else:  # a batch without track slots: the ego alone
            xy, head, seen = rear[:, None].expand(-1, slot.shape[1], 2), obs.ego_heading[:, None].expand_as(slot), slot < 0
        xy = torch.cat([rear[:, None], xy[:, 1:]], 1) - a.center[:, None]
        head = torch.cat([obs.ego_heading[:, None], head[:, 1:]], 1)
        seen = torch.cat([obs.active[:, None], seen[:, 1:]], 1)
        return xy.float(), head.float(), seen

    def _append(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokenise the last 0.5 s (anchored on the reconstructed pose, :func:`tokenize` on its two ends) and
        append it to the sequence; returns the new interval's token, pose and validity."""
        xy, head, seen = self._current(obs)
        s = self.sequence
        B, N = seen.shape
        pos = torch.zeros(B, N, INTERVAL_STEPS + 1, 2, device=xy.device)
        hd = torch.zeros(B, N, INTERVAL_STEPS + 1, device=xy.device)
        vis = torch.zeros(B, N, INTERVAL_STEPS + 1, dtype=torch.bool, device=xy.device)
        pos[:, :, 0], hd[:, :, 0], vis[:, :, 0] = s["position"][-1], s["heading"][-1], s["pose_valid"][-1]
        pos[:, :, -1], hd[:, :, -1], vis[:, :, -1] = xy, head, seen
        tok = tokenize(self.vocab, pos, hd, vis, self.inputs.agent_type)
        valid = tok.valid[..., 0] & self.inputs.agent_valid
        new = dict(token=tok.token[..., 0] * self.inputs.agent_valid, token_valid=tok.token_valid[..., 0] & valid,
                   position=tok.position[..., 0, :], heading=tok.heading[..., 0], pose_valid=valid)
        for k, v in new.items():
            s[k].append(v)
        return new["token"], new["position"], new["heading"], new["pose_valid"]

    # one decision ----------------------------------------------------------------------------------------
    def plan(self, obs: Observation) -> torch.Tensor:
        k = obs.step % INTERVAL_STEPS
        if k and self._plan is not None:
            return self._plan[:, k : k + self.horizon]
        nets = (self.model.pred, self.model.plan)
        if self.inputs is None:
            TokenEpisode.__init__(self, *observed_inputs(obs, self.polys, self.vocab, self.max_agents))
            inp = self.inputs
            self.states, logits = [], []
            for net in nets:
                feat, state = net.backbone(inp, net.map_encoder(inp), cache=True)
                self.states.append(state)
                logits.append(net.decoder_head(feat[:, :, -1]))
        else:
            token, pos, head, valid = self._append(obs)
            logits = [net.decoder_head(net.backbone.step(st, self.inputs, token, pos, head, valid))
                      for net, st in zip(nets, self.states)]
        ego = self.decide(logits[0][:, 0], logits[1][:, 0], self.top_k, self.generator)
        self._plan = self._continuation(obs, nets, logits, ego)
        return self._plan[:, : self.horizon]

    def _continuation(self, obs: Observation, nets, logits: list[torch.Tensor], ego: torch.Tensor) -> torch.Tensor:
        """The plan of this decision: the sampled ego token, then the argmax continuation to 8 s (the ego from
        ``plan``, the agents from ``pred``) on forked caches; ``(B, H + 4, 3)`` box-centre poses."""
        inp, table = self.inputs, self.vocab.table
        states = [_fork(s) for s in self.states]
        pos, head, valid = self.sequence["position"][-1], self.sequence["heading"][-1], self.sequence["pose_valid"][-1]
        out_xy, out_h = [], []
        token = logits[0].argmax(-1)
        token[:, 0] = ego
        for step in range(self.decisions):
            pos, head = transition(pos, head, token, inp.agent_type, table)
            out_xy.append(pos[:, 0])
            out_h.append(head[:, 0])
            if step + 1 < self.decisions:
                lg = [net.decoder_head(net.backbone.step(st, inp, token, pos, head, valid)) for net, st in zip(nets, states)]
                token = lg[0].argmax(-1)
                token[:, 0] = lg[1][:, 0].argmax(-1)
        f = dict(dtype=obs.ego_xy.dtype, device=obs.ego_xy.device)
        xy = torch.stack(out_xy, 1).to(**f) + self.agents.center.to(**f)[:, None]
        rac = obs.rear_axle_to_center
        now = obs.ego_xy - rac[:, None] * unit(obs.ego_heading)
        return interpolate_plan(now, obs.ego_heading, xy, torch.stack(out_h, 1).to(**f), rac, self.horizon + INTERVAL_STEPS - 1)


def teacher_forced_logps(model: PlanR1, inputs: PlanR1Inputs, sampled: torch.Tensor, history: int
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-probabilities ``(B, D)`` of the ego's sampled tokens ``sampled`` ``(B, D)`` under ``plan`` (with grad)
    and ``pred`` (without), from one causal forward over the executed sequence ``inputs``: decision ``d`` reads
    the logits of interval ``history - 1 + d``."""
    d = sampled.shape[1]
    sl = slice(history - 1, history - 1 + d)
    def logp(net):  # the head on the ego's decision rows only
        return F.log_softmax(net.decoder_head(net.features(inputs)[:, 0, sl]), -1).gather(-1, sampled[..., None])[..., 0]

    plan = logp(model.plan)
    with torch.no_grad():
        pred = logp(model.pred)
    return plan, pred


# ---------------------------------------------------------------------------------------------------------
# the reward
# ---------------------------------------------------------------------------------------------------------
def _any_overlap(ego: torch.Tensor, others: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``(B, D)`` the ego's box ``(B, D, 4, 2)`` overlaps one of ``others`` ``(B, A, D, 4, 2)`` where ``ok``
    ``(B, A, D)``."""
    hit = boxes_overlap(ego[:, None], others) & ok
    return hit.any(1)


def _nearest_lane(pos: torch.Tensor, yaw: torch.Tensor, inputs: PlanR1Inputs, on_route: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pose ``(B, D, 2)`` (scene frame) the lane segment the original's speed-limit term picks (nearest by
    distance + 5 x heading difference; ``on_route`` False) or its progress term picks (route lanes only, by
    ``10 |lateral| + |longitudinal|`` with segments the pose is past the start of pushed back by 1000):
    returns the segment's flat index into ``(M * S)`` and whether one exists ``(B, D)``."""
    B, M, S = inputs.segment_valid.shape
    ok = inputs.segment_valid & inputs.polygon_valid[..., None] & (inputs.polygon_type == 0)[..., None]
    if on_route:
        ok = ok & inputs.polygon_on_route[..., None]
    sp = inputs.segment_position.reshape(B, 1, M * S, 2)
    sh = inputs.segment_heading.reshape(B, 1, M * S)
    ok = ok.reshape(B, 1, M * S)
    d = pos[:, :, None] - sp
    if on_route:
        c, s = torch.cos(sh), torch.sin(sh)
        lon, lat = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
        score = lat.abs() * 10 + lon.abs() + 1000.0 * (lon > 0)
    else:
        score = torch.linalg.vector_norm(d, dim=-1) + 5 * wrap_angle(yaw[:, :, None] - sh).abs()
    score = torch.where(ok, score, torch.inf)
    best = score.argmin(-1)
    return best, torch.isfinite(score.gather(-1, best[..., None])[..., 0])


def _route_progress(pos: torch.Tensor, pos_pre: torch.Tensor, yaw: torch.Tensor, inputs: PlanR1Inputs) -> torch.Tensor:
    """``(B,)`` the original's progress: per step the longitudinal advance in the frame of the route segment
    picked for the step's end, summed over the steps."""
    B, M, S = inputs.segment_valid.shape
    best, ok = _nearest_lane(pos, yaw, inputs, on_route=True)
    sp = inputs.segment_position.reshape(B, M * S, 2).gather(1, best.reshape(B, -1, 1).expand(-1, -1, 2)).view_as(pos)
    sh = inputs.segment_heading.reshape(B, M * S).gather(1, best.reshape(B, -1)).view_as(best)
    u = torch.stack([torch.cos(sh), torch.sin(sh)], -1)
    adv = ((pos - sp) * u).sum(-1) - ((pos_pre - sp) * u).sum(-1)
    return torch.where(ok, adv, 0.0).sum(-1)


@dataclass
class IntervalStates:
    """What the reward reads of a rollout of ``D`` decisions, at the ends of the 0.5 s intervals (batch frame, m,
    rad).  Ego samples ``(B, D + 2)``: index 0 is 0.5 s before the first decision, 1 the decision's sample, ``1 + d``
    the end of interval ``d``; agent samples ``(B, A, D + 1)``: index 0 the first decision's sample, ``d`` the end
    of interval ``d`` (each box moved forward of its last 0.5 s at constant velocity for the TTC)."""

    ego_xy: torch.Tensor           # (B, D + 2, 2) box centre
    ego_heading: torch.Tensor      # (B, D + 2)
    step_ok: torch.Tensor          # (B, D) the interval was run to its end
    rear_axle_to_center: torch.Tensor  # (B,)
    ego_length: torch.Tensor       # (B,)
    ego_width: torch.Tensor        # (B,)
    agent_xy: torch.Tensor         # (B, A, D + 1, 2) box centre
    agent_heading: torch.Tensor    # (B, A, D + 1)
    agent_size: torch.Tensor       # (B, A, D + 1, 2) length, width
    agent_ok: torch.Tensor         # (B, A, D + 1) seen
    moving: torch.Tensor           # (B, A) a vehicle, pedestrian or bicycle (else a static object)
    expert_xy: torch.Tensor        # (B, D + 1, 2) the recorded ego's box centre (placed as the simulated ego) at samples 0..D
    expert_heading: torch.Tensor   # (B, D + 1)
    ltr: torch.Tensor | None = None  # (B, D) max |LTR| over each interval (the rollover option)


def simulated_states(sim: Simulation, decisions: int, with_ltr: bool = False) -> IntervalStates:
    """The reward's states from a closed-loop run of ``decisions`` 0.5 s decisions: the simulated ego and the
    simulated (or replayed) objects of the tracks; ``with_ltr``: the truck's max |LTR| per interval too."""
    D, K, B = decisions, sim.K, sim.B
    f = dict(dtype=torch.float32, device=sim.device)
    samples = torch.arange(-1, D + 1, device=sim.device) * INTERVAL_STEPS           # interval ends -0.5 s .. D * 0.5 s
    idx = (K + samples).clamp(max=sim.ego_xy.shape[1] - 1)
    ran = samples[2:] <= sim.steps[:, None]
    step_ok = sim.sample_valid[:, samples[2:].clamp(max=sim.N)] & ran & ~sim.failed[:, None]
    tr = sim.tracks
    aj = K + samples[1:]
    ex = sim.expert
    j = (sim.batch.sim_start[:, None] + samples[None, 1:]).clamp(max=ex["xy"].shape[1] - 1)
    ltr = None
    if with_ltr:
        S = sim.S
        ltr = sim.ltr.view(B, sim.N, S)[:, : D * INTERVAL_STEPS].reshape(B, D, INTERVAL_STEPS * S).abs().amax(-1).to(**f)
    return IntervalStates(
        ego_xy=sim.ego_xy[:, idx].to(**f), ego_heading=sim.ego_heading[:, idx].to(**f), step_ok=step_ok,
        rear_axle_to_center=sim.rear_axle_to_center.to(**f), ego_length=sim.ego_size[:, 0].to(**f),
        ego_width=sim.ego_size[:, 1].to(**f), agent_xy=tr.xy[:, :, aj].to(**f), agent_heading=tr.heading[:, :, aj].to(**f),
        agent_size=tr.size[:, :, aj, :2].to(**f), agent_ok=tr.valid[:, :, aj], moving=of_types(tr.type, AGENT_TYPES),
        expert_xy=ex["xy"].gather(1, j[..., None].expand(-1, -1, 2)).to(**f), expert_heading=ex["heading"].gather(1, j).to(**f),
        ltr=ltr)


def planr1_reward(sim: Simulation, sampler: GroupSampler, config: RLConfig) -> dict[str, torch.Tensor]:
    """The original's reward per 0.5 s interval of a closed-loop run (:func:`interval_reward` on
    :func:`simulated_states`)."""
    states = simulated_states(sim, len(sampler.sampled), with_ltr=config.rollover)
    return interval_reward(states, sim.batch, sampler.inputs, sampler.agents.center, config)


def interval_reward(st: IntervalStates, batch: ScenarioBatch, inputs: PlanR1Inputs, centre: torch.Tensor,
                    config: RLConfig) -> dict[str, torch.Tensor]:
    """The original's reward per 0.5 s interval: ``(B, D)`` ``reward``, ``done`` (a collision or off-road at the
    interval's end), ``valid`` (the original's mask: up to and including the first done step, and only intervals
    that were run) and every term.  ``batch``: the scenarios (the drivable area); ``inputs``, ``centre``
    ``(B, 2)``: the token sequence's lanes and its frame's origin (speed limit and progress)."""
    c = config
    B, D = st.step_ok.shape
    f = dict(dtype=torch.float32, device=st.ego_xy.device)
    xy, h, rac = st.ego_xy, st.ego_heading, st.rear_axle_to_center
    length, width = st.ego_length, st.ego_width
    rear = xy - rac[:, None, None] * unit(h)                                          # (B, D + 2, 2)
    step_ok = st.step_ok
    # boxes at the interval ends
    ego_box = box_corners(xy[:, 2:], h[:, 2:], length[:, None], width[:, None])          # (B, D, 4, 2)
    a_xy, a_h, a_size, a_ok = st.agent_xy[:, :, 1:], st.agent_heading[:, :, 1:], st.agent_size[:, :, 1:], st.agent_ok[:, :, 1:]
    a_box = box_corners(a_xy, a_h, a_size[..., 0], a_size[..., 1])                       # (B, A, D, 4, 2)
    moving = st.moving[..., None] & a_ok
    static = ~st.moving[..., None] & a_ok
    agent_hit = _any_overlap(ego_box, a_box, moving)
    obstacle_hit = _any_overlap(ego_box, a_box, static)
    on_road = in_drivable(batch, ego_box.reshape(B, D * 4, 2).to(batch.ego_xy.dtype)).view(B, D, 4).all(-1)
    # comfort on 0.5 s differences of the rear axle (the original's finite differences)
    vel = rear.diff(dim=1) / TOKEN_SECONDS                                              # (B, D + 1, 2)
    acc = vel.diff(dim=1) / TOKEN_SECONDS                                               # (B, D, 2)
    yaw_rate = wrap_angle(h.diff(dim=1)) / TOKEN_SECONDS
    yaw_acc = yaw_rate.diff(dim=1) / TOKEN_SECONDS
    hd = h[:, 2:]
    lon = torch.cos(hd) * acc[..., 0] + torch.sin(hd) * acc[..., 1]
    lat = -torch.sin(hd) * acc[..., 0] + torch.cos(hd) * acc[..., 1]
    comfort = ((lon > c.min_lon_accel) & (lon < c.max_lon_accel) & (lat.abs() < c.max_abs_lat_accel)
               & (yaw_acc.abs() < c.max_abs_yaw_accel) & (yaw_rate[:, 1:].abs() < c.max_abs_yaw_rate)).float()
    # TTC: every box moved 0.95 s ahead at its last 0.5 s velocity (rear axle for the ego, box centre for agents)
    ego_v = vel[:, 1:]
    ego_ttc = box_corners(xy[:, 2:] + ego_v * c.ttc_time, hd, length[:, None], width[:, None])
    a_prev, a_prev_ok = st.agent_xy[:, :, :-1], st.agent_ok[:, :, :-1]
    a_v = torch.where(a_prev_ok[..., None], (a_xy - a_prev) / TOKEN_SECONDS, 0.0)
    a_ttc = box_corners(a_xy + a_v * c.ttc_time, a_h, a_size[..., 0], a_size[..., 1])
    ttc = (~_any_overlap(ego_ttc, a_ttc, moving)).float()
    # speed limit and progress: per window, on the token sequence's lanes (its frame)
    centre = centre.to(**f)
    pos = rear[:, 2:] - centre[:, None]
    speed = torch.linalg.vector_norm(vel[:, 1:], dim=-1)
    best, has = _nearest_lane(pos, hd, inputs, on_route=False)
    lane = best // inputs.num_segments
    limit = inputs.polygon_speed_limit.gather(1, lane)
    limit_ok = inputs.polygon_speed_limit_valid.gather(1, lane) & has
    over = (speed - limit).clamp(min=0) * limit_ok * TOKEN_SECONDS * step_ok
    n = step_ok.sum(-1).clamp(min=1)
    speed_limit = (1 - over.sum(-1) / (c.max_overspeed * n * TOKEN_SECONDS)).clamp(min=0)
    progress = _route_progress(pos, rear[:, 1:-1] - centre[:, None], hd, inputs)
    eh = st.expert_heading
    erear = st.expert_xy - rac[:, None, None] * unit(eh) - centre[:, None]
    expert_progress = _route_progress(erear[:, 1:], erear[:, :-1], eh[:, 1:], inputs)
    t = c.progress_threshold
    progress_r = (progress.clamp(min=t) / expert_progress.clamp(min=t)).clamp(max=1.0)
    weights = c.comfort_weight + c.ttc_weight + c.speed_limit_weight + c.progress_weight
    reward = on_road.float() * (~obstacle_hit).float() * (~agent_hit).float() * (
        c.comfort_weight * comfort + c.ttc_weight * ttc + c.speed_limit_weight * speed_limit[:, None]
        + c.progress_weight * progress_r[:, None]) / weights
    out = dict(comfort=comfort, ttc=ttc, speed_limit=speed_limit, progress=progress_r, on_road=on_road.float(),
               agent_collision=agent_hit.float(), obstacle_collision=obstacle_hit.float())
    if c.rollover:
        if st.ltr is None:
            raise ValueError("the rollover factor needs the truck's LTR: a closed-loop rollout")
        nrs = 1 - ((st.ltr - c.s_safe) / (c.s_max - c.s_safe)).clamp(0, 1)
        reward = reward * nrs
        out["nrs"] = nrs
    done = agent_hit | obstacle_hit | ~on_road
    valid = (~done).float().cumprod(1).bool()
    valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=f["device"]), valid[:, :-1]], 1) & step_ok
    return dict(reward=reward, done=done, valid=valid, **out)


def process_advantages(reward: torch.Tensor, valid: torch.Tensor, group_size: int, scaling_factor: float) -> torch.Tensor:
    """The original's ``compute_ae_process_supervision``: rows group-major ``(G * S, D)``; per scene the mean of
    the reward over its valid (sample, step) removed, divided by ``scaling_factor``, zero where not valid, then
    the undiscounted reward-to-go along the valid steps."""
    B, D = reward.shape
    r = (reward * valid).view(group_size, -1, D)
    v = valid.view(group_size, -1, D)
    mean = r.sum((0, 2)) / v.sum((0, 2)).clamp(min=1)
    norm = ((r - mean[None, :, None]) / scaling_factor).reshape(B, D)
    norm = torch.where(valid, norm, 0.0)
    adv = torch.zeros_like(norm)
    nxt = torch.zeros(B, device=reward.device, dtype=reward.dtype)
    for t in reversed(range(D)):
        keep = valid[:, t + 1].to(norm.dtype) if t + 1 < D else torch.zeros_like(nxt)
        nxt = norm[:, t] + nxt * keep
        adv[:, t] = nxt
    return adv


def rl_loss(logp_plan: torch.Tensor, logp_pred: torch.Tensor, advantages: torch.Tensor, valid: torch.Tensor,
            beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loss, policy loss, kl)``: REINFORCE ``-mean(exp(logp - logp.detach()) A)`` and the k3 estimate of
    KL(plan || pred), ``exp(q - p) - (q - p) - 1`` with ``q`` pred's and ``p`` plan's log-probability, both over
    the valid decisions."""
    m = valid.to(logp_plan.dtype)
    n = m.sum().clamp(min=1)
    ratio = (logp_plan - logp_plan.detach()).exp()
    policy = -(ratio * advantages * m).sum() / n
    diff = logp_pred - logp_plan
    kl = ((diff.exp() - diff - 1) * m).sum() / n
    return policy + beta * kl, policy, kl


# ---------------------------------------------------------------------------------------------------------
# one update, and the training loop
# ---------------------------------------------------------------------------------------------------------
def group_batch(scenes: ScenarioBatch, group_size: int, decisions: int) -> ScenarioBatch:
    """``G`` copies of every scene, group-major (row ``g * S + s``), each window cut to ``decisions`` x 0.5 s."""
    S = scenes.batch_size
    rows = torch.arange(S).repeat(group_size)
    b = take_rows(scenes, rows)
    return replace(b, sim_steps=b.sim_steps.clamp(max=decisions * INTERVAL_STEPS))


@dataclass
class Rollout:
    """What one group rollout leaves for the gradient (``sim``: the closed loop's simulation; None for self-play)."""

    sim: Simulation | None
    sampler: TokenEpisode
    reward: dict[str, torch.Tensor]
    advantages: torch.Tensor
    seconds: float
    scenario_steps: int


def closed_loop_rollout(model: PlanR1, vocab: MotionVocabulary, scenes: ScenarioBatch, config: RLConfig,
                        generator: torch.Generator | None = None) -> Rollout:
    """The group rollout of ``scenes`` (one row per scene; :func:`group_batch` copies them) in the simulation,
    its rewards and advantages (no gradient)."""
    batch = group_batch(scenes, config.group_size, config.decisions)
    sampler = GroupSampler(model, vocab, config.top_k, config.max_agents, generator, config.decisions)
    t0 = time.perf_counter()
    model.eval()
    with torch.no_grad():
        sim = Simulation(batch, sampler, build_controller(config.controller), challenge=config.challenge)
        while not sim.done:
            sim.step()
        reward = planr1_reward(sim, sampler, config)
    adv = process_advantages(reward["reward"], reward["valid"], config.group_size, config.scaling_factor)
    steps = int(sim.steps.clamp(max=sim.N).sum())
    return Rollout(sim, sampler, reward, adv, time.perf_counter() - t0, steps)


def self_play_rollout(model: PlanR1, vocab: MotionVocabulary, scenes: ScenarioBatch, config: RLConfig,
                      generator: torch.Generator | None = None) -> Rollout:
    """The original's rollout (``model/PlanR1.py``'s ``rollout``): from each window's 2 s of recorded history (the
    training features: the ego and its 20 nearest agents, the ego placed as the truck), ``config.decisions``
    steps of 0.5 s in which every agent moves by its token (:func:`~nutruck.planning.planr1.tokens.transition`),
    the ego's sampled from ``plan`` with top-k, the others' the argmax of ``pred``; the map static.  The reward's
    states are the token poses (the ego's box from its rear axle, the agents' boxes, the recorded static objects
    of the window's first sample); no gradient."""
    batch = group_batch(scenes, config.group_size, config.decisions)
    D = config.decisions
    t0 = time.perf_counter()
    model.eval()
    with torch.no_grad():
        inputs, agents = build_inputs(batch, batch.sim_start, vocab, future=0)
        episode = TokenEpisode(inputs, agents)
        nets = (model.pred, model.plan)
        states, logits = [], []
        for net in nets:
            feat, state = net.backbone(inputs, net.map_encoder(inputs), cache=True)
            states.append(state)
            logits.append(net.decoder_head(feat[:, :, -1]))
        pos, head, valid = inputs.position[:, :, -1], inputs.heading[:, :, -1], inputs.pose_valid[:, :, -1]
        poses = [(inputs.position[:, :, -2], inputs.heading[:, :, -2]), (pos, head)]
        for d in range(D):
            token = logits[0].argmax(-1)
            token[:, 0] = episode.decide(logits[0][:, 0], logits[1][:, 0], config.top_k, generator)
            token = token * inputs.agent_valid
            pos, head = transition(pos, head, token, inputs.agent_type, vocab.table)
            poses.append((pos, head))
            for k, v in zip(SEQUENCE_FIELDS, (token, valid, pos, head, valid)):
                episode.sequence[k].append(v)
            if d + 1 < D:
                logits = [net.decoder_head(net.backbone.step(st, inputs, token, pos, head, valid)) for net, st in zip(nets, states)]
        reward = interval_reward(_token_states(batch, inputs, agents, poses), batch, inputs, agents.center, config)
    adv = process_advantages(reward["reward"], reward["valid"], config.group_size, config.scaling_factor)
    return Rollout(None, episode, reward, adv, time.perf_counter() - t0, batch.batch_size * D * INTERVAL_STEPS)


def _token_states(batch: ScenarioBatch, inputs: PlanR1Inputs, agents: features.AgentSamples,
                  poses: list[tuple[torch.Tensor, torch.Tensor]]) -> IntervalStates:
    """The reward's states of a self-play rollout: ``poses``, the token sequence's poses ``(B, N, 2)``, ``(B, N)``
    (its frame) at -0.5 s, now and the end of every interval; the recorded static objects of now."""
    f = dict(dtype=torch.float32, device=batch.ego_xy.device)
    B = batch.batch_size
    D = len(poses) - 2
    centre = agents.center.to(**f)
    xy = torch.stack([p for p, _ in poses], 2) + centre[:, None, None]                  # (B, N, D + 2, 2)
    h = torch.stack([q for _, q in poses], 2)
    box = inputs.agent_box.to(**f)                                                       # front, rear, left, right
    rac = (box[:, 0, 0] - box[:, 0, 1]) / 2                                              # the ego's rear axle to its centre
    ego_xy = xy[:, 0] + rac[:, None, None] * unit(h[:, 0])
    # the agents of the sequence, then the recorded static objects (standing still)
    ok = (inputs.agent_valid & inputs.pose_valid[:, :, -1])[:, 1:]
    size = torch.stack([box[:, 1:, 0] + box[:, 1:, 1], box[:, 1:, 2] + box[:, 1:, 3]], -1)  # (B, N - 1, 2)
    b = torch.arange(B, device=f["device"])
    j = batch.sim_start
    static = of_types(batch.agent_type, STATIC_TYPES) & batch.agent_valid[b, :, j]
    s_xy, s_h, s_size = batch.agent_xy[b, :, j].to(**f), batch.agent_heading[b, :, j].to(**f), batch.agent_size[b, :, j, :2].to(**f)
    S = s_xy.shape[1]
    agent_xy = torch.cat([xy[:, 1:, 1:], s_xy[:, :, None].expand(B, S, D + 1, 2)], 1)
    agent_h = torch.cat([h[:, 1:, 1:], s_h[:, :, None].expand(B, S, D + 1)], 1)
    agent_size = torch.cat([size, s_size], 1)[:, :, None].expand(-1, -1, D + 1, 2)
    agent_ok = torch.cat([ok, static], 1)[:, :, None].expand(-1, -1, D + 1)
    moving = torch.cat([ok, torch.zeros_like(static)], 1)
    expert = place_on_log(batch, log_offset(batch, "det", TRUCK_BOX[2]))
    je = (j[:, None] + torch.arange(D + 1, device=f["device"]) * INTERVAL_STEPS).clamp(max=expert["xy"].shape[1] - 1)
    return IntervalStates(
        ego_xy=ego_xy, ego_heading=h[:, 0], step_ok=torch.ones(B, D, dtype=torch.bool, device=f["device"]),
        rear_axle_to_center=rac, ego_length=box[:, 0, 0] + box[:, 0, 1], ego_width=box[:, 0, 2] + box[:, 0, 3],
        agent_xy=agent_xy, agent_heading=agent_h, agent_size=agent_size, agent_ok=agent_ok, moving=moving,
        expert_xy=expert["xy"].gather(1, je[..., None].expand(-1, -1, 2)).to(**f), expert_heading=expert["heading"].gather(1, je).to(**f))


ROLLOUT_FUNCTIONS = {"closed-loop": closed_loop_rollout, "self-play": self_play_rollout}


def rl_update(model: PlanR1, vocab: MotionVocabulary, scenes: ScenarioBatch, optimizer: torch.optim.Optimizer,
              config: RLConfig, generator: torch.Generator | None = None) -> dict[str, float]:
    """One update: the rollout, the teacher-forced log-probabilities, the loss and an optimizer step; returns
    the logged numbers (losses, rewards, times)."""
    ro = ROLLOUT_FUNCTIONS[config.rollout](model, vocab, scenes, config, generator)
    t0 = time.perf_counter()
    s = ro.sampler
    sampled = torch.stack(s.sampled, 1)
    valid = ro.reward["valid"]
    plan_lp, pred_lp = teacher_forced_logps(model, s.executed_inputs(), sampled, s.inputs.num_intervals)
    loss, policy, kl = rl_loss(plan_lp, pred_lp, ro.advantages, valid, config.beta)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    r = ro.reward["reward"]
    m = valid.float()
    return dict(loss=float(loss.detach()), policy_loss=float(policy.detach()), kl=float(kl.detach()),
                reward=float((r * m).sum() / m.sum().clamp(min=1)), reward_all=float(r.mean()),
                valid_fraction=float(m.mean()), rollout_s=ro.seconds, update_s=time.perf_counter() - t0,
                scenario_steps=ro.scenario_steps)


def make_optimizer(model: PlanR1, config: RLConfig) -> torch.optim.Optimizer:
    """AdamW on ``plan`` (``pred`` frozen), weight decay on the linear layers' weights only (the original's
    ``configure_optimizers``)."""
    decay, no_decay = [], []
    for module in model.plan.modules():
        for name, p in module.named_parameters(recurse=False):
            (decay if name == "weight" and isinstance(module, torch.nn.Linear) else no_decay).append(p)
    for p in model.pred.parameters():
        p.requires_grad_(False)
    return torch.optim.AdamW([{"params": decay, "weight_decay": config.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=config.lr)


def train_planr1_rl(scenarios: list[Scenario], model: PlanR1 | str | Path, vocab: MotionVocabulary | None = None,
                    out_dir: str | Path = "runs/planr1_rl", updates: int = 100, scenes_per_update: int = 4,
                    config: RLConfig = RLConfig(), seed: int = 0, resume: bool = True, checkpoint_every: int = 10,
                    tensorboard: bool = True, init_plan_from_pred: bool = True, device: str = "cpu",
                    progress: Callable[[str], None] | None = print) -> PlanR1:
    """Stage 2: ``updates`` closed-loop RL updates of ``plan`` on windows of ``scenarios`` (``scenes_per_update``
    scenes x ``config.group_size`` copies each).  ``model``: a :class:`PlanR1` or a file
    (:func:`~nutruck.planning.planr1.planner.load_planr1`: stage 1's model, nuTruck's or the original's checkpoint;
    its vocabulary is used when ``vocab`` is None).  ``init_plan_from_pred``: copy ``pred`` into ``plan`` first
    (the original's ``on_train_start``; not on resume).

    Writes ``out_dir/last.pt`` (model, optimizer, step, RNG states: :func:`train_planr1_rl` with ``resume`` picks
    up from it), ``out_dir/update_XXXXX.pt`` every ``checkpoint_every`` updates, ``out_dir/log.jsonl`` (one line
    per update) and, with ``tensorboard``, TensorBoard scalars in ``out_dir/tb``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not isinstance(model, PlanR1):
        model, blob = load_planr1(model, device)
        if vocab is None and "vocabulary" in blob:
            vocab = MotionVocabulary.from_dict(blob["vocabulary"])
    if vocab is None:
        raise ValueError("train_planr1_rl needs the vocabulary (the checkpoint holds none)")
    model = model.to(device)
    vocab = vocab.to(device)
    last = out / "last.pt"
    start = 0
    gen = torch.Generator(device="cpu").manual_seed(seed)
    optimizer = make_optimizer(model, config)
    if resume and last.is_file():
        model2, blob = load_planr1(last, device)
        model.load_state_dict(model2.state_dict())
        optimizer = make_optimizer(model, config)
        optimizer.load_state_dict(blob["optimizer"])
        start = int(blob["update"])
        gen.set_state(blob["generator"])
        torch.set_rng_state(blob["torch_rng"])
    elif init_plan_from_pred:
        model.init_plan_from_pred()
        torch.manual_seed(seed)
    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
    pool = collate(scenarios, device=device)
    n = pool.batch_size
    log = (out / "log.jsonl").open("a")
    for update in range(start, updates):
        rows = torch.randperm(n, generator=gen)[: min(scenes_per_update, n)]
        scenes = take_rows(pool, rows.to(pool.num_steps.device))
        t0 = time.perf_counter()
        c0 = time.process_time()
        stats = rl_update(model, vocab, scenes, optimizer, config, gen)
        stats.update(update=update + 1, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0,
                     scenario_steps_per_s=stats["scenario_steps"] / max(stats["rollout_s"], 1e-9))
        log.write(json.dumps(stats) + "\n")
        log.flush()
        if writer is not None:
            for k, v in stats.items():
                if k != "update":
                    writer.add_scalar(f"rl/{k}", v, update + 1)
        if progress is not None:
            progress(f"update {update + 1}/{updates}  loss {stats['loss']:+.4f}  policy {stats['policy_loss']:+.4f}  "
                     f"kl {stats['kl']:.5f}  reward {stats['reward']:.3f}  {stats['scenario_steps_per_s']:.1f} scenario-steps/s  "
                     f"update {stats['wall_s']:.1f} s")
        done = update + 1
        extra = dict(update=done, optimizer=optimizer.state_dict(), generator=gen.get_state(), torch_rng=torch.get_rng_state(),
                     rl_config=asdict(config), seed=seed)
        save_checkpoint(model, last, vocabulary=vocab.as_dict(), extra=extra)
        if done % checkpoint_every == 0 or done == updates:
            save_checkpoint(model, out / f"update_{done:05d}.pt", vocabulary=vocab.as_dict(), extra=dict(update=done, rl_config=asdict(config)))
    log.close()
    if writer is not None:
        writer.close()
    return model


__all__ = ["ROLLOUTS", "GroupSampler", "IntervalStates", "RLConfig", "TokenEpisode", "closed_loop_rollout", "group_batch",
           "interval_reward", "make_optimizer", "planr1_reward", "process_advantages", "rl_loss", "rl_update",
           "self_play_rollout", "simulated_states", "teacher_forced_logps", "train_planr1_rl"]


