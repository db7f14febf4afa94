"""PDM-Closed's proposals: K paths x the IDM policies, unrolled along their paths (tuplan_garage
``pdm_generator.py``, ``batch_idm_policy.py``), batched over scenarios and proposals.

Proposal n follows path ``n // num_policies`` with the policy ``n % num_policies`` (target speed: its fraction
of the start lane's speed limit).  Per path the state starts at the projection of the rear axle (progress)
with the rear axle's longitudinal speed; for t = 1 .. T:

* the leading agent at t is searched only when ``t % leading_agent_update_rate == 0`` and copied from t - 1
  otherwise; so at t = 1 it is the all-zero row of t = 0 (progress 0, speed 0, rear length 0): the gap is
  clamped to ``min_gap_to_lead_agent`` and the first step brakes (the first-step quirk);
* the search, at occupancy sample ``t // 2``: objects meeting the path's corridor (the path from the start
  progress to ``max target speed x 8 s`` further, ``ego width / 2`` either side, square ends), whose centre
  projects ahead of the proposal's progress at t - 1; the nearest by the distance between the proposal's ego
  box at t - 1 and the object's; the leader's progress is the proposal's plus that distance, its speed
  ``|v| cos(object heading - ego heading)`` for agents and 0 for static objects; with none, the path's end
  with rear length ``ego length / 2`` (free road); tuplan_garage's generator fills one leading-agent row per
  path and search, proposal by proposal, each writing only some of its fields, so a proposal inherits the last
  leader speed set before it on its path (a free road too; a red light sets none) and, once a proposal before
  it had a free road, the rear length ``ego length / 2`` (the stale-row quirk, :meth:`Unroll._carried`);
* one IDM step of 0.1 s (exponent 10, acceleration clipped to ``[-decel_max, accel_max]``, no v >= 0 clamp);
* the pose: the path interpolated at the new progress (rear axle).

Corridor test (shapely's square-capped buffer, exactly): an object box meets the corridor where its distance to a
segment of the path's sub-linestring (clipped to the progress interval) is at most the half width (the union of
those is the buffer with exact round joins; shapely's are 16-gons per quarter circle, inside them by at most
0.12 % of the half width) or it overlaps one of the two square caps (half width deep, full width across);
red-light polygons meet it where a vertex lies within the half width inside the interval or a path vertex of
the interval lies inside them.
"""

from __future__ import annotations

import math

import torch

from ... import _kernels
from ...geometry import box_corners, box_segment_distance, boxes_overlap, point_segment_distance, points_in_polygons, polygons_distance, unit
from . import _pdm_kernels
from .forecast import Forecast
from .route import Paths, project_polyline


class Unroll:
    """The proposals of one step: ``progress``/``speed`` ``(B, N, T + 1)``, rear-axle ``poses`` ``(B, N, T + 1, 3)``."""

    def __init__(self, p, paths: Paths, fc: Forecast, rear: torch.Tensor, v0: torch.Tensor, speed_limit: torch.Tensor,
                 ego_length: torch.Tensor, ego_width: torch.Tensor, rear_to_center: torch.Tensor):
        self.p, self.paths, self.fc = p, paths, fc
        B, K = paths.length.shape
        self.B, self.K, self.Np = B, K, p.num_policies
        N = K * self.Np
        T = p.trajectory_poses
        f64 = dict(dtype=torch.float64, device=rear.device)
        frac = torch.tensor(p.speed_limit_fraction, **f64)
        self.target = (speed_limit[:, None] * frac[None]).repeat(1, K)  # (B, N)
        self.path_of = torch.arange(N, device=rear.device) // self.Np
        self.ego_length, self.ego_width, self.r = ego_length, ego_width, rear_to_center
        self.ego_r = torch.hypot(ego_length, ego_width) / 2
        self.obj_r = fc.radius  # (B, O)
        x0 = paths.project(rear[:, None, None, :2].expand(B, K, 1, 2))["arc"][..., 0]  # (B, K)
        self.x0 = x0
        self.progress = torch.zeros(B, N, T + 1, **f64)
        self.speed = torch.zeros(B, N, T + 1, **f64)
        self.lead = torch.zeros(B, N, T + 1, 3, **f64)  # progress, speed, rear length
        self.poses = torch.zeros(B, N, T + 1, 3, **f64)
        self.progress[:, :, 0] = x0[:, self.path_of]
        self.speed[:, :, 0] = v0[:, None]
        self.poses[:, :, 0] = paths.interpolate(x0[..., None])[..., 0, :][:, self.path_of]
        # corridor per path: progress interval and half width
        vmax = self.target.abs().amax(-1)  # (B,)
        self.s0 = x0
        self.s1 = x0 + vmax[:, None] * (T * 0.1)
        self.half = ego_width[:, None] / 2
        self._red_in = self._red_corridor()

    # --- the corridor -------------------------------------------------------------------------------------
    def _red_corridor(self, margin: float = 1.0, dense: bool = False) -> torch.Tensor:
        """``(B, K, R)`` red lights meeting each path's corridor (static: once per step).  A polygon vertex meets it
        where it projects within the half width of the path at an arc length in the interval grown by the half
        width; so only the vertices in the bounding box of the path's window over that interval (grown by
        ``margin`` m more), grown by the half width and ``margin``, are projected: the others fail the test
        (``dense``: every vertex, the reference)."""
        fc = self.fc
        B, K = self.B, self.K
        R = fc.red_valid.shape[1]
        if R == 0:
            return torch.zeros(B, K, 0, dtype=torch.bool, device=self.x0.device)
        Q = fc.red_polygon.shape[2]
        s0, s1, half = self.s0[..., None, None], self.s1[..., None, None], self.half[..., None, None]
        xy, _, valid = self.paths.window(self.s0 - self.half - margin, self.s1 + self.half + margin)  # (B, K, W, ...)
        big = torch.full_like(xy[..., 0], torch.inf)
        grow = (self.half + margin)[..., None]  # (B, 1, 1)
        lo = torch.stack([torch.where(valid, xy[..., 0], big).amin(-1), torch.where(valid, xy[..., 1], big).amin(-1)], -1) - grow
        hi = torch.stack([torch.where(valid, xy[..., 0], -big).amax(-1), torch.where(valid, xy[..., 1], -big).amax(-1)], -1) + grow
        pts = fc.red_polygon.reshape(B, 1, R * Q, 2)
        near = ((pts >= lo[:, :, None]) & (pts <= hi[:, :, None])).all(-1)  # (B, K, R Q)
        near &= (fc.red_point_valid & fc.red_valid[..., None]).reshape(B, 1, R * Q)
        if dense:
            near = fc.red_point_valid.reshape(B, 1, R * Q).expand(B, K, R * Q)
        pr = self.paths.project(pts.expand(B, K, R * Q, 2), mask=near)
        s, d = pr["arc"].view(B, K, R, Q), pr["lateral"].view(B, K, R, Q)
        vert = (d.abs() <= half) & (s >= s0 - half) & (s <= s1 + half) & near.view(B, K, R, Q)
        return (vert.any(-1) | self._red_holds_path()) & fc.red_valid[:, None]

    def _red_holds_path(self, dense: bool = False) -> torch.Tensor:
        """``(B, K, R)`` whether a path vertex of the corridor's interval lies in the red light's polygon.  Only
        the vertices in a polygon's bounding box (grown by 1 mm) are tested: outside it the even-odd test's
        crossings pair up (its rule, not a reading of it), so the result is that of testing every vertex
        (``dense``, the reference)."""
        fc = self.fc
        B, K = self.B, self.K
        R = fc.red_valid.shape[1]
        cum = self.paths.cum
        pv = self.paths.valid & (cum >= self.s0[..., None]) & (cum <= self.s1[..., None])  # (B, K, P)
        P = cum.shape[-1]
        xy = self.paths.xyh[..., :2]
        if dense:
            inside = points_in_polygons(xy.reshape(B, K * P, 2), fc.red_polygon, fc.red_point_valid)  # (B, K P, R)
            return (inside.view(B, K, P, R) & pv[..., None]).any(2)
        poly, ok = fc.red_polygon, fc.red_point_valid  # (B, R, Q, 2), (B, R, Q)
        inf = torch.full_like(poly, torch.inf)
        lo = torch.where(ok[..., None], poly, inf).amin(2) - 1e-3  # (B, R, 2)
        hi = torch.where(ok[..., None], poly, -inf).amax(2) + 1e-3
        box = ((xy[..., None, :] >= lo[:, None, None]) & (xy[..., None, :] <= hi[:, None, None])).all(-1)  # (B, K, P, R)
        b, k, i, r = (box & pv[..., None] & fc.red_valid[:, None, None]).nonzero(as_tuple=True)
        out = torch.zeros(B, K, R, dtype=torch.bool, device=xy.device)
        if b.numel():
            hit = points_in_polygons(xy[b, k, i][:, None], poly[b, r][:, None], ok[b, r][:, None])[:, 0, 0]
            out[b[hit], k[hit], r[hit]] = True
        return out

    def _box_corridor(self, sample: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, K, O)`` objects at ``sample`` meeting each path's corridor, and their centres' progress."""
        if not hasattr(self, "_corr"):
            self._corr = self._box_corridor_all()
        inside, s = self._corr
        return inside[..., sample], s[..., sample]

    def _box_corridor_all(self, margin: float = 20.0, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, K, O, S)`` for every occupancy sample at once: each object centre projected on the window of its
        path around the corridor (``margin`` m either side), only where it lies in the window's bounding box
        grown by the object's half diagonal and sqrt(2) x the half width (the farthest a cap corner lies from
        the path); elsewhere it cannot meet the corridor.  On the CPU a C kernel lists and projects those entries
        (:mod:`._pdm_kernels`; it also drops the centres far from every chunk of 8 segments), torch tests them
        (:meth:`_corridor_meets`)."""
        fc = self.fc
        B, K = self.B, self.K
        O, S = fc.center.shape[1], fc.center.shape[2]
        dev, dt = self.x0.device, self.x0.dtype
        inside = torch.zeros(B, K, O, S, dtype=torch.bool, device=dev)
        s_out = torch.full((B, K, O, S), -torch.inf, dtype=dt, device=dev)
        if O == 0:
            return inside, s_out
        xy, cum, valid = self.paths.window(self.s0 - margin, self.s1 + margin)  # (B, K, W, ...)
        line = self._sub_line(xy, cum, valid)
        big = torch.full_like(xy[..., 0], torch.inf)
        lo = torch.stack([torch.where(valid, xy[..., 0], big).amin(-1), torch.where(valid, xy[..., 1], big).amin(-1)], -1)
        hi = torch.stack([torch.where(valid, xy[..., 0], -big).amax(-1), torch.where(valid, xy[..., 1], -big).amax(-1)], -1)
        grow = math.sqrt(2.0) * self.half[..., None] + self.obj_r[:, None]  # (B, 1, O)
        # objects that stay put (static, or at zero speed): their sample 0 stands for every sample
        still = (fc.center[:, :, -1] == fc.center[:, :, 0]).all(-1)  # (B, O)
        half = self.half[:, 0]
        if _kernels.takes("pdm_corridor", xy, cum, lo, hi, grow, fc.center, line[0], line[3], half, fc.heading, fc.length,
                          self.obj_r, fc.corners, norm2="fused"):
            flat, sc, meets = _pdm_kernels.corridor(xy, cum, valid, lo, hi, grow, fc.center, fc.valid, still, line, half,
                                                    torch.cos(fc.heading), torch.sin(fc.heading), fc.length, fc.width,
                                                    self.obj_r, fc.corners)
            self.stats = (flat.numel(), xy.shape[2])
            inside.view(-1)[flat] = meets == 1
            unsure = flat[meets == 2]  # libm's hypot too near the half width: torch's decides
            if unsure.numel():
                bk, o, t = unsure // S // O, unsure // S % O, unsure % S
                inside.view(-1)[unsure] = self._corridor_meets(line, bk // K, bk % K, o, t)
            s_out.view(-1)[flat] = sc
        else:
            c = fc.center[:, None]  # (B, 1, O, S, 2)
            box = ((c >= (lo[:, :, None, None] - grow[..., None, None])) & (c <= (hi[:, :, None, None] + grow[..., None, None]))).all(-1)
            box &= fc.valid[:, None, :, None]
            box[..., 1:] &= ~still[:, None, :, None]
            b, k, o, t = box.nonzero(as_tuple=True)
            self.stats = (b.numel(), xy.shape[2])
            for i in range(0, b.numel(), chunk):
                bi, ki, oi, ti = b[i:i + chunk], k[i:i + chunk], o[i:i + chunk], t[i:i + chunk]
                pr = project_polyline(xy[bi, ki], cum[bi, ki], valid[bi, ki], fc.center[bi, oi, ti][:, None])
                inside[bi, ki, oi, ti] = self._corridor_meets(line, bi, ki, oi, ti)
                s_out[bi, ki, oi, ti] = pr["arc"][:, 0]
        st = still[:, None, :, None]
        inside = torch.where(st, inside[..., :1], inside)
        s_out = torch.where(st, s_out[..., :1], s_out)
        return inside, s_out

    def _sub_line(self, xy: torch.Tensor, cum: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The corridor's axis, each path's sub-linestring from ``s0`` to ``s1`` (clipped at the path's end), from
        the path windows ``xy`` ``(B, K, W, 2)``, ``cum``, ``valid`` ``(B, K, W)``: its segments ``a``, ``b``
        ``(B, K, W - 1, 2)`` (the window's segments clipped to the interval) and their validity, and the two
        square caps' corners ``(B, K, 2, 4, 2)`` (the half width deep beyond each end, along its segment, the
        full width across) with their validity ``(B, K)`` (False: no segment in the interval)."""
        s0, s1, half = self.s0[..., None], self.s1[..., None], self.half
        c0, c1 = cum[..., :-1], cum[..., 1:]
        a, d = xy[..., :-1, :], xy[..., 1:, :] - xy[..., :-1, :]
        span = c1 - c0
        ok = valid[..., :-1] & valid[..., 1:] & (span > 0) & (c1 >= s0) & (c0 <= s1)  # (B, K, W - 1)
        span = torch.where(span > 0, span, torch.ones_like(span))
        ta, tb = ((s0 - c0) / span).clamp(0, 1), ((s1 - c0) / span).clamp(0, 1)
        pa, pb = a + ta[..., None] * d, a + tb[..., None] * d
        first = ok.int().argmax(-1, keepdim=True)  # (B, K, 1): the first and the last segment in the interval
        last = ok.shape[-1] - 1 - ok.flip(-1).int().argmax(-1, keepdim=True)
        take = lambda v, j: v.gather(-2, j[..., None].expand(*j.shape, 2))[..., 0, :]  # noqa: E731
        end = torch.stack([take(pa, first), take(pb, last)], -2)  # (B, K, 2, 2)
        u = torch.stack([take(d, first), -take(d, last)], -2)  # pointing back into the line
        heading = torch.atan2(u[..., 1], u[..., 0])
        h2 = half[..., None].expand_as(heading)
        caps = box_corners(end - h2[..., None] / 2 * unit(heading), heading, h2, 2 * h2)  # (B, K, 2, 4, 2)
        return pa, pb, ok, caps, ok.any(-1)

    def _corridor_meets(self, line: tuple[torch.Tensor, ...], b: torch.Tensor, k: torch.Tensor, o: torch.Tensor,
                        t: torch.Tensor) -> torch.Tensor:
        """Whether object ``o`` ``(n,)`` of scenario ``b`` at sample ``t`` meets path ``k``'s corridor (shapely's
        square-capped buffer of the sub-linestring ``line`` of :meth:`_sub_line` by the half width): its box within
        the half width of a segment (exact distances: the round joins), or overlapping a cap."""
        fc = self.fc
        pa, pb, ok, caps, any_ok = line
        half = self.half[b, 0]
        c, r = fc.center[b, o, t], self.obj_r[b, o]
        # the segments the centre is near enough for the box to be within the half width (a conservative bound)
        near = ok[b, k] & (point_segment_distance(c[:, None], pa[b, k], pb[b, k]) <= (half + r)[:, None] * (1 + 1e-9) + 1e-9)
        e, j = near.nonzero(as_tuple=True)
        be, oe = b[e], o[e]
        dist = box_segment_distance(c[e][:, None], fc.heading[be, oe][:, None], fc.length[be, oe][:, None],
                                    fc.width[be, oe][:, None], pa[be, k[e], j][:, None], pb[be, k[e], j][:, None])[:, 0, 0]
        meets = torch.zeros_like(b, dtype=torch.bool)
        meets[e[dist <= half[e]]] = True
        cap = boxes_overlap(fc.corners[b, o, t][:, None], caps[b, k]).any(-1) & any_ok[b, k]
        return meets | cap

    def _red_progress(self) -> torch.Tensor:
        fc = self.fc
        B, K = self.B, self.K
        R = fc.red_valid.shape[1]
        w = fc.red_point_valid.to(fc.red_polygon.dtype)[..., None]
        cen = (fc.red_polygon * w).sum(-2) / w.sum(-2).clamp_min(1)  # (B, R, 2)
        return self.paths.project(cen[:, None].expand(B, K, R, 2))["arc"]

    # --- the unroll ---------------------------------------------------------------------------------------
    def leaders(self, t: int, rows: torch.Tensor, every: bool = False) -> None:
        """The leading agents at ``t`` for the proposals ``rows`` ``(B, n)`` (indices into N; ``every``: they are
        all N in order)."""
        p, fc = self.p, self.fc
        bidx = torch.arange(self.B, device=rows.device)[:, None]
        if t % p.leading_agent_update_rate != 0:
            if every:
                self.lead[:, :, t] = self.lead[:, :, t - 1]
            else:
                self.lead[bidx, rows, t] = self.lead[bidx, rows, t - 1]
            return
        sample = fc.sample(t)
        kk = self.path_of[rows]  # (B, n)
        if every:
            prog, pose = self.progress[:, :, t - 1], self.poses[:, :, t - 1]
        else:
            prog = self.progress[bidx, rows, t - 1]  # (B, n)
            pose = self.poses[bidx, rows, t - 1]  # (B, n, 3)
        center = pose[..., :2] + self.r[:, None, None] * unit(pose[..., 2])
        ego_c = box_corners(center, pose[..., 2], self.ego_length[:, None].expand_as(prog), self.ego_width[:, None].expand_as(prog))
        inf = torch.full_like(prog, torch.inf)
        best, best_v = inf.clone(), torch.zeros_like(prog)
        O = fc.valid.shape[1]
        if O and _kernels.takes("pdm_leaders", prog, center, ego_c, fc.center, fc.corners, norm2="fused"):
            if not hasattr(self, "_corr"):
                self._corr = self._box_corridor_all()
            dmin, arg = _pdm_kernels.leaders(kk, prog, center, ego_c, self.ego_r, *self._corr, sample, fc.center, fc.corners,
                                             self.obj_r)
            vel = fc.speed.gather(1, arg) * torch.cos(fc.heading.gather(1, arg) - pose[..., 2])
            vel = torch.where(fc.is_agent.gather(1, arg), vel, torch.zeros_like(vel))
            better = dmin < best
            best, best_v = torch.where(better, dmin, best), torch.where(better, vel, best_v)
        elif O:
            inside, s = self._box_corridor(sample)  # (B, K, O)
            bi = bidx.expand_as(kk)
            cand = inside[bi, kk] & (s[bi, kk] > prog[..., None])  # (B, n, O)
            if cand.any():
                b, n, o = cand.nonzero(as_tuple=True)
                # the box distance lies in [centre distance - both radii, centre distance]: only the candidates
                # that can beat a proposal's nearest centre are measured
                dc = torch.linalg.norm(center[b, n] - fc.center[b, o, sample], dim=-1)
                upper = torch.full(cand.shape[:2], torch.inf, dtype=dc.dtype, device=dc.device)
                upper = upper.view(-1).scatter_reduce(0, b * cand.shape[1] + n, dc, "amin").view(cand.shape[:2])
                near = dc - (self.ego_r[b] + self.obj_r[b, o]) <= upper[b, n] * (1 + 1e-9) + 1e-6
                b, n, o = b[near], n[near], o[near]
                oc = fc.corners[b, o, sample]
                ec = ego_c[b, n]
                d = polygons_distance(ec, oc, overlap=boxes_overlap(ec, oc))
                dist = torch.full(cand.shape, torch.inf, dtype=d.dtype, device=d.device)
                dist[b, n, o] = d
                dmin, arg = dist.min(-1)
                vel = fc.speed.gather(1, arg) * torch.cos(fc.heading.gather(1, arg) - pose[..., 2])
                vel = torch.where(fc.is_agent.gather(1, arg), vel, torch.zeros_like(vel))
                better = dmin < best
                best, best_v = torch.where(better, dmin, best), torch.where(better, vel, best_v)
        red_won = torch.zeros_like(prog, dtype=torch.bool)
        R = fc.red_valid.shape[1]
        if R and self._red_in.any():
            bi = bidx.expand_as(kk)
            if not hasattr(self, "_red_s"):
                self._red_s = self._red_progress()
            cand = self._red_in[bi, kk] & (self._red_s[bi, kk] > prog[..., None])  # (B, n, R)
            if cand.any():
                b, n, r = cand.nonzero(as_tuple=True)
                poly, pv = fc.red_polygon[b, r], fc.red_point_valid[b, r]
                ec = ego_c[b, n]
                touch = points_in_polygons(ec, poly[:, None], pv[:, None])[..., 0].any(-1)
                d = polygons_distance(ec, poly, pv, overlap=touch)
                dist = torch.full(cand.shape, torch.inf, dtype=d.dtype, device=d.device)
                dist[b, n, r] = d
                dmin = dist.min(-1).values
                better = dmin < best
                best, red_won = torch.where(better, dmin, best), red_won | better
        has = torch.isfinite(best)
        free_x = self.paths.length.gather(1, kk)
        vel, rear = self._carried(has, has & ~red_won, best_v, self.Np if every else 1)
        lead = torch.stack([torch.where(has, prog + best, free_x), vel, rear], -1)
        if every:
            self.lead[:, :, t] = lead
        else:
            self.lead[bidx, rows, t] = lead

    def _carried(self, has: torch.Tensor, sets_v: torch.Tensor, v: torch.Tensor, group: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The leader's speed and rear length ``(B, n)`` as tuplan_garage's generator leaves them: it fills one
        leading-agent row per path and search, proposal after proposal (``group`` consecutive rows, in policy
        order), and each proposal writes only some fields of it: with a leader the progress and, unless the leader
        is a red light, the speed; on a free road the progress and the rear length (``ego length / 2``).  So a
        proposal keeps the speed of the last one before it (or its own) that set one (0 if none did: a free road
        after a leader keeps the leader's speed), and the rear length ``ego length / 2`` once a proposal at or
        before it had a free road (a leader after a free road is met ``ego length / 2`` early).  ``has`` ``(B,
        n)``: a leader; ``sets_v``: a leader that is not a red light, of speed ``v``."""
        B, n = has.shape
        g = lambda x: x.reshape(B, n // group, group)  # noqa: E731
        pos = torch.arange(group, device=has.device).expand(B, n // group, group)
        last = torch.where(g(sets_v), pos, torch.full_like(pos, -1)).cummax(-1).values
        vel = torch.where(last >= 0, g(v).gather(-1, last.clamp_min(0)), torch.zeros_like(g(v)))
        free_seen = g(~has).to(torch.int8).cummax(-1).values.bool()
        rear = torch.where(free_seen, (self.ego_length / 2)[:, None, None].expand_as(g(v)), torch.zeros_like(g(v)))
        return vel.reshape(B, n), rear.reshape(B, n)

    def idm(self, t: int, rows: torch.Tensor | None) -> None:
        """One IDM step to ``t`` for the proposals ``rows`` ``(B, n)`` (None: all N, path by path)."""
        p = self.p
        if self.paths.cum.shape[-1] > 1 and _kernels.takes("pdm_idm", self.progress, self.speed, self.poses, self.lead,
                                                            self.target, self.paths.xyh):
            if rows is None:
                pw = (self.speed[:, :, t - 1] / self.target) ** p.acceleration_exponent  # torch's pow (not libm's)
            else:
                bidx = torch.arange(self.B, device=rows.device)[:, None]
                pw = (self.speed[bidx, rows, t - 1] / self.target.gather(1, rows)) ** p.acceleration_exponent
            _pdm_kernels.idm(self, t, pw, p, rows)
            return
        if rows is None:
            x, v = self.progress[:, :, t - 1], self.speed[:, :, t - 1]
            xl, vl, lr = self.lead[:, :, t].unbind(-1)
            v0 = self.target
        else:
            bidx = torch.arange(self.B, device=rows.device)[:, None]
            x, v = self.progress[bidx, rows, t - 1], self.speed[bidx, rows, t - 1]
            xl, vl, lr = self.lead[bidx, rows, t].unbind(-1)
            v0 = self.target.gather(1, rows)
        a_max, b_max, g0, T = p.accel_max, p.decel_max, p.min_gap_to_lead_agent, p.headway_time
        s_star = g0 + v * T + v * (v - vl) / (2 * (a_max * b_max) ** 0.5)
        s_alpha = torch.clamp_min(xl - x - lr, g0)
        acc = a_max * (1 - (v / v0) ** p.acceleration_exponent - (s_star / s_alpha) ** 2)
        acc = acc.clamp(-b_max, a_max)
        if rows is None:  # proposal n on path n // num_policies: the (B, N) rows are (B, K, num_policies)
            self.progress[:, :, t] = x + 0.1 * v
            self.speed[:, :, t] = v + 0.1 * acc
            self.poses[:, :, t] = self.paths.interpolate(self.progress[:, :, t].view(self.B, self.K, self.Np)).view(self.B, -1, 3)
            return
        self.progress[bidx, rows, t] = x + 0.1 * v
        self.speed[bidx, rows, t] = v + 0.1 * acc
        kk = self.path_of[rows]
        B = self.B
        s = torch.full((B, self.K, rows.shape[1]), 0.0, dtype=x.dtype, device=x.device)
        # interpolate each row on its own path: scatter progress into its path's slot
        s.scatter_(1, kk[:, None, :], self.progress[bidx, rows, t][:, None, :])
        pose = self.paths.interpolate(s)  # (B, K, n, 3)
        self.poses[bidx, rows, t] = pose.gather(1, kk[:, None, :, None].expand(B, 1, rows.shape[1], 3))[:, 0]

    def run(self, t_from: int, t_to: int, rows: torch.Tensor) -> None:
        """Steps ``t_from`` .. ``t_to`` of the proposals ``rows`` ``(B, n)``."""
        every = rows.shape[1] == self.K * self.Np and bool((rows == torch.arange(rows.shape[1], device=rows.device)).all())
        for t in range(t_from, t_to + 1):
            self.leaders(t, rows, every)
            self.idm(t, None if every else rows)
