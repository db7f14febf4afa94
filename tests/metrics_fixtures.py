"""Hand-made scenarios and histories for the metric tests (no engine involved)."""

from __future__ import annotations

import numpy as np
import torch

from nutruck.datatypes.history import SimHistory
from nutruck.scenario.schema import (
    DT,
    SIM_STEPS,
    Area,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    Tracks,
    TrafficLights,
)

LANE_W = 3.6


def straight_lane(lane_id: str, y: float, x0: float, x1: float, speed: float = 15.0, default: bool = False,
                  roadblock: str | None = None, successors=(), predecessors=(), connector: bool = False, n: int = 20) -> Lane:
    x = np.linspace(x0, x1, n)
    c = np.stack([x, np.full(n, y)], -1)
    d = np.sign(x1 - x0)
    left = c + [0, d * LANE_W / 2]
    right = c - [0, d * LANE_W / 2]
    return Lane(lane_id, c, left, right, np.concatenate([left, right[::-1]]), speed, default, is_connector=connector,
                successors=tuple(successors), predecessors=tuple(predecessors), roadblock_id=roadblock or lane_id)


def road_map(speed: float = 15.0, default: bool = False) -> MapData:
    """Eastbound lane E (y = 0) and westbound lane W (y = 3.6), x in [-60, 400], with a drivable area over both."""
    lanes = {
        "E": straight_lane("E", 0.0, -60.0, 400.0, speed, default),
        "W": straight_lane("W", LANE_W, 400.0, -60.0, speed, default),
    }
    area = Area("road", np.array([[-60, -LANE_W / 2], [400, -LANE_W / 2], [400, 1.5 * LANE_W], [-60, 1.5 * LANE_W]], float))
    return MapData(lanes=lanes, drivable_areas=[area], name="test")


def make_scenario(sid: str, expert_xy: np.ndarray, expert_heading=None, tracks: list[dict] | None = None,
                  map_data: MapData | None = None, steps: int = SIM_STEPS) -> Scenario:
    T = steps + 1
    assert expert_xy.shape == (T, 2)
    h = np.zeros(T) if expert_heading is None else np.asarray(expert_heading, float)
    v = np.gradient(expert_xy, DT, axis=0)
    ego = EgoTrack(expert_xy[:, 0].copy(), expert_xy[:, 1].copy(), h, v[:, 0], v[:, 1], np.ones(T, bool), 4.6, 1.9, 1.8, 1.3)
    tracks = tracks or []
    A = len(tracks)
    arr = {f: np.zeros((A, T)) for f in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    valid = np.zeros((A, T), bool)
    for i, t in enumerate(tracks):
        xy = np.broadcast_to(np.asarray(t["xy"], float), (T, 2))
        arr["x"][i], arr["y"][i] = xy[:, 0], xy[:, 1]
        arr["heading"][i] = t.get("heading", 0.0)
        vel = np.broadcast_to(np.asarray(t.get("vel", (0.0, 0.0)), float), (T, 2))
        arr["vx"][i], arr["vy"][i] = vel[:, 0], vel[:, 1]
        arr["length"][i], arr["width"][i], arr["height"][i] = t.get("size", (4.5, 1.9, 1.6))
        valid[i] = True
    tr = Tracks([f"t{i}" for i in range(A)], np.array([int(t.get("type", ObjectType.VEHICLE)) for t in tracks], np.int8),
                ["x"] * A, valid=valid, **arr)
    m = map_data or road_map()
    return Scenario(sid, m, tr, ego, TrafficLights.empty(T), Route(list(m.lanes), [], True), None, 0, 0, steps,
                    Metadata("test", sid))


def make_history(batch, xy, heading=None, vel=None, accel=None, yaw_rate=None, size=(8.0, 2.5, 3.5),
                 rear_to_center=2.0, ltr=None, vehicle: str = "det", dtype=torch.float64) -> SimHistory:
    """A history from hand-made ego tensors ``(B, K, ...)``; agents replayed from the batch's window."""
    xy = torch.as_tensor(xy, dtype=dtype)
    B, K, _ = xy.shape
    z = torch.zeros(B, K, dtype=dtype)
    heading = z.clone() if heading is None else torch.as_tensor(heading, dtype=dtype).expand(B, K).clone()
    if vel is None:
        vel = torch.gradient(xy, spacing=DT, dim=1)[0]
    vel = torch.as_tensor(vel, dtype=dtype)
    accel = torch.zeros(B, K, 2, dtype=dtype) if accel is None else torch.as_tensor(accel, dtype=dtype)
    yaw_rate = z.clone() if yaw_rate is None else torch.as_tensor(yaw_rate, dtype=dtype)
    S = (K - 1) * 10
    ltr = torch.zeros(B, S, dtype=dtype) if ltr is None else torch.as_tensor(ltr, dtype=dtype)
    t = (batch.sim_start[:, None] + torch.arange(K)).clamp_max(batch.agent_xy.shape[2] - 1)
    A = batch.agent_xy.shape[1]
    ti = t[:, None, :].expand(B, A, K)
    g = lambda x: torch.gather(x.to(dtype), 2, ti[..., None].expand(B, A, K, x.shape[-1])) if x.dim() == 4 else torch.gather(x.to(dtype), 2, ti)  # noqa: E731
    return SimHistory(
        ids=list(batch.ids), origin=batch.origin, dt=DT, substeps=10, vehicle=vehicle,
        sample_valid=torch.ones(B, K, dtype=torch.bool), ego_xy=xy, ego_heading=heading, ego_vel=vel, ego_accel=accel,
        ego_yaw_rate=yaw_rate, ego_size=torch.tensor([size] * B, dtype=dtype),
        rear_axle_to_center=torch.full((B,), rear_to_center, dtype=dtype), vehicle_state=torch.zeros(B, K, 6, dtype=dtype),
        control=torch.zeros(B, K - 1, 12, dtype=dtype), plan=torch.zeros(B, K - 1, 1, 3, dtype=dtype),
        agent_xy=g(batch.agent_xy), agent_heading=g(batch.agent_heading), agent_vel=g(batch.agent_vel),
        agent_size=g(batch.agent_size), agent_type=batch.agent_type, agent_valid=torch.gather(batch.agent_valid, 2, ti),
        ltr=ltr, wheel_load=torch.zeros(B, S, 6, dtype=dtype), substep_valid=torch.ones(B, S, dtype=torch.bool),
        failed=torch.zeros(B, dtype=torch.bool), failure=[""] * B,
    )


def straight_path(speed: float, steps: int = SIM_STEPS, x0: float = 0.0, y: float = 0.0) -> np.ndarray:
    t = np.arange(steps + 1) * DT
    return np.stack([x0 + speed * t, np.full(steps + 1, y)], -1)


def local(batch, b: int, xy: np.ndarray) -> torch.Tensor:
    """Map-frame positions -> the batch's local frame of scenario ``b``."""
    return torch.as_tensor(np.asarray(xy) - batch.origin[b])
