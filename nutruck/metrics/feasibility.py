"""The DET feasibility filter (paper Sec. III-E).

The truck is placed on the expert's recorded path with perfect tracking (the engine's
``expert_history(batch, vehicle='det')``); a scenario is kept only if that footprint never overlaps any
other object's box (any collision, whatever its type or fault).  The reason for each dropped scenario
names the first colliding track (index in the scenario's tracks and its type) and the time.
"""

from __future__ import annotations

import torch

from ..datatypes.history import SimHistory
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import ObjectType
from .collisions import overlaps
from .config import MetricConfig
from .frame import build_frame


@torch.no_grad()
def feasibility(history_of_expert_path: SimHistory, batch: ScenarioBatch) -> tuple[torch.Tensor, list[str]]:
    """Returns ``(keep (B,) bool, reasons)``; ``reasons[b]`` is '' for kept scenarios."""
    frame = build_frame(history_of_expert_path, batch, MetricConfig(nuplan_parity=False))
    hit = overlaps(frame) & frame.valid[:, None, :]  # (B, A, K)
    B, A, K = hit.shape
    any_hit = hit.any(-1)
    keep = ~any_hit.any(-1)
    reasons = [""] * B
    if not bool(keep.all()):
        k_first = torch.where(any_hit, hit.float().argmax(-1), torch.full((B, A), K, dtype=torch.long, device=hit.device))
        t_min, a_first = k_first.min(-1)
        types = frame.agent_type
        for b in (~keep).nonzero().flatten().tolist():
            a, k = int(a_first[b]), int(t_min[b])
            ty = int(types[b, a])
            name = ObjectType(ty).name if ty in ObjectType._value2member_map_ else str(ty)
            reasons[b] = f"truck footprint on the expert path collides with track {a} ({name}) at t = {k * frame.dt:.1f} s"
    return keep, reasons
