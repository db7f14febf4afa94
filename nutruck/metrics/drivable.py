"""``drivable_area_compliance``: nuPlan's 0.3 m tolerance for box corners outside the road.

A corner is outside when it lies in no lane / connector, no drivable-area polygon and no intersection.
An outside corner is far when it is not closer than ``config.drivable_max_violation`` (0.3 m) to the lanes
of the centre's route object, and its distance to the nearest drivable area is missing or at least 0.3 m.
Score 0 if any corner is ever far, else 1.  The nearest drivable area is looked up among the drivable-area
polygons, the intersections and the lane polygons (nuPlan's DRIVABLE_AREA layer holds the road segments,
which cover its lanes, and the intersections; this keeps maps without drivable-area polygons from
treating every lane as off-road).
"""

from __future__ import annotations

import torch

from ..geometry import points_polygon_boundary_distance
from .config import MetricConfig
from .frame import MetricFrame


def drivable_area_compliance(frame: MetricFrame, center_route: torch.Tensor, config: MetricConfig, chunk: int = 1024) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(far (B, K) bool: some corner is far at the sample, score (B,))``; ``center_route`` ``(B, K, L)``."""
    B, K = frame.valid.shape
    dtype = frame.center.dtype
    outside = frame.valid[..., None] & ~frame.corner_in_drivable  # (B, K, 4)
    far = torch.zeros_like(outside)
    b, k, c = outside.nonzero(as_tuple=True)
    dp = frame.map.drivable_polygons.to(dtype)
    ip = frame.map.intersection_polygons
    thr = config.drivable_max_violation
    for s in range(0, b.numel(), chunk):
        bb, kk, cc = b[s : s + chunk], k[s : s + chunk], c[s : s + chunk]
        pts = frame.corners[bb, kk, cc][:, None]  # (M, 1, 2)
        d_lane = points_polygon_boundary_distance(pts, frame.lane_polygon[bb], frame.lane_polygon_valid[bb])[:, 0]  # (M, L)
        route = center_route[bb, kk]
        near_route = (torch.where(route, d_lane, torch.full_like(d_lane, float("inf"))).amin(-1) < thr) & route.any(-1)
        d_area = d_lane.amin(-1)
        if dp.shape[1]:
            d_area = torch.minimum(d_area, points_polygon_boundary_distance(pts, dp[bb], frame.map.drivable_point_valid[bb])[:, 0].amin(-1))
        if ip is not None and ip.shape[1]:
            d_area = torch.minimum(d_area, points_polygon_boundary_distance(pts, ip[bb], frame.map.intersection_point_valid[bb])[:, 0].amin(-1))
        far[bb, kk, cc] = ~near_route & ~(d_area < thr)
    far_any = far.any(-1)
    return far_any, (~far_any.any(-1)).to(dtype)
