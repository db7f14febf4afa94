"""``driving_direction_compliance``: nuPlan's backwards-driving check along the lane baselines.

Per sample, the progress of the box centre along the baseline (centre line) of the first object of the
centre's route: the change of its projection since the previous sample in the same object; 0 on an
off-lane sample, on the sample the object changes and on the first sample after it (the devkit's
bookkeeping), and 0 when the projection is exactly 0.  Progress is summed over windows of the last
``n = int(horizon / mean dt)`` + 1 samples; with ``m = |min(window sums)|``: score 1 if ``m < 2`` m,
0.5 if ``m < 6`` m, else 0.
"""

from __future__ import annotations

import torch

from ..geometry import project_on_polylines
from .config import MetricConfig
from .frame import MapView, MetricFrame
from .lanes import first_index


def baseline_arc(points: torch.Tensor, lane: torch.Tensor, view: MapView) -> torch.Tensor:
    """Projection (arc length from the start) of ``points`` ``(B, ..., 2)`` onto the centre lines of the
    view's lanes ``lane`` ``(B, ...)`` long."""
    B = points.shape[0]
    flat = lane.reshape(B, -1)
    P = view.lane_centerline.shape[2]
    lines = torch.gather(view.lane_centerline.to(points.dtype), 1, flat[..., None, None].expand(B, flat.shape[1], P, 2))
    pv = torch.gather(view.lane_point_valid, 1, flat[..., None].expand(B, flat.shape[1], P))
    pr = project_on_polylines(points.reshape(B, -1, 1, 2), lines[:, :, None], pv[:, :, None])
    return pr["arc"].reshape(lane.shape)


def driving_direction_compliance(frame: MetricFrame, center_route: torch.Tensor, config: MetricConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(min progress over a window (B,), score (B,))``."""
    B, K = frame.valid.shape
    dtype = frame.center.dtype
    has = center_route.any(-1) & frame.valid
    obj = first_index(center_route)
    arc = baseline_arc(frame.center, obj, frame.map)
    progress = torch.zeros(B, K, dtype=dtype, device=frame.center.device)
    prev_id = torch.where(has[:, 0], obj[:, 0], -1)
    prev_d = torch.full((B,), float("nan"), dtype=dtype, device=frame.center.device)  # NaN = None
    for k in range(K):
        h = has[:, k]
        same = h & (prev_id >= 0) & (obj[:, k] == prev_id)
        d = arc[:, k]
        step = torch.where(~torch.isnan(prev_d) & (d != 0), d - prev_d, torch.zeros_like(d))
        progress[:, k] = torch.where(same, step, torch.zeros_like(d))
        prev_d = torch.where(same, d, torch.where(h, torch.full_like(d, float("nan")), prev_d))
        prev_id = torch.where(h & ~same, obj[:, k], prev_id)
    n = int(config.direction_time_horizon * 1e6 / (frame.dt * 1e6))
    c = torch.cat([torch.zeros_like(progress[:, :1]), progress.cumsum(-1)], -1)
    idx = torch.arange(K, device=frame.center.device)
    window = c[:, idx + 1] - c[:, (idx - n).clamp_min(0)]
    m = torch.where(frame.valid, window, torch.full_like(window, float("inf"))).amin(-1).abs()
    score = torch.where(m < config.direction_compliance_threshold, 1.0, torch.where(m < config.direction_violation_threshold, 0.5, 0.0)).to(dtype)
    return -m, score
