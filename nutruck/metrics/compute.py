"""``compute_metrics``: every metric of every scenario of a closed-loop run, in five steps.

1. **Check and sanitise** the record: a non-finite ego state or LTR outside a failed scenario is an error;
   a failed scenario's non-finite values are replaced so that its row stays computable (it is reported
   as failed, not evaluated).
2. **Build the frame** (:func:`~.frame.build_frame`): the ego's and the expert's footprints, the map view
   around them, which lanes and polygons each sample is in.
3. **Route the paths**: nuPlan's ``get_route`` of the ego's centre and of the expert (one batch of 2B
   paths), and the route of the ego's corners, on the lanes the paths touch (:func:`~.lanes.lane_subset`).
4. **Score** each nuPlan metric in its own module, next to its thresholds (:class:`~.config.MetricConfig`).
5. **Rollover and aggregate**: max / mean LTR, NRS, the scenario score and CLS-Safe; failed scenarios get
   NaN metrics and 0 score / NRS / CLS-Safe.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ..datatypes.history import SimHistory
from ..scenario.batch import ScenarioBatch
from .collisions import classify_collisions
from .comfort import CHECKS as COMFORT_CHECKS
from .comfort import comfort
from .config import MetricConfig
from .direction import driving_direction_compliance
from .drivable import drivable_area_compliance
from .frame import build_frame, take_rows
from .lanes import corners_route, get_route, in_common_or_connected_route, lane_subset, lanes_touched, put_lanes, subset_graph, take_lanes
from .progress import progress_along_expert_route
from .score import ltr_stats, non_rollover_score, scenario_score
from .speed import speed_limit_compliance
from .ttc import time_to_collision

ZERO_WHEN_FAILED = ("score", "cls_safe", "nrs")
"""Outputs that are 0 (not NaN) for a failed scenario."""


@torch.no_grad()
def compute_metrics(history: SimHistory, batch: ScenarioBatch, config: MetricConfig | None = None) -> dict[str, torch.Tensor]:
    """Every metric of every scenario, ``(B,)`` tensors (dtype of the history; ``failed`` bool).

    ``history`` is the closed-loop record, ``batch`` the scenarios it ran (same order; the expert is
    ``batch.ego_*`` over the simulated window).  Failed scenarios get NaN metrics and 0 score / NRS /
    CLS-Safe.
    """
    config = config or MetricConfig()
    # 1. check and sanitise
    _check_finite(history)
    failed = history.failed if history.failed is not None else torch.zeros(history.batch_size, dtype=torch.bool, device=history.ego_xy.device)
    hist = history
    if failed.any():  # keep failed rows computable: replace their non-finite values
        hist = _sanitized(history, failed)
    # 2. the frame
    f = build_frame(hist, batch, config)
    # 3. routes: the sequential lane rules run on the lanes the paths touch (see lane_subset), then map back
    L = f.map.lane_valid.shape[1]
    touched = lanes_touched(f.corner_in_lane, f.center_in_lane, f.expert_in_lane)
    idx, kept = lane_subset(touched)
    conn = take_lanes(f.map.lane_is_connector, idx) & kept
    succ = subset_graph(f.successor, idx, kept)
    poly = take_rows(f.lane_polygon, idx)
    poly_ok = take_rows(f.lane_polygon_valid, idx) & kept[..., None]
    # the ego's and the expert's get_route as one batch of 2B paths
    two = lambda a, b: torch.cat([a, b], 0)  # noqa: E731
    routes = get_route(two(take_lanes(f.center_in_lane, idx) & f.valid[..., None], take_lanes(f.expert_in_lane, idx)), two(f.valid, f.expert_valid),
                       two(f.center, f.expert_center), two(f.center_in_intersection, f.expert_in_intersection), two(conn, conn),
                       (two(succ[0], succ[0]), two(succ[1], succ[1])), two(poly, poly), two(poly_ok, poly_ok), config.connector_proximity)
    B = f.valid.shape[0]
    routes = put_lanes(routes, two(idx, idx), two(kept, kept), L)
    center_route, expert_route_sets = routes[:B], routes[B:]
    corners = put_lanes(corners_route(take_lanes(f.corner_in_lane, idx), f.valid, conn, succ), idx, kept, L)
    in_common = in_common_or_connected_route(corners, f.successor) & f.valid

    # 4. the nuPlan metrics
    out: dict[str, torch.Tensor] = {}
    col = classify_collisions(f, in_common, config)
    out["no_ego_at_fault_collisions"] = col.score
    _, out["drivable_area_compliance"] = drivable_area_compliance(f, center_route, config)
    _, out["driving_direction_compliance"] = driving_direction_compliance(f, center_route, config)
    prog = progress_along_expert_route(f, config, expert_route_sets)
    out["ego_is_making_progress"] = prog["ego_is_making_progress"]
    out["ego_progress_along_expert_route"] = prog["ego_progress_along_expert_route"]
    ttc, out["time_to_collision_within_bound"] = time_to_collision(f, in_common, col, config)
    _, out["speed_limit_compliance"] = speed_limit_compliance(f, center_route, config)
    cf = comfort(f, config, config.nuplan_lat_for(history.vehicle))
    out["ego_is_comfortable"] = cf["ego_is_comfortable"]
    for c in COMFORT_CHECKS:
        out[c] = cf[c]
    dtype = f.center.dtype
    out = {k: v.to(dtype) for k, v in out.items()}
    out["ego_progress"] = prog["ego_progress"]
    out["expert_progress"] = prog["expert_progress"]
    out["min_time_to_collision"] = torch.where(f.valid, ttc, torch.full_like(ttc, float("inf"))).amin(-1)
    out["at_fault_collisions"] = col.counts.sum(-1).to(dtype)

    # 5. rollover, the score, CLS-Safe; failed scenarios
    max_ltr, mean_ltr = ltr_stats(hist.ltr.to(dtype), hist.substep_valid)
    out["max_ltr"], out["mean_ltr"] = max_ltr, mean_ltr
    out["rollover"] = (max_ltr > config.s_max).to(dtype)
    out["nrs"] = non_rollover_score(max_ltr, mean_ltr, config)
    out["score"] = scenario_score(out, config)
    out["cls_safe"] = out["score"] * out["nrs"]
    nan = torch.tensor(float("nan"), dtype=dtype, device=failed.device)
    for k in list(out):
        out[k] = torch.where(failed, torch.zeros_like(out[k]) if k in ZERO_WHEN_FAILED else nan, out[k])
    out["failed"] = failed.clone()
    return out


def _sanitized(history: SimHistory, failed: torch.Tensor) -> SimHistory:
    """A copy whose failed scenarios hold finite values (they are reported as failed, not evaluated)."""
    kw = {}
    for name in ("ego_xy", "ego_heading", "ego_vel", "ego_accel", "ego_yaw_rate", "ltr"):
        t = getattr(history, name)
        m = failed.view(-1, *([1] * (t.dim() - 1)))
        kw[name] = torch.where(m & ~torch.isfinite(t), torch.zeros_like(t), t)
    sv = history.sample_valid.clone()
    sv[:, 0] |= failed
    kw["sample_valid"] = sv
    return replace(history, **kw)


def _check_finite(history: SimHistory) -> None:
    ok = history.sample_valid
    failed = history.failed if history.failed is not None else torch.zeros(ok.shape[0], dtype=torch.bool, device=ok.device)
    bad = torch.zeros_like(failed)
    for t in (history.ego_xy, history.ego_vel, history.ego_accel):
        bad |= (~torch.isfinite(t).all(-1) & ok).any(-1)
    for t in (history.ego_heading, history.ego_yaw_rate):
        bad |= (~torch.isfinite(t) & ok).any(-1)
    bad |= (~torch.isfinite(history.ltr) & history.substep_valid).any(-1)
    bad &= ~failed
    if bad.any():
        ids = [history.ids[i] for i in bad.nonzero().flatten().tolist()]
        raise ValueError(f"non-finite ego state or LTR in scenarios not marked failed: {ids}")
