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
"""

from __future__ import annotations

import torch

from ... import _kernels
from ...control.lqr import LQRParams, fit_profiles, lqr_feedback, velocity_system
from ...vehicle.bicycle import KinematicBicycle
from . import _pdm_kernels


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
