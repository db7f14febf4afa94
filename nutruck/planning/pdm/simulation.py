"""PDM-Closed's simulation of its proposals: nuPlan's LQR tracker and kinematic bicycle, every proposal of every
scenario in one batch (tuplan_garage ``pdm_simulator.py``, ``batch_lqr.py``, ``batch_kinematic_bicycle.py``).

The tracker's speed and curvature profiles are fitted once per proposal over its whole 4 s (the devkit's fit,
:func:`nutruck.control.lqr.fit_profiles`, with tuplan_garage's difference matrix: its speed fit penalises the
accelerations themselves where the devkit's penalises their differences, ``nutruck.control.lqr._banded``); at
step i the reference is the proposal's pose i, the speed profile at ``min(i + 10, M - 1)`` and the curvature
profile over the 10 steps from i (held at its value at the reference index past it); the feedback is the
devkit tracker's (:func:`nutruck.control.lqr.lqr_feedback`).
The tracker keeps its own wheelbase (``lqr`` in ``controllers.yaml``, the Pacifica's, as tuplan_garage's
``BatchLQRTracker`` does: only its motion model takes the ego's); the bicycle is the ego's
(:class:`nutruck.vehicle.bicycle.KinematicBicycle`).

The option ``simulate: det`` (``planners.yaml``; off by default, so that PDM-Closed is the paper's) simulates the
proposals with the truck itself instead (:func:`simulate_det`): the DET (:class:`nutruck.vehicle.det.DETModel`,
the engine's model, 10 Euler substeps per 0.1 s) driven by the truck's tracking controller (iLQR or iLQR-S,
:mod:`nutruck.control.ilqr`), every proposal of every scenario as one batch of ``B N`` virtual trucks.
"""

from __future__ import annotations

import dataclasses

import torch

from ... import _kernels
from ...control.lqr import LQRParams, fit_profiles, lqr_feedback, velocity_system
from ...datatypes.interfaces import Controller, Observation
from ...scenario.schema import DT
from ...vehicle.bicycle import KinematicBicycle
from ...vehicle.det import DETModel
from ...vehicle.poses import det_pose_from_state
from . import _pdm_kernels

DET_CONTROLLERS = ("ilqr", "ilqr-s")
"""The controllers :func:`simulate_det` can drive: they read only the ego's own fields of the observation."""


def simulate(poses: torch.Tensor, state0: torch.Tensor, model: KinematicBicycle, lqr: LQRParams, fast: bool = True) -> torch.Tensor:
    """States ``(B, N, M + 1, 6)`` (rear axle ``x, y, heading, v, steer, accel``) tracking rear-axle ``poses``
    ``(B, N, M + 1, 3)`` at 0.1 s from ``state0`` ``(B, 6)``.  On the CPU (``fast``) a C kernel runs the fit and the
    steps (:mod:`._pdm_kernels`: libm's cos / sin / tan, the curvature fit's normal equations in closed form and
    by Cholesky, so equal to the torch code to rounding)."""
    B, N, M1, _ = poses.shape
    M = M1 - 1
    flat = poses.reshape(B * N, M1, 3)
    H = lqr.tracking_horizon
    state = state0[:, None].expand(B, N, 6).reshape(B * N, 6)
    if M > 1 and _kernels.takes("pdm_simulate", flat, state, when=fast):
        minv = velocity_system(M, lqr.discretization_time, lqr.jerk_penalty, str(poses.device), tuplan=True)
        return _pdm_kernels.simulate(flat, state, lqr, model.params, model.wrap_heading, minv=minv).view(B, N, M1, 6)
    v_prof, k_prof = fit_profiles(flat, lqr, tuplan=True)  # (BN, M)
    out = [state]
    dt = lqr.discretization_time
    for i in range(M):
        ref_idx = min(i + H, M - 1)
        v_ref = v_prof[:, ref_idx]
        kappa = k_prof[:, i:ref_idx]
        if kappa.shape[1] < H:
            kappa = torch.cat([kappa, k_prof[:, ref_idx:ref_idx + 1].expand(-1, H - kappa.shape[1])], 1)
        u = lqr_feedback(state, flat[:, i], v_ref, kappa, lqr)
        state = model.step(state, u, dt)
        out.append(state)
    return torch.stack(out, 1).view(B, N, M1, 6)


def simulate_det(poses: torch.Tensor, steps: int, state0: torch.Tensor, obs: Observation, model: DETModel,
                 controller: Controller) -> torch.Tensor:
    """States ``(B, N, steps + 1, 6)`` in :func:`simulate`'s layout (rear axle ``x, y, heading``, longitudinal speed,
    the front wheels' steering angle, the rear axle's longitudinal acceleration; row 0 is ``state0`` ``(B, 6)``, the
    bicycle's) of the DET tracking the box-centre poses ``poses`` ``(B, N, P, 3)`` (pose j at ``t + 0.1 j``, P >
    ``steps`` + the controller's horizon) from the truck's state now (``obs.vehicle_state``, ``obs.control_prev``).

    At step i every one of the ``B N`` virtual trucks asks ``controller`` for its control with the plan ``poses[...,
    i + 1:, :]`` anchored at pose i, in an observation of the ``B N`` trucks (their ego fields; step ``obs.step + i``,
    so that only a window's first step starts in the steady state of its first command, as the engine does; the
    other fields stay the scenarios'), and the DET advances 0.1 s: what the engine does to the truck.  The
    controller is reset first (no warm start from the last plan).  A non-finite control keeps the last one."""
    B, N, P, _ = poses.shape
    f64 = dict(dtype=torch.float64, device=poses.device)
    rep = lambda x: x.repeat_interleave(N, 0)  # noqa: E731  (B, ...) -> (B N, ...), proposal fastest
    flat = poses.to(**f64).reshape(B * N, P, 3)
    p = model.params
    state = rep(obs.vehicle_state.to(**f64))
    u_prev = rep(obs.control_prev.to(**f64))
    accel = rep(obs.ego_accel.to(**f64))
    active = rep(obs.active)
    size, r2c = rep(obs.ego_size.to(**f64)), rep(obs.rear_axle_to_center.to(**f64))
    rear_x = float(p.axle_x[2])  # the rear axle along the body x axis from the CoG
    controller.reset(obs.batch)
    out = [rep(state0.to(**f64))]
    for i in range(steps):
        pose = det_pose_from_state(state, p.cog_to_center)
        vobs = dataclasses.replace(
            obs, step=obs.step + i, time_s=rep(obs.time_s.to(**f64)) + i * DT, active=active, ego_xy=pose["xy"],
            ego_heading=pose["heading"], ego_vel=pose["vel"], ego_yaw_rate=pose["yaw_rate"], ego_accel=accel, ego_size=size,
            rear_axle_to_center=r2c, vehicle_state=state, control_prev=u_prev, ego_ltr=None, ego_wheel_load=None)
        u = controller.control(vobs, flat[:, i + 1:], flat[:, i]).to(**f64)
        u = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, u_prev)
        if i == 0 and obs.step == 0:  # the engine starts a window in the steady state of its first command
            u_prev = model.clip_controls(u, u)
        r = model.advance(state, u_prev, u)
        wz, wz_prev = r.states[:, -1, 2], (r.states[:, -2, 2] if r.states.shape[1] > 1 else state[:, 2])
        wz_dot = (wz - wz_prev) / p.dt
        a_cog = r.accel[:, -1]
        accel = a_cog + torch.stack([-wz * wz * p.cog_to_center, wz_dot * p.cog_to_center], -1)  # the box centre's
        state, u_prev = r.state, r.control
        h = state[:, 5]
        rear = state[:, 3:5] + rear_x * torch.stack([h.cos(), h.sin()], -1)
        a_rear = a_cog[:, 0] - wz * wz * rear_x
        out.append(torch.stack([rear[:, 0], rear[:, 1], h, state[:, 0], u_prev[:, 6], a_rear], -1))
    return torch.stack(out, 1).view(B, N, steps + 1, 6)
