"""The fused CPU fast path of :meth:`nutruck.vehicle.det.DETModel.advance` (``nutruck/vehicle/det_kernel.c``): one C
function that runs all substeps of a control interval for a block of samples, vectorised over the batch (SIMD
through glibc's vector maths library), the batch split over ``torch.get_num_threads()`` Python threads (the call
releases the GIL; no second OpenMP runtime next to torch's).

The C is the same equations as :func:`nutruck.vehicle.det._forces` and :func:`nutruck.vehicle.det._advance_kernel`,
built with ``-ffast-math`` (that file only; ``setup.py``), so it agrees with the eager model to a tolerance, not bit
for bit (``tests/test_vehicle.py``).  :meth:`~nutruck.vehicle.det.DETModel.advance` calls these wrappers where
:func:`nutruck._kernels.takes` lets the kernel take the call (with ``finite=True``: non-finite inputs go to the
eager path, which propagates NaN faithfully; the check runs in C, as torch's own ops would fork its thread pool,
which is slow on a busy machine), and runs the eager code otherwise.
"""

from __future__ import annotations

import torch

from .._kernels import ctype, parallel, ptr, struct, variant

_MIN_ROWS_PER_THREAD = 512


def clip_controls(u_prev: torch.Tensor, u_next: torch.Tensor, torque_min: float, torque_max: float, steer_step: float,
                  steer_max: float) -> torch.Tensor:
    """:meth:`nutruck.vehicle.det.DETModel.clip_controls` in C (contiguous inputs of one dtype)."""
    out = torch.empty_like(u_next)
    b = u_next.numel() // 12
    variant("det_clip", u_next.dtype)(b, ptr(u_prev), ptr(u_next), ptr(out), torque_min, torque_max, steer_step, steer_max)
    return out


def advance(state: torch.Tensor, u_prev: torch.Tensor, u_next: torch.Tensor, consts: torch.Tensor, substeps: int,
            dt: float, ramp: bool, allow_reverse: bool):
    """Fused interval; ``state`` ``(B, 6)``, ``u_prev``/``u_next`` ``(B, 12)``, ``consts`` ``(49,)`` float64.
    Returns ``states (B, S, 6), ltr (B, S), fz (B, S, 6), accel (B, S, 2)``."""
    lead = state.shape[:-1]
    st = state.reshape(-1, 6).contiguous()
    up = u_prev.reshape(-1, 12).to(state.dtype).contiguous()
    un = u_next.reshape(-1, 12).to(state.dtype).contiguous()
    b = st.shape[0]
    o_s = st.new_empty(b, substeps, 6)
    o_ltr = st.new_empty(b, substeps)
    o_fz = st.new_empty(b, substeps, 6)
    o_acc = st.new_empty(b, substeps, 2)
    fn, kind = variant("det_advance", state.dtype), ctype("det_interval", state.dtype)
    rows = ((st, 6), (up, 12), (un, 12), (o_s, substeps * 6), (o_ltr, substeps), (o_fz, substeps * 6), (o_acc, substeps * 2))

    def run(lo: int, hi: int) -> None:  # the call releases the GIL: chunks run in parallel threads
        p = [ptr(t) + lo * w for t, w in rows]  # typed pointers: + counts elements
        fn(struct(kind, n=hi - lo, substeps=substeps, ramp=int(ramp), allow_reverse=int(allow_reverse), dt=dt, state=p[0],
                  u_prev=p[1], u_next=p[2], consts=ptr(consts), states=p[3], ltr=p[4], fz=p[5], accel=p[6]))

    parallel(run, b, _MIN_ROWS_PER_THREAD)
    return (o_s.reshape(*lead, substeps, 6), o_ltr.reshape(*lead, substeps), o_fz.reshape(*lead, substeps, 6),
            o_acc.reshape(*lead, substeps, 2))
