"""The training environment's shared and fast paths give what the paths they replace give: the C 2-vector norm
(torch's bit for bit), the step's one lane-polygon test (:class:`EgoGeometry`) against the reward's and the
current lane's own tests, and the slots reading the replayed agents from the pool's time-major table against
the slots' own tracks."""

from __future__ import annotations

import pytest
import torch

from nutruck import _kernels
from nutruck.agents.replay import replay_agents
from nutruck.features.lanes import current_lane
from nutruck.geometry import norm2
from nutruck.learning.env import TruckEnv
from nutruck.learning.reward import _route_factor, ego_geometry, in_drivable
from nutruck.scenario.batch import put_rows, select_rows
from nutruck.scenario.io import load_scenarios


@pytest.fixture(scope="module")
def scenes():
    return load_scenarios()


def test_norm2_is_torchs_norm_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        v = (torch.randn(64, 225, 2, generator=g, dtype=torch.float64)
             * 10.0 ** torch.randint(-4, 6, (64, 225, 1), generator=g)).to(dtype)
        before = _kernels.taken()["norm2"]
        got = norm2(v)
        assert torch.equal(got, torch.linalg.norm(v, dim=-1))
        if _kernels.library() is not None and not _kernels.disabled():
            assert _kernels.taken()["norm2"] == before + 1  # the C loop ran
    v[0, 0, 0] = float("nan")  # not finite: torch's code, the same result
    assert torch.equal(torch.isnan(norm2(v)), torch.isnan(torch.linalg.norm(v, dim=-1)))
    small = torch.randn(3, 2, generator=g)
    assert torch.equal(norm2(small), torch.linalg.norm(small, dim=-1))


@pytest.mark.parametrize("challenge", ["static", "nonreactive"])
def test_shared_geometry_and_pool_tracks_match_the_separate_paths(scenes, challenge):
    torch.manual_seed(0)
    B = 24
    env = TruckEnv(scenes, num_envs=B, challenge=challenge, seed=1)
    env.reset(seed=1)
    g = torch.Generator().manual_seed(2)
    restarts = 0
    for _ in range(14):
        _, _, term, trunc, _ = env.step(torch.rand(B, env.action_dim, generator=g) * 1.4 - 0.4)
        restarts += int((term | trunc).sum())
        sim = env.sim
        obs = sim.observe(agent_history=True)
        # the one lane test of six points against the reward's and the current lane's own tests
        geo = ego_geometry(obs, sim)
        assert torch.equal(in_drivable(obs.batch, geo.corners, geo.in_lanes[:, :4]), in_drivable(obs.batch, geo.corners))
        shared = current_lane(obs.batch, obs.ego_xy, obs.ego_heading, inside=geo.center_in_lanes)
        alone = current_lane(obs.batch, obs.ego_xy, obs.ego_heading)
        for name in ("index", "center_distance", "boundary_distance", "in_lanes"):
            assert torch.equal(getattr(shared, name), getattr(alone, name)), name
        assert torch.equal(_route_factor(obs, shared, sim, geo), _route_factor(obs, alone, sim))
        # the agents read from the pool's table are the replay of the slots' windows cut with their agents' samples
        # at each slot's sample (history included); the slots hold no copy of them, nor does their batch
        assert sim._pool_tracks and sim._tracks is None and sim.batch.agent_xy.shape[2] == 0
        windows = env.windows.take(env.scene, env.start, sim.steps)
        replay = replay_agents(windows, sim.N + 1, sim.K)
        if challenge == "static":
            replay.valid[:, :, sim.K :] = False
        b, j = torch.arange(B), sim.K + sim.t
        h = j[:, None] + torch.arange(-sim.K, 1)
        for name in ("xy", "heading", "vel", "size", "valid"):
            mine = getattr(replay, name)  # (B, A, J, ...): the windows' replay, static rule applied
            assert torch.equal(getattr(obs, f"agent_{name}"), mine[b, :, j]), name
            assert torch.equal(getattr(sim.tracks, name), mine), name  # (gathered from the pool's table, for the record)
            if name != "size":  # (the observation's history has no sizes)
                assert torch.equal(getattr(obs, f"agent_history_{name}"), mine[b[:, None], :, h].movedim(1, 2)), name
        assert torch.equal(obs.agent_type, replay.type)
        if challenge == "static":
            assert not obs.agent_valid.any()
    assert restarts > 0


def test_row_copies_are_torchs(scenes):
    """put_rows / select_rows (one memcpy a row, the C kernel copy_runs) and WindowSource.take (one run a window) give
    torch's index_copy_ / index_select / slices, on every dtype the batch holds; out-of-range rows fall back to
    torch's checks."""
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64, torch.int64, torch.int8, torch.bool):
        src = (torch.randn(7, 128, 160, generator=g) * 50).to(dtype)  # (rows of 20,480: copy_runs takes them)
        dst = (torch.randn(11, 128, 160, generator=g) * 50).to(dtype)
        rows, idx = torch.tensor([9, 0, 4, 10]), torch.tensor([6, 6, 0, 3])
        want = dst.clone().index_copy_(0, rows, src.index_select(0, idx))
        before = _kernels.taken()["copy_runs"]
        put_rows(dst, rows, select_rows(src, idx))
        assert torch.equal(dst, want), dtype
        if _kernels.library() is not None and not _kernels.disabled():
            assert _kernels.taken()["copy_runs"] == before + 2  # the C copies ran
        with pytest.raises(IndexError):
            select_rows(src, torch.tensor([7]))
    env = TruckEnv(scenes, num_envs=4, challenge="reactive", seed=0)
    win = env.windows
    idx, start, steps = torch.tensor([3, 0, 3, 15]), torch.tensor([0, 40, 7, 100]), torch.tensor([150, 100, 150, 30])
    got = win.take(idx, start, steps)
    J = win.length
    for name, pad in win.padded.items():
        want = pad[idx[:, None], torch.arange(J) + start[:, None]] if not name.startswith("agent_") else \
            pad[idx[:, None, None], torch.arange(pad.shape[1])[None, :, None], (torch.arange(J) + start[:, None])[:, None]]
        assert torch.equal(getattr(got, name), want), name
    assert win.take(idx, start, steps, agents=False).agent_xy.shape == (4, win.padded["agent_xy"].shape[1], 0, 2)
