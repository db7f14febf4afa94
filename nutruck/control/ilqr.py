"""iLQR and iLQR-S: the paper's model-based tracking controllers for the DET (Sec. III-D), batched over scenarios.

Every 0.1 s the controller solves, for each scenario at once, the tracking problem over the next ``N`` control
intervals (``N = 5``):

    minimise over a_0 .. a_{N-1}:
        sum_{t=0}^{N-1} 1/2 (a_t - a_cur)' R (a_t - a_cur)                     (control)
      + sum_{t=1}^{N-1} 1/2 e_t' Q e_t  +  lambda / 2 e_N' Q e_N                (tracking, terminal factor lambda = 5)
      + sum_{t=0}^{N-1} 1/S sum_{substeps j} [1/2 Q_l r_j^2 + 1/2 Q_v max(0, |r_j| - s_max)^2]   (iLQR-S only)

with ``e_t = s_t - s_ref_t`` (heading wrapped) the error of the DET state at the CoG ``[vx, vy, wz, px, py,
psi]``, ``a_t`` the 4-dimensional action ``[T, d_front, d_middle, d_rear]`` expanded to the 12 wheel
controls as the A4 pattern expands it, ``a_cur`` the action in force now, and ``r_j`` the signed load
transfer ratio (``LTR = |r|``) at every 100 Hz substep of interval t.  The dynamics are the engine's own
:class:`~nutruck.vehicle.det.DETModel` over each interval (10 Euler substeps, the action ramped from the
previous one), so the controller predicts exactly what the engine will integrate.

**Solver.**  DDP on the augmented state ``x_t = [s_t, a_{t-1}]`` (the ramp makes the previous action part
of the state), with the exact interval Jacobians of :mod:`nutruck.vehicle.linearize` and a Gauss-Newton
Hessian of the LTR terms; Levenberg-Marquardt regularisation of ``Q_uu`` per scenario; the actuator limits
as **box constraints** on each action (torque in ``[-torque_brake_max, torque_drive_max]``, each steering
angle within ``steer_rate_max * 0.1`` of the previous one and within ``+-steer_limit``, the controller's own
bound inside the actuator's ``+-steer_max``), solved in the
backward pass by a projected-Newton box QP (Tassa et al., 2014) and enforced in the forward pass by
clamping; a batched backtracking line search (every step length tried at once, each scenario keeping the
longest that decreases its cost by the Armijo rule); a fixed iteration budget with per-scenario early stop
(an iteration, or the decrease the backward pass expects of the next, below ``tolerance`` of the cost); warm start from
the previous step's solution shifted by one interval.  At the window's first step the engine applies the first action without ramp or rate limit, and
so does the model here.

``docs/control.md`` gives the reference-state construction, the weights and how they were chosen.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import torch

from ..datatypes.interfaces import Controller, Observation
from ..geometry import wrap_angle
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import DT
from ..vehicle.actions import expand_action, reduce_control
from ..vehicle.det import DETModel
from ..vehicle.linearize import linearize_interval, pattern_basis
from ..vehicle.params import DETParams
from ..vehicle.poses import det_state_from_pose
from . import _ilqr_kernel
from .config import controller_params

NX, NA = 10, 4
"""Augmented state (6 DET states and the previous action) and action sizes."""


@dataclass(frozen=True)
class ILQRParams:
    """The controller's parameters (``controllers.yaml`` holds them with units; see ``docs/control.md``)."""

    horizon: int
    """N, control intervals of 0.1 s (paper)."""
    terminal_factor: float
    """lambda, the weight of the last tracking error (paper)."""
    q: tuple[float, float, float, float, float, float]
    """Q, diagonal: vx (s^2/m^2), vy (s^2/m^2), wz (s^2/rad^2), px, py (1/m^2), psi (1/rad^2)."""
    r: tuple[float, float, float, float]
    """R, diagonal: torque change (1/(N m)^2), steering changes (1/rad^2), against the action in force."""
    q_ltr: float
    """Q_l, weight on LTR^2 (iLQR-S)."""
    q_violation: float
    """Q_v, weight on (LTR - s_v)^2 where LTR exceeds s_v (iLQR-S)."""
    ltr_threshold: float | None
    """s_v, where the Q_v penalty starts; ``None``: the DET's s_max (the paper's form, read as a one-sided barrier)."""
    max_iterations: int
    """Iteration budget per control step."""
    tolerance: float
    """A scenario stops when an iteration lowers its cost by less than this fraction."""
    mu_init: float
    """Initial Levenberg-Marquardt regularisation, in units of ``action_scale``."""
    action_scale: tuple[float, float, float, float]
    """Typical size of each action component (N m, rad): the units of the regularisation."""
    steer_limit: float
    """rad: the controller's own bound on every steering angle, inside the actuator's ``steer_max``."""

    @property
    def uses_ltr(self) -> bool:
        return self.q_ltr > 0 or self.q_violation > 0

    def replace(self, **changes) -> "ILQRParams":
        names = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise ValueError(f"unknown iLQR parameter(s) {unknown}; known: {sorted(names)}")
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw.update(changes)
        return ILQRParams(**kw)


LINE_SEARCH = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)
"""Step lengths tried at once in the forward pass."""
ARMIJO = 1e-4
MU_MIN, MU_MAX, MU_UP, MU_DOWN = 1e-9, 1e6, 10.0, 0.3
ALTERNATIVE_BELOW = 1.0
"""m/s: where the truck is slower, :meth:`ILQRSolver.solve` also tries the ``alternative`` guess (braked to a stop,
the warm start has no gradient out of it); above it braking and driving both act, and the warm start stays."""


class Solution(NamedTuple):
    actions: torch.Tensor
    """``(B, N, 4)`` the optimised actions."""
    cost: torch.Tensor
    """``(B,)``."""
    iterations: torch.Tensor
    """``(B,)`` long: iterations that changed the scenario's solution."""
    states: torch.Tensor
    """``(B, N + 1, 6)`` the predicted states."""
    ltr: torch.Tensor
    """``(B, N, S)`` the predicted LTR at every substep."""


# ----- the reference ------------------------------------------------------------------------------------


def reference_states(anchor: torch.Tensor, plan: torch.Tensor, horizon: int, cog_to_center: float) -> torch.Tensor:
    """``(B, N, 6)`` the DET states at the CoG to track at ``t + 0.1 (i + 1)``, ``i < N``, from the plan's
    box-centre poses ``plan`` ``(B, H, 3)`` and the trajectory's pose now, ``anchor`` ``(B, 3)``.

    Position and heading are the poses'; the box centre's velocity is the central difference of the
    positions (the anchor before the first pose), the yaw rate the central difference of the headings
    (wrapped); the CoG's then follow by the rigid-body rule (:func:`~nutruck.vehicle.poses.det_state_from_pose`).
    A plan that stands still gives zero velocity and yaw rate; the plan's last poses use one-sided
    differences (only with a horizon as long as the plan)."""
    N = horizon
    poses = torch.cat([anchor[:, None], plan[:, : N + 1]], 1)  # (B, N + 2 at most, 3): times 0 .. N + 1
    M = poses.shape[1]
    lo = torch.arange(0, N, device=plan.device)  # for pose i + 1: from i to min(i + 2, M - 1)
    hi = torch.clamp(lo + 2, max=M - 1)
    span = ((hi - lo).to(plan.dtype) * DT)[None, :]
    vel = (poses[:, hi, :2] - poses[:, lo, :2]) / span[..., None]
    wz = wrap_angle(poses[:, hi, 2] - poses[:, lo, 2]) / span
    at = poses[:, 1 : N + 1]
    return det_state_from_pose(at[..., :2], at[..., 2], vel, wz, cog_to_center)


# ----- the solver ---------------------------------------------------------------------------------------


class ILQRSolver:
    """The batched iLQR of the module doc for one DET parameter set (float64 inside, whatever the caller's dtype).

    ``backend``: ``"c"`` the C transcription (:mod:`ilqr_kernel.c`, CPU, one scenario at a time, threads over
    the batch), ``"torch"`` the torch reference (any device; its rollouts use the eager model), ``"auto"``
    the C one where it takes the call."""

    def __init__(self, det: DETParams, params: ILQRParams, backend: str = "auto"):
        if backend not in ("auto", "c", "torch"):
            raise ValueError(f"unknown iLQR backend {backend!r}; expected auto, c or torch")
        self.det = det
        self.params = params
        self.backend = backend
        self.model = DETModel(det, fast=False)
        self.ltr_threshold = det.ltr_max if self.params.ltr_threshold is None else float(self.params.ltr_threshold)
        self.steer_max = min(float(det.steer_max), float(self.params.steer_limit))
        self._basis = {}

    # constants on a device, float64
    def _const(self, dev):
        key = str(dev)
        if key not in self._basis:
            f = dict(dtype=torch.float64, device=dev)
            p = self.params
            scale = torch.tensor(p.action_scale, **f)
            self._basis[key] = dict(E=pattern_basis("A4", torch.empty(0, **f)), Q=torch.tensor(p.q, **f),
                                    R=torch.tensor(p.r, **f), D=1.0 / scale**2, k=self.model.consts(torch.empty(0, **f)))
        return self._basis[key]

    def bounds(self, like: torch.Tensor, free_rate: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``lo, hi`` ``(..., 4)`` of the decision ``w`` (torque, then the steering increments over the previous
        action, see :meth:`_lift`); ``free_rate`` ``(...,)`` bool: the steering angles themselves instead (the
        window's first action has no rate limit)."""
        p = self.det
        step = p.steer_rate_max * p.interval
        lo = torch.tensor([-p.torque_brake_max, -step, -step, -step], dtype=like.dtype, device=like.device).expand_as(like)
        hi = torch.tensor([p.torque_drive_max, step, step, step], dtype=like.dtype, device=like.device).expand_as(like)
        if free_rate is not None:
            sm = self.steer_max
            smax = torch.tensor([p.torque_brake_max, sm, sm, sm], dtype=like.dtype, device=like.device)
            lo = torch.where(free_rate[..., None], -smax, lo)
            hi = torch.where(free_rate[..., None], torch.cat([hi[..., :1], smax[1:].expand_as(hi[..., 1:])], -1), hi)
        return lo, hi

    def _steering_carry(self, like: torch.Tensor, first: torch.Tensor | None) -> torch.Tensor:
        """``(..., 4)`` the diagonal of P in ``a_t = P a_{t-1} + w_t``: 0 for the torque, 1 for the steering
        angles (0 everywhere at a window's first action)."""
        P = torch.tensor([0.0, 1.0, 1.0, 1.0], dtype=like.dtype, device=like.device).expand_as(like)
        if first is not None:
            P = torch.where(first[..., None], torch.zeros_like(P), P)
        return P

    def _apply(self, prev: torch.Tensor, w: torch.Tensor, first: torch.Tensor | None) -> torch.Tensor:
        """The feasible action from the previous one and the decision ``w`` (clamped to its box; the angles
        then to ``+-steer_max``)."""
        lo, hi = self.bounds(w, first)
        a = self._steering_carry(w, first) * prev + torch.minimum(torch.maximum(w, lo), hi)
        return torch.cat([a[..., :1], torch.clamp(a[..., 1:], -self.steer_max, self.steer_max)], -1)

    def rollout(self, s0: torch.Tensor, a_cur: torch.Tensor, actions: torch.Tensor, first: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """States ``(B, N + 1, 6)`` and substep LTR ``(B, N, S)`` of ``actions`` ``(B, N, 4)`` (feasible) from
        ``s0`` with ``a_cur`` in force; ``first`` ``(B,)``: the first interval has no ramp."""
        E = self._const(s0.device)["E"]
        states, ltrs = [s0], []
        prev = torch.where(first[:, None], actions[:, 0], a_cur)
        s = s0
        for t in range(actions.shape[1]):
            r = self.model.advance(s, prev @ E.T, actions[:, t] @ E.T, limits=False)
            s, prev = r.state, actions[:, t]
            states.append(s)
            ltrs.append(r.ltr)
        return torch.stack(states, 1), torch.stack(ltrs, 1)

    def cost(self, states, ltr, actions, a_cur, ref) -> torch.Tensor:
        """``(B,)`` the objective of the module doc."""
        c, p = self._const(states.device), self.params
        du = actions - a_cur[:, None]
        J = 0.5 * (du * du * c["R"]).sum((-1, -2))
        e = _error(states[:, 1:], ref)
        w = torch.ones(ref.shape[1], dtype=states.dtype, device=states.device)  # s_1 .. s_{N-1}, then s_N
        w[-1] = p.terminal_factor
        J = J + 0.5 * ((e * e * c["Q"]).sum(-1) * w).sum(-1)
        if p.uses_ltr:
            over = torch.clamp(ltr - self.ltr_threshold, min=0.0)
            J = J + (0.5 * p.q_ltr * ltr * ltr + 0.5 * p.q_violation * over * over).mean(-1).sum(-1)
        return J

    def solve(self, s0: torch.Tensor, a_cur: torch.Tensor, ref: torch.Tensor, init: torch.Tensor, first: torch.Tensor,
              max_iterations: int | None = None, alternative: torch.Tensor | None = None) -> Solution:
        """Optimise ``init`` ``(B, N, 4)`` from state ``s0`` ``(B, 6)`` with ``a_cur`` ``(B, 4)`` in force, tracking
        ``ref`` ``(B, N, 6)``; ``first`` ``(B,)`` bool marks a window's first step.  With ``alternative`` ``(B, N, 4)``
        each scenario starts from the cheaper of the two guesses.  All float64."""
        p, c = self.params, self._const(s0.device)
        B, N = init.shape[:2]
        iters = p.max_iterations if max_iterations is None else max_iterations
        if self.backend != "torch" and _ilqr_kernel.takes(s0, a_cur, ref, init):
            return _ilqr_kernel.solve(self, s0, a_cur, ref, init, first, iters, alternative)
        if self.backend == "c":
            raise RuntimeError("the C iLQR kernel does not take this call (no compiler, or non-CPU/float64 tensors)")
        a = self._project(init, a_cur, first)
        states, ltr = self.rollout(s0, a_cur, a, first)
        J = self.cost(states, ltr, a, a_cur, ref)
        if alternative is not None:
            alternative = torch.where((s0[:, 0] < ALTERNATIVE_BELOW)[:, None, None], alternative, init)
            a2 = self._project(alternative, a_cur, first)
            states2, ltr2 = self.rollout(s0, a_cur, a2, first)
            J2 = self.cost(states2, ltr2, a2, a_cur, ref)
            use = (J2 < J) | (~torch.isfinite(J) & torch.isfinite(J2))
            a = torch.where(use[:, None, None], a2, a)
            states = torch.where(use[:, None, None], states2, states)
            ltr = torch.where(use[:, None, None], ltr2, ltr)
            J = torch.where(use, J2, J)
        mu = torch.full((B,), p.mu_init, dtype=torch.float64, device=s0.device)
        done = ~torch.isfinite(J)
        count = torch.zeros(B, dtype=torch.long, device=s0.device)
        for _ in range(iters):
            if bool(done.all()):
                break
            k, K, dv1, dv2, solved = self._backward(s0, a_cur, a, ref, first, mu, c)
            done = done | (solved & (-(dv1 + dv2) <= p.tolerance * J.abs()))  # the full step would gain less than the tolerance
            if bool(done.all()):
                break
            a_new, s_new, l_new, J_new, accepted = self._forward(s0, a_cur, a, states, k, K, dv1, dv2, J, ref, first)
            accepted = accepted & solved  # Q_uu not positive definite: no step, more regularisation
            take = accepted & ~done
            rel = (J - J_new) / J.abs().clamp_min(1e-12)
            a = torch.where(take[:, None, None], a_new, a)
            states = torch.where(take[:, None, None], s_new, states)
            ltr = torch.where(take[:, None, None], l_new, ltr)
            count = count + take.long()
            done = done | (take & (rel < p.tolerance)) | (mu >= MU_MAX)
            J = torch.where(take, J_new, J)
            mu = torch.where(accepted, torch.clamp(mu * MU_DOWN, min=MU_MIN), torch.clamp(mu * MU_UP, max=MU_MAX))
        return Solution(a, J, count, states, ltr)

    # ----- pieces of an iteration ---------------------------------------------------------------------------
    def _project(self, a: torch.Tensor, a_cur: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        """The actions made feasible one after the other (each within the bounds after the previous one)."""
        out, prev = [], a_cur
        for t in range(a.shape[1]):
            f = first if t == 0 else None
            prev = self._apply(prev, a[:, t] - self._steering_carry(a[:, t], f) * prev, f)
            out.append(prev)
        return torch.stack(out, 1)

    def _lift(self, B: int, first: torch.Tensor | None, f) -> torch.Tensor:
        """``(B, 14, 14)`` the map from ``(x_t, w_t)`` (state, previous action, decision) to the interval's
        arguments ``(s_t, a_prev, a_t)``: ``a_t = P a_{t-1} + w_t``; at a window's first action the interval
        starts from the action itself (no ramp) and ``a_t = w_t``."""
        L = torch.zeros(B, 14, 14, **f)
        L[:, :6, :6] = torch.eye(6, **f)
        I4 = torch.eye(NA, **f)
        P = torch.diag_embed(self._steering_carry(torch.zeros(B, NA, **f), first))
        L[:, 6:10, 6:10] = I4
        L[:, 10:, 6:10] = P
        L[:, 10:, 10:] = I4
        if first is not None:
            m = first[:, None, None]
            L[:, 6:10] = torch.where(m, torch.cat([torch.zeros(B, 4, 10, **f), I4.expand(B, 4, 4)], -1), L[:, 6:10])
        return L

    def _backward(self, s0, a_cur, a, ref, first, mu, c):
        """The DDP backward pass along the nominal actions ``a``: feed-forward ``k`` ``(B, N, 4)``, gains ``K``
        ``(B, N, 4, 10)``, the expected decrease terms ``sum k' Q_u``, ``sum 1/2 k' Q_uu k``, and ``(B,)`` whether every
        regularised ``Q_uu`` was positive definite (where not, the scenario takes no step)."""
        p, det = self.params, self.det
        B, N = a.shape[:2]
        f = dict(dtype=torch.float64, device=s0.device)
        E, Q, R, k_c = c["E"], c["Q"], c["R"], c["k"]
        # the nominal trajectory and its linearisation, interval by interval
        lins, s, prev = [], s0, torch.where(first[:, None], a[:, 0], a_cur)
        for t in range(N):
            lin = linearize_interval(s, prev, a[:, t], E, k_c, int(det.substeps), float(det.dt), det.control_interp == "linear",
                                     bool(det.allow_reverse), flat_consts=self.model._flat_consts())
            lins.append(lin)
            s, prev = lin.state, a[:, t]
        # terminal
        eN = _error(lins[-1].state[:, None], ref[:, -1:])[:, 0]
        Vx = torch.zeros(B, NX, **f)
        Vxx = torch.zeros(B, NX, NX, **f)
        Vx[:, :6] = p.terminal_factor * Q * eN
        Vxx[:, :6, :6] = torch.diag(p.terminal_factor * Q)
        ks, Ks = [None] * N, [None] * N
        dv1 = torch.zeros(B, **f)
        dv2 = torch.zeros(B, **f)
        D = torch.diag(c["D"])
        solved = torch.ones(B, dtype=torch.bool, device=s0.device)
        for t in reversed(range(N)):
            lin = lins[t]
            f0 = first if t == 0 else None
            L = self._lift(B, f0, f)  # (B, 14, 14): (x, w) -> (s, a_prev, a_t)
            J = torch.cat([lin.d_state, lin.d_prev, lin.d_next], -1) @ L  # (B, 6, 14): d s_{t+1} / d (x, w)
            A = torch.cat([J[:, :, :NX], L[:, 10:, :NX]], 1)  # (B, 10, 10)
            Bm = torch.cat([J[:, :, NX:], L[:, 10:, NX:]], 1)  # (B, 10, 4)
            # the stage cost over (x, w): control, tracking (t >= 1), LTR
            La = L[:, 10:]  # (B, 4, 14): d a_t / d (x, w)
            du = a[:, t] - a_cur
            g = (La.transpose(1, 2) @ (R * du)[..., None])[..., 0]  # (B, 14)
            H = La.transpose(1, 2) @ (R[:, None] * La)
            if t >= 1:
                e = _error(lins[t - 1].state[:, None], ref[:, t - 1 : t])[:, 0]
                g[:, :6] += Q * e
                H[:, :6, :6] += torch.diag(Q)
            if p.uses_ltr:
                gl, Hl = self._ltr_terms(lin)
                g = g + (L.transpose(1, 2) @ gl[..., None])[..., 0]
                H = H + L.transpose(1, 2) @ Hl @ L
            lx, lu = g[:, :NX], g[:, NX:]
            lxx, luu, lux = H[:, :NX, :NX], H[:, NX:, NX:], H[:, NX:, :NX]
            At = A.transpose(1, 2)
            Bt = Bm.transpose(1, 2)
            Qx = lx + (At @ Vx[..., None])[..., 0]
            Qu = lu + (Bt @ Vx[..., None])[..., 0]
            VB = Vxx @ Bm
            Qxx = lxx + At @ Vxx @ A
            Quu = luu + Bt @ VB
            Qux = lux + VB.transpose(1, 2) @ A
            Quu_reg = Quu + mu[:, None, None] * D
            solved &= torch.linalg.cholesky_ex(Quu_reg).info == 0
            Quu_reg = torch.where(solved[:, None, None], Quu_reg, torch.eye(NA, **f).expand_as(Quu_reg))  # solvable either way
            w_bar = a[:, t] - self._steering_carry(a[:, t], f0) * (a[:, t - 1] if t > 0 else a_cur)
            lo, hi = self.bounds(w_bar, f0)
            kt, free = _box_qp(Quu_reg, Qu, lo - w_bar, hi - w_bar)
            Kt = _free_gain(Quu_reg, Qux, free)
            ks[t], Ks[t] = kt, Kt
            dv1 = dv1 + (kt * Qu).sum(-1)
            dv2 = dv2 + 0.5 * (kt[:, None, :] @ Quu @ kt[..., None])[:, 0, 0]
            KtT = Kt.transpose(1, 2)
            Vx = Qx + (KtT @ (Quu @ kt[..., None]))[..., 0] + (KtT @ Qu[..., None])[..., 0] + (Qux.transpose(1, 2) @ kt[..., None])[..., 0]
            Vxx = Qxx + KtT @ Quu @ Kt + KtT @ Qux + Qux.transpose(1, 2) @ Kt
            Vxx = 0.5 * (Vxx + Vxx.transpose(1, 2))
        return torch.stack(ks, 1), torch.stack(Ks, 1), dv1, dv2, solved

    def _ltr_terms(self, lin) -> tuple[torch.Tensor, torch.Tensor]:
        """Gradient ``(B, 14)`` and Gauss-Newton Hessian ``(B, 14, 14)`` of one interval's LTR penalty over
        ``(s_t, a_{t-1}, a_t)`` (the augmented state, then the action)."""
        p = self.params
        r, dr = lin.ratio, lin.d_ratio  # (B, S), (B, S, 14)
        S = r.shape[1]
        over = torch.clamp(r.abs() - self.ltr_threshold, min=0.0)
        gw = (p.q_ltr * r + p.q_violation * over * torch.sign(r)) / S  # d cost / d r
        hw = (p.q_ltr + p.q_violation * (over > 0).to(r.dtype)) / S
        g = (gw[..., None] * dr).sum(1)
        H = (hw[..., None, None] * dr[..., :, None] * dr[..., None, :]).sum(1)
        return g, H

    def _forward(self, s0, a_cur, a, states, k, K, dv1, dv2, J, ref, first):
        """Every step length of :data:`LINE_SEARCH` at once; per scenario the longest accepted one (Armijo)."""
        B, N = a.shape[:2]
        n = len(LINE_SEARCH)
        alpha = torch.tensor(LINE_SEARCH, dtype=torch.float64, device=s0.device).repeat_interleave(B)  # (n B,)
        rep = lambda x: x.repeat(n, *[1] * (x.dim() - 1))  # noqa: E731
        s0r, a_curr, ar, sr, kr, Kr, firstr = rep(s0), rep(a_cur), rep(a), rep(states), rep(k), rep(K), rep(first)
        E = self._const(s0.device)["E"]
        s, prev = s0r, a_curr
        xs, acts, ltrs = [s0r], [], []
        for t in range(N):
            f0 = firstr if t == 0 else None
            a_before = ar[:, t - 1] if t > 0 else a_curr
            dx = torch.cat([s - sr[:, t], prev - a_before], -1)
            w_bar = ar[:, t] - self._steering_carry(ar[:, t], f0) * a_before
            w = w_bar + alpha[:, None] * kr[:, t] + (Kr[:, t] @ dx[..., None])[..., 0]
            u = self._apply(prev, w, f0)
            u_from = torch.where(firstr[:, None], u, prev) if t == 0 else prev
            r = self.model.advance(s, u_from @ E.T, u @ E.T, limits=False)
            s, prev = r.state, u
            xs.append(s)
            acts.append(u)
            ltrs.append(r.ltr)
        X, U, L = torch.stack(xs, 1), torch.stack(acts, 1), torch.stack(ltrs, 1)
        Jn = self.cost(X, L, U, a_curr, rep(ref)).reshape(n, B)
        expected = (alpha * rep(dv1) + alpha * alpha * rep(dv2)).reshape(n, B)
        ok = torch.isfinite(Jn) & (Jn - J[None] <= ARMIJO * torch.clamp(expected, max=0.0)) & (Jn < J[None])
        best = ok.to(torch.int8).argmax(0)  # the longest accepted step (LINE_SEARCH is in decreasing order)
        accepted = ok.any(0)
        pick = best * B + torch.arange(B, device=s0.device)
        return U[pick], X[pick], L[pick], Jn.reshape(-1)[pick], accepted


def _error(states: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``states - ref`` ``(..., 6)`` with the heading difference wrapped to [-pi, pi)."""
    e = states - ref
    return torch.cat([e[..., :5], wrap_angle(e[..., 5:])], -1)


def _box_qp(H: torch.Tensor, g: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, iterations: int = 12):
    """``argmin 1/2 x'Hx + g'x`` subject to ``lo <= x <= hi`` (``H`` ``(B, n, n)`` positive definite), by
    projected Newton (Tassa et al., 2014), batched; returns ``x`` ``(B, n)`` and the free set ``(B, n)``.
    Rows whose unconstrained minimum is feasible (most) take it directly; the others iterate."""
    x, _ = torch.linalg.solve_ex(H, -g[..., None])
    x = x[..., 0]
    active = ~((x >= lo) & (x <= hi)).all(-1)
    free = torch.ones_like(g, dtype=torch.bool)
    if not bool(active.any()):
        return x, free
    rows = torch.nonzero(active).flatten()
    xr, fr = _projected_newton(H[rows], g[rows], lo[rows], hi[rows], iterations)
    x = x.index_copy(0, rows, xr)
    free = free.index_copy(0, rows, fr)
    return x, free


def _projected_newton(H, g, lo, hi, iterations: int):
    x = torch.clamp(torch.zeros_like(g), lo, hi)
    steps = 0.5 ** torch.arange(10, dtype=g.dtype, device=g.device)  # (m,)

    def value(y):
        return 0.5 * (y[..., None, :] @ H.unsqueeze(-3) @ y[..., None])[..., 0, 0] + (g.unsqueeze(-2) * y).sum(-1)

    for _ in range(iterations):
        grad = (H @ x[..., None])[..., 0] + g
        clamped = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        d = _masked_solve(H, -grad, ~clamped)
        if bool((d.abs() <= 1e-12 * (1.0 + x.abs())).all()):
            break
        cand = torch.clamp(x[:, None] + steps[None, :, None] * d[:, None], lo[:, None], hi[:, None])  # (B, m, n)
        f0 = value(x[:, None])[:, 0]
        fc = value(cand)
        better = fc <= f0[:, None] + 1e-12 * f0.abs()[:, None]
        pick = better.to(torch.int8).argmax(1)
        take = better.any(1)
        x = torch.where(take[:, None], cand[torch.arange(x.shape[0], device=x.device), pick], x)
    grad = (H @ x[..., None])[..., 0] + g
    return x, ~(((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)))


def _masked_solve(H: torch.Tensor, rhs: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """Solve ``H_ff d_f = rhs_f`` with ``d`` zero on the clamped components (identity rows there)."""
    m = free.to(H.dtype)
    Hm = H * m[:, :, None] * m[:, None, :] + torch.diag_embed(1.0 - m)
    d, _ = torch.linalg.solve_ex(Hm, (rhs * m)[..., None])
    return d[..., 0] * m


def _free_gain(H: torch.Tensor, Hux: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """``K = -H_ff^-1 Hux_f`` ``(B, n, nx)``, zero rows on the clamped components."""
    m = free.to(H.dtype)
    Hm = H * m[:, :, None] * m[:, None, :] + torch.diag_embed(1.0 - m)
    K, _ = torch.linalg.solve_ex(Hm, -(Hux * m[:, :, None]))
    return K * m[:, :, None]


# ----- the controller -------------------------------------------------------------------------------------


class ILQRController(Controller):
    """iLQR tracking for the DET: the A4 action of :class:`ILQRSolver` applied as the 12 wheel controls."""

    vehicle = "det"
    name = "ilqr"

    def __init__(self, params: ILQRParams | None = None):
        self.params = params if params is not None else controller_params(self.name, ILQRParams)
        self._solver: ILQRSolver | None = None
        self._warm: torch.Tensor | None = None  # (B, N, 4) the previous step's solution
        self.iterations: list[torch.Tensor] = []  # per step, (B,) iterations (for the benchmarks; 0 where not running)

    def reset(self, batch: ScenarioBatch) -> None:
        self._warm = None
        self.iterations = []

    def control(self, obs: Observation, plan: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        det = obs.vehicle_params
        if self._solver is None or self._solver.det is not det:
            self._solver = ILQRSolver(det, self.params)
        solver = self._solver
        N = self.params.horizon
        f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
        ref = reference_states(anchor.to(**f64), plan.to(**f64), N, det.cog_to_center)
        s0 = obs.vehicle_state.to(**f64)
        B = s0.shape[0]
        first = torch.full((B,), obs.step == 0, dtype=torch.bool, device=s0.device)
        guess = self._feedforward(s0, ref, det, solver.steer_max)
        a_cur = reduce_control("A4", obs.control_prev.to(**f64))
        if obs.step == 0:
            a_cur = guess[:, 0]  # nothing is in force yet: the R penalty pulls towards the feed-forward guess
        init, alternative = guess, None
        if self._warm is not None and self._warm.shape[0] == B and obs.step > 0:
            # the previous solution shifted by one interval, unless the feed-forward guess is cheaper: a truck
            # braked to a standstill has no gradient out of it (friction and vx >= 0), so only a fresh guess
            # gets it going again
            init, alternative = torch.cat([self._warm[:, 1:], self._warm[:, -1:]], 1), guess
        # only the running scenarios are solved (the engine ignores the others' control; they keep their guess)
        run = None if bool(obs.active.all()) else torch.nonzero(obs.active).flatten()
        pick = (lambda x: x) if run is None else (lambda x: None if x is None else x.index_select(0, run))  # noqa: E731
        sol = solver.solve(pick(s0), pick(a_cur), pick(ref), pick(init), pick(first), alternative=pick(alternative))
        actions, iterations, cost = sol.actions, sol.iterations, sol.cost
        if run is not None:
            actions = init.index_copy(0, run, actions)
            iterations = torch.zeros(B, dtype=iterations.dtype, device=s0.device).index_copy(0, run, iterations)
            cost = torch.zeros(B, **f64).index_copy(0, run, cost)
        self._warm = actions
        self.iterations.append(iterations)
        u = expand_action("A4", actions[:, 0])
        bad = ~torch.isfinite(cost)
        u = torch.where(bad[:, None], torch.full_like(u, float("nan")), u)
        return u.to(obs.ego_xy.dtype)

    @staticmethod
    def _feedforward(s0: torch.Tensor, ref: torch.Tensor, det: DETParams, steer_max: float) -> torch.Tensor:
        """``(B, N, 4)`` a first guess: the torque for the reference's acceleration plus the resistances, and
        front-rear-opposite steering for its curvature."""
        v = torch.cat([s0[:, None, 0], ref[..., 0]], 1)
        acc = (v[:, 1:] - v[:, :-1]) / DT
        vr = ref[..., 0]
        resist = det.rolling_resistance * det.mass * det.gravity + 0.5 * det.air_density * det.drag_coefficient * det.frontal_area * vr * vr
        torque = (det.mass * acc + torch.where(vr > 0.05, resist, torch.zeros_like(resist))) * det.wheel_radius / 6.0
        torque = torch.clamp(torque, -det.torque_brake_max, det.torque_drive_max)
        kappa = torch.where(vr > 0.5, ref[..., 2] / vr.clamp_min(0.5), torch.zeros_like(vr))
        delta = torch.atan(0.5 * (det.axle_x[0] - det.axle_x[2]) * kappa).clamp(-steer_max, steer_max)
        return torch.stack([torque, delta, torch.zeros_like(delta), -delta], -1)


class ILQRSController(ILQRController):
    """iLQR-S: iLQR with the LTR penalties (``q_ltr``, ``q_violation``) switched on."""

    name = "ilqr-s"
