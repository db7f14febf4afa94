"""The C kernel of the IDM planner's 16 IDM steps (:meth:`nutruck.planning.idm.IDMPlanner.plan`) on CPU, in
``nutruck/planning/idm_kernel.c``: the torch loop transcribed scenario by scenario (equal to it up to rounding:
libm's ``cos`` / ``hypot`` against torch's).  The caller uses it where :func:`nutruck._kernels.takes` lets the
kernel take the call, and runs the torch loop otherwise."""

from __future__ import annotations

import torch

from .._kernels import ctype, parallel, ptr, struct, variant

_MIN_ROWS_PER_THREAD = 32


def plan(*, route_s, route_xy, route_h, end, v0, s_init, v_init, ego_xy, ego_h, length, width, o_xy, o_h, o_len, o_wid,
         o_speed, ok, jw, r_lo, r_hi, poly, rok, pvalid, steps, interval, s0, headway, accel, decel, exponent):
    """``(B, steps + 1)`` progress of the planned states; every tensor as the torch loop names it (contiguous)."""
    B, dt_ = route_s.shape[0], route_s.dtype
    prog = torch.empty(B, steps + 1, dtype=dt_)
    c = [t.contiguous() for t in (route_s, route_xy, route_h, end, v0, s_init, v_init, ego_xy, ego_h, length, width, o_xy,
                                  o_h, o_len, o_wid, o_speed, r_lo, r_hi, poly)]
    ok8, rok8, pv8 = (t.to(torch.uint8).contiguous() for t in (ok, rok, pvalid))
    jw = jw.contiguous()
    (route_s, route_xy, route_h, end, v0, s_init, v_init, ego_xy, ego_h, length, width, o_xy, o_h, o_len, o_wid, o_speed,
     r_lo, r_hi, poly) = c
    args = struct(ctype("idmp_args", dt_), M=route_s.shape[1], C=o_h.shape[1], J=jw.shape[1], R=r_lo.shape[1], Q=poly.shape[2],
                  steps=steps, route_s=ptr(route_s), route_xy=ptr(route_xy), route_h=ptr(route_h), end=ptr(end), v0=ptr(v0),
                  s_init=ptr(s_init), v_init=ptr(v_init), ego_xy=ptr(ego_xy), ego_h=ptr(ego_h), length=ptr(length),
                  width=ptr(width), o_xy=ptr(o_xy), o_h=ptr(o_h), o_len=ptr(o_len), o_wid=ptr(o_wid), o_speed=ptr(o_speed),
                  ok=ptr(ok8), jw=ptr(jw), r_lo=ptr(r_lo), r_hi=ptr(r_hi), poly=ptr(poly), rok=ptr(rok8),
                  pvalid=ptr(pv8), interval=interval, s0=s0, headway=headway, accel=accel, decel=decel, exponent=exponent,
                  prog=ptr(prog))
    fn = variant("idmp_plan", dt_)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
    return prog
