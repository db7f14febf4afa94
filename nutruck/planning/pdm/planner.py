"""PDM-Closed (Dauner et al., tuplan_garage), batched over scenarios and proposals.

Each ``plan``: the forecast (:mod:`.forecast`), the start lane's speed limit, 15 proposals unrolled with IDM
(:mod:`.proposals`), simulated with the LQR tracker and the ego's kinematic bicycle (:mod:`.simulation`; with
``simulate: det``, the truck's DET and its tracking controller),
scored (:mod:`.scorer`); the best one's IDM unroll extended to 8 s is the plan, unless the emergency brake
fires (the best proposal collides at fault within 2 s while the ego is at most 5 m/s fast): then a straight
line along the current heading at the braking controller's "correcting" speed.  The route and the centreline
are searched once per scenario at the first plan (:mod:`.route`).  PDM plans the rear axle; the poses returned
are the box centre's, from the ego's own rear-axle-to-centre distance.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...control import build_controller
from ...control.config import controller_params
from ...control.lqr import LQRParams
from ...datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ...geometry import unit
from ...scenario.schema import DT
from ...vehicle.bicycle import KinematicBicycle
from ...vehicle.det import DETModel
from ...vehicle.params import BicycleParams, DETParams
from .config import PDMParams, load_params
from .forecast import build_forecast
from .proposals import Unroll
from .route import Paths, ScenarioMap, centreline, dijkstra, offset_path, route_roadblocks, starting_lane, starting_lanes
from .scorer import lanes_near, score
from .simulation import DET_CONTROLLERS, simulate, simulate_det


class PDMClosedPlanner(TrajectoryPlanner):
    """PDM-Closed; parameters from the ``pdm-closed`` section of ``nutruck/planning/planners.yaml``."""

    name = "pdm-closed"

    def __init__(self, params: PDMParams | None = None, **overrides):
        self.params = params if params is not None else load_params(**overrides)
        if self.params.trajectory_poses < MIN_HORIZON:
            raise ValueError(f"pdm-closed: trajectory_poses must be at least {MIN_HORIZON}")
        if self.params.simulate not in ("bicycle", "det"):
            raise ValueError(f"pdm-closed: simulate must be bicycle or det, not {self.params.simulate!r}")
        if self.params.det_controller not in DET_CONTROLLERS:
            raise ValueError(f"pdm-closed: det_controller must be one of {', '.join(DET_CONTROLLERS)}, not {self.params.det_controller!r}")
        self.horizon = self.params.trajectory_poses
        self.lqr = controller_params("lqr", LQRParams)
        self.det_controller = build_controller(self.params.det_controller) if self.params.simulate == "det" else None
        self._det_model: DETModel | None = None
        self.paths: Paths | None = None
        self.last: dict = {}

    def reset(self, batch) -> None:
        self.paths = None
        self.last = {}
        self._anchor = None

    # --- once per scenario ----------------------------------------------------------------------------------
    def _init(self, obs: Observation, rear: torch.Tensor, heading: torch.Tensor, center: torch.Tensor) -> None:
        p, batch = self.params, obs.batch
        B, L = batch.lane_valid.shape
        route = np.zeros((B, L), bool)
        rows = []
        rr, hh, cc = rear.cpu().numpy(), heading.cpu().numpy(), center.cpu().numpy()
        for b in range(B):
            m = ScenarioMap(batch, b)
            order = route_roadblocks(m, rr[b], float(hh[b]), p.route_search_depth_backward, p.route_search_depth_forward)
            lanes = np.array([m.valid[i] and int(m.rb[i]) in set(order) for i in range(L)], bool)
            route[b] = lanes
            start = starting_lane(m, lanes, rr[b], float(hh[b]), cc[b])
            if start < 0:  # no route: the nearest lane's successors, as a last resort
                start = int(np.argmin([np.linalg.norm(x - rr[b], axis=1).min() if len(x) else np.inf for x in m.lines]))
                lanes = lanes.copy()
                lanes[:] = m.valid
            rb_start = int(m.rb[start])
            k = order.index(rb_start) if rb_start in order else 0
            window = order[k:k + p.search_depth]
            target = window[-1] if window else rb_start
            c = centreline(m, dijkstra(m, start, lanes, target))
            rows.append([c] + [offset_path(c, o) for o in p.lateral_offsets])
        self.paths = Paths(rows, device=rear.device)
        self.route_lanes = torch.as_tensor(route, device=rear.device)
        self.collided = torch.zeros(obs.agent_valid.shape, dtype=torch.bool, device=rear.device)
        self.red_collided = torch.zeros(B, L, dtype=torch.bool, device=rear.device)
        self.route_lanes_any = self.route_lanes.any(-1)

    def _bicycle(self, obs: Observation) -> KinematicBicycle:
        vp = obs.vehicle_params
        bp = vp if isinstance(vp, BicycleParams) else BicycleParams.for_det(vp if isinstance(vp, DETParams) else None)
        return KinematicBicycle(bp)

    # --- every step -----------------------------------------------------------------------------------------
    def plan(self, obs: Observation) -> torch.Tensor:
        p = self.params
        f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
        center, h = obs.ego_xy.to(**f64), obs.ego_heading.to(**f64)
        r = obs.rear_axle_to_center.to(**f64)
        length, width = obs.ego_size[:, 0].to(**f64), obs.ego_size[:, 1].to(**f64)
        u = unit(h)
        rear = center - r[:, None] * u
        vel = obs.ego_vel.to(**f64)
        w = obs.ego_yaw_rate.to(**f64)
        v_long = (vel * u).sum(-1)  # the same at the rear axle and the centre (rigid body)
        rear_vel = vel - (w * r)[:, None] * torch.stack([-u[:, 1], u[:, 0]], -1)
        if self.paths is None:
            self._init(obs, rear, h, center)
        batch = obs.batch
        # speed limit of the start lane
        lane = starting_lanes(batch, self.route_lanes, rear, h, center)
        li = lane.clamp_min(0)[:, None]
        limit = batch.lane_speed_limit.to(**f64).gather(1, li)[:, 0]
        default = batch.lane_speed_limit_is_default.gather(1, li)[:, 0] | (lane < 0)
        limit = torch.where(default, torch.full_like(limit, p.fallback_target_velocity), limit)
        # forecast, proposals, simulation, scores
        S = p.trajectory_poses // p.observation_sample_res + 1
        fc = build_forecast(obs, p, self.collided, self.red_collided, self.route_lanes, S)
        un = Unroll(p, self.paths, fc, rear, v_long, limit, length, width, r)
        B, N, M = obs.batch_size, p.num_proposals, p.proposal_poses
        rows = torch.arange(N, device=rear.device)[None].expand(B, N)
        det = p.simulate == "det"
        if det and obs.vehicle != "det":
            raise ValueError("pdm-closed: simulate: det simulates the proposals with the truck (--vehicle det)")
        # the DET's controller looks ahead of the 4 s: every proposal is unrolled to the 8 s of the output
        un.run(1, p.trajectory_poses if det else M, rows)
        model = self._bicycle(obs)
        if obs.vehicle == "car":
            state0 = obs.vehicle_state.to(**f64)
        else:
            wb = model.params.wheelbase
            steer = torch.where(v_long.abs() > 0.1, torch.atan(wb * w / v_long.abs().clamp_min(0.1)) * torch.sign(v_long), torch.zeros_like(w))
            state0 = torch.stack([rear[:, 0], rear[:, 1], h, v_long, steer, obs.ego_accel[:, 0].to(**f64)], -1)
        if det:
            if self._det_model is None or self._det_model.params is not obs.vehicle_params:
                self._det_model = DETModel(obs.vehicle_params)
            centre = torch.cat([un.poses[..., :2] + r[:, None, None, None] * unit(un.poses[..., 2]), un.poses[..., 2:]], -1)
            states = simulate_det(centre, M, state0, obs, self._det_model, self.det_controller)
        else:
            states = simulate(un.poses[:, :, :M + 1], state0, model, self.lqr)
        sc = score(states, fc, self.paths, batch, self.route_lanes, length, width, r, lanes=lanes_near(batch, center, p.map_radius))
        best = sc.score.argmax(-1)  # (B,)
        bidx = torch.arange(B, device=rear.device)
        # the best proposal's unroll to 8 s
        if not det:
            un.run(M + 1, p.trajectory_poses, best[:, None])
        traj = un.poses[bidx, best]  # (B, H + 1, 3) rear axle, from t = 0
        traj = torch.cat([traj[..., :2] + r[:, None, None] * unit(traj[..., 2]), traj[..., 2:]], -1)
        anchor, out = traj[:, 0], traj[:, 1:]
        # emergency brake
        speed = torch.linalg.norm(rear_vel, dim=-1)
        brake = (sc.collision_time[bidx, best] <= p.brake_time_to_collision) & (speed <= p.brake_max_ego_speed)
        if brake.any():
            a = obs.ego_accel[:, 0].to(**f64)
            u_fast = (-10.0 * v_long).clamp(p.brake_min_long_accel, p.brake_max_long_accel)
            v_c = torch.where(v_long > 0.2, 1.1 * (v_long + u_fast),
                              (4.0 * (0.0 - v_long) - a).clamp(p.brake_min_long_accel, p.brake_max_long_accel))
            tau = torch.arange(1, self.horizon + 1, **f64) * DT
            line = center[:, None] + (v_c[:, None, None] * tau[None, :, None]) * u[:, None]
            braking = torch.cat([line, h[:, None, None].expand(B, self.horizon, 1)], -1)
            out = torch.where(brake[:, None, None], braking, out)
            anchor = torch.where(brake[:, None], torch.cat([center, h[:, None]], -1), anchor)
        self.last = {"scores": sc, "best": best, "brake": brake, "proposals": un.poses[:, :, :M + 1], "states": states,
                     "speed_limit": limit, "forecast": fc, "unroll": un}
        if not math.isclose(DT, 0.1):
            raise ValueError("pdm-closed plans at 0.1 s")
        self._anchor = (obs.step, anchor.to(obs.ego_xy.dtype))
        return out.to(obs.ego_xy.dtype)

    def anchor(self, obs: Observation) -> torch.Tensor:
        """The plan's own pose now: the chosen path at the ego's projection (its box centre), as PDM's
        trajectory starts (not the ego's pose: the tracker sees the offset to an offset path), or the ego's pose
        when braking."""
        if getattr(self, "_anchor", None) is not None and self._anchor[0] == obs.step:
            return self._anchor[1]
        return super().anchor(obs)
