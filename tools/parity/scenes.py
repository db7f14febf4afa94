"""The scenes of the parity runs (nuTruck's side; imported by write_logs.py, nutruck_side.py and tests/test_parity.py).

* the eight shipped nuScenes scenes (``data/scenarionet_nuscenes``, read with ``read_scenarionet``): every one
  holds nuPlan's 2 s of history plus the 15 s window;
* ``with_speed_limits``: the same scene with a real speed limit on every lane and connector, the i-th of its
  map (in the map's own order) getting ``SPEED_LIMITS[i % 4]`` m/s;
* ``with_ego_future``: the same scene with the recorded ego carried on ``seconds`` past the log's end at its
  last velocity (heading held; no other object is recorded there), so that the devkit's ``LogFuturePlanner``
  finds 8 s of future at every step of the window (on the short logs it otherwise keeps its last trajectory
  over the window's last seconds, which nuTruck's expert does not);
* ``straight_road``: a hand-made straight road (two lanes, 600 m, roadblocks of 100 m) with an expert that
  drives 75 m along the right lane; its route is the lanes the expert drives, so an ego that drives on past
  the expert (``--speed-factor 3`` on the devkit side) leaves the route but stays on the road.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from nutruck.scenario.scenarionet import read_scenarionet
from nutruck.scenario.schema import Area, EgoTrack, Lane, MapData, Metadata, Route, Scenario, Tracks, TrafficLights

ROOT = Path(__file__).resolve().parents[2]
NUSCENES = ROOT / "data" / "scenarionet_nuscenes"

SPEED_LIMITS = (20.0, 9.0, 6.0, 3.0)


def nuscenes_scenes() -> list[Scenario]:
    """The eight shipped nuScenes scenes, in file order."""
    return [read_scenarionet(p)[0] for p in sorted(NUSCENES.glob("*.pkl"))]


def with_speed_limits(scene: Scenario) -> Scenario:
    """``scene`` with a real speed limit on every lane and connector: SPEED_LIMITS[i % 4] for the i-th of its map."""
    lanes = {k: replace(lane, speed_limit=SPEED_LIMITS[i % len(SPEED_LIMITS)], speed_limit_is_default=False)
             for i, (k, lane) in enumerate(scene.map.lanes.items())}
    return replace(scene, map=replace(scene.map, lanes=lanes))


EGO_FUTURE_S = 8.5
"""s of ego record the ``lf-padded`` set adds past each log's end (8 s of future plus one sample's margin)."""


def with_ego_future(scene: Scenario, seconds: float = EGO_FUTURE_S) -> Scenario:
    """``scene`` with the ego's record extended by ``seconds`` at its last valid sample's velocity (heading,
    velocity and size held); the other tracks are invalid and the traffic lights keep their last state there;
    the window does not move."""
    n = int(round(seconds / 0.1))
    e, T = scene.ego, scene.num_steps
    last = int(np.flatnonzero(e.valid)[-1])
    if last != T - 1:
        raise ValueError(f"{scene.id}: the ego's record must reach the log's end to be extended")
    k = np.arange(1, n + 1) * 0.1
    pad = lambda a, v: np.concatenate([a, np.full(n, v, dtype=a.dtype)])  # noqa: E731
    ego = replace(e, x=np.concatenate([e.x, e.x[last] + e.vx[last] * k]), y=np.concatenate([e.y, e.y[last] + e.vy[last] * k]),
                  heading=pad(e.heading, e.heading[last]), vx=pad(e.vx, e.vx[last]), vy=pad(e.vy, e.vy[last]),
                  valid=pad(e.valid, True))
    tr = scene.tracks
    widen = lambda a: np.concatenate([a, np.zeros((a.shape[0], n), a.dtype)], 1)  # noqa: E731
    tracks = replace(tr, x=widen(tr.x), y=widen(tr.y), heading=widen(tr.heading), vx=widen(tr.vx), vy=widen(tr.vy),
                     length=widen(tr.length), width=widen(tr.width), height=widen(tr.height), valid=widen(tr.valid))
    tl = scene.traffic_lights
    lights = replace(tl, states=np.concatenate([tl.states, np.repeat(tl.states[-1:], n, 0)]) if len(tl.states) else tl.states)
    return replace(scene, ego=ego, tracks=tracks, traffic_lights=lights)


STRAIGHT_LANE_WIDTH = 3.5
STRAIGHT_PIECE_M = 100.0
STRAIGHT_PIECES = 6
STRAIGHT_EXPERT_SPEED = 5.0
"""m/s: the expert covers 75 m in the 15 s window, starting 10 m into lane piece ``a1`` (90 m by the log's end)."""


def straight_road(sid: str = "parity:straight-road") -> Scenario:
    """Two lanes along +x from x = -100 m to 500 m (``a<i>`` at y = 0, ``b<i>`` at y = 3.5 m, pieces of 100 m,
    roadblock ``rb<i>`` per piece, joined lane to lane), one drivable area around both, no traffic, a
    Pacifica-sized expert at 5 m/s along y = 0 from x = 10 m (2 s of history, the 15 s window, 3 s more)."""
    lanes = {}
    x0 = -STRAIGHT_PIECE_M
    for name, y in (("a", 0.0), ("b", STRAIGHT_LANE_WIDTH)):
        for i in range(STRAIGHT_PIECES):
            xs = np.linspace(x0 + i * STRAIGHT_PIECE_M, x0 + (i + 1) * STRAIGHT_PIECE_M, 21)
            c = np.stack([xs, np.full_like(xs, y)], 1)
            left, right = c + [0, STRAIGHT_LANE_WIDTH / 2], c - [0, STRAIGHT_LANE_WIDTH / 2]
            other = "b" if name == "a" else "a"
            lanes[f"{name}{i}"] = Lane(
                id=f"{name}{i}", centerline=c, left_boundary=left, right_boundary=right,
                polygon=np.concatenate([left, right[::-1]]), speed_limit=15.0, speed_limit_is_default=False,
                predecessors=(f"{name}{i - 1}",) if i else (),
                successors=(f"{name}{i + 1}",) if i + 1 < STRAIGHT_PIECES else (),
                left_neighbors=(f"{other}{i}",) if name == "a" else (), right_neighbors=(f"{other}{i}",) if name == "b" else (),
                roadblock_id=f"rb{i}")
    x1 = x0 + STRAIGHT_PIECES * STRAIGHT_PIECE_M
    half = STRAIGHT_LANE_WIDTH / 2
    road = Area("road", np.array([[x0, -half], [x1, -half], [x1, STRAIGHT_LANE_WIDTH + half], [x0, STRAIGHT_LANE_WIDTH + half]]))
    T, start = 201, 20  # 2 s of history, the 15 s window, 3 s after it (LogFuturePlanner reads ahead)
    t = (np.arange(T) - start) * 0.1
    x = 10.0 + STRAIGHT_EXPERT_SPEED * t
    ego = EgoTrack(x=x, y=np.zeros(T), heading=np.zeros(T), vx=np.full(T, STRAIGHT_EXPERT_SPEED), vy=np.zeros(T),
                   valid=np.ones(T, bool), length=5.176, width=2.297, height=1.777, rear_axle_to_center=1.461)
    return Scenario(id=sid, map=MapData(lanes=lanes, drivable_areas=[road], name="straight-road"),
                    tracks=Tracks.empty(T), ego=ego, traffic_lights=TrafficLights.empty(T),
                    route=Route(["a1"], ["rb1"], derived=False), goal=np.array([x[-1], 0.0, 0.0]),
                    start_time_us=1_600_000_000_000_000, sim_start_index=start, sim_num_steps=150,
                    metadata=Metadata(source="parity", scene_id="straight-road", city="boston"))
