"""A synthetic expert for a scenario without a recorded ego drive.  A CommonRoad planning problem gives only
the ego's initial state and a goal, but the metrics that compare with an expert (ego progress along the
expert route, expert-relative comfort) need a drive to compare against.

* **Path**: from the lane that contains the start (within 60 degrees of its direction), the shortest
  successor path (by centreline length) to a goal lane; then the straightest successors, then straight on
  past the map's end.  The initial lateral offset from the centreline fades linearly over
  :data:`OFFSET_FADE_M`.
* **Speed**: an intelligent driver model (:data:`IDM`) along that path that cruises at the initial speed (or
  pulls away to :data:`PULL_AWAY_SPEED` from near standstill) and keeps its distance to the recorded
  vehicles ahead on the path (:data:`LEAD_LATERAL_M`).
* **Goal pose** (:func:`goal_pose`): the goal region's centre, else a goal lane's midpoint, else the
  expert's last pose.

It works on the schema only (:class:`~nutruck.scenario.schema.MapData`, :class:`~nutruck.scenario.schema.Tracks`).
A ``goal`` is a dict: ``center`` (``(2,)`` or ``None``), ``lanelets`` (goal lane ids, possibly empty) and
``heading`` (or ``None``).
"""

from __future__ import annotations

import heapq

import numpy as np
import shapely

from . import mapgeom
from .schema import DT, EgoTrack, MapData, Tracks

IDM = dict(a_max=1.5, b_comf=2.0, headway_s=1.5, min_gap_m=2.0, delta=4.0, b_max=8.0)
"""Intelligent-driver-model parameters of the synthetic expert (m/s^2, s, m)."""
PULL_AWAY_SPEED = 5.0
"""Desired speed (m/s, capped by the lane's limit) of an ego that starts below 1 m/s."""
LEAD_LATERAL_M = 2.0
"""A recorded vehicle is ahead on the expert's path when its centre is within this of the path."""
OFFSET_FADE_M = 20.0
"""Arc length over which the ego's initial lateral offset from its lane centreline fades to zero."""


def synthetic_expert(map_data: MapData, p0: np.ndarray, h0: float, v0: float, grid: np.ndarray, goal: dict, tracks: Tracks,
                     *, length: float, width: float, height: float, rear_axle_to_center: float):
    """The ego, a box of ``length x width x height``, from ``p0`` (box centre) with heading ``h0`` and speed ``v0``
    along its lane path (module docstring) with an IDM speed profile, over the 0.1 s ``grid`` ``(T,)`` among
    the recorded ``tracks``.

    Returns ``(EgoTrack, path lanes, reaches goal)``; reaches goal is ``None`` when the goal names no lane."""
    starts = _start_lanes(map_data, p0, h0)
    goal_lanes = set(goal["lanelets"])
    if goal["center"] is not None:
        gp = shapely.Point(goal["center"])
        goal_lanes = {l.id for l in map_data.lanes.values() if mapgeom.make_valid_polygon(l.polygon).covers(gp)}
    paths = [p for p in (_successor_path(map_data, st, goal_lanes) for st in starts) if p] if goal_lanes else []
    path = min(paths, key=lambda p: sum(mapgeom.polyline_length(map_data.lanes[l].centerline) for l in p)) if paths else None
    reaches_goal = path is not None if goal_lanes else None
    path = path or [starts[0]]
    v0 = max(float(v0), 0.0)
    v_des = v0 if v0 >= 1.0 else min(PULL_AWAY_SPEED, map_data.lanes[path[0]].speed_limit)
    needed = max(v0, v_des) * grid[-1] + 1.0

    def joined(lanes: list[str]) -> tuple[np.ndarray, np.ndarray]:
        line = mapgeom.dedupe_polyline(np.concatenate([map_data.lanes[l].centerline for l in lanes]), 1e-3)
        return line, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])

    line, s_all = joined(path)
    s0, lateral = (float(v[0]) for v in mapgeom.arc_position(line, p0[None]))
    while s_all[-1] - s0 < needed:  # extend along the straightest successors (the prefix, hence s0, is unchanged)
        nxt = _straightest_successor(map_data, path[-1])
        if nxt is None or nxt in path:
            break
        path.append(nxt)
        line, s_all = joined(path)
    if s_all[-1] - s0 < needed:  # off the end of the map: straight on
        d = (line[-1] - line[-2]) / max(np.linalg.norm(line[-1] - line[-2]), 1e-9)
        extra = needed - (s_all[-1] - s0) + 1.0
        line = np.vstack([line, line[-1] + d * extra])
        s_all = np.concatenate([s_all, [s_all[-1] + extra]])

    # the driven path: the centreline from s0 on, the initial lateral offset fading out
    s_fine = np.arange(s0, s0 + needed + 0.5, 0.25)
    base = np.stack([np.interp(s_fine, s_all, line[:, 0]), np.interp(s_fine, s_all, line[:, 1])], 1)
    fine = mapgeom.offset_polyline(base, lateral * np.clip(1.0 - (s_fine - s0) / OFFSET_FADE_M, 0.0, 1.0))
    s = s0 + _idm_progress(fine, s_fine - s0, v0, v_des, grid, tracks, length)
    x, y = np.interp(s, s_fine, fine[:, 0]), np.interp(s, s_fine, fine[:, 1])
    tang = mapgeom.polyline_tangents(fine)
    heading = np.unwrap(np.arctan2(np.interp(s, s_fine, tang[:, 1]), np.interp(s, s_fine, tang[:, 0])))
    heading = heading - 2 * np.pi * np.round((heading[0] - h0) / (2 * np.pi))  # the branch of the given start
    x[0], y[0], heading[0] = p0[0], p0[1], h0
    heading = np.unwrap(heading)
    speed = np.concatenate([[v0], np.diff(s) / DT])
    ego = EgoTrack(x=x, y=y, heading=heading, vx=speed * np.cos(heading), vy=speed * np.sin(heading),
                   valid=np.ones(len(grid), bool), length=length, width=width, height=height,
                   rear_axle_to_center=rear_axle_to_center)
    # the route: the path up to the goal lane, or further if the expert drives beyond it
    ends = np.cumsum([mapgeom.polyline_length(map_data.lanes[l].centerline) for l in path])
    reached = int(np.searchsorted(ends, s[-1] + 1e-6))
    keep = max(reached, path.index(next(l for l in path if l in goal_lanes)) if reaches_goal else 0) + 1
    return ego, path[:keep], reaches_goal


def goal_pose(goal: dict, map_data: MapData, ego: EgoTrack) -> tuple[np.ndarray, str]:
    """Goal ``(x, y, heading)``: the goal region's centre, else its lane's midpoint, else the expert's end."""
    if goal["center"] is not None:
        c = goal["center"]
        if goal["heading"] is not None:
            return np.array([c[0], c[1], goal["heading"]]), "goal-region-centre"
        lane = map_data.lanes[_start_lanes(map_data, c, float(ego.heading[-1]))[0]]
        _, tan, _ = mapgeom.project_points(lane.centerline, c[None])
        return np.array([c[0], c[1], np.arctan2(tan[0, 1], tan[0, 0])]), "goal-region-centre"
    for lid in goal["lanelets"]:
        if lid in map_data.lanes:
            pts, tan = mapgeom.point_at_fraction(map_data.lanes[lid].centerline, np.array([0.5]))
            return np.array([pts[0, 0], pts[0, 1], np.arctan2(tan[0, 1], tan[0, 0])]), f"goal-lanelet-{lid}-midpoint"
    return np.array([ego.x[-1], ego.y[-1], ego.heading[-1]]), "expert-end"


def _start_lanes(map_data: MapData, p: np.ndarray, heading: float) -> list[str]:
    """Lanelets for a vehicle at ``p`` with ``heading``, best first: those containing ``p`` and heading within
    60 degrees of their direction, then by distance to the centreline and heading error; at least one."""
    keyed = []
    pt = shapely.Point(p)
    for lane in map_data.lanes.values():
        inside = mapgeom.make_valid_polygon(lane.polygon).covers(pt)
        foot, tan, _ = mapgeom.project_points(lane.centerline, p[None])
        err = float(abs((np.arctan2(tan[0, 1], tan[0, 0]) - heading + np.pi) % (2 * np.pi) - np.pi))
        keyed.append(((not (inside and err <= np.pi / 3), float(np.linalg.norm(foot[0] - p)), err), lane.id))
    keyed.sort()
    good = [lid for key, lid in keyed if not key[0]]
    return good or [keyed[0][1]]


def _successor_path(map_data: MapData, start: str, goals: set[str]) -> list[str] | None:
    """Shortest successor path (by centreline length) from ``start`` to a lane in ``goals``."""
    dist, prev = {start: 0.0}, {start: None}
    heap = [(0.0, start)]
    while heap:
        d, lid = heapq.heappop(heap)
        if lid in goals:
            path = [lid]
            while prev[path[-1]] is not None:
                path.append(prev[path[-1]])
            return path[::-1]
        if d > dist[lid]:
            continue
        for nxt in map_data.lanes[lid].successors:
            nd = d + mapgeom.polyline_length(map_data.lanes[lid].centerline)
            if nd < dist.get(nxt, np.inf):
                dist[nxt], prev[nxt] = nd, lid
                heapq.heappush(heap, (nd, nxt))
    return None


def _straightest_successor(map_data: MapData, lid: str) -> str | None:
    lane = map_data.lanes[lid]
    if not lane.successors:
        return None
    end = lane.centerline[-1] - lane.centerline[-2]
    h_end = np.arctan2(end[1], end[0])

    def turn(s: str) -> float:
        c = map_data.lanes[s].centerline
        return float(abs((np.arctan2(*(c[1] - c[0])[::-1]) - h_end + np.pi) % (2 * np.pi) - np.pi))

    return min(lane.successors, key=turn)


def _idm_progress(path: np.ndarray, param: np.ndarray, v0: float, v_des: float, grid: np.ndarray, tracks: Tracks,
                  ego_length: float) -> np.ndarray:
    """Progress ``(T,)`` along ``path`` ``(N, 2)`` in its parameter ``param`` ``(N,)`` (arc length of the lane
    centreline, from 0): IDM behind the nearest recorded vehicle ahead on the path.

    A vehicle leads at step t when its centre lies within :data:`LEAD_LATERAL_M` of the path, ahead of the ego,
    heading along it (within 60 degrees).  The gap is bumper to bumper along the path.
    """
    T = len(grid)
    p = IDM
    lead_s = np.full((tracks.num_tracks, T), np.inf)
    lead_v = np.zeros((tracks.num_tracks, T))
    lead_half = 0.5 * tracks.length
    if tracks.num_tracks:
        a, t = np.nonzero(tracks.valid)
        pts = np.stack([tracks.x[a, t], tracks.y[a, t]], 1)
        arc, lat = mapgeom.arc_position(path, pts)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        k = np.clip(np.searchsorted(cum, arc), 1, len(path) - 1)
        tan = path[k] - path[k - 1]
        tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
        along = np.cos(tracks.heading[a, t]) * tan[:, 0] + np.sin(tracks.heading[a, t]) * tan[:, 1]
        on_path = (np.abs(lat) <= LEAD_LATERAL_M) & (along >= 0.5) & (arc < cum[-1] - 0.5)
        lead_s[a[on_path], t[on_path]] = np.interp(arc[on_path], cum, param)[:]
        lead_v[a, t] = tracks.vx[a, t] * tan[:, 0] + tracks.vy[a, t] * tan[:, 1]
    s = np.zeros(T)
    v = v0
    for i in range(1, T):  # one short loop per scenario at load time
        gaps = lead_s[:, i - 1] - s[i - 1] - 0.5 * ego_length - lead_half[:, i - 1]
        ahead = np.isfinite(gaps) & (lead_s[:, i - 1] > s[i - 1])
        acc = p["a_max"] * (1.0 - (v / max(v_des, 0.1)) ** p["delta"])
        if ahead.any():
            j = np.flatnonzero(ahead)[np.argmin(gaps[ahead])]
            gap = max(gaps[j], 0.1)
            desired = p["min_gap_m"] + v * p["headway_s"] + v * (v - lead_v[j, i - 1]) / (2 * np.sqrt(p["a_max"] * p["b_comf"]))
            acc -= p["a_max"] * (max(desired, 0.0) / gap) ** 2
        acc = float(np.clip(acc, -p["b_max"], p["a_max"]))
        v_next = max(0.0, v + acc * DT)
        s[i] = s[i - 1] + 0.5 * (v + v_next) * DT
        v = v_next
    return s
