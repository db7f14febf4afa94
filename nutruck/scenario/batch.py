"""Batching: B scenarios -> one :class:`ScenarioBatch` of padded torch tensors with validity masks.

All positions are relative to ``origin`` (per scenario, float64 on the host: the ego centre at the first
simulated step), so that float32 tensors keep centimetre precision in UTM-sized frames.  Shapes use
B scenarios, T time steps (padded to the longest scenario), A tracks, L lanes, P points per polyline,
G polygons, Q points per polygon.  Every padded entry is zero and masked invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from .schema import Scenario, TrafficLightState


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

    @property
    def batch_size(self) -> int:
        return len(self.ids)

    def to(self, device: torch.device | str) -> "ScenarioBatch":
        kw = {f.name: (getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name)) for f in fields(self)}
        return ScenarioBatch(**kw)


def _pad_polylines(lines: list[list[np.ndarray]], max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad ragged ``[B][L] (N, 2)`` polylines to ``(B, Lmax, P, 2)``, resampling longer ones to ``max_points``."""
    from .common import resample_polyline

    B = len(lines)
    L = max((len(x) for x in lines), default=0)
    P = min(max((len(p) for x in lines for p in x), default=0), max_points)
    out = np.zeros((B, L, max(P, 1), 2))
    valid = np.zeros((B, L, max(P, 1)), bool)
    for b, group in enumerate(lines):
        for i, p in enumerate(group):
            if len(p) > P:
                p = resample_polyline(p, P)
            out[b, i, : len(p)] = p
            valid[b, i, : len(p)] = True
    return out, valid


def collate(scenarios: list[Scenario], dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu", max_points: int = 64) -> ScenarioBatch:
    """Pad and stack scenarios.  Polylines longer than ``max_points`` are resampled by arc length."""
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
    cl, pv = _pad_polylines([[l.centerline - origin[b] for l in x] for b, x in enumerate(lane_lists)], max_points)
    lb, _ = _pad_polylines([[l.left_boundary - origin[b] for l in x] for b, x in enumerate(lane_lists)], max_points)
    rb, _ = _pad_polylines([[l.right_boundary - origin[b] for l in x] for b, x in enumerate(lane_lists)], max_points)
    lane_valid = np.zeros((B, L), bool)
    speed = np.zeros((B, L))
    speed_default = np.zeros((B, L), bool)
    conn = np.zeros((B, L), bool)
    on_route = np.zeros((B, L), bool)
    S = max((len(l.successors) for x in lane_lists for l in x), default=0)
    succ = np.full((B, L, max(S, 1)), -1, np.int64)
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
        for j, lane_id in enumerate(s.traffic_lights.lane_ids):
            if lane_id in index:
                tl[b, : s.num_steps, index[lane_id]] = s.traffic_lights.states[:, j]
    dp, dv = _pad_polylines([[a.polygon - origin[b] for a in s.map.drivable_areas] for b, s in enumerate(scenarios)], 4 * max_points)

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
        drivable_polygons=f(dp), drivable_point_valid=boolean(dv),
        lane_traffic_light=torch.as_tensor(tl, device=device),
        goal=f(goal),
        lane_ids=[[l.id for l in x] for x in lane_lists],
    )
