"""Conversions between a vehicle's own state and its box-centre pose: the DET's CoG state and the car's
rear-axle state.  The engine, the controllers and the planners all convert through these.

DET state ``[vx, vy, wz, px, py, psi]`` at the CoG (:mod:`nutruck.vehicle.det`), the box centre
``cog_to_center`` metres ahead of the CoG along the heading; car state ``[x, y, heading, v, steering,
accel]`` at the rear axle (:mod:`nutruck.vehicle.bicycle`), the box centre ``rear_axle_to_center`` ahead.
Every function is batched over leading dimensions and keeps the device and dtype of its inputs.
"""

from __future__ import annotations

import torch

from ..geometry import unit


def body_velocity(vel: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` map-frame velocity expressed in the vehicle frame (longitudinal, lateral)."""
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], dim=-1)


# ----- DET: state at the CoG <-> box-centre pose --------------------------------------------------------


def det_state_from_pose(xy: torch.Tensor, heading: torch.Tensor, vel: torch.Tensor, yaw_rate: torch.Tensor, cog_to_center: float) -> torch.Tensor:
    """``(..., 6)`` DET state [vx, vy, wz, px, py, psi] at the CoG from a box-centre pose and velocity
    (rigid body: v_cog = v_centre + w x (cog - centre), cog = centre - cog_to_center * heading)."""
    vb = body_velocity(vel, heading)
    vy = vb[..., 1] - yaw_rate * cog_to_center
    cog = xy - cog_to_center * unit(heading)
    return torch.stack([vb[..., 0], vy, yaw_rate, cog[..., 0], cog[..., 1], heading], dim=-1)


def det_pose_from_state(state: torch.Tensor, cog_to_center: float) -> dict[str, torch.Tensor]:
    """Box-centre ``xy (..., 2)``, ``heading (...)``, map-frame ``vel (..., 2)``, ``yaw_rate (...)`` of
    DET states ``(..., 6)``."""
    vx, vy, wz, psi = state[..., 0], state[..., 1], state[..., 2], state[..., 5]
    c, s = torch.cos(psi), torch.sin(psi)
    xy = state[..., 3:5] + cog_to_center * torch.stack([c, s], dim=-1)
    vy_c = vy + wz * cog_to_center  # body-frame velocity of the box centre: (vx, vy_c)
    vel = torch.stack([c * vx - s * vy_c, s * vx + c * vy_c], dim=-1)  # rotated into the map frame
    return {"xy": xy, "heading": psi, "vel": vel, "yaw_rate": wz}


# ----- car: rear-axle state <-> box-centre pose ---------------------------------------------------------


def car_state_from_pose(xy: torch.Tensor, heading: torch.Tensor, vel: torch.Tensor, rear_axle_to_center: float) -> torch.Tensor:
    """``(..., 6)`` kinematic-bicycle state [x, y, heading, v, steering, accel] at the rear axle from a
    box-centre pose (v: the longitudinal velocity; steering and acceleration 0, as nuPlan starts)."""
    rear = xy - rear_axle_to_center * unit(heading)
    v = body_velocity(vel, heading)[..., 0]
    z = torch.zeros_like(v)
    return torch.stack([rear[..., 0], rear[..., 1], heading, v, z, z], dim=-1)


def car_pose_from_state(state: torch.Tensor, wheelbase: float, rear_axle_to_center: float) -> dict[str, torch.Tensor]:
    """Box-centre pose, map-frame velocity (no slip at the rear axle) and yaw rate ``v tan(delta) / L``."""
    psi, v, delta = state[..., 2], state[..., 3], state[..., 4]
    wz = v * torch.tan(delta) / wheelbase
    h = unit(psi)
    n = torch.stack([-h[..., 1], h[..., 0]], dim=-1)
    xy = state[..., 0:2] + rear_axle_to_center * h
    vel = v[..., None] * h + (wz * rear_axle_to_center)[..., None] * n
    return {"xy": xy, "heading": psi, "vel": vel, "yaw_rate": wz}
