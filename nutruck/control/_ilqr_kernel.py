"""The C kernel of :class:`nutruck.control.ilqr.ILQRSolver` (``ilqr_kernel.c``): its call.

The kernel runs the solver's whole iteration loop per scenario in C (the same algorithm as the torch code, with
the interval model of ``nutruck/vehicle/det_interval.h``), threads over the batch; :func:`takes` is the dispatch
rule (:func:`nutruck._kernels.takes`: built, not disabled, float64 CPU tensors; non-finite rows are fine: they
come back with a NaN cost and their initial actions, as from the torch code).
"""

from __future__ import annotations

import torch

from .. import _kernels

MAX_HORIZON, MAX_SUBSTEPS = 16, 64
"""The sizes of the kernel's per-scenario arrays."""


def takes(*tensors: torch.Tensor) -> bool:
    return _kernels.takes("ilqr", *tensors, when=all(t.dtype == torch.float64 for t in tensors))


def solve(solver, s0, a_cur, ref, init, first, iterations: int, alternative=None):
    """:meth:`ILQRSolver.solve` by the C kernel (the solver gives the parameters and constants)."""
    from .ilqr import ALTERNATIVE_BELOW, ARMIJO, LINE_SEARCH, MU_DOWN, MU_MAX, MU_MIN, MU_UP, Solution

    det, p = solver.det, solver.params
    B, N = init.shape[:2]
    S = int(det.substeps)
    if N > MAX_HORIZON or S > MAX_SUBSTEPS:
        raise ValueError(f"the C iLQR takes horizons up to {MAX_HORIZON} and {MAX_SUBSTEPS} substeps, got {N} and {S}")
    consts = solver.model._flat_consts()
    basis = solver._const(s0.device)["E"].contiguous()
    P = _kernels.ptr
    cfg = _kernels.struct(
        "ilqr_config", horizon=N, substeps=S, ramp=int(det.control_interp == "linear"), allow_rev=int(det.allow_reverse),
        max_iterations=iterations, n_alpha=len(LINE_SEARCH), dt=float(det.dt), terminal_factor=p.terminal_factor, q=list(p.q),
        r=list(p.r), reg=[1.0 / x**2 for x in p.action_scale], q_ltr=p.q_ltr, q_violation=p.q_violation,
        ltr_max=solver.ltr_threshold, torque_brake_max=det.torque_brake_max, torque_drive_max=det.torque_drive_max,
        steer_step=det.steer_rate_max * det.interval, steer_max=solver.steer_max, tolerance=p.tolerance, mu_init=p.mu_init,
        mu_min=MU_MIN, mu_max=MU_MAX, mu_up=MU_UP, mu_down=MU_DOWN, armijo=ARMIJO, alpha=list(LINE_SEARCH),
        alt_below=ALTERNATIVE_BELOW, consts=P(consts), basis=P(basis))
    s0, a_cur, ref, init = (t.contiguous() for t in (s0, a_cur, ref, init))
    alt = alternative.contiguous() if alternative is not None else None
    fst = first.to(torch.uint8).contiguous()
    actions = s0.new_empty(B, N, 4)
    cost = s0.new_empty(B)
    iters = torch.empty(B, dtype=torch.int64)
    states = s0.new_empty(B, N + 1, 6)
    ratio = s0.new_empty(B, N, S)
    fn = _kernels.library().ilqr_solve_f64

    def run(lo: int, hi: int) -> None:
        r = slice(lo, hi)
        fn(hi - lo, cfg, P(s0[r]), P(a_cur[r]), P(ref[r]), P(init[r]), P(alt[r] if alt is not None else None), P(fst[r]),
           P(actions[r]), P(cost[r]), P(iters[r]), P(states[r]), P(ratio[r]))

    _kernels.parallel(run, B, 8)
    return Solution(actions, cost, iters, states, ratio.abs())
