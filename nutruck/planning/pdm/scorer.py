"""PDM-Closed's scorer (tuplan_garage ``pdm_scorer.py``, ``pdm_scorer_utils.py``, ``pdm_comfort_metrics.py``):
nuPlan's closed-loop metrics re-read for proposals, batched over scenarios and proposals.  Not nuPlan's metrics
(:mod:`nutruck.metrics`): its own rules, thresholds and quirks, listed here beside them.

On the simulated rear-axle states ``(B, N, T + 1)`` (T = 40, 0.1 s), with the ego's own footprint (its box
length and width, rear axle to centre):

* ego areas per step, from the 4 corners and the centre in the lane polygons of the drivable-area map (the lanes
  of the roadblocks meeting the 100 m square around the ego centre, :func:`lanes_near`) and the car parks:
  MULTIPLE_LANES (more than one polygon holds a corner and none holds all 4), NON_DRIVABLE (a corner in no
  polygon), ONCOMING (the centre in no route lane);
* ``no_at_fault_collision`` (multiplier): the ego box at t against the forecast at t (red lights and collided
  objects skipped); each object counts at its first contact only (a contact that is not at fault removes it,
  one at fault leaves the same outcome); nuPlan's collision type (stopped threshold 0.05 m/s); at fault:
  ACTIVE_FRONT, STOPPED_TRACK, or ACTIVE_LATERAL in multiple lanes / off the drivable area; 0 for an agent,
  0.5 for a static object, the minimum over contacts; the first at-fault time is kept (emergency brake);
* ``drivable_area`` (multiplier): 0 if any step is NON_DRIVABLE (no tolerance);
* ``driving_direction`` (multiplier): the centre's step lengths summed over each run of ONCOMING steps; the
  longest run under 2 m -> 1, under 6 m -> 0.5, else 0;
* ``progress`` (weight 5): the centre's projection on the centreline at T minus at 0, at least 0; times the
  multipliers and divided by the best proposal's; if that best is at most 0.1 m every proposal gets 1, except
  those with a zero multiplier (0);
* ``ttc`` (weight 5): the ego box at t moved at its speed along its heading to t + 0, 0.3, 0.6, 0.9 s against
  the forecast there (skipped: red lights, collided objects, ego speed < 5e-3 m/s); each object counts at its
  first contact in (t, offset) order: 0 when it lies ahead (under 30 deg from the rear axle's heading) or, with
  the ego in multiple lanes / off the drivable area / its rear axle in an intersection, not behind (over 150 deg);
* ``comfort`` (weight 2): nuPlan's 6 bounds on the 41 states with Savitzky-Golay windows of its own (below);
  the lateral acceleration is read as 0, so it always holds.

``score = prod(multipliers) (5 progress + 5 ttc + 2 comfort) / 12``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from ... import _kernels
from ...geometry import box_corners, boxes_overlap, points_in_polygons, points_in_polygons_sparse, polygon_bounds, segment_box_overlap, unit
from . import _pdm_kernels
from .forecast import Forecast, compact
from .route import Paths

WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
DRIVING_DIRECTION_COMPLIANCE_THRESHOLD = 2.0  # m
DRIVING_DIRECTION_VIOLATION_THRESHOLD = 6.0  # m
TTC_STOPPED_SPEED_THRESHOLD = 5e-3  # m/s
COLLISION_STOPPED_SPEED_THRESHOLD = 5e-2  # m/s (nuPlan's collision type, ego and track)
PROGRESS_DISTANCE_THRESHOLD = 0.1  # m
TTC_OFFSETS = (0, 3, 6, 9)  # steps of 0.1 s
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0
# nuPlan's comfort bounds (pdm_comfort_metrics.py)
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95


@dataclass
class Scores:
    score: torch.Tensor
    """``(B, N)``."""
    no_collision: torch.Tensor
    drivable_area: torch.Tensor
    driving_direction: torch.Tensor
    progress: torch.Tensor
    """``(B, N)`` normalised."""
    progress_raw: torch.Tensor
    ttc: torch.Tensor
    comfort: torch.Tensor
    collision_time: torch.Tensor
    """``(B, N)`` s to the first at-fault collision (inf without)."""
    ttc_time: torch.Tensor


def relative_angle(origin: torch.Tensor, heading: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """nuPlan ``get_agent_relative_angle`` (rad, 0..pi)."""
    v = target - origin
    n = torch.linalg.norm(v, dim=-1).clamp_min(1e-12)
    return torch.arccos(((heading.cos() * v[..., 0] + heading.sin() * v[..., 1]) / n).clamp(-1.0, 1.0))


def _pairs(ego_c: torch.Tensor, obj_c: torch.Tensor, ego_r: torch.Tensor, obj_r: torch.Tensor, obj_valid: torch.Tensor,
           ego_xy: torch.Tensor, obj_xy: torch.Tensor):
    """Overlapping (ego box, object box) pairs: ``ego_c`` ``(B, N, J, 4, 2)``, ``obj_c`` ``(B, O, J, 4, 2)`` (J
    time slots, each ego slot against the object at the same slot) with their centres ``ego_xy`` ``(B, N, J, 2)``,
    ``obj_xy`` ``(B, O, J, 2)``; circle pre-check, then the separating-axis test on the survivors.  Returns index
    tensors ``(b, n, j, o)``."""
    ox, oy = obj_xy[..., 0].transpose(1, 2)[:, None], obj_xy[..., 1].transpose(1, 2)[:, None]  # (B, 1, J, O)
    dx = ego_xy[..., 0, None] - ox
    dy = ego_xy[..., 1, None] - oy
    reach = (ego_r[:, None, None, None] + obj_r[:, None, None, :]) ** 2
    near = (dx * dx + dy * dy <= reach) & obj_valid[:, None, None, :]
    b, n, j, o = near.nonzero(as_tuple=True)
    hit = boxes_overlap(ego_c[b, n, j], obj_c[b, o, j])
    return b[hit], n[hit], j[hit], o[hit]


def _first_overlaps(ego_c: torch.Tensor, ego_xy: torch.Tensor, ego_r: torch.Tensor, obj_r: torch.Tensor, fc: Forecast,
                    slot_t: torch.Tensor, slot_s: torch.Tensor, ud: torch.Tensor | None = None, shift: torch.Tensor | None = None,
                    ego_ok: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, N, O)`` the first slot j (J without) at which the ego box of proposal n meets object o: slot j is the
    state ``slot_t[j]`` of ``ego_c`` ``(B, N, T, 4, 2)`` (centres ``ego_xy`` ``(B, N, T, 2)``) moved by ``ud *
    shift[j]`` (``ud`` ``(B, N, T, 2)``, ``shift`` ``(J,)`` s; None: not moved), where ``ego_ok`` ``(B, N, T)``
    (None: every state), against the forecast at sample ``slot_s[j]``.  On the CPU a C kernel runs the same tests
    (:mod:`._pdm_kernels`)."""
    B, N = ego_xy.shape[:2]
    O, J = fc.valid.shape[1], slot_t.shape[0]
    if _kernels.takes("pdm_pairs", ego_c, ego_xy, ego_r, obj_r, fc.corners, fc.center, ud, shift, norm2="fused"):
        return _pdm_kernels.pairs(ego_c, ego_xy, fc.corners, fc.center, ego_r, obj_r, fc.valid, slot_t, slot_s, ud, shift, ego_ok)
    c, xy = ego_c[:, :, slot_t], ego_xy[:, :, slot_t]
    if ud is not None:
        move = ud[:, :, slot_t] * shift[:, None]  # (B, N, J, 2)
        c, xy = c + move[..., None, :], xy + move
    b, n, j, o = _pairs(c, fc.corners[:, :, slot_s], ego_r, obj_r, fc.valid, xy, fc.center[:, :, slot_s])
    if ego_ok is not None:
        keep = ego_ok[b, n, slot_t[j]]
        b, n, j, o = b[keep], n[keep], j[keep], o[keep]
    first = torch.full((B * N * O,), J, dtype=torch.long, device=ego_xy.device)
    return first.scatter_reduce(0, (b * N + n) * O + o, j, "amin").view(B, N, O)


@lru_cache(maxsize=32)
def _savgol(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """``(n, n)``: ``scipy.signal.savgol_filter(y, window, poly, deriv, delta)`` (mode ``interp``) = ``M @ y``."""
    from scipy.signal import savgol_filter

    return savgol_filter(np.eye(n), window_length=min(window, n), polyorder=poly, deriv=deriv, delta=delta, axis=0)


def _filt(y: torch.Tensor, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> torch.Tensor:
    M = torch.as_tensor(_savgol(y.shape[-1], window, poly, deriv, delta), dtype=y.dtype, device=y.device)
    return y @ M.T


def comfort(states: torch.Tensor, dt: float = 0.1) -> torch.Tensor:
    """``(..., T + 1)`` rear-axle states ``(..., T + 1, 6)`` -> ``(...)`` bool: all 6 bounds hold."""
    n = states.shape[-2]
    ax = states[..., 5]
    r8 = lambda x: torch.round(x, decimals=8)  # noqa: E731
    within = lambda x, lo, hi: ((x > lo) & (x < hi)).all(-1)  # noqa: E731
    lon = r8(_filt(ax, n, 2))
    lat = torch.zeros_like(ax)  # ACCELERATION_Y of the state array: 0 for the kinematic bicycle
    jerk = r8(_filt(r8(_filt(ax.abs(), 8, 2)), n, 2, 1, dt))
    lon_jerk = r8(_filt(r8(_filt(ax, 8, 2)), n, 2, 1, dt))
    h = states[..., 2]
    adj = torch.zeros_like(h)
    adj[..., 1:] = torch.cumsum(torch.round(torch.diff(h, dim=-1) / (2 * math.pi)), -1)
    h = h - 2 * math.pi * adj
    yaw_acc = r8(_filt(h, 5, 3, 2, dt))
    yaw_rate = r8(_filt(h, 5, 2, 1, dt))
    return (within(lon, MIN_LON_ACCEL, MAX_LON_ACCEL) & within(lat, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL)
            & within(jerk, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK) & within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK)
            & within(yaw_acc, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL) & within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE))


def _inside_near(pts: torch.Tensor, poly: torch.Tensor, pv: torch.Tensor, bounds: torch.Tensor, valid: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``pts`` ``(B, M, 2)`` in the polygons ``poly`` ``(B, G, Q, 2)`` (vertex validity ``pv``, ``bounds`` ``(B, G,
    4)``, ``valid`` ``(B, G)``) whose bounding box meets the box of the row's points (the others hold none of
    them): ``(B, M, Gc)`` bool, the polygons' indices and validity ``(B, Gc)``."""
    lo, hi = pts.amin(1), pts.amax(1)  # (B, 2)
    bd = bounds.to(pts.dtype)
    near = ((bd[..., 0] <= hi[:, None, 0]) & (bd[..., 2] >= lo[:, None, 0]) & (bd[..., 1] <= hi[:, None, 1])
            & (bd[..., 3] >= lo[:, None, 1]) & valid)  # (B, G)
    idx, ok = compact(near, at_least=1)  # (B, Gc)
    Q = poly.shape[2]
    poly = poly.gather(1, idx[..., None, None].expand(-1, -1, Q, 2))
    pv = pv.gather(1, idx[..., None].expand(-1, -1, Q)) & ok[..., None]
    return points_in_polygons_sparse(pts, poly, pv, bounds.gather(1, idx[..., None].expand(-1, -1, 4))), idx, ok


def lanes_near(batch, center: torch.Tensor, radius: float) -> torch.Tensor:
    """``(B, L)`` tuplan_garage's drivable-area map, rebuilt every step (``get_drivable_area_map``): the lanes of
    every roadblock whose polygon meets the square of half side ``radius`` around the ego centre ``center`` ``(B,
    2)`` (nuPlan's ``get_proximal_map_objects``), a roadblock's polygon read as the union of its lanes'.  A lane
    meets the square when its bounding box lies in it, or, for the lanes across its edge, when a vertex lies in
    it, an edge crosses it (Liang-Barsky clipping) or the lane holds the square's centre."""
    B, L = batch.lane_valid.shape
    lo, hi = center - radius, center + radius  # (B, 2)
    bd = batch.lane_bounds.to(center.dtype)
    meet = ((bd[..., 0] <= hi[:, None, 0]) & (bd[..., 2] >= lo[:, None, 0]) & (bd[..., 1] <= hi[:, None, 1])
            & (bd[..., 3] >= lo[:, None, 1]) & batch.lane_valid)
    within = (meet & (bd[..., 0] >= lo[:, None, 0]) & (bd[..., 2] <= hi[:, None, 0]) & (bd[..., 1] >= lo[:, None, 1])
              & (bd[..., 3] <= hi[:, None, 1]))
    hit = within.clone()
    b, i = (meet & ~within).nonzero(as_tuple=True)
    if b.numel():
        poly, pv = batch.lane_polygon[b, i].to(center.dtype), batch.lane_polygon_valid[b, i]  # (n, Q, 2), (n, Q)
        l0, h0 = lo[b][:, None], hi[b][:, None]
        vert = (((poly >= l0) & (poly <= h0)).all(-1) & pv).any(-1)
        hit[b, i] = vert
        rest = (~vert).nonzero(as_tuple=True)[0]  # the edge and centre tests only where no vertex lies in the square
        b, i, poly, pv, l0, h0 = b[rest], i[rest], poly[rest], pv[rest], l0[rest], h0[rest]
        nxt = torch.roll(poly, -1, dims=-2)  # each edge to the next vertex; the last valid one closes the ring
        nxt[torch.arange(len(b), device=b.device), (pv.sum(-1) - 1).clamp_min(0)] = poly[:, 0]
        d = nxt - poly
        t0, t1 = torch.zeros_like(d[..., 0]), torch.ones_like(d[..., 0])
        ok = pv.clone()
        for pk, qk in ((-d[..., 0], poly[..., 0] - l0[..., 0]), (d[..., 0], h0[..., 0] - poly[..., 0]),
                       (-d[..., 1], poly[..., 1] - l0[..., 1]), (d[..., 1], h0[..., 1] - poly[..., 1])):
            ok &= ~((pk == 0) & (qk < 0))
            t = qk / torch.where(pk == 0, torch.ones_like(pk), pk)
            t0 = torch.where(pk < 0, torch.maximum(t0, t), t0)
            t1 = torch.where(pk > 0, torch.minimum(t1, t), t1)
        edge = (ok & (t0 <= t1)).any(-1)
        hit[b, i] = edge
        rest = (~edge).nonzero(as_tuple=True)[0]  # the centre test only where no edge crosses the square
        b, i, poly, pv = b[rest], i[rest], poly[rest], pv[rest]
        hit[b, i] = points_in_polygons(center[b][:, None], poly[:, None], pv[:, None])[:, 0, 0]
    rb = batch.lane_roadblock
    key = torch.where(batch.lane_valid, rb, -1) + 1 + (rb.max() + 2) * torch.arange(B, device=rb.device)[:, None]
    uniq, inv = torch.unique(key, return_inverse=True)
    roadblock_hit = torch.zeros(len(uniq), dtype=torch.long, device=rb.device).scatter_reduce(
        0, inv.view(-1), hit.view(-1).long(), "amax")
    return roadblock_hit[inv].bool() & batch.lane_valid


def ego_areas(center: torch.Tensor, corners: torch.Tensor, batch, route_lanes: torch.Tensor, lanes: torch.Tensor | None = None):
    """MULTIPLE_LANES, NON_DRIVABLE, ONCOMING ``(B, N, T)`` from ``center`` ``(B, N, T, 2)`` and ``corners``
    ``(B, N, T, 4, 2)`` in PDM's drivable polygons: the lane polygons (``lanes`` ``(B, L)``: only those, e.g.
    :func:`lanes_near`; None: every lane) and the car parks
    (``batch.drivable_is_carpark``), which count for MULTIPLE_LANES and NON_DRIVABLE as any lane and are never
    on the route.  Only the polygons whose bounding box meets the box of the scenario's points are tested.  On
    the CPU a C kernel reduces the point-in-polygon tests (:mod:`._pdm_kernels`)."""
    B, N, T = center.shape[:3]
    poly = batch.lane_polygon
    pts = torch.cat([corners, center[..., None, :]], -2).reshape(B, N * T * 5, 2).to(poly.dtype)
    inside, lane, ok = _inside_near(pts, poly, batch.lane_polygon_valid, batch.lane_bounds,
                                    batch.lane_valid if lanes is None else lanes)
    route = route_lanes.gather(1, lane)
    park = batch.drivable_is_carpark
    if park is not None and bool(park.any()):
        dp = batch.drivable_polygons
        dv = batch.drivable_point_valid
        bounds = batch.drivable_bounds if batch.drivable_bounds is not None else polygon_bounds(dp, dv)
        p_in, _, p_ok = _inside_near(pts, dp.to(poly.dtype), dv, bounds, park)
        inside, ok, route = torch.cat([inside, p_in], -1), torch.cat([ok, p_ok], -1), torch.cat([route, torch.zeros_like(p_ok)], -1)
    if _kernels.takes("pdm_areas", inside, ok, route, floats=False):
        return tuple(x.view(B, N, T) for x in _pdm_kernels.areas(inside.view(B, N * T, 5, -1), ok, route))
    inside = (inside & ok[:, None]).view(B, N, T, 5, -1)
    c0, c1, c2, c3, ce = inside.unbind(-2)  # (B, N, T, Lc) each: the corners, the centre
    # corners in more than one lane and no lane holding all four; a corner in no lane
    multiple = ((c0 | c1 | c2 | c3).sum(-1) > 1) & ~(c0 & c1 & c2 & c3).any(-1)
    nondrivable = ~inside[..., :4, :].any(-1).all(-1)
    oncoming = ~(ce & route[:, None, None]).any(-1)
    return multiple, nondrivable, oncoming


def score(states: torch.Tensor, fc: Forecast, paths: Paths, batch, route_lanes: torch.Tensor, length: torch.Tensor,
          width: torch.Tensor, rear_to_center: torch.Tensor, dt: float = 0.1, lanes: torch.Tensor | None = None) -> Scores:
    """Scores ``(B, N)`` of the simulated states ``(B, N, T + 1, 6)``; ``lanes`` ``(B, L)``: the drivable-area
    map's lanes (:func:`lanes_near`; None: every lane of the map)."""
    B, N, T1, _ = states.shape
    dev, dtype = states.device, states.dtype
    rear, h, v = states[..., :2], states[..., 2], states[..., 3]
    center = rear + rear_to_center[:, None, None, None] * unit(h)
    expand = lambda x: x[:, None, None].expand(B, N, T1)  # noqa: E731
    corners = box_corners(center, h, expand(length), expand(width))  # (B, N, T1, 4, 2)
    multiple, nondrivable, oncoming = ego_areas(center, corners, batch, route_lanes, lanes)
    bad_area = multiple | nondrivable
    speed = v.abs()  # hypot(vx, vy) with vy = 0
    ego_r = torch.hypot(length, width) / 2
    obj_r = fc.radius
    O = fc.valid.shape[1]
    t_idx = torch.arange(T1, device=dev)
    samples = fc.sample(t_idx).clamp_max(fc.center.shape[2] - 1)

    # at-fault collisions
    no_col = torch.ones(B, N, dtype=dtype, device=dev)
    col_t = torch.full((B, N), math.inf, dtype=dtype, device=dev)
    if O:
        first = _first_overlaps(corners, center, ego_r, obj_r, fc, t_idx, samples)
        b, n, o = (first < T1).nonzero(as_tuple=True)
        if b.numel():
            t = first[b, n, o]
            stopped_ego = speed[b, n, t] <= COLLISION_STOPPED_SPEED_THRESHOLD
            agent = fc.is_agent[b, o]
            stopped_track = ~agent | (fc.speed[b, o] <= COLLISION_STOPPED_SPEED_THRESHOLD)
            oc = fc.center[b, o, samples[t]]
            behind = relative_angle(rear[b, n, t], h[b, n, t], oc) > math.radians(BEHIND_DEG)
            ec = corners[b, n, t]
            front = segment_box_overlap(ec[..., 0, :], ec[..., 3, :], fc.corners[b, o, samples[t]])
            fault = ~stopped_ego & (stopped_track | (~behind & (front | bad_area[b, n, t])))
            value = torch.where(agent, 0.0, 0.5).to(dtype)
            bf, nf = b[fault], n[fault]
            no_col.view(-1).scatter_reduce_(0, bf * N + nf, value[fault], "amin")
            col_t.view(-1).scatter_reduce_(0, bf * N + nf, t[fault].to(dtype) * dt, "amin")

    # drivable area, driving direction
    drivable = torch.where(nondrivable.any(-1), 0.0, 1.0).to(dtype)
    step = torch.zeros(B, N, T1, dtype=dtype, device=dev)
    step[..., 1:] = torch.linalg.norm(center[..., 1:, :] - center[..., :-1, :], dim=-1)
    step = torch.where(oncoming, step, torch.zeros_like(step))
    run_id = torch.cumsum(torch.cat([torch.zeros_like(oncoming[..., :1], dtype=torch.long),
                                     (oncoming[..., 1:] != oncoming[..., :-1]).long()], -1), -1)
    runs = torch.zeros(B, N, T1, dtype=dtype, device=dev).scatter_add_(-1, run_id, step)
    worst = runs.amax(-1)
    direction = torch.where(worst < DRIVING_DIRECTION_COMPLIANCE_THRESHOLD, 1.0,
                            torch.where(worst < DRIVING_DIRECTION_VIOLATION_THRESHOLD, 0.5, 0.0)).to(dtype)

    # progress along the centreline (path 0)
    ends = torch.stack([center[:, :, 0], center[:, :, -1]], 2).reshape(B, 1, N * 2, 2)
    arc = paths.project(ends, path=0)["arc"][:, 0].view(B, N, 2)
    raw = (arc[..., 1] - arc[..., 0]).clamp_min(0)

    # time to collision
    ttc = torch.ones(B, N, dtype=dtype, device=dev)
    ttc_t = torch.full((B, N), math.inf, dtype=dtype, device=dev)
    if O:
        offs = torch.tensor(TTC_OFFSETS, device=dev)
        F = len(TTC_OFFSETS)
        slot_t = t_idx.repeat_interleave(F)  # (T1 F,): slot j is state j // F shifted by offset j % F
        slot_s = fc.sample(t_idx[:, None] + offs[None]).reshape(-1).clamp_max(fc.center.shape[2] - 1)
        shift = (offs.to(dtype) * dt).repeat(T1)
        ud = speed[..., None] * unit(h)  # (B, N, T1, 2)
        first = _first_overlaps(corners, center, ego_r, obj_r, fc, slot_t, slot_s, ud, shift, speed >= TTC_STOPPED_SPEED_THRESHOLD)
        b, n, o = (first < T1 * F).nonzero(as_tuple=True)
        if b.numel():
            j = first[b, n, o]
            t = j // F
            oc = fc.center[b, o, slot_s[j]]
            ang = relative_angle(rear[b, n, t], h[b, n, t], oc)
            in_inter = _in_intersection(rear, batch)[b, n, t]
            counted = (ang < math.radians(AHEAD_DEG)) | ((bad_area[b, n, t] | in_inter) & ~(ang > math.radians(BEHIND_DEG)))
            bc, nc = b[counted], n[counted]
            ttc.view(-1).scatter_reduce_(0, bc * N + nc, torch.zeros_like(bc, dtype=dtype), "amin")
            ttc_t.view(-1).scatter_reduce_(0, bc * N + nc, t[counted].to(dtype) * dt, "amin")

    comf = comfort(states, dt).to(dtype)
    mult = no_col * drivable * direction
    prog = raw * mult
    best = prog.amax(-1, keepdim=True)
    norm = torch.where(best > PROGRESS_DISTANCE_THRESHOLD, prog / best.clamp_min(1e-12),
                       torch.where(mult == 0, 0.0, 1.0).to(dtype))
    w = WEIGHTS
    weighted = (w["progress"] * norm + w["ttc"] * ttc + w["comfort"] * comf) / sum(w.values())
    return Scores(mult * weighted, no_col, drivable, direction, norm, raw, ttc, comf, col_t, ttc_t)


def _in_intersection(rear: torch.Tensor, batch) -> torch.Tensor:
    """``(B, N, T)`` the rear axle in an intersection polygon."""
    B, N, T1, _ = rear.shape
    poly = batch.intersection_polygons
    if poly is None or poly.shape[1] == 0:
        return torch.zeros(B, N, T1, dtype=torch.bool, device=rear.device)
    inside = points_in_polygons_sparse(rear.reshape(B, N * T1, 2).to(poly.dtype), poly, batch.intersection_point_valid)
    return inside.any(-1).view(B, N, T1)
