"""PDM-Closed (nutruck.planning.pdm): the scorer against hand-computed scores, the proposals' IDM quirks, the
emergency brake, and closed-loop behaviour on hand-made scenarios (the straight two-lane road of
engine_scenarios: lane a at y = 0 on the route, lane b at y = 3.5 beside it, not on the route)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from engine_scenarios import pdm_on_shipped_scenes, straight_scenario

from nutruck.control import build_controller
from nutruck.geometry import box_corners
from nutruck.planning import PLANNERS
from nutruck.planning.pdm import PDMClosedPlanner, load_params
from nutruck.planning.pdm.forecast import Forecast
from nutruck.planning.pdm.route import Paths, ScenarioMap, centreline, offset_path
from nutruck.planning.pdm.scorer import comfort, ego_areas, score
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import CARPARK, Area, ObjectType
from nutruck.sim.engine import Simulation, simulate
from nutruck.vehicle.params import BicycleParams

CAR = BicycleParams()
F64 = torch.float64
T1 = 41


# --- the scorer on hand-made proposals ------------------------------------------------------------------------

def _batch():
    return collate([straight_scenario("s")])


def _forecast(objects=(), S=41):
    """Objects: dicts x, y, heading, vx, length, width, agent (constant velocity along x)."""
    O = len(objects)
    t = torch.arange(S, dtype=F64) * 0.2
    center = torch.zeros(1, O, S, 2, dtype=F64)
    L, W, H, V, A = (torch.zeros(1, O, dtype=F64) for _ in range(5))
    agent = torch.zeros(1, O, dtype=torch.bool)
    for i, o in enumerate(objects):
        center[0, i, :, 0] = o["x"] + o.get("vx", 0.0) * t
        center[0, i, :, 1] = o["y"]
        L[0, i], W[0, i], H[0, i], V[0, i] = o.get("length", 4.0), o.get("width", 2.0), o.get("heading", 0.0), abs(o.get("vx", 0.0))
        agent[0, i] = o.get("agent", True)
    corners = box_corners(center, H[..., None].expand(1, O, S), L[..., None].expand(1, O, S), W[..., None].expand(1, O, S))
    return Forecast(torch.arange(O)[None], torch.ones(1, O, dtype=torch.bool), agent, H, V, center, corners, L, W,
                    torch.zeros(1, 0, 3, 2, dtype=F64), torch.zeros(1, 0, 3, dtype=torch.bool), torch.zeros(1, 0, dtype=torch.bool), 2)


def _states(x, y=0.0, heading=0.0, accel=None):
    """``(41, 6)`` rear-axle states along x (m) at the 41 times."""
    x = torch.as_tensor(x, dtype=F64)
    v = torch.cat([torch.diff(x) / 0.1, (x[-1:] - x[-2:-1]) / 0.1])
    s = torch.zeros(T1, 6, dtype=F64)
    s[:, 0], s[:, 1], s[:, 2], s[:, 3] = x, y, heading, v
    if accel is not None:
        s[:, 5] = accel
    return s


def _score(props, objects=()):
    batch = _batch()
    line = np.stack([np.linspace(-100, 500, 61), np.zeros(61), np.zeros(61)], 1)
    paths = Paths([[line]], device="cpu")
    route = batch.lane_on_route.clone()
    states = torch.stack(props)[None]
    size = lambda v: torch.tensor([v], dtype=F64)  # noqa: E731
    return score(states, _forecast(objects), paths, batch, route, size(CAR.length), size(CAR.width), size(CAR.rear_axle_to_center))


def _const(v, x0=0.0):
    return x0 + v * 0.1 * torch.arange(T1, dtype=F64)


def test_scorer_progress_is_normalised_by_the_best_proposal():
    sc = _score([_states(_const(8.0)), _states(_const(4.0))])
    assert sc.progress_raw[0].tolist() == pytest.approx([32.0, 16.0])
    assert sc.progress[0].tolist() == pytest.approx([1.0, 0.5])
    assert sc.score[0].tolist() == pytest.approx([1.0, (5 * 0.5 + 5 + 2) / 12])


def test_scorer_progress_below_a_tenth_of_a_metre_gives_everyone_one_except_zero_multipliers():
    still = _states(_const(0.0005))  # 2 cm in 4 s
    off_road = _states(_const(0.0005), y=-3.0)  # every corner off the lanes: drivable area 0
    sc = _score([still, off_road])
    assert sc.progress_raw[0, 0] < 0.1
    assert sc.drivable_area[0].tolist() == [1.0, 0.0]
    assert sc.progress[0].tolist() == [1.0, 0.0]
    assert sc.score[0].tolist() == pytest.approx([1.0, 0.0])


def test_scorer_drivable_area_and_driving_direction_runs():
    straight = _states(_const(8.0))
    wrong_lane = _states(_const(8.0), y=3.5)  # centre in lane b (off the route) for 32 m: direction 0
    # samples 10 and 11 in lane b: the run sums the steps ending there, hypot(0.8, 3.5) + 0.8 = 4.39 m -> 0.5;
    # samples 10-13: 3.59 + 3 x 0.8 = 5.99 m -> 0.5; samples 10-14: 6.79 m -> 0
    runs = []
    for last in (11, 13, 14):
        s = _states(_const(8.0))
        s[10:last + 1, 1] = 3.5
        runs.append(s)
    sc = _score([straight, wrong_lane, *runs])
    assert sc.driving_direction[0].tolist() == [1.0, 0.0, 0.5, 0.5, 0.0]
    assert sc.drivable_area[0].tolist() == [1.0] * 5
    assert sc.score[0, 1].item() == 0.0
    # progress is normalised after the multipliers: 0.5 x 32 / 32; ttc and comfort hold (the jump is sideways
    # but the heading stays 0)
    assert sc.progress[0, 2].item() == pytest.approx(0.5)
    assert sc.ttc[0, 2].item() == 1.0 and sc.comfort[0, 2].item() == 1.0
    assert sc.score[0, 2].item() == pytest.approx(0.5 * (5 * 0.5 + 5 + 2) / 12)


def test_ego_areas_count_car_parks_as_drivable_and_never_on_route():
    # a car park beside the left lane (lane b's outer edge is y = 5.25): x 0 .. 60, y 5.25 .. 30
    s = straight_scenario("park")
    park = Area("park", np.array([[0.0, 5.25], [60.0, 5.25], [60.0, 30.0], [0.0, 30.0]]) + [s.ego.x[s.sim_start_index], 0.0], CARPARK)
    s.map.drivable_areas.append(park)
    with_parks = collate([s], dtype=F64)
    assert with_parks.drivable_is_carpark[0].tolist() == [False, True]
    without = dataclasses.replace(with_parks, drivable_is_carpark=torch.zeros_like(with_parks.drivable_is_carpark))
    size = lambda v: torch.tensor([v], dtype=F64)  # noqa: E731

    def areas(batch, y):
        st = _states(_const(2.0, 10.0), y=y)[None, None]  # (1, 1, 41, 6), rear axle
        c = st[..., :2] + CAR.rear_axle_to_center * torch.stack([st[..., 2].cos(), st[..., 2].sin()], -1)
        corners = box_corners(c, st[..., 2], size(CAR.length).expand(1, 1, T1), size(CAR.width).expand(1, 1, T1))
        route = batch.lane_on_route.clone()
        multiple, nondrivable, oncoming = ego_areas(c, corners, batch, route)
        return multiple[0, 0], nondrivable[0, 0], oncoming[0, 0]

    # wholly in the car park: drivable with car parks, not without; oncoming either way (no route lane)
    m, nd, on = areas(with_parks, 15.0)
    assert not nd.any() and not m.any() and on.all()
    m, nd, on = areas(without, 15.0)
    assert nd.all() and on.all()
    # across lane b's edge into the car park: two polygons hold corners, none all 4
    m, nd, _ = areas(with_parks, 5.25)
    assert m.all() and not nd.any()
    m, nd, _ = areas(without, 5.25)
    assert not m.any() and nd.all()
    # the planner's scorer: the drivable-area multiplier of a proposal in the car park
    line = np.stack([np.linspace(-100, 500, 61), np.zeros(61), np.zeros(61)], 1)
    states = _states(_const(2.0, 10.0), y=15.0)[None, None]
    for batch, want in ((with_parks, 1.0), (without, 0.0)):
        sc = score(states, _forecast(), Paths([[line]], device="cpu"), batch, batch.lane_on_route.clone(), size(CAR.length),
                   size(CAR.width), size(CAR.rear_axle_to_center))
        assert sc.drivable_area[0, 0].item() == want


def test_scorer_collision_multiplier_static_half_agent_zero_and_first_time():
    fast = _states(_const(8.0))
    # a static object 20 m ahead of the rear axle: the front (rear axle + 3.849 m) reaches its rear (20 - 2) at
    # x = 14.15 -> t = 1.77 s, first contact at step 18
    sc = _score([fast], [dict(x=20.0, y=0.0, agent=False)])
    assert sc.no_collision[0, 0].item() == 0.5
    assert sc.collision_time[0, 0].item() == pytest.approx(1.8)
    sc = _score([fast], [dict(x=20.0, y=0.0, agent=True)])  # a stopped vehicle: STOPPED_TRACK, at fault, 0
    assert sc.no_collision[0, 0].item() == 0.0
    assert sc.score[0, 0].item() == 0.0
    # a vehicle driving away faster than the ego: no contact
    sc = _score([fast], [dict(x=20.0, y=0.0, vx=10.0)])
    assert sc.no_collision[0, 0].item() == 1.0 and math.isinf(sc.collision_time[0, 0].item())
    # hit from behind (the ego stopped, a vehicle runs into it): not at fault
    stop = _states(torch.zeros(T1, dtype=F64))
    sc = _score([stop], [dict(x=-12.0, y=0.0, vx=5.0)])
    assert sc.no_collision[0, 0].item() == 1.0


def test_scorer_ttc_counts_an_object_the_ego_would_reach_within_0_9_s():
    # the ego brakes from 8 m/s to a stop 1.2 m before a static object: no collision, but the box moved on at
    # its speed for 0.3 - 0.9 s meets the object
    v = torch.clamp(8.0 - 4.0 * 0.1 * torch.arange(T1, dtype=F64), min=0.0)
    x = torch.cat([torch.zeros(1, dtype=F64), torch.cumsum(v[:-1] * 0.1, 0)])
    front_stop = x[-1].item() + CAR.rear_axle_to_center + CAR.length / 2
    ttc_hit = _states(x, accel=torch.full((T1,), -4.0, dtype=F64))
    sc = _score([ttc_hit], [dict(x=front_stop + 1.2 + 2.0, y=0.0, agent=False)])
    assert sc.no_collision[0, 0].item() == 1.0
    assert sc.ttc[0, 0].item() == 0.0
    # the same object 10 m further: no ttc violation
    sc = _score([ttc_hit], [dict(x=front_stop + 12.0, y=0.0, agent=False)])
    assert sc.ttc[0, 0].item() == 1.0


def test_scorer_comfort_bounds():
    ok = _states(_const(8.0))
    hard = _states(_const(8.0), accel=torch.full((T1,), -5.0, dtype=F64))  # below -4.05
    sway = _states(_const(8.0))
    sway[:, 2] = 0.2 * torch.sin(torch.arange(T1, dtype=F64))  # yaw rate about 0.2 rad / 0.1 s
    c = comfort(torch.stack([ok, hard, sway]), 0.1)
    assert c.tolist() == [True, False, False]
    sc = _score([ok, hard])
    assert sc.comfort[0].tolist() == [1.0, 0.0]
    assert sc.score[0, 1].item() == pytest.approx((5 * 1 + 5 * 1 + 0) / 12)


# --- the planner ----------------------------------------------------------------------------------------------

def _obs(scenario, vehicle="car"):
    batch = collate([scenario] if not isinstance(scenario, list) else scenario)
    sim = Simulation(batch, PDMClosedPlanner(), build_controller("lqr" if vehicle == "car" else "ilqr"), "nonreactive", vehicle)
    return batch, sim.observe()


def test_registered_and_configured():
    assert PLANNERS["pdm-closed"] is PDMClosedPlanner
    p = load_params()
    assert p.num_proposals == 15 and p.acceleration_exponent == 10 and p.trajectory_poses == 80


def test_first_step_quirk_and_idm_unroll():
    batch, obs = _obs(straight_scenario("q", speed=5.0))
    pl = PDMClosedPlanner()
    pl.reset(batch)
    out = pl.plan(obs)
    un = pl.last["unroll"]
    assert torch.all(un.lead[:, :, 1] == 0)  # t = 1 copies the all-zero row of t = 0
    # t = 1: gap clamped to 1 m, s* = 1 + 5 x 1.5 = 8.5 -> 1.5 (1 - (5 / v0)^10 - 72.25) clipped to -3
    assert torch.allclose(un.speed[0, :, 1], torch.full((15,), 5.0 - 0.3, dtype=F64))
    # t = 2: free road (the path's end), the policies accelerate towards their targets
    assert torch.allclose(un.lead[0, :, 2, 2], torch.full((15,), CAR.length / 2, dtype=F64))
    assert out.shape == (1, 80, 3) and torch.isfinite(out).all()


def _stale_row(has, sets_v, v, rear_length):
    """tuplan_garage's leading-agent row as its generator leaves it per proposal: one row per path and search,
    filled proposal after proposal, a leader writing the speed (not a red light's), a free road the rear length."""
    speed, rear, out = 0.0, 0.0, []
    for h, s, vv in zip(has, sets_v, v):
        if h and s:
            speed = vv
        if not h:
            rear = rear_length
        out.append((speed, rear))
    return out


def test_leader_speed_and_rear_length_carry_over_the_proposals_of_a_path_as_in_tuplan_garage():
    """A proposal on a free road after one with a leader keeps that leader's speed, a red light sets none, and a
    leader after a free road keeps the free road's rear length; each path's row starts afresh (scene-0757 parted
    from tuplan_garage at step 41 without this)."""
    batch, obs = _obs(straight_scenario("q", speed=5.0))
    pl = PDMClosedPlanner()
    pl.reset(batch)
    pl.plan(obs)
    un = pl.last["unroll"]
    g = torch.Generator().manual_seed(0)
    has = torch.rand(1, 15, generator=g) < 0.5
    red = torch.rand(1, 15, generator=g) < 0.3
    has[0, :5] = torch.tensor([True, False, True, False, False])  # a leader, free, a leader, free, free
    red[0, :5] = torch.tensor([False, False, True, False, False])  # the second leader is a red light
    v = torch.rand(1, 15, generator=g, dtype=F64) * 10
    vel, rear = un._carried(has, has & ~red, v, 5)
    half = float(un.ego_length[0]) / 2
    for k in range(3):
        sl = slice(5 * k, 5 * k + 5)
        want = _stale_row(has[0, sl].tolist(), (~red[0, sl]).tolist(), v[0, sl].tolist(), half)
        assert vel[0, sl].tolist() == [w[0] for w in want] and rear[0, sl].tolist() == [w[1] for w in want]
    assert vel[0, :5].tolist() == [v[0, 0].item()] * 5  # the red light and the free roads keep the first speed
    assert rear[0, :5].tolist() == [0.0] + [half] * 4  # the red light after a free road keeps its rear length
    # one proposal alone (the best one's extension to 8 s): its own values
    vel1, rear1 = un._carried(has[:, :1], has[:, :1], v[:, :1], 1)
    assert vel1.item() == v[0, 0].item() and rear1.item() == 0.0


def test_emergency_brake_fires_under_its_rule_only():
    obstacle = [dict(x=6.5, y=0.0, vx=0.0, type=int(ObjectType.VEHICLE))]  # 1.3 m ahead of the front
    for speed, fires in ((3.0, True), (6.0, False)):
        batch, obs = _obs(straight_scenario("b", speed=speed, objects=obstacle))
        pl = PDMClosedPlanner()
        pl.reset(batch)
        out = pl.plan(obs)
        sc, best = pl.last["scores"], pl.last["best"]
        assert sc.collision_time[0, best[0]].item() <= 2.0
        assert bool(pl.last["brake"][0]) is fires
        if fires:
            v_c = 1.1 * (speed + max(-10 * speed, -4.05))
            tau = 0.1 * torch.arange(1, 81, dtype=F64)
            assert torch.allclose(out[0, :, 0].double(), obs.ego_xy[0, 0].double() + v_c * tau, atol=1e-4)
            assert torch.allclose(out[0, :, 1].double(), torch.zeros(80, dtype=F64), atol=1e-4)
    batch, obs = _obs(straight_scenario("n", speed=3.0))  # nothing ahead: no brake
    pl = PDMClosedPlanner()
    pl.reset(batch)
    pl.plan(obs)
    assert not bool(pl.last["brake"][0])


def _run(scenarios, vehicle="car", controller="lqr"):
    batch = collate(scenarios)
    pl = PDMClosedPlanner()
    h = simulate(batch, pl, build_controller(controller), challenge="nonreactive", vehicle=vehicle)
    return batch, h


def _min_gap(h, xy, length=4.5, width=2.0):
    """Whether the ego box ever overlaps an object box at ``xy`` (T, 2), heading 0."""
    from nutruck.geometry import boxes_overlap
    ec = box_corners(h.ego_xy[0].double(), h.ego_heading[0].double(), h.ego_size[0, 0].double(), h.ego_size[0, 1].double())
    oc = box_corners(xy, torch.zeros(len(xy), dtype=F64), torch.tensor(length, dtype=F64), torch.tensor(width, dtype=F64))
    return boxes_overlap(ec, oc).any().item()


def test_takes_the_offset_proposal_around_a_static_obstacle_half_in_its_lane():
    obstacle = dict(x=40.0, y=-1.4, vx=0.0, length=4.0, width=2.0, type=int(ObjectType.GENERIC_OBJECT))
    s = straight_scenario("o", speed=8.0, objects=[obstacle])
    s.sim_num_steps = 70
    batch, h = _run([s])
    x, y = h.ego_xy[0, :, 0].double(), h.ego_xy[0, :, 1].double()
    assert torch.isfinite(h.plan).all()
    assert x[-1] > 50.0  # passed it (its front at x = 42, the ego's rear 2.6 m behind its centre)
    passing = (x > 34.0) & (x < 46.0)
    assert y[passing].min() > 0.6  # on the +1 m path while beside it
    assert not _min_gap(h, torch.tensor([[40.0, -1.4]], dtype=F64).expand(len(x), 2), 4.0, 2.0)


def test_brakes_for_a_cut_in():
    T = 171
    t = (np.arange(T) - 20) * 0.1
    # a vehicle in lane b, 14 m ahead at 5 m/s, moves into lane a over 1.5 s from the window's start
    xa = 14.0 + 5.0 * np.clip(t, 0, None)
    ya = np.where(t < 0, 3.5, np.where(t < 1.5, 3.5 - 3.5 * t / 1.5, 0.0))
    ha = np.where((t >= 0) & (t < 1.5), -math.atan2(3.5 / 1.5, 5.0), 0.0)
    cut = dict(x=xa, y=ya, heading=ha, vx=5.0 * np.cos(ha), vy=5.0 * np.sin(ha), type=int(ObjectType.VEHICLE))
    s, f = straight_scenario("c", speed=10.0, objects=[cut]), straight_scenario("f", speed=10.0)
    s.sim_num_steps = f.sim_num_steps = 40
    _, h = _run([s])
    _, free = _run([f])
    v = torch.linalg.norm(h.ego_vel[0], dim=-1)
    v_free = torch.linalg.norm(free.ego_vel[0], dim=-1)
    assert v[:40].min() < 7.0 < v_free[:40].min()
    assert not _min_gap(h, torch.tensor(np.stack([xa, ya], 1)[20:20 + h.ego_xy.shape[1]], dtype=F64))


def test_batch_of_mixed_equals_each_alone():
    scen = [
        straight_scenario("m0", speed=8.0, objects=[dict(x=40.0, y=-1.4, vx=0.0, type=int(ObjectType.GENERIC_OBJECT))]),
        straight_scenario("m1", speed=12.0, objects=[dict(x=30.0, y=0.0, vx=6.0, type=int(ObjectType.VEHICLE)),
                                                      dict(x=10.0, y=3.5, vx=9.0, type=int(ObjectType.VEHICLE))]),
        straight_scenario("m2", speed=4.0),
    ]
    for s in scen:
        s.sim_num_steps = 20
    _, together = _run(scen)
    for b, s in enumerate(scen):
        _, alone = _run([s])
        assert torch.allclose(together.ego_xy[b], alone.ego_xy[0], atol=1e-5)
        assert torch.isfinite(alone.plan).all()


def test_truck_runs_with_its_own_footprint():
    s = straight_scenario("t", speed=8.0)
    s.sim_num_steps = 20
    batch, obs = _obs(s, vehicle="det")
    pl = PDMClosedPlanner()
    pl.reset(batch)
    out = pl.plan(obs)
    assert torch.isfinite(out).all()
    assert obs.ego_size[0, 0] > 7.0  # the truck's box, scored as the truck
    st = pl.last["states"]
    h = obs.ego_heading[0].double()
    rear = obs.ego_xy[0].double() - obs.rear_axle_to_center[0].double() * torch.stack([torch.cos(h), torch.sin(h)])
    assert torch.allclose(st[0, :, 0, :2].double(), rear.expand(15, 2))


def test_stops_before_a_red_route_connector_and_passes_a_green_one():
    from engine_scenarios import light_states

    from nutruck.scenario.schema import TrafficLightState

    ends = {}
    for state in (TrafficLightState.RED, TrafficLightState.GREEN):
        # lane a2 (x = 100 .. 200) made a connector with a light; the ego starts at x = 60, 40 m before it
        s = straight_scenario("l", speed=8.0, lights={"a2": light_states(171, state)}, ego_x0=60.0)
        s.map.lanes["a2"].is_connector = True
        s.sim_num_steps = 60
        _, h = _run([s])
        assert torch.isfinite(h.plan).all()
        ends[state] = h.ego_xy[0, :, 0].max().item()  # local frame: the connector starts at x = 40
    front = CAR.length / 2  # box centre to front bumper
    assert 25.0 < ends[TrafficLightState.RED] < 40.0 - front
    assert ends[TrafficLightState.GREEN] > 45.0


# --- parity details with tuplan_garage --------------------------------------------------------------------------

class _Lanes:
    """Two lanes' centrelines, as ``ScenarioMap`` holds them (its ``headings``: the segment leaving each vertex,
    the last vertex repeating the one before)."""

    headings = ScenarioMap.headings

    def __init__(self, *lines):
        self.lines = [np.asarray(x, dtype=float) for x in lines]


def test_centreline_keeps_each_lanes_discrete_path_and_the_shared_vertex_twice():
    """tuplan_garage's centreline is the lanes' discrete paths concatenated: the joint vertex twice, once with
    each lane's heading; so the heading is the first lane's up to the joint and an offset path steps there."""
    m = _Lanes([[0, 0], [5, 0], [10, 0]], [[10, 0], [15, 5], [20, 10]])
    c = centreline(m, [0, 1])
    assert c.shape == (6, 3)
    np.testing.assert_allclose(c[2, :2], c[3, :2])
    np.testing.assert_allclose(c[:, 2], [0, 0, 0, math.pi / 4, math.pi / 4, math.pi / 4])
    off = offset_path(c, 2.0)
    np.testing.assert_allclose(off[2, :2], [10, 2], atol=1e-12)  # the first lane's normal at its end
    np.testing.assert_allclose(off[3, :2], [10 - 2 * math.sqrt(0.5), 2 * math.sqrt(0.5)], atol=1e-12)  # the next's
    paths = Paths([[c, off]], device="cpu")
    h = paths.interpolate(torch.tensor([[[7.5, 9.99]]], dtype=F64).expand(1, 2, 2))[0, 0, :, 2]
    assert float(h.abs().max()) < 1e-12  # the first lane's last segment keeps its heading up to the joint


def _tuplan_banded(n):
    """tuplan_garage's ``_make_banded_difference_matrix`` (batch_lqr_utils.py) as written."""
    d = np.zeros((n, n + 1))
    d[:, 1:] = np.eye(n)
    d[:, :-1] = -np.eye(n)
    return d


def test_proposal_speed_fit_is_tuplan_garages_with_its_difference_matrix():
    """PDM's batched tracker fits the proposals' speed with tuplan_garage's difference matrix (its second slice
    assignment overwrites the +1s: the accelerations themselves are penalised): the fit equals the least squares
    with that matrix, and differs from the devkit tracker's (true differences) on a braking proposal."""
    from nutruck.control.config import controller_params
    from nutruck.control.lqr import LQRParams, _banded, fit_profiles

    np.testing.assert_array_equal(_banded(6, F64, "cpu", tuplan=True).numpy(), _tuplan_banded(6))
    lqr = controller_params("lqr", LQRParams)
    M, dt = 40, 0.1
    t = np.arange(M + 1) * dt
    s = 8.0 * t - 0.5 * 3.0 * t ** 2  # braking at 3 m/s^2 from 8 m/s along a heading of 0.3 rad
    poses = np.stack([s * math.cos(0.3), s * math.sin(0.3), np.full_like(s, 0.3)], 1)
    d = np.diff(poses[:, :2], axis=0).reshape(-1)
    col = np.tile([math.cos(0.3), math.sin(0.3)], M)
    A = np.repeat(col[:, None] * dt ** 2, M, axis=1)
    A[:, 0] = col * dt
    A[np.repeat(np.triu(np.ones((M, M), bool), 1), 2, axis=0)] = 0.0
    R = np.concatenate([np.zeros((M - 2, 1)), _tuplan_banded(M - 2)], 1)
    x = np.linalg.pinv(A.T @ A + lqr.jerk_penalty * R.T @ R) @ A.T @ d
    want = x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * dt)])
    got, _ = fit_profiles(torch.as_tensor(poses)[None], lqr, tuplan=True)
    np.testing.assert_allclose(got[0].numpy(), want, atol=1e-9)
    devkit, _ = fit_profiles(torch.as_tensor(poses)[None], lqr)
    assert float((devkit[0] - got[0]).abs().max()) > 1e-3


def test_scenario_map_reads_the_maps_own_vertices():
    """PDM's lanes are the map's own vertices (nuPlan's discrete paths), not the batch's fitted centrelines: on
    the straight road the fitted lanes keep their 2 end points, the map's have 21 vertices, and the centreline,
    the starting lane's and the route correction's nearest vertex are read on those."""
    batch = _batch()
    m = ScenarioMap(batch, 0)
    for i in range(len(m.valid)):
        if m.valid[i]:
            np.testing.assert_array_equal(m.lines[i], batch.lane_centerline_source[0][i])
    i = int(np.flatnonzero(m.valid)[0])
    assert len(m.lines[i]) == 21 and int(batch.lane_point_valid[0, i].sum()) == 2
    d, _ = m.nearest_vertex(i, m.lines[i][10] + [0.2, 0.0])
    assert d == pytest.approx(0.2)


def test_drivable_area_map_is_the_roadblocks_near_the_ego():
    """tuplan_garage's drivable-area map: every lane of the roadblocks whose polygon meets the square of half side
    map_radius around the ego centre; on the straight road (roadblocks of 100 m, lanes at y = 0 and 3.5) a box
    crossing lane a's edges only (no vertex inside) takes a, and lane b of the same roadblock with it; a corner
    beyond the map is off the drivable area."""
    from nutruck.planning.pdm.scorer import ego_areas, lanes_near

    batch = collate([straight_scenario("s")], dtype=F64)
    got = lanes_near(batch, torch.tensor([[50.0, -8.0]], dtype=F64), 8.0)[0]
    rb = batch.lane_roadblock[0]
    assert got.tolist() == ((rb == 1) & batch.lane_valid[0]).tolist()
    near = lanes_near(batch, torch.tensor([[0.0, 0.0]], dtype=F64), 50.0)
    pts = torch.tensor([[120.0, 0.0], [20.0, 0.0]], dtype=F64)[None, :, None]  # (1, 2, 1, 2): beyond, within
    corners = pts[..., None, :].expand(1, 2, 1, 4, 2)
    _, off_all, _ = ego_areas(pts, corners, batch, batch.lane_on_route)
    _, off_near, _ = ego_areas(pts, corners, batch, batch.lane_on_route, near)
    assert off_all[0, :, 0].tolist() == [False, False] and off_near[0, :, 0].tolist() == [True, False]


def test_corridor_test_is_shapelys_square_capped_buffer_on_the_shipped_scenes():
    """The leading-agent search's corridor test (proposals.Unroll._box_corridor_all) against tuplan_garage's rule:
    the path's substring from the start progress to ``s1`` buffered by half the ego width with square caps, an
    object counting where its box intersects it; only boxes within 5 mm of the buffer's boundary may differ
    (shapely's round joins are polygons)."""
    import shapely
    from shapely.ops import substring

    planner, batch = pdm_on_shipped_scenes(2)
    un = planner.last["unroll"]
    inside, _ = un._box_corridor_all()
    fc, paths = un.fc, un.paths
    hits = checked = near = 0
    for b in range(un.B):
        for k in range(un.K):
            v = paths.valid[b, k]
            xy = paths.xyh[b, k, v, :2].numpy()
            cum = paths.cum[b, k, v].numpy()
            line = shapely.LineString(xy)
            s0, s1 = float(un.s0[b, k]) - cum[0], float(un.s1[b, k]) - cum[0]
            corr = substring(line, s0, s1).buffer(float(un.half[b, 0]), cap_style="square")
            for o in torch.nonzero(fc.valid[b]).flatten().tolist():
                for t in (0, fc.center.shape[2] - 1):
                    poly = shapely.Polygon(fc.corners[b, o, t].numpy())
                    want = corr.intersects(poly)
                    got = bool(inside[b, k, o, t])
                    checked += 1
                    hits += want
                    if got != want:
                        assert corr.boundary.distance(poly) < 5e-3, (b, k, o, t, want)
                        near += 1
    assert hits > 50 and checked > hits
    assert near <= max(1, hits // 100)
