"""The vectorised observation: flat ``float32`` vectors per scenario, in the ego's frame (x forward, y left).

Two parts, as CaRL's networks take them (``docs/learning.md`` lists every entry):

* ``measurements`` ``(B, M)``, ``M = k + MEASUREMENT_DIM`` with ``k`` the action pattern's size: the last action
  (in ``[-1, 1]``), then CaRL's kinematic measurements (velocity, acceleration, steering angle and rate, yaw
  rate and acceleration) and the DET's own (mean drive torque, the six wheel loads over their static value, LTR);
* ``vector`` ``(B, VECTOR_DIM)``: the recorded path ahead (the route reference of the reward), route progress,
  the nearest agents, the current lane, its speed limit and its traffic lights.

Scales: positions / 50 m (path) and / 60 m (agents), speeds / 30 m/s, accelerations / 10 m/s^2, sizes / 20 m
(length) and / 5 m (width); angles in rad, flags 0/1.
"""

from __future__ import annotations

import torch

from ..datatypes.interfaces import Observation
from ..geometry import norm2, rotate, wrap_angle
from ..scenario.schema import DT, ObjectType, TrafficLightState
from ..vehicle.actions import STEER_RANGE
from .lanes import CurrentLane
from .route import points_at, project

PATH_POINTS = 16
PATH_SPACING = 3.0  # m: the path ahead is sampled at 0, 3, ..., 45 m from the ego's projection on it
AGENTS = 16
AGENT_RADIUS = 60.0  # m
AGENT_FEATURES = 12  # x, y, cos, sin of the relative heading, vx, vy, length, width, vehicle, VRU, static, valid
LANE_FEATURES = 16
MEASUREMENT_DIM = 10 + 8  # CaRL's 9 kinematic ones without the steering action (it is in the last action) + the DET's
VECTOR_DIM = PATH_POINTS * 3 + 2 + AGENTS * AGENT_FEATURES + LANE_FEATURES
STEER_SCALE = STEER_RANGE  # rad: the steering angle an action of 1 commands


def to_ego(xy: torch.Tensor, ego_xy: torch.Tensor, ego_heading: torch.Tensor) -> torch.Tensor:
    """Points ``(B, ..., 2)`` in the ego frame of ``ego_xy`` ``(B, 2)`` / ``ego_heading`` ``(B,)``."""
    shape = (xy.shape[0],) + (1,) * (xy.dim() - 2)
    return rotate(xy - ego_xy.reshape(*shape, 2), -ego_heading.reshape(shape))


def measurements(obs: Observation, last_action: torch.Tensor, static_load: float, prev_steer: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, k + MEASUREMENT_DIM)`` float32: ``last_action`` ``(B, k)`` then the ego's measurements.

    ``static_load`` N: the wheel load at rest (wheel loads are given over it); ``prev_steer`` ``(B,)`` the front
    steering angle one interval earlier (for the steering rate; zeros: the rate is taken from 0)."""
    c, s = torch.cos(obs.ego_heading), torch.sin(obs.ego_heading)
    vx = c * obs.ego_vel[:, 0] + s * obs.ego_vel[:, 1]
    vy = -s * obs.ego_vel[:, 0] + c * obs.ego_vel[:, 1]
    u = obs.control_prev
    if u.shape[1] == 12:
        torque, steer = u[:, :6].mean(-1), u[:, 6:8].mean(-1)
    else:  # the car: acceleration, steering rate
        torque, steer = u[:, 0], obs.vehicle_state[:, 4] if obs.vehicle_state.shape[1] > 4 else torch.zeros_like(u[:, 0])
    steer_rate = (steer - (prev_steer if prev_steer is not None else torch.zeros_like(steer))) / DT
    h = obs.ego_history_heading
    w_prev = wrap_angle(h[:, -1] - h[:, -2]) / DT if h.shape[1] > 1 else obs.ego_yaw_rate
    prev_ok = obs.ego_history_valid[:, -2] if h.shape[1] > 1 else torch.zeros_like(obs.active)
    yaw_acc = torch.where(prev_ok, (obs.ego_yaw_rate - w_prev) / DT, torch.zeros_like(w_prev))
    B = obs.batch_size
    load = obs.ego_wheel_load if obs.ego_wheel_load is not None else torch.zeros(B, 6, dtype=vx.dtype, device=vx.device)
    ltr = obs.ego_ltr if obs.ego_ltr is not None else torch.zeros(B, dtype=vx.dtype, device=vx.device)
    torque_scale = float(getattr(obs.vehicle_params, "torque_drive_max", 1.0))
    kin = torch.stack([vx / 30, vy / 30, obs.ego_accel[:, 0] / 10, obs.ego_accel[:, 1] / 10, steer / STEER_SCALE,
                       steer_rate, obs.ego_yaw_rate, yaw_acc / 10, torque / torque_scale, obs.active.to(vx.dtype)], -1)
    det = torch.cat([load / static_load, ltr[:, None], torch.zeros_like(ltr)[:, None]], -1)  # the last slot: spare, 0
    return torch.cat([last_action.to(vx.dtype), kin, det], -1).float()


def _agents(obs: Observation) -> torch.Tensor:
    """``(B, AGENTS * AGENT_FEATURES)`` the nearest valid objects within ``AGENT_RADIUS``, nearest first."""
    B, A = obs.agent_valid.shape
    dtype = obs.ego_xy.dtype
    rel = to_ego(obs.agent_xy, obs.ego_xy, obs.ego_heading)  # (B, A, 2)
    dist = norm2(rel)
    ok = obs.agent_valid & (dist < AGENT_RADIUS)
    n = min(AGENTS, A)
    out = torch.zeros(B, AGENTS, AGENT_FEATURES, dtype=dtype, device=rel.device)
    if n == 0:
        return out.reshape(B, -1).float()
    key = torch.where(ok, dist, torch.full_like(dist, float("inf")))
    d, idx = torch.topk(key, n, dim=1, largest=False)  # ties: topk's order (the same for the same batch)
    take = lambda x: x.gather(1, idx.reshape(B, n, *([1] * (x.dim() - 2))).expand(B, n, *x.shape[2:]))  # noqa: E731
    valid = torch.isfinite(d)
    dh = wrap_angle(take(obs.agent_heading) - obs.ego_heading[:, None])
    vel = rotate(take(obs.agent_vel), -obs.ego_heading[:, None])
    size = take(obs.agent_size)
    kind = take(obs.agent_type)
    vru = (kind == ObjectType.PEDESTRIAN) | (kind == ObjectType.BICYCLE)
    feats = torch.stack([take(rel)[..., 0] / AGENT_RADIUS, take(rel)[..., 1] / AGENT_RADIUS, torch.cos(dh), torch.sin(dh),
                         vel[..., 0] / 30, vel[..., 1] / 30, size[..., 0] / 20, size[..., 1] / 5,
                         (kind == ObjectType.VEHICLE).to(dtype), vru.to(dtype), (~vru & (kind != ObjectType.VEHICLE)).to(dtype),
                         torch.ones_like(d)], -1)
    out[:, :n] = torch.where(valid[..., None], feats, torch.zeros_like(feats))
    return out.reshape(B, -1).float()


def _lane(obs: Observation, lane: CurrentLane) -> torch.Tensor:
    """``(B, LANE_FEATURES)``: the current lane (flags, offsets), its speed limit and the lights on it and after it."""
    batch, dtype = obs.batch, obs.ego_xy.dtype
    has = lane.index >= 0
    i = lane.index.clamp_min(0)[:, None]
    limit = batch.lane_speed_limit.gather(1, i)[:, 0].to(dtype)
    has_limit = has & ~batch.lane_speed_limit_is_default.gather(1, i)[:, 0]
    light = obs.traffic_light.gather(1, i)[:, 0].long()
    light = torch.where(has, light, torch.full_like(light, int(TrafficLightState.UNKNOWN)))
    succ = batch.lane_successors.gather(1, i[..., None].expand(-1, 1, batch.lane_successors.shape[2]))[:, 0]  # (B, S)
    s_ok = (succ >= 0) & has[:, None]
    s_light = obs.traffic_light.gather(1, succ.clamp_min(0)).long()
    nxt = [((s_light == int(st)) & s_ok).any(1) for st in (TrafficLightState.GREEN, TrafficLightState.YELLOW, TrafficLightState.RED)]
    f = lambda x: x.to(dtype)  # noqa: E731
    cols = [f(has), f(lane.on_route), f(lane.is_connector), lane.lateral / 5, lane.heading_error, lane.center_distance / 5,
            lane.boundary_distance / 5, torch.where(has_limit, limit / 30, torch.zeros_like(limit)), f(has_limit)]
    cols += [f(light == int(st)) for st in TrafficLightState] + [f(x) for x in nxt]
    return torch.stack(cols, -1).float()


def vector(obs: Observation, lane: CurrentLane, path: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
           arc: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, VECTOR_DIM)`` float32.  ``lane``: :func:`~.lanes.current_lane` of the ego; ``path``: the compact
    recorded path over the window (:func:`~.route.compact_path` of :func:`~.route.window_path`); ``arc`` ``(B,)``:
    the ego's projection on it (:func:`~.route.project`), where the caller has it (the reward's)."""
    pts, ok, cum = path
    s0 = project(obs.ego_xy, pts) if arc is None else arc
    total = cum.gather(1, (ok.sum(1, keepdim=True) - 1).clamp_min(0))[:, 0]
    arcs = s0[:, None] + PATH_SPACING * torch.arange(PATH_POINTS, device=pts.device, dtype=pts.dtype)
    ahead, on = points_at(pts, ok, cum, arcs)
    ahead = to_ego(ahead, obs.ego_xy, obs.ego_heading) / 50
    path_f = torch.cat([torch.where(on[..., None], ahead, torch.zeros_like(ahead)), on[..., None].to(ahead.dtype)], -1)
    progress = torch.stack([torch.where(total > 0, s0 / total.clamp_min(1e-9), torch.zeros_like(s0)), total / 100], -1)
    return torch.cat([path_f.reshape(obs.batch_size, -1).float(), progress.float(), _agents(obs), _lane(obs, lane)], -1)
