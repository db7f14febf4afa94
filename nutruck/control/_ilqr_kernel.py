"""The C kernel of :class:`nutruck.control.ilqr.ILQRSolver` (``ilqr_kernel.c``): its loader and call.

The kernel runs the solver's whole iteration loop per scenario in C (the same algorithm as the torch code,
with the interval model of ``nutruck/vehicle/det_interval.h``); :func:`takes` says whether it can take a
call (built, not disabled, finite float64 CPU tensors).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from .. import _cbuild

_HERE = Path(__file__).parent
_LIB: list = []


class _Config(ctypes.Structure):
    _fields_ = [(n, ctypes.c_int) for n in ("horizon", "substeps", "ramp", "allow_rev", "max_iterations", "n_alpha")] + [
        ("dt", ctypes.c_double), ("terminal_factor", ctypes.c_double), ("q", ctypes.c_double * 6), ("r", ctypes.c_double * 4),
        ("reg", ctypes.c_double * 4), ("q_ltr", ctypes.c_double), ("q_violation", ctypes.c_double), ("ltr_max", ctypes.c_double),
        ("torque_brake_max", ctypes.c_double), ("torque_drive_max", ctypes.c_double), ("steer_step", ctypes.c_double),
        ("steer_max", ctypes.c_double), ("tolerance", ctypes.c_double), ("mu_init", ctypes.c_double), ("mu_min", ctypes.c_double),
        ("mu_max", ctypes.c_double), ("mu_up", ctypes.c_double), ("mu_down", ctypes.c_double), ("armijo", ctypes.c_double),
        ("alpha", ctypes.c_double * 8), ("consts", ctypes.c_void_p), ("basis", ctypes.c_void_p)]


def library():
    if _LIB:
        return _LIB[0]
    src = _HERE.joinpath("ilqr_kernel.c").read_text()
    src = src.replace('#include "ilqr_kernel.h"', _HERE.joinpath("ilqr_kernel.h").read_text())
    src = src.replace('#include "../vehicle/det_interval.h"', _HERE.parent.joinpath("vehicle", "det_interval.h").read_text())

    def declare(lib):
        p = ctypes.c_void_p
        fn = lib.ilqr_solve_f64
        fn.argtypes = [ctypes.c_long, ctypes.POINTER(_Config), p, p, p, p, p, p, p, p, p, p, p]
        fn.restype = None

    lib = _cbuild.load("ilqr_kernel", src, ["-O3", "-march=native", "-fno-math-errno", "-shared", "-fPIC"], declare=declare)
    if lib is not None:
        _LIB.append(lib)
    return lib


def takes(*tensors: torch.Tensor) -> bool:
    """float64 CPU tensors without autograd and a built library (non-finite rows are fine: they come back with
    a NaN cost and their initial actions, as from the torch code)."""
    return all(t.dtype == torch.float64 for t in tensors) and _cbuild.takes(*tensors) and library() is not None


def solve(solver, s0, a_cur, ref, init, first, iterations: int, alternative=None):
    """:meth:`ILQRSolver.solve` by the C kernel (the solver gives the parameters and constants)."""
    from .ilqr import ARMIJO, LINE_SEARCH, MU_DOWN, MU_MAX, MU_MIN, MU_UP, Solution

    det, p = solver.det, solver.params
    B, N = init.shape[:2]
    S = int(det.substeps)
    consts = solver.model._flat_consts()
    basis = solver._const(s0.device)["E"].contiguous()
    cfg = _Config(horizon=N, substeps=S, ramp=int(det.control_interp == "linear"), allow_rev=int(det.allow_reverse),
                  max_iterations=iterations, n_alpha=len(LINE_SEARCH), dt=float(det.dt), terminal_factor=p.terminal_factor,
                  q=(ctypes.c_double * 6)(*p.q), r=(ctypes.c_double * 4)(*p.r),
                  reg=(ctypes.c_double * 4)(*[1.0 / x**2 for x in p.action_scale]), q_ltr=p.q_ltr, q_violation=p.q_violation,
                  ltr_max=solver.ltr_threshold, torque_brake_max=det.torque_brake_max, torque_drive_max=det.torque_drive_max,
                  steer_step=det.steer_rate_max * det.interval, steer_max=det.steer_max, tolerance=p.tolerance,
                  mu_init=p.mu_init, mu_min=MU_MIN, mu_max=MU_MAX, mu_up=MU_UP, mu_down=MU_DOWN, armijo=ARMIJO,
                  alpha=(ctypes.c_double * 8)(*LINE_SEARCH), consts=consts.data_ptr(), basis=basis.data_ptr())
    if N > 16 or S > 64:
        raise ValueError(f"the C iLQR takes horizons up to 16 and 64 substeps, got {N} and {S}")
    ins = [t.contiguous() for t in (s0, a_cur, ref, init)]
    alt = alternative.contiguous() if alternative is not None else None
    fst = first.to(torch.uint8).contiguous()
    actions = s0.new_empty(B, N, 4)
    cost = s0.new_empty(B)
    iters = torch.empty(B, dtype=torch.long)
    states = s0.new_empty(B, N + 1, 6)
    ratio = s0.new_empty(B, N, S)
    lib = library()
    rows = [6, 4, N * 6, N * 4]
    outs = [(actions, N * 4, 8), (cost, 1, 8), (iters, 1, 8), (states, (N + 1) * 6, 8), (ratio, N * S, 8)]

    def run(lo: int, hi: int) -> None:
        a = [t.data_ptr() + lo * w * 8 for t, w in zip(ins, rows)]
        o = [t.data_ptr() + lo * w * sz for t, w, sz in outs]
        a2 = alt.data_ptr() + lo * N * 4 * 8 if alt is not None else None
        lib.ilqr_solve_f64(hi - lo, ctypes.byref(cfg), a[0], a[1], a[2], a[3], a2, fst.data_ptr() + lo, o[0], o[1], o[2], o[3], o[4])

    _cbuild.parallel(run, B, 8)
    return Solution(actions, cost, iters, states, ratio.abs())
