"""Plan-R1 in the closed loop: the features it builds from the observation are the log's when the ego follows the
log, and a (randomly initialised, small) model runs through the benchmark with the iLQR on shipped scenes."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import pytest
import torch
from planr1_fixtures import grid_vocabulary, one_thread, shipped_scenes, small_model  # noqa: F401 (one_thread: a fixture)

from nutruck.benchmark.runner import check_names, planner_options, run_benchmark
from nutruck.control import LogPlaybackController, build_controller
from nutruck.datatypes.interfaces import MIN_HORIZON
from nutruck.features import planr1 as F
from nutruck.planning import PLANNERS, ExpertPlanner
from nutruck.planning.planr1.convert import save_checkpoint
from nutruck.planning.planr1.planner import PlanR1Planner, interpolate_plan, observed_agents
from nutruck.scenario.batch import collate
from nutruck.sim.engine import Simulation

pytestmark = pytest.mark.usefixtures("one_thread")


def test_features_from_the_observation_equal_the_logs_when_the_ego_follows_the_log():
    batch = collate(shipped_scenes())
    sim = Simulation(batch, ExpertPlanner(), LogPlaybackController(), challenge="nonreactive", vehicle="det")
    # the log with the recorded ego moved onto the truck's placement (the truck's box centre on the recorded rear axle)
    placed = replace(batch, ego_xy=sim.expert["xy"], ego_heading=sim.expert["heading"], ego_vel=sim.expert["vel"],
                     ego_valid=sim.expert["valid"])
    checked = 0
    while not sim.done:
        obs = sim.observe()
        if obs.step % 7 == 0:
            on = obs.active  # a finished scenario's history is no longer the log's
            got = observed_agents(obs)
            want = F.agents_at(placed, obs.log_index, sim.veh.length, sim.veh.width, sim.veh.rear_axle_to_center,
                               max_agents=F.MAX_AGENTS_SIM, future=0)
            for f in fields(want):
                a, b = getattr(got, f.name)[on], getattr(want, f.name)[on]
                if a.dtype == torch.bool or not a.is_floating_point():
                    assert torch.equal(a, b), f.name
                else:
                    torch.testing.assert_close(a, b, rtol=0, atol=1e-5, msg=f.name)
            assert got.valid[:, 1:].sum() > 0  # some agents are seen
            checked += 1
        sim.step()
    assert checked >= 3


def test_interpolation_is_linear_from_now_and_moves_to_the_box_centre():
    now = torch.zeros(1, 2)
    xy = torch.stack([torch.arange(1, 17) * 2.0, torch.zeros(16)], -1)[None]  # 4 m/s along x
    plan = interpolate_plan(now, torch.zeros(1), xy, torch.zeros(1, 16), torch.tensor([1.5]), MIN_HORIZON + 4)
    assert plan.shape == (1, 84, 3)
    torch.testing.assert_close(plan[0, :, 0], torch.arange(1, 85) * 0.4 + 1.5)  # past 8 s: the last velocity
    # a heading across +-pi is interpolated the short way round
    h = torch.full((1, 16), math.pi - 0.05)
    plan = interpolate_plan(now, torch.tensor([-math.pi + 0.05]), xy, h, torch.zeros(1), 5)
    assert (plan[0, :, 2].abs() > math.pi - 0.06).all()


@pytest.mark.parametrize("replan_every", [1, 5])
def test_a_random_small_model_runs_closed_loop_with_the_ilqr(tmp_path, replan_every):
    vocab = grid_vocabulary()
    path = tmp_path / "planr1.pt"
    save_checkpoint(small_model(vocab), path, vocabulary=vocab.as_dict())
    options = planner_options("planr1", path)
    with pytest.raises(ValueError, match="checkpoint"):
        check_names("planr1", "ilqr")
    check_names("planr1", "ilqr", options=options)
    # the plans themselves: finite, 80 poses, starting near the ego
    scenes = shipped_scenes()
    batch = collate(scenes)
    planner = PLANNERS["planr1"](checkpoint=str(path), replan_every=replan_every, max_agents=8)
    sim = Simulation(batch, planner, build_controller("ilqr"), challenge="nonreactive")
    plans = []
    for _ in range(8):
        obs = sim.observe()
        p = planner.plan(obs)
        plans.append(p)
        assert p.shape == (2, MIN_HORIZON, 3) and torch.isfinite(p).all()
        assert (torch.linalg.norm(p[:, 0, :2] - obs.ego_xy, dim=-1) < 8.0).all()
        sim.step()
    if replan_every == 5:  # between plans the plan is the last one shifted
        torch.testing.assert_close(plans[1][:, :-1], plans[0][:, 1:])
    if replan_every == 1:
        return
    # through the benchmark (every 5th step: the test's time)
    result = run_benchmark("planr1", "ilqr", ["nonreactive"], scenes, tmp_path / "run", batch_size=2, progress=False,
                           planner_options={**options, "replan_every": 5, "max_agents": 8})
    rows = result.rows
    assert len(rows) == 2 and not rows["failed"].any(), rows.get("failure")


def test_a_stage1_model_file_loads_as_the_pair(tmp_path):
    from nutruck.learning.planr1_il import save_model

    vocab = grid_vocabulary()
    model = small_model(vocab, seed=3)
    save_model(tmp_path / "model.pt", model.pred, vocab, {})
    loaded = PLANNERS["planr1"](checkpoint=str(tmp_path / "model.pt"), max_agents=8)
    ref = PlanR1Planner.from_model(model, vocab, max_agents=8)
    batch = collate(shipped_scenes())
    sim = Simulation(batch, ref, build_controller("ilqr"), challenge="nonreactive")
    loaded.reset(batch)
    obs = sim.observe()
    torch.testing.assert_close(loaded.plan(obs), ref.plan(obs))
