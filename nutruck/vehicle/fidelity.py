"""Fidelity evaluation of the DET model: the paper's "15-second prediction accuracy" table and its
S-shaped case study, against references one can have without TruckSim.

**Model under test.**  :class:`nutruck.vehicle.det.DETModel` exactly as the simulator runs it: forward
Euler at 100 Hz, the 10 Hz commands ramped linearly to 100 Hz, actuator limits, the standstill projection.

**References** (both see the same initial states and exactly the same piecewise-constant 100 Hz input
the Euler model sees, reconstructed from the applied commands by
:func:`nutruck.vehicle.hifi.substep_controls`):

1. ``rk4-1kHz``: the same continuous-time equations (:meth:`DETModel.derivative`) integrated with
   classical RK4 at 1 kHz (10 steps per 100 Hz input sample).  The difference is the integration error
   of forward Euler alone.  RK4 at 1 kHz is itself converged to far below these errors (see
   ``tests/test_fidelity.py``: the error falls ~16x per halving of the step).
2. ``hifi``: :class:`nutruck.vehicle.hifi.HiFiDETModel` (tyre relaxation, load-dependent peak force,
   combined slip, roll dynamics), same RK4 at 1 kHz.  The difference is what the model's
   simplifications cost.  Optional ablation rows switch on one effect at a time.

**Clips** (:func:`sine_clips`, deterministic for a seed).  ``B`` clips of ``duration_s`` at 10 Hz command
rate.  Clip j starts straight ahead at ``v0 = INITIAL_SPEEDS[j % 6]`` (8 ... 23 m/s, i.e. 29-83 km/h),
all other states zero.  Its commands are sums of sines:

* torque, every wheel: ``T(t) = R/6 [F_res(v0) + m (a_bias + sum_k 2 pi f_k V_k sin(2 pi f_k t + phi_k))]``
  with two components, ``f_k ~ U[0.03, 0.2]`` Hz, speed swings ``V_k ~ U[0.3, 1.5]`` m/s (so
  accelerations up to ~1.9 m/s^2), a bias ``a_bias ~ U[-0.1, 0.1]`` m/s^2 and ``F_res`` the rolling
  resistance and drag at ``v0``; plus a left/right torque-vectoring difference ``+-T_diff sin(2 pi f_d t +
  phi_d)``, ``T_diff ~ U[0, 300]`` N m, ``f_d ~ U[0.05, 0.3]`` Hz;
* steering: one shape ``s(t) = w(t) sum_k b_k sin(2 pi g_k t + theta_k)`` (three components,
  ``g_k ~ U[0.05, 0.3]`` Hz, ``b_k ~ U[0.3, 1]``, normalised to ``max |s| = 1``, faded in by
  ``w(t) = (1 - cos(pi t / 1.5)) / 2`` over the first 1.5 s), applied per axle with the gains of one of
  three steering modes cycled over the clips: ``front`` (1, 0, 0), ``fro`` (1, 0, -1: front and rear
  opposite), ``rwl`` (1, 0.5, 0: front and middle); ``delta_axle(t) = A * gain_axle * s(t)``, both
  wheels of an axle alike.
* The amplitude ``A`` is calibrated per clip (five batched passes of the model) so that the clip's peak
  LTR hits a target spread evenly over ``[0.05, 0.8]``, capped by the steering-rate limit
  (``0.9 * steer_rate_max``) and 0.5 rad; in the same passes a constant torque offset per clip makes up
  for the cornering drag of the steering, so that the mean speed follows the planned profile.  So LTR
  spans about 0-0.8 (low-speed clips with front-only steering saturate the tyres below their target),
  the truck never rolls over and the speeds stay above the slip speed floor (min ~3 m/s).

**Errors.**  At every 100 Hz sample after the start, pooled over clips and time: MAE and RMSE of
``px, py`` (m), ``psi`` (deg), ``vx, vy`` (m/s), ``wz`` (deg/s) and LTR (at each substep's derivative
evaluation).  :func:`run_fidelity` measures them and returns a :class:`FidelityResult`;
:func:`nutruck.report.fidelity.write_fidelity` writes it as ``fidelity.md`` (the paper's table layout, one
table per reference), ``fidelity.csv`` and ``s_curve.png`` (one S-shaped steering manoeuvre over time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .det import DETModel
from .hifi import HiFiDETModel, HiFiParams, rk4_rollout, substep_controls
from .params import DETParams, load_params

INITIAL_SPEEDS = (8.0, 11.0, 14.0, 17.0, 20.0, 23.0)
"""m/s, initial forward speeds, cycled over the clips."""
STEER_MODES = {"front": (1.0, 0.0, 0.0), "fro": (1.0, 0.0, -1.0), "rwl": (1.0, 0.5, 0.0)}
"""Per-axle steering gains (front, middle, rear) of the clip steering modes."""
LTR_TARGET_RANGE = (0.05, 0.8)
QUANTITIES = ("px", "py", "psi", "vx", "vy", "wz", "ltr")
"""The compared quantities: position (m), heading (deg), velocities (m/s), yaw rate (deg/s) and LTR."""


# ---------------------------------------------------------------------------------------------------
# clips


@dataclass
class Clips:
    """``B`` open-loop test clips of ``N`` 10 Hz commands.

    ``state0`` ``(B, 6)``; ``u0`` ``(B, 12)`` the command at t = 0; ``controls`` ``(B, N, 12)`` the commands
    at t = 0.1 ... N * 0.1 s (the DET rollout convention); ``v0`` ``(B,)`` m/s; ``mode`` the steering mode
    of each clip; ``ltr_target`` ``(B,)`` the calibration target of the peak LTR."""

    state0: torch.Tensor
    u0: torch.Tensor
    controls: torch.Tensor
    v0: torch.Tensor
    mode: list[str]
    ltr_target: torch.Tensor


def _resistance(p: DETParams, v: np.ndarray) -> np.ndarray:
    """Rolling resistance plus aerodynamic drag at speed ``v``, N."""
    return p.rolling_resistance * p.mass * p.gravity + 0.5 * p.air_density * p.drag_coefficient * p.frontal_area * v * v


def _torques(p: DETParams, t: np.ndarray, v0: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(B, T, 6)`` wheel torques at times ``t`` ``(T,)`` and ``(B, T)`` the planned speed profile (the
    speed the torques would give on a straight road)."""
    b = v0.shape[0]
    f = rng.uniform(0.03, 0.2, (b, 2, 1))
    swing = rng.uniform(0.3, 1.5, (b, 2, 1))
    phase = rng.uniform(0, 2 * math.pi, (b, 2, 1))
    bias = rng.uniform(-0.1, 0.1, (b, 1))
    accel = bias + (2 * math.pi * f * swing * np.sin(2 * math.pi * f * t + phase)).sum(1)  # (B, T)
    v_plan = v0[:, None] + bias * t + (swing * (np.cos(phase) - np.cos(2 * math.pi * f * t + phase))).sum(1)
    common = p.wheel_radius / 6 * (_resistance(p, v0)[:, None] + p.mass * accel)
    t_diff = rng.uniform(0, 300, (b, 1))
    f_d = rng.uniform(0.05, 0.3, (b, 1))
    phi_d = rng.uniform(0, 2 * math.pi, (b, 1))
    diff = t_diff * np.sin(2 * math.pi * f_d * t + phi_d)
    side = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    return common[..., None] + diff[..., None] * side, v_plan


def _fade(t: np.ndarray, t_fade: float = 1.5) -> np.ndarray:
    return np.where(t < t_fade, 0.5 * (1 - np.cos(math.pi * np.clip(t, 0, t_fade) / t_fade)), 1.0)


def _steer_shape(t: np.ndarray, b: int, rng: np.random.Generator) -> np.ndarray:
    """``(B, T)`` steering shapes with ``max |s| = 1``."""
    g = rng.uniform(0.05, 0.3, (b, 3, 1))
    amp = rng.uniform(0.3, 1.0, (b, 3, 1))
    theta = rng.uniform(0, 2 * math.pi, (b, 3, 1))
    s = (amp * np.sin(2 * math.pi * g * t + theta)).sum(1) * _fade(t)
    return s / np.abs(s).max(1, keepdims=True)


def _wheel_gains(modes: list[str]) -> np.ndarray:
    """``(B, 6)`` per-wheel steering gains."""
    return np.array([[STEER_MODES[m][a] for a in (0, 0, 1, 1, 2, 2)] for m in modes])


def _amplitude_cap(p: DETParams, shape: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """``(B,)`` the largest amplitude within 0.9 x the steering-rate limit (per 10 Hz step) and 0.5 rad."""
    rate = np.abs(np.diff(shape, axis=1)).max(1) * np.abs(gains).max(1)
    return np.minimum(0.9 * p.steer_rate_max * p.interval / np.maximum(rate, 1e-9), 0.5 / np.abs(gains).max(1))


def _assemble(p: DETParams, v0: np.ndarray, torque: np.ndarray, steer: np.ndarray, dtype, device
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    u = torch.as_tensor(np.concatenate((torque, steer), -1), dtype=dtype, device=device)  # (B, N+1, 12)
    state0 = torch.zeros(v0.shape[0], 6, dtype=dtype, device=device)
    state0[:, 0] = torch.as_tensor(v0, dtype=dtype, device=device)
    return state0, u[:, 0], u[:, 1:]


def _calibrate(model: DETModel, state0, torque, v_plan, shape, gains, target, cap, iters: int = 5
               ) -> tuple[np.ndarray, np.ndarray]:
    """Steering amplitudes ``(B,)`` whose peak LTR (base model, batched rollouts) approaches ``target``, and
    the torques ``(B, T, 6)`` with a constant offset per clip that makes up for the speed the steering
    costs (cornering drag), so that the mean speed follows ``v_plan`` ``(B, T)``."""
    p = model.params
    amp = np.minimum(np.full(target.shape, 0.05), cap)
    offset = np.zeros(target.shape)
    horizon = max(v_plan.shape[1] - 1, 1) * p.interval
    for _ in range(iters):
        steer = amp[:, None, None] * gains[:, None, :] * shape[:, :, None]
        tq = np.clip(torque + offset[:, None, None], -p.torque_brake_max, p.torque_drive_max)
        _, u0, controls = _assemble(p, state0[:, 0].cpu().numpy(), tq, steer, state0.dtype, state0.device)
        r = model.rollout(state0, controls, u0)
        peak = r.ltr.amax(1).cpu().numpy()
        scale = np.clip(target / np.maximum(peak, 1e-4), 0.25, 4.0)
        amp = np.minimum(amp * scale, cap)
        v = r.states[:, ::p.substeps, 0].cpu().numpy()
        offset += p.wheel_radius / 6 * p.mass * (v_plan - v).mean(1) / (horizon / 2)
    return amp, np.clip(torque + offset[:, None, None], -p.torque_brake_max, p.torque_drive_max)


def sine_clips(num_clips: int = 124, duration_s: float = 15.0, seed: int = 0, model: DETModel | None = None,
               dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> Clips:
    """The sum-of-sines test clips of the module docstring (deterministic for ``seed``); the steering
    amplitude is calibrated with ``model`` (default: the shipped parameters, eager)."""
    model = model if model is not None else DETModel(fast=False)
    p = model.params
    n = _num_steps(p, duration_s)
    if num_clips < 1:
        raise ValueError(f"num_clips must be positive, got {num_clips}")
    rng = np.random.default_rng(seed)
    t = np.arange(n + 1) * p.interval
    v0 = np.array([INITIAL_SPEEDS[j % len(INITIAL_SPEEDS)] for j in range(num_clips)])
    modes = [list(STEER_MODES)[(j // len(INITIAL_SPEEDS)) % len(STEER_MODES)] for j in range(num_clips)]
    lo, hi = LTR_TARGET_RANGE
    target = lo + (hi - lo) * rng.permutation(num_clips) / max(num_clips - 1, 1)
    torque, v_plan = _torques(p, t, v0, rng)
    shape = _steer_shape(t, num_clips, rng)
    gains = _wheel_gains(modes)
    state0, _, _ = _assemble(p, v0, torque, np.zeros_like(torque), dtype, device)
    cap = _amplitude_cap(p, shape, gains)
    amp, torque = _calibrate(model, state0, torque, v_plan, shape, gains, target, cap)
    steer = amp[:, None, None] * gains[:, None, :] * shape[:, :, None]
    state0, u0, controls = _assemble(p, v0, torque, steer, dtype, device)
    return Clips(state0, u0, controls, state0[:, 0].clone(), modes, torch.as_tensor(target, dtype=dtype, device=device))


def s_curve_clip(duration_s: float = 15.0, v0: float = 15.0, ltr_peak: float = 0.6, model: DETModel | None = None,
                 dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> Clips:
    """One S-shaped manoeuvre: straight at ``v0`` for 2 s, front-axle steering through one full sine
    period of 8 s (left, then right: an S-shaped path), straight again; torque holds the speed against
    rolling resistance and drag.  The amplitude is calibrated to a peak LTR of ``ltr_peak``."""
    model = model if model is not None else DETModel(fast=False)
    p = model.params
    n = _num_steps(p, duration_s)
    t = np.arange(n + 1) * p.interval
    t0, period = 2.0, min(8.0, max(duration_s - 3.0, 1.0))
    inside = (t >= t0) & (t <= t0 + period)
    shape = np.where(inside, np.sin(2 * math.pi * (t - t0) / period), 0.0)
    shape = shape / max(np.abs(shape).max(), 1e-9)
    v = np.array([v0])
    torque = np.broadcast_to((p.wheel_radius / 6 * _resistance(p, v))[:, None, None], (1, n + 1, 6)).copy()
    gains = _wheel_gains(["front"])
    state0, _, _ = _assemble(p, v, torque, np.zeros_like(torque), dtype, device)
    cap = _amplitude_cap(p, shape[None], gains)
    amp, torque = _calibrate(model, state0, torque, np.full((1, n + 1), v0), shape[None], gains, np.array([ltr_peak]), cap)
    steer = amp[:, None, None] * gains[:, None, :] * shape[None, :, None]
    state0, u0, controls = _assemble(p, v, torque, steer, dtype, device)
    return Clips(state0, u0, controls, state0[:, 0].clone(), ["front"], torch.tensor([ltr_peak], dtype=dtype))


def _cat_clips(a: Clips, b: Clips) -> Clips:
    """One batch of the clips of ``a`` followed by those of ``b`` (same duration)."""
    if a.controls.shape[1] != b.controls.shape[1]:
        raise ValueError("clips to batch together need the same duration")
    return Clips(torch.cat((a.state0, b.state0)), torch.cat((a.u0, b.u0)), torch.cat((a.controls, b.controls)),
                 torch.cat((a.v0, b.v0)), a.mode + b.mode, torch.cat((a.ltr_target, b.ltr_target.to(a.ltr_target))))


def _num_steps(p: DETParams, duration_s: float) -> int:
    n = round(duration_s / p.interval)
    if n < 1 or abs(n * p.interval - duration_s) > 1e-9:
        raise ValueError(f"duration_s must be a positive multiple of the control interval {p.interval} s, got {duration_s}")
    return n


# ---------------------------------------------------------------------------------------------------
# trajectories and errors


@dataclass
class Trajectory:
    """States ``(B, K+1, 6)`` at the 100 Hz samples (including t = 0), LTR ``(B, K)`` and loads
    ``(B, K, 6)`` at each sample's start."""

    states: torch.Tensor
    ltr: torch.Tensor
    fz: torch.Tensor

    def rows(self, sl: slice) -> "Trajectory":
        """The clips ``sl`` of the batch."""
        return Trajectory(self.states[sl], self.ltr[sl], self.fz[sl])


def simulate(model: DETModel, clips: Clips, refine: int = 10) -> tuple[Trajectory, Trajectory, torch.Tensor]:
    """The model under test and the first reference on ``clips``: the Euler trajectory, the RK4 trajectory
    of the same equations (``refine`` RK4 steps per 100 Hz sample) and the 100 Hz input ``(B, K, 12)``
    that both saw (the commands after the actuator limits, ramped as the model ramps them)."""
    r = model.rollout(clips.state0, clips.controls, clips.u0)
    euler = Trajectory(r.states, r.ltr, r.fz)
    u_sub = substep_controls(model, clips.u0, r.controls)
    dt = float(model.params.dt)
    xs, aux = rk4_rollout(model.derivative, clips.state0, u_sub, dt, refine)
    rk4 = Trajectory(xs, aux["ltr"], aux["fz"])
    return euler, rk4, u_sub


def simulate_hifi(model: DETModel, clips: Clips, u_sub: torch.Tensor, hifi: HiFiParams, refine: int = 10
                  ) -> tuple[Trajectory, float]:
    """The hi-fi variant on the same 100 Hz input; also the largest fixed-point residual seen (N)."""
    hm = HiFiDETModel(model.params, hifi)
    x0 = hm.initial_state(clips.state0, u_sub[:, 0])
    xs, aux = rk4_rollout(hm.derivative, x0, u_sub, float(model.params.dt), refine)
    return Trajectory(xs[..., :6], aux["ltr"], aux["fz"]), float(aux["fp_residual"].max())


def errors(model: Trajectory, ref: Trajectory, clips: torch.Tensor | None = None) -> dict[str, dict[str, float]]:
    """``{"MAE": {q: value}, "RMSE": {q: value}}`` for the quantities :data:`QUANTITIES`, pooled over clips
    (those of the bool mask ``clips`` ``(B,)``, default all) and the 100 Hz samples after the start; angles
    in degrees."""
    if clips is not None:
        model, ref = _select(model, clips), _select(ref, clips)
    e_s = (model.states[:, 1:] - ref.states[:, 1:]).to(torch.float64)
    deg = 180.0 / math.pi
    cols = {"px": e_s[..., 3], "py": e_s[..., 4], "psi": e_s[..., 5] * deg, "vx": e_s[..., 0], "vy": e_s[..., 1],
            "wz": e_s[..., 2] * deg, "ltr": (model.ltr - ref.ltr).to(torch.float64)}
    out = {"MAE": {}, "RMSE": {}}
    for q in QUANTITIES:
        e = cols[q]
        if not torch.isfinite(e).all():
            raise FloatingPointError(f"fidelity: non-finite {q} error (a trajectory diverged)")
        out["MAE"][q] = float(e.abs().mean())
        out["RMSE"][q] = float(torch.sqrt((e * e).mean()))
    return out


def _select(tr: Trajectory, mask: torch.Tensor) -> Trajectory:
    return Trajectory(tr.states[mask], tr.ltr[mask], tr.fz[mask])


LTR_BINS = ((0.0, 0.3), (0.3, 0.6), (0.6, 1.0))
"""Peak-LTR classes of the clips (by the model under test) for the breakdown table."""


def errors_by_peak_ltr(model: Trajectory, ref: Trajectory) -> dict[str, tuple[int, dict[str, dict[str, float]]]]:
    """:func:`errors` per class of :data:`LTR_BINS` of the clips' peak LTR: ``{label: (clips, errors)}``."""
    peak = model.ltr.amax(1)
    out = {}
    for lo, hi in LTR_BINS:
        mask = (peak >= lo) & (peak < hi)
        if bool(mask.any()):
            out[f"{lo:.1f}-{hi:.1f}"] = (int(mask.sum()), errors(model, ref, mask))
    return out


# ---------------------------------------------------------------------------------------------------
# the protocol


@dataclass
class SCurveCase:
    """The S-shaped manoeuvre: its 100 Hz input ``(1, K, 12)``, the model's trajectory, both references'
    and the model's errors against each (``errors[reference]``, as :func:`errors` gives them)."""

    u_sub: torch.Tensor
    euler: Trajectory
    rk4: Trajectory
    hifi: Trajectory
    errors: dict[str, dict[str, dict[str, float]]]


@dataclass
class FidelityResult:
    """What :func:`run_fidelity` measured.

    ``table[reference][metric][quantity]`` (references ``rk4-1kHz``, ``hifi`` and, with ablations,
    ``hifi-<effect>``; metrics ``MAE``, ``RMSE``; quantities :data:`QUANTITIES` in m, deg, m/s, deg/s);
    ``clip_stats`` describes the clips (peak LTR range, speed range, steering amplitude range);
    ``seconds`` the run time; ``params`` and ``hifi`` the model's and the hi-fi variant's parameters."""

    table: dict[str, dict[str, dict[str, float]]]
    clip_stats: dict[str, float]
    num_clips: int
    duration_s: float
    seconds: float
    params: DETParams
    hifi: HiFiParams
    s_curve: SCurveCase
    fixed_point_residual: dict[str, float] = field(default_factory=dict)
    """N, per hi-fi reference: the largest load change of the last fixed-point pass over all evaluations."""
    by_peak_ltr: dict[str, dict[str, tuple[int, dict[str, dict[str, float]]]]] = field(default_factory=dict)
    """``by_peak_ltr[reference][class] = (clips, errors)``: the table per class of the clips' peak LTR."""


def run_fidelity(num_clips: int = 124, duration_s: float = 15.0, device: str | torch.device = "cpu",
                 *, seed: int = 0, params: DETParams | None = None, hifi: HiFiParams | None = None,
                 ablation: bool = True, refine: int = 10, dtype: torch.dtype = torch.float64) -> FidelityResult:
    """Run the fidelity protocol (module docstring): ``num_clips`` clips of ``duration_s`` batched in one
    rollout each for the model and every reference, and the S-shaped case.  ``ablation`` adds one hi-fi
    reference per single effect; ``refine`` RK4 steps per 100 Hz sample (10: 1 kHz).  The model under test
    runs in ``dtype`` too.  :func:`nutruck.report.fidelity.write_fidelity` writes the result."""
    t_start = time.perf_counter()
    model = DETModel(params if params is not None else load_params(), fast=False)
    hifi = hifi if hifi is not None else HiFiParams()
    with torch.no_grad():
        clips = sine_clips(num_clips, duration_s, seed, model, dtype, device)
        s_clip = s_curve_clip(duration_s, model=model, dtype=dtype, device=device)
        both = _cat_clips(clips, s_clip)  # the S-shaped case rides along as the last row of the one batch
        test, case = slice(0, num_clips), slice(num_clips, num_clips + 1)
        euler, rk4, u_sub = simulate(model, both, refine=refine)
        table = {"rk4-1kHz": errors(euler.rows(test), rk4.rows(test))}
        by_ltr = {"rk4-1kHz": errors_by_peak_ltr(euler.rows(test), rk4.rows(test))}
        s_err = {"rk4-1kHz": errors(euler.rows(case), rk4.rows(case))}
        variants = {"hifi": hifi}
        if ablation:
            variants.update({f"hifi-{e}": hifi.only(e) for e in ("relaxation", "load", "combined", "roll")})
        residual = {}
        for name, hp in variants.items():
            traj, residual[name] = simulate_hifi(model, both, u_sub, hp, refine)
            table[name] = errors(euler.rows(test), traj.rows(test))
            by_ltr[name] = errors_by_peak_ltr(euler.rows(test), traj.rows(test))
            if name == "hifi":
                s_hifi = traj.rows(case)
                s_err["hifi"] = errors(euler.rows(case), s_hifi)
        stats = _clip_stats(model, clips, euler.rows(test))
    s_curve = SCurveCase(u_sub[case], euler.rows(case), rk4.rows(case), s_hifi, s_err)
    return FidelityResult(table, stats, num_clips, duration_s, time.perf_counter() - t_start, model.params, hifi, s_curve,
                          residual, by_ltr)


def _clip_stats(model: DETModel, clips: Clips, euler: Trajectory) -> dict[str, float]:
    peak = euler.ltr.amax(1)
    vx = euler.states[..., 0]
    steer = clips.controls[..., 6:].abs().amax((1, 2))
    return {"ltr_peak_min": float(peak.min()), "ltr_peak_max": float(peak.max()), "ltr_peak_median": float(peak.median()),
            "vx_min": float(vx.min()), "vx_max": float(vx.max()), "steer_max_min_rad": float(steer.min()),
            "steer_max_max_rad": float(steer.max()), "rollovers": int(model.rollover(euler.ltr).any(1).sum())}
