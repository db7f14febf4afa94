"""nuPlan's kinematic bicycle model, batched: the "nuPlan car" reference vehicle and PDM-Closed's motion model.

Exactly nuPlan's ``KinematicBicycleModel`` (``controller/motion_model/kinematic_bicycle.py``; see
``reference/nuplan-evaluation.md`` section 3.2).  The reference point is the **rear axle**.

State ``(B, 6)``: ``x, y`` rear-axle position (m), ``heading`` (rad), ``v`` forward speed (m/s), ``steer``
front-wheel angle (rad), ``accel`` longitudinal acceleration (m/s^2).  Command ``(B, 2)``: ``accel``
(m/s^2) and ``steer_rate`` (rad/s).  One step of ``dt``:

1. first-order lags: ``a' = a + dt/(dt + tau_a) (a_cmd - a)``; ``d_ideal = d + dt * d_rate_cmd``;
   ``d' = d + dt/(dt + tau_d) (d_ideal - d)``; ``d_rate' = (d' - d) / dt``;
2. forward Euler from the old state: ``x += v cos(psi) dt``, ``y += v sin(psi) dt``,
   ``psi += v tan(d) / L dt`` (wrapped to [-pi, pi) when ``wrap_heading``), ``v += a' dt``,
   ``d = clip(d + d_rate' dt, +-max_steering_angle)``, ``accel = a'``.

There is no velocity clipping (v can become negative), as in nuPlan.
"""

from __future__ import annotations

import torch

from ..geometry import wrap_angle
from .params import BicycleParams

X, Y, HEADING, V, STEER, ACCEL = range(6)


class KinematicBicycle:
    """Batched kinematic bicycle with nuPlan's lags; any leading dimensions, any device/dtype."""

    def __init__(self, params: BicycleParams | None = None, wrap_heading: bool = True):
        self.params = params or BicycleParams()
        self.wrap_heading = wrap_heading

    def step(self, state: torch.Tensor, command: torch.Tensor, dt: float) -> torch.Tensor:
        """Next state ``(..., 6)`` after ``dt`` seconds for ``state`` ``(..., 6)`` and ``command`` ``(..., 2)``."""
        if state.shape[-1:] != (6,) or command.shape[-1:] != (2,):
            raise ValueError(f"bicycle state must be (..., 6) and command (..., 2), got {tuple(state.shape)} and "
                             f"{tuple(command.shape)}")
        if not dt > 0:
            raise ValueError(f"bicycle step needs dt > 0, got {dt!r}")
        p = self.params
        x, y, psi, v, d, a = state.unbind(-1)
        a_cmd, rate_cmd = command.unbind(-1)
        a_new = a + dt / (dt + p.accel_time_constant) * (a_cmd - a)
        d_ideal = d + dt * rate_cmd
        d_lag = d + dt / (dt + p.steering_time_constant) * (d_ideal - d)
        rate = (d_lag - d) / dt
        x = x + v * torch.cos(psi) * dt
        y = y + v * torch.sin(psi) * dt
        psi = psi + v * torch.tan(d) / p.wheelbase * dt
        if self.wrap_heading:
            psi = wrap_angle(psi)
        v = v + a_new * dt
        d = torch.clamp(d + rate * dt, -p.max_steering_angle, p.max_steering_angle)
        return torch.stack((x, y, psi, v, d, a_new), -1)

    def yaw_rate(self, state: torch.Tensor) -> torch.Tensor:
        """``v tan(steer) / L`` ``(...)``, rad/s (nuPlan's angular velocity of the stepped state)."""
        return state[..., V] * torch.tan(state[..., STEER]) / self.params.wheelbase

    def rollout(self, state0: torch.Tensor, commands: torch.Tensor, dt: float) -> torch.Tensor:
        """States ``(B, N + 1, 6)`` for commands ``(B, N, 2)`` applied for ``dt`` each."""
        states = [state0]
        for n in range(commands.shape[-2]):
            states.append(self.step(states[-1], commands[..., n, :], dt))
        return torch.stack(states, -2)
