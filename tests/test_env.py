"""The training environment (nutruck.learning.env): per-slot resets, CaRL's reward on hand-made scenes, the
action patterns at the wheels, termination."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from engine_scenarios import straight_scenario

from nutruck.learning.env import TruckEnv, expanded
from nutruck.vehicle.actions import ACTION_DIMS, STEER_RANGE


def _shifted(s, dy: float):
    ego = dataclasses.replace(s.ego, y=s.ego.y + dy)
    return dataclasses.replace(s, ego=ego)


def test_slots_reset_on_their_own_and_report_their_episodes():
    long_, short = straight_scenario("long", num_steps=171), straight_scenario("short", num_steps=41)  # windows 150, 20
    env = TruckEnv([long_, short], num_envs=8, random_start=False, window_steps=40, seed=3)
    env.reset()
    steps = env.sim.steps.clone()
    assert set(steps.tolist()) <= {40, 20}
    a = torch.zeros(8, 2)
    for i in range(1, 25):
        t_before = env.sim.t.clone()
        obs, r, term, trunc, info = env.step(a)
        done = term | trunc
        assert torch.equal(done, (t_before + 1) >= steps) and not term.any()
        # a finished slot reports its whole episode and starts again; the others run on
        assert torch.equal(info["episode_length"][done], steps[done])
        assert (env.sim.t[done] == 0).all() and torch.equal(env.sim.t[~done], t_before[~done] + 1)
        assert (env.episode_length[done] == 0).all()
        assert all(torch.isfinite(v.float()).all() for v in obs.values())
        steps = torch.where(done, env.sim.steps, steps)
    assert int((steps == 20).sum()) > 0


def test_reward_is_route_completion_on_a_clean_straight_drive():
    s = straight_scenario("s", speed=8.0, num_steps=60)  # window: 39 steps from sample 20
    env = TruckEnv([s], num_envs=2, random_start=False, seed=0)
    env.reset()
    sim = env.sim
    L = float(env.path[2][0].max())  # the recorded path's length over the window
    assert L == pytest.approx(8.0 * 0.1 * 39, rel=1e-4)
    x_prev = sim.ego_xy[0, sim.K, 0].item()
    total = 0.0
    for _ in range(10):
        _, r, term, trunc, info = env.step(torch.zeros(2, 2))
        x = sim.ego_xy[0, sim.K + sim.t[0], 0].item()
        parts = info["reward_parts"]
        for name in ("lane_distance", "too_fast", "off_route", "comfort", "ttc"):
            assert parts[name][0].item() == 1.0, name
        assert r[0].item() == pytest.approx(100.0 * (x - x_prev) / L, rel=1e-4, abs=1e-5)
        total += r[0].item()
        x_prev = x
    assert 0 < total < 100


def test_lane_distance_factor_off_the_centreline():
    s = _shifted(straight_scenario("s", speed=8.0, num_steps=60), 1.0)  # 1 m left of lane a's centre, lane 3.5 m wide
    env = TruckEnv([s], num_envs=1, random_start=False, seed=0)
    env.reset()
    _, r, _, _, info = env.step(torch.zeros(1, 2))
    b = env.sim.batch
    lane_y = b.lane_centerline[0, b.lane_ids[0].index("a1"), 0, 1].item()  # the batch's frame: origin subtracted
    y = env.sim.ego_xy[0, env.sim.K + 1, 1].item() - lane_y
    d_c, d_b = abs(y), 1.75 - abs(y)
    expected = 1.0 - 0.5 * min(max((d_c - 0.5) / (d_c + d_b - 0.5 + 1e-6), 0.0), 1.0)
    assert info["reward_parts"]["lane_distance"][0].item() == pytest.approx(expected, abs=1e-5)
    assert expected == pytest.approx(0.8, abs=2e-3)


def test_collision_with_a_moving_agent_terminates_with_zero_reward():
    T = 60
    x = 4.0 + 8.0 * (np.arange(T) - 20) * 0.1  # a car 4 m ahead of the truck's centre (8 m long): overlapping
    s = straight_scenario("c", speed=8.0, num_steps=T, objects=[{"x": x, "y": 0.0, "vx": 8.0}])
    for challenge, ends in (("nonreactive", True), ("static", False)):
        env = TruckEnv([s], num_envs=2, random_start=False, challenge=challenge, seed=0)
        env.reset()
        _, r, term, trunc, info = env.step(torch.zeros(2, 2))
        assert bool(term[0]) is ends and bool(info["collision"][0]) is ends
        if ends:
            assert r[0].item() == 0.0 and info["episode_length"][0].item() == 1 and env.sim.t[0].item() == 0


def test_leaving_the_drivable_area_terminates():
    s = _shifted(straight_scenario("o", speed=8.0, num_steps=60), -3.0)  # the road spans y in [-1.75, 5.25]
    env = TruckEnv([s], num_envs=1, random_start=False, seed=0)
    env.reset()
    _, r, term, _, info = env.step(torch.zeros(1, 2))
    assert bool(term[0]) and bool(info["off_road"][0]) and r[0].item() == 0.0


@pytest.mark.parametrize("pattern", sorted(ACTION_DIMS))
def test_each_pattern_reaches_the_wheels_as_specified(pattern):
    s = straight_scenario("p", speed=8.0, num_steps=60)
    k = ACTION_DIMS[pattern]
    env = TruckEnv([s], num_envs=4, pattern=pattern, random_start=False, seed=0)
    env.reset()
    a = torch.rand(4, k, generator=torch.Generator().manual_seed(1)) * 2 - 1
    env.step(a)
    applied = env.sim.control[:, 0]  # the first interval's control (no steering-rate limit on a first command)
    p = env.sim.veh.params
    expect = expanded(pattern, a.to(applied.dtype), p)
    torch.testing.assert_close(applied, expect)
    # the pattern's geometry
    steer = applied[:, 6:].reshape(4, 3, 2)
    if pattern != "A12":
        assert torch.equal(steer[..., 0], steer[..., 1])  # left and right wheels of an axle alike
    if pattern in ("A4", "A2-FRO", "A2-RWL"):
        assert torch.allclose(applied[:, :6], applied[:, :1].expand(4, 6))  # one torque for the six wheels
        t = a[:, 0].to(applied.dtype)
        torch.testing.assert_close(applied[:, 0], torch.where(t >= 0, t * p.torque_drive_max, t * p.torque_brake_max))
    d = a[:, -1].to(applied.dtype) * STEER_RANGE
    if pattern == "A2-FRO":
        torch.testing.assert_close(steer[:, 0, 0], d)
        torch.testing.assert_close(steer[:, 2, 0], -d)
        assert (steer[:, 1] == 0).all()
    if pattern == "A2-RWL":
        torch.testing.assert_close(steer[:, 1, 0], torch.atan(steer[:, 0, 0] / 2))
        assert (steer[:, 2] == 0).all()


def test_the_same_seed_draws_the_same_windows_and_observations():
    s1, s2 = straight_scenario("a", num_steps=171), straight_scenario("b", speed=5.0, num_steps=120)
    out = []
    for _ in range(2):
        env = TruckEnv([s1, s2], num_envs=6, seed=7, min_steps=20)
        obs = env.reset()
        for _ in range(3):
            obs, r, *_ = env.step(torch.full((6, 2), 0.2))
        out.append((env.sim.batch.sim_start.clone(), obs["vector"].clone(), r.clone()))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1]) and torch.equal(out[0][2], out[1][2])


def test_bad_options_are_refused():
    s = straight_scenario("a")
    with pytest.raises(ValueError, match="challenges"):
        TruckEnv([s], challenge="interactive")
    with pytest.raises(ValueError, match="pattern"):
        TruckEnv([s], pattern="A3")
    with pytest.raises(ValueError, match="observation"):
        TruckEnv([s], obs="lidar")


def test_the_observation_after_a_restart_is_built_afresh():
    long_, short = straight_scenario("long", num_steps=171), straight_scenario("short", speed=5.0, num_steps=41)
    env = TruckEnv([long_, short], num_envs=6, random_start=False, seed=2)
    env.reset()
    for _ in range(21):
        obs, _, term, trunc, _ = env.step(torch.full((6, 2), 0.1))
        if (term | trunc).any():
            break
    assert (term | trunc).any()
    fresh = env._observe()  # everything recomputed for every slot
    for k in obs:
        torch.testing.assert_close(obs[k], fresh[k], rtol=0, atol=0)


def test_the_rewards_per_row_filters_are_the_metrics_filters():
    from nutruck.metrics.comfort import savgol, savgol_rows

    g = torch.Generator().manual_seed(0)
    n = torch.randint(1, 21, (64,), generator=g)
    y = torch.randn(64, 20, dtype=torch.float64, generator=g)
    y = torch.where(torch.arange(20)[None] < n[:, None], y, 0.0)
    for args in ((8, 2), (15, 2, 1, 0.1), (5, 3, 2, 0.1)):
        torch.testing.assert_close(savgol_rows(y, n, *args), savgol(y, n, *args), rtol=0, atol=1e-9)


def test_the_raster_observation_steps_and_matches_a_fresh_render():
    long_, short = straight_scenario("long", num_steps=171), straight_scenario("short", speed=5.0, num_steps=41)
    env = TruckEnv([long_, short], num_envs=3, obs="raster", random_start=False, seed=2)
    obs = env.reset()
    assert obs["raster"].shape == (3, 9, 256, 256) and obs["raster"].dtype == torch.uint8
    assert env.obs_shapes["raster"] == (9, 256, 256)
    for _ in range(21):
        obs, _, term, trunc, _ = env.step(torch.zeros(3, 2))
        if (term | trunc).any():
            break
    assert (term | trunc).any()
    assert obs["raster"][:, 8].sum() > 0  # the ego's own box is drawn in every slot
    assert torch.equal(obs["raster"], env._observe()["raster"])


def test_ppo_in_the_environment_learns_to_drive_forward_on_an_empty_road(tmp_path):
    """The recorded ego speeds up from 3 m/s at 1 m/s^2 on an empty straight road; the truck starts at 3 m/s, so
    coasting completes little of the route and driving forward is what the reward asks for.  Twelve updates of
    1,024 samples (about a minute on one loaded core)."""
    import csv

    from nutruck.learning.ppo import PPOConfig, train

    torch.set_num_threads(1)
    s = straight_scenario("empty", speed=3.0, accel=1.0, num_steps=70)  # a 49-step window
    env = TruckEnv([s], num_envs=64, random_start=False, seed=0)
    cfg = PPOConfig(total_timesteps=12 * 1024, total_batch_size=1024, minibatch_size=256, hidden=32, learning_rate=3e-3,
                    seed=1, checkpoint_interval=0)
    train(env, cfg, tmp_path, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "train.csv")))
    first = [float(r["mean_return"]) for r in rows[:2] if r["mean_return"] not in ("", "nan")]
    last = [float(r["mean_return"]) for r in rows[-2:] if r["mean_return"] not in ("", "nan")]
    assert first and last
    assert min(last) > 1.5 * max(first), (first, last)  # the mean episode return rises by half at least (3.7-4.1 -> 7.9-8.5)


def test_a_resumed_training_run_continues_bit_for_bit(tmp_path):
    """The environment's state_dict holds every running episode: a run stopped after 2 updates and resumed ends
    with the same network as one that never stopped."""
    from nutruck.learning.ppo import PPOConfig, train

    torch.set_num_threads(1)
    scenes = [straight_scenario("a", speed=6.0, num_steps=90), straight_scenario("b", speed=3.0, accel=0.5, num_steps=70)]
    cfg = PPOConfig(total_timesteps=4 * 256, total_batch_size=256, minibatch_size=64, hidden=16, seed=2, checkpoint_interval=0)

    def run(out, stop=None):
        env = TruckEnv(scenes, num_envs=16, seed=5, min_steps=20)
        return train(env, cfg, out, progress=False, stop_after_updates=stop)

    whole = run(tmp_path / "whole")
    run(tmp_path / "parted", stop=2)
    parted = run(tmp_path / "parted")
    for (name, a), b in zip(whole.state_dict().items(), parted.state_dict().values()):
        assert torch.equal(a, b), name


def test_a_non_finite_action_ends_only_its_own_episode():
    env = TruckEnv([straight_scenario("s", num_steps=80)], num_envs=3, random_start=False, seed=0)
    env.reset()
    a = torch.zeros(3, 2)
    a[1, 0] = float("nan")
    obs, r, term, trunc, info = env.step(a)
    assert term.tolist() == [False, True, False] and r[1].item() == 0.0
    assert all(torch.isfinite(v.float()).all() for v in obs.values())
    assert env.sim.t.tolist() == [1, 0, 1]  # the bad slot restarted, the others ran on
