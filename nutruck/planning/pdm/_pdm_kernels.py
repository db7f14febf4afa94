"""PDM-Closed's C kernels on CPU (``nutruck/planning/pdm/pdm_kernels.c``).

They walk the dense tensors directly.  Faithful transcriptions, bit for bit, of the torch code they replace: the
candidate filter and :func:`.route.project_polyline` of :meth:`.proposals.Unroll._box_corridor_all` (whose
``atan2`` / ``cos`` / ``sin`` stay in torch, on the kernel's list; its lateral offset takes libm's square root,
which torch's ``sqrt`` matches but for the last bit now and then: the offset only meets a threshold there), the
leading-object search of :meth:`.proposals.Unroll.leaders`, :meth:`.route.Paths.project` (square root and
``atan2`` in torch), :func:`.scorer._pairs` followed by the first overlapping slot per (scenario, proposal,
object) (the ``scatter_reduce`` "amin" of the scorer) and the reduction of :func:`.scorer.ego_areas`.  Only exact
IEEE operations run in them, in torch's order (``torch.linalg.norm`` of a 2-vector in its fused form: the callers
ask :func:`nutruck._kernels.takes` with ``norm2="fused"``).  Far entries are dropped by conservative bounds first
(the chunks of 8 path segments' bounding boxes, the centres' bounding boxes over the slots, the centre-distance
bound of the leading-object search), with margins far above rounding, so they only drop what the exact tests
reject.  Equal to rounding only: :func:`simulate` (the proposals' LQR fit and steps, libm's cos / sin / tan and the
curvature fit by Cholesky).  The callers use these wrappers where :func:`nutruck._kernels.takes` lets the kernels
take the call, and run their torch code otherwise.
"""

from __future__ import annotations

import torch

from ..._kernels import ctype, parallel, ptr, struct, variant

_MIN_ROWS_PER_THREAD = 8


def corridor(xy: torch.Tensor, cum: torch.Tensor, valid: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, grow: torch.Tensor,
             center: torch.Tensor, obj_valid: torch.Tensor, still: torch.Tensor, line: tuple[torch.Tensor, ...],
             half: torch.Tensor, obj_cos: torch.Tensor, obj_sin: torch.Tensor, obj_len: torch.Tensor, obj_wid: torch.Tensor,
             obj_r: torch.Tensor, obj_c: torch.Tensor):
    """The corridor test: windows ``xy`` ``(B, K, W, 2)``, ``cum``, ``valid`` ``(B, K, W)``, their boxes ``lo``,
    ``hi`` ``(B, K, 2)``, ``grow`` ``(B, K, O)`` (or broadcast to it), forecast centres ``(B, O, S, 2)``,
    ``obj_valid``, ``still`` ``(B, O)``; the corridor's axis ``line`` (:meth:`.proposals.Unroll._sub_line`), half
    width ``half`` ``(B,)``, the boxes' ``cos`` / ``sin`` of the heading, length, width, half diagonal ``(B, O)`` and
    corners ``obj_c`` ``(B, O, S, 4, 2)``.  Returns the flat indices into ``(B, K, O, S)`` of the entries projected
    (those in their grown window box, valid, at sample 0 where still, and near the path), their ``arc`` ``(n,)``
    (as :func:`.route.project_polyline`) and whether they meet the corridor ``(n,)`` uint8 (1 yes, 0 no, 2 too
    near the half width for libm's hypot to decide: :meth:`.proposals.Unroll._corridor_meets` decides)."""
    B, K, W = cum.shape
    O, S = center.shape[1], center.shape[2]
    dt = xy.dtype
    grow = grow.expand(B, K, O)
    pa, pb, seg_ok, caps, caps_ok = line
    xy, cum, lo, hi, grow, center, pa, pb, caps, half, obj_cos, obj_sin, obj_len, obj_wid, obj_r, obj_c = (
        t.contiguous() for t in (xy, cum, lo, hi, grow, center, pa, pb, caps, half, obj_cos, obj_sin, obj_len, obj_wid,
                                 obj_r, obj_c))
    v8, ov8, st8, sok8, cok8 = (t.to(torch.uint8).contiguous() for t in (valid, obj_valid, still, seg_ok, caps_ok))
    args = struct(ctype("pdm_corridor_args", dt), K=K, W=W, O=O, S=S, wxy=ptr(xy), wcum=ptr(cum), wvalid=ptr(v8), lo=ptr(lo),
                  hi=ptr(hi), grow=ptr(grow), center=ptr(center), valid=ptr(ov8), still=ptr(st8), pa=ptr(pa), pb=ptr(pb),
                  seg_ok=ptr(sok8), caps=ptr(caps), caps_ok=ptr(cok8), half=ptr(half), obj_cos=ptr(obj_cos),
                  obj_sin=ptr(obj_sin), obj_len=ptr(obj_len), obj_wid=ptr(obj_wid), obj_r=ptr(obj_r), obj_c=ptr(obj_c))
    fn = variant("pdm_corridor", dt)
    cap = max(1024, B * K * O * 4)
    while True:
        idx = torch.empty(cap, dtype=torch.long)
        arc = torch.empty(cap, dtype=dt)
        meets = torch.empty(cap, dtype=torch.uint8)
        n = fn(args, 0, B, cap, ptr(idx), ptr(arc), ptr(meets))
        if n <= cap:
            return idx[:n], arc[:n], meets[:n]
        cap = n


def pairs(ego_c: torch.Tensor, ego_xy: torch.Tensor, obj_c: torch.Tensor, obj_xy: torch.Tensor, ego_r: torch.Tensor,
          obj_r: torch.Tensor, obj_valid: torch.Tensor, slot_t: torch.Tensor, slot_s: torch.Tensor, ud: torch.Tensor | None = None,
          shift: torch.Tensor | None = None, ego_ok: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, N, O)`` the first slot ``j`` (``J`` without) at which proposal n's ego box meets object o's: ego boxes
    ``ego_c`` ``(B, N, T, 4, 2)`` at centres ``ego_xy`` ``(B, N, T, 2)``, slot j the state ``slot_t[j]`` moved by
    ``ud * shift[j]`` (``ud`` ``(B, N, T, 2)``; None: not moved) where ``ego_ok`` ``(B, N, T)`` (None: every
    state), against the object boxes ``obj_c`` ``(B, O, S, 4, 2)`` at ``obj_xy`` ``(B, O, S, 2)`` of sample
    ``slot_s[j]``; radii ``ego_r`` ``(B,)``, ``obj_r`` ``(B, O)``."""
    B, N, T = ego_xy.shape[:3]
    O, S = obj_xy.shape[1], obj_xy.shape[2]
    J = slot_t.shape[0]
    dt = ego_xy.dtype
    ego_c, ego_xy, obj_c, obj_xy, ego_r, obj_r = (t.contiguous() for t in (ego_c, ego_xy, obj_c, obj_xy, ego_r, obj_r))
    ud = ud.contiguous() if ud is not None else None
    shift = shift.contiguous() if shift is not None else None
    ok8 = ego_ok.to(torch.uint8).contiguous() if ego_ok is not None else None
    ov8 = obj_valid.to(torch.uint8).contiguous()
    st, ss = slot_t.to(torch.long).contiguous(), slot_s.to(torch.long).contiguous()
    first = torch.empty(B, N, O, dtype=torch.long)
    args = struct(ctype("pdm_pairs_args", dt), N=N, T=T, J=J, O=O, S=S, ego_c=ptr(ego_c), ego_xy=ptr(ego_xy), ud=ptr(ud),
                  shift=ptr(shift), slot_t=ptr(st), slot_s=ptr(ss), ego_ok=ptr(ok8), obj_c=ptr(obj_c), obj_xy=ptr(obj_xy),
                  ego_r=ptr(ego_r), obj_r=ptr(obj_r), obj_valid=ptr(ov8), first=ptr(first))
    fn = variant("pdm_pairs", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
    return first


def leaders(path: torch.Tensor, prog: torch.Tensor, center: torch.Tensor, ego_c: torch.Tensor, ego_r: torch.Tensor,
            inside: torch.Tensor, s: torch.Tensor, sample: int, obj_xy: torch.Tensor, obj_c: torch.Tensor,
            obj_r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The leading object of each proposal row (:meth:`.proposals.Unroll.leaders`, objects only): rows on paths
    ``path`` ``(B, n)`` at progress ``prog`` ``(B, n)``, ego box centres ``center`` ``(B, n, 2)`` and corners
    ``ego_c`` ``(B, n, 4, 2)``, half diagonal ``ego_r`` ``(B,)``; the corridor test ``inside`` (bool) and the
    centres' progress ``s`` ``(B, K, O, S)``, read at ``sample``; the forecast ``obj_xy`` ``(B, O, S, 2)``,
    ``obj_c`` ``(B, O, S, 4, 2)``, half diagonals ``obj_r`` ``(B, O)``.  Returns the least box distance ``(B, n)``
    (inf without a candidate) and the first object with it (long, 0 without)."""
    B, n = prog.shape
    K, O, S = inside.shape[1], inside.shape[2], inside.shape[3]
    dt = prog.dtype
    path = path.to(torch.long).contiguous()
    prog, center, ego_c, ego_r, s, obj_xy, obj_c, obj_r = (
        t.contiguous() for t in (prog, center, ego_c, ego_r, s, obj_xy, obj_c, obj_r))
    in8 = inside.contiguous().view(torch.uint8)
    dmin = torch.empty(B, n, dtype=dt)
    arg = torch.empty(B, n, dtype=torch.long)
    args = struct(ctype("pdm_leaders_args", dt), K=K, n=n, O=O, S=S, sample=sample, path=ptr(path), prog=ptr(prog),
                  center=ptr(center), ego_c=ptr(ego_c), ego_r=ptr(ego_r), inside=ptr(in8), s=ptr(s), obj_xy=ptr(obj_xy),
                  obj_c=ptr(obj_c), obj_r=ptr(obj_r), dmin=ptr(dmin), arg=ptr(arg))
    fn = variant("pdm_leaders", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
    return dmin, arg


def simulate(poses: torch.Tensor, state0: torch.Tensor, lqr, bicycle, wrap_heading: bool, v_prof: torch.Tensor | None = None,
             k_prof: torch.Tensor | None = None, minv: torch.Tensor | None = None) -> torch.Tensor:
    """States ``(R, M + 1, 6)`` of :func:`.simulation.simulate`: rear-axle ``poses`` ``(R, M + 1, 3)``, ``state0``
    ``(R, 6)``; ``lqr`` the :class:`~nutruck.control.lqr.LQRParams`, ``bicycle`` the
    :class:`~nutruck.vehicle.params.BicycleParams`.  The profiles ``v_prof``, ``k_prof`` ``(R, M)`` fitted by
    :func:`~nutruck.control.lqr.fit_profiles`, or fitted in C (to rounding) with ``minv`` ``(M, M)``, the speed fit's
    inverse."""
    R, M1, _ = poses.shape
    dt = poses.dtype
    poses, state0 = poses.contiguous(), state0.contiguous()
    v_prof, k_prof, minv = (t.contiguous() if t is not None else None for t in (v_prof, k_prof, minv))
    if (minv is None) == (v_prof is None or k_prof is None):
        raise ValueError("pdm simulate: pass either the fitted profiles or minv")
    states = torch.empty(R, M1, 6, dtype=dt)
    args = struct(ctype("pdm_simulate_args", dt), M=M1 - 1, H=lqr.tracking_horizon, wrap=int(wrap_heading), poses=ptr(poses),
                  v_prof=ptr(v_prof), k_prof=ptr(k_prof), minv=ptr(minv), cr_pen=lqr.curvature_rate_penalty,
                  init_pen=lqr.initial_curvature_penalty, state0=ptr(state0), states=ptr(states), dt=lqr.discretization_time,
                  q_lon=lqr.q_longitudinal, r_lon=lqr.r_longitudinal, q_lat=list(lqr.q_lateral), r_lat=lqr.r_lateral,
                  stop_v=lqr.stopping_velocity, stop_gain=lqr.stopping_proportional_gain, wheelbase=lqr.wheelbase,
                  bdt=lqr.discretization_time, tau_accel=bicycle.accel_time_constant, tau_steer=bicycle.steering_time_constant,
                  bike_wheelbase=bicycle.wheelbase, max_steer=bicycle.max_steering_angle)
    fn = variant("pdm_simulate", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), R, 64)
    return states


def areas(inside: torch.Tensor, ok: torch.Tensor, route: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """MULTIPLE_LANES, NON_DRIVABLE, ONCOMING ``(B, n)`` of :func:`.scorer.ego_areas` from ``inside`` ``(B, n, 5, L)``
    bool (the 4 corners and the centre of each state in the L lanes), ``ok`` ``(B, L)`` the lanes that exist and
    ``route`` ``(B, L)`` the route lanes."""
    B, n, _, L = inside.shape
    in8, ok8, rt8 = (t.contiguous().view(torch.uint8) for t in (inside, ok, route))
    out = [torch.empty(B, n, dtype=torch.bool) for _ in range(3)]
    args = struct(ctype("pdm_areas_args", torch.float64), T=n, L=L, inside=ptr(in8), ok=ptr(ok8), route=ptr(rt8),
                  multiple=ptr(out[0]), nondrivable=ptr(out[1]), oncoming=ptr(out[2]))
    fn = variant("pdm_areas", torch.float64)
    parallel(lambda lo, hi: fn(args, lo, hi), B * n, 4096)
    return tuple(out)


def project(xyh: torch.Tensor, cum: torch.Tensor, valid: torch.Tensor, points: torch.Tensor, k0: int,
            mask: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
    """:meth:`.route.Paths.project` of ``points`` ``(B, Kp, M, 2)`` on the paths ``k0 .. k0 + Kp - 1`` of ``xyh``
    ``(B, K, P, 3)``, ``cum``, ``valid`` ``(B, K, P)``: ``arc``, the squared distance, the side (the lateral's sign)
    and the nearest segment's ``dx``, ``dy`` ``(B, Kp, M)``; only where ``mask`` ``(B, Kp, M)`` (None: everywhere),
    NaN elsewhere."""
    B, K, P = cum.shape
    Kp, M = points.shape[1], points.shape[2]
    dt = xyh.dtype
    xyh, cum, points = xyh.contiguous(), cum.contiguous(), points.contiguous()
    v8 = valid.contiguous().view(torch.uint8)
    m8 = mask.expand(B, Kp, M).to(torch.uint8).contiguous() if mask is not None else None
    out = [torch.empty(B, Kp, M, dtype=dt) for _ in range(5)]
    args = struct(ctype("pdm_project_args", dt), K=K, k0=k0, Kp=Kp, P=P, M=M, xyh=ptr(xyh), cum=ptr(cum), valid=ptr(v8),
                  points=ptr(points), mask=ptr(m8), arc=ptr(out[0]), dist2=ptr(out[1]), side=ptr(out[2]), sdx=ptr(out[3]),
                  sdy=ptr(out[4]))
    fn = variant("pdm_project", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
    return tuple(out)


def interpolate(xyh: torch.Tensor, cum: torch.Tensor, length: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """:meth:`.route.Paths.interpolate`: poses ``(B, K, M, 3)`` at arc lengths ``s`` ``(B, K, M)`` on the paths
    ``xyh`` ``(B, K, P, 3)``, ``cum`` ``(B, K, P)``, ``length`` ``(B, K)``."""
    B, K, P = cum.shape
    M = s.shape[2]
    dt = xyh.dtype
    xyh, cum, length, s = xyh.contiguous(), cum.contiguous(), length.contiguous(), s.contiguous()
    out = torch.empty(B, K, M, 3, dtype=dt)
    args = struct(ctype("pdm_interpolate_args", dt), K=K, P=P, M=M, xyh=ptr(xyh), cum=ptr(cum), length=ptr(length), s=ptr(s),
                  out=ptr(out))
    fn = variant("pdm_interpolate", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
    return out


def idm(un, t: int, pw: torch.Tensor, p, rows: torch.Tensor | None = None) -> None:
    """One IDM step to ``t`` of the proposals ``rows`` ``(B, n)`` (None: every one) of the unroll ``un``
    (:meth:`.proposals.Unroll.idm`, bit for bit): writes ``un.progress``, ``un.speed`` and ``un.poses`` at ``t`` in
    place; ``pw`` ``(B, n)`` the target-speed term ``(v / v0) ** exponent`` (torch's pow); ``p`` the
    :class:`.config.PDMParams`."""
    paths = un.paths
    B, K, P = paths.cum.shape
    N, T1 = un.progress.shape[1], un.progress.shape[2]
    dt = un.progress.dtype
    for x in (un.progress, un.speed, un.poses, un.lead):
        if not x.is_contiguous():
            raise ValueError("pdm idm: the unroll's tensors must be contiguous")
    pw, xyh, cum, length = pw.contiguous(), paths.xyh.contiguous(), paths.cum.contiguous(), paths.length.contiguous()
    rows = rows.to(torch.long).contiguous() if rows is not None else None
    args = struct(ctype("pdm_idm_args", dt), K=K, P=P, N=N, T1=T1, t=t, Np=un.Np, n=rows.shape[1] if rows is not None else N,
                  rows=ptr(rows), progress=ptr(un.progress), speed=ptr(un.speed),
                  poses=ptr(un.poses), lead=ptr(un.lead), pw=ptr(pw), xyh=ptr(xyh), cum=ptr(cum), length=ptr(length),
                  g0=p.min_gap_to_lead_agent, headway=p.headway_time, denom=2 * (p.accel_max * p.decel_max) ** 0.5,
                  a_max=p.accel_max, b_max=p.decel_max)
    fn = variant("pdm_idm", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), B, _MIN_ROWS_PER_THREAD)
