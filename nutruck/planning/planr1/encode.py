"""From a :class:`~nutruck.scenario.batch.ScenarioBatch` at one time index to :class:`~.inputs.PlanR1Inputs`: the
features of :mod:`nutruck.features.planr1` (the original's ``get_features``) tokenised as the original's data
transform does (:mod:`.tokens`: the current-interval back-fill, then the anchored tokens of every 0.5 s interval).

Training windows (``future = 80``) give 20 intervals (4 of history, then 16 of future, the targets); a planner
step (``future = 0``) gives the 4 history intervals a rollout starts from.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ...datatypes.placement import log_offset, place_on_log
from ...features import planr1 as features
from ...scenario.batch import ScenarioBatch
from ...vehicle.params import DETParams
from .inputs import PlanR1Inputs
from .tokens import MotionVocabulary, Tokenized, backfill_current, tokenize

_TRUCK = DETParams()
TRUCK_BOX = (_TRUCK.length, _TRUCK.width, _TRUCK.rear_axle_to_center)
"""The truck's length, width (m) and the distance from its rear axle (the reference point) forward to its box
centre (``nutruck/vehicle/det_params.yaml``): the ego box Plan-R1 plans with."""


def tokenize_agents(vocab: MotionVocabulary, agents: features.AgentSamples) -> Tokenized:
    """The tokens of the agent samples (back-filled at the current sample first, as the original)."""
    pos, head, vis = backfill_current(agents.position, agents.heading, agents.velocity, agents.visible, features.HISTORY_STEPS)
    return tokenize(vocab, pos, head, vis, agents.type)


def pack(agents: features.AgentSamples, tok: Tokenized, polys: features.Polygons) -> PlanR1Inputs:
    """The network's input batch from the features and their tokens."""
    valid = agents.valid
    return PlanR1Inputs(
        agent_valid=valid, agent_box=agents.box.float(), agent_type=agents.type.long(), agent_identity=agents.identity.long(),
        token=tok.token * valid[..., None], token_valid=tok.token_valid & valid[..., None], position=tok.position.float(),
        heading=tok.heading.float(), pose_valid=tok.valid & valid[..., None],
        polygon_valid=polys.valid, polygon_position=polys.position.float(), polygon_heading=polys.heading.float(),
        polygon_heading_valid=polys.heading_valid, polygon_type=polys.type.long(), polygon_speed_limit=polys.speed_limit.float(),
        polygon_speed_limit_valid=polys.speed_limit_valid, polygon_traffic_light=polys.traffic_light.long(),
        polygon_on_route=polys.on_route, segment_valid=polys.seg_valid, segment_position=polys.seg_position.float(),
        segment_heading=polys.seg_heading.float(), segment_length=polys.seg_length.float(),
        polygon_left=polys.left, polygon_right=polys.right, polygon_incoming=polys.incoming, polygon_outgoing=polys.outgoing,
    )


def build_inputs(batch: ScenarioBatch, index: torch.Tensor, vocab: MotionVocabulary, polys: features.MapPolygons | None = None,
                 ego_box: tuple[float, float, float] = TRUCK_BOX, max_agents: int = features.MAX_AGENTS,
                 future: int = features.FUTURE_STEPS, simulation: bool = False,
                 placement: str | None = "det") -> tuple[PlanR1Inputs, features.AgentSamples]:
    """Plan-R1's inputs for every scenario of ``batch`` at log index ``index`` ``(B,)`` long, and the agent
    samples they come from (their recorded poses at 10 Hz: the targets of open-loop metrics).  ``polys``:
    :func:`~nutruck.features.planr1.map_polygons` of the batch (built here when None; pass it to reuse it over
    steps); ``ego_box``: length, width, rear axle to centre (m) of the ego; ``simulation``: the original's
    simulation query (a 120 m square) instead of the training one; ``placement``: the recorded ego is first moved
    where the engine places the simulated ego on it (:mod:`nutruck.datatypes.placement`: ``"det"``, the truck's box
    centre on the recorded rear axle; ``"car"``, the rear axles together, ``ego_box``'s last entry being the car's),
    so that training sees the ego box where the closed loop puts it; ``None`` keeps the recorded box centre."""
    polys = features.map_polygons(batch) if polys is None else polys
    if placement is not None:
        placed = place_on_log(batch, log_offset(batch, placement, ego_box[2]))
        batch = replace(batch, ego_xy=placed["xy"], ego_heading=placed["heading"], ego_vel=placed["vel"])
    agents = features.agents_at(batch, index, *ego_box, max_agents=max_agents, future=future)
    tok = tokenize_agents(vocab, agents)
    return pack(agents, tok, features.select_polygons(batch, polys, index, agents, simulation=simulation)).validate(), agents
