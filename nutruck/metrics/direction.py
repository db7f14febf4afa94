"""``driving_direction_compliance``: nuPlan's backwards-driving check along the lane baselines.

Per sample, the progress of the box centre along the baseline (centre line) of the first object of the
centre's route: the change of its projection since the previous sample in the same object; 0 on an
off-lane sample, on the sample the object changes and on the first sample after it (the devkit's
bookkeeping), and 0 when the projection is exactly 0.  Progress is summed over windows of the last
``n = int(horizon / mean dt)`` + 1 samples; with ``m = |min(window sums)|``: score 1 if ``m < 2`` m,
0.5 if ``m < 6`` m, else 0.
On CPU the projections run as a C kernel (:mod:`nutruck.metrics._lane_kernels`, same results).
"""

from __future__ import annotations

import torch

from .. import _kernels
from ..geometry import project_on_polylines
from . import _lane_kernels
from .config import MetricConfig
from .frame import MapView, MetricFrame
from .lanes import first_index

BUCKETS = (8, 16, 32, 64)
"""Centre-line lengths (points) by which :func:`baseline_arc` groups its points: each group is projected on
lines cut to its longest valid prefix (the points after it are padding and never the nearest)."""


def baseline_arc(points: torch.Tensor, lane: torch.Tensor, view: MapView) -> torch.Tensor:
    """Projection (arc length from the start) of ``points`` ``(B, ..., 2)`` onto the centre lines of the
    view's lanes ``lane`` ``(B, ...)`` long."""
    B, L, P, _ = view.lane_centerline.shape
    flat = (lane.reshape(B, -1) + L * torch.arange(B, device=lane.device)[:, None]).reshape(-1)  # index into B * L
    pts = points.reshape(-1, 2)
    lines_all = view.lane_centerline.to(points.dtype).reshape(B * L, P, 2)
    pv_all = view.lane_point_valid.reshape(B * L, P)
    if _kernels.takes("polyline_arc", pts, lines_all, norm2="any"):
        return _lane_kernels.polyline_arc(pts, lines_all, pv_all, flat).reshape(lane.shape)
    n = pv_all.sum(-1).index_select(0, flat)  # valid prefix length of each point's line
    arc = torch.zeros(flat.shape[0], dtype=points.dtype, device=points.device)
    lo = -1
    for cap in (*[c for c in BUCKETS if c < P], P):
        sel = ((n > lo) & (n <= cap)).nonzero().squeeze(1)
        lo = cap
        if sel.numel() == 0:
            continue
        rows = flat.index_select(0, sel)
        lines, pv = lines_all.index_select(0, rows)[:, :cap], pv_all.index_select(0, rows)[:, :cap]
        pr = project_on_polylines(pts.index_select(0, sel)[:, None], lines[:, None], pv[:, None])
        arc[sel] = pr["arc"][:, 0, 0]
    return arc.reshape(lane.shape)


def driving_direction_compliance(frame: MetricFrame, center_route: torch.Tensor, config: MetricConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(min progress over a window (B,), score (B,))``."""
    B, K = frame.valid.shape
    dtype = frame.center.dtype
    has = center_route.any(-1) & frame.valid
    obj = first_index(center_route)
    arc = baseline_arc(frame.center, obj, frame.map)
    # the devkit's per-sample state (previous object id and projection) is the one left by the last sample
    # with a route object: "same" = that object again (sample 0: itself), and the previous projection is
    # that sample's when it was "same" too (else None, here NaN)
    dev = frame.center.device
    k = torch.arange(K, device=dev)
    last = torch.cummax(torch.where(has, k, -1), -1).values
    j = torch.cat([torch.zeros_like(last[:, :1]), last[:, :-1]], -1)  # (B, K): previous sample with an object; 0 at k = 0
    jc = j.clamp_min(0)
    same = has & (j >= 0) & has.gather(1, jc) & (obj.gather(1, jc) == obj)
    prev_d = torch.where((k > 0) & (j >= 0) & same.gather(1, jc), arc.gather(1, jc), torch.full_like(arc, float("nan")))
    step = torch.where(~torch.isnan(prev_d) & (arc != 0), arc - prev_d, torch.zeros_like(arc))
    progress = torch.where(same, step, torch.zeros_like(arc))
    n = int(config.direction_time_horizon * 1e6 / (frame.dt * 1e6))
    c = torch.cat([torch.zeros_like(progress[:, :1]), progress.cumsum(-1)], -1)
    idx = torch.arange(K, device=frame.center.device)
    window = c[:, idx + 1] - c[:, (idx - n).clamp_min(0)]
    m = torch.where(frame.valid, window, torch.full_like(window, float("inf"))).amin(-1).abs()
    score = torch.where(m < config.direction_compliance_threshold, 1.0, torch.where(m < config.direction_violation_threshold, 0.5, 0.0)).to(dtype)
    return -m, score
