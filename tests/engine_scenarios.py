"""Small hand-made scenarios for the engine tests: a straight two-lane road along +x, chained lane pieces.

Lane ``a<i>`` (right lane, y = 0) and ``b<i>`` (left lane, y = 3.5), pieces of ``piece`` metres from
x = -100; the ego drives along y = 0.  Optional traffic light on lane piece ``a<k>``.
"""

from __future__ import annotations

import numpy as np

from nutruck.scenario.schema import (
    DT,
    HISTORY_STEPS,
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
    TrafficLightState,
)
from nutruck.vehicle.params import BicycleParams

LANE_WIDTH = 3.5
_CAR = BicycleParams()
PACIFICA = dict(length=_CAR.length, width=_CAR.width, height=_CAR.height, rear_axle_to_center=_CAR.rear_axle_to_center)
"""nuPlan's ego, the recorded car of the hand-made scenarios."""


def straight_map(x0: float = -100.0, pieces: int = 6, piece: float = 100.0, speed_limit: float = 15.0) -> MapData:
    lanes = {}
    for lane, y in (("a", 0.0), ("b", LANE_WIDTH)):
        for i in range(pieces):
            xs = np.linspace(x0 + i * piece, x0 + (i + 1) * piece, 21)
            c = np.stack([xs, np.full_like(xs, y)], 1)
            left, right = c + [0, LANE_WIDTH / 2], c - [0, LANE_WIDTH / 2]
            lanes[f"{lane}{i}"] = Lane(
                id=f"{lane}{i}", centerline=c, left_boundary=left, right_boundary=right,
                polygon=np.concatenate([left, right[::-1]]), speed_limit=speed_limit, speed_limit_is_default=False,
                predecessors=(f"{lane}{i - 1}",) if i else (), successors=(f"{lane}{i + 1}",) if i + 1 < pieces else (),
                roadblock_id=f"rb{i}",
            )
    x1 = x0 + pieces * piece
    da = Area("road", np.array([[x0, -LANE_WIDTH / 2], [x1, -LANE_WIDTH / 2], [x1, 1.5 * LANE_WIDTH], [x0, 1.5 * LANE_WIDTH]]))
    return MapData(lanes=lanes, drivable_areas=[da], name="straight")


def make_tracks(T: int, objects: list[dict]) -> Tracks:
    """``objects``: dicts with x (T,) or scalar, y, heading, vx, vy, length, width, type, valid (T,) bool."""
    if not objects:
        return Tracks.empty(T)
    arr = {k: np.zeros((len(objects), T)) for k in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    valid = np.zeros((len(objects), T), bool)
    for i, o in enumerate(objects):
        for k in arr:
            arr[k][i] = np.broadcast_to(np.asarray(o.get(k, {"length": 4.5, "width": 2.0, "height": 1.6}.get(k, 0.0)), float), (T,))
        valid[i] = np.broadcast_to(np.asarray(o.get("valid", True)), (T,))
    for k in arr:
        arr[k][~valid] = 0.0
    types = np.array([int(o.get("type", ObjectType.VEHICLE)) for o in objects], np.int8)
    return Tracks(ids=[f"t{i}" for i in range(len(objects))], types=types, source_types=["car"] * len(objects), valid=valid, **arr)


def straight_scenario(sid: str = "straight", speed: float = 8.0, num_steps: int = 171, sim_start: int = HISTORY_STEPS,
                      sim_steps: int | None = None, objects: list[dict] | None = None, lights: dict | None = None,
                      ego_x0: float = 0.0, accel: float = 0.0) -> Scenario:
    """The ego at ``ego_x0`` (box centre) at ``sim_start``, driving +x at ``speed`` (+ ``accel`` t)."""
    T = num_steps
    t = (np.arange(T) - sim_start) * DT
    v = np.maximum(speed + accel * t, 0.0)
    x = ego_x0 + speed * t + 0.5 * accel * t**2
    if accel < 0:  # stops and stays
        t_stop = speed / -accel
        x = np.where(t < t_stop, x, ego_x0 + speed * t_stop + 0.5 * accel * t_stop**2)
    ego = EgoTrack(x=x, y=np.zeros(T), heading=np.zeros(T), vx=v, vy=np.zeros(T), valid=np.ones(T, bool), **PACIFICA)
    m = straight_map()
    tl = TrafficLights.empty(T)
    if lights:
        ids = list(lights)
        tl = TrafficLights(ids, np.stack([np.asarray(lights[i], np.int8) for i in ids], 1))
    steps = sim_steps if sim_steps is not None else min(SIM_STEPS, T - 1 - sim_start)
    return Scenario(
        id=sid, map=m, tracks=make_tracks(T, objects or []), ego=ego, traffic_lights=tl,
        route=Route([f"a{i}" for i in range(6)], [f"rb{i}" for i in range(6)], derived=False), goal=np.array([x[-1], 0.0, 0.0]),
        start_time_us=0, sim_start_index=sim_start, sim_num_steps=steps, metadata=Metadata(source="test", scene_id=sid),
    )


def light_states(T: int, state: TrafficLightState, from_step: int = 0) -> np.ndarray:
    s = np.full(T, TrafficLightState.GREEN, np.int8)
    s[from_step:] = state
    return s


def turn_scenario(sid: str = "turn", speed: float = 12.0, radius: float = 30.0, angle: float = np.pi / 2, lead_in: float = 30.0,
                  num_steps: int = 171, sim_start: int = 20) -> Scenario:
    """The recorded rear axle at constant ``speed`` along +x for ``lead_in`` metres from the origin (at the window's
    start), then a left arc of ``radius`` through ``angle``, then straight on; no objects.  The map is the straight
    road (the truck's metrics off it are not the point: tracking and LTR are)."""
    s = straight_scenario(sid, speed=speed, num_steps=num_steps, sim_start=sim_start)
    arc = speed * (np.arange(num_steps) - sim_start) * 0.1  # distance along the path from the window's start
    arc_len = radius * angle
    x = np.where(arc < lead_in, arc, 0.0)
    y = np.zeros(num_steps)
    h = np.zeros(num_steps)
    on_arc = (arc >= lead_in) & (arc < lead_in + arc_len)
    th = (arc - lead_in) / radius
    x = np.where(on_arc, lead_in + radius * np.sin(th), x)
    y = np.where(on_arc, radius * (1 - np.cos(th)), y)
    h = np.where(on_arc, th, h)
    after = arc >= lead_in + arc_len
    rest = arc - lead_in - arc_len
    x = np.where(after, lead_in + radius * np.sin(angle) + rest * np.cos(angle), x)
    y = np.where(after, radius * (1 - np.cos(angle)) + rest * np.sin(angle), y)
    h = np.where(after, angle, h)
    w = np.where(on_arc, speed / radius, 0.0)
    d = PACIFICA["rear_axle_to_center"]
    s.ego.x, s.ego.y, s.ego.heading = x + d * np.cos(h), y + d * np.sin(h), h
    s.ego.vx = speed * np.cos(h) - w * d * np.sin(h)
    s.ego.vy = speed * np.sin(h) + w * d * np.cos(h)
    return s


def pdm_on_shipped_scenes(steps: int):
    """PDM-Closed (iLQR, the DET, reactive) after ``steps`` closed-loop steps on the shipped scenes: the planner
    (``planner.last`` holds its last plan's forecast, unroll and simulated states) and the batch."""
    from nutruck.control import build_controller
    from nutruck.planning import PLANNERS
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.sim.engine import simulate

    scenes = load_scenarios()
    for s in scenes:
        s.sim_num_steps = min(s.sim_num_steps, steps)
    batch = collate(scenes)
    planner = PLANNERS["pdm-closed"]()
    simulate(batch, planner, build_controller("ilqr"), challenge="reactive", vehicle="det")
    return planner, batch
