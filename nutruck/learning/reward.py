"""CaRL's reward as its default configuration computes it, batched over the environment's slots, with the truck's
footprint.

``r_t = 100 * dRC_t * prod(soft factors) * (0 if terminated)`` (CaRL's "regular" accumulation, ``reward_factor``
100, no terminal penalties):

* ``dRC``: the increase of route completion, the ego centre's projection on the recorded ego path over the window
  divided by its length (``route_completion_type: human``), monotone;
* hard constraints, which terminate the episode: a collision with a moving agent (``collision_type:
  non_stationary``: a vehicle, pedestrian or bicycle faster than 0.05 m/s whose box overlaps the ego's), any
  corner of the ego's box outside the drivable area (threshold 0 m); red lights are off by default in CaRL;
* soft factors in ``[0, 1]``: lane-centre distance (``1 - 0.5 * clip((d_c - 0.5) / (d_c + d_b - 0.5), 0, 1)``, on a
  lane, not a connector; ``d_c`` to its centreline, ``d_b`` to the nearer boundary), too fast (``1 - overspeed /
  2.23 m/s``, at least 0), off route (0 while the ego's centre is off the route lanes and the expert's is on
  them), comfort (the share of nuPlan's six comfort checks that hold, latched), TTC (0.5 once a constant-velocity
  projection of the ego and an object overlap within 1 s at 0.2 s steps, latched for the episode);
* optional (off by default, so that the paper is reproduced): a rollover factor ``1 - clip((max |LTR| -
  s_safe) / (s_max - s_safe), 0, 1)`` over the last interval, NRS's thresholds.

Readings of CaRL's code that differ, on purpose or by necessity (``docs/learning.md``): comfort is checked on the
episode's last 2 s with nuPlan's filters (:func:`nutruck.metrics.comfort.comfort_checks`) and latched per check,
where CaRL refilters the whole episode every step; TTC tests every object (CaRL's v2 builds a relevance filter and
then uses all tracks too) at the box-centre speed; the route test uses the route lanes' polygons (CaRL's v1: the
route roadblocks' polygons, whose union they are).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import _kernels
from ..features.lanes import CurrentLane
from ..features.route import project
from ..geometry import box_corners, boxes_overlap, norm2, points_in_polygons_sparse, polygon_bounds
from ..metrics.comfort import CHECKS, comfort_checks
from ..metrics.config import MetricConfig
from ..metrics.ttc import first_overlap_step
from ..scenario.batch import of_types
from ..scenario.schema import AGENT_TYPES, DT

COMFORT_WINDOW = 20
"""Samples (2 s) of the episode on which the comfort checks run each step."""


@dataclass(frozen=True)
class RewardConfig:
    reward_factor: float = 100.0
    lane_distance_threshold: float = 0.5  # m
    max_overspeed: float = 2.23  # m/s
    moving_speed: float = 5e-2  # m/s: a colliding agent faster than this terminates the episode
    ttc_horizon_steps: int = 5  # 0.2 s steps: the projections at 0.2, 0.4, ..., 1.0 s
    ttc_step: float = 0.2  # s
    ttc_fail: float = 0.5
    ttc_stopped_speed: float = 5e-3  # m/s: a slower ego never fails TTC
    rollover: bool = False
    """Multiply the reward by the rollover factor (not in CaRL; off to reproduce the paper)."""
    s_safe: float = 0.5
    s_max: float = 0.9


class CaRLReward:
    """The reward's per-slot state (route completion so far, the latched TTC and comfort failures) and its rule."""

    def __init__(self, num_envs: int, device, dtype, config: RewardConfig | None = None, metric_config: MetricConfig | None = None):
        self.config = config or RewardConfig()
        self.metric_config = metric_config or MetricConfig()
        self.rc = torch.zeros(num_envs, dtype=dtype, device=device)
        self.ttc_failed = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.comfort_bad = torch.zeros(num_envs, len(CHECKS), dtype=torch.bool, device=device)

    def reset(self, rows: torch.Tensor, rc0: torch.Tensor) -> None:
        """New episodes in ``rows``, starting at route completion ``rc0`` ``(R,)`` (the ego's projection at the start)."""
        self.rc[rows] = rc0
        self.ttc_failed[rows] = False
        self.comfort_bad[rows] = False

    def __call__(self, sim, obs, lane: CurrentLane, path, geometry: "EgoGeometry | None" = None,
                 arc: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The reward ``(B,)``, the termination ``(B,)`` bool and the components, for the state ``obs`` that
        :meth:`Simulation.step` just reached (``sim`` the :class:`~nutruck.sim.engine.Simulation`).  ``geometry``:
        :func:`ego_geometry` of this step (computed when None); ``arc`` ``(B,)``: the ego centre's projection on the
        path (:func:`nutruck.features.route.project`; computed when None), which the observation shares."""
        c, batch = self.config, obs.batch
        dtype = obs.ego_xy.dtype
        rc_now = route_completion(obs.ego_xy, path, arc)
        d_rc = (rc_now - self.rc).clamp_min(0.0)
        self.rc = torch.maximum(self.rc, rc_now)

        geometry = geometry if geometry is not None else ego_geometry(obs, sim)
        corners = geometry.corners
        near = _Nearby(obs)
        collision = _moving_collision(obs, corners, c.moving_speed, near)
        off_road = ~in_drivable(batch, corners, geometry.in_lanes[:, :4]).all(-1)
        terminated = collision | off_road | sim.failed

        # soft factors
        norm = ((lane.center_distance - c.lane_distance_threshold)
                / (lane.center_distance + lane.boundary_distance - c.lane_distance_threshold + 1e-6)).clamp(0.0, 1.0)
        on_lane = (lane.index >= 0) & ~lane.is_connector
        lane_f = torch.where(on_lane, 1.0 - 0.5 * norm, torch.ones_like(norm))
        speed = torch.linalg.norm(obs.ego_vel, dim=-1)
        i = lane.index.clamp_min(0)[:, None]
        limit = batch.lane_speed_limit.gather(1, i)[:, 0].to(dtype)
        has_limit = (lane.index >= 0) & ~batch.lane_speed_limit_is_default.gather(1, i)[:, 0]
        fast_f = torch.where(has_limit & (speed > limit), (1.0 - (speed - limit) / max(c.max_overspeed, 1e-3)).clamp_min(0.0),
                             torch.ones_like(speed))
        route_f = _route_factor(obs, lane, sim, geometry)
        comfort_f = self._comfort(sim)
        self.ttc_failed |= _ttc_fails(obs, corners, c, near)
        ttc_f = torch.where(self.ttc_failed, torch.full_like(speed, c.ttc_fail), torch.ones_like(speed))
        soft = lane_f * fast_f * route_f * comfort_f * ttc_f
        out = {"route_completion": self.rc.clone(), "d_rc": d_rc, "collision": collision, "off_road": off_road,
               "lane_distance": lane_f, "too_fast": fast_f, "off_route": route_f, "comfort": comfort_f, "ttc": ttc_f}
        if c.rollover:
            ltr = _interval_ltr(sim)
            roll_f = 1.0 - ((ltr - c.s_safe) / (c.s_max - c.s_safe)).clamp(0.0, 1.0)
            soft = soft * roll_f
            out["rollover"] = roll_f
        reward = c.reward_factor * d_rc * soft * (~terminated).to(dtype)
        return reward, terminated, out

    def _comfort(self, sim) -> torch.Tensor:
        """Latch the comfort checks that fail on the episode's last ``COMFORT_WINDOW`` samples; the share that holds."""
        K, t = sim.K, sim.t
        W = COMFORT_WINDOW
        n = (t + 1).clamp_max(W)  # samples of the episode so far, up to W
        j = (t + 1 - n)[:, None] + torch.arange(W, device=t.device)[None]  # window samples, the n valid ones first
        valid = torch.arange(W, device=t.device)[None] < n[:, None]
        j = (K + j).clamp_max(sim.ego_xy.shape[1] - 1)
        b = sim._rows[:, None]
        accel, heading, yaw = sim.ego_accel[b, j], sim.ego_heading[b, j], sim.ego_yaw_rate[b, j]
        zero = torch.zeros_like
        accel = torch.where(valid[..., None], accel, zero(accel))
        heading = torch.where(valid, heading, heading[:, :1].expand_as(heading))
        yaw = torch.where(valid, yaw, zero(yaw))
        checks = comfort_checks(accel, heading, yaw, valid, n, DT, sim.rear_axle_to_center, self.metric_config, False, per_row_filters=True)
        fails = torch.stack([checks[name] == 0 for name in CHECKS], -1)  # NaN (too few samples) is no failure
        self.comfort_bad |= fails
        return 1.0 - self.comfort_bad.sum(-1).to(sim.dtype) / len(CHECKS)

    def value_inputs(self, sim) -> torch.Tensor:
        """``(B, 4)`` CaRL's critic-only measurements: remaining time, remaining route, comfort and TTC scores."""
        dtype = sim.dtype
        remaining = 1.0 - sim.t.to(dtype) / sim.steps.clamp_min(1).to(dtype)
        comfort = 1.0 - self.comfort_bad.sum(-1).to(dtype) / len(CHECKS)
        ttc = torch.where(self.ttc_failed, torch.full_like(comfort, self.config.ttc_fail), torch.ones_like(comfort))
        return torch.stack([remaining, 1.0 - self.rc, comfort, ttc], -1).float()


def route_completion(xy: torch.Tensor, path, arc: torch.Tensor | None = None) -> torch.Tensor:
    """``(B,)`` the projection of ``xy`` on the compact path ``(points, ok, cum)`` over its length (0 for a path
    of no length).  ``arc`` ``(B,)``: that projection (:func:`~nutruck.features.route.project`), where known."""
    pts, ok, cum = path
    total = cum.gather(1, (ok.sum(1, keepdim=True) - 1).clamp_min(0))[:, 0]
    s = project(xy, pts) if arc is None else arc
    return torch.where(total > 1e-6, s / total.clamp_min(1e-6), torch.zeros_like(s)).clamp(0.0, 1.0)


@dataclass
class EgoGeometry:
    """The step's ego geometry that the reward's tests and the current lane share: one point-in-polygon test of
    six points against the lane polygons instead of three tests."""

    corners: torch.Tensor
    """``(B, 4, 2)`` m: the ego box's corners (:func:`nutruck.geometry.box_corners`)."""
    in_lanes: torch.Tensor
    """``(B, 6, L)`` bool: which lane polygons hold each of the four corners, the ego's centre (row 4) and the
    recorded ego's centre at the same time (row 5; the off-route test)."""
    expert_ok: torch.Tensor
    """``(B,)`` bool: the recorded ego is valid at that time (and inside the log)."""

    @property
    def center_in_lanes(self) -> torch.Tensor:
        """``(B, L)``: the lane polygons that hold the ego's centre (:func:`~nutruck.features.lanes.current_lane`'s
        ``inside``)."""
        return self.in_lanes[:, 4]


def ego_geometry(obs, sim) -> EgoGeometry:
    """:class:`EgoGeometry` of the state ``obs`` that ``sim`` just reached."""
    batch, dtype = obs.batch, obs.ego_xy.dtype
    corners = box_corners(obs.ego_xy, obs.ego_heading, obs.ego_size[:, 0], obs.ego_size[:, 1])  # (B, 4, 2)
    j = sim.K + sim.t.clamp_max(sim.N)
    b = sim._rows
    i = sim.buf_index[b, j]
    expert_xy = sim.expert["xy"][b, i]
    expert_ok = sim.expert["valid"][b, i] & sim.buf_inside[b, j]
    pts = torch.cat([corners, obs.ego_xy[:, None], expert_xy[:, None].to(dtype)], 1)  # (B, 6, 2)
    inside = points_in_polygons_sparse(pts, batch.lane_polygon.to(dtype), batch.lane_polygon_valid, bounds=batch.lane_bounds)
    return EgoGeometry(corners=corners, in_lanes=inside, expert_ok=expert_ok)


class _Nearby:
    """What the collision and the TTC tests share, computed once a step, ``(B, A)`` each: whether each object is a
    moving agent's type, its speed (m/s), the sum of the ego's and its half diagonals (m) and its distance from the
    ego's centre (m)."""

    def __init__(self, obs):
        self.agent = of_types(obs.agent_type, AGENT_TYPES)
        self.speed = norm2(obs.agent_vel)
        self.reach = 0.5 * (torch.linalg.norm(obs.ego_size[:, :2], dim=-1)[:, None] + norm2(obs.agent_size[..., :2].contiguous()))
        self.dist = norm2(obs.agent_xy - obs.ego_xy[:, None])


def _moving_collision(obs, corners: torch.Tensor, moving_speed: float, near: _Nearby | None = None) -> torch.Tensor:
    """``(B,)`` the ego's box overlaps a moving agent's (a vehicle, pedestrian or bicycle above ``moving_speed``)."""
    near = near or _Nearby(obs)
    cand = obs.agent_valid & near.agent & (near.speed > moving_speed) & (near.dist <= near.reach)
    bi, ai = cand.nonzero(as_tuple=True)
    hit = torch.zeros(obs.batch_size, dtype=torch.bool, device=corners.device)
    if bi.numel():
        xy, heading, size = obs.agent_xy[bi, ai], obs.agent_heading[bi, ai], obs.agent_size[bi, ai, :2]
        if _kernels.takes("reward_collision", corners, xy, heading, size, norm2="fused", finite=True):
            return _box_hits(obs.batch_size, bi, corners, xy, heading, size, None, 0)
        ac = box_corners(xy, heading, size[:, 0], size[:, 1])
        hit = torch.zeros(obs.batch_size, dtype=torch.long, device=corners.device).index_add_(0, bi, boxes_overlap(corners[bi], ac).long()) > 0
    return hit


def _box_hits(B: int, bi: torch.Tensor, corners: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor, size: torch.Tensor,
              shift: torch.Tensor | None, steps: int) -> torch.Tensor:
    """``(B,)`` the C kernel ``rw_boxes`` (``nutruck/learning/reward_kernel.c``) on the listed pairs: row ``bi``
    ``(M,)`` (ego ``corners`` ``(B, 4, 2)``) against the box at ``xy`` ``(M, 2)``, ``heading`` ``(M,)`` (rad),
    length / width ``size`` ``(M, 2)`` (m): whether they overlap (``steps`` 0) or overlap with the box moved by
    ``(j + 1) * shift`` ``(M, 2)`` (m) for some ``j < steps``.  The headings' cos / sin are torch's, as
    :func:`~nutruck.geometry.box_corners` computes them."""
    hit = torch.zeros(B, dtype=torch.bool)
    ang = heading.unsqueeze(-1)  # as box_corners rotates
    cs, sn = torch.cos(ang).contiguous(), torch.sin(ang).contiguous()
    corners, xy, size = corners.contiguous(), xy.contiguous(), size.contiguous()
    shift = shift.contiguous() if shift is not None else None
    bi = bi.contiguous()
    _kernels.variant("rw_boxes", corners.dtype)(bi.numel(), _kernels.ptr(bi), _kernels.ptr(corners), _kernels.ptr(xy),
                                                _kernels.ptr(cs), _kernels.ptr(sn), _kernels.ptr(size), _kernels.ptr(shift),
                                                steps, _kernels.ptr(hit))
    return hit


def in_drivable(batch, corners: torch.Tensor, in_lanes: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, 4)`` each corner lies in a lane polygon, a drivable-area polygon or an intersection.  ``in_lanes``
    ``(B, 4, L)``: the lane polygons holding each corner, where known (:class:`EgoGeometry`).  A corner found in
    one layer is not tested against the next (the same result: an OR)."""
    dtype = corners.dtype
    if in_lanes is None:
        in_lanes = points_in_polygons_sparse(corners, batch.lane_polygon.to(dtype), batch.lane_polygon_valid, bounds=batch.lane_bounds)
    inside = in_lanes.any(-1)
    for polys, valid, bounds in ((batch.drivable_polygons, batch.drivable_point_valid, batch.drivable_bounds),
                                 (batch.intersection_polygons, batch.intersection_point_valid, batch.intersection_bounds)):
        if polys is not None and polys.shape[1]:
            if bool(inside.all()):
                break
            if bounds is None:
                bounds = polygon_bounds(polys, valid)
            inside = inside | points_in_polygons_sparse(corners, polys.to(dtype), valid, bounds=bounds, point_mask=~inside).any(-1)
    return inside


def _route_factor(obs, lane: CurrentLane, sim, geometry: EgoGeometry | None = None) -> torch.Tensor:
    """``(B,)`` 0 where the ego's centre is off the route's lanes while the recorded ego's (at the same time) is on
    them, else 1."""
    batch = obs.batch
    geometry = geometry if geometry is not None else ego_geometry(obs, sim)
    ego_on = (lane.in_lanes & batch.lane_on_route).any(-1)
    expert_on = (geometry.in_lanes[:, 5] & batch.lane_on_route).any(-1) & geometry.expert_ok
    return torch.where(~ego_on & expert_on, torch.zeros_like(obs.ego_heading), torch.ones_like(obs.ego_heading))


def _ttc_fails(obs, corners: torch.Tensor, c: RewardConfig, near: _Nearby | None = None) -> torch.Tensor:
    """``(B,)`` the ego and an object, both moved at constant velocity (the ego along its heading at its speed,
    agents along their box heading at their speed, static objects not at all), overlap at one of the
    ``ttc_horizon_steps`` steps of ``ttc_step`` seconds."""
    B = obs.batch_size
    near = near or _Nearby(obs)
    speed = torch.linalg.norm(obs.ego_vel, dim=-1)
    ego_v = speed[:, None] * torch.stack([torch.cos(obs.ego_heading), torch.sin(obs.ego_heading)], -1)
    a_speed = torch.where(near.agent, near.speed, torch.zeros_like(obs.agent_heading))
    # the agents' cos / sin over the whole (B, A) table (torch's values there), their velocities only where listed
    a_cos, a_sin = torch.cos(obs.agent_heading), torch.sin(obs.agent_heading)
    horizon = c.ttc_step * c.ttc_horizon_steps
    reach = near.reach + horizon * (speed[:, None] + a_speed)
    cand = obs.agent_valid & (near.dist <= reach) & (speed > c.ttc_stopped_speed)[:, None]
    bi, ai = cand.nonzero(as_tuple=True)
    fail = torch.zeros(B, dtype=torch.bool, device=corners.device)
    if bi.numel():
        xy, heading, size = obs.agent_xy[bi, ai], obs.agent_heading[bi, ai], obs.agent_size[bi, ai, :2]
        a_spd = a_speed[bi, ai]
        shift = (torch.stack([a_spd * a_cos[bi, ai], a_spd * a_sin[bi, ai]], -1) - ego_v[bi]) * c.ttc_step
        if _kernels.takes("reward_ttc", corners, xy, heading, size, shift, norm2="fused", finite=True,
                         when=c.ttc_horizon_steps > 0):
            return _box_hits(B, bi, corners, xy, heading, size, shift, c.ttc_horizon_steps)
        ac = box_corners(xy, heading, size[:, 0], size[:, 1])
        first = first_overlap_step(corners[bi], ac, shift, c.ttc_horizon_steps)
        fail = torch.zeros(B, dtype=torch.long, device=corners.device).index_add_(0, bi, (first < c.ttc_horizon_steps).long()) > 0
    return fail


def _interval_ltr(sim) -> torch.Tensor:
    """``(B,)`` max |LTR| over the substeps of the interval just simulated."""
    S, N = sim.S, sim.N
    k = (sim.t - 1).clamp(0, max(N - 1, 0))
    return sim.ltr.view(sim.B, N, S)[sim._rows, k].abs().amax(-1)
