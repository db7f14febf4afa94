"""The C kernel of one step of the IDM planner (:meth:`nutruck.planning.idm.IDMPlanner.plan`) on CPU, in
``nutruck/planning/idm_kernel.c``: the torch code transcribed scenario by scenario, equal to it up to rounding
(libm's ``cos`` / ``hypot`` against torch's vectorised ones, exact distances where torch's ``cdist`` multiplies
matrices).  Two calls per step (:class:`Step`): :meth:`Step.progress` (the ego's progress on its polyline), then,
after the caller has prepared the red connectors from it in torch (rare), :meth:`Step.plan` (the obstacles' filter,
the 16 IDM steps, the knots and the poses at 0.1 s).  The observation is read in its own dtype, everything is computed in float64 as
the torch code does.  The caller uses it where :func:`nutruck._kernels.takes` lets the kernel take the call, and
runs the torch code otherwise."""

from __future__ import annotations

import torch

from .._kernels import ctype, parallel, ptr, struct, variant
from ..scenario.schema import AGENT_TYPES

_MIN_ROWS_PER_THREAD = 32
_MOVING = torch.zeros(8, dtype=torch.uint8)
_MOVING[[int(t) for t in AGENT_TYPES]] = 1


def _vectors(t: torch.Tensor) -> torch.Tensor:
    """``t`` (``(B, 2)``, ``(B, A, 3)``, ...) itself where its points' (or sizes') components are adjacent (the last
    dimension's stride 1), else a contiguous copy."""
    return t if t.stride(-1) == 1 else t.contiguous()


def fits(obs) -> bool:
    """Whether the kernel reads ``obs`` as laid out: ``(B, 3)`` ego and ``(B, A, 3)`` agent sizes, int64 agent
    types, bool validity (else the caller runs the torch code)."""
    return (obs.ego_size.shape[-1] == 3 and obs.agent_size.shape[-1] == 3 and obs.agent_type.dtype == torch.int64
            and obs.agent_valid.dtype == torch.bool and obs.active.dtype == torch.bool)


class Step:
    """One planner step's call: :meth:`progress`, then :meth:`plan`.  ``route`` is the planner's
    :class:`~nutruck.planning.idm.Route`, ``obs`` the observation (CPU, one float dtype), ``params`` the planner's
    :class:`~nutruck.planning.idm.IDMPlannerParams`, ``horizon`` the poses to return every ``dt`` s; the obstacles'
    filter (the planner's constants): the coarse window's start behind the progress and spacing (m) and its point
    count, the path ahead tested against the boxes (m)."""

    def __init__(self, route, obs, params, horizon: int, dt: float, window_back: float, window_spacing: float, window: int,
                 box_ahead: float):
        dt_ = obs.ego_xy.dtype
        B = obs.ego_xy.shape[0]
        route_t = [t.contiguous() for t in (route.s, route.xy, route.heading, route.end, route.v0, route.line, route.line_seg,
                                            route.line_cum)]
        rs, rxy, rh, end, v0, line, seg, cum = route_t
        # the observation's views as they are (no copies): their strides over scenarios (and agents)
        exy, ev, es, axy, av, asz = (_vectors(t) for t in (obs.ego_xy, obs.ego_vel, obs.ego_size, obs.agent_xy, obs.agent_vel,
                                                            obs.agent_size))
        eh, rear, ah, at, aval = obs.ego_heading, obs.rear_axle_to_center, obs.agent_heading, obs.agent_type, obs.agent_valid
        active = obs.active.contiguous()
        if not fits(obs):
            raise ValueError("the IDM planner's kernel takes (B, 3) ego and (B, A, 3) agent sizes and int64 agent types")
        self.keep = route_t + [exy, eh, ev, es, rear, axy, ah, av, asz, at, aval, active]
        self.s = torch.empty(B, dtype=torch.float64)
        self.prog = torch.empty(B, params.planned_trajectory_samples + 1, dtype=torch.float64)
        self.anchor = torch.empty(B, 3, dtype=torch.float64)
        self.out = torch.empty(B, horizon, 3, dtype=dt_)
        st = lambda t: list(t.stride()[:2])  # noqa: E731
        self.args = struct(
            ctype("idmp_args", dt_), M=rs.shape[1], N=line.shape[1], A=axy.shape[1], R=0, Q=0,
            steps=params.planned_trajectory_samples, horizon=horizon, window=window, route_s=ptr(rs), route_xy=ptr(rxy),
            route_h=ptr(rh), end=ptr(end), v0=ptr(v0), line_xy=ptr(line), line_seg=ptr(seg), line_cum=ptr(cum), ego_xy=ptr(exy),
            ego_h=ptr(eh), ego_vel=ptr(ev), ego_size=ptr(es), rear=ptr(rear), st_exy=exy.stride(0), st_eh=eh.stride(0),
            st_ev=ev.stride(0), st_es=es.stride(0), st_rear=rear.stride(0), a_xy=ptr(axy), a_h=ptr(ah), a_vel=ptr(av),
            a_size=ptr(asz), a_type=ptr(at), a_valid=ptr(aval), st_axy=st(axy), st_ah=st(ah), st_av=st(av), st_as=st(asz),
            st_at=st(at), st_aval=st(aval), moving=ptr(_MOVING), active=ptr(active), radius=params.occupancy_map_radius,
            window_back=window_back, window_spacing=window_spacing, box_ahead=box_ahead,
            interval=params.planned_trajectory_sample_interval, s0=params.min_gap_to_lead_agent, headway=params.headway_time,
            accel=params.accel_max, decel=params.decel_max, exponent=params.exponent, dt=dt, s_now=ptr(self.s),
            prog=ptr(self.prog), anchor=ptr(self.anchor), plan=ptr(self.out))
        self.B, self.dtype = B, dt_

    def progress(self) -> torch.Tensor:
        """``(B,)`` float64 the ego's progress now (its centre projected on the full polyline)."""
        fn = variant("idmp_progress", self.dtype)
        parallel(lambda lo, hi: fn(self.args, lo, hi), self.B, _MIN_ROWS_PER_THREAD)
        return self.s

    def plan(self, red=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(prog (B, steps + 1), anchor (B, 3), poses (B, horizon, 3))`` (float64, float64, the observation's
        dtype); ``red`` ``(r_lo, r_hi, poly, rok, pvalid)`` the red connectors (float64) or ``None``."""
        if red is not None:
            r_lo, r_hi, poly = (t.to(torch.float64).contiguous() for t in red[:3])
            rok, pvalid = (t.contiguous() for t in red[3:])
            self.keep += [r_lo, r_hi, poly, rok, pvalid]
            a = self.args
            a.R, a.Q = r_lo.shape[1], poly.shape[2]
            a.r_lo, a.r_hi, a.poly, a.rok, a.pvalid = ptr(r_lo), ptr(r_hi), ptr(poly), ptr(rok), ptr(pvalid)
        fn = variant("idmp_plan", self.dtype)
        parallel(lambda lo, hi: fn(self.args, lo, hi), self.B, _MIN_ROWS_PER_THREAD)
        return self.prog, self.anchor, self.out
