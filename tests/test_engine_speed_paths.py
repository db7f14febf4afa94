"""The engine's shortcuts against the plain definitions they stand for: the replay buffers (zero-filled, one
slice copy per scenario of its real tracks), the expert planner's pose table, the component-wise tracking
helpers, the finite-value check, and the cached shipped DET parameters."""

from __future__ import annotations

import dataclasses
import math
import shutil
from types import SimpleNamespace

import pytest
import torch
from engine_scenarios import straight_scenario

from nutruck.agents.replay import replay_agents, track_counts
from nutruck.control import PurePursuitController
from nutruck.control.tracking import lookahead_point, planned_speed, reference_points
from nutruck.geometry import unit
from nutruck.planning import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import DT
from nutruck.sim import vehicles
from nutruck.sim.engine import Simulation, _all_finite

# ----- replay ---------------------------------------------------------------------------------------------


def fake_batch(starts, T=30, A=6, real=None, dtype=torch.float32, seed=0):
    """Random track records; ``real[b]`` tracks are real (non-zero values even where invalid), the rest
    padding (type -1, zero, invalid), as :func:`nutruck.scenario.batch.collate` pads."""
    g = torch.Generator().manual_seed(seed)
    B = len(starts)
    real = real if real is not None else [A] * B
    f = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64).to(dtype)  # noqa: E731
    xy, h, vel, size = f(B, A, T, 2), f(B, A, T), f(B, A, T, 2), f(B, A, T, 3)
    valid = torch.rand(B, A, T, generator=g) > 0.3
    types = torch.randint(0, 7, (B, A), generator=g)
    for b, n in enumerate(real):
        for t in (xy, h, vel, size):
            t[b, n:] = 0
        valid[b, n:] = False
        types[b, n:] = -1
    return SimpleNamespace(sim_start=torch.tensor(starts), agent_xy=xy, agent_heading=h, agent_vel=vel,
                           agent_size=size, agent_valid=valid, agent_type=types)


def direct_cut(batch, num_samples, history):
    """The definition: buffer sample j of scenario b is log sample ``sim_start[b] - history + j``, zero
    where that lies outside the log."""
    T = batch.agent_valid.shape[2]
    j = torch.arange(history + num_samples)
    t = batch.sim_start[:, None] - history + j
    inside = (t >= 0) & (t < T)
    out = {}
    for k in ("xy", "heading", "vel", "size", "valid"):
        src = getattr(batch, f"agent_{k}")
        idx = t.clamp(0, T - 1)[:, None, :].expand(src.shape[0], src.shape[1], -1)
        idx = idx.reshape(*idx.shape, *[1] * (src.dim() - 3)).expand(*idx.shape, *src.shape[3:])
        v = src.gather(2, idx)
        m = inside[:, None, :].reshape(*inside.shape[:1], 1, inside.shape[1], *[1] * (src.dim() - 3))
        out[k] = torch.where(m, v, torch.zeros((), dtype=v.dtype))
    return out


@pytest.mark.parametrize("starts,num_samples,history", [
    ([5, 5, 5], 10, 3),  # one start, window inside the log: views
    ([0, 5, 20, 5], 12, 4),  # mixed starts, window before the log's start and past its end
    ([2, 7], 40, 3),  # window longer than the log
    ([25, 1, 9], 6, 0),  # no history
])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_replay_equals_the_direct_cut(starts, num_samples, history, dtype):
    batch = fake_batch(starts, real=[6, 2, 0, 4][: len(starts)], dtype=dtype)
    got, want = replay_agents(batch, num_samples, history), direct_cut(batch, num_samples, history)
    for k in want:
        g = getattr(got, k)
        assert g.shape == want[k].shape and g.dtype == want[k].dtype, k
        assert torch.equal(g, want[k]), k


def test_replay_buffers_are_fresh_and_writable():
    batch = fake_batch([0, 5, 3])
    before = batch.agent_xy.clone()
    out = replay_agents(batch, 8, 2)
    for k in ("xy", "heading", "vel", "size", "valid"):
        getattr(out, k).zero_()
    assert torch.equal(batch.agent_xy, before)
    same = fake_batch([5, 5])
    out = replay_agents(same, 8, 2, copy=True)
    out.xy.zero_()
    assert batch.agent_xy.abs().sum() > 0 and same.agent_xy.abs().sum() > 0


def test_replay_without_tracks_and_track_counts():
    batch = fake_batch([0, 4], A=0)
    out = replay_agents(batch, 5, 2)
    assert out.xy.shape == (2, 0, 7, 2) and out.valid.shape == (2, 0, 7)
    types = torch.tensor([[0, 3, -1, -1], [-1, -1, -1, -1], [1, -1, 2, -1]])
    assert track_counts(types) == [2, 0, 3]  # a padding slot before a real track is copied like a track


def test_nonreactive_history_agents_equal_the_cut_log():
    scenes = [straight_scenario("a", speed=5.0, sim_steps=30), straight_scenario("b", speed=6.0, sim_steps=20)]
    scenes[1] = dataclasses.replace(scenes[1], sim_start_index=10)
    batch = collate(scenes)
    sim = Simulation(batch, ExpertPlanner(), PurePursuitController(), challenge="nonreactive")
    want = direct_cut(batch, sim.N + 1, sim.K)
    assert torch.equal(sim.tracks.xy, want["xy"]) and torch.equal(sim.tracks.valid, want["valid"])


# ----- expert planner -------------------------------------------------------------------------------------


def test_expert_planner_table_equals_the_direct_poses():
    batch = collate([straight_scenario("a", speed=5.0, sim_steps=30), straight_scenario("b", speed=0.0, sim_steps=10)])
    sim = Simulation(batch, ExpertPlanner(), PurePursuitController(), challenge="static")
    planner = sim.planner
    H = planner.horizon
    for _ in range(5):
        obs = sim.observe()
        t = obs.log_index[:, None] + torch.arange(1, H + 1)
        assert torch.equal(planner.plan(obs), planner._poses(obs, t))
        sim.step()
    # log indices past the table (a caller's own observation): the table grows
    far = dataclasses.replace(obs, log_index=obs.log_index + 500)
    t = far.log_index[:, None] + torch.arange(1, H + 1)
    assert torch.equal(planner.plan(far), planner._poses(far, t))
    # another batch without reset: rebuilt from its own record
    other = collate([straight_scenario("c", speed=9.0, sim_steps=30), straight_scenario("d", speed=2.0, sim_steps=30)])
    obs2 = Simulation(other, ExpertPlanner(), PurePursuitController(), challenge="static").observe()
    fresh = ExpertPlanner()
    assert torch.equal(planner.plan(obs2), fresh.plan(obs2))


# ----- tracking helpers -----------------------------------------------------------------------------------


def reference_lookahead(ref, point, heading, distance):
    """The lookahead rule written out: first far point ahead, else the farthest."""
    d = ref - point[:, None]
    c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    dist = torch.hypot(lx, ly)
    far = (dist >= distance[:, None]) & (lx > 0)
    H = ref.shape[1]
    idx = torch.arange(H).expand_as(dist)
    first = torch.where(far, idx, torch.full_like(idx, H)).amin(dim=1)
    j = torch.where(first < H, first, dist.argmax(dim=1))[:, None]
    return torch.cat([lx.gather(1, j), ly.gather(1, j)], dim=1), dist.gather(1, j)[:, 0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tracking_helpers_equal_their_definitions(dtype):
    g = torch.Generator().manual_seed(1)
    B, H = 64, 80
    plan = (torch.randn(B, H, 3, generator=g, dtype=torch.float64) * 20).to(dtype)
    plan[:4] = plan[:4, :1]  # standing plans: every point at the same place (no far point)
    plan[4:8, :, :2] = 0.0  # on top of the vehicle
    offset = 1.37
    ref = reference_points(plan, offset)
    assert torch.equal(ref, plan[..., :2] + offset * unit(plan[..., 2]))
    assert torch.equal(planned_speed(ref)[:, :-1], torch.linalg.norm(ref[:, 1:] - ref[:, :-1], dim=-1) / DT)
    point = (torch.randn(B, 2, generator=g, dtype=torch.float64) * 10).to(dtype)
    point[4:8] = 0.0
    heading = (torch.randn(B, generator=g, dtype=torch.float64) * 3).to(dtype)
    for distance in (torch.full((B,), 8.0, dtype=dtype), torch.full((B,), 1e9, dtype=dtype), torch.zeros(B, dtype=dtype)):
        got, want = lookahead_point(ref, point, heading, distance), reference_lookahead(ref, point, heading, distance)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def test_pure_pursuit_speed_preview_is_cut_exactly():
    """The controller computes only the planned speeds it uses: the same values as from the whole plan."""
    batch = collate([straight_scenario("a", speed=5.0, sim_steps=30), straight_scenario("b", speed=0.0, sim_steps=30)])
    sim = Simulation(batch, ExpertPlanner(), PurePursuitController(), challenge="static")
    for _ in range(3):
        sim.step()
    obs = sim.observe()
    plan = sim.planner.plan(obs)
    plan = plan + torch.linspace(0, 1, plan.shape[1])[None, :, None] ** 2  # an accelerating plan
    pp = PurePursuitController()
    pp.reset(batch)
    a_ff = pp._track(obs, plan, 0.3)[4]
    speeds = planned_speed(reference_points(plan, 0.3))
    n = pp.gains.speed_preview
    assert torch.equal(a_ff, (speeds[:, n : 2 * n].mean(1) - speeds[:, :n].mean(1)) / (n * DT))


# ----- finite check, parameters ---------------------------------------------------------------------------


def test_all_finite():
    x = torch.ones(4, 3)
    assert _all_finite(x, torch.zeros(0))
    for bad in (math.nan, math.inf, -math.inf):
        y = x.clone()
        y[2, 1] = bad
        assert not _all_finite(x, y)
    huge = torch.full((4,), 3e38)  # the sum overflows, every element is finite
    assert _all_finite(huge)
    both = torch.tensor([math.inf, -math.inf])  # a NaN sum
    assert not _all_finite(both)


def test_shipped_params_are_parsed_once_and_again_after_a_change(tmp_path, monkeypatch):
    import nutruck.vehicle.params as params_mod

    assert vehicles._shipped_params() is vehicles._shipped_params()
    copy = tmp_path / "det_params.yaml"
    shutil.copy(params_mod.DEFAULT_PARAMS_PATH, copy)
    monkeypatch.setattr(params_mod, "DEFAULT_PARAMS_PATH", copy)
    p = vehicles._shipped_params()
    assert p == params_mod.load_params(copy)
    text = copy.read_text().replace("value: ", "value:  ", 1)  # same values, new file
    copy.write_text(text + "\n")
    assert vehicles._shipped_params() is not p
