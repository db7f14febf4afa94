"""A higher-fidelity variant of the DET model: what the simplifications of paper Sec. III-B cost.

The base model (:mod:`nutruck.vehicle.det`) makes four simplifications that a truck engineer would
question.  This module adds each one back, switchable, on top of exactly the base equations:

1. **Tyre relaxation length** (transient slip).  A tyre needs to roll about a relaxation length
   ``sigma`` before its lateral force builds up.  Per wheel, a lagged slip angle ``alpha'_i`` (an extra
   state) follows the kinematic slip angle ``alpha_i`` of the base model with a speed-dependent time
   constant ``sigma / v``::

       d alpha'_i / dt = max(|v_long,i|, v_relax) / sigma * (alpha_i - alpha'_i)

   and the cornering force is evaluated at ``alpha'_i``.  ``v_relax`` keeps the lag finite near
   standstill.  ``sigma = 0`` uses ``alpha_i`` directly (the base model).

2. **Load-dependent peak force**.  The base model's ``D`` is one number for every wheel and load.  Here
   the peak force of wheel i follows its vertical load ``Fz_i`` with a degressive (saturating) factor,
   around the nominal load ``Fz0_i`` = the wheel's static load (so that a truck at rest has the base
   model's ``D`` on every wheel)::

       r_i = max(Fz_i, 0) / Fz0_i,     D_i = D * (1 + lambda_Fz * (r_i * (1 + p_D2 * (r_i - 1)) - 1))

   ``lambda_Fz = 1`` is full load sensitivity (``D_i = D r_i (1 + p_D2 (r_i - 1))``, ``p_D2 < 0``: an
   overloaded tyre grips less per newton), ``lambda_Fz = 0`` the base model.  The cornering stiffness
   ``K_i = B_i C D_i`` saturates with load as in the Magic Formula (``K ~ sin(2 atan(Fz / (p_K Fz0)))``)::

       K_i / K_0 = 1 + lambda_Fz * (sin(2 atan(r_i / p_K)) / sin(2 atan(1 / p_K)) - 1),
       B_i = B * (K_i / K_0) / (D_i / D)

   (``p_K = 0`` instead keeps ``B`` and so scales the stiffness with ``D_i``).  A lifted wheel
   (``Fz_i <= 0``) has no grip.

3. **Combined slip** (friction ellipse).  A tyre that transmits a drive/brake force has less lateral
   grip left.  The wheel force ``F_d,i = T_i / R`` is limited to ``+-0.98 * mu_x * D_i`` (by clipping the
   torque) and the cornering force is derated by the ellipse::

       F_alpha,i <- F_alpha,i * sqrt(1 - (F_d,i / (mu_x D_i))^2)

   Rolling resistance is a hysteresis loss, not a friction force, and stays outside the ellipse.

4. **Roll dynamics**.  The base model transfers load instantly, ``sum of left-right differences =
   2 m a_y h / w``.  A real body rolls on its suspension first: with the roll angle ``phi`` (positive
   right side down, i.e. outwards in a left turn; two extra states ``phi, phi_dot``) about a roll axis at
   ground level::

       I_x phi'' = m h a_y + lambda_g m g h phi - k_phi phi - c_phi phi'
       lateral load transfer moment   M_roll = k_phi phi + c_phi phi'

   and wheel i receives ``ky_i * M_roll / (m h)`` (the base model's per-axle sharing of the transfer,
   ``ky_i = params.lat_transfer[i]``).  In steady state ``M_roll = m h a_y / (1 - lambda_g m g h / k_phi)``:
   the same as the base model without the gravity term (``lambda_g = 0``); with it, the lateral shift of
   the rolled CoG adds load transfer (about 8 % here).  The parameters come from a roll natural frequency,
   damping ratio and radius of gyration (:class:`HiFiParams`).  Pitch stays quasi-static (the base
   model's longitudinal transfer ``kx_i a_x``).

**Implementation: one home for the equations.**  The derivative evaluates the base model's own force
equations (:func:`nutruck.vehicle.det._forces`: wheel kinematics, Pacejka, drive and braking forces,
rolling resistance, the exact rolling-resistance load solve, the rigid body) with modified per-wheel
constants: ``D -> D_i * derate_i``, ``B -> B_i``, ``Sh -> Sh + (alpha'_i - alpha_i)`` (so the Pacejka
curve is read at the lagged slip angle), ``Fs -> Fs + ky M_roll / (m h)`` and ``ky -> 0`` with roll, and
the torque clipped to the ellipse.  Whatever the base model does is therefore done here too.
The loads depend on ``a_x`` (and, without roll, ``a_y``) and the peak forces on the loads; that loop is
resolved by fixed-point passes after a first pass at the constant ``D`` (3 with roll, gain about 0.03 per
pass; 6 without, gain about 0.2; ``aux["fp_residual"]`` reports the last change).

State ``x = [vx, vy, wz, px, py, psi, alpha'_1..alpha'_6, phi, phi_dot]`` ``(..., 14)``; control as the base
model ``(..., 12)``.  Integrate with :func:`rk4_rollout` (the fidelity protocol runs it at 1 kHz).
With every effect switched off (:meth:`HiFiParams.base`) the derivative equals the base model's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from .det import DETModel, _Consts, _forces
from .params import DETParams, load_params

HIFI_STATE_DIM = 14
ALPHA = slice(6, 12)
PHI, PHI_DOT = 12, 13


@dataclass(frozen=True)
class HiFiParams:
    """The extra effects of :class:`HiFiDETModel` (SI units).  Defaults are a loaded 3-axle van truck."""

    relaxation_length: float = 0.7
    """m, tyre lateral relaxation length sigma (truck tyres 0.5-1.0 m); 0 disables the lag."""
    relaxation_speed_floor: float = 1.0
    """m/s, v_relax: the lag rate uses max(|v_long|, v_relax)."""
    load_sensitivity: float = 1.0
    """lambda_Fz in [0, 1]: 1 full load-dependent peak force, 0 the base model's constant D."""
    load_degression: float = -0.1
    """p_D2: relative change of the friction coefficient per unit relative load change (degressive < 0)."""
    stiffness_load_shape: float = 2.0
    """p_K: the cornering stiffness follows sin(2 atan(Fz / (p_K Fz0))) (Magic-Formula pKy2-like, ~1.5-2.5;
    elasticity 0.6 at Fz0 for 2.0); 0: B constant, the stiffness scales with D_i."""
    combined_slip: bool = True
    """Friction-ellipse limit on drive force and cornering force."""
    friction_x_scale: float = 1.0
    """mu_x: longitudinal peak force as a multiple of the lateral peak D_i."""
    roll: bool = True
    """Roll dynamics delay the lateral load transfer (else: the base model's instant transfer)."""
    roll_frequency: float = 1.2
    """Hz, roll natural frequency of the loaded body on its suspension (trucks ~1-1.5 Hz)."""
    roll_damping_ratio: float = 0.35
    """zeta of the roll mode (shock absorbers; trucks ~0.2-0.5)."""
    roll_gyration_radius: float = 0.9
    """m, radius of gyration of the body about its own longitudinal axis (I_x = m (h^2 + r^2))."""
    roll_gravity: float = 1.0
    """lambda_g in [0, 1]: the destabilising moment m g h phi of the rolled CoG (0: none)."""
    fixed_point_iters: int | None = None
    """Fixed-point passes of the load / peak-force loop (only with load sensitivity); None: 3 with roll
    dynamics (loop gain ~0.03 per pass), 6 without (the algebraic lateral transfer, gain ~0.2)."""

    def __post_init__(self) -> None:
        for name in ("relaxation_length", "relaxation_speed_floor", "roll_frequency", "roll_damping_ratio",
                     "roll_gyration_radius", "friction_x_scale", "stiffness_load_shape"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"HiFiParams.{name} must be finite and >= 0, got {v!r}")
        if self.relaxation_length > 0 and self.relaxation_speed_floor <= 0:
            raise ValueError("HiFiParams.relaxation_speed_floor must be positive with a relaxation length")
        if self.roll and self.roll_frequency <= 0:
            raise ValueError("HiFiParams.roll_frequency must be positive with roll dynamics")
        if self.combined_slip and self.friction_x_scale <= 0:
            raise ValueError("HiFiParams.friction_x_scale must be positive with combined slip")
        if not 0 <= self.load_sensitivity <= 1 or not 0 <= self.roll_gravity <= 1:
            raise ValueError("HiFiParams.load_sensitivity and roll_gravity must lie in [0, 1]")
        if self.fixed_point_iters is not None and (int(self.fixed_point_iters) != self.fixed_point_iters
                                                   or self.fixed_point_iters < 1):
            raise ValueError(f"HiFiParams.fixed_point_iters must be a positive integer, got {self.fixed_point_iters!r}")

    @property
    def passes(self) -> int:
        """Fixed-point passes in use (see ``fixed_point_iters``)."""
        if self.fixed_point_iters is not None:
            return int(self.fixed_point_iters)
        return 3 if self.roll else 6

    @classmethod
    def base(cls) -> "HiFiParams":
        """Every extra effect off: the derivative is the base model's."""
        return cls(relaxation_length=0.0, load_sensitivity=0.0, combined_slip=False, roll=False)

    def replace(self, **changes) -> "HiFiParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def only(self, effect: str) -> "HiFiParams":
        """These parameters with only one effect on (``relaxation``, ``load``, ``combined``, ``roll``)."""
        off = dict(relaxation_length=0.0, load_sensitivity=0.0, combined_slip=False, roll=False)
        keep = {"relaxation": "relaxation_length", "load": "load_sensitivity", "combined": "combined_slip",
                "roll": "roll"}
        if effect not in keep:
            raise ValueError(f"unknown hi-fi effect {effect!r}; choose from {sorted(keep)}")
        off.pop(keep[effect])
        return dataclasses.replace(self, **off)

    # ----- derived roll parameters ------------------------------------------------------------------
    def roll_inertia(self, p: DETParams) -> float:
        """I_x about the ground-level roll axis, kg m^2: ``m (h^2 + r_gyr^2)``."""
        return p.mass * (p.cog_height**2 + self.roll_gyration_radius**2)

    def roll_stiffness(self, p: DETParams) -> float:
        """k_phi, N m/rad: the net stiffness ``k_phi - lambda_g m g h`` gives ``roll_frequency``."""
        omega = 2 * math.pi * self.roll_frequency
        return self.roll_inertia(p) * omega**2 + self.roll_gravity * p.mass * p.gravity * p.cog_height

    def roll_damping(self, p: DETParams) -> float:
        """c_phi, N m s/rad: ``2 zeta sqrt((k_phi - lambda_g m g h) I_x)``."""
        net = self.roll_stiffness(p) - self.roll_gravity * p.mass * p.gravity * p.cog_height
        return 2 * self.roll_damping_ratio * math.sqrt(net * self.roll_inertia(p))

    def roll_gradient(self, p: DETParams) -> float:
        """Steady roll angle per unit lateral acceleration, rad/(m/s^2)."""
        net = self.roll_stiffness(p) - self.roll_gravity * p.mass * p.gravity * p.cog_height
        return p.mass * p.cog_height / net


class HiFiDETModel:
    """The base DET equations plus the effects of :class:`HiFiParams`; batched over leading dimensions,
    on the device/dtype of its inputs, differentiable (eager torch)."""

    def __init__(self, params: DETParams | None = None, hifi: HiFiParams | None = None):
        self.params = params if params is not None else load_params()
        self.hifi = hifi if hifi is not None else HiFiParams()
        self.base = DETModel(self.params, fast=False)
        h, p = self.hifi, self.params
        self._ix = h.roll_inertia(p)
        self._kphi = h.roll_stiffness(p) if h.roll else 0.0
        self._cphi = h.roll_damping(p) if h.roll else 0.0

    def consts(self, like: torch.Tensor) -> _Consts:
        return self.base.consts(like)

    # ----- state ------------------------------------------------------------------------------------
    def initial_state(self, state6: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """The hi-fi state ``(..., 14)`` for a base state ``(..., 6)`` in the steady condition of ``control``
        ``(..., 12)``: lagged slip angles equal to the kinematic ones, the body at rest in roll (at its
        steady roll angle for the current lateral acceleration)."""
        _, aux = self.base.derivative(state6, control)
        alpha = aux["alpha"]
        if self.hifi.roll:
            phi = self.hifi.roll_gradient(self.params) * aux["ay"]
        else:
            phi = torch.zeros_like(aux["ay"])
        return torch.cat((state6, alpha, phi[..., None], torch.zeros_like(phi)[..., None]), -1)

    # ----- continuous dynamics ----------------------------------------------------------------------
    def derivative(self, x: torch.Tensor, control: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``dx/dt`` ``(..., 14)`` for ``x`` ``(..., 14)`` and ``control`` ``(..., 12)``; ``aux`` as the base
        model (``ax, ay, ltr`` ``(...)``, ``fz, alpha, f_alpha`` ``(..., 6)``) plus ``fp_residual`` ``(...)``,
        the largest load change (N) of the last fixed-point pass."""
        if x.shape[-1:] != (HIFI_STATE_DIM,):
            raise ValueError(f"hi-fi DET state must have a last dimension of 14, got {tuple(x.shape)}")
        if control.shape[-1:] != (12,) or control.dtype != x.dtype or control.device != x.device:
            raise ValueError(f"control must be (..., 12) on {x.dtype}/{x.device}, got {tuple(control.shape)} "
                             f"{control.dtype}/{control.device}")
        h, k = self.hifi, self.consts(x)
        vx, vy, wz, psi = x[..., 0:1], x[..., 1:2], x[..., 2:3], x[..., 5:6]
        torque, d = control[..., :6], control[..., 6:]
        cos_d, sin_d = torch.cos(d), torch.sin(d)
        changes: dict[str, object] = {}
        # 1. relaxation: the force is evaluated at the lagged slip angle (a shift of Sh by alpha' - alpha)
        if h.relaxation_length > 0:
            alpha = x[..., ALPHA]
            alpha_kin, v_long = _kinematic_slip(vx, vy, wz, cos_d, sin_d, k)
            rate = torch.clamp(v_long.abs(), min=h.relaxation_speed_floor) * (1.0 / h.relaxation_length)
            d_alpha = rate * (alpha_kin - alpha)
            changes["Sh"] = k.Sh + (alpha - alpha_kin)
        else:
            alpha, d_alpha = None, torch.zeros_like(x[..., ALPHA])
        # 4. roll: the lateral transfer comes from the roll states (else the base model's algebraic ky * ay)
        if h.roll:
            phi, phi_dot = x[..., PHI:PHI + 1], x[..., PHI_DOT:PHI_DOT + 1]
            m_roll = self._kphi * phi + self._cphi * phi_dot
            changes["fs"] = k.fs + k.ky * (m_roll * (1.0 / (k.m * self.params.cog_height)))
            changes["ky"] = torch.zeros_like(k.ky)
        # 2./3. peak force D_i(Fz), stiffness B_i(Fz) and the ellipse; with load sensitivity, fixed-point
        # passes on the loads starting from the constant-D pass
        fz = None
        for _ in range(1 + (h.passes if h.load_sensitivity > 0 else 0)):
            peak, b = (k.D, k.B) if fz is None else self._peak(fz, k)
            torque_eff, derate = self._ellipse(torque, peak, k)
            ki = k._replace(D=peak * derate, B=b, **changes)
            ax, ay, wz_dot, fz_new, ltr, alpha_base, f_alpha = _forces(vx, vy, wz, torque_eff, cos_d, sin_d, ki,
                                                                       details=True)
            residual = torch.zeros_like(ax[..., 0]) if fz is None else (fz_new - fz).abs().amax(-1)
            fz = fz_new
        if alpha is None:
            alpha = alpha_base

        if h.roll:
            p = self.params
            phi_ddot = (k.m * p.cog_height * ay + h.roll_gravity * k.m * p.gravity * p.cog_height * phi
                        - self._kphi * phi - self._cphi * phi_dot) * (1.0 / self._ix)
            d_roll = torch.cat((phi_dot, phi_ddot), -1)
        else:
            d_roll = torch.zeros_like(x[..., PHI:])
        cp, sp = torch.cos(psi), torch.sin(psi)
        dx = torch.cat((ax + vy * wz, ay - vx * wz, wz_dot, vx * cp - vy * sp, vx * sp + vy * cp, wz, d_alpha, d_roll), -1)
        aux = {"ax": ax[..., 0], "ay": ay[..., 0], "fz": fz, "ltr": ltr[..., 0], "alpha": alpha, "f_alpha": f_alpha,
               "fp_residual": residual}
        return dx, aux

    def _peak(self, fz: torch.Tensor, k: _Consts) -> tuple[torch.Tensor | float, torch.Tensor | float]:
        """Per-wheel peak force D_i and stiffness factor B_i ``(..., 6)`` for loads ``fz`` (the base model's
        scalars without load sensitivity)."""
        h = self.hifi
        if h.load_sensitivity == 0:
            return k.D, k.B
        r = torch.clamp(fz, min=0.0) / k.fs
        g = r * (1.0 + h.load_degression * (r - 1.0))
        d_rel = 1.0 + h.load_sensitivity * (g - 1.0)
        if h.stiffness_load_shape == 0:
            return k.D * d_rel, k.B
        pk = h.stiffness_load_shape
        k_rel = 1.0 + h.load_sensitivity * (torch.sin(2.0 * torch.atan(r / pk)) / math.sin(2.0 * math.atan(1.0 / pk)) - 1.0)
        return k.D * d_rel, k.B * k_rel / torch.clamp(d_rel, min=1e-6)

    def _ellipse(self, torque: torch.Tensor, peak, k: _Consts) -> tuple[torch.Tensor, torch.Tensor | float]:
        """The wheel torque within the longitudinal friction limit and the cornering derating factor."""
        if not self.hifi.combined_slip:
            return torque, 1.0
        fx_max = self.hifi.friction_x_scale * torch.clamp(torch.as_tensor(peak, dtype=torque.dtype, device=torque.device),
                                                          min=1e-6)
        f = torch.minimum(torch.maximum(torque * k.inv_r, -0.98 * fx_max), 0.98 * fx_max)
        return f / k.inv_r, torch.sqrt(1.0 - (f / fx_max) ** 2)


def _kinematic_slip(vx, vy, wz, cos_d, sin_d, k: _Consts) -> tuple[torch.Tensor, torch.Tensor]:
    """The base model's slip angle and the wheel's rolling speed ``(..., 6)`` (as in ``det._forces``; the
    tests check that both agree)."""
    v_long = cos_d * (vx - wz * k.y) + sin_d * (vy + wz * k.x)
    v_lat = cos_d * (vy + wz * k.x) - sin_d * (vx - wz * k.y)
    return torch.atan2(-v_lat, torch.clamp(v_long.abs(), min=k.v_floor)), v_long


# ---------------------------------------------------------------------------------------------------
# high-accuracy integration (shared by the fidelity protocol's two references)


def substep_controls(model: DETModel, u0: torch.Tensor, applied: torch.Tensor) -> torch.Tensor:
    """The control the base model applies at each 100 Hz substep, ``(B, N*S, 12)``, from the command before
    the first interval ``u0`` ``(B, 12)`` and the applied commands ``applied`` ``(B, N, 12)``
    (:attr:`RolloutResult.controls`): the linear ramp ``u_prev + j/S (u_next - u_prev)`` sampled at each
    substep's start (``control_interp: linear``) or ``u_next`` held (``zoh``)."""
    p = model.params
    S = int(p.substeps)
    u_next = applied
    if p.control_interp == "zoh":
        return u_next.repeat_interleave(S, 1)
    u_prev = torch.cat((u0[:, None], applied[:, :-1]), 1)
    j = torch.arange(S, dtype=applied.dtype, device=applied.device) / S  # (S,)
    u = u_prev[:, :, None] + j[None, None, :, None] * (u_next - u_prev)[:, :, None]
    return u.reshape(applied.shape[0], -1, applied.shape[-1])


def rk4_rollout(derivative, x0: torch.Tensor, u_sub: torch.Tensor, dt: float, refine: int
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Classical RK4 of ``dx/dt = derivative(x, u)[0]`` with the control held piecewise constant over each
    of the ``K`` input samples ``u_sub`` ``(B, K, C)`` of length ``dt``, ``refine`` RK4 steps per sample
    (step ``dt / refine``).  ``x0`` ``(B, D)``.  Returns the states at the sample boundaries ``(B, K+1, D)``
    and the derivative's ``aux`` at each sample's start ``{name: (B, K, ...)}``.

    The input is exactly the piecewise-constant 100 Hz signal that forward Euler sees, so the difference
    to Euler is the integration error alone."""
    h = dt / refine
    x = x0
    states, auxes = [x0], []
    for kk in range(u_sub.shape[1]):
        u = u_sub[:, kk]
        for r in range(refine):
            k1, aux = derivative(x, u)
            if r == 0:
                auxes.append(aux)
            k2 = derivative(x + 0.5 * h * k1, u)[0]
            k3 = derivative(x + 0.5 * h * k2, u)[0]
            k4 = derivative(x + h * k3, u)[0]
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        states.append(x)
    keys = auxes[0].keys() if auxes else ()
    return torch.stack(states, 1), {key: torch.stack([a[key] for a in auxes], 1) for key in keys}
