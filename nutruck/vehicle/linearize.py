"""The DET linearised over one 10 Hz control interval, in closed form: what model-based controllers (iLQR,
iLQR-S) need, at the cost of a few extra multiplications per substep instead of autograd in their loop.

:func:`linearize_interval` runs the interval exactly as :meth:`nutruck.vehicle.det.DETModel.advance` does
(``S`` forward-Euler substeps, the control ramped from ``u_prev`` to ``u_next``, the standstill projection
``vx >= 0``; no actuator limits: the caller keeps its controls feasible) and carries the derivatives along
by forward-mode tangents written out by hand (:func:`_forces_tangent` is the derivative of
:func:`nutruck.vehicle.det._forces`, line for line).  The controls are those of an action pattern, a
linear map ``u12 = E a`` (:func:`pattern_basis`; A4 for the iLQR controllers), so the tangents have
``3 + k`` local directions per substep: ``vx, vy, wz`` and the ``k`` action components.

Per substep ``j`` (start state ``s_j``, control ``u(j) = u_prev + (j / S) (u_next - u_prev)``):

* ``J_s = df/ds`` ``(6, 6)`` and ``J_a = df/da`` ``(6, k)`` of the state derivative ``f``;
* ``Phi_{j+1} = Phi_j + dt (J_s Phi_j + J_a [0, (1 - j/S) I, (j/S) I])``, ``Phi_j = ds_j / d(s_0, a_prev,
  a_next)`` ``(6, 6 + 2k)``, ``Phi_0 = [I, 0, 0]``; a row of ``vx`` clamped to 0 by the projection is zeroed;
* the signed load-transfer ratio ``r_j = sum_left Fz - sum_right Fz / sum Fz`` (``LTR = |r|``) and its
  gradient ``dr_j / d(s_0, a_prev, a_next)`` ``(6 + 2k,)``, for the LTR penalties of iLQR-S.

Checked against autograd (:meth:`~nutruck.vehicle.det.DETModel.interval_jacobians`) and finite
differences in ``tests/test_linearize.py``.  Batched over a leading dimension, on any device and dtype.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .. import _kernels
from .actions import ACTION_DIMS, expand_action
from .det import _Consts


class IntervalLinearization(NamedTuple):
    """One control interval of B scenarios, actions of dimension k, S substeps."""

    state: torch.Tensor
    """``(B, 6)`` the state after the interval (equal to :meth:`DETModel.advance`'s, without its limits)."""
    d_state: torch.Tensor
    """``(B, 6, 6)`` d state' / d state."""
    d_prev: torch.Tensor
    """``(B, 6, k)`` d state' / d a_prev."""
    d_next: torch.Tensor
    """``(B, 6, k)`` d state' / d a_next."""
    ratio: torch.Tensor
    """``(B, S)`` the signed load-transfer ratio at each substep (``ltr = ratio.abs()``)."""
    d_ratio: torch.Tensor
    """``(B, S, 6 + 2k)`` its gradient with respect to ``(state, a_prev, a_next)``."""


def pattern_basis(pattern: str, like: torch.Tensor) -> torch.Tensor:
    """``(12, k)`` the linear map from an action of ``pattern`` to the 12 wheel controls (A12, A4, A2-FRO;
    A2-RWL is not linear and has no basis)."""
    if pattern == "A2-RWL":
        raise ValueError("the A2-RWL pattern (atan of the steering angle) is not linear; linearise in A12 or A4")
    k = ACTION_DIMS[pattern]
    return expand_action(pattern, torch.eye(k, dtype=like.dtype, device=like.device)).T.contiguous()


def _forces_tangent(vx, vy, wz, torque, cos_d, sin_d, basis: torch.Tensor, k: _Consts):
    """The derivatives of :func:`~nutruck.vehicle.det._forces` (``ax, ay, wz_dot`` and the signed load
    ratio) with respect to ``(vx, vy, wz, a)``, ``a`` the action of ``basis`` ``(12, k)``.

    ``vx, vy, wz`` ``(B, 1)``, per-wheel ``torque, cos_d, sin_d`` ``(B, 6)``.  Returns the values ``ax, ay,
    wz_dot, ratio`` ``(B, 1)`` and their tangents ``(B, 3 + k)`` each (the ``vx, vy, wz`` directions first)."""
    dtype, dev = vx.dtype, vx.device
    nk = basis.shape[1]
    P = 3 + nk
    c, s = cos_d, sin_d
    # constant tangents of the inputs: (6, P) per wheel, (P,) per scalar
    e = torch.eye(P, dtype=dtype, device=dev)
    d_vx, d_vy, d_wz = e[0], e[1], e[2]
    zeros3 = torch.zeros(6, 3, dtype=dtype, device=dev)
    dT = torch.cat([zeros3, basis[:6]], 1)  # (6, P)
    dd = torch.cat([zeros3, basis[6:]], 1)
    xw, yw = k.x[:, None], k.y[:, None]
    d_vwx = d_vx - yw * d_wz  # (6, P)
    d_vwy = d_vy + xw * d_wz

    # the forward values, exactly as _forces computes them
    vwx = vx - wz * k.y
    vwy = vy + wz * k.x
    v_long = c * vwx + s * vwy
    v_lat = c * vwy - s * vwx
    den = torch.clamp(v_long.abs(), min=k.v_floor)
    alpha = torch.atan2(-v_lat, den)
    ba = k.B * (alpha + k.Sh)
    g = ba - k.E * (ba - torch.atan(ba))
    f_alpha = k.D * torch.sin(k.C * torch.atan(g)) + k.Sv
    sat = torch.clamp(v_long * (1.0 / k.v_fric), -1.0, 1.0)
    f_drive = torch.clamp(torque, min=0.0) * k.inv_r + torch.clamp(torque, max=0.0) * (k.inv_r * sat)
    cr_sat = k.cr * sat
    rc, rs = cr_sat * c, cr_sat * s
    px_ = (f_drive * c - f_alpha * s).sum(-1, keepdim=True) - k.drag * vx * vx.abs()
    py_ = (f_drive * s + f_alpha * c).sum(-1, keepdim=True)
    a11 = k.m + (rc * k.kx).sum(-1, keepdim=True)
    a12 = (rc * k.ky).sum(-1, keepdim=True)
    a21 = (rs * k.kx).sum(-1, keepdim=True)
    a22 = k.m + (rs * k.ky).sum(-1, keepdim=True)
    b1 = px_ - (rc * k.fs).sum(-1, keepdim=True)
    b2 = py_ - (rs * k.fs).sum(-1, keepdim=True)
    inv_det = 1.0 / (a11 * a22 - a12 * a21)
    ax = (a22 * b1 - a12 * b2) * inv_det
    ay = (a11 * b2 - a21 * b1) * inv_det
    fz = k.fs + k.kx * ax + k.ky * ay
    f_long = f_drive - cr_sat * fz
    fx = f_long * c - f_alpha * s
    fy = f_long * s + f_alpha * c
    wz_dot = (k.x * fy - k.y * fx).sum(-1, keepdim=True) * (1.0 / k.iz)
    fz_sum = fz.sum(-1, keepdim=True)
    side_sum = (k.side * fz).sum(-1, keepdim=True)
    ratio = side_sum / fz_sum

    # tangents, (B, 6, P) per wheel and (B, P) per scalar; x[..., None] broadcasts a value over P
    W = lambda t: t[..., None]  # noqa: E731
    d_vlong = W(c) * d_vwx + W(s) * d_vwy + W(v_lat) * dd
    d_vlat = W(c) * d_vwy - W(s) * d_vwx - W(v_long) * dd
    free = (v_long.abs() > k.v_floor).to(dtype)
    d_den = W(torch.sign(v_long) * free) * d_vlong
    q = v_lat * v_lat + den * den
    d_alpha = (W(-den) * d_vlat + W(v_lat) * d_den) / W(q)
    d_g = W(k.B * (1.0 - k.E + k.E / (1.0 + ba * ba))) * d_alpha
    d_f = W(k.D * k.C * torch.cos(k.C * torch.atan(g)) / (1.0 + g * g)) * d_g
    unsat = ((v_long * (1.0 / k.v_fric)).abs() < 1.0).to(dtype)
    d_sat = W(unsat * (1.0 / k.v_fric)) * d_vlong
    drive = (torque > 0).to(dtype)
    brake = (torque < 0).to(dtype)
    d_fd = W(k.inv_r * (drive + brake * sat)) * dT + W(torch.clamp(torque, max=0.0) * k.inv_r) * d_sat
    d_crs = k.cr * d_sat
    d_rc = W(c) * d_crs - W(cr_sat * s) * dd
    d_rs = W(s) * d_crs + W(cr_sat * c) * dd
    d_px = (W(c) * d_fd - W(f_drive * s) * dd - W(s) * d_f - W(f_alpha * c) * dd).sum(-2) - (2.0 * k.drag * vx.abs()) * d_vx
    d_py = (W(s) * d_fd + W(f_drive * c) * dd + W(c) * d_f - W(f_alpha * s) * dd).sum(-2)
    kx, ky, fs = k.kx[:, None], k.ky[:, None], k.fs[:, None]
    d_a11 = (d_rc * kx).sum(-2)
    d_a12 = (d_rc * ky).sum(-2)
    d_a21 = (d_rs * kx).sum(-2)
    d_a22 = (d_rs * ky).sum(-2)
    d_b1 = d_px - (d_rc * fs).sum(-2)
    d_b2 = d_py - (d_rs * fs).sum(-2)
    d_det = d_a11 * a22 + a11 * d_a22 - d_a12 * a21 - a12 * d_a21
    d_ax = (d_a22 * b1 + a22 * d_b1 - d_a12 * b2 - a12 * d_b2 - ax * d_det) * inv_det
    d_ay = (d_a11 * b2 + a11 * d_b2 - d_a21 * b1 - a21 * d_b1 - ay * d_det) * inv_det
    d_fz = kx * d_ax[..., None, :] + ky * d_ay[..., None, :]  # (B, 6, P)
    d_fl = d_fd - W(fz) * d_crs - W(cr_sat) * d_fz
    d_fx = W(c) * d_fl - W(f_long * s) * dd - W(s) * d_f - W(f_alpha * c) * dd
    d_fy = W(s) * d_fl + W(f_long * c) * dd + W(c) * d_f - W(f_alpha * s) * dd
    d_wzdot = (xw * d_fy - yw * d_fx).sum(-2) * (1.0 / k.iz)
    d_fzsum = d_fz.sum(-2)
    d_side = (k.side[:, None] * d_fz).sum(-2)
    d_ratio = (d_side - ratio * d_fzsum) / fz_sum
    return ax, ay, wz_dot, ratio, d_ax, d_ay, d_wzdot, d_ratio


def linearize_interval(state: torch.Tensor, a_prev: torch.Tensor, a_next: torch.Tensor, basis: torch.Tensor, k: _Consts,
                       substeps: int, dt: float, ramp: bool = True, allow_reverse: bool = False,
                       flat_consts: torch.Tensor | None = None) -> IntervalLinearization:
    """One control interval of actions ``a_prev`` -> ``a_next`` ``(B, k)`` (wheel controls ``basis @ a``) from
    ``state`` ``(B, 6)``, with its exact Jacobians (see the module doc).  ``ramp=False`` holds ``a_next``
    (the ``zoh`` interpolation).  With ``flat_consts`` (:meth:`DETModel._flat_consts`) finite float64 CPU
    inputs go through the C kernel (the same numbers to rounding); otherwise, and under autograd, torch."""
    if flat_consts is not None and _kernels.takes("det_linearize", state, a_prev, a_next, basis, finite=True,
                                                  when=state.dtype == torch.float64):
        return _linearize_c(state, a_prev, a_next, basis, flat_consts, substeps, dt, ramp, allow_reverse)
    return linearize_interval_torch(state, a_prev, a_next, basis, k, substeps, dt, ramp, allow_reverse)


def linearize_interval_torch(state: torch.Tensor, a_prev: torch.Tensor, a_next: torch.Tensor, basis: torch.Tensor, k: _Consts,
                             substeps: int, dt: float, ramp: bool = True, allow_reverse: bool = False) -> IntervalLinearization:
    """:func:`linearize_interval` in torch (the reference)."""
    B = state.shape[0]
    nk = basis.shape[1]
    dtype, dev = state.dtype, state.device
    u_prev = a_prev @ basis.T
    u_next = a_next @ basis.T
    vx, vy, wz, px, py, psi = (state[:, i : i + 1] for i in range(6))
    n_dir = 6 + 2 * nk
    phi = torch.zeros(B, 6, n_dir, dtype=dtype, device=dev)
    phi[:, :, :6] = torch.eye(6, dtype=dtype, device=dev)
    ratios, d_ratios = [], []
    eye_k = torch.eye(nk, dtype=dtype, device=dev)
    for j in range(substeps):
        w = j / substeps if ramp else 1.0
        u = u_prev + w * (u_next - u_prev)
        d = u[:, 6:]
        ax, ay, wz_dot, ratio, d_ax, d_ay, d_wzdot, d_ratio = _forces_tangent(vx, vy, wz, u[:, :6], torch.cos(d), torch.sin(d), basis, k)
        # the ramp: d a(j) / d (a_prev, a_next)
        ramp_map = torch.cat([torch.zeros(nk, 6, dtype=dtype, device=dev), (1.0 - w) * eye_k, w * eye_k], 1)  # (k, n_dir)
        # d f / d (vx, vy, wz) and d f / d a of the dynamic rows; kinematic rows below
        cp, sp = torch.cos(psi), torch.sin(psi)

        def lift(t):
            """a local tangent (B, 3 + k) -> (B, n_dir) through phi and the ramp."""
            return (t[:, None, :3] @ phi[:, :3, :])[:, 0] + t[:, 3:] @ ramp_map

        d_ratios.append(lift(d_ratio))
        ratios.append(ratio)
        f_vx = d_ax.clone()
        f_vx[:, 1] += wz[:, 0]
        f_vx[:, 2] += vy[:, 0]
        f_vy = d_ay.clone()
        f_vy[:, 0] -= wz[:, 0]
        f_vy[:, 2] -= vx[:, 0]
        dyn = torch.stack([lift(f_vx), lift(f_vy), lift(d_wzdot)], 1)  # (B, 3, n_dir)
        # kinematic rows: px' = vx cos psi - vy sin psi, py' = vx sin psi + vy cos psi, psi' = wz
        g_px = cp * phi[:, 0] - sp * phi[:, 1] + (-vx * sp - vy * cp) * phi[:, 5]
        g_py = sp * phi[:, 0] + cp * phi[:, 1] + (vx * cp - vy * sp) * phi[:, 5]
        g_psi = phi[:, 2]
        f_dir = torch.cat([dyn, torch.stack([g_px, g_py, g_psi], 1)], 1)  # (B, 6, n_dir), rows in state order
        phi = phi + dt * f_dir
        # the Euler step of the state itself, as _advance_kernel
        px = px + dt * (vx * cp - vy * sp)
        py = py + dt * (vx * sp + vy * cp)
        psi = psi + dt * wz
        vx_new = vx + dt * (ax + vy * wz)
        vy = vy + dt * (ay - vx * wz)
        wz = wz + dt * wz_dot
        if allow_reverse:
            vx = vx_new
        else:
            stopped = vx_new <= 0.0
            vx = torch.clamp(vx_new, min=0.0)
            phi[:, 0] = torch.where(stopped, torch.zeros_like(phi[:, 0]), phi[:, 0])
    nxt = torch.cat((vx, vy, wz, px, py, psi), -1)
    return IntervalLinearization(nxt, phi[:, :, :6], phi[:, :, 6 : 6 + nk], phi[:, :, 6 + nk :], torch.cat(ratios, -1),
                                 torch.stack(d_ratios, 1))


# ----- the C kernel (linearize_kernel.c) ------------------------------------------------------------------


def _linearize_c(state, a_prev, a_next, basis, flat_consts, substeps, dt, ramp, allow_reverse) -> IntervalLinearization:
    B, nk = a_prev.shape
    if nk > 12:
        raise ValueError(f"at most 12 action components, got {nk}")
    nd = 6 + 2 * nk
    st, ap, an, E = (t.contiguous() for t in (state, a_prev, a_next, basis))
    o_state = st.new_empty(B, 6)
    o_phi = st.new_empty(B, 6, nd)
    o_ratio = st.new_empty(B, substeps)
    o_dratio = st.new_empty(B, substeps, nd)
    fn = _kernels.library().det_linearize_f64
    P = _kernels.ptr

    def run(lo: int, hi: int) -> None:
        fn(hi - lo, substeps, nk, P(st[lo:hi]), P(ap[lo:hi]), P(an[lo:hi]), P(E), P(flat_consts), dt, int(ramp), int(allow_reverse),
           P(o_state[lo:hi]), P(o_phi[lo:hi]), P(o_ratio[lo:hi]), P(o_dratio[lo:hi]))

    _kernels.parallel(run, B, 64)
    return IntervalLinearization(o_state, o_phi[:, :, :6], o_phi[:, :, 6 : 6 + nk], o_phi[:, :, 6 + nk :], o_ratio, o_dratio)
