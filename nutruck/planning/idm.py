"""nuPlan's IDM planner (the devkit's ``IDMPlanner``), batched over scenarios.

Rules and parameters (``nuplan-evaluation.md`` section 4; values in ``planners.yaml``, section ``idm`` for the car
and ``idm-truck`` for the truck):

* **Route, once** (the first :meth:`IDMPlanner.plan` of a batch, a Python loop over its scenarios): the candidate
  lanes are every lane of the route's roadblocks (``ScenarioBatch.route_roadblocks``).  The start lane is the first
  lane of roadblocks 0 and 1 whose polygon holds the ego centre, else the one nearest to the ego's footprint.  A
  lane-level breadth-first search over successors among the candidates looks for a lane of the last roadblock
  at depth ``len(roadblocks[offset:])`` (offset 1 when the start lane is in roadblock 1); without one, the
  devkit's fallback (the path to the last lane it queued).  The path is the chained centrelines with the devkit's
  ``InterpolatedPath`` quirks: vertex headings point to the next vertex of the same lane, a vertex followed by a
  repeated one is dropped, and so is the path's last vertex; progress is measured along the full polyline.
  Target velocity ``v0 = max(speed limit of the first lane or target_velocity, ego speed)``.
* **Each step**, for every scenario at once: the ego's progress is the projection of its centre on the path and
  its speed ``v`` the centre velocity along its heading.  The obstacles are the objects within
  ``occupancy_map_radius`` of the ego centre (boxes) and the polygons of the RED connectors among the candidate
  lanes, all frozen at the current time.  16 IDM steps of 0.5 s: the obstacles meeting the expanded path (the
  path from the progress to ``progress + v0 * 8 s``, buffered by half the ego's width with square caps, united
  with the ego's footprint at its state) are found; the nearest one to the footprint (polygon distance) leads,
  at speed ``|v| cos(dpsi)`` for agents and 0 for static objects and red lights, ``l_rear = 0``; with none the
  path's end leads (speed 0, ``l_rear`` half the ego's length).  ``s* = s0 + v T + v (v - v_l) / (2 sqrt(a b))``,
  ``dv/dt = a (1 - (v / v0)^delta - (s* / max(gap - l_rear, s0))^2)`` clipped to ``[-b, a]``; progress grows by
  ``0.5 v``, ``v <- max(v + 0.5 dv/dt, 0)``.  After the first step the ego's state is the one placed on the path
  (the devkit reassigns it), so later footprints and headings are the path's.
* **Output**: the 17 states on the path (the ego *centre* at each progress, the path's heading), converted to the
  rear axle and linearly interpolated at 0.1 s as the devkit's ``InterpolatedTrajectory`` is by its tracker
  (positions and unwrapped headings of the rear axle), returned as box-centre poses at ``t + 0.1 (j + 1)``;
  :meth:`IDMPlanner.anchor` is the state at the current progress.

Geometry (docs/parity.md, "IDM planner"): a box meets the expanded path where its exact distance to the trimmed
path's pieces (the cut first and last ones included) is at most half the ego's width, or where it touches the
footprint (separating axes); the nearest is by exact box-box distance.  A red connector's polygon is tested in the
path's frame (its outline's extent along the path within half a width; such polygons hold or border the path, with
no close calls) and measured by exact box-polygon distance.  The square caps of the buffer are left out (the start
one lies inside the footprint; the end one is 80 m ahead, past the 40 m radius).  Objects are filtered in stages
(radius; within half a width plus their radius of the path near the ego) before the 16 steps; the boxes are tested
against each scenario's path pieces from its progress to ``BOX_AHEAD`` m ahead.  On CPU the whole step (progress,
filter, 16 steps, knots and poses; the observation read in its own dtype, everything in float64) runs in the C
kernel of :mod:`._idm_kernel`, all but the red connectors' extents (torch, where a scenario has one); the torch code
below is its reference and fallback (equal up to rounding).  Scenarios no longer running hold their pose there.
Ties among equally near obstacles (two boxes overlapping the footprint, distance 0) go to the first slot.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
import torch

from .. import _kernels
from ..datatypes.interfaces import MIN_HORIZON, Observation, TrajectoryPlanner
from ..datatypes.params import section_params
from ..geometry import box_corners, box_segment_distance, points_in_polygons, project_on_paths, wrap_angle
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import AGENT_TYPES, DT, TrafficLightState
from . import _idm_kernel

CONFIG_PATH = Path(__file__).with_name("planners.yaml")

WINDOW_BACK = 10.0
"""m of path behind the ego's progress in the obstacles' coarse filter and the red lights' path frame."""
RED_AHEAD = 200.0
"""m of path ahead of it in the red lights' path frame (beyond the farthest expanded path, 16 x 0.5 s at
10 m/s plus 8 s at the target velocity, for speeds up to about 12 m/s)."""
WINDOW_SPACING = 2.0
"""m between the path points of those."""
BOX_AHEAD = 70.0
"""m of path ahead of the ego's progress tested against the boxes (objects farther than the 40 m radius from the
ego are gone before the test)."""
BOX_WINDOW = int(round((WINDOW_BACK + BOX_AHEAD) / WINDOW_SPACING)) + 1
"""Path points of the boxes' coarse filter."""


@dataclass(frozen=True)
class IDMPlannerParams:
    """The devkit's ``idm_planner.yaml`` (and its ``IDMPolicy``'s exponent)."""

    target_velocity: float
    min_gap_to_lead_agent: float
    headway_time: float
    accel_max: float
    decel_max: float
    planned_trajectory_samples: int
    planned_trajectory_sample_interval: float
    occupancy_map_radius: float
    exponent: float


def planner_params(name: str, overrides: dict | None = None) -> IDMPlannerParams:
    """Section ``name`` of ``planners.yaml`` (``idm``, ``idm-truck``) with ``overrides``."""
    return section_params(CONFIG_PATH, name, IDMPlannerParams, overrides, what="planner")


# ------------------------------------------------------------------------------------------------- the route


@dataclass
class Route:
    """Per scenario, the path (padded over the batch).  M path vertices, N polyline vertices."""

    s: torch.Tensor  # (B, M) progress of the path's vertices (padding: past the end)
    xy: torch.Tensor  # (B, M, 2)
    heading: torch.Tensor  # (B, M) unwrapped
    end: torch.Tensor  # (B,) the path's end progress
    line: torch.Tensor  # (B, N, 2) the full polyline (what the ego's progress is projected on)
    line_valid: torch.Tensor  # (B, N)
    line_seg: torch.Tensor  # (B, N - 1) the polyline's pieces' lengths (as project_on_paths measures them)
    line_cum: torch.Tensor  # (B, N - 1) the progress at their starts
    v0: torch.Tensor  # (B,) target velocity
    candidate: torch.Tensor  # (B, L) lanes of the route's roadblocks
    lanes: list[list[int]]  # the lanes of each path (for tests and reports)
    found: list[bool]  # whether the search reached the last roadblock


def _bfs(start: int, successors: np.ndarray, candidate: np.ndarray, roadblock: np.ndarray, target_rb: int,
         target_depth: int) -> tuple[list[int], bool]:
    """The devkit's ``BreadthFirstSearch.search`` on lane indices (its queue with depth markers, its parent table
    keyed by (lane, depth), its fallback: the last queued lane)."""
    queue: deque = deque([start, None])
    parent: dict[tuple[int, int], int | None] = {(start, 1): None}
    found, end, end_depth, depth = False, start, 1, 1
    while queue:
        cur = queue.popleft()
        if depth > target_depth:
            break
        if cur is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if roadblock[cur] == target_rb and depth == target_depth:
            end, end_depth, found = cur, depth, True
            break
        for nxt in successors[cur]:
            if nxt >= 0 and candidate[nxt]:
                queue.append(int(nxt))
                parent[(int(nxt), depth + 1)] = cur
                end, end_depth = int(nxt), depth + 1
    path = [end]
    while parent[(end, end_depth)] is not None:
        end = parent[(end, end_depth)]
        end_depth -= 1
        path.append(end)
    return path[::-1], found


def _lane_shapes(batch: ScenarioBatch, b: int, lanes) -> list:
    sel = torch.as_tensor(lanes, dtype=torch.long, device=batch.lane_polygon.device)
    poly = batch.lane_polygon[b].index_select(0, sel).double().cpu().numpy()  # only these lanes' rings
    pv = batch.lane_polygon_valid[b].index_select(0, sel).cpu().numpy()
    out = []
    for k in range(len(lanes)):
        ring = poly[k][pv[k]]
        out.append(shapely.Polygon(ring) if len(ring) >= 3 else shapely.Point(ring[0]) if len(ring) else shapely.Point())
    return out


def build_route(batch: ScenarioBatch, ego_xy: torch.Tensor, ego_heading: torch.Tensor, ego_size: torch.Tensor,
                ego_speed: torch.Tensor, target_velocity: float) -> Route:
    """The devkit's ``_initialize_ego_path`` for every scenario of ``batch`` (a Python loop; once per batch)."""
    B = batch.batch_size
    dev = batch.lane_centerline.device
    succ = batch.lane_successors.cpu().numpy()
    rb = batch.lane_roadblock.cpu().numpy()
    valid = batch.lane_valid.cpu().numpy()
    route_rb = batch.route_roadblocks.cpu().numpy() if batch.route_roadblocks is not None else np.full((B, 1), -1)
    cl = batch.lane_centerline.double().cpu().numpy()
    clv = batch.lane_point_valid.cpu().numpy()
    src = batch.lane_centerline_source  # every vertex of the map's centrelines, where the batch has them
    limit = batch.lane_speed_limit.double().cpu().numpy()
    limit_default = batch.lane_speed_limit_is_default.cpu().numpy()
    corners = box_corners(ego_xy.double(), ego_heading.double(), ego_size[:, 0].double(), ego_size[:, 1].double()).cpu().numpy()
    centre = ego_xy.double().cpu().numpy()
    L = valid.shape[1]
    candidate = np.zeros((B, L), bool)
    paths, lanes_of, found_of, v0 = [], [], [], []
    for b in range(B):
        blocks = [int(r) for r in route_rb[b] if r >= 0]
        in_route = valid[b] & np.isin(rb[b], blocks) if blocks else valid[b].copy()
        candidate[b] = in_route
        first = [i for r in blocks[:2] for i in np.nonzero(valid[b] & (rb[b] == r))[0]] if blocks else list(np.nonzero(valid[b])[0])
        start, best = None, math.inf
        if first:
            shapes = _lane_shapes(batch, b, first)
            point, foot = shapely.Point(centre[b]), shapely.Polygon(corners[b])
            for i, shp in zip(first, shapes):
                if shp.contains(point):
                    start = i
                    break
                d = shp.distance(foot)
                if d < best:
                    start, best = i, d
        if start is None:  # no lane at all: stand still
            paths.append((np.repeat(centre[b][None], 2, 0), np.zeros(2), np.repeat(centre[b][None], 2, 0)))
            lanes_of.append([])
            found_of.append(False)
            v0.append(target_velocity)
            continue
        if len(blocks) >= 2:
            offset = 1 if rb[b][start] == blocks[1] else 0
            lanes, found = _bfs(start, succ[b], in_route, rb[b], blocks[-1], len(blocks[offset:]))
        else:
            lanes, found = [start], bool(blocks)
        pts, hds = [], []
        for i in lanes:
            p = src[b][i] if src is not None else cl[b, i][clv[b, i]]
            d = np.diff(p, axis=0)
            h = np.arctan2(d[:, 1], d[:, 0])
            pts.append(p)
            hds.append(np.append(h, h[-1]) if len(h) else np.zeros(len(p)))
        line = np.concatenate(pts)
        heading = np.concatenate(hds)
        prog = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        keep = ~np.isclose(np.diff(prog), 0.0)  # n - 1 flags: the last vertex goes too (the devkit's zip)
        idx = np.nonzero(keep)[0]
        if len(idx) < 2:
            idx = np.array([0, len(line) - 1])
        paths.append((line[idx], np.unwrap(heading[idx]), line, prog[idx]))
        lanes_of.append(lanes)
        found_of.append(found)
        lim = limit[b, lanes[0]] if not limit_default[b, lanes[0]] and limit[b, lanes[0]] > 0 else target_velocity
        v0.append(max(lim, float(ego_speed[b])))
    M = max(len(p[0]) for p in paths)
    N = max(len(p[2]) for p in paths)
    s = np.zeros((B, M))
    xy = np.zeros((B, M, 2))
    hd = np.zeros((B, M))
    line = np.zeros((B, N, 2))
    line_valid = np.zeros((B, N), bool)
    end = np.zeros(B)
    for b, p in enumerate(paths):
        if len(p) == 3:  # the standing-still path
            p = (p[0], p[1], p[2], np.zeros(2))
        pxy, ph, pl, ps = p
        m = len(pxy)
        xy[b, :m], hd[b, :m], s[b, :m] = pxy, ph, ps
        xy[b, m:], hd[b, m:] = pxy[-1], ph[-1]
        s[b, m:] = ps[-1] + 1.0 + np.arange(M - m)
        end[b] = ps[-1]
        line[b, : len(pl)] = pl
        line[b, len(pl):] = pl[-1]  # padding: zero-length pieces, which the projection skips
        line_valid[b, : len(pl)] = True
    f = dict(dtype=torch.float64, device=dev)
    line = torch.tensor(line, **f)
    seg = torch.hypot(line[:, 1:, 0] - line[:, :-1, 0], line[:, 1:, 1] - line[:, :-1, 1])
    cum = torch.cat([torch.zeros_like(seg[:, :1]), seg.cumsum(-1)[:, :-1]], -1)
    return Route(s=torch.tensor(s, **f), xy=torch.tensor(xy, **f), heading=torch.tensor(hd, **f), end=torch.tensor(end, **f),
                 line=line, line_valid=torch.tensor(line_valid, device=dev), line_seg=seg, line_cum=cum, v0=torch.tensor(v0, **f),
                 candidate=torch.tensor(candidate, device=dev), lanes=lanes_of, found=found_of)


def path_pose(route: Route, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre ``(B, ..., 2)`` and unwrapped heading ``(B, ...)`` on the path at progress ``s`` ``(B, ...)`` (clamped
    to the path, as ``get_state_at_progress`` is called): linear in position and heading between vertices."""
    B, M = route.s.shape
    shape = s.shape
    q = torch.minimum(s.reshape(B, -1).clamp_min(0.0), route.end[:, None])
    i = (torch.searchsorted(route.s, q.contiguous(), right=True) - 1).clamp(0, M - 2)
    s0, s1 = route.s.gather(1, i), route.s.gather(1, i + 1)
    w = ((q - s0) / (s1 - s0).clamp_min(1e-12)).clamp(0.0, 1.0)
    x0 = route.xy.gather(1, i[..., None].expand(-1, -1, 2))
    x1 = route.xy.gather(1, (i + 1)[..., None].expand(-1, -1, 2))
    h0, h1 = route.heading.gather(1, i), route.heading.gather(1, i + 1)
    xy = x0 + w[..., None] * (x1 - x0)
    return xy.reshape(*shape, 2), (h0 + w * (h1 - h0)).reshape(shape)


# ------------------------------------------------------------------------------------------------- geometry


def _ring_next(valid: torch.Tensor) -> torch.Tensor:
    """``(..., Q)`` index of each vertex's successor on its ring (valid vertices first, the last valid one wraps)."""
    Q = valid.shape[-1]
    n = valid.sum(-1, keepdim=True).clamp_min(1)
    idx = torch.arange(Q, device=valid.device)
    return torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx)).expand(valid.shape)


def _point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points ``p`` to segments ``a``-``b`` (broadcast, last dimension 2)."""
    d = b - a
    t = (((p - a) * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-18)).clamp(0.0, 1.0)
    return torch.linalg.norm(p - a - t[..., None] * d, dim=-1)


def _segments_cross(a, b, c, d) -> torch.Tensor:
    """Whether segments ``a``-``b`` and ``c``-``d`` meet (broadcast; collinear touching counts only through the
    distance test of the caller)."""
    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return (o1 * o2 <= 0) & (o3 * o4 <= 0) & ((o1 != 0) | (o2 != 0) | (o3 != 0) | (o4 != 0))


def box_polygon_distance(centre: torch.Tensor, heading: torch.Tensor, length: torch.Tensor, width: torch.Tensor,
                         poly: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Distance between the box of each scenario (``centre`` ``(B, 2)``, ``heading``, ``length``, ``width``
    ``(B,)``) and each of its polygons ``poly`` ``(B, C, Q, 2)`` (rings, valid vertices first; ``valid``
    ``(B, C, Q)``): 0 where they overlap, inf for an empty polygon.  ``(B, C)``."""
    box = box_corners(centre, heading, length, width)  # (B, 4, 2)
    bnext = box[:, [1, 2, 3, 0]]
    nxt = _ring_next(valid)
    pnext = poly.gather(2, nxt[..., None].expand(*nxt.shape, 2))
    inf = torch.tensor(float("inf"), dtype=poly.dtype, device=poly.device)
    # box corners against the polygon's edges: (B, C, 4, Q)
    d1 = _point_segment_distance(box[:, None, :, None], poly[:, :, None], pnext[:, :, None])
    d1 = torch.where(valid[:, :, None], d1, inf).flatten(2).amin(-1)
    # polygon vertices against the box's edges: (B, C, Q, 4)
    d2 = _point_segment_distance(poly[..., None, :], box[:, None, None], bnext[:, None, None])
    d2 = torch.where(valid[..., None], d2, inf).flatten(2).amin(-1)
    cross = _segments_cross(box[:, None, :, None], bnext[:, None, :, None], poly[:, :, None], pnext[:, :, None])
    cross = (cross & valid[:, :, None]).flatten(2).any(-1)
    # containment either way
    c, s = torch.cos(heading), torch.sin(heading)
    rel = poly - centre[:, None, None]
    lon = rel[..., 0] * c[:, None, None] + rel[..., 1] * s[:, None, None]
    lat = -rel[..., 0] * s[:, None, None] + rel[..., 1] * c[:, None, None]
    inside_box = ((lon.abs() <= 0.5 * length[:, None, None]) & (lat.abs() <= 0.5 * width[:, None, None]) & valid).any(-1)
    corner_inside = points_in_polygons(box[:, None], poly[:, :, None], valid[:, :, None])[:, :, 0].any(-1)  # (B, C)
    dist = torch.minimum(d1, d2)
    return torch.where(cross | inside_box | corner_inside, torch.zeros_like(dist), dist)


def path_extent(points: torch.Tensor, valid: torch.Tensor, window: torch.Tensor, window_start: torch.Tensor,
                half_width: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Arc-length extent ``(lo, hi)`` ``(B, C)`` along the path of the part of each outline ``points``
    ``(B, C, J, 2)`` (rings, ``valid`` first) within ``half_width`` ``(B,)`` of the path (lo = inf where none).
    ``window`` ``(B, W, 2)``: path points from progress ``window_start`` ``(B,)``."""
    B, C, J, _ = points.shape
    W = window.shape[1]
    line = window[:, None].expand(B, C, W, 2)
    arc, lat, _ = project_on_paths(points, line)  # (B, C, J)
    arc = arc + window_start[:, None, None]
    nxt = _ring_next(valid)
    s1, l1 = arc, lat
    s2, l2 = arc.gather(2, nxt), lat.gather(2, nxt)
    r = half_width[:, None, None]
    dl = l2 - l1
    flat = dl.abs() < 1e-12
    ta = torch.where(flat, torch.zeros_like(dl), (-r - l1) / torch.where(flat, torch.ones_like(dl), dl))
    tb = torch.where(flat, torch.ones_like(dl), (r - l1) / torch.where(flat, torch.ones_like(dl), dl))
    t_lo = torch.minimum(ta, tb).clamp_min(0.0)
    t_hi = torch.maximum(ta, tb).clamp_max(1.0)
    ok = valid & torch.isfinite(l1) & torch.isfinite(l2) & (t_lo <= t_hi) & (~flat | (l1.abs() <= r))
    sa, sb = s1 + t_lo * (s2 - s1), s1 + t_hi * (s2 - s1)
    inf = torch.tensor(float("inf"), dtype=arc.dtype, device=arc.device)
    lo = torch.where(ok, torch.minimum(sa, sb), inf).amin(-1)
    hi = torch.where(ok, torch.maximum(sa, sb), -inf).amax(-1)
    return lo, hi


def box_box_distance(a_xy: torch.Tensor, a_h: torch.Tensor, a_len: torch.Tensor, a_wid: torch.Tensor, o_xy: torch.Tensor,
                     o_h: torch.Tensor, o_len: torch.Tensor, o_wid: torch.Tensor) -> torch.Tensor:
    """Distance between the box of each scenario (centre ``(B, 2)``, heading, length, width ``(B,)``) and each of
    its boxes ``(B, C)``: 0 where they overlap (separating axes), else the nearest corner of either to the other
    (for disjoint convex polygons the distance is reached at a vertex of one of them).  ``(B, C)``."""
    ac = box_corners(a_xy, a_h, a_len, a_wid)[:, None]  # (B, 1, 4, 2)
    oc = box_corners(o_xy, o_h, o_len, o_wid)  # (B, C, 4, 2)
    c, s = torch.cos(o_h)[..., None], torch.sin(o_h)[..., None]
    r = ac - o_xy[:, :, None]
    ax, ay = r[..., 0] * c + r[..., 1] * s, -r[..., 0] * s + r[..., 1] * c  # the ego's corners, each box's frame
    ca, sa = torch.cos(a_h)[:, None, None], torch.sin(a_h)[:, None, None]
    q = oc - a_xy[:, None, None]
    bx, by = q[..., 0] * ca + q[..., 1] * sa, -q[..., 0] * sa + q[..., 1] * ca  # the boxes' corners, the ego's frame
    ohl, ohw = (0.5 * o_len)[..., None], (0.5 * o_wid)[..., None]
    ahl, ahw = (0.5 * a_len)[:, None, None], (0.5 * a_wid)[:, None, None]
    separated = ((ax.amin(-1, keepdim=True) > ohl) | (ax.amax(-1, keepdim=True) < -ohl) | (ay.amin(-1, keepdim=True) > ohw)
                 | (ay.amax(-1, keepdim=True) < -ohw) | (bx.amin(-1, keepdim=True) > ahl) | (bx.amax(-1, keepdim=True) < -ahl)
                 | (by.amin(-1, keepdim=True) > ahw) | (by.amax(-1, keepdim=True) < -ahw))[..., 0]
    d1 = torch.hypot((ax.abs() - ohl).clamp_min(0.0), (ay.abs() - ohw).clamp_min(0.0)).amin(-1)
    d2 = torch.hypot((bx.abs() - ahl).clamp_min(0.0), (by.abs() - ahw).clamp_min(0.0)).amin(-1)
    return torch.where(separated, torch.minimum(d1, d2), torch.zeros_like(d1))


def _compact(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``(B, C)`` of the True entries of ``mask`` ``(B, A)`` first (in order) and their validity,
    C the most of any row (at least 1)."""
    C = max(int(mask.sum(1).max()) if mask.numel() else 0, 1)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :C]
    if order.shape[1] < C:  # A == 0
        order = torch.zeros(mask.shape[0], C, dtype=torch.long, device=mask.device)
        return order, torch.zeros(mask.shape[0], C, dtype=torch.bool, device=mask.device)
    return order, mask.gather(1, order)


def _red_connectors(obs: Observation, route: Route, s: torch.Tensor, r: torch.Tensor):
    """The RED connectors among the route's candidate lanes: ``(lo, hi, poly, ok, poly_valid)``, their extent
    along the path within half a width ``r`` ``(B,)`` of it (:func:`path_extent`, in the path frame from
    ``WINDOW_BACK`` behind the progress ``s`` ``(B,)``), their polygons ``(B, C, Q, 2)`` (float64), or ``None``
    where no scenario has one."""
    red = route.candidate & obs.batch.lane_is_connector & (obs.traffic_light == int(TrafficLightState.RED))
    if not bool(red.any()):
        return None
    f64 = dict(dtype=torch.float64, device=s.device)
    B = s.shape[0]
    bi = torch.arange(B, device=s.device)
    wstart = torch.minimum((s - WINDOW_BACK).clamp_min(0.0), route.end)
    W = int(round((WINDOW_BACK + RED_AHEAD) / WINDOW_SPACING)) + 1
    warc = torch.minimum(wstart[:, None] + torch.arange(W, **f64) * WINDOW_SPACING, route.end[:, None])
    rwindow, _ = path_pose(route, warc)
    ridx, rok = _compact(red)
    poly = obs.batch.lane_polygon[bi[:, None], ridx].to(**f64)  # (B, C2, Q, 2)
    pvalid = obs.batch.lane_polygon_valid[bi[:, None], ridx] & rok[..., None]
    r_lo, r_hi = path_extent(poly, pvalid, rwindow, wstart, r)
    return r_lo, r_hi, poly, rok, pvalid


# ------------------------------------------------------------------------------------------------- the planner


class IDMPlanner(TrajectoryPlanner):
    """nuPlan's IDM planner; parameters from ``planners.yaml`` (``idm`` for the car, ``idm-truck`` for the truck),
    or ``params`` for both."""

    name = "idm"

    def __init__(self, params: IDMPlannerParams | None = None, horizon: int = MIN_HORIZON, overrides: dict | None = None):
        if horizon < MIN_HORIZON:
            raise ValueError(f"horizon must be at least {MIN_HORIZON} poses ({MIN_HORIZON * DT:g} s), got {horizon}")
        self.horizon = horizon
        self._params = params
        self._overrides = overrides
        self.route: Route | None = None
        self._anchor = None
        self._batch = None
        self.record: list | None = None
        """Set to a list to record every IDM step's leader (gap, speed, box slot or -1, free road) there."""

    def params_for(self, vehicle: str) -> IDMPlannerParams:
        if self._params is not None:
            return self._params
        return planner_params("idm" if vehicle == "car" else "idm-truck", self._overrides)

    def reset(self, batch: ScenarioBatch) -> None:
        self.route, self._anchor, self._batch = None, None, batch

    def anchor(self, obs: Observation) -> torch.Tensor:
        """The plan's first state: the ego centre projected on the path, with the path's heading."""
        if self._anchor is None:
            return super().anchor(obs)
        return self._anchor.to(obs.ego_xy.dtype)

    def plan(self, obs: Observation) -> torch.Tensor:
        p = self.params_for(obs.vehicle)
        f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
        if self.route is None or self._batch is not obs.batch:
            self._batch = obs.batch
            self.route = build_route(obs.batch, obs.ego_xy.to(**f64), obs.ego_heading.to(**f64), obs.ego_size.to(**f64),
                                     torch.linalg.norm(obs.ego_vel.to(**f64), dim=-1), p.target_velocity)
        route = self.route
        if _kernels.takes("idm_planner", obs.ego_xy, obs.ego_heading, obs.ego_vel, obs.ego_size, obs.rear_axle_to_center,
                          obs.agent_xy, obs.agent_heading, obs.agent_vel, obs.agent_size, when=self.record is None
                          and _idm_kernel.fits(obs)):
            step = _idm_kernel.Step(route, obs, p, self.horizon, DT, WINDOW_BACK, WINDOW_SPACING, BOX_WINDOW, BOX_AHEAD)
            s = step.progress()
            _, self._anchor, poses = step.plan(_red_connectors(obs, route, s, 0.5 * obs.ego_size[:, 1].to(**f64)))
            return poses
        return self._plan_torch(obs, p, route)

    def _plan_torch(self, obs: Observation, p: IDMPlannerParams, route: Route) -> torch.Tensor:
        """:meth:`plan` in torch (the reference of the C kernel, and where :attr:`record` is set)."""
        f64 = dict(dtype=torch.float64, device=obs.ego_xy.device)
        ego_xy, ego_h = obs.ego_xy.to(**f64), obs.ego_heading.to(**f64)
        ego_vel = obs.ego_vel.to(**f64)
        size = obs.ego_size.to(**f64)
        length, width = size[:, 0], size[:, 1]
        u = torch.stack([torch.cos(ego_h), torch.sin(ego_h)], -1)
        v_ego = (ego_vel * u).sum(-1)  # centre velocity along the heading (the devkit's center_velocity_2d.x)
        B = ego_xy.shape[0]

        # progress now: the centre projected on the full polyline
        s = project_on_paths(ego_xy[:, None, None], route.line[:, None])[0][:, 0, 0]
        v = v_ego
        v0 = route.v0
        horizon_len = v0 * p.planned_trajectory_samples * p.planned_trajectory_sample_interval
        r = 0.5 * width

        # path points every WINDOW_SPACING near the ego: the boxes' coarse filter
        wstart = torch.minimum((s - WINDOW_BACK).clamp_min(0.0), route.end)
        window, _ = path_pose(route, wstart[:, None] + torch.arange(BOX_WINDOW, **f64) * WINDOW_SPACING)

        # obstacles: boxes within the radius, then near the path (staged: each stage keeps fewer)
        a_xy = obs.agent_xy.to(**f64)
        dyn = torch.zeros_like(obs.agent_valid)
        for t in AGENT_TYPES:
            dyn |= obs.agent_type == int(t)
        near = obs.agent_valid & (obs.agent_type >= 0) & (torch.linalg.norm(a_xy - ego_xy[:, None], dim=-1) < p.occupancy_map_radius)
        idx, ok = _compact(near)
        take = lambda x, i: x.gather(1, i) if x.shape[1] else torch.zeros(B, i.shape[1], dtype=x.dtype, device=x.device)  # noqa: E731
        o_xy = torch.stack([take(a_xy[..., 0], idx), take(a_xy[..., 1], idx)], -1)
        o_len = take(obs.agent_size[..., 0].to(**f64), idx)
        o_wid = take(obs.agent_size[..., 1].to(**f64), idx)
        o_rad = 0.5 * torch.hypot(o_len, o_wid)
        # coarse: within half the ego's width (+ the object's radius, + the points' spacing) of the path near the
        # ego, or able to touch its footprint now
        reach = torch.cdist(o_xy, window).amin(-1)
        close = (reach <= r[:, None] + o_rad + WINDOW_SPACING) | (
            torch.linalg.norm(o_xy - ego_xy[:, None], dim=-1) <= 0.5 * torch.hypot(length, width)[:, None] + o_rad)
        i2, ok2 = _compact(ok & close)
        idx, ok = idx.gather(1, i2), ok2
        o_xy = torch.stack([take(a_xy[..., 0], idx), take(a_xy[..., 1], idx)], -1)
        o_h = take(obs.agent_heading.to(**f64), idx)
        o_len = take(obs.agent_size[..., 0].to(**f64), idx)
        o_wid = take(obs.agent_size[..., 1].to(**f64), idx)
        o_speed = torch.where(take(dyn, idx), take(torch.linalg.norm(obs.agent_vel.to(**f64), dim=-1), idx), torch.zeros_like(o_h))
        # every path piece near the ego against every box, once: pieces j0 .. j1 - 1 of each scenario (the
        # BOX_AHEAD m from its progress), padded to the batch's most
        M = route.s.shape[1]
        j0 = (torch.searchsorted(route.s, torch.minimum(s.clamp_min(0.0), route.end)[:, None].contiguous(), right=True)[:, 0] - 1).clamp(0, M - 2)
        j1 = (torch.searchsorted(route.s, (s + BOX_AHEAD)[:, None].contiguous(), right=True)[:, 0]).clamp(max=M - 1)
        n_pieces = (j1 - j0).clamp_min(1)
        J = max(int(n_pieces.max()) if B else 1, 1)
        jw = (j0[:, None] + torch.arange(J, device=j0.device)).clamp_max(M - 2)  # (B, J)
        pa = route.xy.gather(1, jw[..., None].expand(B, J, 2))
        pb = route.xy.gather(1, (jw + 1)[..., None].expand(B, J, 2))
        d_piece = box_segment_distance(o_xy, o_h, o_len, o_wid, pa, pb)  # (B, C, J)
        own = torch.arange(J, device=j0.device) < n_pieces[:, None]
        d_piece = torch.where(ok[..., None] & own[:, None], d_piece, torch.full_like(d_piece, float("inf")))

        red = _red_connectors(obs, route, s, r)
        has_red = red is not None
        if has_red:
            r_lo, r_hi, poly, rok, pvalid = red

        # 16 IDM steps on frozen obstacles
        sp, n_steps = p.planned_trajectory_sample_interval, p.planned_trajectory_samples
        sqrt_ab = 2.0 * math.sqrt(p.accel_max * p.decel_max)
        inf = torch.tensor(float("inf"), **f64)
        prog = [s]
        cur_xy, cur_h = ego_xy, ego_h  # the first step's footprint: the ego's own; later ones on the path
        pose_xy, _ = path_pose(route, torch.stack([s, s + horizon_len], 1))  # the trimmed path's ends
        for i in range(n_steps):
            sab = torch.minimum(torch.stack([s, s + horizon_len], 1).clamp_min(0.0), route.end[:, None])  # (B, 2)
            lo, hi = sab[:, 0] - r, sab[:, 1] + r
            d_box = box_box_distance(cur_xy, cur_h, length, width, o_xy, o_h, o_len, o_wid)
            # the trimmed path: the pieces strictly inside, the cut first and last pieces
            jab = (torch.searchsorted(route.s, sab.contiguous(), right=True) - 1).clamp(0, M - 2)
            ja, jb = jab[:, 0], jab[:, 1]
            inside = (jw > ja[:, None]) & (jw < jb[:, None])
            d_path = torch.where(inside[:, None], d_piece, inf).amin(-1)
            xa, xb = pose_xy[:, 0], pose_xy[:, 1]
            vab = route.xy.gather(1, torch.stack([ja + 1, jb], 1)[..., None].expand(B, 2, 2))
            same = (ja == jb)[:, None, None]
            cut = torch.where(same, torch.stack([xb, xa], 1), vab)  # (B, 2, 2): the first piece's end, the last's start
            ends = box_segment_distance(o_xy, o_h, o_len, o_wid, torch.stack([xa, cut[:, 1]], 1), torch.stack([cut[:, 0], xb], 1))
            d_path = torch.minimum(d_path, ends.amin(-1))
            hit = ok & ((d_path <= r[:, None]) | (d_box == 0))
            d = torch.where(hit, d_box, inf)
            best = d.argmin(-1, keepdim=True)
            gap = d.gather(1, best)[:, 0]
            vl = (o_speed * torch.cos(o_h - cur_h[:, None])).gather(1, best)[:, 0]
            if has_red:
                d_red = box_polygon_distance(cur_xy, cur_h, length, width, poly, pvalid)
                rhit = rok & (((r_lo <= hi[:, None]) & (r_hi >= lo[:, None])) | (d_red == 0))
                dr = torch.where(rhit, d_red, inf).amin(-1)
                use = dr < gap
                gap = torch.where(use, dr, gap)
                vl = torch.where(use, torch.zeros_like(vl), vl)
            free = ~torch.isfinite(gap)
            gap = torch.where(free, route.end - s, gap)
            vl = torch.where(free, torch.zeros_like(vl), vl)
            l_rear = torch.where(free, 0.5 * length, torch.zeros_like(gap))
            s_star = p.min_gap_to_lead_agent + v * p.headway_time + v * (v - vl) / sqrt_ab
            s_alpha = torch.clamp_min(gap - l_rear, p.min_gap_to_lead_agent)
            acc = p.accel_max * (1.0 - (v / v0) ** p.exponent - (s_star / s_alpha) ** 2)
            acc = acc.clamp(-p.decel_max, p.accel_max)
            if self.record is not None:
                self.record.append({"step": obs.step, "i": i, "gap": gap.clone(), "v_lead": vl.clone(), "free": free.clone(),
                                    "box": torch.where(hit.any(-1) & ~free, idx.gather(1, best)[:, 0], -1),
                                    "d": d.clone(), "idx": idx, "v": v.clone(), "s": s.clone()})
            s = s + sp * v
            v = torch.clamp_min(v + sp * acc, 0.0)
            prog.append(s)
            if i + 1 < n_steps:
                pose_xy, pose_h = path_pose(route, torch.stack([s, s + horizon_len], 1))
                cur_xy, cur_h = pose_xy[:, 0], pose_h[:, 0]
        knots_xy, knots_h = path_pose(route, torch.stack(prog, 1))  # (B, 17, 2), (B, 17) unwrapped along the path
        self._anchor = torch.cat([knots_xy[:, 0], wrap_angle(knots_h[:, :1])], -1)
        return self._interpolate(obs, knots_xy, knots_h, sp).to(obs.ego_xy.dtype)

    def _interpolate(self, obs: Observation, xy: torch.Tensor, h: torch.Tensor, interval: float) -> torch.Tensor:
        """Poses ``(B, H, 3)`` at ``t + 0.1 (j + 1)`` from centre knots every ``interval`` s: linear in the rear
        axle's position and in the heading, as the devkit's ``InterpolatedTrajectory``."""
        d = obs.rear_axle_to_center.to(xy.dtype)[:, None, None]
        u = lambda a: torch.stack([torch.cos(a), torch.sin(a)], -1)  # noqa: E731
        rear = xy - d * u(h)
        K = xy.shape[1]
        t = torch.arange(1, self.horizon + 1, dtype=xy.dtype, device=xy.device) * DT / interval  # in knot units
        t = t.clamp_max(K - 1)
        i = t.floor().long().clamp_max(K - 2)
        w = (t - i)[None, :]
        r = rear[:, i] + w[..., None] * (rear[:, i + 1] - rear[:, i])
        hh = h[:, i] + w * (h[:, i + 1] - h[:, i])
        c = r + d * u(hh)
        return torch.cat([c, wrap_angle(hh)[..., None]], -1)

