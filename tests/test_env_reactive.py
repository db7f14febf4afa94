"""The reactive challenge in the per-slot engine and the training environment: the benchmark's IDM agents, rebuilt
for each restarted slot (nutruck.agents.idm.IDMAgents.replace_rows) while the other slots' agents run on."""

from __future__ import annotations

import pytest
import torch

from nutruck.datatypes.interfaces import ActionPlanner
from nutruck.learning.env import TruckEnv
from nutruck.scenario.batch import WindowSource, collate
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.schema import HISTORY_STEPS, ObjectType
from nutruck.sim.engine import Simulation, simulate
from nutruck.vehicle.actions import scale_action

K = HISTORY_STEPS
HORIZON = 150


@pytest.fixture(scope="module")
def scenes():
    return load_scenarios()


class Replay(ActionPlanner):
    """Plays a fixed sequence of scaled actions ``(steps, B, k)``, one per planner step."""

    def __init__(self, pattern: str, actions: torch.Tensor):
        self.pattern, self.actions = pattern, actions

    def act(self, obs):
        return self.actions[min(obs.step, len(self.actions) - 1)]  # the last one after the sequence


def _scaled(pattern: str, a: torch.Tensor) -> torch.Tensor:
    from nutruck.vehicle.params import load_params

    p = load_params()
    return scale_action(pattern, a, p.torque_drive_max, p.torque_brake_max)


def _window(src: WindowSource, pool, rows: list[int]):
    idx = torch.tensor(rows)
    return src.take(idx, pool.sim_start[idx], pool.sim_steps[idx].clamp_max(HORIZON))


def _agents(sim: Simulation, row: int, upto: int):
    """The slot's agents over its samples 0..upto (time-major copy): xy, heading, valid."""
    tm = sim._tracks_tm
    return [tm[name][row, K : K + upto + 1] for name in ("xy", "heading", "vel", "valid")]


def test_a_slot_reset_leaves_the_other_slots_agents_alone_and_builds_its_own(scenes):
    pool = collate(scenes, max_points=32)
    src = WindowSource(pool, K, K + HORIZON + 1)
    rows, new_row = [0, 3, 5, 9], 7
    a = _scaled("A2-FRO", torch.tensor([[0.15, 0.0]]).expand(4, 2).contiguous())
    planner = Replay("A2-FRO", None)

    def make(rows_):
        return Simulation(_window(src, pool, rows_), planner, None, "reactive", horizon=HORIZON, resettable=True)

    with_reset, without = make(rows), make(rows)
    assert with_reset.idm.n > 10
    reset_at, total = 8, 30
    for k in range(total):
        if k == reset_at:
            with_reset.reset_rows(torch.tensor([1]), _window(src, pool, [new_row]))
        with_reset.step(a)
        without.step(a)
    # the slots that ran on: their agents (IDM and replayed) equal the run without the reset
    for b in (0, 2, 3):
        for x, y in zip(_agents(with_reset, b, total), _agents(without, b, total)):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-6)
    # the restarted slot: its new window's agents as a simulation of that window alone drives them
    alone = make([new_row])
    for _ in range(total - reset_at):
        alone.step(a[:1])
    n = total - reset_at
    moved = 0
    for x, y in zip(_agents(with_reset, 1, n), _agents(alone, 0, n)):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6)
    xy, _, _, valid = _agents(alone, 0, n)
    moved = ((xy[-1] - xy[0]).norm(dim=-1) > 1.0) & valid[0] & valid[-1]
    assert int(moved.sum()) >= 3  # the check is not on standing objects only
    assert with_reset.idm.n == without.idm.n - int((without.idm.b == 1).sum()) + alone.idm.n


def test_the_reactive_environment_drives_as_the_lockstep_benchmark(scenes):
    B, steps = 3, 40
    pool_scenes = [scenes[i] for i in (2, 4, 11)]
    env = TruckEnv(pool_scenes, num_envs=B, pattern="A2-FRO", challenge="reactive", random_start=False, max_points=128, seed=0)
    env.reset()
    first = env.scene.tolist()  # each slot's first window
    g = torch.Generator().manual_seed(0)
    actions = torch.stack([torch.rand(B, 2, generator=g) * torch.tensor([0.4, 0.1]) - torch.tensor([0.1, 0.05])
                           for _ in range(steps)])
    sim = env.sim
    ego, agents, valid, alive = [], [], [], torch.ones(B, dtype=torch.bool)
    for k in range(steps):
        _, _, term, trunc, _ = env.step(actions[k])
        alive &= ~(term | trunc)
        if not alive.any():
            break
        j = K + sim.t
        ego.append(torch.where(alive[:, None], sim.ego_xy[torch.arange(B), j], float("nan")))
        agents.append(torch.where(alive[:, None, None], sim._tracks_tm["xy"][torch.arange(B), j], float("nan")))
        valid.append(sim._tracks_tm["valid"][torch.arange(B), j] & alive[:, None])
    n = len(ego)
    assert n >= 10
    batch = collate([pool_scenes[i] for i in first])
    hist = simulate(batch, Replay("A2-FRO", _scaled("A2-FRO", actions)), None, challenge="reactive")
    got_ego, got_agents, got_valid = torch.stack(ego, 1), torch.stack(agents, 2), torch.stack(valid, 2)  # (B, n, 2), (B, A', n, .)
    A = hist.agent_xy.shape[1]
    assert not got_valid[:, A:].any()
    ok = torch.isfinite(got_ego[..., 0])  # (B, n) the slots' first episodes
    torch.testing.assert_close(got_ego[ok], hist.ego_xy[:, 1 : n + 1][ok], rtol=0, atol=1e-5)
    want_valid = hist.agent_valid[:, :, 1 : n + 1] & ok[:, None]
    assert torch.equal(got_valid[:, :A], want_valid)
    torch.testing.assert_close(got_agents[:, :A][want_valid], hist.agent_xy[:, :, 1 : n + 1][want_valid], rtol=0, atol=1e-5)
    idm_moving = want_valid[:, :, -1] & (hist.agent_vel[:, :, n].norm(dim=-1) > 1.0) & (batch.agent_type == int(ObjectType.VEHICLE))
    assert int(idm_moving.sum()) >= 3


def test_the_reactive_observation_after_restarts_is_built_afresh(scenes):
    env = TruckEnv(scenes, num_envs=12, challenge="reactive", seed=1)
    env.reset()
    g = torch.Generator().manual_seed(1)
    restarts = 0
    for k in range(25):
        obs, r, term, trunc, _ = env.step(torch.rand(12, 2, generator=g) * 1.2 - 0.2)  # random steering: many restarts
        restarts += int((term | trunc).sum())
        assert torch.isfinite(r).all()
        fresh = env._observe()  # every slot gathered and computed anew
        for name in obs:  # (the restarted rows' current lane is computed on those rows alone: its angles within an ulp)
            torch.testing.assert_close(obs[name], fresh[name], rtol=0, atol=1e-6)
    assert restarts >= 3


def test_a_reactive_environment_resumes_bit_for_bit(scenes):
    """state_dict after restarts (IDM agents of restarted rows merged into the flat list), saved and loaded into a
    new environment: both step on with the same observations, rewards and agents' samples, bit for bit."""
    import io

    def make():
        return TruckEnv(scenes, num_envs=12, challenge="reactive", seed=3)

    env = make()
    env.reset()
    g = torch.Generator().manual_seed(4)
    actions = [torch.rand(12, 2, generator=g) * 1.2 - 0.2 for _ in range(40)]
    restarts = 0
    for a in actions[:20]:
        _, _, term, trunc, _ = env.step(a)
        restarts += int((term | trunc).sum())
    assert restarts >= 2 and env.sim.idm.n > 0
    buf = io.BytesIO()
    torch.save(env.state_dict(), buf)
    buf.seek(0)
    other = make()
    other.load_state_dict(torch.load(buf, weights_only=False))
    moved = 0
    for a in actions[20:]:
        s0 = env.sim.idm.s.clone()
        one, two = env.step(a), other.step(a)
        for name in one[0]:
            assert torch.equal(one[0][name], two[0][name]), name
        for x, y in zip(one[1:4], two[1:4]):
            assert torch.equal(x, y)
        for name in ("xy", "valid"):
            assert torch.equal(env.sim._tracks_tm[name], other.sim._tracks_tm[name]), name
        if s0.shape == env.sim.idm.s.shape:
            moved += int((env.sim.idm.s != s0).sum())
    assert moved > 0  # the agents drove on
