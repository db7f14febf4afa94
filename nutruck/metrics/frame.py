"""The tensors every metric reads, built once per call: the simulated ego over the evaluated samples, the
expert over the same window, the agents, and where each point lies on the map.

Shapes: B scenarios, K samples (the history's N + 1), A agents, L lanes.  Every per-sample tensor is
masked by ``valid``; map memberships use the map's own lane polygons (``batch.lane_polygon``), as the devkit.
The map view's box-distance test runs as a C kernel on CPU (:mod:`nutruck.metrics._lane_kernels`, same results).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import _kernels
from ..datatypes.history import SimHistory
from ..datatypes.placement import log_offset, place_on_log
from ..geometry import box_corners, points_in_polygons_sparse, polygon_bounds
from ..scenario.batch import ScenarioBatch
from . import _lane_kernels
from .config import MetricConfig
from .lanes import nonempty


@dataclass
class MapView:
    """The part of the batch's map near the evaluated paths, with the batch's field names: the lanes whose
    bounding box comes within ``RELEVANCE_MARGIN`` of the ego's or the expert's path (plus their graph
    neighbours), and the drivable and intersection polygons likewise.  Lane indices are local to the view.
    The metrics use the centre lines, not the lane boundaries, so the view leaves those out."""

    lane_centerline: torch.Tensor
    lane_point_valid: torch.Tensor
    lane_valid: torch.Tensor
    lane_speed_limit: torch.Tensor
    lane_speed_limit_is_default: torch.Tensor
    lane_is_connector: torch.Tensor
    lane_roadblock: torch.Tensor
    lane_successors: torch.Tensor
    lane_polygon: torch.Tensor
    """``(B, L, Q, 2)`` the map's lane areas (``batch.lane_polygon``)."""
    lane_polygon_valid: torch.Tensor
    drivable_polygons: torch.Tensor
    drivable_point_valid: torch.Tensor
    intersection_polygons: torch.Tensor | None
    intersection_point_valid: torch.Tensor | None


RELEVANCE_MARGIN = 20.0
"""m: map elements whose bounding box is farther than this from the bounding box of every piece of the
evaluated paths are left out (a box corner is less than 10 m from the centre, and the map rules look at
most 5 m beyond the objects a point lies in)."""


def path_boxes(points: torch.Tensor, valid: torch.Tensor, piece: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounding boxes ``(B, C, 4)`` of consecutive pieces of ``piece`` samples of paths ``(B, K, 2)``, and
    whether each piece has a valid sample ``(B, C)``."""
    B, K, _ = points.shape
    C = -(-K // piece)
    pad = C * piece - K
    p = torch.nn.functional.pad(points, (0, 0, 0, pad)).view(B, C, piece, 2)
    v = torch.nn.functional.pad(valid, (0, pad)).view(B, C, piece, 1)
    inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    return torch.cat([torch.where(v, p, inf).amin(2), torch.where(v, p, -inf).amax(2)], -1), v.any(2)[..., 0]


def _near(bounds: torch.Tensor, boxes: torch.Tensor, boxes_ok: torch.Tensor, margin: float) -> torch.Tensor:
    """``(B, G)``: the bounding box ``(B, G, 4)`` comes within ``margin`` of a valid box ``(B, M, 4)``."""
    if _kernels.takes("near_boxes", bounds, boxes):
        return _lane_kernels.near_boxes(bounds, boxes, boxes_ok, margin)
    dx = torch.clamp(torch.maximum(bounds[:, None, :, 0] - boxes[:, :, None, 2], boxes[:, :, None, 0] - bounds[:, None, :, 2]), min=0)
    dy = torch.clamp(torch.maximum(bounds[:, None, :, 1] - boxes[:, :, None, 3], boxes[:, :, None, 1] - bounds[:, None, :, 3]), min=0)
    return ((dx * dx + dy * dy <= margin * margin) & boxes_ok[..., None]).any(1)


def _compact(keep: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Indices ``(B, G')`` that bring the kept entries of each row first (stable), and ``G'``."""
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices
    return order, max(int(keep.sum(-1).max()) if keep.numel() else 0, 1)


def take_rows(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``t[b, idx[b, j], ...]``."""
    # one row copy per entry (index_select on the flattened rows) instead of an element-wise gather
    B, G = t.shape[:2]
    flat = (idx + G * torch.arange(B, device=idx.device)[:, None]).reshape(-1)
    return t.reshape(B * G, *t.shape[2:]).index_select(0, flat).reshape(*idx.shape, *t.shape[2:])


def _polygons_view(polys, valid, pts, pts_ok, margin, bounds=None):
    if polys is None or polys.shape[1] == 0:
        return polys, valid
    near = _near(polygon_bounds(polys, valid) if bounds is None else bounds.to(polys.dtype), pts, pts_ok, margin)
    order, G = _compact(near)
    idx = order[:, :G]
    kept = torch.gather(near, 1, idx)
    return take_rows(polys, idx), take_rows(valid, idx) & kept[..., None]


def map_view(batch: ScenarioBatch, pts: torch.Tensor, pts_ok: torch.Tensor, dtype: torch.dtype, margin: float | None = None) -> MapView:
    """The :class:`MapView` of ``batch`` around the path pieces ``pts`` ``(B, M, 4)`` (bounding boxes, valid
    ``pts_ok``, from :func:`path_boxes`); ``margin`` defaults to ``RELEVANCE_MARGIN``."""
    margin = RELEVANCE_MARGIN if margin is None else margin
    B, L = batch.lane_valid.shape
    if batch.lane_bounds is not None:
        bounds = batch.lane_bounds.to(dtype)
    else:
        lane_pts_ok = batch.lane_point_valid & batch.lane_valid[..., None]
        bounds = polygon_bounds(torch.cat([batch.lane_left, batch.lane_right], 2).to(dtype), torch.cat([lane_pts_ok, lane_pts_ok], 2))
    near = _near(bounds, pts, pts_ok, margin) & batch.lane_valid
    # graph neighbours of near lanes stay (their speed limits serve connectors): successors of near lanes,
    # and lanes with a near successor
    succ = torch.where((batch.lane_successors >= 0) & batch.lane_valid[..., None], batch.lane_successors, -1)
    hop = torch.zeros(B, L + 1, dtype=torch.bool, device=near.device)
    hop.scatter_(1, torch.where(near[..., None] & (succ >= 0), succ, L).reshape(B, -1), True)
    near_ext = torch.cat([near, torch.zeros_like(near[:, :1])], 1)
    has_near_succ = torch.gather(near_ext, 1, torch.where(succ >= 0, succ, L).reshape(B, -1)).reshape(succ.shape).any(-1)
    keep = (near | hop[:, :L] | has_near_succ) & batch.lane_valid
    order, Lk = _compact(keep)
    idx = order[:, :Lk]
    kept = torch.gather(keep, 1, idx)
    new_of_old = torch.full((B, L + 1), -1, dtype=torch.long, device=near.device)
    pos = torch.arange(Lk, device=near.device).expand(B, Lk)
    new_of_old.scatter_(1, torch.where(kept, idx, L), torch.where(kept, pos, -1))
    new_of_old[:, L] = -1
    s_old = take_rows(batch.lane_successors, idx)
    s_new = torch.gather(new_of_old, 1, torch.where(s_old >= 0, s_old, L).reshape(B, -1)).reshape(s_old.shape)
    s_new = torch.where(kept[..., None], s_new, -1)
    dp, dv = _polygons_view(batch.drivable_polygons.to(dtype), batch.drivable_point_valid, pts, pts_ok, margin, batch.drivable_bounds)
    ip = batch.intersection_polygons.to(dtype) if batch.intersection_polygons is not None else None
    ip, iv = _polygons_view(ip, batch.intersection_point_valid, pts, pts_ok, margin)
    if batch.lane_roadblock is None:
        raise ValueError("ScenarioBatch has no lane_roadblock: build it with nutruck.scenario.batch.collate")
    if batch.lane_polygon is None or batch.lane_polygon_valid is None:
        raise ValueError("ScenarioBatch has no lane_polygon: build it with nutruck.scenario.batch.collate")
    return MapView(
        lane_centerline=take_rows(batch.lane_centerline, idx).to(dtype), lane_point_valid=take_rows(batch.lane_point_valid, idx) & kept[..., None],
        lane_valid=kept, lane_speed_limit=take_rows(batch.lane_speed_limit, idx).to(dtype),
        lane_speed_limit_is_default=take_rows(batch.lane_speed_limit_is_default, idx), lane_is_connector=take_rows(batch.lane_is_connector, idx) & kept,
        lane_roadblock=torch.where(kept, take_rows(batch.lane_roadblock, idx), -1), lane_successors=s_new,
        lane_polygon=take_rows(batch.lane_polygon, idx).to(dtype), lane_polygon_valid=take_rows(batch.lane_polygon_valid, idx) & kept[..., None],
        drivable_polygons=dp, drivable_point_valid=dv, intersection_polygons=ip, intersection_point_valid=iv,
    )


@dataclass
class MetricFrame:
    dt: float
    valid: torch.Tensor
    """``(B, K)`` bool: the samples the metrics evaluate."""
    n_valid: torch.Tensor
    """``(B,)`` long."""
    center: torch.Tensor
    """``(B, K, 2)`` box centre."""
    heading: torch.Tensor
    yaw_rate: torch.Tensor
    corners: torch.Tensor
    """``(B, K, 4, 2)`` FL, RL, RR, FR."""
    length: torch.Tensor
    """``(B,)``."""
    width: torch.Tensor
    rear_to_center: torch.Tensor
    rear_axle: torch.Tensor
    """``(B, K, 2)``: the reference (rear) axle, ``rear_to_center`` behind the centre."""
    rear_velocity: torch.Tensor
    """``(B, K, 2)`` map frame."""
    speed: torch.Tensor
    """``(B, K)`` ``|rear_velocity|``: nuPlan's ``dynamic_car_state.speed``."""
    accel: torch.Tensor
    """``(B, K, 2)`` centre acceleration, vehicle frame (longitudinal, lateral)."""
    # map
    map: MapView
    """The map near the paths; every lane index in the metrics refers to it."""
    lane_polygon: torch.Tensor
    """``(B, L, Q, 2)``."""
    lane_polygon_valid: torch.Tensor
    successor: tuple[torch.Tensor, torch.Tensor]
    """``(successors (B, L, S), predecessors (B, L, P))`` long lane indices, -1 padding: the lane graph's
    outgoing and incoming edges."""
    center_in_lane: torch.Tensor
    """``(B, K, L)`` bool."""
    corner_in_lane: torch.Tensor
    """``(B, K, 4, L)`` bool."""
    corner_in_drivable: torch.Tensor
    """``(B, K, 4)`` bool: in a lane polygon, a drivable-area polygon or an intersection (nuPlan's
    DRIVABLE_AREA layer holds road segments, intersections, generic drivable areas and car parks)."""
    center_in_intersection: torch.Tensor
    rear_in_intersection: torch.Tensor
    # expert over the simulated window
    expert_center: torch.Tensor
    expert_valid: torch.Tensor
    expert_in_lane: torch.Tensor
    expert_in_intersection: torch.Tensor
    # agents (B, A, K)
    agent_xy: torch.Tensor
    agent_heading: torch.Tensor
    agent_vel: torch.Tensor
    agent_size: torch.Tensor
    agent_type: torch.Tensor
    agent_valid: torch.Tensor


def _in_any(points: torch.Tensor, polygons: torch.Tensor | None, valid: torch.Tensor | None, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, M)`` bool: the point lies in at least one of the polygons."""
    if polygons is None or polygons.shape[1] == 0:
        return torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)
    return points_in_polygons_sparse(points, polygons, valid, point_mask=mask).any(-1)


def adjacency_lists(successors: torch.Tensor, lane_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Successor and predecessor index lists ``(B, L, S)``, ``(B, L, P)`` (-1 padding) from the batch's
    successor lists."""
    B, L = lane_valid.shape
    succ = torch.where((successors >= 0) & lane_valid[..., None], successors, torch.full_like(successors, -1))
    b, i, s = (succ >= 0).nonzero(as_tuple=True)
    j = succ[b, i, s]
    # slot of edge i -> j among j's predecessors: rank of the edge within its (b, j) group
    key = (b * L + j) * (L + 1) + i
    key, order = torch.sort(key)
    b, i, j = b[order], i[order], j[order]
    group = b * L + j
    start = torch.ones_like(group, dtype=torch.bool)
    start[1:] = group[1:] != group[:-1]
    pos = torch.arange(group.numel(), device=succ.device)
    first = torch.cummax(torch.where(start, pos, 0), 0).values
    slot = pos - first
    P = max(int(slot.max()) + 1 if slot.numel() else 0, 1)
    pred = torch.full((B, L, P), -1, dtype=torch.long, device=succ.device)
    pred[b, j, slot] = i
    return succ, pred


def build_frame(history: SimHistory, batch: ScenarioBatch, config: MetricConfig) -> MetricFrame:
    """Assemble :class:`MetricFrame` (checks that history and batch describe the same scenarios)."""
    if list(history.ids) != list(batch.ids):
        raise ValueError(f"history and batch hold different scenarios: {history.ids[:3]}... vs {batch.ids[:3]}...")
    dev, dtype = history.ego_xy.device, history.ego_xy.dtype
    B, K = history.sample_valid.shape
    valid = history.sample_valid.clone()
    if config.parity_for(history.vehicle):
        # the devkit's history ends one sample before the expert trajectory: drop each scenario's last sample
        last = valid.long().cumsum(-1) == valid.sum(-1, keepdim=True)
        valid &= ~last
    empty = ~valid.any(-1)
    failed = history.failed if history.failed is not None else torch.zeros_like(empty)
    if (empty & ~failed).any():
        bad = [history.ids[i] for i in torch.nonzero(empty & ~failed).flatten().tolist()]
        raise ValueError(f"scenarios without any evaluated sample: {bad}")
    # a scenario that failed at its first step has one sample, which the parity rule just dropped: it keeps it,
    # so that its row stays computable (compute_metrics reports it as failed, not evaluated)
    valid[:, 0] |= empty & failed
    n_valid = valid.sum(-1)

    center, heading = history.ego_xy, history.ego_heading
    length, width = history.ego_size[:, 0].to(dtype), history.ego_size[:, 1].to(dtype)
    corners = box_corners(center, heading, length[:, None].expand(B, K), width[:, None].expand(B, K))
    d = history.rear_axle_to_center.to(dtype)[:, None]
    h = torch.stack([heading.cos(), heading.sin()], -1)
    rear_axle = center - d[..., None] * h
    omega = history.ego_yaw_rate
    rear_velocity = history.ego_vel - (omega * d)[..., None] * torch.stack([-heading.sin(), heading.cos()], -1)
    speed = torch.linalg.norm(rear_velocity, dim=-1)

    # the map near the evaluated paths (ego and expert)
    T = batch.ego_xy.shape[1]
    k = torch.arange(K, device=dev)
    t = (batch.sim_start[:, None] + k).clamp_max(T - 1)
    expert_xy = batch.ego_xy
    if config.parity_for(history.vehicle):
        # the devkit's expert is its own vehicle placed on the log (the Pacifica on the recorded rear axle):
        # the engine's placement of the simulated vehicle
        expert_xy = place_on_log(batch, log_offset(batch, history.vehicle, history.rear_axle_to_center.to(batch.ego_xy.dtype)))["xy"]
    expert_center = torch.gather(expert_xy.to(dtype), 1, t[..., None].expand(B, K, 2))
    expert_valid = (k[None] <= batch.sim_steps[:, None]) & torch.gather(batch.ego_valid, 1, t)
    boxes, boxes_ok = path_boxes(torch.cat([center, expert_center], 1), torch.cat([valid, expert_valid], 1))
    mv = map_view(batch, boxes, boxes_ok, dtype)
    L = mv.lane_centerline.shape[1]
    poly, poly_valid = mv.lane_polygon, mv.lane_polygon_valid & mv.lane_valid[..., None]
    succ_list, pred_list = adjacency_lists(mv.lane_successors, mv.lane_valid)
    pts = torch.cat([corners, center[:, :, None], expert_center[:, :, None]], dim=2).reshape(B, K * 6, 2)
    inl = points_in_polygons_sparse(pts, poly, poly_valid).reshape(B, K, 6, L)
    corner_in_lane, center_in_lane = inl[:, :, :4], inl[:, :, 4]
    corner_on_lane = nonempty(corner_in_lane)
    off_lane = ~corner_on_lane  # only these corners need the drivable-area polygons
    in_da = _in_any(corners.reshape(B, K * 4, 2), mv.drivable_polygons, mv.drivable_point_valid, off_lane.reshape(B, K * 4)).reshape(B, K, 4)
    ip, iv = mv.intersection_polygons, mv.intersection_point_valid
    in_da |= _in_any(corners.reshape(B, K * 4, 2), ip, iv, (off_lane.reshape(B, K * 4) & ~in_da.reshape(B, K * 4))).reshape(B, K, 4)
    corner_in_drivable = in_da | corner_on_lane
    both = _in_any(torch.cat([center, rear_axle], 1), ip, iv)
    center_in_intersection, rear_in_intersection = both[:, :K], both[:, K:]

    expert_in_lane = inl[:, :, 5] & expert_valid[..., None]
    expert_in_intersection = _in_any(expert_center, ip, iv)

    return MetricFrame(
        dt=float(history.dt), valid=valid, n_valid=n_valid, center=center, heading=heading, yaw_rate=omega,
        corners=corners, length=length, width=width, rear_to_center=d[:, 0], rear_axle=rear_axle,
        rear_velocity=rear_velocity, speed=speed, accel=history.ego_accel,
        map=mv, lane_polygon=poly, lane_polygon_valid=poly_valid, successor=(succ_list, pred_list),
        center_in_lane=center_in_lane, corner_in_lane=corner_in_lane, corner_in_drivable=corner_in_drivable,
        center_in_intersection=center_in_intersection, rear_in_intersection=rear_in_intersection,
        expert_center=expert_center, expert_valid=expert_valid, expert_in_lane=expert_in_lane,
        expert_in_intersection=expert_in_intersection,
        agent_xy=history.agent_xy, agent_heading=history.agent_heading, agent_vel=history.agent_vel,
        agent_size=history.agent_size, agent_type=history.agent_type, agent_valid=history.agent_valid & valid[:, None, :],
    )
