"""nuPlan's LQR tracker for the car (the devkit's ``LQRTracker``, the default of its two-stage controller), batched.

For the kinematic-bicycle car (:class:`nutruck.vehicle.bicycle.KinematicBicycle`); reference
``nuplan-evaluation.md`` section 3.2 gives every parameter.  Each step, for every scenario at once:

1. The trajectory's rear-axle poses at 0.1 s from now to its end: the anchor (the plan's pose now) and the
   planned poses, moved from the box centre back to the rear axle.
2. Regularised least squares, as the devkit: the initial speed and the acceleration profile from the xy
   displacements (jerk penalty 1e-4 on the acceleration differences), then the initial curvature and the
   curvature-rate profile from the heading displacements and that speed profile (curvature-rate penalty
   1e-2, 1e-10 on the initial curvature).  The first system's matrix is the same for every trajectory of
   a length (its entries are sums of ``cos^2 + sin^2``), so it is factored once; the second depends on the
   speeds and is solved per scenario.
3. Reference speed: the fitted profile 1 s ahead (``tracking_horizon`` x 0.1 s); curvature profile over
   the next 10 steps.
4. Near a stop (both the reference and the current speed at most 0.2 m/s): ``a = -0.5 (v - v_ref)``, no
   steering rate.  Otherwise one-step LQR: longitudinal ``a = -(B Q B + R)^-1 B Q (v - v_ref)`` with
   ``B = 10 x 0.1``; lateral on the error ``[lateral, heading, steering]`` composed over 10 Euler steps of
   ``e_lat += v dt e_psi``, ``e_psi += v dt (delta / L - kappa)``, ``delta += dt u`` with the speeds of the
   constant-acceleration profile, the heading and steering errors wrapped.

The command is ``(acceleration, steering rate)``, applied by the engine's kinematic bicycle.  Float64 inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from ..datatypes.interfaces import Controller, Observation
from ..geometry import wrap_angle
from ..scenario.schema import DT
from .config import controller_params


@dataclass(frozen=True)
class LQRParams:
    """The devkit's ``lqr_tracker.yaml`` (and the Pacifica's wheelbase, which the yaml does not set)."""

    q_longitudinal: float
    r_longitudinal: float
    q_lateral: tuple[float, float, float]
    r_lateral: float
    discretization_time: float
    tracking_horizon: int
    jerk_penalty: float
    curvature_rate_penalty: float
    initial_curvature_penalty: float
    stopping_proportional_gain: float
    stopping_velocity: float
    wheelbase: float


def _banded(n: int, dtype, device, tuplan: bool = False) -> torch.Tensor:
    """``(n, n + 1)``: ``[x_2 - x_1, ..., x_{n+1} - x_n]``.  ``tuplan``: the matrix that tuplan_garage's
    ``_make_banded_difference_matrix`` (``batch_lqr_utils.py``, PDM's batched tracker) computes, ``D[:, 1:] = I``
    then ``D[:, :-1] = -I``: the second assignment overwrites the +1 of every row but the last, so its rows are
    ``[-x_1, ..., -x_{n-1}, x_{n+1} - x_n]`` (PDM's "jerk" penalty weighs the accelerations themselves)."""
    D = torch.zeros(n, n + 1, dtype=dtype, device=device)
    i = torch.arange(n, device=device)
    D[i, i + 1] = 1.0
    if tuplan:
        D[i[:-1], i[:-1] + 1] = 0.0
    D[i, i] = -1.0
    return D


@lru_cache(maxsize=16)
def velocity_system(M: int, dt: float, jerk_penalty: float, device: str, tuplan: bool = False) -> torch.Tensor:
    """``(M, M)`` the inverse of ``A'A + jerk R'R`` of the speed fit for M displacements (A'A in closed form:
    ``A'A[i, j] = (M - max(i, j)) dt^(2 + [i > 0] + [j > 0])`` since every row pair holds ``cos h, sin h``);
    ``tuplan``: with the difference matrix of PDM-Closed's batched tracker (:func:`_banded`)."""
    f = dict(dtype=torch.float64, device=device)
    idx = torch.arange(M, device=device)
    pw = 2 + (idx[:, None] > 0).long() + (idx[None, :] > 0).long()
    AtA = (M - torch.maximum(idx[:, None], idx[None, :])).to(torch.float64) * dt ** pw.to(torch.float64)
    Dm = _banded(M - 2, **f, tuplan=tuplan)
    R = torch.cat([torch.zeros(M - 2, 1, **f), Dm], 1)
    return torch.linalg.inv(AtA + jerk_penalty * R.T @ R)


def fit_profiles(poses: torch.Tensor, p: LQRParams, tuplan: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Speed ``(B, M)`` and curvature ``(B, M)`` profiles of rear-axle poses ``(B, M + 1, 3)`` at 0.1 s, by the
    devkit's two regularised least-squares fits (``get_velocity_curvature_profiles_with_derivatives_from_poses``);
    ``tuplan``: the speed fit of PDM-Closed's batched tracker (:func:`velocity_system`)."""
    B, M1, _ = poses.shape
    M = M1 - 1
    dt = p.discretization_time
    d = poses[:, 1:] - poses[:, :-1]
    dxy = d[..., :2]
    dpsi = wrap_angle(d[..., 2])
    h = poses[:, :-1, 2]
    proj = torch.cos(h) * dxy[..., 0] + torch.sin(h) * dxy[..., 1]  # (B, M): rows 2k, 2k+1 of A' y, summed
    # A'y: column 0 takes every displacement (dt), column j >= 1 the displacements k >= j (dt^2)
    tail = proj.flip(-1).cumsum(-1).flip(-1)  # sum_{k >= j}
    Aty = torch.cat([tail[:, :1] * dt, tail[:, 1:] * dt * dt], -1)
    x = (velocity_system(M, dt, p.jerk_penalty, str(poses.device), tuplan) @ Aty[..., None])[..., 0]
    v0, acc = x[:, 0], x[:, 1:]
    v = torch.cat([v0[:, None], v0[:, None] + torch.cumsum(acc * dt, -1)], -1)  # (B, M)
    # curvature: A = lower-triangular ones, column 0 = v dt, rows >= 1 scaled by v dt^2 from column 1
    A = torch.tril(torch.ones(M, M, dtype=poses.dtype, device=poses.device)).expand(B, M, M).clone()
    A[:, :, 0] = v * dt
    A[:, 1:, 1:] *= (v[:, 1:] * dt * dt)[..., None]
    Q = p.curvature_rate_penalty * torch.eye(M, dtype=poses.dtype, device=poses.device)
    Q[0, 0] = p.initial_curvature_penalty
    At = A.transpose(1, 2)
    x2, _ = torch.linalg.solve_ex(At @ A + Q, (At @ dpsi[..., None]))
    x2 = x2[..., 0]
    kappa = torch.cat([x2[:, :1], x2[:, :1] + torch.cumsum(x2[:, 1:] * dt, -1)], -1)
    return v, kappa


def lqr_commands(state: torch.Tensor, poses: torch.Tensor, p: LQRParams) -> torch.Tensor:
    """``(B, 2)`` acceleration and steering rate for car states ``(B, 6)`` (rear axle ``x, y, heading, v,
    steering, accel``) tracking rear-axle poses ``(B, M + 1, 3)`` at 0.1 s from now."""
    N = p.tracking_horizon
    v_prof, k_prof = fit_profiles(poses, p)
    v_ref = v_prof[:, N]  # the profile's time N dt ahead (the devkit interpolates at exactly that grid time)
    return lqr_feedback(state, poses[:, 0], v_ref, k_prof[:, :N], p)


def lqr_feedback(state: torch.Tensor, ref: torch.Tensor, v_ref: torch.Tensor, kappa: torch.Tensor, p: LQRParams) -> torch.Tensor:
    """``(B, 2)`` acceleration and steering rate for car states ``(B, 6)``, from the reference pose now ``ref``
    ``(B, 3)`` (rear axle), the reference speed ``v_ref`` ``(B,)`` and the curvature profile ``kappa`` ``(B, N)``
    over the tracking horizon: steps 4-5 of the tracker (:func:`lqr_commands` after its fit; PDM-Closed's
    batched tracker calls it with profiles fitted once per proposal, ``nutruck.planning.pdm.simulation``)."""
    N, dt = p.tracking_horizon, p.discretization_time
    # the error now, in the trajectory's frame at the current time
    dx, dy = state[:, 0] - ref[:, 0], state[:, 1] - ref[:, 1]
    e_lat = -dx * torch.sin(ref[:, 2]) + dy * torch.cos(ref[:, 2])
    e_psi = wrap_angle(state[:, 2] - ref[:, 2])
    v0, delta = state[:, 3], state[:, 4]
    stop = (v_ref <= p.stopping_velocity) & (v0 <= p.stopping_velocity)
    # longitudinal one-step LQR: v_N = v_0 + (N dt) a
    Bl = N * dt
    accel = -(Bl * p.q_longitudinal / (Bl * p.q_longitudinal * Bl + p.r_longitudinal)) * (v0 - v_ref)
    # lateral: compose the N steps with the constant-acceleration speeds.  The step matrices are unit upper
    # triangular (e_lat += a_k e_psi, e_psi += b_k delta + c_k), so the composition has a closed form in
    # exclusive cumulative sums (the same values as multiplying the N matrices, up to rounding)
    vs = v0[:, None] + accel[:, None] * dt * torch.arange(N, dtype=state.dtype, device=state.device)  # (B, N)
    a_k = vs * dt
    b_k = vs * dt / p.wheelbase
    c_k = -vs * kappa[:, :N] * dt
    excl = lambda x: torch.cumsum(x, -1) - x  # noqa: E731  (sum over j < k)
    Bk, Ck = excl(b_k), excl(c_k)
    # zero input: e_psi_k = e_psi + delta B_k + C_k; e_lat_N = e_lat + sum_k a_k e_psi_k
    err_lat = e_lat + e_psi * a_k.sum(-1) + delta * (a_k * Bk).sum(-1) + (a_k * Ck).sum(-1)
    err_psi = e_psi + delta * b_k.sum(-1) + c_k.sum(-1)
    err_delta = delta
    # unit input from zero: delta_k = k dt, e_psi_k = sum_{j < k} b_j j dt, e_lat_N = sum_k a_k e_psi_k
    kdt = dt * torch.arange(N, dtype=state.dtype, device=state.device)
    psi_k = excl(b_k * kdt)
    b_lat, b_psi, b_delta = (a_k * psi_k).sum(-1), (b_k * kdt).sum(-1), torch.full_like(e_lat, N * dt)
    err_psi, err_delta = wrap_angle(err_psi), wrap_angle(err_delta)
    q0, q1, q2 = p.q_lateral
    gain = q0 * b_lat * b_lat + q1 * b_psi * b_psi + q2 * b_delta * b_delta + p.r_lateral  # (B,)
    rate = -(q0 * b_lat * err_lat + q1 * b_psi * err_psi + q2 * b_delta * err_delta) / gain
    accel = torch.where(stop, -p.stopping_proportional_gain * (v0 - v_ref), accel)
    rate = torch.where(stop, torch.zeros_like(rate), rate)
    return torch.stack([accel, rate], -1)


class LQRController(Controller):
    """nuPlan's LQR tracker for the car (``vehicle = 'car'``), the devkit's defaults."""

    vehicle = "car"
    name = "lqr"

    def __init__(self, params: LQRParams | None = None):
        self.params = params if params is not None else controller_params(self.name, LQRParams)

    def control(self, obs: Observation, plan: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
        d = float(obs.rear_axle_to_center[0]) if obs.batch_size else 0.0
        poses = torch.cat([anchor[:, None], plan], 1).to(**f64)
        rear = poses[..., :2] - d * torch.stack([torch.cos(poses[..., 2]), torch.sin(poses[..., 2])], -1)
        poses = torch.cat([rear, poses[..., 2:]], -1)
        if not math.isclose(self.params.discretization_time, DT):
            raise ValueError(f"the LQR tracker resamples at the plan's 0.1 s; discretization_time {self.params.discretization_time}")
        u = lqr_commands(obs.vehicle_state.to(**f64), poses, self.params)
        return u.to(obs.ego_xy.dtype)
