"""``no_ego_at_fault_collisions``: nuPlan's collision types, fault rules and per-class scores.

Each track counts once, at the first sample its box overlaps the ego's (nuPlan ``find_new_collisions``).
Collision type at that sample (stopped threshold ``config.stopped_speed_threshold``, 0.05 m/s):
ego stopped -> STOPPED_EGO; track static or stopped -> STOPPED_TRACK; track centre more than 150 deg from
the heading seen from the rear axle -> ACTIVE_REAR; ego front bumper (FL -> FR) touches the track box ->
ACTIVE_FRONT; else ACTIVE_LATERAL.  At fault: ACTIVE_FRONT, STOPPED_TRACK, or ACTIVE_LATERAL while the
ego is not in one common / connected lane.  Score: 1 without at-fault collisions, else the product over
the classes VRU / vehicle / object of ``max(0, 1 - n / (threshold + 1))`` (thresholds 0 / 0 / 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import torch

from .. import _kernels
from ..geometry import box_corners, boxes_overlap, segment_box_overlap
from ..scenario.batch import of_types
from ..scenario.schema import AGENT_TYPES, STATIC_TYPES, ObjectType
from . import _box_kernels
from .config import MetricConfig
from .frame import MetricFrame


class CollisionType(IntEnum):
    """nuPlan ``CollisionType``."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


VRU_TYPES = (ObjectType.PEDESTRIAN, ObjectType.BICYCLE)
VEHICLE_TYPES = (ObjectType.VEHICLE,)


def relative_angle(origin: torch.Tensor, heading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """nuPlan ``get_agent_relative_angle``: angle (rad) between the heading and the direction to ``target``."""
    v = target - origin
    n = torch.linalg.norm(v, dim=-1).clamp_min(1e-12)
    dot = (heading.cos() * v[..., 0] + heading.sin() * v[..., 1]) / n
    return torch.arccos(dot.clamp(-1.0, 1.0))


class Rows:
    """Gathers at index tuples ``(b, k)`` or ``(b, a, k)`` ``(n,)`` each: ``take(t)`` is ``t[b, a, k]`` for ``t``
    with those leading dims, done as one 1-D gather on ``t``'s storage (no copy of strided history
    tensors, no multi-index kernel); storage offsets are cached per stride pattern."""

    def __init__(self, *idx: torch.Tensor):
        self.idx = idx
        self._off: dict[tuple[int, ...], torch.Tensor] = {}

    def take(self, t: torch.Tensor) -> torch.Tensor:
        lead = len(self.idx)
        strides = t.stride()[:lead]
        off = self._off.get(strides)
        if off is None:
            off = self.idx[0] * strides[0]
            for i, st in zip(self.idx[1:], strides[1:]):
                off = off + i * st
            self._off[strides] = off
        span = 1 + sum((s - 1) * st for s, st in zip(t.shape[:lead], strides))
        return t.as_strided((span, *t.shape[lead:]), (1, *t.stride()[lead:])).index_select(0, off)


def _kernel_ready(frame: MetricFrame, kernel: str = "box", when: bool = True) -> bool:
    """The C kernels of :mod:`._box_kernels` take this frame (:func:`nutruck._kernels.takes`)."""
    return _kernels.takes(
        kernel, frame.agent_xy, frame.agent_heading, frame.agent_vel, frame.agent_size, frame.center, frame.heading, frame.corners,
        frame.speed, frame.rear_axle, frame.length, frame.width, frame.agent_valid, frame.valid, norm2="fused",
        when=frame.agent_valid.shape[1] > 0 and when)


def overlaps(frame: MetricFrame) -> torch.Tensor:
    """``(B, A, K)`` bool: ego box and track box overlap at the sample (circle pre-check, then the exact test)."""
    B, A, K = frame.agent_valid.shape
    if _kernel_ready(frame):
        return _box_kernels.overlaps(frame, want_hit=True)[0]
    out = torch.zeros(B, A, K, dtype=torch.bool, device=frame.center.device)
    if A == 0:
        return out
    b, a, k = frame.agent_valid.nonzero(as_tuple=True)
    at, bk = Rows(b, a, k), Rows(b, k)
    ego_r = 0.5 * torch.hypot(frame.length, frame.width)[b]
    s = at.take(frame.agent_size)
    ag_r = 0.5 * torch.hypot(s[:, 0], s[:, 1])
    dist = torch.linalg.norm(at.take(frame.agent_xy) - bk.take(frame.center), dim=-1)
    near = (dist < ego_r + ag_r).nonzero().squeeze(1)
    b, a, k, s = b[near], a[near], k[near], s[near]
    if b.numel():
        at, bk = Rows(b, a, k), Rows(b, k)
        track = box_corners(at.take(frame.agent_xy), at.take(frame.agent_heading), s[:, 0], s[:, 1])
        out[b, a, k] = boxes_overlap(bk.take(frame.corners), track)
    return out


def first_overlap(frame: MetricFrame) -> torch.Tensor:
    """``(B, A)`` long: the first valid sample at which the track's box overlaps the ego's, -1 without."""
    if _kernel_ready(frame):
        return _box_kernels.overlaps(frame, want_hit=False)[1]
    hit = overlaps(frame) & frame.valid[:, None, :]
    B, A, _ = hit.shape
    return torch.where(hit.any(-1), hit.float().argmax(-1), torch.full((B, A), -1, device=hit.device, dtype=torch.long))


@dataclass
class CollisionResult:
    score: torch.Tensor
    """``(B,)``."""
    first_sample: torch.Tensor
    """``(B, A)`` long: sample of the track's (only counted) collision, -1 without."""
    kind: torch.Tensor
    """``(B, A)`` long :class:`CollisionType`, -1 without collision."""
    at_fault: torch.Tensor
    """``(B, A)`` bool."""
    at_fault_sample: torch.Tensor
    """``(B, K)`` bool: an at-fault collision starts at the sample."""
    counts: torch.Tensor
    """``(B, 3)`` at-fault collisions with VRUs, vehicles, objects."""


def classify_collisions(frame: MetricFrame, in_common: torch.Tensor, config: MetricConfig) -> CollisionResult:
    """nuPlan ``find_new_collisions`` + ``classify_at_fault_collisions``; ``in_common`` ``(B, K)``."""
    B, A, K = frame.agent_valid.shape
    dev = frame.center.device
    first = first_overlap(frame)
    has = first >= 0
    kk = first.clamp_min(0)
    # the type of each collision, on the colliding (b, a) only
    bi, ai = has.nonzero(as_tuple=True)
    ki = first[bi, ai]
    ego_speed = frame.speed[bi, ki]
    static = ~of_types(frame.agent_type[bi, ai], AGENT_TYPES)
    tr_speed = torch.linalg.norm(frame.agent_vel[bi, ai, ki], dim=-1)
    stopped_ego = ego_speed <= config.stopped_speed_threshold
    stopped_track = static | (tr_speed <= config.stopped_speed_threshold)
    behind = relative_angle(frame.rear_axle[bi, ki], frame.heading[bi, ki], frame.agent_xy[bi, ai, ki]) > math.radians(config.behind_angle_deg)
    ego_c = frame.corners[bi, ki]  # (n, 4, 2)
    s = frame.agent_size[bi, ai, ki]
    tr_c = box_corners(frame.agent_xy[bi, ai, ki], frame.agent_heading[bi, ai, ki], s[..., 0], s[..., 1])
    front = segment_box_overlap(ego_c[..., 0, :], ego_c[..., 3, :], tr_c)
    kind_n = torch.full_like(ki, int(CollisionType.ACTIVE_LATERAL))
    kind_n = torch.where(front, int(CollisionType.ACTIVE_FRONT), kind_n)
    kind_n = torch.where(behind, int(CollisionType.ACTIVE_REAR), kind_n)
    kind_n = torch.where(stopped_track, int(CollisionType.STOPPED_TRACK), kind_n)
    kind_n = torch.where(stopped_ego, int(CollisionType.STOPPED_EGO), kind_n)
    fault_n = (kind_n == CollisionType.ACTIVE_FRONT) | (kind_n == CollisionType.STOPPED_TRACK) | (
        (kind_n == CollisionType.ACTIVE_LATERAL) & ~in_common[bi, ki])
    kind = torch.full((B, A), -1, device=dev, dtype=torch.long)
    kind[bi, ai] = kind_n
    at_fault = torch.zeros((B, A), device=dev, dtype=torch.bool)
    at_fault[bi, ai] = fault_n
    counts = torch.stack([(at_fault & of_types(frame.agent_type, t)).sum(-1) for t in (VRU_TYPES, VEHICLE_TYPES, STATIC_TYPES)], -1)
    thr = torch.tensor(
        [config.max_violation_threshold_vru, config.max_violation_threshold_vehicle, config.max_violation_threshold_object],
        device=dev, dtype=frame.center.dtype,
    )
    per_class = (1.0 - counts.to(thr.dtype) / (thr + 1.0)).clamp_min(0.0)
    score = torch.where(counts.sum(-1) == 0, torch.ones_like(per_class[:, 0]), per_class.prod(-1))
    at_fault_sample = torch.zeros(B, K + 1, dtype=torch.bool, device=dev)
    at_fault_sample.scatter_(1, torch.where(at_fault, kk, K), True)
    return CollisionResult(score, first, kind, at_fault, at_fault_sample[:, :K], counts)
