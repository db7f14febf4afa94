"""What Plan-R1 sees, built from a :class:`~nutruck.scenario.batch.ScenarioBatch` as the original's
``get_features`` builds it from nuPlan (``datasets/nuplan_utils.py``), batched over scenarios with padding.

Two parts:

* :func:`map_polygons` (once per batch: the map is static): every candidate polygon of each scenario's map in
  the batch frame: lanes and connectors (their centreline, index-interpolated to at most ``LANE_POINTS`` of the
  map's own vertices when it has more, as nuPlan's ``interpolate_points``), crosswalks (rings of at most
  ``CROSSWALK_POINTS``), drivable-area segments (the union of the drivable and intersection areas, simplified by
  0.1 m, its outer rings and its holes over 5 m^2, cut into runs of ``SEGMENT_POINTS`` boundary points), each
  with its polyline segments, speed limit, route flag and the lane relations;
* :func:`agents_at` (per step): the ego (rear-axle poses, box from the ego's dimensions: the truck's for the
  planner) and the ``max_agents`` vehicles, pedestrians and bicycles nearest to the ego's rear axle now, their
  samples from 2 s before to ``future`` after; the static objects (cones, barriers, signs, generic objects) now;
  and :func:`select_polygons`: the map polygons that reach the patch the original queries (training: the box of
  every seen agent position grown by ``TRAIN_MARGIN``; simulation: a square of ``SIM_RADIUS`` about the ego),
  nearest ``MAX_LANES`` lanes, ``MAX_CROSSWALKS`` crosswalks, ``MAX_DRIVABLE_SEGMENTS`` segments and
  ``MAX_STATIC_OBJECTS`` static objects, with the traffic lights of now.

Every position is relative to the ego's rear axle now (axes of the map, as the original); headings in the map
frame.  Index conventions are the original's (agent type 0 vehicle, 1 pedestrian, 2 bicycle; polygon type 0 lane,
1 crosswalk, 2 drivable-area segment, 3 static object; traffic light 0-3 nuPlan's states, 4 none).  Where nuTruck
differs: a map element "reaches" the patch when its bounding box overlaps it (nuPlan intersects its polygon);
the drivable-area rings come from the whole (cropped) map once, not per query; a lane's light is ``NONE`` where
the batch says ``UNKNOWN`` (the batch holds ``UNKNOWN`` for lanes without a light); the incoming lanes are those
whose successors hold the lane.  Shapes: B scenarios, G candidate polygons, S segments, N agents, T samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import shapely
import torch

from ..scenario.batch import ScenarioBatch, of_types
from ..scenario.schema import STATIC_TYPES, TrafficLightState

MAX_AGENTS = 20
"""Agents besides the ego in training (the original's dataset: ``max_agents=20``); 60 in simulation."""
MAX_AGENTS_SIM = 60
MAX_LANES, MAX_CROSSWALKS, MAX_DRIVABLE_SEGMENTS, MAX_STATIC_OBJECTS = 80, 5, 30, 30
LANE_POINTS, CROSSWALK_POINTS, SEGMENT_POINTS = 10, 30, 10
SIM_RADIUS = 120.0
"""m: half-side of the map query square about the ego in simulation."""
TRAIN_MARGIN = 20.0
"""m: the training query box is the box of every seen agent position grown by this."""
HISTORY_STEPS, FUTURE_STEPS = 20, 80
LANE, CROSSWALK, DRIVABLE_SEGMENT, STATIC_OBJECT = 0, 1, 2, 3
LIGHT_NONE = 4


def _wrap(a):
    return -math.pi + (a + math.pi) % (2 * math.pi)


def _interp_index(points: np.ndarray, n: int) -> np.ndarray:
    """``points`` ``(P, 2)`` linearly interpolated over their index to ``n`` points (nuPlan's
    ``interpolate_points``, ``align_corners=True``)."""
    s = np.linspace(0.0, len(points) - 1, n)
    return np.stack([np.interp(s, np.arange(len(points)), points[:, k]) for k in range(2)], 1)


@dataclass
class MapPolygons:
    """Every candidate polygon of each scenario's map, batch frame; ``(B, G)`` unless said otherwise.  Lanes
    come first, in the batch's lane order (polygon ``g < L`` is lane ``g``)."""

    valid: torch.Tensor
    position: torch.Tensor  # (B, G, 2)
    heading: torch.Tensor
    heading_valid: torch.Tensor
    type: torch.Tensor  # long
    speed_limit: torch.Tensor
    speed_limit_valid: torch.Tensor
    on_route: torch.Tensor
    bounds: torch.Tensor  # (B, G, 4) xmin, ymin, xmax, ymax of the polyline
    seg_valid: torch.Tensor  # (B, G, S)
    seg_position: torch.Tensor  # (B, G, S, 2) segment start points
    seg_heading: torch.Tensor
    seg_length: torch.Tensor
    left: torch.Tensor  # (B, L, L) bool: [i, j] lane i is the left neighbour of lane j
    right: torch.Tensor
    incoming: torch.Tensor  # [i, j] lane i is a predecessor of lane j
    outgoing: torch.Tensor  # [i, j] lane i is a successor of lane j

    def to(self, device) -> "MapPolygons":
        return MapPolygons(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def _ring_segments(ring: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed ring ``(P+1, 2)`` (last = first) -> its P start points, segment headings and lengths."""
    d = np.diff(ring, axis=0)
    return ring[:-1], np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])


def _drivable_rings(batch: ScenarioBatch, b: int) -> list[np.ndarray]:
    """The outer rings and the holes over 5 m^2 of the union of scenario ``b``'s drivable and intersection areas,
    simplified as the original (closed rings, batch frame)."""
    polys = []
    for pts, ok in ((batch.drivable_polygons, batch.drivable_point_valid), (batch.intersection_polygons, batch.intersection_point_valid)):
        if pts is None:
            continue
        for g in range(pts.shape[1]):
            p = pts[b, g][ok[b, g]].double().cpu().numpy()
            if len(p) >= 3:
                polys.append(shapely.Polygon(p))
    if not polys:
        return []
    area = shapely.union_all(polys).buffer(0).simplify(0.1, preserve_topology=True).buffer(0)
    parts = list(getattr(area, "geoms", [area]))
    rings = [np.asarray(p.exterior.coords) for p in parts if isinstance(p, shapely.Polygon) and not p.is_empty]
    rings += [np.asarray(i.coords) for p in parts if isinstance(p, shapely.Polygon) for i in p.interiors if shapely.Polygon(i).area > 5]
    return rings


def map_polygons(batch: ScenarioBatch) -> MapPolygons:
    """The static map part of every scenario of ``batch`` (module doc); build it once per batch and reuse it
    for every step (:func:`select_polygons`)."""
    B, L = batch.lane_valid.shape
    per: list[list[dict]] = []
    for b in range(B):  # once per scenario: the map's geometry (shapely unions, ragged polylines)
        rows: list[dict] = []
        src = batch.lane_centerline_source[b] if batch.lane_centerline_source is not None else None
        rb = batch.lane_roadblock[b] if batch.lane_roadblock is not None else None
        route_rb = set(batch.route_roadblocks[b][batch.route_roadblocks[b] >= 0].tolist()) if batch.route_roadblocks is not None else None
        for i in range(L):
            if not batch.lane_valid[b, i]:
                rows.append({})
                continue
            line = np.asarray(src[i], np.float64) if src is not None else batch.lane_centerline[b, i][batch.lane_point_valid[b, i]].double().numpy()
            if len(line) > LANE_POINTS:
                line = _interp_index(line, LANE_POINTS)
            d = np.diff(line, axis=0)
            head, length = np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])
            m = len(d) // 2
            default = bool(batch.lane_speed_limit_is_default[b, i])
            on_route = (int(rb[i]) in route_rb) if route_rb else bool(batch.lane_on_route[b, i])
            rows.append(dict(pts=line[:-1], head=head, len=length, pos=line[:-1][m], heading=head[m], hv=True, type=LANE,
                             speed=0.0 if default else float(batch.lane_speed_limit[b, i]), sv=not default, route=on_route, all=line))
        if batch.crosswalk_polygons is not None:
            for c in range(batch.crosswalk_polygons.shape[1]):
                p = batch.crosswalk_polygons[b, c][batch.crosswalk_point_valid[b, c]].double().numpy()
                if len(p) < 3:
                    continue
                ring = np.concatenate([p, p[:1]])
                if len(ring) > CROSSWALK_POINTS:
                    ring = _interp_index(ring, CROSSWALK_POINTS)
                pts, head, length = _ring_segments(ring)
                rows.append(dict(pts=pts, head=head, len=length, pos=ring.mean(0), heading=0.0, hv=False, type=CROSSWALK,
                                 speed=0.0, sv=False, route=False, all=ring))
        for ring in _drivable_rings(batch, b):
            pts, head, length = _ring_segments(ring)
            for k in range(0, len(pts), SEGMENT_POINTS):
                sl = slice(k, k + SEGMENT_POINTS)
                n = len(pts[sl]) // 2
                rows.append(dict(pts=pts[sl], head=head[sl], len=length[sl], pos=pts[sl][n], heading=_wrap(head[sl][n] - math.pi / 2),
                                 hv=True, type=DRIVABLE_SEGMENT, speed=0.0, sv=False, route=False, all=ring[k:k + SEGMENT_POINTS + 1]))
        per.append(rows)
    G = max((len(r) for r in per), default=0) or 1
    S = max((len(x["pts"]) for r in per for x in r if x), default=1)
    f = lambda *s: np.zeros((B, *s))  # noqa: E731
    out = dict(valid=f(G).astype(bool), position=f(G, 2), heading=f(G), heading_valid=f(G).astype(bool), type=f(G).astype(np.int64),
               speed_limit=f(G), speed_limit_valid=f(G).astype(bool), on_route=f(G).astype(bool), bounds=f(G, 4),
               seg_valid=f(G, S).astype(bool), seg_position=f(G, S, 2), seg_heading=f(G, S), seg_length=f(G, S))
    for b, rows in enumerate(per):
        for g, x in enumerate(rows):
            if not x:
                continue
            n = len(x["pts"])
            out["valid"][b, g] = True
            out["position"][b, g], out["heading"][b, g], out["heading_valid"][b, g] = x["pos"], x["heading"], x["hv"]
            out["type"][b, g], out["speed_limit"][b, g], out["speed_limit_valid"][b, g] = x["type"], x["speed"], x["sv"]
            out["on_route"][b, g] = x["route"]
            out["bounds"][b, g] = np.concatenate([x["all"].min(0), x["all"].max(0)])
            out["seg_valid"][b, g, :n] = True
            out["seg_position"][b, g, :n], out["seg_heading"][b, g, :n], out["seg_length"][b, g, :n] = x["pts"], x["head"], x["len"]
    t = {k: torch.as_tensor(v, dtype=torch.float32 if v.dtype == np.float64 else None) for k, v in out.items()}
    succ = batch.lane_successors
    adj = torch.zeros(B, L, L + 1, dtype=torch.bool)
    adj.scatter_(2, torch.where(succ >= 0, succ, L), True)
    adj = adj[..., :L] & batch.lane_valid[:, :, None] & batch.lane_valid[:, None, :]  # adj[i, j]: j follows i
    side = []
    nb = batch.lane_neighbors if batch.lane_neighbors is not None else torch.full((B, L, 2), -1, dtype=torch.long)
    for k in range(2):  # [i, j]: lane i is the left (right) neighbour of lane j
        m = torch.zeros(B, L + 1, L, dtype=torch.bool)
        m.scatter_(1, torch.where(nb[..., k] >= 0, nb[..., k], L)[:, None, :], True)
        side.append(m[:, :L])
    return MapPolygons(**t, left=side[0], right=side[1], incoming=adj, outgoing=adj.transpose(1, 2))


def _window(x: torch.Tensor, index: torch.Tensor, before: int, after: int, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The samples ``index - before .. index + after`` of ``x`` along its time axis ``dim`` (dim 1 or 2, batch
    first), and ``(B, W)`` whether each lies in the log."""
    T = x.shape[dim]
    j = index[:, None] + torch.arange(-before, after + 1, device=index.device)
    inside = (j >= 0) & (j < T)
    jc = j.clamp(0, T - 1)
    shape = [1] * x.dim()
    shape[0], shape[dim] = x.shape[0], j.shape[1]
    idx = jc.view(shape).expand(*[s if d != dim else j.shape[1] for d, s in enumerate(x.shape)])
    return x.gather(dim, idx), inside


@dataclass
class AgentSamples:
    """The ego (row 0) and the nearest agents at one step: ``(B, N)`` and ``(B, N, T)`` samples from
    ``HISTORY_STEPS`` before now to ``future`` after (now at index ``HISTORY_STEPS``), positions relative to
    ``center`` (the ego's rear axle now, batch frame ``(B, 2)``)."""

    valid: torch.Tensor
    box: torch.Tensor  # (B, N, 4) front, rear, left, right, m
    type: torch.Tensor  # long
    identity: torch.Tensor  # long 0 ego, 1 agent
    position: torch.Tensor  # (B, N, T, 2)
    heading: torch.Tensor
    velocity: torch.Tensor  # (B, N, T, 2) map frame
    visible: torch.Tensor  # (B, N, T)
    center: torch.Tensor  # (B, 2)
    track: torch.Tensor  # (B, N) long: the batch's track slot of each agent row (-1 for the ego and padding)


def agents_at(batch: ScenarioBatch, index: torch.Tensor, ego_length: float, ego_width: float, ego_rear_axle_to_center: float,
              max_agents: int = MAX_AGENTS, future: int = FUTURE_STEPS) -> AgentSamples:
    """The agent part at log index ``index`` ``(B,)``: the recorded ego with a box of ``ego_length`` x
    ``ego_width`` (m) whose reference (rear) axle lies ``ego_rear_axle_to_center`` behind the box centre, and
    the ``max_agents`` agents of types 0-2 present now nearest to that axle (ties by slot)."""
    B, A = batch.agent_type.shape
    dev = batch.ego_xy.device
    exy, ok = _window(batch.ego_xy, index, HISTORY_STEPS, future, 1)
    eh, _ = _window(batch.ego_heading, index, HISTORY_STEPS, future, 1)
    ev, _ = _window(batch.ego_vel, index, HISTORY_STEPS, future, 1)
    evis, _ = _window(batch.ego_valid, index, HISTORY_STEPS, future, 1)
    evis = evis & ok
    rear = exy - ego_rear_axle_to_center * torch.stack([torch.cos(eh), torch.sin(eh)], -1)
    center = rear[:, HISTORY_STEPS]
    axy, aok = _window(batch.agent_xy, index, HISTORY_STEPS, future, 2)
    ah, _ = _window(batch.agent_heading, index, HISTORY_STEPS, future, 2)
    av, _ = _window(batch.agent_vel, index, HISTORY_STEPS, future, 2)
    asz, _ = _window(batch.agent_size, index, HISTORY_STEPS, future, 2)
    avis, _ = _window(batch.agent_valid, index, HISTORY_STEPS, future, 2)
    avis = avis & aok[:, None]
    moving = (batch.agent_type >= 0) & (batch.agent_type <= 2)
    now = avis[:, :, HISTORY_STEPS] & moving
    dist = torch.linalg.vector_norm(axy[:, :, HISTORY_STEPS] - center[:, None], dim=-1)
    dist = torch.where(now, dist, torch.inf)
    k = min(max_agents, A)
    d, slot = dist.topk(k, dim=1, largest=False, sorted=True) if k else (dist[:, :0], torch.zeros(B, 0, dtype=torch.long, device=dev))
    present = torch.isfinite(d)
    pick = lambda x: x.gather(1, slot.view(B, k, *([1] * (x.dim() - 2))).expand(B, k, *x.shape[2:]))  # noqa: E731
    vis = pick(avis) & present[..., None]
    size = pick(asz)
    first = vis.float().argmax(-1)  # the box of the first sample the agent is seen (the original's rule)
    dims = size.gather(2, first[..., None, None].expand(B, k, 1, 3))[:, :, 0]
    box_a = torch.stack([dims[..., 0] / 2, dims[..., 0] / 2, dims[..., 1] / 2, dims[..., 1] / 2], -1) * present[..., None]
    ego_box = torch.tensor([ego_length / 2 + ego_rear_axle_to_center, ego_length / 2 - ego_rear_axle_to_center, ego_width / 2, ego_width / 2],
                           dtype=box_a.dtype, device=dev).expand(B, 1, 4)
    position = torch.cat([rear[:, None], pick(axy)], 1) - center[:, None, None]
    visible = torch.cat([evis[:, None], vis], 1)
    position = torch.where(visible[..., None], position, 0.0)
    heading = torch.where(visible, torch.cat([eh[:, None], pick(ah)], 1), 0.0)
    velocity = torch.where(visible[..., None], torch.cat([ev[:, None], pick(av)], 1), 0.0)
    types = torch.cat([torch.zeros(B, 1, dtype=torch.long, device=dev), pick(batch.agent_type).clamp(min=0) * present], 1)
    identity = torch.cat([torch.zeros(B, 1, dtype=torch.long, device=dev), torch.ones(B, k, dtype=torch.long, device=dev)], 1)
    valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=dev), present], 1)
    track = torch.cat([torch.full((B, 1), -1, dtype=torch.long, device=dev), torch.where(present, slot, -1)], 1)
    return AgentSamples(valid, torch.cat([ego_box, box_a], 1), types, identity * valid, position, heading, velocity, visible, center, track)


@dataclass
class Polygons:
    """The polygons one step sees, ``(B, M)`` / ``(B, M, S)``, positions relative to the step's centre; the
    fields of :class:`MapPolygons` plus the traffic light, and the lane relations ``(B, M, M)``."""

    valid: torch.Tensor
    position: torch.Tensor
    heading: torch.Tensor
    heading_valid: torch.Tensor
    type: torch.Tensor
    speed_limit: torch.Tensor
    speed_limit_valid: torch.Tensor
    traffic_light: torch.Tensor
    on_route: torch.Tensor
    seg_valid: torch.Tensor
    seg_position: torch.Tensor
    seg_heading: torch.Tensor
    seg_length: torch.Tensor
    left: torch.Tensor
    right: torch.Tensor
    incoming: torch.Tensor
    outgoing: torch.Tensor


def static_objects(batch: ScenarioBatch, index: torch.Tensor) -> dict[str, torch.Tensor]:
    """The static objects now, as polygons (batch frame): their box corners (front-left, rear-left, rear-right,
    front-right, nuPlan's order) as 4 segments, position the mean of the closed ring's 5 points (the original's
    rule).  ``(B, A)`` / ``(B, A, 4)``."""
    B, A = batch.agent_type.shape
    xy, _ = _window(batch.agent_xy, index, 0, 0, 2)
    h, _ = _window(batch.agent_heading, index, 0, 0, 2)
    sz, _ = _window(batch.agent_size, index, 0, 0, 2)
    vis, _ = _window(batch.agent_valid, index, 0, 0, 2)
    xy, h, sz, vis = xy[:, :, 0], h[:, :, 0], sz[:, :, 0], vis[:, :, 0]
    is_static = of_types(batch.agent_type, STATIC_TYPES)
    c, s = torch.cos(h), torch.sin(h)
    fwd, lat = torch.stack([c, s], -1) * sz[..., :1] / 2, torch.stack([-s, c], -1) * sz[..., 1:2] / 2
    corners = torch.stack([xy + fwd + lat, xy - fwd + lat, xy - fwd - lat, xy + fwd - lat], -2)  # (B, A, 4, 2)
    nxt = corners.roll(-1, -2)
    d = nxt - corners
    return dict(valid=vis & is_static, corners=corners, position=(corners.sum(-2) + corners[..., 0, :]) / 5,
                seg_heading=torch.atan2(d[..., 1], d[..., 0]), seg_length=torch.linalg.vector_norm(d, dim=-1))


def _overlaps(bounds: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """``(B, G)`` whether the boxes ``bounds`` ``(B, G, 4)`` overlap ``box`` ``(B, 4)``."""
    return ((bounds[..., 0] <= box[:, None, 2]) & (bounds[..., 2] >= box[:, None, 0]) & (bounds[..., 1] <= box[:, None, 3])
            & (bounds[..., 3] >= box[:, None, 1]))


def _nearest(score: torch.Tensor, ok: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``(B, k)`` of the ``k`` smallest ``score`` ``(B, G)`` where ``ok``, and whether each is real."""
    k = min(k, score.shape[1])
    d, i = torch.where(ok, score, torch.inf).topk(k, dim=1, largest=False, sorted=True)
    return i, torch.isfinite(d)


def query_box(agents: AgentSamples, simulation: bool) -> torch.Tensor:
    """``(B, 4)`` the map query box in the batch frame: training, every seen agent position grown by
    ``TRAIN_MARGIN``; simulation, ``SIM_RADIUS`` about the ego."""
    c = agents.center
    if simulation:
        return torch.cat([c - SIM_RADIUS, c + SIM_RADIUS], -1)
    p = agents.position + c[:, None, None]
    v = agents.visible[..., None]
    lo = torch.where(v, p, torch.inf).flatten(1, 2).min(1).values - TRAIN_MARGIN
    hi = torch.where(v, p, -torch.inf).flatten(1, 2).max(1).values + TRAIN_MARGIN
    return torch.cat([lo, hi], -1)


def select_polygons(batch: ScenarioBatch, polys: MapPolygons, index: torch.Tensor, agents: AgentSamples,
                    simulation: bool = False) -> Polygons:
    """The polygons of one step: the map polygons that reach the query box (:func:`query_box`), nearest
    ``MAX_LANES`` lanes, ``MAX_CROSSWALKS`` crosswalks and ``MAX_DRIVABLE_SEGMENTS`` segments to the ego's rear
    axle, then the ``MAX_STATIC_OBJECTS`` nearest static objects now; the traffic lights at ``index``."""
    B, G = polys.valid.shape
    L = batch.lane_valid.shape[1]
    dev = polys.valid.device
    box = query_box(agents, simulation)
    reach = polys.valid & _overlaps(polys.bounds, box)
    dist = torch.linalg.vector_norm(polys.position - agents.center[:, None], dim=-1)
    parts = [_nearest(dist, reach & (polys.type == t), k) for t, k in ((LANE, MAX_LANES), (CROSSWALK, MAX_CROSSWALKS),
                                                                      (DRIVABLE_SEGMENT, MAX_DRIVABLE_SEGMENTS))]
    idx = torch.cat([p[0] for p in parts], 1)
    real = torch.cat([p[1] for p in parts], 1)
    g = lambda x: x.gather(1, idx.view(B, -1, *([1] * (x.dim() - 2))).expand(B, idx.shape[1], *x.shape[2:]))  # noqa: E731
    S = polys.seg_valid.shape[2]
    # static objects, now
    so = static_objects(batch, index)
    so_lo, so_hi = so["corners"].min(-2).values, so["corners"].max(-2).values
    so_reach = so["valid"] & _overlaps(torch.cat([so_lo, so_hi], -1), box)
    si, sreal = _nearest(torch.linalg.vector_norm(so["position"] - agents.center[:, None], dim=-1), so_reach, MAX_STATIC_OBJECTS)
    gs = lambda x: x.gather(1, si.view(B, -1, *([1] * (x.dim() - 2))).expand(B, si.shape[1], *x.shape[2:]))  # noqa: E731
    Ms = si.shape[1]
    Sm = max(S, 4)

    def pad_s(x, fill=0):
        return torch.nn.functional.pad(x, [0, 0] * (x.dim() - 3) + [0, Sm - x.shape[2]], value=fill) if x.shape[2] < Sm else x

    c = agents.center
    is_lane = real & (g(polys.type) == LANE)
    lane_idx = torch.where(is_lane, idx, 0).clamp(max=max(L - 1, 0))
    light = torch.full((B, idx.shape[1]), LIGHT_NONE, dtype=torch.long, device=dev)
    if L:
        tl, _ = _window(batch.lane_traffic_light, index, 0, 0, 1)
        state = tl[:, 0].long().gather(1, lane_idx)
        state = torch.where(state == int(TrafficLightState.UNKNOWN), LIGHT_NONE, state)
        light = torch.where(is_lane, state, light)
    zeros_s = lambda dt=torch.float32: torch.zeros(B, Ms, dtype=dt, device=dev)  # noqa: E731
    seg_so = torch.ones(B, Ms, 4, dtype=torch.bool, device=dev) & sreal[..., None]
    out = Polygons(
        valid=torch.cat([real, sreal], 1),
        position=torch.cat([g(polys.position) - c[:, None], gs(so["position"]) - c[:, None]], 1),
        heading=torch.cat([g(polys.heading), zeros_s()], 1),
        heading_valid=torch.cat([g(polys.heading_valid) & real, zeros_s(torch.bool)], 1),
        type=torch.cat([g(polys.type), torch.full((B, Ms), STATIC_OBJECT, dtype=torch.long, device=dev)], 1),
        speed_limit=torch.cat([g(polys.speed_limit), zeros_s()], 1),
        speed_limit_valid=torch.cat([g(polys.speed_limit_valid) & real, zeros_s(torch.bool)], 1),
        traffic_light=torch.cat([light, torch.full((B, Ms), LIGHT_NONE, dtype=torch.long, device=dev)], 1),
        on_route=torch.cat([g(polys.on_route) & real, zeros_s(torch.bool)], 1),
        seg_valid=torch.cat([pad_s(g(polys.seg_valid) & real[..., None]), pad_s(seg_so)], 1),
        seg_position=torch.cat([pad_s(g(polys.seg_position) - c[:, None, None]), pad_s(gs(so["corners"]) - c[:, None, None])], 1),
        seg_heading=torch.cat([pad_s(g(polys.seg_heading)), pad_s(gs(so["seg_heading"]))], 1),
        seg_length=torch.cat([pad_s(g(polys.seg_length)), pad_s(gs(so["seg_length"]))], 1),
        left=None, right=None, incoming=None, outgoing=None)
    M = out.valid.shape[1]
    both = torch.nn.functional.pad(is_lane, [0, Ms])
    for name in ("left", "right", "incoming", "outgoing"):
        rel = getattr(polys, name)
        if L:
            li = torch.nn.functional.pad(lane_idx, [0, Ms])
            r = rel.gather(1, li[:, :, None].expand(B, M, L)).gather(2, li[:, None, :].expand(B, M, M))
            r = r & both[:, :, None] & both[:, None, :]
        else:
            r = torch.zeros(B, M, M, dtype=torch.bool, device=dev)
        setattr(out, name, r)
    return out
