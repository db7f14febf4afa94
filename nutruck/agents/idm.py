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
  the old speed, ``v <- max(v + dv/dt dt, 0)``.  ``v0`` is the speed limit of the lane the agent is on.

All agents are updated simultaneously from the states at sample k (nuPlan updates them one after another
within a step, so an agent can see the already-moved position of an earlier one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..geometry import box_corners, boxes_overlap, lane_polygons, points_in_polygons, project_on_polylines, wrap_angle
from ..scenario.schema import DT, ObjectType, TrafficLightState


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
    chunk_elements: int = 4_000_000  # projection work per chunk of scenarios


COARSE_STRIDE = 4
"""The coarse leader search uses every 4th window point (16 m pieces)."""
COARSE_MARGIN = 3.0
"""m of slack in the coarse search (a 16 m chord departs up to 2.7 m from a 12 m radius arc)."""
FINE_CANDIDATES = 8
"""Objects per agent kept from the coarse search for the exact test, nearest along the path first."""

OPEN_LOOP_TYPES = (ObjectType.PEDESTRIAN, ObjectType.TRAFFIC_CONE, ObjectType.BARRIER, ObjectType.CZONE_SIGN, ObjectType.GENERIC_OBJECT)


class IDMAgents:
    """The reactive agents of one :class:`nutruck.sim.engine.Simulation`.

    Built from the simulation's replayed buffers (which it edits in place: IDM slots get the snapped
    poses, dropped slots become invalid over the window); :meth:`step` writes sample ``k + 1``.
    Shapes: B scenarios, A track slots, V the most IDM agents of a scenario, M path points.
    """

    def __init__(self, batch, sim, params: IDMParams | None = None):
        self.p = params or IDMParams()
        self.batch, self.sim = batch, sim
        dev, dt_ = sim.device, sim.dtype
        K = sim.K
        B, A = batch.agent_type.shape
        self.B, self.A = B, A
        types = batch.agent_type
        valid0 = sim.agent_valid[:, :, K]
        vehicle = (types == int(ObjectType.VEHICLE)) & valid0
        open_loop = torch.zeros_like(vehicle)
        for t in OPEN_LOOP_TYPES:
            open_loop |= types == int(t)
        self.open_loop = open_loop  # (B, A) replayed slots

        # compact the candidate vehicles to (B, V)
        V = int(vehicle.sum(1).max().item()) if A else 0
        self.V = V
        if V == 0:  # no vehicle to drive: only the open-loop objects remain
            self.alive = torch.zeros(B, 0, dtype=torch.bool, device=dev)
            self._keep_open_loop_only()
            return
        order = torch.argsort((~vehicle).to(torch.int8), dim=1, stable=True)[:, :V]  # candidates first, in slot order
        slot = order
        cand = vehicle.gather(1, slot) if V else torch.zeros(B, 0, dtype=torch.bool, device=dev)
        bi = torch.arange(B, device=dev)[:, None]
        xy0 = sim.agent_xy[bi, slot, K]  # (B, V, 2)
        h0 = sim.agent_heading[bi, slot, K]
        v0 = torch.linalg.norm(sim.agent_vel[bi, slot, K], dim=-1)
        size = sim.agent_size[bi, slot, K]  # (B, V, 3)

        start_lane, start_arc = self._start_lanes(xy0, h0, cand)
        placed = cand & (start_lane >= 0)
        self._build_paths(start_lane.clamp_min(0), start_arc, v0, placed)
        self.s = start_arc.clone()
        self.v = v0.to(dt_)
        xy, hd = self._pose(self.s)
        # drop agents whose snapped box overlaps the ego, an open-loop object or an earlier agent
        corners = box_corners(xy, hd, size[..., 0], size[..., 1])  # (B, V, 4, 2)
        ego_c = box_corners(sim.ego_xy[:, K], sim.ego_heading[:, K], sim.ego_size[:, 0], sim.ego_size[:, 1])  # (B, 4, 2)
        hit = boxes_overlap(corners, ego_c[:, None])
        if A and V:
            ol = open_loop & valid0
            ol_c = box_corners(sim.agent_xy[:, :, K], sim.agent_heading[:, :, K], sim.agent_size[:, :, K, 0], sim.agent_size[:, :, K, 1])
            hit |= (boxes_overlap(corners[:, :, None], ol_c[:, None]) & ol[:, None]).any(-1)
            pair = boxes_overlap(corners[:, :, None], corners[:, None]) & placed[:, None, :]
            earlier = torch.ones(V, V, dtype=torch.bool, device=dev).tril(-1)  # j < i
            hit |= (pair & earlier).any(-1)
        self.alive = placed & ~hit
        self.slot, self.size = slot, size

        # edit the simulation's buffers over the window: only IDM agents and open-loop objects remain
        self._keep_open_loop_only()
        self._write(K, xy, hd)

    # ----- construction --------------------------------------------------------------------------------------
    def _keep_open_loop_only(self) -> None:
        """Over the window, invalidate (and zero) every slot but the open-loop objects; IDM slots are then
        written sample by sample."""
        sim, K = self.sim, self.sim.K
        sim.agent_valid[:, :, K:] &= self.open_loop[:, :, None]
        gone = ~sim.agent_valid[:, :, K:]
        for buf in (sim.agent_xy, sim.agent_heading, sim.agent_vel, sim.agent_size):
            w = buf[:, :, K:]
            w.masked_fill_(gone if w.dim() == 3 else gone[..., None], 0.0)

    def _chunks(self, per_scenario: int):
        step = max(1, self.p.chunk_elements // max(per_scenario, 1))
        for b0 in range(0, self.B, step):
            yield slice(b0, min(self.B, b0 + step))

    def _start_lanes(self, xy, heading, cand):
        """``(B, V)`` start lane index (-1: none) and the arc of the agent's projection on it."""
        batch, p = self.batch, self.p
        B, V = cand.shape
        L = batch.lane_valid.shape[1]
        lane = torch.full((B, V), -1, dtype=torch.long, device=xy.device)
        arc = torch.zeros(B, V, dtype=xy.dtype, device=xy.device)
        if V == 0 or L == 0:
            return lane, arc
        P = batch.lane_centerline.shape[2]
        # lanes whose bounding box (grown by the snap distance) holds a candidate; the rest cannot match
        pts, pv_all = batch.lane_centerline, batch.lane_point_valid
        big = torch.finfo(pts.dtype).max
        ext = torch.stack([batch.lane_left, batch.lane_right, pts], 2)  # (B, L, 3, P, 2)
        m = pv_all[:, :, None, :, None].expand_as(ext)
        lo = torch.where(m, ext, torch.full_like(ext, big)).amin((2, 3)) - p.connector_snap
        hi = torch.where(m, ext, torch.full_like(ext, -big)).amax((2, 3)) + p.connector_snap
        for c in self._chunks(V * L * P * 4):
            q = xy[c]
            near = ((q[:, :, None] >= lo[c][:, None]) & (q[:, :, None] <= hi[c][:, None])).all(-1) & cand[c][..., None]
            near &= batch.lane_valid[c][:, None, :]
            keep = torch.nonzero(near.any(1).any(0)).flatten()  # lanes near any candidate of the chunk
            if keep.numel() == 0:
                continue
            sub = lambda x: x[c][:, keep]  # noqa: E731
            proj = project_on_polylines(q, sub(pts), sub(pv_all))  # (b, V, L')
            poly, pv = lane_polygons(sub(batch.lane_left), sub(batch.lane_right), sub(pv_all))
            inside = points_in_polygons(q, poly, pv) & near[:, :, keep]
            conn = sub(batch.lane_is_connector)[:, None, :]
            near_conn = conn & (proj["distance"] <= p.connector_snap) & near[:, :, keep]
            ok = inside | near_conn
            err = wrap_angle(proj["heading"] - heading[c][..., None]).abs()
            score = err + math.pi * (conn | ~inside).to(err.dtype)  # lanes holding the centre first
            score = torch.where(ok, score, torch.full_like(score, float("inf")))
            best = score.argmin(-1)
            found = torch.isfinite(score.gather(-1, best[..., None])[..., 0])
            lane[c] = torch.where(found, keep[best], torch.full_like(best, -1))
            arc[c] = proj["arc"].gather(-1, best[..., None])[..., 0]
        return lane, arc

    def _build_paths(self, start_lane, start_arc, speed, placed):
        """Chain successors from the start lane; resample the chained centrelines every ``path_spacing``."""
        batch, p, sim = self.batch, self.p, self.sim
        B, V = start_lane.shape
        dev, dt_ = start_arc.device, start_arc.dtype
        bi = torch.arange(B, device=dev)[:, None]
        pts, pvalid = batch.lane_centerline, batch.lane_point_valid
        seglen = (torch.linalg.norm(pts[:, :, 1:] - pts[:, :, :-1], dim=-1) * (pvalid[:, :, 1:] & pvalid[:, :, :-1])).sum(-1)  # (B, L)
        kappa0 = _start_curvature(pts, pvalid)  # (B, L)
        t0 = (batch.sim_start).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl0 = batch.lane_traffic_light[torch.arange(B, device=dev), t0].long()  # (B, L)
        vmax = float(batch.lane_speed_limit.max().item()) if batch.lane_speed_limit.numel() else p.target_velocity
        vmax = max(vmax, p.target_velocity, float(speed.max().item()) if speed.numel() else 0.0)
        need = start_arc + 1.1 * vmax * sim.N * DT + p.minimum_path_length + p.headway_time * vmax  # (B, V)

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
        limit = batch.lane_speed_limit[bi[..., None], self.point_lane.clamp_min(0)]
        self.point_v0 = torch.where((self.point_lane >= 0) & (limit > 0), limit, torch.full_like(limit, p.target_velocity))

    # ----- geometry on the path ------------------------------------------------------------------------------
    def _index(self, s):
        i = (s / self.p.path_spacing).floor().long().clamp(0, self.M - 2)
        return i, ((s - i.to(s.dtype) * self.p.path_spacing) / self.p.path_spacing).clamp(0, 1)

    def _pose(self, s):
        """Centre ``(B, V, 2)`` and heading ``(B, V)`` at arc ``s`` ``(B, V)``."""
        i, w = self._index(s)
        p0 = self.path.gather(2, i[..., None, None].expand(*i.shape, 1, 2))[..., 0, :]
        p1 = self.path.gather(2, (i + 1)[..., None, None].expand(*i.shape, 1, 2))[..., 0, :]
        return p0 + w[..., None] * (p1 - p0), self.path_heading.gather(2, i[..., None])[..., 0]

    def _write(self, j, xy, hd):
        """Write the agents' poses into the simulation's buffers at buffer sample ``j``."""
        sim, B = self.sim, self.B
        if self.V == 0:
            return
        bi = torch.arange(B, device=xy.device)[:, None].expand_as(self.slot)
        a = self.alive
        vel = self.v[..., None] * torch.stack([torch.cos(hd), torch.sin(hd)], -1)
        b_, s_ = bi[a], self.slot[a]
        sim.agent_xy[b_, s_, j] = xy[a]
        sim.agent_heading[b_, s_, j] = hd[a]
        sim.agent_vel[b_, s_, j] = vel[a]
        sim.agent_size[b_, s_, j] = self.size[a]
        sim.agent_valid[b_, s_, j] = True

    # ----- one step -------------------------------------------------------------------------------------------
    def step(self, k: int) -> None:
        """Move every IDM agent from sample ``k`` to ``k + 1`` (the ego and the objects at sample k)."""
        if self.V == 0:
            return
        p, sim = self.p, self.sim
        j = sim.K + k
        xy, hd = self._pose(self.s)
        ego_xy = sim.ego_xy[:, j]
        far = torch.linalg.norm(xy - ego_xy[:, None], dim=-1) > p.radius
        self.alive = self.alive & ~far
        gap, v_lead = self._leaders(j, xy, hd)
        i, _ = self._index(self.s)
        v0 = self.point_v0.gather(2, i[..., None])[..., 0]
        v = self.v
        s0, T, a, b = p.min_gap_to_lead_agent, p.headway_time, p.accel_max, p.decel_max
        s_star = s0 + v * T + v * (v - v_lead) / (2.0 * math.sqrt(a * b))
        s_gap = gap.clamp_min(s0)
        acc = (a * (1.0 - (v / v0) ** p.exponent - (s_star / s_gap) ** 2)).clamp(-b, a)
        run = self.alive & sim.active[:, None]
        self.s = torch.where(run, (self.s + v * DT).clamp_max(self.length), self.s)
        self.v = torch.where(run, (v + acc * DT).clamp_min(0.0), v)
        nxy, nhd = self._pose(self.s)
        self._write(j + 1, nxy, nhd)

    def _leaders(self, j, xy, hd):
        """Gap to the leader (front bumper to its nearest point, m) and its speed along the path, ``(B, V)``."""
        p, sim, batch = self.p, self.sim, self.batch
        B, V, A = self.B, self.V, self.A
        dev, dt_ = xy.device, xy.dtype
        half_len = 0.5 * self.size[..., 0]
        # route end: the end of the first lane finishing at least 20 + 1.5 v0 ahead (nuPlan's route extension)
        i, _ = self._index(self.s)
        v0 = self.point_v0.gather(2, i[..., None])[..., 0]
        reach = self.s + p.minimum_path_length + p.headway_time * v0
        ends = torch.where(self.seq >= 0, self.seg_end, torch.full_like(self.seg_end, float("inf")))
        route_end = torch.where(ends >= reach[..., None], ends, torch.full_like(ends, float("inf"))).amin(-1)
        route_end = torch.minimum(route_end, self.length)
        ahead = route_end - self.s  # path to go
        gap = ahead - half_len
        v_lead = torch.zeros_like(gap)

        # red lights: the start of a RED lane on the path, ahead of the centre and before the route end
        t = (batch.sim_start + (j - sim.K)).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl = batch.lane_traffic_light[torch.arange(B, device=dev), t].long()  # (B, L)
        bi = torch.arange(B, device=dev)[:, None, None]
        red = (tl[bi, self.seq.clamp_min(0)] == int(TrafficLightState.RED)) & (self.seq >= 0)
        rel = self.seg_start - self.s[..., None]
        red = red & (rel >= 0) & (rel <= ahead[..., None])
        red_gap = torch.where(red, rel - half_len[..., None], torch.full_like(rel, float("inf"))).amin(-1).clamp_min(0.0)
        use = red_gap < gap
        gap = torch.where(use, red_gap, gap)
        v_lead = torch.where(use, torch.zeros_like(v_lead), v_lead)

        # objects: the ego, every agent slot (IDM agents with their footprint extended v T ahead, open-loop objects)
        ag_valid = sim.agent_valid[:, :, j].clone()
        ag_xy, ag_h = sim.agent_xy[:, :, j].clone(), sim.agent_heading[:, :, j].clone()
        ag_len, ag_wid = sim.agent_size[:, :, j, 0].clone(), sim.agent_size[:, :, j, 1].clone()
        ag_speed = torch.linalg.norm(sim.agent_vel[:, :, j], dim=-1)
        bs = torch.arange(B, device=dev)[:, None].expand_as(self.slot)
        a = self.alive
        ag_valid[bs[a], self.slot[a]] = True
        ext = torch.zeros_like(ag_len)
        ext[bs[a], self.slot[a]] = (self.v * p.headway_time)[a]
        idm_slot = torch.zeros_like(ag_valid)
        idm_slot[bs[a], self.slot[a]] = True
        ag_valid = ag_valid & (idm_slot | self.open_loop)
        ag_xy = ag_xy + (0.5 * ext)[..., None] * torch.stack([torch.cos(ag_h), torch.sin(ag_h)], -1)
        ego_speed = torch.linalg.norm(sim.ego_vel[:, j], dim=-1)
        o_xy = torch.cat([sim.ego_xy[:, j, None], ag_xy], 1)  # (B, 1 + A, 2)
        o_h = torch.cat([sim.ego_heading[:, j, None], ag_h], 1)
        o_len = torch.cat([sim.ego_size[:, 0, None], ag_len + ext], 1)
        o_wid = torch.cat([sim.ego_size[:, 1, None], ag_wid], 1)
        o_speed = torch.cat([ego_speed[:, None], ag_speed], 1)
        o_valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=dev), ag_valid], 1)
        o_slot = torch.arange(-1, A, device=dev).expand(B, A + 1)
        # compact: the valid objects first, as many as the fullest scenario has
        J = int(o_valid.sum(1).max().item())
        order = torch.argsort((~o_valid).to(torch.int8), dim=1, stable=True)[:, :J]
        o_xy = o_xy.gather(1, order[..., None].expand(B, J, 2))
        o_h, o_len, o_wid, o_speed, o_valid, o_slot = (x.gather(1, order) for x in (o_h, o_len, o_wid, o_speed, o_valid, o_slot))
        o_rad = 0.5 * torch.hypot(o_len, o_wid)

        # compact the agents too: only the alive ones are searched
        Va = int(self.alive.sum(1).max().item())
        if Va == 0 or J == 0:
            return gap, v_lead
        ai = torch.argsort((~self.alive).to(torch.int8), dim=1, stable=True)[:, :Va]  # (B, Va)
        pick = lambda x: x.gather(1, ai)  # noqa: E731
        a_s, a_alive, a_slot, a_end, a_ahead = pick(self.s), pick(self.alive), pick(self.slot), pick(route_end), pick(ahead)
        a_half_len, a_half_w = pick(half_len), 0.5 * pick(self.size[..., 1])
        a_gap, a_vlead = pick(gap), pick(v_lead)
        flat_path = self.path.reshape(B, V * self.M, 2)

        W, step = p.window_points, COARSE_STRIDE
        k_fine = min(FINE_CANDIDATES, J)
        for c in self._chunks(Va * J * (W // step + 1) * 4 + Va * k_fine * W * 4):
            s = a_s[c]
            b = s.shape[0]
            start = (s - p.window_back).clamp_min(0.0)
            start = (start / p.path_spacing).floor() * p.path_spacing
            raw_arc = start[..., None] + torch.arange(W, dtype=dt_, device=dev) * p.window_spacing  # (b, Va, W)
            warc = torch.minimum(raw_arc, a_end[c][..., None])
            widx = (warc / p.path_spacing).round().long().clamp(0, self.M - 1) + ai[c][..., None] * self.M
            win = flat_path[c].gather(1, widx.reshape(b, -1, 1).expand(b, Va * W, 2)).reshape(b, Va, W, 2)  # repeats past the end
            back = (start - s)[..., None]
            half_w = a_half_w[c][..., None]
            ok = a_alive[c][..., None] & o_valid[c][:, None] & (o_slot[c][:, None] != a_slot[c][..., None])
            # coarse: every object against a coarse window; keep the nearest candidates along the path
            arc, lat, _ = _project(o_xy[c][:, None].expand(b, Va, J, 2), win[:, :, ::step])
            arc = arc + back
            rad = o_rad[c][:, None]
            ahead_c = a_ahead[c][..., None]
            cand = ok & (lat.abs() <= half_w + rad + COARSE_MARGIN) & (arc + rad >= -COARSE_MARGIN) & (arc - rad <= ahead_c + COARSE_MARGIN)
            key = torch.where(cand, arc, torch.full_like(arc, float("inf")))
            sel = key.topk(k_fine, dim=-1, largest=False).indices  # (b, Va, k)
            cand = cand.gather(-1, sel)
            g = lambda x: x[c][:, None].expand(b, Va, J).gather(-1, sel)  # noqa: E731
            q = o_xy[c][:, None].expand(b, Va, J, 2).gather(2, sel[..., None].expand(b, Va, k_fine, 2))
            # fine: the candidates against the full window
            arc, lat, seg_h = _project(q, win)
            arc = arc + back
            dpsi = g(o_h) - seg_h
            cd, sd = torch.cos(dpsi).abs(), torch.sin(dpsi).abs()
            ln, wd = g(o_len), g(o_wid)
            hl = 0.5 * ln * cd + 0.5 * wd * sd
            hw = 0.5 * ln * sd + 0.5 * wd * cd
            hit = cand & (lat.abs() <= half_w + hw) & (arc + hl >= 0) & (arc - hl <= ahead_c)
            og = torch.where(hit, (arc - hl - a_half_len[c][..., None]).clamp_min(0.0), torch.full_like(arc, float("inf")))
            best = og.argmin(-1, keepdim=True)
            bg = og.gather(-1, best)[..., 0]
            bv = (g(o_speed) * torch.cos(dpsi)).gather(-1, best)[..., 0]
            use = bg < a_gap[c]
            a_gap[c] = torch.where(use, bg, a_gap[c])
            a_vlead[c] = torch.where(use, bv, a_vlead[c])
        gap = gap.scatter(1, ai, a_gap)
        v_lead = v_lead.scatter(1, ai, a_vlead)
        return gap, v_lead


def _project(q: torch.Tensor, line: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project points ``q`` ``(b, V, J, 2)`` onto polylines ``line`` ``(b, V, W, 2)`` (one per agent; repeated
    points allowed, zero-length pieces are skipped).  Returns the arc length from the line's start, the
    signed lateral offset (left positive; inf where the line has no piece) and the direction of the nearest
    piece, each ``(b, V, J)``."""
    ax, ay = line[..., :-1, 0], line[..., :-1, 1]  # (b, V, W-1), x and y apart: no size-2 reductions
    dx, dy = line[..., 1:, 0] - ax, line[..., 1:, 1] - ay
    seg = torch.hypot(dx, dy)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)[..., :-1]], -1)
    ax, ay, dx, dy = (x[..., None, :] for x in (ax, ay, dx, dy))  # (b, V, 1, W-1)
    rx = q[..., 0, None] - ax  # (b, V, J, W-1)
    ry = q[..., 1, None] - ay
    t = ((rx * dx + ry * dy) / (dx * dx + dy * dy).clamp_min(1e-12)).clamp(0, 1)
    ex, ey = rx - t * dx, ry - t * dy
    dist2 = ex * ex + ey * ey
    dist2 = torch.where((seg > 1e-6)[..., None, :], dist2, torch.full_like(dist2, float("inf")))
    best = dist2.argmin(-1, keepdim=True)
    pick = lambda x: x.gather(-1, best)[..., 0]  # noqa: E731
    segb = lambda x: x.expand_as(dist2).gather(-1, best)[..., 0]  # noqa: E731
    dist = pick(dist2).sqrt()
    bdx, bdy = segb(dx), segb(dy)
    arc = segb(cum[..., None, :]) + pick(t) * segb(seg[..., None, :])
    cross = bdx * pick(ey) - bdy * pick(ex)
    lat = torch.where(torch.isfinite(dist), torch.where(cross < 0, -dist, dist), torch.full_like(dist, float("inf")))
    return arc, lat, torch.atan2(bdy, bdx)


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
