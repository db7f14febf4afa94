"""Pure pursuit steering with a speed PI loop: the simple tracking controller of nuTruck, batched.

**Truck** (12-dim control through the A4 pattern, steering split FRO): the front axle steers ``delta``,
the middle axle 0 and the rear axle ``-delta``.  With that split the instantaneous centre of rotation lies
on the lateral line through the point midway between the front and rear axles (the middle axle and box
centre of the shipped geometry), so the kinematic curvature is ``kappa = 2 tan(delta) / (x_f - x_r)``
and pure pursuit steers that point onto the plan: ``kappa = 2 sin(alpha) / l_d`` towards the lookahead
point at distance ``l_d = clip(k_ld v + l_0, l_min, l_max)``.  One torque for all six wheels comes from
the speed loop ``a = k_p (v_ref - v) + k_i integral + a_ff``, rate-limited to ``jerk_max``, plus rolling
resistance and drag, within the actuator limits; below ``stop_speed`` with a stopping plan the truck brakes and holds.

**Car** (2-dim control: acceleration, steering rate), the same loop on the rear axle of the kinematic
bicycle: ``delta = atan(2 L sin(alpha) / l_d)`` reached through the steering rate
``(delta - delta_now) / 0.1``; nuPlan's stopping rule (``a = -0.5 v`` when the reference and the speed are
both at most 0.2 m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..datatypes.interfaces import Controller, Observation
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import DT
from ..vehicle.actions import expand_action
from .config import controller_params
from .tracking import lookahead_point_xy, plan_heading_unit, planned_speed_xy, reference_xy


@dataclass(frozen=True)
class PurePursuitGains:
    """The gains of :class:`PurePursuitController` (values, units and notes in ``controllers.yaml``)."""

    lookahead_gain: float
    lookahead_min: float
    lookahead_base: float
    lookahead_max: float
    kp: float
    ki: float
    k_station: float
    k_cross: float
    cross_integral_max: float
    integral_max: float
    accel_min: float
    accel_max: float
    jerk_max: float
    speed_preview: int
    stop_speed: float


class PurePursuitController(Controller):
    """Pure pursuit + speed PI for the truck (``obs.vehicle == 'det'``) or the car (``'car'``)."""

    vehicle = None  # either; dispatched on obs.vehicle

    name = "pure-pursuit"

    def __init__(self, gains: PurePursuitGains | None = None):
        self.gains = gains if gains is not None else controller_params(self.name, PurePursuitGains)
        self._integral = None
        self._cross = None
        self._a_prev = None  # (B,) commanded acceleration of the previous step (the ego's own before the first)

    def reset(self, batch: ScenarioBatch) -> None:
        self._integral = torch.zeros(batch.batch_size, dtype=batch.ego_xy.dtype, device=batch.ego_xy.device)
        self._cross = torch.zeros_like(self._integral)
        self._a_prev = torch.zeros_like(self._integral)

    def control(self, obs: Observation, plan: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        if self._integral is None or self._integral.shape[0] != obs.batch_size:
            self.reset(obs.batch)
        if obs.step == 0:  # the jerk limit starts from the acceleration the ego has (the recorded one)
            self._a_prev = obs.ego_accel[:, 0].to(self._a_prev.dtype).clone()
        if obs.vehicle == "det":
            return self._det(obs, plan)
        if obs.vehicle == "car":
            return self._car(obs, plan)
        raise ValueError(f"PurePursuitController: unknown vehicle {obs.vehicle!r}")

    # ----- shared: geometry and speed --------------------------------------------------------------------
    def _track(self, obs: Observation, plan: torch.Tensor, offset: float):
        """Lookahead point (vehicle frame), its distance, speed error terms.  ``offset``: the tracked
        point's position ahead of the box centre."""
        g = self.gains
        heading = obs.ego_heading
        c, s = torch.cos(heading), torch.sin(heading)
        point = obs.ego_xy + offset * torch.stack([c, s], -1)
        v = c * obs.ego_vel[:, 0] + s * obs.ego_vel[:, 1]  # longitudinal (body_velocity's first component)
        v_abs = v.abs()
        cu, su = plan_heading_unit(plan)
        rx, ry = reference_xy(plan, offset, (cu, su))
        ld = (g.lookahead_gain * v_abs + g.lookahead_base).clamp(g.lookahead_min, g.lookahead_max)
        target, dist = lookahead_point_xy(rx, ry, point, c, s, ld)
        self._ki = g.k_cross * v_abs / ld**3
        n = g.speed_preview
        m = min(plan.shape[1], max(2 * n, 1) + 1)  # only the first 2 n speeds are used: cut before the norm
        speeds = planned_speed_xy(rx[:, :m], ry[:, :m])
        v_ref = speeds[:, :n].mean(1)
        a_ff = (speeds[:, n : 2 * n].mean(1) - v_ref) / (n * DT) if speeds.shape[1] >= 2 * n else torch.zeros_like(v_ref)
        # along-track error: where the plan expects the point now (first pose moved back by one step)
        h0 = torch.stack([cu[:, 0], su[:, 0]], -1)
        expected = torch.stack([rx[:, 0], ry[:, 0]], -1) - speeds[:, 0, None] * DT * h0
        station = ((expected - point) * h0).sum(-1)
        cross = ((point - expected) * torch.stack([-h0[:, 1], h0[:, 0]], -1)).sum(-1)  # left of the plan positive
        # the preview mean v_ref lies about 0.35 s ahead: with a_ff on top it leads the plan, which gets the truck
        # going again after a stop in time (its jerk limit, from the ego's own acceleration, keeps the braking smooth)
        v_cmd = (v_ref + g.k_station * station).clamp_min(0.0)
        stopping = (v_ref <= g.stop_speed) & (v_abs <= g.stop_speed + 0.3)
        moving = obs.active & (v_abs > 0.5)
        self._cross = torch.where(moving, (self._cross + cross * DT).clamp(-g.cross_integral_max, g.cross_integral_max), self._cross)
        return target, dist, v, v_cmd, a_ff, stopping

    def _accel(self, v, v_cmd, a_ff, active):
        g = self.gains
        err = v_cmd - v
        self._integral = torch.where(active, (self._integral + err * DT).clamp(-g.integral_max, g.integral_max), self._integral)
        a = (g.kp * err + g.ki * self._integral + a_ff).clamp(g.accel_min, g.accel_max)
        step = g.jerk_max * DT
        a = torch.minimum(torch.maximum(a, self._a_prev - step), self._a_prev + step)
        self._a_prev = torch.where(active, a, self._a_prev)
        return a

    def _curvature(self, target, dist):
        """Pure pursuit ``2 sin(alpha) / l_d`` plus the cross-track integral term."""
        safe = dist.clamp_min(1e-3)
        pp = torch.where(dist > 0.5, 2.0 * target[:, 1] / (safe * safe), torch.zeros_like(dist))
        return pp - self._ki * self._cross

    # ----- truck ---------------------------------------------------------------------------------------
    def _det(self, obs: Observation, plan: torch.Tensor) -> torch.Tensor:
        p = obs.vehicle_params
        x_f, x_r = p.axle_x[0], p.axle_x[2]
        x0 = 0.5 * (x_f + x_r)  # FRO pivot ahead of the CoG
        target, dist, v, v_cmd, a_ff, stopping = self._track(obs, plan, x0 - p.cog_to_center)
        kappa = self._curvature(target, dist)
        delta = torch.atan(0.5 * (x_f - x_r) * kappa).clamp(-p.steer_max, p.steer_max)
        delta = torch.where(dist > 0.5, delta, obs.control_prev[:, 6])  # hold when on top of the target
        a = self._accel(v, v_cmd, a_ff, obs.active)
        resist = p.rolling_resistance * p.mass * p.gravity + 0.5 * p.air_density * p.drag_coefficient * p.frontal_area * v * v.abs()
        force = p.mass * a + torch.where(v > 0.05, resist, torch.zeros_like(resist))
        torque = (force * p.wheel_radius / 6.0).clamp(-p.torque_brake_max, p.torque_drive_max)
        torque = torch.where(stopping, torch.full_like(torque, -0.5 * p.torque_brake_max), torque)
        self._integral = torch.where(stopping, torch.zeros_like(self._integral), self._integral)
        z = torch.zeros_like(delta)
        return expand_action("A4", torch.stack([torque, delta, z, -delta], dim=-1))

    # ----- car -----------------------------------------------------------------------------------------
    def _car(self, obs: Observation, plan: torch.Tensor) -> torch.Tensor:
        p = obs.vehicle_params
        target, dist, v, v_cmd, a_ff, stopping = self._track(obs, plan, -p.rear_axle_to_center)
        kappa = self._curvature(target, dist)
        steer_now = obs.vehicle_state[:, 4]
        delta = torch.atan(p.wheelbase * kappa).clamp(-p.max_steering_angle, p.max_steering_angle)
        delta = torch.where(dist > 0.5, delta, steer_now)
        a = self._accel(v, v_cmd, a_ff, obs.active)
        a = torch.where(stopping, -0.5 * v, a)
        return torch.stack([a, (delta - steer_now) / DT], dim=-1)
