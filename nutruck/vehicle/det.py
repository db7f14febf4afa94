"""The batched dynamical model of the three-axle distributed electric-drive truck (paper Sec. III-B).

State ``s = [vx, vy, wz, px, py, psi]`` (``(..., 6)``): CoG velocity in the vehicle frame (m/s), yaw rate
(rad/s, counter-clockwise positive), CoG position in the global frame (m) and yaw (rad).  Control
``u = [T1..T6, d1..d6]`` (``(..., 12)``): wheel torques (N*m per wheel; positive drives forward, negative
brakes) and wheel steering angles (rad, positive to the left, in ``[-pi/2, pi/2]``).  Wheels: 1 front-left,
2 front-right, 3 middle-left, 4 middle-right, 5 rear-left, 6 rear-right.  Vehicle frame x forward, y left.

One evaluation of the derivative (:meth:`DETModel.derivative`):

1. wheel velocity in the vehicle frame ``(vx - wz*y_i, vy + wz*x_i)``, rotated into the wheel frame
   (``v_long`` along the wheel plane, ``v_lat`` across it);
2. slip angle ``alpha_i = atan2(-v_lat, max(|v_long|, v_floor))`` and the simplified Pacejka cornering
   force ``F_alpha = D sin(C atan(B a - E (B a - atan(B a)))) + Sv`` with ``a = alpha + Sh``;
3. drive force ``T_i / R`` and rolling resistance ``Cr * Fz_i`` along the wheel plane, the cornering force
   across it, rotated into the vehicle frame.  Braking (negative) torque and rolling resistance are
   friction: they oppose the wheel's rolling speed with ``sat(v_long / v_fric)`` (exactly the paper's
   ``T/R`` and ``-Cr Fz`` above ``v_fric`` of about 0.1 m/s, fading to zero at rest so that they never
   push a standing truck);
4. wheel loads ``Fz_i = Fs_i + kx_i * ax + ky_i * ay`` (static + longitudinal + lateral transfer) are
   linear in the accelerations ``ax, ay`` that they help produce; the 2x2 linear system
   ``m a = sum F(Fz(a)) - drag`` is solved exactly (closed form) at every evaluation;
5. rigid body ``vx' = ax + vy wz``, ``vy' = ay - vx wz``, ``Iz wz' = sum(x_i Fy_i - y_i Fx_i)`` and the
   global kinematics.

``LTR = |sum_left Fz - sum_right Fz| / sum Fz``; a rollover event is ``LTR > params.ltr_max``.

Integration is forward Euler at ``params.dt`` (100 Hz) followed by the standstill projection
``vx <- max(vx, 0)`` (no reverse gear: brakes and rolling resistance stop the truck, never reverse it).
:meth:`DETModel.advance` runs one 10 Hz control interval of ``params.substeps`` substeps with the control
ramped linearly from the previous to the new command (or held, ``control_interp: zoh``).  The low-speed
treatment and every modelling choice are explained in ``docs/vehicle_model.md``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .. import _kernels
from . import _fastpath
from .params import DETParams, load_params

STATE_DIM = 6
CONTROL_DIM = 12


class _Consts(NamedTuple):
    """Model constants on one device/dtype: per-wheel ``(6,)`` tensors and Python floats."""

    x: torch.Tensor  # wheel x rel. CoG
    y: torch.Tensor  # wheel y rel. CoG (left +)
    fs: torch.Tensor  # static loads
    kx: torch.Tensor  # load change per unit ax
    ky: torch.Tensor  # load change per unit ay
    side: torch.Tensor  # +1 left, -1 right
    m: float
    iz: float
    B: float
    C: float
    D: float
    E: float
    Sh: float
    Sv: float
    inv_r: float
    cr: float
    drag: float  # 0.5 rho Cd A
    v_floor: float  # slip speed floor
    v_fric: float  # friction regularisation speed


class AdvanceResult(NamedTuple):
    """One control interval.  ``S = params.substeps``.

    ``state`` ``(B, 6)`` after the interval; ``states`` ``(B, S, 6)`` after each substep; ``ltr`` ``(B, S)``,
    ``fz`` ``(B, S, 6)`` (N) and ``accel`` ``(B, S, 2)`` (ax, ay at the CoG, vehicle frame, m/s^2) at each
    substep's derivative evaluation (its start state and control); ``control`` ``(B, 12)`` the command
    actually applied after the actuator limits (pass it as the next ``u_prev``).
    """

    state: torch.Tensor
    states: torch.Tensor
    ltr: torch.Tensor
    fz: torch.Tensor
    accel: torch.Tensor
    control: torch.Tensor


class RolloutResult(NamedTuple):
    """``N`` control intervals, ``S`` substeps each.

    ``states`` ``(B, N*S + 1, 6)`` including the initial state; ``ltr`` ``(B, N*S)``, ``fz`` ``(B, N*S, 6)``,
    ``accel`` ``(B, N*S, 2)`` at each substep's derivative evaluation; ``controls`` ``(B, N, 12)`` the commands
    applied after the actuator limits.
    """

    states: torch.Tensor
    ltr: torch.Tensor
    fz: torch.Tensor
    accel: torch.Tensor
    controls: torch.Tensor


# ---------------------------------------------------------------------------------------------------
# the equations (pure functions on tensors; shared by the eager path and the jacobians; vehicle/det_kernel.c is their C transcription)


def _forces(vx, vy, wz, torque, cos_d, sin_d, k: _Consts, details: bool = False):
    """Accelerations and loads for scalars ``vx, vy, wz`` ``(..., 1)`` and per-wheel ``torque, cos_d,
    sin_d`` ``(..., 6)``.  Returns ``ax, ay, wz_dot`` ``(..., 1)``, ``fz`` ``(..., 6)``, ``ltr`` ``(..., 1)``
    (and, with ``details``, the slip angles and cornering forces ``(..., 6)``)."""
    vwx = vx - wz * k.y
    vwy = vy + wz * k.x
    v_long = cos_d * vwx + sin_d * vwy
    v_lat = cos_d * vwy - sin_d * vwx
    alpha = torch.atan2(-v_lat, torch.clamp(v_long.abs(), min=k.v_floor))
    ba = k.B * (alpha + k.Sh)
    f_alpha = k.D * torch.sin(k.C * torch.atan(ba - k.E * (ba - torch.atan(ba)))) + k.Sv
    # positive torque drives; negative torque (brake) and rolling resistance are Coulomb friction against the
    # wheel's rolling speed, regularised below v_fric (equal to the paper's T/R and Cr*Fz above it)
    sat = torch.clamp(v_long * (1.0 / k.v_fric), -1.0, 1.0)
    f_drive = torch.clamp(torque, min=0.0) * k.inv_r + torch.clamp(torque, max=0.0) * (k.inv_r * sat)
    cr_sat = k.cr * sat
    # load-independent resultant, then the rolling-resistance coupling Cr * Fz(ax, ay)
    px_ = (f_drive * cos_d - f_alpha * sin_d).sum(-1, keepdim=True) - k.drag * vx * vx.abs()
    py_ = (f_drive * sin_d + f_alpha * cos_d).sum(-1, keepdim=True)
    rc = cr_sat * cos_d
    rs = cr_sat * sin_d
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
    fx = f_long * cos_d - f_alpha * sin_d
    fy = f_long * sin_d + f_alpha * cos_d
    wz_dot = (k.x * fy - k.y * fx).sum(-1, keepdim=True) * (1.0 / k.iz)
    fz_sum = fz.sum(-1, keepdim=True)
    ltr = (k.side * fz).sum(-1, keepdim=True).abs() / fz_sum
    if details:
        return ax, ay, wz_dot, fz, ltr, alpha, f_alpha
    return ax, ay, wz_dot, fz, ltr


def _advance_kernel(state, u_prev, u_next, k: _Consts, substeps: int, dt: float, ramp: bool, allow_reverse: bool):
    """``substeps`` Euler substeps of one control interval; shapes as :class:`AdvanceResult`.

    With ``ramp`` the control at substep j is ``u_prev + j/S (u_next - u_prev)`` (the value of the linear
    ramp at the substep's start time), else ``u_next``."""
    vx, vy, wz, px, py, psi = (state[..., i : i + 1] for i in range(6))
    t0, d0 = u_prev[..., :6], u_prev[..., 6:]
    t1, d1 = u_next[..., :6], u_next[..., 6:]
    dtq = (t1 - t0) * (1.0 / substeps)
    ddl = (d1 - d0) * (1.0 / substeps)
    if not ramp:
        c, s = torch.cos(d1), torch.sin(d1)
    out_s, out_ltr, out_fz, out_acc = [], [], [], []
    for j in range(substeps):
        if ramp:
            torque = t0 + dtq * j
            d = d0 + ddl * j
            c, s = torch.cos(d), torch.sin(d)
        else:
            torque = t1
        ax, ay, wz_dot, fz, ltr = _forces(vx, vy, wz, torque, c, s, k)
        cp, sp = torch.cos(psi), torch.sin(psi)
        px = px + dt * (vx * cp - vy * sp)
        py = py + dt * (vx * sp + vy * cp)
        psi = psi + dt * wz
        vx_new = vx + dt * (ax + vy * wz)
        vy = vy + dt * (ay - vx * wz)
        wz = wz + dt * wz_dot
        vx = vx_new if allow_reverse else torch.clamp(vx_new, min=0.0)
        out_s.append(torch.cat((vx, vy, wz, px, py, psi), -1))
        out_ltr.append(ltr)
        out_fz.append(fz)
        out_acc.append(torch.cat((ax, ay), -1))
    states = torch.stack(out_s, -2)
    return states, torch.cat(out_ltr, -1), torch.stack(out_fz, -2), torch.stack(out_acc, -2)


# ---------------------------------------------------------------------------------------------------


class DETModel:
    """The DET dynamics, batched over any leading dimensions, on the device/dtype of its inputs.

    ``fast=True`` runs :meth:`advance` and :meth:`rollout` on finite CPU float32/float64 tensors without
    autograd through the fused C kernel of :mod:`nutruck.vehicle._fastpath` (same equations, same numbers
    to rounding), falling back to eager torch where it cannot be built, on CUDA, under autograd and for
    non-finite inputs (so NaN propagates exactly as in eager mode);
    ``fast=False`` is the plain eager reference.  :meth:`derivative`, :meth:`step` and :meth:`jacobians` are always
    eager and differentiable.
    """

    def __init__(self, params: DETParams | None = None, fast: bool = True):
        self.params = params if params is not None else load_params()
        self.fast = fast
        self._consts: dict = {}

    # ----- constants ----------------------------------------------------------------------------------
    def consts(self, like: torch.Tensor) -> _Consts:
        """The constants on ``like``'s device and dtype (cached)."""
        key = (like.device, like.dtype)
        if key not in self._consts:
            p = self.params
            t = lambda a: torch.as_tensor(a, dtype=like.dtype, device=like.device)  # noqa: E731
            self._consts[key] = _Consts(
                x=t(p.wheel_x), y=t(p.wheel_y), fs=t(p.static_wheel_loads), kx=t(p.lon_transfer), ky=t(p.lat_transfer),
                side=t([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]), m=float(p.mass), iz=float(p.yaw_inertia),
                B=float(p.pacejka_B), C=float(p.pacejka_C), D=float(p.pacejka_D), E=float(p.pacejka_E),
                Sh=float(p.pacejka_Sh), Sv=float(p.pacejka_Sv), inv_r=1.0 / float(p.wheel_radius),
                cr=float(p.rolling_resistance), drag=0.5 * p.air_density * p.drag_coefficient * p.frontal_area,
                v_floor=float(p.slip_floor), v_fric=float(p.friction_reg_speed))
        return self._consts[key]

    def _flat_consts(self) -> torch.Tensor:
        """The constants as the ``(49,)`` float64 CPU vector of the C fast path."""
        if "flat" not in self._consts:
            k = self.consts(torch.empty(0, dtype=torch.float64))
            self._consts["flat"] = torch.cat([k.x, k.y, k.fs, k.kx, k.ky, k.side, torch.tensor(
                [k.m, k.iz, k.B, k.C, k.D, k.E, k.Sh, k.Sv, k.inv_r, k.cr, k.drag, k.v_floor, k.v_fric], dtype=torch.float64)])
        return self._consts["flat"]

    @staticmethod
    def _check(state: torch.Tensor, control: torch.Tensor | None = None) -> None:
        if state.shape[-1:] != (STATE_DIM,):
            raise ValueError(f"DET state must have a last dimension of 6 (vx, vy, wz, px, py, psi), got {tuple(state.shape)}")
        if not state.is_floating_point():
            raise ValueError(f"DET state must be a floating-point tensor, got {state.dtype}")
        if control is not None:
            if control.shape[-1:] != (CONTROL_DIM,):
                raise ValueError(f"DET control must have a last dimension of 12 (T1..T6, d1..d6), got {tuple(control.shape)}")
            if control.dtype != state.dtype or control.device != state.device:
                raise ValueError(f"DET state and control differ in dtype/device: {state.dtype}/{state.device} vs "
                                 f"{control.dtype}/{control.device}")

    # ----- continuous dynamics ----------------------------------------------------------------------
    def derivative(self, state: torch.Tensor, control: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``ds/dt`` ``(..., 6)`` for ``state`` ``(..., 6)`` and ``control`` ``(..., 12)``, and ``aux``:
        ``ax, ay`` ``(...)`` (the paper's a_x, a_y at the CoG in the vehicle frame: m a = sum F - drag),
        ``fz`` ``(..., 6)`` wheel loads (N), ``ltr`` ``(...)``, ``alpha`` ``(..., 6)`` slip angles (rad) and
        ``f_alpha`` ``(..., 6)`` cornering forces (N)."""
        self._check(state, control)
        k = self.consts(state)
        vx, vy, wz, psi = state[..., 0:1], state[..., 1:2], state[..., 2:3], state[..., 5:6]
        d = control[..., 6:]
        ax, ay, wz_dot, fz, ltr, alpha, f_alpha = _forces(vx, vy, wz, control[..., :6], torch.cos(d), torch.sin(d), k,
                                                          details=True)
        cp, sp = torch.cos(psi), torch.sin(psi)
        ds = torch.cat((ax + vy * wz, ay - vx * wz, wz_dot, vx * cp - vy * sp, vx * sp + vy * cp, wz), -1)
        aux = {"ax": ax[..., 0], "ay": ay[..., 0], "fz": fz, "ltr": ltr[..., 0], "alpha": alpha, "f_alpha": f_alpha}
        return ds, aux

    def project(self, state: torch.Tensor) -> torch.Tensor:
        """The standstill projection applied after every Euler step: ``vx >= 0`` unless ``allow_reverse``."""
        if self.params.allow_reverse:
            return state
        return torch.cat((torch.clamp(state[..., :1], min=0.0), state[..., 1:]), -1)

    def step(self, state: torch.Tensor, control: torch.Tensor, dt: float | None = None
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One forward-Euler substep of ``dt`` (default ``params.dt``) with the control held; returns the next
        state ``(..., 6)`` and the ``aux`` of :meth:`derivative` at the start state.  No actuator limits
        are applied here (see :meth:`clip_controls`)."""
        ds, aux = self.derivative(state, control)
        return self.project(state + (self.params.dt if dt is None else dt) * ds), aux

    # ----- actuators --------------------------------------------------------------------------------
    def clip_controls(self, u_prev: torch.Tensor, u_next: torch.Tensor) -> torch.Tensor:
        """``u_next`` ``(..., 12)`` within the actuator limits: torque in ``[-torque_brake_max,
        torque_drive_max]``, steering within ``steer_rate_max * interval`` of ``u_prev`` and within
        ``+-steer_max``."""
        p = self.params
        torque = torch.clamp(u_next[..., :6], -p.torque_brake_max, p.torque_drive_max)
        step = p.steer_rate_max * p.interval
        d_prev = u_prev[..., 6:]
        steer = torch.minimum(torch.maximum(u_next[..., 6:], d_prev - step), d_prev + step)
        steer = torch.clamp(steer, -p.steer_max, p.steer_max)
        return torch.cat((torque, steer), -1)

    # ----- one control interval and rollouts ----------------------------------------------------------
    def advance(self, state: torch.Tensor, u_prev: torch.Tensor, u_next: torch.Tensor, limits: bool = True
                ) -> AdvanceResult:
        """One 10 Hz control interval: ``params.substeps`` Euler substeps, the control interpolated from
        ``u_prev`` (the command of the previous interval) to ``u_next`` (``(B, 12)`` each; ``state`` ``(B, 6)``).
        With ``limits`` the new command first passes :meth:`clip_controls`."""
        self._check(state, u_next)
        self._check(state, u_prev)
        p = self.params
        if self.fast and state.device.type == "cpu":
            state, u_prev, u_next = state.contiguous(), u_prev.contiguous(), u_next.contiguous()
        fast = self.fast and _kernels.takes("det", state, u_prev, u_next, finite=True)
        if limits:
            if fast:
                u_next = _fastpath.clip_controls(u_prev, u_next, -p.torque_brake_max, p.torque_drive_max,
                                                 p.steer_rate_max * p.interval, p.steer_max)
            else:
                u_next = self.clip_controls(u_prev, u_next)
        args = (state, u_prev, u_next, self.consts(state), int(p.substeps), float(p.dt), p.control_interp == "linear",
                bool(p.allow_reverse))
        if fast:
            states, ltr, fz, acc = _fastpath.advance(state, u_prev, u_next, self._flat_consts(), *args[4:])
        else:
            states, ltr, fz, acc = _advance_kernel(*args)
        return AdvanceResult(states[..., -1, :], states, ltr, fz, acc, u_next)

    def rollout(self, state0: torch.Tensor, controls: torch.Tensor, u0: torch.Tensor | None = None,
                limits: bool = True) -> RolloutResult:
        """Run ``controls`` ``(B, N, 12)`` (one command per 10 Hz interval) from ``state0`` ``(B, 6)``; ``u0``
        ``(B, 12)`` is the command in force before the first interval (default: ``controls[:, 0]``)."""
        if controls.dim() != state0.dim() + 1:
            raise ValueError(f"controls must be (B, N, 12) for state0 (B, 6), got {tuple(controls.shape)} and "
                             f"{tuple(state0.shape)}")
        u_prev = controls[:, 0] if u0 is None else u0
        state = state0
        parts: list[AdvanceResult] = []
        per_step = controls.transpose(0, 1).contiguous()  # (N, B, 12): each command contiguous
        for n in range(controls.shape[1]):
            r = self.advance(state, u_prev, per_step[n], limits=limits)
            parts.append(r)
            state, u_prev = r.state, r.control
        if not parts:
            z = state0.new_zeros
            b = state0.shape[0]
            return RolloutResult(state0[:, None], z(b, 0), z(b, 0, 6), z(b, 0, 2), controls)
        return RolloutResult(torch.cat([state0[:, None]] + [r.states for r in parts], 1),
                             torch.cat([r.ltr for r in parts], 1), torch.cat([r.fz for r in parts], 1),
                             torch.cat([r.accel for r in parts], 1), torch.stack([r.control for r in parts], 1))

    # ----- linearisation ------------------------------------------------------------------------------
    def jacobians(self, state: torch.Tensor, control: torch.Tensor, dt: float | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Jacobians of the discrete step ``s' = step(s, u, dt)``: ``A`` ``(B, 6, 6)`` and ``Bu`` ``(B, 6, 12)``
        (torch.func.jacrev under vmap).  Note that an Euler step of 0.1 s is unstable at low speed; to
        linearise a whole 10 Hz interval use :meth:`interval_jacobians`."""
        self._check(state, control)

        def f(s, u):
            return self.step(s, u, dt)[0]

        A, Bu = torch.vmap(torch.func.jacrev(f, argnums=(0, 1)))(state, control)
        return A, Bu

    def interval_jacobians(self, state: torch.Tensor, u_prev: torch.Tensor, u_next: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Jacobians of one control interval (:meth:`advance` without limits): ``d state'/d state``
        ``(B, 6, 6)``, ``d state'/d u_prev`` and ``d state'/d u_next`` ``(B, 6, 12)``."""
        self._check(state, u_next)
        p = self.params

        def f(s, u0, u1):
            k = self.consts(s)
            states = _advance_kernel(s, u0, u1, k, int(p.substeps), float(p.dt), p.control_interp == "linear",
                                     bool(p.allow_reverse))[0]
            return states[-1]

        return torch.vmap(torch.func.jacrev(f, argnums=(0, 1, 2)))(state, u_prev, u_next)

    def rollover(self, ltr: torch.Tensor) -> torch.Tensor:
        """Rollover events: ``ltr > params.ltr_max`` (bool, same shape)."""
        return ltr > self.params.ltr_max
