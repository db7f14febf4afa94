"""Reactive agents: nuPlan's IDM agents on the lane graph, batched over scenarios and agents.

Rules and parameters follow nuPlan's ``IDMAgents`` observation (``idm_agents_observation.yaml``), see
``docs/simulation.md`` for the differences:

* **Who**: the VEHICLE tracks valid at the window's first sample.  Each starts on the lane whose polygon
  holds its centre (lanes before connectors; a connector within 2 m also counts), the one whose heading
  is closest to the agent's; it is snapped onto that centreline (position and heading) and dropped when
  no lane is found or when its snapped box overlaps the ego, an open-loop object or an earlier agent.
  Pedestrians and static objects are replayed from the log (open loop); bicycles, later vehicles and the
  dropped vehicles disappear.  An agent farther than 100 m from the ego is removed for good.
* **Path**: the start lane, then successors: signalised ones (a light GREEN/YELLOW/RED at the first
  sample) only if GREEN, the others if not RED; among those the lowest curvature at the lane start
  (straight first).  Built once, long enough for the whole window; the route's end (a virtual stopped
  leader) is where nuPlan's route would end: the end of the first lane that finishes at least
  ``20 + 1.5 v0`` metres ahead.
* **Leader**: the nearest object whose footprint meets the path ahead within half the agent's width: the
  ego (speed ``|v| cos(dpsi)``), another agent (footprint extended ``v T`` ahead, speed ``v cos(dpsi)``), an
  open-loop object, or the stop line at the start of a RED lane on the path (speed 0); else the route's end.
* **Law**: ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b))``, ``s = max(gap, s0)``,
  ``dv/dt = a (1 - (v / v0)^4 - (s* / s)^2)`` clipped to ``[-b, a]``, forward Euler: progress advances by
  the old speed, ``v <- max(v + dv/dt dt, 0)``.  ``v0`` is the speed limit of the lane the agent is on,
  ``target_velocity`` (10 m/s) where the map gives the lane none (``lane_speed_limit_is_default``).

All agents are updated simultaneously from the states at sample k (nuPlan updates them one after another
within a step, so an agent can see the already-moved position of an earlier one).

Layout: after placement the agents are one flat list over the batch (``n`` agents, scenario ``b``, slot
``slot``), with everything fixed per episode precomputed (path, its headings and speed limits, lane
starts and ends along it) and a fixed list of (agent, object) pairs: each agent with its scenario's ego,
other agents, and the open-loop objects whose logged boxes ever come near its path.  A step is a fixed
sequence of batched tensor ops on those (no Python loop over agents or scenarios, no host sync).  On CPU
the leader search runs agent by agent (and the placement's lane boxes) in the C kernels of
:mod:`._idm_kernels` (the same numbers; the torch code is the reference and the fallback).

Per-slot episodes (the training environment): :meth:`IDMAgents.step` takes each scenario's own step, and
:meth:`IDMAgents.replace_rows` swaps in the agents built for new windows in some scenarios, the others untouched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import _kernels
from ..geometry import box_corners, boxes_overlap, lane_polygons, points_in_polygons, project_on_paths, project_on_polylines, wrap_angle
from ..scenario.schema import DT, ObjectType, TrafficLightState
from . import _idm_kernels
from .replay import AgentTracks


@dataclass(frozen=True)
class IDMParams:
    """nuPlan's ``idm_agents_observation.yaml`` (and the path representation of this implementation)."""

    target_velocity: float = 10.0  # m/s, when the lane has no speed limit
    min_gap_to_lead_agent: float = 1.0  # m, s0
    headway_time: float = 1.5  # s, T
    accel_max: float = 1.0  # m/s^2, a
    decel_max: float = 2.0  # m/s^2, b
    exponent: float = 4.0  # delta
    minimum_path_length: float = 20.0  # m
    radius: float = 100.0  # m, agents farther from the ego are removed
    connector_snap: float = 2.0  # m, a connector this close to an agent's centre is a start candidate
    max_segments: int = 16  # lanes per path
    path_spacing: float = 1.0  # m between resampled path points
    window_back: float = 8.0  # m of path behind the agent's centre in the leader search
    window_spacing: float = 4.0  # m between points of the leader-search window
    window_points: int = 25  # leader search covers -8 m .. +88 m of path


COARSE_STRIDE = 4
"""The coarse leader search uses every 4th window point (16 m pieces)."""
COARSE_MARGIN = 3.0
"""m of slack in the coarse search (a 16 m chord departs up to 2.7 m from a 12 m radius arc)."""
FINE_CANDIDATES = 8
"""Objects per agent kept from the coarse search for the exact test, nearest along the path first."""

OPEN_LOOP_TYPES = (ObjectType.PEDESTRIAN, ObjectType.TRAFFIC_CONE, ObjectType.BARRIER, ObjectType.CZONE_SIGN, ObjectType.GENERIC_OBJECT)


class IDMAgents:
    """The reactive agents of a run: they own its :class:`~nutruck.agents.replay.AgentTracks`.

    Built from the replayed ``tracks`` (which it then edits in place: IDM slots get the snapped poses,
    dropped slots become invalid over the window) and the ego at the window's first sample (``ego_xy``
    ``(B, 2)``, ``ego_heading`` ``(B,)``, ``ego_size`` ``(B, 3)``); ``num_steps`` is the run's number of
    planner steps N.  :meth:`step` writes sample ``k + 1`` from the states at sample ``k``.
    Shapes: B scenarios, A track slots, V the most candidate vehicles of a scenario (placement only), n the
    agents kept (flat over the batch), M path points, G lanes per path, P (agent, object) pairs.
    """

    def __init__(self, batch, tracks: AgentTracks, num_steps: int, ego_xy: torch.Tensor, ego_heading: torch.Tensor,
                 ego_size: torch.Tensor, params: IDMParams | None = None):
        self.p = params or IDMParams()
        self.batch, self.tracks = batch, tracks
        K = self.K = tracks.history
        self.N = num_steps
        self.ego_size, self._ego0 = ego_size, (ego_xy, ego_heading)
        dev, dt_ = tracks.xy.device, tracks.xy.dtype
        B, A = batch.agent_type.shape
        self.B, self.A = B, A
        types = batch.agent_type
        valid0 = tracks.valid[:, :, K]
        vehicle = (types == int(ObjectType.VEHICLE)) & valid0
        open_loop = torch.zeros_like(vehicle)
        for t in OPEN_LOOP_TYPES:
            open_loop |= types == int(t)
        self.open_loop = open_loop  # (B, A) replayed slots

        # compact the candidate vehicles to (B, V)
        V = int(vehicle.sum(1).max().item()) if A else 0
        self.V = V
        self.mirror = None
        if V == 0:  # no vehicle to drive: only the open-loop objects remain
            self._set_empty()
            self._keep_open_loop_only()
            return
        order = torch.argsort((~vehicle).to(torch.int8), dim=1, stable=True)[:, :V]  # candidates first, in slot order
        slot = order
        cand = vehicle.gather(1, slot) if V else torch.zeros(B, 0, dtype=torch.bool, device=dev)
        bi = torch.arange(B, device=dev)[:, None]
        xy0 = tracks.xy[bi, slot, K]  # (B, V, 2)
        h0 = tracks.heading[bi, slot, K]
        v0 = torch.linalg.norm(tracks.vel[bi, slot, K], dim=-1)
        size = tracks.size[bi, slot, K]  # (B, V, 3)

        start_lane, start_arc = self._start_lanes(xy0, h0, cand)
        placed = cand & (start_lane >= 0)
        vmax = float(batch.lane_speed_limit.max().item()) if batch.lane_speed_limit.numel() else self.p.target_velocity
        vmax = max(vmax, self.p.target_velocity, float(v0.max().item()))
        # from here on the placed agents are one flat list (n,), in scenario then slot order
        pb, pv = torch.nonzero(placed, as_tuple=True)
        self.n = pb.numel()
        if self.n == 0:
            self._set_empty()
            self._keep_open_loop_only()
            return
        self._build_paths(pb[:, None], start_lane[pb, pv][:, None], start_arc[pb, pv][:, None], vmax,
                          torch.ones(self.n, 1, dtype=torch.bool, device=dev))
        for name in ("seq", "seg_end", "seg_start", "length", "path", "path_heading", "point_v0"):
            setattr(self, name, getattr(self, name)[:, 0])
        self.b, self.slot, self.size = pb, slot[pb, pv], size[pb, pv]
        self.s = start_arc[pb, pv]
        self.v = v0[pb, pv].to(dt_)
        self.alive = torch.ones(self.n, dtype=torch.bool, device=dev)
        xy, hd = self._pose(self.s)
        # drop agents whose snapped box overlaps the ego, an open-loop object or an earlier agent
        self.alive = ~self._overlapping(xy, hd, open_loop & valid0)
        self._flatten()

        # edit the tracks over the window: only IDM agents and open-loop objects remain
        self._keep_open_loop_only()
        self._posed = (self.s, *self._pose(self.s))
        self._write(K, *self._posed[1:])

    # ----- construction --------------------------------------------------------------------------------------
    def _keep_open_loop_only(self) -> None:
        """Over the window, invalidate (and zero) every slot but the open-loop objects; IDM slots are then
        written sample by sample."""
        tr, K = self.tracks, self.K
        tr.valid[:, :, K:] &= self.open_loop[:, :, None]
        gone = ~tr.valid[:, :, K:]
        for buf in (tr.xy, tr.heading, tr.vel, tr.size):
            w = buf[:, :, K:]
            w.masked_fill_(gone if w.dim() == 3 else gone[..., None], 0.0)

    def _set_empty(self) -> None:
        """The state of a run with no IDM agent (every per-agent tensor empty), so that :meth:`replace_rows` can add some."""
        dev, dt_ = self.tracks.xy.device, self.tracks.xy.dtype
        long_ = lambda *shape: torch.zeros(shape, dtype=torch.long, device=dev)  # noqa: E731
        real = lambda *shape: torch.zeros(shape, dtype=dt_, device=dev)  # noqa: E731
        self.n, self.M = 0, 2
        self.b, self.slot, self.seq = long_(0), long_(0), long_(0, 1)
        self.s, self.v, self.length, self.size = real(0), real(0), real(0), real(0, 3)
        self.seg_end, self.seg_start = real(0, 1), real(0, 1)
        self.path, self.path_heading, self.point_v0 = real(0, 2, 2), real(0, 2), real(0, 2)
        self.alive = torch.zeros(0, dtype=torch.bool, device=dev)
        self.ol_b, self.ol_slot = long_(0), long_(0)
        self._set_pairs(long_(0), long_(0))
        self._posed = (None, None, None)

    def _start_lanes(self, xy, heading, cand):
        """``(B, V)`` start lane index (-1: none) and the arc of the agent's projection on it."""
        batch, p = self.batch, self.p
        B, V = cand.shape
        L = batch.lane_valid.shape[1]
        lane = torch.full((B, V), -1, dtype=torch.long, device=xy.device)
        arc = torch.zeros(B, V, dtype=xy.dtype, device=xy.device)
        if V == 0 or L == 0:
            return lane, arc
        # lanes whose bounding box (grown by the snap distance) holds a candidate; the rest cannot match
        pts, pv_all = batch.lane_centerline, batch.lane_point_valid
        own = batch.lane_polygon is not None and batch.lane_bounds is not None
        if own:  # the map's own lane areas (nuPlan's point-in-lane test), which may reach past the boundaries
            lo = batch.lane_bounds[..., :2].to(xy.dtype) - p.connector_snap
            hi = batch.lane_bounds[..., 2:].to(xy.dtype) + p.connector_snap
        else:
            big = torch.finfo(pts.dtype).max
            P = pts.shape[2]
            # (B, L, 2, 3 P): x and y of the three polylines apart, reduced along the last dimension (fast)
            ext = torch.stack([batch.lane_left, batch.lane_right, pts], 2).permute(0, 1, 4, 2, 3).reshape(B, L, 2, 3 * P)
            m = pv_all[:, :, None, None, :].expand(B, L, 2, 3, P).reshape(B, L, 2, 3 * P)
            lo = torch.where(m, ext, big).amin(-1) - p.connector_snap
            hi = torch.where(m, ext, -big).amax(-1) + p.connector_snap
        # every (candidate, lane) pair whose box holds the candidate, as one flat list
        near = ((xy[:, :, None] >= lo[:, None]) & (xy[:, :, None] <= hi[:, None])).all(-1) & cand[..., None]
        near &= batch.lane_valid[:, None, :]
        pb, pv, pl = torch.nonzero(near, as_tuple=True)
        if pb.numel() == 0:
            return lane, arc
        q = xy[pb, pv][:, None]  # (np, 1, 2): each pair a batch of one point and one lane
        sub = lambda x: x[pb, pl][:, None]  # noqa: E731
        proj = {k: v[:, 0, 0] for k, v in project_on_polylines(q, sub(pts), sub(pv_all)).items() if k != "length"}
        # each lane's polygon once (pure data movement, so the same entries as per pair), then per pair
        lanes, inv = torch.unique(pb * L + pl, return_inverse=True)
        usub = lambda x: x[lanes // L, lanes % L][:, None]  # noqa: E731
        if own:
            poly, ppv = usub(batch.lane_polygon.to(xy.dtype)), usub(batch.lane_polygon_valid)
        else:
            poly, ppv = lane_polygons(usub(batch.lane_left), usub(batch.lane_right), usub(pv_all))
        poly, ppv = poly[inv], ppv[inv]
        inside = points_in_polygons(q, poly, ppv)[:, 0, 0]
        conn = batch.lane_is_connector[pb, pl]
        ok = inside | (conn & (proj["distance"] <= p.connector_snap))
        err = wrap_angle(proj["heading"] - heading[pb, pv]).abs()
        score = err + math.pi * (conn | ~inside).to(err.dtype)  # lanes holding the centre first
        dense = torch.full((B, V, L), float("inf"), dtype=xy.dtype, device=xy.device)
        dense[pb, pv, pl] = torch.where(ok, score, torch.full_like(score, float("inf")))
        best = dense.argmin(-1)  # the lowest lane index among equal scores
        found = torch.isfinite(dense.gather(-1, best[..., None])[..., 0])
        lane = torch.where(found, best, torch.full_like(best, -1))
        arcs = torch.zeros(B, V, L, dtype=xy.dtype, device=xy.device)
        arcs[pb, pv, pl] = proj["arc"]
        arc = torch.where(found, arcs.gather(-1, best[..., None])[..., 0], arc)
        return lane, arc

    def _build_paths(self, bi, start_lane, start_arc, vmax, placed):
        """Chain successors from the start lane; resample the chained centrelines every ``path_spacing``.

        Agents ``(B', V')`` (here the flat list of placed agents, ``V' = 1``) in scenarios ``bi`` ``(B', 1)``;
        ``vmax`` the speed the path must last the window at."""
        batch, p = self.batch, self.p
        B, V = start_lane.shape
        dev, dt_ = start_arc.device, start_arc.dtype
        pts, pvalid = batch.lane_centerline, batch.lane_point_valid
        seglen = (torch.linalg.norm(pts[:, :, 1:] - pts[:, :, :-1], dim=-1) * (pvalid[:, :, 1:] & pvalid[:, :, :-1])).sum(-1)  # (B, L)
        kappa0 = _start_curvature(pts, pvalid)  # (B, L)
        t0 = (batch.sim_start).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl0 = batch.lane_traffic_light[torch.arange(self.B, device=dev), t0].long()  # (B, L)
        need = start_arc + 1.1 * vmax * self.N * DT + p.minimum_path_length + p.headway_time * vmax  # (B, V)

        lanes = [torch.where(placed, start_lane, torch.full_like(start_lane, -1))]
        total = torch.where(placed, seglen[bi, start_lane], torch.zeros_like(start_arc))
        for _ in range(p.max_segments - 1):
            cur = lanes[-1]
            grow = (cur >= 0) & (total < need)
            if not bool(grow.any()):
                break
            succ = batch.lane_successors[bi, cur.clamp_min(0)]  # (B, V, S)
            sv = (succ >= 0) & grow[..., None]
            sc = succ.clamp_min(0)
            state = tl0[bi[..., None], sc]
            signalised = state != int(TrafficLightState.UNKNOWN)
            allowed = sv & torch.where(signalised, state == int(TrafficLightState.GREEN), state != int(TrafficLightState.RED))
            curv = kappa0[bi[..., None], sc].abs()
            inf = torch.full_like(curv, float("inf"))
            pick_allowed = torch.where(allowed, curv, inf).argmin(-1)
            pick_any = torch.where(sv, curv, inf).argmin(-1)
            pick = torch.where(allowed.any(-1), pick_allowed, pick_any)
            nxt = torch.where(sv.any(-1), succ.gather(-1, pick[..., None])[..., 0], torch.full_like(cur, -1))
            lanes.append(nxt)
            total = total + torch.where(nxt >= 0, seglen[bi, nxt.clamp_min(0)], torch.zeros_like(total))
        seq = torch.stack(lanes, -1)  # (B, V, G)
        G = seq.shape[-1]
        seg_ok = seq >= 0
        sq = seq.clamp_min(0)
        lens = torch.where(seg_ok, seglen[bi[..., None], sq], torch.zeros(G, dtype=dt_, device=dev))  # (B, V, G)
        seg_end = lens.cumsum(-1)
        self.seq, self.seg_end, self.seg_start = seq, seg_end, seg_end - lens
        self.length = seg_end[..., -1]  # (B, V)

        # chained raw points (B, V, G*P), non-decreasing arcs (padding repeats the lane's last point)
        P = pts.shape[2]
        raw = pts[bi[..., None], sq]  # (B, V, G, P, 2)
        rv = pvalid[bi[..., None], sq] & seg_ok[..., None]
        d = torch.linalg.norm(raw[..., 1:, :] - raw[..., :-1, :], dim=-1) * (rv[..., 1:] & rv[..., :-1])
        within = torch.cat([torch.zeros_like(d[..., :1]), d.cumsum(-1)], -1)  # (B, V, G, P)
        arcs = within + self.seg_start[..., None]
        last = (rv.sum(-1) - 1).clamp_min(0)  # index of the lane's last valid point
        idx = torch.minimum(torch.arange(P, device=dev).expand_as(arcs), last[..., None])
        raw = raw.gather(-2, idx[..., None].expand_as(raw))
        arcs = arcs.gather(-1, idx)
        raw = raw.reshape(B, V, G * P, 2)
        arcs = arcs.reshape(B, V, G * P)
        M = int(math.ceil(float(self.length.max().item()) / p.path_spacing)) + 2 if V else 2
        r = torch.arange(M, dtype=dt_, device=dev) * p.path_spacing
        r = r.expand(B, V, M).contiguous()
        j = (torch.searchsorted(arcs.contiguous(), r, right=True) - 1).clamp(0, G * P - 2)
        a0, a1 = arcs.gather(-1, j), arcs.gather(-1, j + 1)
        w = ((r - a0) / (a1 - a0).clamp_min(1e-9)).clamp(0, 1)[..., None]
        p0 = raw.gather(-2, j[..., None].expand(B, V, M, 2))
        p1 = raw.gather(-2, (j + 1)[..., None].expand(B, V, M, 2))
        path = p0 + w * (p1 - p0)
        beyond = r > self.length[..., None]
        end_pt = path.gather(-2, (self.length / p.path_spacing).floor().long().clamp(0, M - 1)[..., None, None].expand(B, V, 1, 2))
        path = torch.where(beyond[..., None], end_pt, path)
        diff = path[..., 1:, :] - path[..., :-1, :]
        hd = torch.atan2(diff[..., 1], diff[..., 0])
        # headings of zero-length pieces (past the end, joints) keep the previous heading
        moving = torch.linalg.norm(diff, dim=-1) > 1e-6
        hd = _fill_forward(hd, moving)
        self.path = path  # (B, V, M, 2)
        self.path_heading = torch.cat([hd, hd[..., -1:]], -1)  # (B, V, M)
        self.M = M
        # per path point: the lane it lies on
        seg_of = torch.searchsorted(seg_end.contiguous(), r.contiguous(), right=False).clamp_max(G - 1)
        self.point_lane = seq.gather(-1, seg_of)  # (B, V, M), -1 past the end
        lane = (bi[..., None], self.point_lane.clamp_min(0))
        limit = batch.lane_speed_limit[lane]
        # a map without a limit for the lane (the reader's default stands in: speed_limit_is_default) drives at
        # target_velocity, as nuPlan's agents do where the lane's speed_limit_mps is None
        has_limit = (self.point_lane >= 0) & (limit > 0) & ~batch.lane_speed_limit_is_default[lane]
        self.point_v0 = torch.where(has_limit, limit, torch.full_like(limit, p.target_velocity))

    def _overlapping(self, xy, hd, ol):
        """``(n,)`` whether each placed agent's snapped box (centre ``(n, 2)``, heading ``(n,)``) overlaps the
        ego, an open-loop object ``ol`` ``(B, A)`` or an earlier placed agent of its scenario; only pairs whose
        circumscribed circles meet are tested."""
        tr, K = self.tracks, self.K
        size, b = self.size, self.b
        corners = box_corners(xy, hd, size[:, 0], size[:, 1])  # (n, 4, 2)
        ego_xy, ego_heading = self._ego0
        ego_c = box_corners(ego_xy, ego_heading, self.ego_size[:, 0], self.ego_size[:, 1])  # (B, 4, 2)
        hit = boxes_overlap(corners, ego_c[b])
        rad = 0.5 * torch.hypot(size[:, 0], size[:, 1])
        ob, os_ = torch.nonzero(ol, as_tuple=True)
        o_xy, o_h, o_size = tr.xy[ob, os_, K], tr.heading[ob, os_, K], tr.size[ob, os_, K]
        o_rad = 0.5 * torch.hypot(o_size[:, 0], o_size[:, 1])
        # (agent, object) and (agent, earlier agent) pairs of a scenario whose circles meet (the 1 mm of slack
        # is far above rounding, so the distance's rounding cannot drop a pair whose boxes overlap)
        i, o = _pairs_by_group(b, ob, self.B)
        near = torch.linalg.norm(xy[i] - o_xy[o], dim=-1) <= rad[i] + o_rad[o] + 1e-3
        i, o = i[near], o[near]
        if i.numel():
            oc = box_corners(o_xy[o], o_h[o], o_size[o, 0], o_size[o, 1])
            hit[i[boxes_overlap(corners[i], oc)]] = True
        i, e = _pairs_by_group(b, b, self.B)
        near = (e < i) & (torch.linalg.norm(xy[i] - xy[e], dim=-1) <= rad[i] + rad[e] + 1e-3)
        i, e = i[near], e[near]
        if i.numel():
            hit[i[boxes_overlap(corners[i], corners[e])]] = True
        return hit

    # ----- the flat agent list ---------------------------------------------------------------------------------
    def _flatten(self) -> None:
        """Keep only the agents alive after the build, as one flat list of ``n`` agents over the batch, and the
        fixed object list and (agent, object) pairs of the leader search.

        Objects: each scenario's ego, every agent, every open-loop slot valid at some sample of the window.
        Pairs: every agent with every object of its scenario but itself, grouped by agent (``Jmax`` at most
        per agent); the dense ``(n, Jmax)`` tables hold pair ``q`` at flat position ``pair_dense[q]``."""
        dev, K, B = self.tracks.xy.device, self.K, self.B
        keep = torch.nonzero(self.alive).flatten()
        for name in ("b", "slot", "s", "v", "size", "seq", "seg_end", "seg_start", "length", "path", "path_heading", "point_v0"):
            setattr(self, name, getattr(self, name)[keep])
        self.n = n = keep.numel()
        ab = self.b
        self.alive = torch.ones(n, dtype=torch.bool, device=dev)
        ol_any = self.open_loop & self.tracks.valid[:, :, K:].any(-1)
        olb, ols = torch.nonzero(ol_any, as_tuple=True)
        self.ol_b, self.ol_slot = olb, ols
        # object o: ego (o < B), agent o - B (o < B + n), open-loop slot o - B - n
        obj_b = torch.cat([torch.arange(B, device=dev), ab, olb])
        pa, po = _pairs_by_group(ab, obj_b, B)  # grouped by agent, objects in order
        other = po != pa + B
        pa, po = pa[other], po[other]
        keep = self._may_lead(pa, po)
        self._set_pairs(pa[keep], po[keep])

    def _set_pairs(self, pa: torch.Tensor, po: torch.Tensor) -> None:
        """The (agent, object) pairs ``pa``, ``po`` ``(P,)`` (grouped by agent, objects in order) as the leader
        search's tables, and the agents' and objects' rows of the flattened track buffers."""
        n, dev, A = self.n, self.b.device, self.A
        count = torch.bincount(pa, minlength=n)
        first = torch.cumsum(count, 0) - count
        col = torch.arange(pa.numel(), device=dev) - first[pa]
        self.Jmax = Jmax = int(count.max().item()) if n else 0
        self.pair_count = count
        self.pair_agent, self.pair_obj, self.pair_dense = pa, po, pa * max(Jmax, 1) + col
        obj_dense = torch.zeros(n * max(Jmax, 1), dtype=torch.long, device=dev)
        obj_dense[self.pair_dense] = po
        self.obj_dense = obj_dense.reshape(n, max(Jmax, 1))
        # rows of the (B * A)-flattened buffers: the agents, then the open-loop objects; and their scenarios
        self.lin = self.b * A + self.slot
        self.obj_lin = torch.cat([self.lin, self.ol_b * A + self.ol_slot])
        self.obj_b = torch.cat([self.b, self.ol_b])

    def _may_lead(self, pa, po, piece: int = 32):
        """``(P,)`` whether object ``po`` can ever be a coarse candidate of agent ``pa``: always for the ego and the
        agents; an open-loop object only if its logged box over the window comes near the agent's path.

        A coarse candidate lies within ``half width + radius + COARSE_MARGIN`` of a coarse piece, a chord
        of at most ``COARSE_STRIDE * window_spacing`` between two path points, so within that plus half the chord
        of a path point: compared here bounding box (of the object's positions) to bounding box (of ``piece``
        path points), which never rejects a candidate."""
        tr, K, B, n, p = self.tracks, self.K, self.B, self.n, self.p
        keep = po < B + n
        ol = torch.nonzero(~keep).flatten()
        if ol.numel() == 0:
            return keep
        o = po[ol] - B - n
        ob, os_ = self.ol_b, self.ol_slot
        valid = tr.valid[ob, os_, K:]
        xy = tr.xy[ob, os_, K:]
        inf = torch.tensor(float("inf"), dtype=xy.dtype, device=xy.device)
        o_lo = torch.where(valid[..., None], xy, inf).amin(1)  # (n_ol, 2)
        o_hi = torch.where(valid[..., None], xy, -inf).amax(1)
        size = tr.size[ob, os_, K:]
        o_rad = torch.where(valid, 0.5 * torch.hypot(size[..., 0], size[..., 1]), torch.zeros_like(inf)).amax(1)
        M = self.M
        pad = (-M) % piece
        path = torch.cat([self.path, self.path[:, -1:].expand(n, pad, 2)], 1).reshape(n, -1, piece, 2)
        p_lo, p_hi = path.amin(2), path.amax(2)  # (n, M / piece, 2)
        reach = 0.5 * self.size[:, 1] + COARSE_MARGIN + 0.5 * COARSE_STRIDE * p.window_spacing + 0.01  # (n,)
        for c in range(0, ol.numel(), 8192):
            a, q = pa[ol[c : c + 8192]], o[c : c + 8192]
            gap = torch.maximum(o_lo[q][:, None] - p_hi[a], p_lo[a] - o_hi[q][:, None]).clamp_min(0.0)  # (c, pieces, 2)
            near = (torch.hypot(gap[..., 0], gap[..., 1]) <= (reach[a] + o_rad[q])[:, None]).any(-1)
            keep[ol[c : c + 8192]] = near
        return keep

    # ----- per-slot episodes -----------------------------------------------------------------------------------
    _AGENT_FIELDS = ("b", "slot", "s", "v", "size", "length", "alive")
    _PATH_FIELDS = ("path", "path_heading", "point_v0")  # (n, M, ...): padded by repeating the last point
    _LANE_FIELDS = ("seq", "seg_end", "seg_start")  # (n, G): padded with no lane (-1) ending at the path's length

    def replace_rows(self, rows: torch.Tensor, fresh: "IDMAgents") -> None:
        """Replace the agents of the scenarios ``rows`` (``(R,)`` long, distinct) by those of ``fresh``, the agents
        built for ``R`` new windows (scenario ``i`` of ``fresh`` goes to row ``rows[i]``), the other scenarios'
        agents untouched: what the engine's :meth:`~nutruck.sim.engine.Simulation.reset_rows` calls after copying
        ``fresh``'s tracks into those rows.  Every agent keeps its own path, lanes and (agent, object) pairs, with the
        objects renumbered; the flat list holds the kept agents in their order, then ``fresh``'s."""
        dev, B = self.b.device, self.B
        rows = rows.to(dev)
        gone = torch.zeros(B, dtype=torch.bool, device=dev)
        gone[rows] = True
        keep = torch.nonzero(~gone[self.b]).flatten()
        ol_keep = torch.nonzero(~gone[self.ol_b]).flatten()
        n_old, nk, nf = self.n, keep.numel(), fresh.n
        n_ol_old, n_olk = self.ol_b.numel(), ol_keep.numel()
        n = nk + nf
        # the object numbers (ego o < B, agent B + i, open-loop slot B + n + i) of the kept pairs and of fresh's pairs
        amap = torch.full((n_old,), -1, dtype=torch.long, device=dev)
        amap[keep] = torch.arange(nk, device=dev)
        olmap = torch.full((n_ol_old,), -1, dtype=torch.long, device=dev)
        olmap[ol_keep] = torch.arange(n_olk, device=dev)
        R = fresh.B
        pk = torch.nonzero(~gone[self.b[self.pair_agent]]).flatten()
        po_old = self.pair_obj[pk]
        po_old = torch.where(po_old < B, po_old, torch.where(po_old < B + n_old, B + amap[(po_old - B).clamp(0, max(n_old - 1, 0))],
                                                             B + n + olmap[(po_old - B - n_old).clamp(0, max(n_ol_old - 1, 0))]))
        po_new = fresh.pair_obj
        po_new = torch.where(po_new < R, rows[po_new.clamp_max(R - 1)],
                             torch.where(po_new < R + nf, B + nk + (po_new - R), B + n + n_olk + (po_new - R - nf)))
        pa = torch.cat([amap[self.pair_agent[pk]], nk + fresh.pair_agent])
        po = torch.cat([po_old, po_new])

        def merged(name, pad=None, width=None):
            old, new = getattr(self, name)[keep], getattr(fresh, name)
            if name == "b":
                new = rows[new]
            if width is not None:
                old, new = _pad_dim1(old, width, pad, self.length[keep]), _pad_dim1(new, width, pad, fresh.length)
            return torch.cat([old, new])

        M = max(self.M, fresh.M)
        G = max(self.seq.shape[1], fresh.seq.shape[1])
        out = {name: merged(name, "last", M) for name in self._PATH_FIELDS}
        out["seq"] = merged("seq", "none", G)
        out.update({name: merged(name, "length", G) for name in ("seg_end", "seg_start")})
        out.update({name: merged(name) for name in self._AGENT_FIELDS})
        for name, value in out.items():
            setattr(self, name, value)
        self.n, self.M = n, M
        self.ol_b = torch.cat([self.ol_b[ol_keep], rows[fresh.ol_b]])
        self.ol_slot = torch.cat([self.ol_slot[ol_keep], fresh.ol_slot])
        self.open_loop[rows] = fresh.open_loop
        self._set_pairs(pa, po)
        self._posed = (None, None, None)  # the poses are recomputed from s at the next step

    _TRACK_WRITES = ("xy", "heading", "vel", "size", "valid")  # the track fields :meth:`_write` sets

    def state_dict(self) -> dict:
        """Everything :meth:`step` reads that the build of the same windows would not give back: every agent's
        fields, path, lanes and (agent, object) pairs, the open-loop objects, and the samples the agents have
        written into the tracks over the window (``(n, J - K, ...)``, the agents' slots only: every other slot of
        the window is an open-loop object's, from the log, or cleared).  A run resumed with
        :meth:`load_state_dict` steps on bit for bit, restarted rows included (their agents' order and paths are
        kept, not rebuilt)."""
        names = (*self._AGENT_FIELDS, *self._PATH_FIELDS, *self._LANE_FIELDS, "ol_b", "ol_slot", "open_loop", "pair_agent",
                 "pair_obj")
        d = {name: getattr(self, name).clone() for name in names}
        d["n"], d["M"], d["A"] = self.n, self.M, self.A
        tr, K = self.tracks, self.K
        d["tracks"] = {name: getattr(tr, name)[self.b, self.slot, K:].clone() for name in self._TRACK_WRITES}
        return d

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s agents over the tracks of the same windows (the tracks as the build left
        them: the log's history, the open-loop objects over the window; :attr:`mirror` is refreshed too)."""
        if state["A"] != self.A or state["tracks"]["xy"].shape[1] != self.tracks.xy.shape[2] - self.K:
            raise ValueError("IDM agents' state of a batch padded differently")
        dev = self.tracks.xy.device
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                setattr(self, name, value.to(dev).clone())
        self.n, self.M = int(state["n"]), int(state["M"])
        self._set_pairs(self.pair_agent, self.pair_obj)
        self._posed = (None, None, None)  # recomputed from s at the next step, as after replace_rows
        self._keep_open_loop_only()
        tr, K = self.tracks, self.K
        for name, value in state["tracks"].items():
            getattr(tr, name)[self.b, self.slot, K:] = value.to(dev)
        if self.mirror is not None:
            for name, buf in self.mirror.items():
                buf.copy_(getattr(tr, name).movedim(2, 1))

    # ----- geometry on the path ------------------------------------------------------------------------------
    def _index(self, s):
        i = (s / self.p.path_spacing).floor().long().clamp(0, self.M - 2)
        return i, ((s - i.to(s.dtype) * self.p.path_spacing) / self.p.path_spacing).clamp(0, 1)

    def _pose(self, s):
        """Centre ``(n, 2)`` and heading ``(n,)`` at arc ``s`` ``(n,)``."""
        i, w = self._index(s)
        p0 = self.path.gather(1, i[:, None, None].expand(-1, 1, 2))[:, 0]
        p1 = self.path.gather(1, (i + 1)[:, None, None].expand(-1, 1, 2))[:, 0]
        return p0 + w[:, None] * (p1 - p0), self.path_heading.gather(1, i[:, None])[:, 0]

    def _write(self, j, xy, hd):
        """Write the agents' poses into the tracks at buffer sample ``j`` (an int, or ``(B,)`` per scenario; and into
        :attr:`mirror`, the engine's time-major copy, where set): the alive ones valid, the removed ones invalid and
        zero (as the window was cleared at the build)."""
        a = self.alive
        m = a[:, None]
        vel = self.v[:, None] * torch.stack([torch.cos(hd), torch.sin(hd)], -1)
        zero = torch.zeros((), dtype=xy.dtype, device=xy.device)
        tr = self.tracks
        values = {"xy": torch.where(m, xy, zero), "heading": torch.where(a, hd, zero), "vel": torch.where(m, vel, zero),
                  "size": torch.where(m, self.size, zero), "valid": a}
        for name, val in values.items():
            buf, rows = _rows_at(getattr(tr, name), j, self.lin, self.b)
            buf.index_copy_(0, rows, val)
        if self.mirror is not None:  # (B, T, A, ...): row (b T + j) A + slot
            T = tr.xy.shape[2]
            jb = j if isinstance(j, int) else j[self.b]
            rows = (self.b * T + jb) * self.A + self.slot
            for name, val in values.items():
                buf = self.mirror[name]
                buf.view(-1, *buf.shape[3:]).index_copy_(0, rows, val)

    # ----- one step -------------------------------------------------------------------------------------------
    def step(self, k: int | torch.Tensor, ego_xy: torch.Tensor, ego_heading: torch.Tensor, ego_vel: torch.Tensor,
             active: torch.Tensor) -> None:
        """Move every IDM agent from sample ``k`` to ``k + 1``, from the objects and the ego at sample k
        (``ego_xy`` ``(B, 2)``, ``ego_heading`` ``(B,)``, ``ego_vel`` ``(B, 2)``); agents of scenarios not
        ``active`` ``(B,)`` stand still.  ``k``: the step of every scenario (lockstep), or ``(B,)`` each scenario's
        own (per-slot episodes; a scenario past the buffer's end writes its last sample again)."""
        if self.n == 0:
            return
        p = self.p
        j = self.K + k
        ego = (ego_xy, ego_heading, ego_vel)
        # the pose written at the end of the previous step (or the build), unless s was changed since
        posed_s, xy, hd = self._posed
        if posed_s is not self.s:
            xy, hd = self._pose(self.s)
        far = torch.linalg.norm(xy - ego_xy[self.b], dim=-1) > p.radius
        self.alive = self.alive & ~far
        i, _ = self._index(self.s)
        v0 = self.point_v0.gather(1, i[:, None])[:, 0]
        gap, v_lead = self._leaders(j, v0, ego)
        v = self.v
        s0, T, a, b = p.min_gap_to_lead_agent, p.headway_time, p.accel_max, p.decel_max
        s_star = s0 + v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b))
        s_gap = gap.clamp_min(s0)
        acc = (a * (1.0 - (v / v0) ** p.exponent - (s_star / s_gap) ** 2)).clamp(-b, a)
        run = self.alive & active[self.b]
        self.s = torch.where(run, (self.s + v * DT).clamp_max(self.length), self.s)
        self.v = torch.where(run, (v + acc * DT).clamp_min(0.0), v)
        nxy, nhd = self._pose(self.s)
        self._posed = (self.s, nxy, nhd)
        self._write(j + 1 if isinstance(j, int) else (j + 1).clamp_max(self.tracks.xy.shape[2] - 1), nxy, nhd)

    def _objects(self, j, ego):
        """The objects at buffer sample ``j`` (an int, or ``(B,)`` per scenario): centre ``(n_o, 2)``, heading, length, width, speed, valid ``(n_o,)``
        (the ego ``(xy, heading, vel)`` first, then the agents with their footprint extended ``v T`` ahead)."""
        tr, B, n = self.tracks, self.B, self.n
        ego_xy, ego_heading, ego_vel = ego
        get = lambda buf: _take(buf, j, self.obj_lin, self.obj_b)  # noqa: E731  agents, then open-loop objects
        xy, h, size, vel, valid = (get(x) for x in (tr.xy, tr.heading, tr.size, tr.vel, tr.valid))
        ext = torch.cat([self.v * self.p.headway_time, torch.zeros_like(h[n:])])
        xy = xy + (0.5 * ext)[:, None] * torch.stack([torch.cos(h), torch.sin(h)], -1)
        valid = torch.cat([self.alive, valid[n:]])
        return (torch.cat([ego_xy, xy]), torch.cat([ego_heading, h]),
                torch.cat([self.ego_size[:, 0], size[:, 0] + ext]), torch.cat([self.ego_size[:, 1], size[:, 1]]),
                torch.cat([torch.linalg.norm(ego_vel, dim=-1), torch.linalg.norm(vel, dim=-1)]),
                torch.cat([torch.ones(B, dtype=torch.bool, device=xy.device), valid]))

    def _leaders(self, j, v0, ego):
        """Gap to the leader (front bumper to its nearest point, m) and its speed along the path, ``(n,)``;
        ``v0`` ``(n,)`` the speed limit where each agent is, ``ego`` as for :meth:`_objects`."""
        if _kernels.takes("idm_leaders", self.s, self.path, ego[0]):
            return self._leaders_c(j, v0, ego)
        p, batch = self.p, self.batch
        n, dev, dt_ = self.n, self.s.device, self.s.dtype
        half_len = 0.5 * self.size[:, 0]
        # route end: the end of the first lane finishing at least 20 + 1.5 v0 ahead (nuPlan's route extension)
        reach = self.s + p.minimum_path_length + p.headway_time * v0
        inf_g = torch.full_like(self.seg_end, float("inf"))
        ends = torch.where(self.seq >= 0, self.seg_end, inf_g)
        route_end = torch.where(ends >= reach[:, None], ends, inf_g).amin(-1)
        route_end = torch.minimum(route_end, self.length)
        ahead = route_end - self.s  # path to go
        gap = ahead - half_len
        v_lead = torch.zeros_like(gap)

        # red lights: the start of a RED lane on the path, ahead of the centre and before the route end
        t = (batch.sim_start + (j - self.K)).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl = batch.lane_traffic_light[torch.arange(self.B, device=dev), t]  # (B, L)
        red = (tl[self.b[:, None], self.seq.clamp_min(0)] == int(TrafficLightState.RED)) & (self.seq >= 0)
        rel = self.seg_start - self.s[:, None]
        red = red & (rel >= 0) & (rel <= ahead[:, None])
        red_gap = torch.where(red, rel - half_len[:, None], torch.full_like(rel, float("inf"))).amin(-1).clamp_min(0.0)
        use = red_gap < gap
        gap = torch.where(use, red_gap, gap)
        v_lead = torch.where(use, torch.zeros_like(v_lead), v_lead)
        if self.Jmax == 0:
            return gap, v_lead

        # the path window of each agent: W points every window_spacing from window_back behind (repeats past the end)
        o_xy, o_h, o_len, o_wid, o_speed, o_valid = self._objects(j, ego)
        o_rad = 0.5 * torch.hypot(o_len, o_wid)
        W, step = p.window_points, COARSE_STRIDE
        start = (self.s - p.window_back).clamp_min(0.0)
        start = (start / p.path_spacing).floor() * p.path_spacing
        raw_arc = start[:, None] + torch.arange(W, dtype=dt_, device=dev) * p.window_spacing  # (n, W)
        warc = torch.minimum(raw_arc, route_end[:, None])
        widx = (warc / p.path_spacing).round().long().clamp(0, self.M - 1)
        # (n, W, 2): rows of the flattened paths (one index_select; a gather with an expanded index is slower)
        rows = widx + torch.arange(n, device=dev)[:, None] * self.M
        win = self.path.reshape(n * self.M, 2).index_select(0, rows.reshape(-1)).reshape(n, W, 2)
        back = start - self.s
        half_w = 0.5 * self.size[:, 1]

        # coarse: every (agent, object) pair against the coarse window; keep the nearest candidates along the path
        pa, po = self.pair_agent, self.pair_obj
        inf = torch.tensor(float("inf"), dtype=dt_, device=dev)
        # per agent: back, half width + margin, to go + margin (inf: not alive); per object: x, y, radius (inf: invalid)
        per_a = torch.stack([back, half_w + COARSE_MARGIN, torch.where(self.alive, ahead + COARSE_MARGIN, -inf)]).index_select(1, pa)
        per_o = torch.cat([o_xy.T, torch.where(o_valid, o_rad, -inf)[None]]).index_select(1, po)  # (3, P)
        arc, dist = _project_pairs(_segments(win[:, ::step]).index_select(1, pa), per_o[:2])  # (P,)
        arc = arc + per_a[0]
        rad = per_o[2]
        cand = (dist <= per_a[1] + rad) & (arc + rad >= -COARSE_MARGIN) & (arc - rad <= per_a[2])
        key = torch.full((n * self.Jmax,), float("inf"), dtype=dt_, device=dev)
        key[self.pair_dense] = torch.where(cand, arc, inf)
        key = key.reshape(n, self.Jmax)
        # the k nearest along the path, ties (objects projecting on the same window end) in object order, so
        # that the choice does not depend on the batch: all keys below the k-th one, then the equal ones
        k_fine = min(FINE_CANDIDATES, self.Jmax)
        kth = key.topk(k_fine, dim=-1, largest=False).values[:, -1:]
        less = key < kth
        eq = key == kth
        tie = eq & (eq.cumsum(-1) <= k_fine - less.sum(-1, keepdim=True))
        take = (less | tie) & torch.isfinite(key)
        # the taken columns in object order: place i holds the first column where i + 1 are taken (0 past the
        # last taken one)
        taken = take.cumsum(-1)
        place = torch.arange(1, k_fine + 1, device=dev).expand(n, k_fine).contiguous()
        sel_ok = place <= taken[:, -1:]
        pick = torch.where(sel_ok, torch.searchsorted(taken, place), torch.zeros_like(place))
        sel_key = key.gather(1, pick)
        obj = self.obj_dense.gather(1, pick)  # (n, k)
        # fine: the candidates against the full window
        arc, lat, seg_h = project_on_paths(o_xy[obj], win)
        arc = arc + back[:, None]
        dpsi = o_h[obj] - seg_h
        cd, sd = torch.cos(dpsi).abs(), torch.sin(dpsi).abs()
        ln, wd = o_len[obj], o_wid[obj]
        hl = 0.5 * ln * cd + 0.5 * wd * sd
        hw = 0.5 * ln * sd + 0.5 * wd * cd
        hit = sel_ok & (lat.abs() <= half_w[:, None] + hw) & (arc + hl >= 0) & (arc - hl <= ahead[:, None])
        og = torch.where(hit, (arc - hl - half_len[:, None]).clamp_min(0.0), torch.full_like(arc, float("inf")))
        # the nearest; equal gaps (overlapping objects at gap 0): the nearest along the path first, then object order
        first = torch.where(og == og.amin(-1, keepdim=True), sel_key, inf)
        best = first.argmin(-1, keepdim=True)
        bg = og.gather(-1, best)[:, 0]
        bv = (o_speed[obj] * torch.cos(dpsi)).gather(-1, best)[:, 0]
        use = bg < gap
        return torch.where(use, bg, gap), torch.where(use, bv, v_lead)

    def _leaders_c(self, j, v0, ego):
        """:meth:`_leaders` by the C kernels of :mod:`._idm_kernels` (the same numbers)."""
        p, batch = self.p, self.batch
        t = (batch.sim_start + (j - self.K)).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl = batch.lane_traffic_light[torch.arange(self.B, device=t.device), t].to(torch.int8)  # (B, L)
        o_xy, o_h, o_len, o_wid, o_speed, o_valid = self._objects(j, ego)
        o_rad = 0.5 * torch.hypot(o_len, o_wid)
        k = min(FINE_CANDIDATES, self.Jmax)
        c = lambda x: x.contiguous()  # noqa: E731
        gap, v_lead, ahead, back, win = _idm_kernels.window(
            s=c(self.s), length=c(self.length), v0=c(v0), size=c(self.size), seq=c(self.seq), seg_end=c(self.seg_end),
            seg_start=c(self.seg_start), b=c(self.b), tl=c(tl), red_state=int(TrafficLightState.RED), path=c(self.path),
            min_len=p.minimum_path_length, headway=p.headway_time, back_len=p.window_back, spacing=p.path_spacing,
            wspacing=p.window_spacing, points=p.window_points)
        if k == 0:
            return gap, v_lead
        # the pieces' lengths by torch, on tensors laid out as the torch code's (its vectorised float64 hypot
        # is not libm's, and which entries take the vector lanes depends on the layout)
        coarse = win[:, ::COARSE_STRIDE]
        coarse_len = torch.hypot(coarse[:, 1:, 0] - coarse[:, :-1, 0], coarse[:, 1:, 1] - coarse[:, :-1, 1])
        fine_len = torch.hypot(win[:, 1:, 0] - win[:, :-1, 0], win[:, 1:, 1] - win[:, :-1, 1])
        cnt, fine = _idm_kernels.candidates(
            size=c(self.size), alive=c(self.alive), ahead=ahead, back=back, win=win, coarse_len=coarse_len, fine_len=fine_len,
            stride=COARSE_STRIDE, count=self.pair_count, objs=self.obj_dense, o_xy=c(o_xy), o_rad=c(o_rad),
            o_valid=c(o_valid), o_h=c(o_h), margin=COARSE_MARGIN, k=k)
        fobj, fkey, farc, flat, fdx, fdy, foh = fine
        # the heading differences in the (n, k) layout of the torch code, so that torch's vectorised and
        # scalar lanes of atan2 / cos / sin see the same entries
        dpsi = foh - torch.atan2(fdy, fdx)
        _idm_kernels.choose(size=c(self.size), ahead=ahead, cnt=cnt, fine=fine, cos=torch.cos(dpsi), sin=torch.sin(dpsi),
                            o_len=c(o_len), o_wid=c(o_wid), o_speed=c(o_speed), gap=gap, vlead=v_lead)
        return gap, v_lead


def _pairs_by_group(left: torch.Tensor, right: torch.Tensor, groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every ``(i, j)`` with ``left[i] == right[j]`` (group indices in ``[0, groups)``), ordered by ``i`` then
    ``j``: ``torch.nonzero(left[:, None] == right[None, :])`` without the dense matrix."""
    order = torch.argsort(right, stable=True)  # j ascending within each group
    cnt = torch.bincount(right, minlength=groups)
    off = torch.cumsum(cnt, 0) - cnt
    per = cnt[left]
    i = torch.repeat_interleave(torch.arange(left.numel(), device=left.device), per)
    col = torch.arange(i.numel(), device=left.device) - (torch.cumsum(per, 0) - per)[i]
    return i, order[off[left[i]] + col]


def _at(buf: torch.Tensor, j: int) -> torch.Tensor:
    """Sample ``j`` of a ``(B, A, T, ...)`` buffer as a ``(B * A, ...)`` view: writes go to ``buf`` (``view``
    raises rather than copy where the buffer's layout does not allow it; the engine's buffers are dense)."""
    return buf.select(2, j).view(-1, *buf.shape[3:])


def _pad_dim1(x: torch.Tensor, width: int, how: str, length: torch.Tensor | None) -> torch.Tensor:
    """``x`` ``(n, w, ...)`` padded along dim 1 to ``width``: ``last`` repeats the last entry (a path past its end),
    ``none`` fills -1 (no lane), ``length`` fills ``length`` ``(n,)`` (a lane of no length at the path's end)."""
    extra = width - x.shape[1]
    if extra <= 0:
        return x
    if how == "last":
        fill = x[:, -1:].expand(x.shape[0], extra, *x.shape[2:])
    elif how == "none":
        fill = torch.full((x.shape[0], extra), -1, dtype=x.dtype, device=x.device)
    else:
        fill = length[:, None].expand(x.shape[0], extra)
    return torch.cat([x, fill], 1)


def _rows_at(buf: torch.Tensor, j: int | torch.Tensor, lin: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A ``(rows, ...)`` view of the ``(B, A, T, ...)`` buffer ``buf`` and the rows of the entries ``lin`` (``b A +
    slot``, of scenarios ``b``) at sample ``j``: an int (the sample's ``(B * A, ...)`` view), or ``(B,)`` per scenario
    (the whole buffer flattened, row ``lin T + j[b]``)."""
    if isinstance(j, int):
        return _at(buf, j), lin
    return buf.view(-1, *buf.shape[3:]), lin * buf.shape[2] + j[b]


def _take(buf: torch.Tensor, j: int | torch.Tensor, lin: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The entries ``lin`` of ``buf`` at sample ``j`` (:func:`_rows_at`)."""
    view, rows = _rows_at(buf, j, lin, b)
    return view.index_select(0, rows)


def _segments(line: torch.Tensor) -> torch.Tensor:
    """Pieces of polylines ``line`` ``(..., W, 2)`` for :func:`_project_pairs`: ``(8, ..., W - 1)`` holding the
    start x, y, direction dx, dy, squared length (clamped), length from the line's start, length, and 0 or
    inf (zero-length pieces, skipped)."""
    ax, ay = line[..., :-1, 0], line[..., :-1, 1]
    dx, dy = line[..., 1:, 0] - ax, line[..., 1:, 1] - ay
    seg = torch.hypot(dx, dy)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)[..., :-1]], -1)
    skip = torch.where(seg > 1e-6, torch.zeros_like(seg), torch.full_like(seg, float("inf")))
    return torch.stack([ax, ay, dx, dy, (dx * dx + dy * dy).clamp_min(1e-12), cum, seg, skip])


def _project_pairs(seg: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points ``q`` ``(2, P)`` each onto its own polyline, given by :func:`_segments` ``(8, P, W - 1)``.
    Returns the arc length from the line's start and the distance (inf where the line has no piece), ``(P,)``;
    the same numbers as :func:`~nutruck.geometry.project_on_paths`."""
    ax, ay, dx, dy, dd, cum, ln, skip = seg.unbind(0)
    rx, ry = q[0, :, None] - ax, q[1, :, None] - ay
    t = ((rx * dx + ry * dy) / dd).clamp(0, 1)
    ex, ey = rx - t * dx, ry - t * dy
    dist2 = ex * ex + ey * ey + skip
    best = dist2.argmin(-1, keepdim=True)
    pick = lambda x: x.gather(-1, best)[:, 0]  # noqa: E731
    return pick(cum) + pick(t) * pick(ln), pick(dist2).sqrt()


def _start_curvature(pts: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(B, L)`` curvature at the start of each lane: heading change over the first two segments."""
    if pts.shape[2] < 3:
        return torch.zeros(pts.shape[:2], dtype=pts.dtype, device=pts.device)
    d0 = pts[:, :, 1] - pts[:, :, 0]
    d1 = pts[:, :, 2] - pts[:, :, 1]
    h0, h1 = torch.atan2(d0[..., 1], d0[..., 0]), torch.atan2(d1[..., 1], d1[..., 0])
    ds = 0.5 * (torch.linalg.norm(d0, dim=-1) + torch.linalg.norm(d1, dim=-1))
    k = wrap_angle(h1 - h0) / ds.clamp_min(1e-3)
    return torch.where(valid[:, :, 2], k, torch.zeros_like(k))


def _fill_forward(values: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Replace entries where ``keep`` is False by the last kept value before them (the first kept value
    before any); along the last dimension."""
    n = values.shape[-1]
    idx = torch.arange(n, device=values.device).expand_as(values)
    last = torch.where(keep, idx, torch.zeros_like(idx)).cummax(-1).values
    first = torch.where(keep, idx, torch.full_like(idx, n - 1)).amin(-1, keepdim=True)
    src = torch.where(keep.any(-1, keepdim=True) & ~keep & (idx < first), first.expand_as(idx), last)
    return values.gather(-1, src)
