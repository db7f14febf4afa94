"""The CaRL planner: it sees what the training environment shows, and the benchmark runs it from a policy file."""

from __future__ import annotations

import pytest
import torch
from engine_scenarios import straight_scenario

from nutruck.benchmark.runner import check_names, planner_options, run_benchmark
from nutruck.learning.env import TruckEnv
from nutruck.planning.carl.network import CarlNetwork, save_policy
from nutruck.planning.carl.planner import CaRLPlanner
from nutruck.scenario.batch import collate
from nutruck.sim.engine import simulate


def _policy(env: TruckEnv, seed: int = 0) -> CarlNetwork:
    torch.manual_seed(seed)
    model = CarlNetwork(env.obs_shapes, env.action_dim, hidden=32)
    with torch.no_grad():  # a policy that does something: drive off the initial Beta mode
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model.eval()


@pytest.mark.parametrize("pattern,obs_kind", [("A2-FRO", "vector"), ("A4", "vector"), ("A2-RWL", "raster")])
def test_the_planner_drives_as_the_environment_does(pattern, obs_kind):
    s = straight_scenario("s", speed=6.0, num_steps=60)
    env = TruckEnv([s], num_envs=1, pattern=pattern, obs=obs_kind, random_start=False, max_points=128, seed=0)
    obs = env.reset()
    model = _policy(env)
    xs = []
    for _ in range(15):
        with torch.no_grad():
            a = model.act_deterministic(obs)
        obs, r, term, trunc, info = env.step(a)
        if (term | trunc).any():
            break
        xs.append(env.sim.ego_xy[0, env.sim.K + env.sim.t[0]].clone())
    assert len(xs) >= 5
    batch = collate([s])
    hist = simulate(batch, CaRLPlanner.from_model(model, pattern, obs_kind), None, challenge="static")
    torch.testing.assert_close(hist.ego_xy[0, 1 : len(xs) + 1], torch.stack(xs), rtol=0, atol=1e-5)


def test_the_benchmark_runs_a_policy_file_and_resumes(tmp_path):
    s1, s2 = straight_scenario("a", speed=6.0, num_steps=60), straight_scenario("b", speed=4.0, num_steps=60)
    env = TruckEnv([s1], num_envs=1, random_start=False)
    path = save_policy(tmp_path / "policy.pt", _policy(env), "A2-FRO")
    with pytest.raises(ValueError, match="checkpoint"):
        check_names("carl", None)
    with pytest.raises(ValueError, match="no --controller"):
        check_names("carl", "ilqr", options=planner_options("carl", path))
    options = planner_options("carl", path)
    r1 = run_benchmark("carl", None, ["static"], [s1, s2], tmp_path / "run", batch_size=2, progress=False, planner_options=options)
    assert len(r1.rows) == 2 and not r1.rows["failed"].any()
    r2 = run_benchmark("carl", None, ["static"], [s1, s2], tmp_path / "run", batch_size=2, progress=False, planner_options=options)
    assert r2.computed == 0 and r2.resumed == 2
    other = save_policy(tmp_path / "other.pt", _policy(env, seed=1), "A2-FRO")
    with pytest.raises(Exception, match="planner_options"):  # another policy never mixes into the same run
        run_benchmark("carl", None, ["static"], [s1, s2], tmp_path / "run", progress=False, planner_options=planner_options("carl", other))
