"""Plan-R1's closed-loop RL stage: the teacher-forced log-probabilities are the decision-time ones, the advantage is
the original's, and one update moves the probabilities of high-advantage tokens up."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from engine_scenarios import straight_scenario
from planr1_fixtures import grid_vocabulary, one_thread, small_model  # noqa: F401 (one_thread: a fixture)

from nutruck.learning.planr1_rl import (
    RLConfig,
    closed_loop_rollout,
    make_optimizer,
    process_advantages,
    rl_loss,
    rl_update,
    self_play_rollout,
    teacher_forced_logps,
    train_planr1_rl,
)
from nutruck.planning.planr1.model import PlanR1, PlanR1Config
from nutruck.planning.planr1.tokens import MotionVocabulary, decode
from nutruck.scenario.batch import collate

DECISIONS = 4  # 2 s windows keep the test short


def scenes():
    car = dict(x=30.0 + 6.0 * (np.arange(120) - 20) * 0.1, vx=6.0)
    return [straight_scenario("a", speed=6.0, num_steps=120, objects=[car]), straight_scenario("b", speed=3.0, num_steps=120)]


def config(**kw) -> RLConfig:
    return RLConfig(**{"decisions": DECISIONS, "group_size": 2, "max_agents": 8, **kw})


pytestmark = pytest.mark.usefixtures("one_thread")


def test_teacher_forced_logps_equal_the_decision_time_ones():
    vocab = grid_vocabulary()
    model = small_model(vocab, seed=1)
    with torch.no_grad():  # plan and pred differ, so that the test tells them apart
        for p in model.plan.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ro = closed_loop_rollout(model, vocab, collate(scenes()), config(), torch.Generator().manual_seed(0))
    s = ro.sampler
    assert len(s.sampled) == DECISIONS
    sampled = torch.stack(s.sampled, 1)
    inputs = s.executed_inputs()
    assert inputs.num_intervals == 4 + DECISIONS - 1
    assert inputs.token_valid[:, 0].all()  # the ego's executed motion is tokenised every interval
    with torch.no_grad():
        plan, pred = teacher_forced_logps(model, inputs, sampled, s.inputs.num_intervals)
    torch.testing.assert_close(plan, torch.stack(s.logp_plan, 1), rtol=0, atol=1e-5)
    torch.testing.assert_close(pred, torch.stack(s.logp_pred, 1), rtol=0, atol=1e-5)
    assert (plan - pred).abs().max() > 1e-3
    r = ro.reward
    assert r["reward"].shape == (4, DECISIONS) and torch.isfinite(r["reward"]).all()
    assert ((r["reward"] >= 0) & (r["reward"] <= 1)).all() and r["valid"][:, 0].all()


def test_process_advantages_are_the_originals():
    # two copies of one scene, three steps; copy 1 collides at step 1 (its step 2 masked)
    reward = torch.tensor([[1.0, 0.5, 0.5], [0.5, 0.0, 0.9]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    adv = process_advantages(reward, valid, group_size=2, scaling_factor=0.1)
    mean = (1.0 + 0.5 + 0.5 + 0.5 + 0.0) / 5
    norm = (reward - mean) / 0.1
    want = torch.tensor([[norm[0].sum(), norm[0, 1:].sum(), norm[0, 2]], [norm[1, :2].sum(), norm[1, 1], 0.0]])
    torch.testing.assert_close(adv, want)


def test_an_update_raises_the_probability_of_high_advantage_tokens():
    vocab = grid_vocabulary()
    model = small_model(vocab, seed=2)
    cfg = config(lr=1e-3)
    ro = closed_loop_rollout(model, vocab, collate(scenes()), cfg, torch.Generator().manual_seed(3))
    s = ro.sampler
    sampled, inputs, valid = torch.stack(s.sampled, 1), s.executed_inputs(), ro.reward["valid"]
    assert ro.advantages[valid].abs().max() > 0  # the copies differ, or the test says nothing
    opt = make_optimizer(model, cfg)
    plan, pred = teacher_forced_logps(model, inputs, sampled, s.inputs.num_intervals)
    loss, _, kl = rl_loss(plan, pred, ro.advantages, valid, cfg.beta)
    assert float(kl.detach()) < 1e-6  # plan starts as pred
    opt.zero_grad()
    loss.backward()
    assert all(p.grad is None for p in model.pred.parameters())
    opt.step()
    with torch.no_grad():
        after, _ = teacher_forced_logps(model, inputs, sampled, s.inputs.num_intervals)
    change = (after - plan.detach())[valid]
    a = ro.advantages[valid]
    # the surrogate objective mean(A logp) went up, and so did the tokens with the largest advantages
    assert float((a * change).sum()) > 0
    top = a > a.median()
    assert float(change[top].mean()) > float(change[~top].mean())


def test_the_training_loop_writes_checkpoints_and_resumes(tmp_path):
    vocab = grid_vocabulary()
    model = small_model(vocab, seed=4)
    out = tmp_path / "rl"
    lines = []
    train_planr1_rl(scenes(), model, vocab, out, updates=1, scenes_per_update=2, config=config(), seed=0,
                    tensorboard=True, progress=lines.append)
    assert (out / "last.pt").is_file() and (out / "update_00001.pt").is_file() and list((out / "tb").iterdir())
    assert "reward" in lines[0] and "scenario-steps/s" in lines[0]
    train_planr1_rl(scenes(), small_model(vocab, seed=4), vocab, out, updates=2, scenes_per_update=2, config=config(),
                    seed=0, tensorboard=False, progress=lines.append)
    assert len(lines) == 2 and lines[1].startswith("update 2/2")
    assert len((out / "log.jsonl").read_text().splitlines()) == 2


def test_a_few_updates_raise_the_mean_reward_on_a_trivial_road():
    """Two tokens, 'stop' and 'drive on at 8 m/s', on an empty straight road the expert drives at 8 m/s: stopping
    loses the progress term and brakes beyond the comfort bounds, so RL must make 'drive on' likelier."""
    t = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    vocab = MotionVocabulary(torch.stack([t, t, t]))
    torch.manual_seed(5)
    model = PlanR1(PlanR1Config(num_tokens=2, hidden_dim=16, num_attn_layers=1, num_heads=2))
    model.init_plan_from_pred()
    cfg = config(lr=3e-2, top_k=2, group_size=4)
    road = collate([straight_scenario("s", speed=8.0, num_steps=120)])
    gen = torch.Generator().manual_seed(0)
    opt = make_optimizer(model, cfg)

    def p_drive() -> float:
        """The probability of 'drive on' at the decisions of a greedy rollout."""
        ro = closed_loop_rollout(model, vocab, road, replace(cfg, top_k=1), gen)
        p = torch.stack(ro.sampler.logp_plan, 1).exp()
        return float(torch.where(torch.stack(ro.sampler.sampled, 1) == 1, p, 1 - p).mean())

    before = p_drive()

    first = [rl_update(model, vocab, road, opt, cfg, gen)["reward"] for _ in range(2)]
    for _ in range(4):
        rl_update(model, vocab, road, opt, cfg, gen)
    last = [rl_update(model, vocab, road, opt, cfg, gen)["reward"] for _ in range(2)]
    after = p_drive()
    # deterministic (seeded); measured: rewards 0.92 -> 0.99, P(drive on) 0.19 -> 0.82
    assert sum(last) / 2 > sum(first) / 2 + 0.03, (first, last)
    assert after > before + 0.3, (before, after)


def _two_token_road():
    """'stop' and 'drive on at 8 m/s' tokens, a tiny network, an empty straight road the expert drives at 8 m/s."""
    t = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    vocab = MotionVocabulary(torch.stack([t, t, t]))
    torch.manual_seed(5)
    model = PlanR1(PlanR1Config(num_tokens=2, hidden_dim=16, num_attn_layers=1, num_heads=2))
    model.init_plan_from_pred()
    return vocab, model, collate([straight_scenario("s", speed=8.0, num_steps=120)])


def test_the_self_play_rollout_moves_every_agent_by_its_token():
    vocab = grid_vocabulary()
    model = small_model(vocab, seed=1)
    with torch.no_grad():
        for p in model.plan.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ro = self_play_rollout(model, vocab, collate(scenes()), config(rollout="self-play"), torch.Generator().manual_seed(0))
    assert ro.sim is None and ro.scenario_steps == 4 * DECISIONS * 5
    s = ro.sampler
    sampled = torch.stack(s.sampled, 1)
    seq = {k: torch.stack(v, 2) for k, v in s.sequence.items()}  # (B, N, 4 + D)
    assert seq["token"].shape[2] == 4 + DECISIONS
    assert torch.equal(seq["token"][:, 0, 4:], sampled)  # the ego's executed tokens are the sampled ones
    # every pose is the previous one moved by its token (the original's transition), from the recorded history
    inp = s.inputs
    pos, head = decode(vocab, seq["token"][:, :, 4:], inp.agent_type, inp.position[:, :, -1], inp.heading[:, :, -1])
    torch.testing.assert_close(seq["position"][:, :, 4:], pos, rtol=0, atol=1e-5)
    torch.testing.assert_close(seq["heading"][:, :, 4:], head, rtol=0, atol=1e-6)
    # the decision-time log-probabilities are the teacher-forced ones (the gradient's)
    with torch.no_grad():
        plan, pred = teacher_forced_logps(model, s.executed_inputs(), sampled, inp.num_intervals)
    torch.testing.assert_close(plan, torch.stack(s.logp_plan, 1), rtol=0, atol=1e-5)
    torch.testing.assert_close(pred, torch.stack(s.logp_pred, 1), rtol=0, atol=1e-5)
    r = ro.reward
    assert r["reward"].shape == (4, DECISIONS) and ((r["reward"] >= 0) & (r["reward"] <= 1)).all()


def test_self_play_rewards_are_the_hand_computed_ones_on_an_empty_road():
    """Greedy self-play on the empty road: a 'drive on' rollout drives as the expert (every term 1, reward 1); a
    'stop' one brakes from 8 m/s to 0 in 0.5 s (beyond the comfort bounds) and makes no progress: the
    hand-computed rewards."""
    vocab, model, road = _two_token_road()
    cfg = config(rollout="self-play", top_k=1, group_size=1)
    out = {}
    for token in (0, 1):
        with torch.no_grad():  # make `token` the argmax of both networks' heads
            for net in (model.plan, model.pred):
                last = net.decoder_head.mlp[-1]
                last.weight.zero_()
                last.bias.copy_(torch.tensor([1.0, -1.0]) * (1 if token == 0 else -1))
        ro = self_play_rollout(model, vocab, road, cfg, torch.Generator().manual_seed(0))
        assert torch.stack(ro.sampler.sampled, 1).eq(token).all()
        out[token] = ro.reward
    drive, stop = out[1], out[0]
    assert drive["valid"].all()
    torch.testing.assert_close(drive["reward"], torch.ones(1, DECISIONS), rtol=0, atol=1e-5)
    # stopping: no progress beyond the 2 m threshold against the expert's 16 m (2 / 16), the first step's braking
    # outside the comfort bounds, then standing still (comfortable); TTC and speed limit met: (2 c + 5 + 2 + p) / 10
    p = 2.0 / (8.0 * 0.5 * DECISIONS)
    want = torch.tensor([[(5 + 2 + p) / 10] + [(2 + 5 + 2 + p) / 10] * (DECISIONS - 1)])
    torch.testing.assert_close(stop["reward"], want, rtol=0, atol=1e-5)


def test_a_few_self_play_updates_keep_the_truck_on_the_road():
    """Two tokens at 8 m/s, 'straight on' and 'veer 2.5 m left' per 0.5 s, on the empty straight road, the network
    starting with 'veer' the likelier (70 %): veering breaks the comfort bounds and leaves the road within a few
    decisions (reward 0, the rest masked), so self-play RL must make 'straight on' likelier.
    (Not 'stop' against 'drive on': once stopped, the original's group-mean advantage over (sample, step) keeps
    rewarding the comfortable standing still, and driving off again breaks the comfort bounds.)"""
    t = torch.tensor([[4.0, 0.0, 0.0], [4.0, 2.5, 0.0]])
    vocab = MotionVocabulary(torch.stack([t, t, t]))
    torch.manual_seed(5)
    model = PlanR1(PlanR1Config(num_tokens=2, hidden_dim=16, num_attn_layers=1, num_heads=2))
    with torch.no_grad():
        head = model.pred.decoder_head.mlp[-1]
        head.weight.mul_(0.1)
        head.bias.copy_(torch.tensor([0.0, 0.85]))  # P(veer) about 0.7
    model.init_plan_from_pred()
    road = collate([straight_scenario("s", speed=8.0, num_steps=120)])
    cfg = config(lr=3e-2, top_k=2, group_size=4, rollout="self-play")
    gen = torch.Generator().manual_seed(0)
    opt = make_optimizer(model, cfg)

    def p_straight() -> float:
        ro = self_play_rollout(model, vocab, road, replace(cfg, top_k=1), gen)
        p = torch.stack(ro.sampler.logp_plan, 1).exp()[:, :1]  # the first decision (always valid)
        return float(torch.where(torch.stack(ro.sampler.sampled, 1)[:, :1] == 0, p, 1 - p).mean())

    before = p_straight()
    rewards = [rl_update(model, vocab, road, opt, cfg, gen)["reward_all"] for _ in range(6)]
    after = p_straight()
    # deterministic (seeded); measured: P(straight on) 0.33 -> 0.92, rewards 0.49, 0.26 -> 0.98, 0.96
    assert after > before + 0.3, (before, after, rewards)
    assert sum(rewards[-2:]) > sum(rewards[:2]), rewards


def test_self_play_has_no_rollover_factor():
    with pytest.raises(ValueError, match="LTR"):
        RLConfig(rollout="self-play", rollover=True)
    with pytest.raises(ValueError, match="rollout"):
        RLConfig(rollout="tokens")


def test_the_rollover_option_multiplies_the_reward_by_the_no_rollover_factor():
    vocab = grid_vocabulary()
    model = small_model(vocab, seed=1)
    runs = [closed_loop_rollout(model, vocab, collate(scenes()), config(rollover=r), torch.Generator().manual_seed(0))
            for r in (False, True)]
    plain, safe = runs[0].reward, runs[1].reward
    assert "nrs" not in plain and ((safe["nrs"] >= 0) & (safe["nrs"] <= 1)).all()
    ltr = runs[1].sim.ltr.view(4, runs[1].sim.N, runs[1].sim.S)[:, : DECISIONS * 5].abs().reshape(4, DECISIONS, -1).amax(-1)
    torch.testing.assert_close(safe["nrs"], (1 - ((ltr - 0.5) / 0.4).clamp(0, 1)).float(), rtol=0, atol=1e-6)
    torch.testing.assert_close(safe["reward"], plain["reward"] * safe["nrs"], rtol=0, atol=1e-6)
