"""PDM-Closed's observation: the objects it forecasts and the red lights it treats as obstacles
(tuplan_garage ``pdm_observation.py``, ``pdm_object_manager.py``), batched over scenarios.

Every step, per scenario:

* objects within ``map_radius`` of the ego centre, except those the ego has touched before (``collided``);
  the nearest ``max_vehicles`` vehicles, ``max_pedestrians`` pedestrians, ``max_bicycles`` bicycles and
  ``max_static`` static objects;
* dynamic ones (vehicles, pedestrians, bicycles) move at constant velocity: speed ``|v|`` along the box
  heading, turned by pi when the velocity points backwards; static ones stay;
* occupancy samples every ``observation_sample_res`` x 0.1 s up to 8 s: time index t (0.1 s) reads sample
  ``t // 2``;
* red lights: the route's lane connectors whose light is RED, as static polygons;
* objects whose box meets the ego's now are collided from now on (ignored by every later stage); a red
  light only once the ego is wholly inside its connector.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...geometry import box_corners, boxes_overlap, points_in_polygons, unit, wrap_angle
from ...scenario.schema import ObjectType, TrafficLightState


@dataclass
class Forecast:
    """O kept objects, S occupancy samples, R red lights, Q polygon vertices."""

    index: torch.Tensor
    """``(B, O)`` long: the object's track slot (``obs.agent_*``)."""
    valid: torch.Tensor
    """``(B, O)`` bool."""
    is_agent: torch.Tensor
    """``(B, O)`` bool: vehicle, pedestrian or bicycle (moves; an at-fault hit scores 0, not 0.5)."""
    heading: torch.Tensor
    """``(B, O)`` the box heading."""
    speed: torch.Tensor
    """``(B, O)`` ``|v|`` now."""
    center: torch.Tensor
    """``(B, O, S, 2)`` forecast box centres."""
    corners: torch.Tensor
    """``(B, O, S, 4, 2)``."""
    length: torch.Tensor
    """``(B, O)``."""
    width: torch.Tensor
    """``(B, O)``."""
    red_polygon: torch.Tensor
    """``(B, R, Q, 2)``."""
    red_point_valid: torch.Tensor
    """``(B, R, Q)``."""
    red_valid: torch.Tensor
    """``(B, R)``."""
    sample_res: int

    @property
    def radius(self) -> torch.Tensor:
        """``(B, O)`` the boxes' half diagonals."""
        return torch.hypot(self.length, self.width) / 2

    def sample(self, t: int) -> int:
        return t // self.sample_res


def compact(mask: torch.Tensor, at_least: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, N)`` mask -> ``(B, K)`` indices of its True entries first (K = the most per row, at least ``at_least``)
    and their validity."""
    K = max(int(mask.sum(-1).max()) if mask.numel() else 0, at_least)
    order = torch.sort((~mask).to(torch.int8), dim=-1, stable=True).indices[:, :K]
    return order, mask.gather(1, order)


def build_forecast(obs, p, collided: torch.Tensor, red_collided: torch.Tensor, route_lanes: torch.Tensor,
                   num_samples: int) -> Forecast:
    """The forecast of this step; updates ``collided`` ``(B, A)`` and ``red_collided`` ``(B, L)`` in place."""
    f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
    B, A = obs.agent_valid.shape
    ego = obs.ego_xy.to(**f64)
    xy = obs.agent_xy.to(**f64)
    typ = obs.agent_type
    dist = torch.linalg.norm(xy - ego[:, None], dim=-1)
    base = obs.agent_valid & (typ >= 0) & (dist <= p.map_radius) & ~collided
    keep = torch.zeros_like(base)
    classes = ((ObjectType.VEHICLE,), p.max_vehicles), ((ObjectType.PEDESTRIAN,), p.max_pedestrians), ((ObjectType.BICYCLE,), p.max_bicycles)
    dyn = torch.zeros_like(base)
    for types, cap in classes:
        m = base & torch.isin(typ, torch.tensor([int(t) for t in types], device=typ.device))
        dyn |= m
        keep |= _nearest(m, dist, cap)
    keep |= _nearest(base & ~dyn, dist, p.max_static)
    idx, valid = compact(keep)
    g = lambda t: t.gather(1, idx) if t.dim() == 2 else t.gather(1, idx[..., None].expand(*idx.shape, t.shape[-1]))  # noqa: E731
    c0, h, v, s = g(xy), g(obs.agent_heading).to(**f64), g(obs.agent_vel).to(**f64), g(obs.agent_size).to(**f64)
    is_agent = g(dyn) & valid
    speed = torch.linalg.norm(v, dim=-1)
    forward = wrap_angle(h - torch.atan2(v[..., 1], v[..., 0])).abs() < torch.pi / 2
    move_h = torch.where(forward, h, wrap_angle(h + torch.pi))
    dxy = torch.where(is_agent[..., None], speed[..., None] * unit(move_h), torch.zeros_like(c0))
    S = num_samples
    t = torch.arange(S, **f64) * (p.observation_sample_res * 0.1)
    center = c0[:, :, None] + dxy[:, :, None] * t[None, None, :, None]  # (B, O, S, 2)
    L, W = s[..., 0], s[..., 1]
    corners = box_corners(center, h[..., None], L[..., None], W[..., None])  # the rotated box once per object, at S centres
    # red lights on the route
    light = obs.traffic_light
    red = (light == int(TrafficLightState.RED)) & route_lanes & obs.batch.lane_is_connector & obs.batch.lane_valid & ~red_collided
    ridx, rvalid = compact(red)
    poly = obs.batch.lane_polygon
    Q = poly.shape[2]
    red_poly = poly.gather(1, ridx[..., None, None].expand(-1, -1, Q, 2)).to(**f64)  # only the red ones widened
    red_pv = obs.batch.lane_polygon_valid.gather(1, ridx[..., None].expand(-1, -1, Q)) & rvalid[..., None]
    # collisions now: ignored from now on
    es = obs.ego_size.to(**f64)
    ego_c = box_corners(ego, obs.ego_heading.to(**f64), es[:, 0], es[:, 1])  # (B, 4, 2)
    hit = boxes_overlap(ego_c[:, None], corners[:, :, 0]) & valid
    if hit.any():
        bi, oi = hit.nonzero(as_tuple=True)
        collided[bi, idx[bi, oi]] = True
        valid = valid & ~hit
        is_agent = is_agent & valid
    if rvalid.any():
        inside = points_in_polygons(ego_c, red_poly, red_pv).all(-2) & rvalid  # (B, R): every corner inside
        if inside.any():
            bi, ri = inside.nonzero(as_tuple=True)
            red_collided[bi, ridx[bi, ri]] = True
            rvalid = rvalid & ~inside
            red_pv = red_pv & rvalid[..., None]
    return Forecast(idx, valid, is_agent, h, speed, center, corners, L, W, red_poly, red_pv, rvalid, p.observation_sample_res)


def _nearest(mask: torch.Tensor, dist: torch.Tensor, cap: int) -> torch.Tensor:
    """The ``cap`` nearest entries of ``mask`` per row."""
    d = torch.where(mask, dist, torch.full_like(dist, torch.inf))
    rank = torch.argsort(torch.argsort(d, dim=-1, stable=True), dim=-1)
    return mask & (rank < cap)
