"""nuPlan's IDM planner (``nutruck.planning.idm``) on hand-made scenarios, closed loop with the car and nuPlan's LQR.

Expected values (parameters of ``planners.yaml``, section ``idm``: s0 = 1 m, T = 1.5 s, a = 1, b = 3 m/s^2):

* behind a stopped car the plan comes to rest where the IDM acceleration is 0 at v = 0: ``1 - (s* / s)^2 = 0`` with
  ``s* = s0 + v T + ... = s0``, so at a bumper-to-bumper gap (polygon distance) of ``s0 = 1.0 m`` (to 1 cm).  The
  closed loop stops nearer (0.47 m here): the tracker lags the plan, and below s0 the IDM no longer brakes (its gap
  is clamped to s0) while each plan still advances by the current speed's first Euler step; it never reverses;
* before a RED connector on the route the same, the connector's polygon being the obstacle: the plan's front bumper
  rests s0 before the connector's start, the ego's between that and the connector;
* through a junction the path takes the connector of the route's roadblocks, not the straighter one beside it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from engine_scenarios import LANE_WIDTH, PACIFICA, make_tracks, straight_scenario

from nutruck.control.lqr import LQRController
from nutruck.planning import PLANNERS
from nutruck.planning.idm import IDMPlanner, box_box_distance
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import (
    DT,
    HISTORY_STEPS,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    Route,
    Scenario,
    TrafficLights,
    TrafficLightState,
)
from nutruck.sim.engine import simulate

S0 = 1.0  # planners.yaml idm.min_gap_to_lead_agent


def _lane(lid, centre, successors=(), predecessors=(), roadblock=None, connector=False, limit=15.0):
    c = np.asarray(centre, float)
    d = np.gradient(c, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
    left, right = c + n * LANE_WIDTH / 2, c - n * LANE_WIDTH / 2
    return Lane(id=lid, centerline=c, left_boundary=left, right_boundary=right, polygon=np.concatenate([left, right[::-1]]),
                speed_limit=limit, speed_limit_is_default=False, is_connector=connector, successors=tuple(successors),
                predecessors=tuple(predecessors), roadblock_id=roadblock or f"rb-{lid}")


def junction_map() -> MapData:
    """A lane along +x to x = 0, then two connectors: straight on to ``east`` (x = 20 .. 120) or a left quarter
    circle of radius 20 to ``north`` (x = 20, y = 20 .. 120); each connector a roadblock of its own."""
    xs = np.linspace(-150, 0, 31)
    th = np.linspace(0, np.pi / 2, 31)
    lanes = [
        _lane("in", np.stack([xs, 0 * xs], 1), successors=("c_straight", "c_left")),
        _lane("c_straight", np.stack([np.linspace(0, 20, 11), np.zeros(11)], 1), ("east",), ("in",), connector=True),
        _lane("c_left", np.stack([20 * np.sin(th), 20 * (1 - np.cos(th))], 1), ("north",), ("in",), connector=True),
        _lane("east", np.stack([np.linspace(20, 220, 41), np.zeros(41)], 1), (), ("c_straight",)),
        _lane("north", np.stack([np.full(41, 20.0), np.linspace(20, 220, 41)], 1), (), ("c_left",)),
    ]
    return MapData(lanes={lane.id: lane for lane in lanes}, name="junction")


def junction_scenario(sid="junction", turn=False, speed=8.0, red=False, x0=-60.0) -> Scenario:
    T = HISTORY_STEPS + 151
    t = (np.arange(T) - HISTORY_STEPS) * DT
    x = x0 + speed * t
    ego = EgoTrack(x=x, y=np.zeros(T), heading=np.zeros(T), vx=np.full(T, speed), vy=np.zeros(T), valid=np.ones(T, bool), **PACIFICA)
    via = "c_left" if turn else "c_straight"
    out = "north" if turn else "east"
    lights = TrafficLights.empty(T)
    if red:
        lights = TrafficLights([via], np.full((T, 1), TrafficLightState.RED, np.int8))
    return Scenario(id=sid, map=junction_map(), tracks=make_tracks(T, []), ego=ego, traffic_lights=lights,
                    route=Route(["in", via, out], ["rb-in", f"rb-{via}", f"rb-{out}"], derived=False), goal=None,
                    start_time_us=0, sim_start_index=HISTORY_STEPS, sim_num_steps=150,
                    metadata=Metadata(source="test", scene_id=sid))


def stopped_car_scenario(sid="stopped-car", car_x=60.0) -> Scenario:
    return straight_scenario(sid, speed=8.0, objects=[dict(x=car_x, y=0.0, heading=0.0, vx=0.0, length=4.5, width=2.0)],
                             sim_steps=150)


def run(scenes, planner=None, dtype=torch.float64):
    batch = collate(scenes, dtype=dtype)
    planner = planner or IDMPlanner()
    h = simulate(batch, planner, LQRController(), challenge="nonreactive", vehicle="car")
    return batch, h, planner


def last(h, b):
    n = int(h.sample_valid[b].sum()) - 1
    return n, h.ego_xy[b, n], h.ego_heading[b, n], torch.linalg.norm(h.ego_vel[b, n])


def test_registered():
    assert PLANNERS["idm"] is IDMPlanner
    assert isinstance(PLANNERS["idm"](), IDMPlanner)


def _gap_to_car(h, batch, xy, hd, car_x=60.0):
    """Polygon distance of ego boxes at ``xy`` ``(..., 2)``, ``hd`` to the stopped car of :func:`stopped_car_scenario`."""
    f = dict(dtype=xy.dtype)
    xy, hd = xy.reshape(-1, 2), hd.reshape(-1)
    n = xy.shape[0]
    car = torch.tensor([car_x - batch.origin[0, 0], -batch.origin[0, 1]], **f).expand(n, 1, 2)
    return box_box_distance(xy, hd, h.ego_size[:1, 0].expand(n), h.ego_size[:1, 1].expand(n), car, torch.zeros(n, 1, **f),
                            torch.full((n, 1), 4.5, **f), torch.full((n, 1), 2.0, **f))[:, 0]


def test_stops_behind_a_stopped_car_at_the_minimum_gap():
    batch, h, _ = run([stopped_car_scenario()])
    # the plan itself comes to rest at the IDM equilibrium s0 (bumper to bumper) while the ego is still far
    ends = _gap_to_car(h, batch, h.plan[0, 30:70, -1, :2], h.plan[0, 30:70, -1, 2])
    torch.testing.assert_close(ends, torch.full_like(ends, S0), rtol=0, atol=0.01)
    # closed loop: the tracker arrives late (it creeps on below s0, where the IDM no longer brakes but never
    # reverses) and stops without touching
    n, xy, hd, v = last(h, 0)
    gap = float(_gap_to_car(h, batch, xy, hd)[0])
    assert float(v) < 0.05
    assert 0.3 <= gap <= S0, gap
    assert not bool(h.failed.any())


def test_stops_before_a_red_connector():
    batch, h, _ = run([junction_scenario("red", red=True)])
    half = 0.5 * float(h.ego_size[0, 0])
    # the plan rests with its front bumper s0 before the connector (which starts at x = 0)
    fronts = h.plan[0, 35:55, -1, 0] + batch.origin[0, 0] + half
    torch.testing.assert_close(fronts, torch.full_like(fronts, -S0), rtol=0, atol=0.01)
    # closed loop: stops before it (creeping on below s0 as behind a car)
    n, xy, hd, v = last(h, 0)
    front = float(xy[0]) + batch.origin[0, 0] + half
    assert float(v) < 0.05
    assert -S0 <= front <= -0.2, front
    # with the light green (no light) it drives through
    batch, h, _ = run([junction_scenario("green")])
    assert float(h.ego_xy[0, -1, 0]) + batch.origin[0, 0] > 40.0


@pytest.mark.parametrize("turn", [False, True])
def test_follows_the_route_through_the_junction(turn):
    batch, h, planner = run([junction_scenario(turn=turn)])
    lanes = [batch.lane_ids[0][i] for i in planner.route.lanes[0]]
    assert lanes[:3] == (["in", "c_left", "north"] if turn else ["in", "c_straight", "east"])
    end = h.ego_xy[0, -1].numpy() + batch.origin[0]
    if turn:
        assert end[1] > 25.0 and abs(end[0] - 20.0) < 0.5  # on the north lane
    else:
        assert end[0] > 25.0 and abs(end[1]) < 0.5


def test_never_plans_backwards_and_is_finite():
    scenes = [stopped_car_scenario(), junction_scenario("red", red=True), junction_scenario("turn", turn=True)]
    batch, h, _ = run(scenes)
    plan = h.plan  # (B, N, H, 3) box-centre poses
    assert torch.isfinite(plan).all()
    anchor_free = plan[:, :, 1:, :2] - plan[:, :, :-1, :2]
    u = torch.stack([torch.cos(plan[:, :, :-1, 2]), torch.sin(plan[:, :, :-1, 2])], -1)
    along = (anchor_free * u).sum(-1)
    valid = h.sample_valid[:, :-1, None].expand_as(along)
    assert float(along[valid].min()) >= -1e-9


def test_batch_equals_each_scenario_alone():
    scenes = [stopped_car_scenario(), junction_scenario("red", red=True), junction_scenario("turn", turn=True),
              straight_scenario("free", speed=5.0, sim_steps=150)]
    _, together, _ = run(scenes)
    for b, s in enumerate(scenes):
        _, alone, _ = run([s])
        n = int(alone.sample_valid[0].sum())
        torch.testing.assert_close(together.plan[b, : n - 1], alone.plan[0, : n - 1], rtol=0, atol=1e-9)
        torch.testing.assert_close(together.ego_xy[b, :n], alone.ego_xy[0, :n], rtol=0, atol=1e-9)


def test_free_road_target_velocity_is_the_lane_limit():
    # 15 m/s limit on the straight road: the ego at 8 m/s speeds up towards it (and never past it)
    _, h, planner = run([straight_scenario("free", speed=8.0, sim_steps=150)])
    assert float(planner.route.v0[0]) == pytest.approx(15.0)
    v = torch.linalg.norm(h.ego_vel[0], dim=-1)
    assert float(v[-1]) > 12.0 and float(v.max()) < 15.0 + 0.2


def test_truck_uses_its_own_footprint_and_section():
    from nutruck.control import build_controller

    batch = collate([stopped_car_scenario()], dtype=torch.float64)
    planner = IDMPlanner()
    h = simulate(batch, planner, build_controller("pure-pursuit"), challenge="nonreactive", vehicle="det")
    assert float(h.ego_size[0, 0]) > 7.0  # the truck
    # its plan stops at s0 from the truck's own front bumper
    p = planner.params_for("det")
    ends = _gap_to_car(h, batch, h.plan[0, 30:60, -1, :2], h.plan[0, 30:60, -1, 2])
    torch.testing.assert_close(ends, torch.full_like(ends, p.min_gap_to_lead_agent), rtol=0, atol=0.02)
    n, xy, hd, v = last(h, 0)
    assert float(_gap_to_car(h, batch, xy, hd)[0]) > 0.2 and float(v) < 0.5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_c_step_equals_the_torch_step(monkeypatch, dtype):
    # the whole step in C (progress, filter, 16 steps, poses; the observation read in its dtype) against the torch
    # code, closed loop: equal up to rounding (float32: the plans rounded to float32, then tracked)
    from nutruck import _kernels

    scenes = [stopped_car_scenario(), junction_scenario("red", red=True), junction_scenario("turn", turn=True)]
    before = _kernels.taken()["idm_planner"]
    _, fast, _ = run(scenes, dtype=dtype)
    if _kernels.library() is not None:
        assert _kernels.taken()["idm_planner"] > before  # the kernel really ran
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    _, ref, _ = run(scenes, dtype=dtype)
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(fast.plan, ref.plan, rtol=0, atol=tol)
    torch.testing.assert_close(fast.ego_xy, ref.ego_xy, rtol=0, atol=tol)
