"""The closed-loop engine: tracking, masks and shapes, substep records, the three challenges, IDM agents,
failures, the car reference and log playback, float64."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from engine_scenarios import PACIFICA, light_states, straight_scenario

from nutruck.control import CONTROLLERS, LogPlaybackController, PurePursuitController
from nutruck.datatypes import CHALLENGES
from nutruck.datatypes.interfaces import MIN_HORIZON, ActionPlanner, TrajectoryPlanner
from nutruck.planning import PLANNERS, ConstantVelocityPlanner, ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import DT, HISTORY_STEPS, ObjectType, TrafficLightState
from nutruck.sim.engine import Simulation, expert_history, simulate
from nutruck.vehicle.det import DETModel
from nutruck.vehicle.params import load_params

K0 = HISTORY_STEPS  # sim_start of the hand-made scenarios
R = PACIFICA["rear_axle_to_center"]  # the recorded car's box centre ahead of its rear axle


def run(batch, planner=None, **kw):
    """Closed loop with the expert (default) tracked by pure pursuit (default), or an action planner alone."""
    planner = planner or ExpertPlanner()
    if isinstance(planner, TrajectoryPlanner):
        kw.setdefault("controller", PurePursuitController())
    return simulate(batch, planner, **kw)


def recorded_rear_axle(batch, b, n):
    """The recorded ego's rear axle over the window (where the truck's box centre is placed)."""
    h = batch.ego_heading[b, K0 : K0 + n]
    return batch.ego_xy[b, K0 : K0 + n] - R * torch.stack([torch.cos(h), torch.sin(h)], -1)


def circle_scenario(radius: float, speed: float, sid: str = "circle", sim_steps: int | None = None):
    """The recorded rear axle on a left-hand circle from the origin."""
    s = straight_scenario(sid, speed=speed, sim_steps=sim_steps)
    t = (np.arange(s.num_steps) - K0) * DT
    th = speed * t / radius
    rx, ry = radius * np.sin(th), radius * (1 - np.cos(th))
    s.ego.x, s.ego.y, s.ego.heading = rx + R * np.cos(th), ry + R * np.sin(th), th
    w = speed / radius
    s.ego.vx = speed * np.cos(th) - w * R * np.sin(th)
    s.ego.vy = speed * np.sin(th) + w * R * np.cos(th)
    return s


# ----- tracking -----------------------------------------------------------------------------------------------


def test_expert_pure_pursuit_tracks_a_straight_road_to_the_end():
    batch = collate([straight_scenario(speed=8.0)])
    h = run(batch)
    assert not h.failed.any()
    ref = recorded_rear_axle(batch, 0, 151)
    err = torch.linalg.norm(h.ego_xy[0] - ref, dim=-1)
    assert err.max() < 0.05
    assert h.ego_xy[0, -1, 0] == pytest.approx(ref[-1, 0].item(), abs=0.05)  # reached the end: 120 m
    assert h.ego_xy[0, -1, 0] > 115


def test_first_sample_acceleration_is_the_trucks_own_and_the_drive_is_comfortable():
    """Following a steadily accelerating expert: the acceleration recorded at sample 0 is the truck's own
    at the start (not 0), so the comfort metrics see no spurious jerk there."""
    from nutruck.metrics import compute_metrics

    batch = collate([straight_scenario(speed=5.0, accel=1.0, num_steps=121, sim_steps=100)])
    h = run(batch)
    assert h.ego_accel[0, 0, 0].item() > 0.5
    assert h.ego_accel[0, 0, 0].item() == pytest.approx(h.ego_accel[0, 1, 0].item(), abs=0.3)
    m = compute_metrics(h, batch)
    assert m["ego_lon_jerk"].item() == 1.0 and m["ego_jerk"].item() == 1.0 and m["ego_is_comfortable"].item() == 1.0


def test_expert_pure_pursuit_tracks_a_curve_and_loads_the_wheels():
    batch = collate([circle_scenario(40.0, 8.0)])
    h = run(batch)
    ref = recorded_rear_axle(batch, 0, 151)
    err = torch.linalg.norm(h.ego_xy[0] - ref, dim=-1)
    assert err[30:].mean() < 0.3 and err.max() < 0.8
    ay = h.ego_accel[0, 50:, 1].mean().item()
    assert ay == pytest.approx(8.0**2 / 40.0, rel=0.05)  # physical lateral acceleration
    # turning left loads the right wheels (even indices 1, 3, 5)
    fz = h.wheel_load[0, 500:]
    assert (fz[:, 1::2].sum(-1) > fz[:, 0::2].sum(-1)).all()
    assert 0.1 < h.ltr[0, 500:].mean() < 0.5


def test_constant_velocity_planner_keeps_speed_and_heading():
    batch = collate([straight_scenario(speed=6.0)])
    h = run(batch, ConstantVelocityPlanner())
    assert torch.linalg.norm(h.ego_vel[0, -1]).item() == pytest.approx(6.0, abs=0.05)
    assert h.ego_heading[0].abs().max() < 1e-3


# ----- shapes, masks, substeps --------------------------------------------------------------------------------


def test_history_shapes_and_masks_with_different_lengths():
    pedestrian = dict(x=30.0, y=3.5, type=ObjectType.PEDESTRIAN)  # standing beside the road, in "long" only
    batch = collate([straight_scenario("long", speed=8.0, objects=[pedestrian]), straight_scenario("short", speed=5.0, sim_steps=60)])
    h = run(batch)
    B, N, S = 2, 150, 1500
    assert h.ids == ["long", "short"] and h.substeps == 10 and h.vehicle == "det"
    assert h.ego_xy.shape == (B, N + 1, 2) and h.ego_heading.shape == (B, N + 1) and h.ego_accel.shape == (B, N + 1, 2)
    assert h.vehicle_state.shape == (B, N + 1, 6) and h.control.shape == (B, N, 12) and h.plan.shape == (B, N, MIN_HORIZON, 3)
    assert h.ltr.shape == (B, S) and h.wheel_load.shape == (B, S, 6) and h.substep_valid.shape == (B, S)
    assert h.agent_xy.shape == (B, 1, N + 1, 2) and h.agent_valid.shape == (B, 1, N + 1) and h.agent_size.shape == (B, 1, N + 1, 3)
    assert h.agent_valid[0].all() and not h.agent_valid[1].any()  # "short" has no track: its slot is padding
    assert h.agent_xy[0, 0].tolist() == [[30.0, 3.5]] * (N + 1)
    assert h.sample_valid.sum(1).tolist() == [151, 61]
    assert h.substep_valid.sum(1).tolist() == [1500, 600]
    assert h.ego_size[0].tolist() == pytest.approx([8.0, 2.5, 3.4])
    # the short scenario is frozen after its end
    assert torch.equal(h.ego_xy[1, 61:], h.ego_xy[1, 60:61].expand(90, 2))
    assert torch.equal(h.vehicle_state[1, 61:], h.vehicle_state[1, 60:61].expand(90, 6))
    assert (h.control[1, 60:] == 0).all() and (h.ltr[1, 600:] == 0).all()
    assert not h.failed.any() and h.failure == ["", ""]


def test_substep_ltr_is_the_models_own_100hz_record():
    batch = collate([circle_scenario(30.0, 7.0, sim_steps=60)])
    h = run(batch)
    model = DETModel(load_params(), fast=False)
    for k in (0, 40, 59):
        u_prev = h.control[:, k - 1] if k else h.control[:, 0]
        r = model.advance(h.vehicle_state[:, k], u_prev, h.control[:, k])
        assert torch.allclose(r.ltr, h.ltr[:, k * 10 : (k + 1) * 10], atol=1e-5)
        assert torch.allclose(r.fz, h.wheel_load[:, k * 10 : (k + 1) * 10], rtol=1e-5, atol=1e-2)
        assert torch.allclose(r.state, h.vehicle_state[:, k + 1], atol=1e-4)
    # every substep differs from its neighbours somewhere: 100 Hz values, not a 10 Hz hold
    assert (h.ltr[0, 1:100] != h.ltr[0, :99]).any()


# ----- challenges ---------------------------------------------------------------------------------------------

OBJECTS = [
    dict(x=np.linspace(40, 40 + 6 * 17, 171), y=0.0, vx=6.0),  # vehicle ahead in the ego's lane
    dict(x=30.0, y=3.5, type=ObjectType.PEDESTRIAN),
    dict(x=np.linspace(10, 10 + 3 * 17, 171), y=3.5, vx=3.0, type=ObjectType.BICYCLE),
    dict(x=60.0, y=5.5, type=ObjectType.BARRIER),
]


def test_static_challenge_has_no_agents():
    batch = collate([straight_scenario(objects=OBJECTS, sim_steps=30)])
    h = run(batch, challenge="static")
    assert h.agent_valid.shape[1] == 4 and not h.agent_valid.any()


def test_nonreactive_agents_equal_the_log():
    batch = collate([straight_scenario(objects=OBJECTS, sim_steps=60), straight_scenario("b", sim_steps=50)])
    h = run(batch, challenge="nonreactive")
    w = slice(K0, K0 + 61)
    assert torch.equal(h.agent_xy, batch.agent_xy[:, :, w])
    assert torch.equal(h.agent_valid, batch.agent_valid[:, :, w])
    assert torch.equal(h.agent_heading, batch.agent_heading[:, :, w])
    assert torch.equal(h.agent_vel, batch.agent_vel[:, :, w])
    # scenarios that start at different log indices are cut at their own start
    s2 = straight_scenario("late", objects=OBJECTS, sim_start=30, sim_steps=60)
    h2 = run(collate([straight_scenario(objects=OBJECTS, sim_steps=60), s2]), challenge="nonreactive")
    assert torch.equal(h2.agent_xy[1], collate([s2]).agent_xy[0, :, 30:91])
    assert torch.equal(h2.agent_xy[0], h.agent_xy[0])


def test_reactive_keeps_open_loop_objects_and_drops_bicycles():
    batch = collate([straight_scenario(objects=OBJECTS, sim_steps=60)])
    h = run(batch, challenge="reactive")
    assert h.agent_valid[0, 0].all()  # the vehicle is an IDM agent
    assert not h.agent_valid[0, 2].any()  # the bicycle disappears
    assert torch.equal(h.agent_xy[0, [1, 3]], batch.agent_xy[0, [1, 3], K0 : K0 + 61])  # replayed
    # the IDM vehicle is snapped onto its lane and drives along it
    assert h.agent_xy[0, 0, :, 1].abs().max() < 1e-4
    assert (h.agent_xy[0, 0, 1:, 0] >= h.agent_xy[0, 0, :-1, 0] - 1e-5).all()


def _agent_behind_stopped_ego(speed=8.0, start=-45.0):
    ego_x = 0.0
    return straight_scenario("idm", speed=0.0, ego_x0=ego_x, objects=[dict(x=start, y=0.0, vx=speed, heading=0.0)])


def test_reactive_idm_agent_stops_behind_a_stopped_leader_at_the_minimum_gap():
    batch = collate([_agent_behind_stopped_ego()])
    h = run(batch, challenge="reactive")
    x = h.agent_xy[0, 0, :, 0]
    v = h.agent_vel[0, 0, :, 0]
    assert v[0] == pytest.approx(8.0)
    truck_rear = h.ego_xy[0, -1, 0] - 4.0
    gap = truck_rear - (x[-1] + 4.5 / 2)
    assert v[-1] < 0.2
    assert 0.9 < gap < 2.0  # s0 = 1 m (IDM's equilibrium gap at standstill)
    assert (x[1:] - x[:-1] >= -1e-5).all()


def test_reactive_idm_agent_stops_at_a_red_light_and_goes_on_green():
    T = 171
    # lane piece a2 starts at x = 100 (m, map frame); its light turns green at log step 120
    red_then_green = light_states(T, TrafficLightState.RED, 0)
    red_then_green[120:] = TrafficLightState.GREEN
    s = straight_scenario("red", speed=0.0, ego_x0=20.0, objects=[dict(x=60.0, y=0.0, vx=8.0)],
                          lights={"a2": red_then_green})
    batch = collate([s])
    h = run(batch, challenge="reactive")
    stop_line = 100.0 - batch.origin[0, 0]
    front = h.agent_xy[0, 0, :, 0] + 2.25
    before_green = slice(0, 120 - K0)
    assert front[before_green].max() <= stop_line + 1e-3
    assert front[120 - K0 - 1] > stop_line - 3.0  # waits right at the line
    assert h.agent_vel[0, 0, 120 - K0 - 1, 0] < 0.3
    assert front[-1] > stop_line + 1.0  # went on when the light turned green


def test_reactive_idm_agent_drives_at_the_target_velocity_where_the_map_has_no_limit():
    """nuPlan's agents take the lane's speed_limit_mps, or target_velocity (10 m/s) where it is None; nuTruck's
    readers put a default limit (35 mph) on such lanes with speed_limit_is_default, which must not count."""
    import dataclasses

    def agent_speed(default: bool):
        s = straight_scenario("lim", speed=0.0, sim_steps=40, objects=[dict(x=20.0, y=0.0, vx=10.0)])
        if default:
            s.map.lanes = {k: dataclasses.replace(v, speed_limit=15.6464, speed_limit_is_default=True) for k, v in s.map.lanes.items()}
        h = run(collate([s]), challenge="reactive")
        return h.agent_vel[0, 0, :, 0]

    real, none = agent_speed(False), agent_speed(True)
    assert real[0] == none[0] == pytest.approx(10.0)
    assert real.max() > 10.2 and real[-1] > none[-1] + 1.0  # speeds up towards the limit of 15 m/s (the route end ahead holds it back)
    assert none.max() <= 10.0 + 1e-6  # already at the target velocity: no faster


def test_reactive_idm_agent_starts_on_the_lane_whose_own_polygon_holds_it():
    """nuPlan tests an agent's centre against the map's lane polygons, which may reach past the lane's
    boundaries: a vehicle 0.25 m outside lane b's boundaries but inside its polygon starts on lane b, snapped."""
    import dataclasses

    def first_sample(widen: bool):
        s = straight_scenario("poly", speed=0.0, sim_steps=10, objects=[dict(x=30.0, y=5.5, vx=5.0)])
        if widen:  # lane b1's own area reaches to y = 6 (its right boundary at 1.75, its left at 5.25)
            b1 = s.map.lanes["b1"]
            poly = np.array([[0.0, 1.75], [100.0, 1.75], [100.0, 6.0], [0.0, 6.0]])
            s.map.lanes = {**s.map.lanes, "b1": dataclasses.replace(b1, polygon=poly)}
        h = run(collate([s]), challenge="reactive")
        return h.agent_valid[0, 0, 0], h.agent_xy[0, 0, 0]

    valid, xy = first_sample(True)
    assert valid and xy[1] == pytest.approx(3.5, abs=1e-6)  # on lane b's centreline
    assert not first_sample(False)[0]  # in no lane: dropped


def test_reactive_agents_far_from_the_ego_are_removed():
    s = straight_scenario("far", speed=0.0, sim_steps=20, objects=[dict(x=-150.0, y=0.0, vx=5.0), dict(x=-60.0, y=3.5, vx=0.0)])
    h = run(collate([s]), challenge="reactive")
    assert not h.agent_valid[0, 0].any()  # more than 100 m away at the start
    assert h.agent_valid[0, 1].all()


# ----- failures -----------------------------------------------------------------------------------------------


class NaNForSecond(TrajectoryPlanner):
    def __init__(self, step: int):
        self.inner, self.step = ExpertPlanner(), step

    def plan(self, obs):
        p = self.inner.plan(obs)
        if obs.step == self.step:
            p[1] = float("nan")
        return p


def test_nan_planner_fails_only_its_scenario():
    batch = collate([straight_scenario(x, sim_steps=40) for x in "abc"])
    h = run(batch, NaNForSecond(7))
    assert h.failed.tolist() == [False, True, False]
    assert h.failure[1] == "planner returned non-finite trajectory at step 7" and h.failure[0] == ""
    assert h.sample_valid.sum(1).tolist() == [41, 8, 41]
    assert torch.isfinite(h.ego_xy).all() and torch.isfinite(h.plan).all() and torch.isfinite(h.ltr).all()
    assert torch.equal(h.ego_xy[1, 8:], h.ego_xy[1, 7:8].expand(33, 2))  # frozen at its last good sample
    ref = run(collate([straight_scenario("a", sim_steps=40)]))
    assert torch.allclose(h.ego_xy[0], ref.ego_xy[0])  # the others are unaffected


class ConstantAction(ActionPlanner):
    pattern = "A4"

    def act(self, obs):
        a = torch.zeros(obs.batch_size, 4, dtype=obs.ego_xy.dtype)
        a[:, 0] = 60.0
        return a


def test_action_planner_drives_the_truck_directly():
    h = run(collate([straight_scenario(speed=5.0, sim_steps=50)]), ConstantAction())
    assert (h.plan == 0).all()
    assert torch.allclose(h.control[0, :, :6], torch.full((50, 6), 60.0))
    assert h.ego_xy[0, -1, 0] > 20


# ----- the car reference ------------------------------------------------------------------------------------


def test_car_log_playback_reproduces_the_log():
    batch = collate([straight_scenario(), circle_scenario(25.0, 6.0, sim_steps=80)])
    h = run(batch, controller=LogPlaybackController(), vehicle="car")
    rec = slice(K0, K0 + 151)
    assert h.vehicle == "car" and h.substeps == 1 and h.ltr.shape == (2, 150)
    m = h.sample_valid
    assert m.sum(1).tolist() == [151, 81]
    assert torch.allclose(h.ego_xy[m], batch.ego_xy[:, rec][m], atol=1e-4)
    assert torch.allclose(h.ego_heading[m], batch.ego_heading[:, rec][m], atol=1e-6)
    assert torch.allclose(h.ego_vel[m], batch.ego_vel[:, rec][m], atol=1e-3)
    assert h.ego_size[0].tolist() == pytest.approx([5.176, 2.297, 1.777])
    assert h.rear_axle_to_center[0].item() == pytest.approx(1.461)


def test_car_with_pure_pursuit_tracks_the_expert():
    batch = collate([straight_scenario(), circle_scenario(30.0, 6.0, sim_steps=150)])
    h = run(batch, controller=PurePursuitController(), vehicle="car")
    err = torch.linalg.norm(h.ego_xy - batch.ego_xy[:, K0 : K0 + 151], dim=-1)
    assert err[0].max() < 0.05 and err[1].max() < 0.5
    assert h.control.shape == (2, 150, 2)


def test_expert_history_places_the_truck_on_the_recorded_rear_axle():
    batch = collate([straight_scenario(objects=OBJECTS), circle_scenario(20.0, 5.0)])
    h = expert_history(batch, vehicle="det")
    for b in range(2):
        assert torch.allclose(h.ego_xy[b], recorded_rear_axle(batch, b, 151), atol=1e-4)
    assert torch.allclose(h.ego_heading, batch.ego_heading[:, K0 : K0 + 151])
    assert torch.equal(h.agent_xy, batch.agent_xy[:, :, K0 : K0 + 151])
    assert (h.ltr == 0).all() and h.substep_valid.all() and not h.failed.any()
    # the truck's front bumper ends where the car's did (4.0 m vs the Pacifica's 4.049 m ahead of the rear axle)
    car_front = batch.ego_xy[0, K0, 0] + 5.176 / 2
    assert h.ego_xy[0, 0, 0] + 4.0 == pytest.approx(car_front.item() - 0.049, abs=1e-4)


# ----- dtype ----------------------------------------------------------------------------------------------------


def test_float64_runs_and_agrees_with_float32():
    s = [circle_scenario(40.0, 8.0, sim_steps=60), straight_scenario("b", objects=OBJECTS, sim_steps=60)]
    h64 = run(collate(s, dtype=torch.float64), challenge="reactive")
    h32 = run(collate(s), challenge="reactive")
    for f in ("ego_xy", "ltr", "agent_xy", "vehicle_state", "plan"):
        assert getattr(h64, f).dtype == torch.float64
    assert torch.allclose(h64.ego_xy.float(), h32.ego_xy, atol=2e-3)
    assert torch.allclose(h64.ltr.float(), h32.ltr, atol=1e-3)


def test_det_parameters_must_step_at_the_planner_interval():
    """Parameters whose dt x substeps is not 0.1 s would advance the truck by another interval than the
    engine's clock: refused, not simulated."""
    with pytest.raises(ValueError, match="planner step"):
        Simulation(collate([straight_scenario()]), ExpertPlanner(), PurePursuitController(),
                   det_params=load_params().replace(substeps=5))


def test_registries_and_interfaces():
    assert set(PLANNERS) >= {"expert", "constant-velocity"}
    assert set(CONTROLLERS) >= {"pure-pursuit", "log-playback"}
    with pytest.raises(ValueError, match="challenge"):
        Simulation(collate([straight_scenario()]), ExpertPlanner(), PurePursuitController(), challenge="bogus")
    sim = Simulation(collate([straight_scenario(), straight_scenario("b", sim_steps=30)]), ExpertPlanner(), PurePursuitController())
    obs = sim.observe()
    assert obs.ego_history_xy.shape == (2, 21, 2) and obs.ego_history_valid[:, -1].all()
    assert obs.ego_history_valid.all()  # the 2 s before the window come from the log
    assert obs.time_s.tolist() == [0.0, 0.0] and obs.log_index.tolist() == [K0, K0]
    plan = sim.planner.plan(obs)
    assert plan.shape == (2, MIN_HORIZON, 3)
    # the plan's first pose is the expert 0.1 s ahead
    assert plan[0, 0, 0].item() == pytest.approx(obs.ego_xy[0, 0].item() + 0.8, abs=1e-4)
    assert math.isclose(obs.vehicle_params.length, 8.0)


# ----- the shipped real scenes --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_batch():
    from pathlib import Path

    from nutruck.scenario.io import DEFAULT_DATA, load_scenarios

    scenes = load_scenarios([Path(DEFAULT_DATA) / "commonroad", Path(DEFAULT_DATA) / "av2" / "forecasting"])
    return collate([s.replace(sim_num_steps=min(60, s.sim_num_steps)) for s in scenes])


@pytest.mark.parametrize("challenge", CHALLENGES)
def test_real_scenes_run_in_every_challenge(real_batch, challenge):
    h = run(real_batch, challenge=challenge)
    assert not h.failed.any(), h.failure
    ref = expert_history(real_batch)
    err = torch.linalg.norm(h.ego_xy - ref.ego_xy, dim=-1)[h.sample_valid]
    assert err.mean() < 0.5 and err.max() < 3.0  # the truck follows the recorded path
    assert (h.ltr[h.substep_valid] < 0.9).all()
    if challenge == "reactive":
        idm = h.agent_valid[:, :, 0] & (real_batch.agent_type == int(ObjectType.VEHICLE))
        assert idm.sum() > 10  # most logged vehicles became IDM agents
        moved = torch.linalg.norm(h.agent_xy[:, :, 30] - h.agent_xy[:, :, 0], dim=-1)[idm & h.agent_valid[:, :, 30]]
        assert (moved > 1.0).any()


def test_real_reactive_agents_do_not_depend_on_the_rest_of_the_batch():
    """A scenario's IDM agents move the same alone and batched with others (leader search over the
    scenario's own objects; ties among the coarse candidates in object order, not by batch padding)."""
    from pathlib import Path

    from nutruck.scenario.io import DEFAULT_DATA, load_scenarios

    scenes = load_scenarios([Path(DEFAULT_DATA) / "commonroad", Path(DEFAULT_DATA) / "av2" / "forecasting"])
    scenes = [s.replace(sim_num_steps=min(60, s.sim_num_steps)) for s in scenes]
    h = run(collate(scenes), challenge="reactive")
    for b in (0, len(scenes) - 1):
        h1 = run(collate([scenes[b]]), challenge="reactive")
        A, T = h1.agent_xy.shape[1], h1.agent_xy.shape[2]
        assert torch.equal(h.agent_valid[b, :A, :T], h1.agent_valid[0])
        assert not h.agent_valid[b, A:].any()
        m = h1.agent_valid[0]
        assert m.any()
        assert torch.allclose(h.agent_xy[b, :A, :T][m], h1.agent_xy[0][m], atol=1e-4)
