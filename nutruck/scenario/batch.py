"""Batching: B scenarios -> one :class:`ScenarioBatch` of padded torch tensors with validity masks.

All positions are relative to ``origin`` (per scenario, float64 on the host: the ego centre at the first
simulated step), so that float32 tensors keep centimetre precision in UTM-sized frames.  Shapes use
B scenarios, T time steps (padded to the longest scenario), A tracks, L lanes, P points per polyline,
G polygons, Q points per polygon.  Every padded entry is zero and masked invalid.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from dataclasses import dataclass, fields

import numpy as np
import shapely
import torch
from shapely import STRtree

from .. import _kernels
from .common import extend_route, reach_distance
from .schema import CARPARK, Area, MapData, Scenario, TrafficLightState


def of_types(types: torch.Tensor, group) -> torch.Tensor:
    """Bool, the shape of ``types`` (the batch's ``agent_type``, :class:`~.schema.ObjectType` values, -1 for
    padding): each entry is one of the types in ``group`` (e.g. :data:`~.schema.AGENT_TYPES`)."""
    out = torch.zeros_like(types, dtype=torch.bool)
    for t in group:
        out |= types == int(t)
    return out


@dataclass
class ScenarioBatch:
    ids: list[str]
    origin: np.ndarray
    """``(B, 2)`` float64 map-frame origin subtracted from every position."""
    num_steps: torch.Tensor
    """``(B,)`` long: the scenario's own number of steps."""
    sim_start: torch.Tensor
    """``(B,)`` long: index of the first simulated step."""
    sim_steps: torch.Tensor
    """``(B,)`` long: number of planner steps in the closed-loop window."""
    # ego, (B, T)
    ego_xy: torch.Tensor  # (B, T, 2)
    ego_heading: torch.Tensor  # (B, T)
    ego_vel: torch.Tensor  # (B, T, 2) map frame
    ego_valid: torch.Tensor  # (B, T) bool
    ego_size: torch.Tensor  # (B, 3) length, width, height of the recorded ego
    # tracks, (B, A, T)
    agent_xy: torch.Tensor  # (B, A, T, 2)
    agent_heading: torch.Tensor  # (B, A, T)
    agent_vel: torch.Tensor  # (B, A, T, 2)
    agent_size: torch.Tensor  # (B, A, T, 3)
    agent_type: torch.Tensor  # (B, A) long ObjectType, -1 for padding
    agent_valid: torch.Tensor  # (B, A, T) bool
    # lanes, (B, L, P)
    lane_centerline: torch.Tensor  # (B, L, P, 2)
    lane_left: torch.Tensor  # (B, L, P, 2)
    lane_right: torch.Tensor  # (B, L, P, 2)
    lane_point_valid: torch.Tensor  # (B, L, P) bool
    lane_valid: torch.Tensor  # (B, L) bool
    lane_speed_limit: torch.Tensor  # (B, L) m/s
    lane_speed_limit_is_default: torch.Tensor  # (B, L) bool
    lane_is_connector: torch.Tensor  # (B, L) bool
    lane_on_route: torch.Tensor  # (B, L) bool
    lane_successors: torch.Tensor  # (B, L, S) long lane index, -1 padding
    # polygons, (B, G, Q)
    drivable_polygons: torch.Tensor  # (B, G, Q, 2)
    drivable_point_valid: torch.Tensor  # (B, G, Q) bool
    # traffic lights: per lane (connector) and step, TrafficLightState (UNKNOWN where none)
    lane_traffic_light: torch.Tensor  # (B, T, L) int8
    goal: torch.Tensor  # (B, 3); NaN where the scenario has none
    lane_ids: list[list[str]]
    # added for the metrics (nuPlan's roadblocks and intersections)
    lane_roadblock: torch.Tensor | None = None
    """``(B, L)`` long: index of the lane's roadblock (lane group) within its scenario; a lane without a
    roadblock id is a roadblock of its own; the lanes and the connectors of one roadblock id are two
    roadblocks, as in nuPlan (docs/parity.md); -1 for padding."""
    intersection_polygons: torch.Tensor | None = None
    """``(B, G, Q, 2)`` the map's intersection areas."""
    intersection_point_valid: torch.Tensor | None = None
    """``(B, G, Q)`` bool."""
    lane_bounds: torch.Tensor | None = None
    """``(B, L, 4)`` xmin, ymin, xmax, ymax over both boundaries and the polygon of each lane (empty box for
    padding)."""
    lane_polygon: torch.Tensor | None = None
    """``(B, L, Q, 2)`` the map's own lane area (``Lane.polygon``, what nuPlan's point-in-lane tests use),
    open rings fitted by :func:`fit_polyline`; the valid vertices come first."""
    lane_polygon_valid: torch.Tensor | None = None
    """``(B, L, Q)`` bool."""
    drivable_bounds: torch.Tensor | None = None
    drivable_is_carpark: torch.Tensor | None = None
    """``(B, G)`` bool: the drivable polygon is a car park (``Area.kind == CARPARK``; PDM-Closed's drivable map is
    the lane polygons and these)."""
    intersection_bounds: torch.Tensor | None = None
    """``(B, G, 4)`` bounds of the intersection polygons."""
    stop_polygons: torch.Tensor | None = None
    """``(B, S, Q, 2)`` the map's stop lines (``MapData.stop_lines``: nuPlan's stop polygons), rings as the areas'."""
    stop_point_valid: torch.Tensor | None = None
    """``(B, S, Q)`` bool."""
    """``(B, G, 4)`` bounds of the drivable polygons."""
    # added for the engine (placing the simulated ego on the recorded pose)
    ego_rear_axle_to_center: torch.Tensor | None = None
    """``(B,)`` distance from the recorded ego's rear axle forward to its box centre (m)."""
    # added for the route-following planners (nuPlan's IDM planner searches its lanes over these)
    route_roadblocks: torch.Tensor | None = None
    """``(B, R)`` long: the route's roadblocks in order (``Route.roadblock_ids``), as ``lane_roadblock`` indices;
    ids not on the (cropped) map are left out; -1 for padding."""
    crosswalk_polygons: torch.Tensor | None = None
    """``(B, C, Q, 2)`` the map's crosswalks (``MapData.crosswalks``), rings as the areas'."""
    crosswalk_point_valid: torch.Tensor | None = None
    """``(B, C, Q)`` bool."""
    lane_neighbors: torch.Tensor | None = None
    """``(B, L, 2)`` long: the lane's first left and first right neighbour (``Lane.left_neighbors[0]``,
    ``right_neighbors[0]``) as lane indices, -1 where none is on the (cropped) map."""
    lane_centerline_source: list[list[np.ndarray]] | None = None
    """``[B][L] (n, 2)`` float64 the lane centrelines as the map holds them (every vertex, before
    :func:`fit_polyline`), in the batch's frame: nuPlan's IDM planner follows the map's own vertices (its headings
    are the directions between them)."""

    @property
    def batch_size(self) -> int:
        return len(self.ids)

    def to(self, device: torch.device | str) -> "ScenarioBatch":
        kw = {f.name: (getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name)) for f in fields(self)}
        return ScenarioBatch(**kw)


LINE_TOLERANCE = 1e-6
"""m: :func:`fit_polyline` keeps a lane centreline (and so its boundaries) to within this of its own vertices.
The progress metrics measure along the centrelines: at 1 mm their totals differed from the devkit's by up to
2.0e-3 m (EPAR 1.3e-5, docs/parity.md); at 1 um by under 1e-6 m, for about 3 % more metrics time on the
shipped scenes (a fifth more valid centreline vertices)."""

RING_TOLERANCE = 1e-3
"""m: the same for rings (lane polygons, drivable and intersection areas): what lies within 1 mm of an area's
edge changes no metric on the parity scenes (at 1 cm one drivable-area flag moved), and 1 um would add a tenth
more lane-polygon vertices to every point-in-lane test."""


def fit_polyline(line: np.ndarray, budget: int, tolerance: float | None = None, ring: bool = False) -> np.ndarray:
    """``line`` ``(N, 2)`` with at most ``budget`` of its own vertices, keeping its shape.

    Douglas-Peucker simplification drops the vertices that lie within ``tolerance`` (default
    :data:`LINE_TOLERANCE`, or :data:`RING_TOLERANCE` for a ring) of the simplified line (collinear ones, and
    the dense sampling of gentle curves); the endpoints of a polyline are kept, and a ``ring`` (closed or
    open input, returned open) is simplified as a closed ring.  While more than ``budget`` vertices remain,
    the tolerance doubles: the vertices dropped are always those that matter least, so corners survive (an
    arc-length resampling to a fixed count cuts them).  The result is a subset of the input's vertices, in
    order.
    """
    if tolerance is None:
        tolerance = RING_TOLERANCE if ring else LINE_TOLERANCE
    line = np.asarray(line, dtype=np.float64)
    if len(line) <= 2 or (ring and len(line) <= 3):
        return line
    geom = shapely.LinearRing(line) if ring else shapely.LineString(line)
    tol = tolerance
    for _ in range(64):
        out = shapely.simplify(geom, tol, preserve_topology=ring)
        pts = np.asarray(out.coords)[:-1] if ring else np.asarray(out.coords)
        if len(pts) <= budget and (len(pts) >= 3 or not ring):
            return pts
        if len(pts) < 3:  # a degenerate ring: keep it as it came
            return line[:budget]
        tol *= 2.0
    raise ValueError(f"fit_polyline: cannot bring a line of {len(line)} points under {budget} points")


def _pad_polylines(lines: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Pad ragged ``[B][L] (N, 2)`` polylines to ``(B, Lmax, P, 2)`` (P: the longest) and their validity."""
    B = len(lines)
    L = max((len(x) for x in lines), default=0)
    P = max((len(p) for x in lines for p in x), default=0)
    out = np.zeros((B, L, max(P, 1), 2))
    valid = np.zeros((B, L, max(P, 1)), bool)
    for b, group in enumerate(lines):
        for i, p in enumerate(group):
            out[b, i, : len(p)] = p
            valid[b, i, : len(p)] = True
    return out, valid


def _fit_all(lines: list[list[np.ndarray]], budget: int, ring: bool = False) -> list[list[np.ndarray]]:
    return [[fit_polyline(p, budget, ring=ring) for p in x] for x in lines]


def _at_fractions(line: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Points of ``line`` ``(N, 2)`` at the arc-length fractions ``frac`` ``(M,)`` of its length."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(line[:1], len(frac), axis=0)
    t = frac * s[-1]
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], axis=1)


def _like_centerline(line: np.ndarray, centerline: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """A lane boundary ``line`` sampled at the arc-length fractions where the vertices ``fitted`` (from
    :func:`fit_polyline`) lie along the full ``centerline``: one boundary point per centreline point."""
    if len(fitted) == len(centerline) == len(line):
        return line
    full = shapely.LineString(centerline)
    if full.length <= 0:
        return _at_fractions(line, np.linspace(0.0, 1.0, len(fitted)))
    frac = np.asarray(shapely.line_locate_point(full, shapely.points(fitted))) / full.length
    frac[0], frac[-1] = 0.0, 1.0
    return _at_fractions(line, np.maximum.accumulate(np.clip(frac, 0.0, 1.0)))


CROP_RADIUS = 100.0
"""Default map crop (m) around the expert's path in the simulated window: see :func:`crop_map`."""

REACH_MARGIN_M = 5.0
"""m: around every lane the ego can reach, :func:`crop_map` keeps the lanes whose centreline comes this close
(the oncoming lane beside it, 3-4 m away; neighbours in the same direction are reachable themselves) and the
areas that do (the road under and beside it).  Every lane and area piece more costs the metrics time: at 10 m
they took about 8 % longer on the shipped scenes than at 5 m."""


def reachable_lanes(s: Scenario, distance: float, tree: STRtree | None = None) -> set[str]:
    """The lanes an ego starting at the expert's first simulated pose reaches within ``distance`` metres along
    the lane graph: from the lanes whose centreline passes within ``REACH_MARGIN_M`` of the start (their part
    behind the start does not count), on through successors (a lane is reached when its start is) and
    sideways to neighbours at no cost.  ``tree``: an STRtree of the centrelines in map order, if at hand."""
    i = s.sim_start_index
    lanes = s.map.lanes
    if not s.ego.valid[i] or not lanes:
        return set()
    ids = list(lanes)
    tree = tree or STRtree([shapely.LineString(l.centerline) for l in lanes.values()])
    start = shapely.Point(s.ego.x[i], s.ego.y[i])
    dist = {ids[j]: -float(tree.geometries[j].project(start))
            for j in tree.query(start, predicate="dwithin", distance=REACH_MARGIN_M).tolist()}
    frontier = sorted((d, k) for k, d in dist.items())
    while frontier:
        d, k = heapq.heappop(frontier)
        if d > dist[k]:
            continue
        lane = lanes[k]
        length = float(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1).sum())
        steps = [(q, d + length) for q in lane.successors] + [(q, d) for q in lane.left_neighbors + lane.right_neighbors]
        for q, dq in steps:
            if q in lanes and dq <= distance and dq < dist.get(q, np.inf):
                dist[q] = dq
                heapq.heappush(frontier, (dq, q))
    return set(dist)


def crop_map(s: Scenario, radius: float = CROP_RADIUS, reach: float | None = None) -> MapData:
    """The part of ``s.map`` that the ego can reach in the simulated window: everything within ``radius`` of
    the recorded ego path over the window, and everything within :data:`REACH_MARGIN_M` of the lanes an ego
    reaches from the expert's start along the lane graph within ``reach`` metres (:func:`reachable_lanes`;
    default :func:`~nutruck.scenario.common.reach_distance` of the window: 450 m in 15 s), so that an ego
    that drives on past a slow or stopped expert still finds the road under it.

    Lanes that come into that zone are kept whole (and every route lane); drivable areas and intersections
    that do are clipped to the zone's bounding box.  Batches pad every scenario to the largest map, so
    cropping keeps a city-sized map from slowing every other scenario's map queries.  An ego farther than
    ``radius`` from the expert's path and than 5 m from every lane it could have driven to has left the road.
    """
    w = slice(s.sim_start_index, s.sim_start_index + s.sim_num_steps + 1)
    ok = s.ego.valid[w]
    pts = np.stack([s.ego.x[w][ok], s.ego.y[w][ok]], 1)
    if len(pts) == 0:
        return s.map
    path = shapely.LineString(pts) if len(pts) > 1 else shapely.Point(pts[0])
    zone = path.buffer(radius, quad_segs=4)
    near = shapely.box(*zone.bounds)
    lo, hi = np.array(zone.bounds[:2]), np.array(zone.bounds[2:])
    lanes = list(s.map.lanes.values())
    hit: set[int] = set()
    ahead = None
    if lanes:
        tree = STRtree([shapely.LineString(l.centerline) for l in lanes])
        hit = set(tree.query(zone, predicate="intersects").tolist())
        index = {l.id: j for j, l in enumerate(lanes)}
        reached = [index[k] for k in reachable_lanes(s, reach_distance(s.sim_num_steps) if reach is None else reach, tree)]
        if reached:
            ahead = tree.geometries[sorted(reached)]
            hit |= set(tree.query(ahead, predicate="dwithin", distance=REACH_MARGIN_M)[1].tolist())
            b = shapely.bounds(ahead)
            lo = np.minimum(lo, b[:, :2].min(0) - REACH_MARGIN_M)
            hi = np.maximum(hi, b[:, 2:].max(0) + REACH_MARGIN_M)
    box = shapely.box(*lo, *hi)
    route = set(s.route.lane_ids)
    kept = {l.id: l for i, l in enumerate(lanes) if i in hit or l.id in route}

    def clip(areas: list[Area]) -> list[Area]:
        """The areas that reach the expert's zone's box or come within the margin of a reachable lane, clipped to
        the box of both."""
        polys = []
        for a in areas:
            if len(a.polygon) < 3:
                continue
            poly = shapely.Polygon(a.polygon)
            polys.append((a, poly if poly.is_valid else poly.buffer(0)))
        wanted = {i for i, (_, p) in enumerate(polys) if p.intersects(near)}
        if ahead is not None and polys:
            wanted |= set(STRtree([p for _, p in polys]).query(ahead, predicate="dwithin", distance=REACH_MARGIN_M)[1].tolist())
        out = []
        for i, (a, poly) in enumerate(polys):
            if i not in wanted:
                continue
            if box.contains(poly):
                out.append(a)
                continue
            part = poly.intersection(box)
            for k, g in enumerate(getattr(part, "geoms", [part])):
                if isinstance(g, shapely.Polygon) and g.area > 0:
                    out.append(Area(f"{a.id}#{k}", np.asarray(g.exterior.coords)[:-1], a.kind))
        return out

    return dataclasses.replace(s.map, lanes=kept, drivable_areas=clip(s.map.drivable_areas), intersections=clip(s.map.intersections))


def collate(scenarios: list[Scenario], dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu", max_points: int = 128,
            crop_radius: float | None = CROP_RADIUS) -> ScenarioBatch:
    """Pad and stack scenarios.  Every lane centreline is reduced by :func:`fit_polyline` to at most
    ``max_points`` of its own vertices (only the vertices within ``LINE_TOLERANCE`` of the simplified
    line go, unless the budget forces a larger tolerance), its boundaries are sampled at the same
    arc-length fractions; lane polygons and drivable and intersection rings likewise, to at most
    ``4 * max_points``.  Maps are cropped to where the ego can get: ``crop_radius`` around the expert path
    and a margin around the lanes reachable in the window (:func:`crop_map`; None keeps the whole map)."""
    if crop_radius is not None:
        scenarios = [s.replace(map=crop_map(s, crop_radius)) for s in scenarios]
    B = len(scenarios)
    T = max(s.num_steps for s in scenarios)
    A = max((s.tracks.num_tracks for s in scenarios), default=0)
    origin = np.stack([[s.ego.x[s.sim_start_index], s.ego.y[s.sim_start_index]] for s in scenarios]).astype(np.float64)

    def f(a):
        return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

    ego_xy = np.zeros((B, T, 2))
    ego_h = np.zeros((B, T))
    ego_v = np.zeros((B, T, 2))
    ego_valid = np.zeros((B, T), bool)
    ag_xy = np.zeros((B, A, T, 2))
    ag_h = np.zeros((B, A, T))
    ag_v = np.zeros((B, A, T, 2))
    ag_size = np.zeros((B, A, T, 3))
    ag_type = np.full((B, A), -1, np.int64)
    ag_valid = np.zeros((B, A, T), bool)
    goal = np.full((B, 3), np.nan)
    for b, s in enumerate(scenarios):
        n = s.num_steps
        e = s.ego
        ego_xy[b, :n] = np.stack([e.x, e.y], -1) - origin[b]
        ego_h[b, :n], ego_v[b, :n, 0], ego_v[b, :n, 1], ego_valid[b, :n] = e.heading, e.vx, e.vy, e.valid
        k = s.tracks.num_tracks
        tr = s.tracks
        ag_xy[b, :k, :n] = np.stack([tr.x, tr.y], -1) - origin[b]
        ag_h[b, :k, :n] = tr.heading
        ag_v[b, :k, :n] = np.stack([tr.vx, tr.vy], -1)
        ag_size[b, :k, :n] = np.stack([tr.length, tr.width, tr.height], -1)
        ag_type[b, :k] = tr.types
        ag_valid[b, :k, :n] = tr.valid
        if s.goal is not None:
            goal[b] = [s.goal[0] - origin[b, 0], s.goal[1] - origin[b, 1], s.goal[2]]
    ag_xy[~ag_valid] = 0.0
    ego_xy[~ego_valid] = 0.0

    lane_lists = [list(s.map.lanes.values()) for s in scenarios]
    L = max((len(x) for x in lane_lists), default=0)
    centre = [[l.centerline - origin[b] for l in x] for b, x in enumerate(lane_lists)]
    fitted = _fit_all(centre, max_points)
    cl, pv = _pad_polylines(fitted)
    # the boundaries get one point per fitted centreline point, so that lane_point_valid holds for all three
    def boundary(side: str) -> list[list[np.ndarray]]:
        return [[_like_centerline(getattr(l, side) - origin[b], c, q) for l, c, q in zip(x, centre[b], fitted[b])]
                for b, x in enumerate(lane_lists)]
    lb, _ = _pad_polylines(boundary("left_boundary"))
    rb, _ = _pad_polylines(boundary("right_boundary"))
    lp, lpv = _pad_polylines(_fit_all([[l.polygon - origin[b] for l in x] for b, x in enumerate(lane_lists)], 4 * max_points, ring=True))
    lane_valid = np.zeros((B, L), bool)
    speed = np.zeros((B, L))
    speed_default = np.zeros((B, L), bool)
    conn = np.zeros((B, L), bool)
    on_route = np.zeros((B, L), bool)
    S = max((len(l.successors) for x in lane_lists for l in x), default=0)
    succ = np.full((B, L, max(S, 1)), -1, np.int64)
    neighbors = np.full((B, L, 2), -1, np.int64)
    tl = np.full((B, T, L), TrafficLightState.UNKNOWN, np.int8)
    for b, (s, lanes) in enumerate(zip(scenarios, lane_lists)):
        index = {l.id: i for i, l in enumerate(lanes)}
        route = set(s.route.lane_ids)
        for i, l in enumerate(lanes):
            lane_valid[b, i] = True
            speed[b, i] = l.speed_limit
            speed_default[b, i] = l.speed_limit_is_default
            conn[b, i] = l.is_connector
            on_route[b, i] = l.id in route
            js = [index[x] for x in l.successors if x in index]
            succ[b, i, : len(js)] = js
            for k, side in enumerate((l.left_neighbors, l.right_neighbors)):
                if side and side[0] in index:
                    neighbors[b, i, k] = index[side[0]]
        for j, lane_id in enumerate(s.traffic_lights.lane_ids):
            if lane_id in index:
                tl[b, : s.num_steps, index[lane_id]] = s.traffic_lights.states[:, j]
    dp, dv = _pad_polylines(_fit_all([[a.polygon - origin[b] for a in s.map.drivable_areas] for b, s in enumerate(scenarios)], 4 * max_points, ring=True))
    ip, iv = _pad_polylines(_fit_all([[a.polygon - origin[b] for a in s.map.intersections] for b, s in enumerate(scenarios)], 4 * max_points, ring=True))
    cp, cv = _pad_polylines(_fit_all([[a.polygon - origin[b] for a in s.map.crosswalks if len(a.polygon) >= 3] for b, s in enumerate(scenarios)],
                                     4 * max_points, ring=True))
    sp, sv = _pad_polylines(_fit_all([[np.asarray(st.polygon, np.float64)[:, :2] - origin[b] for st in s.map.stop_lines if len(st.polygon) >= 3]
                                      for b, s in enumerate(scenarios)], 4 * max_points, ring=True))

    def bounds(points, valid):
        v = valid[..., None]
        return np.concatenate([np.where(v, points, np.inf).min(-2), np.where(v, points, -np.inf).max(-2)], -1)

    # over both boundaries and the lane polygon: the map-view prefilter must keep every lane whose polygon
    # (what point-in-lane tests) reaches a path
    lane_box = bounds(np.concatenate([lb, rb, lp], 2), np.concatenate([pv, pv, lpv], 2)) if L else np.zeros((B, 0, 4))
    drivable_box = bounds(dp, dv)
    carpark = np.zeros(dv.shape[:2], bool)
    for b, s in enumerate(scenarios):
        carpark[b, : len(s.map.drivable_areas)] = [a.kind == CARPARK for a in s.map.drivable_areas]
    roadblock = np.full((B, L), -1, np.int64)
    route_rb: list[list[int]] = []
    for b, lanes in enumerate(lane_lists):
        rb_index: dict[tuple[str, str, bool], int] = {}
        for i, l in enumerate(lanes):
            # nuPlan's roadblocks hold lanes or lane connectors, never both (the nuPlan writer splits a mixed
            # roadblock into a lane group and a lane-group connector): key on (roadblock, is_connector)
            key = ("roadblock", l.roadblock_id, l.is_connector) if l.roadblock_id is not None else ("lane", l.id, l.is_connector)
            roadblock[b, i] = rb_index.setdefault(key, len(rb_index))
        route_rb.append(_mission_roadblocks(scenarios[b], rb_index))

    long = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.long, device=device)  # noqa: E731
    boolean = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.bool, device=device)  # noqa: E731
    return ScenarioBatch(
        ids=[s.id for s in scenarios],
        origin=origin,
        num_steps=long([s.num_steps for s in scenarios]),
        sim_start=long([s.sim_start_index for s in scenarios]),
        sim_steps=long([s.sim_num_steps for s in scenarios]),
        ego_xy=f(ego_xy), ego_heading=f(ego_h), ego_vel=f(ego_v), ego_valid=boolean(ego_valid),
        ego_size=f([[s.ego.length, s.ego.width, s.ego.height] for s in scenarios]),
        agent_xy=f(ag_xy), agent_heading=f(ag_h), agent_vel=f(ag_v), agent_size=f(ag_size),
        agent_type=long(ag_type), agent_valid=boolean(ag_valid),
        lane_centerline=f(cl), lane_left=f(lb), lane_right=f(rb), lane_point_valid=boolean(pv),
        lane_valid=boolean(lane_valid), lane_speed_limit=f(speed), lane_speed_limit_is_default=boolean(speed_default),
        lane_is_connector=boolean(conn), lane_on_route=boolean(on_route), lane_successors=long(succ),
        drivable_polygons=f(dp), drivable_point_valid=boolean(dv), drivable_is_carpark=boolean(carpark),
        lane_traffic_light=torch.as_tensor(tl, device=device),
        goal=f(goal),
        lane_ids=[[l.id for l in x] for x in lane_lists],
        lane_roadblock=long(roadblock),
        intersection_polygons=f(ip), intersection_point_valid=boolean(iv), stop_polygons=f(sp), stop_point_valid=boolean(sv),
        lane_bounds=f(lane_box), drivable_bounds=f(drivable_box), intersection_bounds=f(bounds(ip, iv)),
        lane_polygon=f(lp), lane_polygon_valid=boolean(lpv),
        ego_rear_axle_to_center=f([s.ego.rear_axle_to_center for s in scenarios]),
        route_roadblocks=long(_pad_ints(route_rb)),
        crosswalk_polygons=f(cp), crosswalk_point_valid=boolean(cv), lane_neighbors=long(neighbors),
        lane_centerline_source=centre,
    )


def _mission_roadblocks(s: Scenario, rb_index: dict) -> list[int]:
    """The roadblock indices (of ``rb_index``) of the route a planner follows: the scenario's mission
    (``Route.mission``, nuPlan's ``scene.roadblock_ids``), else its own lane route extended along the lane graph
    for the window's reach (what nuTruck's nuPlan writer stores as the mission); consecutive repeats merged,
    roadblocks off the (cropped) map left out."""
    if s.route.mission is not None:
        keys = [("roadblock", r, conn) for r, conn in s.route.mission]
    else:
        lanes = s.map.lanes
        keys = []
        for lid in extend_route(list(s.route.lane_ids), s.map, reach_distance(s.sim_num_steps)):
            lane = lanes.get(lid)
            if lane is not None:
                keys.append(("roadblock", lane.roadblock_id, lane.is_connector) if lane.roadblock_id is not None
                            else ("lane", lane.id, lane.is_connector))
    out: list[int] = []
    for k in keys:
        i = rb_index.get(k)
        if i is not None and (not out or out[-1] != i):
            out.append(i)
    return out


def _pad_ints(rows: list[list[int]]) -> np.ndarray:
    """Ragged rows of ints -> ``(len(rows), longest)`` padded with -1 (at least one column)."""
    out = np.full((len(rows), max((len(r) for r in rows), default=0) or 1), -1, np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def _pick_rows(v, idx: torch.Tensor):
    """Rows ``idx`` of one ScenarioBatch field: a tensor on its first dimension, a list or an array by position."""
    if isinstance(v, torch.Tensor):
        return select_rows(v, idx)
    if isinstance(v, np.ndarray):
        return v[idx.cpu().numpy()]
    if isinstance(v, list):
        return [v[i] for i in idx.tolist()]
    return v


def copy_runs(dst: torch.Tensor, dst_at: torch.Tensor, src: torch.Tensor, src_at: torch.Tensor, run: int) -> bool:
    """Copy ``n`` runs of ``run`` elements: run ``i`` from element ``src_at[i]`` of contiguous ``src`` to element
    ``dst_at[i]`` of contiguous ``dst`` (``(n,)`` long each, the runs in ``dst`` distinct and not overlapping), by the
    C kernel ``copy_runs`` (``nutruck/kernels.c``, one ``memcpy`` a run: the same bytes; torch's ``index_copy_``
    moves 1-byte elements one at a time, at about a tenth of that speed).  Returns False (nothing copied) where
    the kernel declines: not on the CPU, not contiguous, other dtypes, one storage, offsets out of range."""
    if not (_kernels.takes("copy_runs", dst, src, floats=False) and dst.dtype == src.dtype and dst.is_contiguous()
            and src.is_contiguous() and dst_at.numel() == src_at.numel()
            and dst.untyped_storage().data_ptr() != src.untyped_storage().data_ptr()):  # (memcpy: no aliasing)
        return False
    n = dst_at.numel()
    if n == 0 or run == 0:
        return True
    d_lo, d_hi, s_lo, s_hi = torch.stack([*torch.aminmax(dst_at), *torch.aminmax(src_at)]).tolist()
    if d_lo < 0 or s_lo < 0 or d_hi + run > dst.numel() or s_hi + run > src.numel():
        return False
    size = dst.element_size()
    dst_b, src_b = (dst_at.long() * size).contiguous(), (src_at.long() * size).contiguous()
    _kernels.library().copy_runs(n, _kernels.ptr(dst_b), _kernels.ptr(src_b), _kernels.byte_ptr(dst), _kernels.byte_ptr(src),
                                 run * size)
    return True


_COPY_BYTES = 1 << 16
"""The smallest copy :func:`put_rows` and :func:`select_rows` give :func:`copy_runs` (below it the checks cost more
than torch's element-wise copy)."""


def select_rows(v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``v.index_select(0, idx)``: one ``memcpy`` a row (:func:`copy_runs`) where the kernel takes it."""
    idx = idx.to(v.device)
    row = math.prod(v.shape[1:])
    if idx.numel() * row * v.element_size() >= _COPY_BYTES:
        out = torch.empty((idx.numel(), *v.shape[1:]), dtype=v.dtype, device=v.device)
        if copy_runs(out, torch.arange(idx.numel(), device=v.device) * row, v, idx * row, row):
            return out
    return v.index_select(0, idx)


def put_rows(dst: torch.Tensor, rows: torch.Tensor, src: torch.Tensor) -> None:
    """``dst[rows] = src`` in place, for distinct ``rows`` ``(R,)`` long and ``src`` broadcastable to ``(R,
    *dst.shape[1:])`` (cast to ``dst``'s dtype and device): one ``memcpy`` a row (:func:`copy_runs`), else one
    ``index_copy_`` (the indexed assignment's element-wise kernel is 10-30x slower on rows of many elements, e.g. a
    slot's tracks)."""
    rows = rows.to(dst.device)
    src = src.to(device=dst.device, dtype=dst.dtype)
    row = math.prod(dst.shape[1:])
    if (rows.numel() * row * dst.element_size() >= _COPY_BYTES and src.shape == (rows.numel(), *dst.shape[1:])
            and copy_runs(dst, rows * row, src, torch.arange(rows.numel(), device=dst.device) * row, row)):
        return
    dst.index_copy_(0, rows, src.expand(rows.numel(), *dst.shape[1:]))


def take_rows(batch: ScenarioBatch, idx: torch.Tensor) -> ScenarioBatch:
    """The scenarios ``idx`` (``(R,)`` long, repeats allowed) of ``batch`` as a batch of the same padding
    (every per-scenario tensor indexed on its first dimension, lists and the origin picked)."""
    return ScenarioBatch(**{f.name: _pick_rows(getattr(batch, f.name), idx) for f in fields(batch)})


def assign_rows(dst: ScenarioBatch, rows: torch.Tensor, src: ScenarioBatch) -> None:
    """Write the scenarios of ``src`` into the rows ``rows`` of ``dst`` in place (``src`` padded like ``dst``,
    e.g. from :func:`take_rows` of the same pool)."""
    r = rows.tolist()
    for f in fields(dst):
        v, w = getattr(dst, f.name), getattr(src, f.name)
        if isinstance(v, torch.Tensor):
            if v.shape[1:] != w.shape[1:]:
                raise ValueError(f"ScenarioBatch.{f.name}: rows of shape {tuple(w.shape[1:])} do not fit {tuple(v.shape[1:])} "
                                 "(collate the windows with the same padding)")
            put_rows(v, rows, w)
        elif isinstance(v, np.ndarray):
            v[np.asarray(r, dtype=np.int64)] = w
        elif isinstance(v, list):
            for i, j in enumerate(r):
                v[j] = w[i]



_TIME_FIELDS = ("ego_xy", "ego_heading", "ego_vel", "ego_valid", "agent_xy", "agent_heading", "agent_vel", "agent_size", "agent_valid",
                "lane_traffic_light")
"""The ScenarioBatch fields with a log-time dimension (dim 1 for the ego and the lights, dim 2 for the agents)."""


class WindowSource:
    """Cuts windows out of the scenarios of a pool: what the training environment's slots hold (a window's own
    samples, not the whole log of its scenario; the engine reads nothing outside ``sim_start - history ..
    sim_start + sim_steps``).

    The pool's time-indexed fields are padded once with ``history`` invalid samples before the log and ``length``
    after it, so that every window is one slice (``Tensor.unfold``: a single copy, no index tensors)."""

    def __init__(self, pool: ScenarioBatch, history: int, length: int):
        self.pool, self.history, self.length = pool, history, length
        self.padded = {}
        for name in _TIME_FIELDS:
            v = getattr(pool, name)
            dim = 2 if name.startswith("agent_") else 1
            shape = list(v.shape)
            fill = int(TrafficLightState.UNKNOWN) if name == "lane_traffic_light" else 0
            before, after = shape.copy(), shape.copy()
            before[dim], after[dim] = history, length
            self.padded[name] = torch.cat([torch.full(before, fill, dtype=v.dtype, device=v.device), v,
                                           torch.full(after, fill, dtype=v.dtype, device=v.device)], dim)

    def take(self, idx: torch.Tensor, start: torch.Tensor, steps: torch.Tensor, agents: bool = True) -> ScenarioBatch:
        """The scenarios ``idx`` (``(R,)`` long) cut to the windows that start at log index ``start``: every
        time-indexed field holds the ``length`` log samples from ``start - history`` on (samples outside the log
        invalid and zero, lights ``UNKNOWN``), ``sim_start = history``, ``sim_steps = steps``, ``num_steps = length``.
        ``agents=False``: the agents' samples are left out (``agent_xy`` ... ``agent_valid`` hold no samples,
        ``(R, A, 0, ...)``), for a simulation that reads them from :meth:`time_major` (about 1.4 MB a window less)."""
        pool, dev = self.pool, self.pool.ego_xy.device
        idx, start = idx.to(dev), start.to(dev)
        R, J = idx.numel(), self.length
        kw = {}
        for f in fields(pool):
            v = getattr(pool, f.name)
            if f.name in self.padded:
                dim = 2 if f.name.startswith("agent_") else 1
                pad = self.padded[f.name]
                if dim == 2 and not agents:
                    kw[f.name] = pad.new_empty((R, pad.shape[1], 0, *pad.shape[3:]))
                    continue
                # the time dim and those after it as one (the samples' values contiguous): the window starting at
                # each sample is then a run of J samples of that flat dim (one gather, no transposing copy)
                inner = math.prod(pad.shape[dim + 1:])
                shape = (R, *pad.shape[1:dim], J, *pad.shape[dim + 1:])
                # the window of row idx starting at sample start (padded start - history + history = start): one
                # run of J inner values per row (per row and agent), one memcpy each
                lead = idx if dim == 1 else (idx[:, None] * pad.shape[1] + torch.arange(pad.shape[1], device=dev)).flatten()
                at = (lead * pad.shape[dim] + (start if dim == 1 else start.repeat_interleave(pad.shape[1]))) * inner
                x = torch.empty(shape, dtype=pad.dtype, device=dev)
                if not copy_runs(x, torch.arange(lead.numel(), device=dev) * (J * inner), pad, at, J * inner):
                    flat = pad.reshape(*pad.shape[:dim], pad.shape[dim] * inner)
                    win = flat.unfold(dim, J * inner, inner)  # (..., T' - J + 1, J inner)
                    x = (win[idx, :, start] if dim == 2 else win[idx, start]).reshape(shape)
                kw[f.name] = x
            else:
                kw[f.name] = _pick_rows(v, idx)
        kw.update(sim_start=torch.full((R,), self.history, dtype=torch.long, device=dev), sim_steps=steps.to(dev).long(),
                  num_steps=torch.full((R,), J, dtype=torch.long, device=dev))
        return ScenarioBatch(**kw)

    def time_major(self) -> dict[str, torch.Tensor]:
        """The pool's padded agent samples time-major: ``{"xy", "heading", "vel", "size", "valid"}`` of ``(P, T', A,
        ...)`` each (``T'`` the padded log; built at the first call, then kept), so that a slot reads its
        window's sample ``j`` as row :meth:`track_base` ``+ j`` of ``table.flatten(0, 1)`` (the ``agent_<name>``
        of :meth:`take` at ``[:, :, j]``, the same values) instead of holding a copy."""
        if not hasattr(self, "_time_major"):
            self._time_major = {name[len("agent_"):]: v.movedim(2, 1).contiguous() for name, v in self.padded.items()
                                if name.startswith("agent_")}
        return self._time_major

    def track_base(self, idx: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """``(R,)`` long: the row of :meth:`time_major`'s flattened tables at which the window of pool row ``idx``
        starting at log index ``start`` (:meth:`take`) begins."""
        T = self.padded["agent_valid"].shape[2]
        dev = self.pool.ego_xy.device
        return idx.to(dev) * T + start.to(dev)
