"""The C kernels of the IDM leader search (``nutruck.agents._idm_kernels``) against the torch code they
transcribe: the shipped scenes and a small straight-road scene (fewer objects than fine candidates), both
dtypes, along whole runs and on scrambled states (objects stacked on one point, on path points and on
the window's ends, axis-aligned and random headings, red lights, removed agents, agents at the path's
end); the lanes' bounding boxes of the placement; the sparse same-scenario pairs; and the fallback to torch."""

from __future__ import annotations

import math

import pytest
import torch
from engine_scenarios import straight_scenario
from kernel_checks import fast, kernel_calls, torch_only, without_library

from nutruck import _kernels
from nutruck.control import LogPlaybackController, PurePursuitController
from nutruck.planning.expert import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.schema import TrafficLightState
from nutruck.sim.engine import Simulation, simulate

pytestmark = pytest.mark.usefixtures("kernels")


def leaders_both(idm, sim, j, v0, monkeypatch):
    """``_leaders`` by the kernels (checked to have run) and by the torch code, with the ego of ``sim`` at buffer
    sample ``j``."""
    ego = (sim.ego_xy[:, j], sim.ego_heading[:, j], sim.ego_vel[:, j])
    return fast(idm._leaders, j, v0, ego, kernels=("idm_leaders",)), torch_only(idm._leaders, j, v0, ego)


def assert_same(fast, ref):
    for a, b in zip(fast, ref):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(torch.nan_to_num(a, 1e30), torch.nan_to_num(b, 1e30)), (a - b).abs().max()


def current_v0(idm):
    i, _ = idm._index(idm.s)
    return idm.point_v0.gather(1, i[:, None])[:, 0]


def scenes(which: str, dtype: torch.dtype):
    if which == "shipped":
        return collate(load_scenarios(), dtype=dtype)
    objs = [dict(x=-40.0, y=0.0, vx=8.0), dict(x=-20.0, y=0.0, vx=6.0), dict(x=30.0, y=0.0, vx=2.0), dict(x=-30.0, y=3.5, vx=7.0)]
    return collate([straight_scenario("few", speed=4.0, objects=objs, sim_steps=60)], dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("which", ["shipped", "few"])
def test_leaders_match_torch_along_a_run(which, dtype, monkeypatch):
    sim = Simulation(scenes(which, dtype), ExpertPlanner(), PurePursuitController(), challenge="reactive")
    idm = sim.idm
    assert idm.n > 0
    steps = 0
    while not sim.done and steps < 40:
        if steps % 3 == 0:
            assert_same(*leaders_both(idm, sim, sim.K + sim.k, current_v0(idm), monkeypatch))
        sim.step()
        steps += 1


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("which", ["shipped", "few"])
def test_leaders_match_torch_on_scrambled_states(which, dtype, monkeypatch):
    batch = scenes(which, dtype)
    sim = Simulation(batch, ExpertPlanner(), PurePursuitController(), challenge="reactive")
    for _ in range(5):
        sim.step()
    idm, j = sim.idm, sim.K + sim.k
    g = torch.Generator().manual_seed(7)
    n = idm.n
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64).to(dtype)  # noqa: E731
    s0, v0_, alive0 = idm.s.clone(), idm.v.clone(), idm.alive.clone()
    for trial in range(12):
        # agents anywhere on their paths (some at the start or the very end), any speed, some removed
        u = rnd(n)
        s = torch.where(u < 0.1, torch.zeros_like(u), torch.where(u > 0.9, idm.length, u * idm.length))
        idm.s, idm.v = s, rnd(n) * 20
        idm.alive = alive0 & (rnd(n) > 0.15)
        idm._posed = (None, None, None)
        # objects: on path points of the agents (some exactly on the window's points, some stacked on one
        # point), near them, or where they were; headings axis-aligned or random
        rows = idm.obj_lin
        no = rows.numel()
        xy = sim.tracks.xy.select(2, j).reshape(-1, 2)
        hd = sim.tracks.heading.select(2, j).reshape(-1)
        valid = sim.tracks.valid.select(2, j).reshape(-1)
        host = torch.randint(n, (no,), generator=g)
        arc = (idm.s[host] + (torch.randint(-3, 25, (no,), generator=g) * 4).to(dtype)).clamp(0, None)
        pidx = (arc / idm.p.path_spacing).round().long().clamp(0, idm.M - 1)
        on_path = idm.path[host, pidx]
        lateral = torch.where(rnd(no) < 0.5, torch.zeros(no, dtype=dtype), (rnd(no) - 0.5) * 8)
        pos = on_path + lateral[:, None] * torch.tensor([0.0, 1.0], dtype=dtype)
        kind = torch.randint(4, (no,), generator=g)
        stacked = pos[0].expand(no, 2)
        new_xy = torch.where((kind == 0)[:, None], xy[rows], torch.where((kind == 1)[:, None], stacked, pos))
        new_h = torch.where(rnd(no) < 0.5, torch.randint(-2, 3, (no,), generator=g).to(dtype) * (math.pi / 2),
                            (rnd(no) - 0.5) * 2 * math.pi)
        xy[rows] = new_xy
        hd[rows] = new_h
        valid[rows[n:]] = rnd(no - n) > 0.1
        # red lights on random lanes
        t = (batch.sim_start + (j - sim.K)).clamp_max(batch.lane_traffic_light.shape[1] - 1)
        tl = batch.lane_traffic_light
        bi = torch.arange(batch.batch_size)
        red = torch.rand(tl.shape[0], tl.shape[2], generator=g) < 0.3
        tl[bi, t] = torch.where(red, torch.full_like(tl[bi, t], int(TrafficLightState.RED)), tl[bi, t])
        assert_same(*leaders_both(idm, sim, j, current_v0(idm), monkeypatch))
    idm.s, idm.v, idm.alive = s0, v0_, alive0


def test_falls_back_to_torch_without_the_library(monkeypatch):
    batch = scenes("few", torch.float32)
    # the ego played back from the log, so that both runs see the same ego (the truck's own fast path is not exact)
    got = fast(simulate, batch, ExpertPlanner(), LogPlaybackController(), challenge="reactive", kernels=("idm_leaders",))
    without_library(monkeypatch)
    with kernel_calls() as calls:
        ref = simulate(batch, ExpertPlanner(), LogPlaybackController(), challenge="reactive")
    assert not calls
    for name in ("agent_xy", "agent_heading", "agent_vel", "agent_valid"):
        assert torch.equal(getattr(got, name), getattr(ref, name))


def test_takes_only_cpu_float_without_grad():
    x = torch.zeros(3)
    assert _kernels.takes("idm_leaders", x, torch.zeros(3, dtype=torch.long))
    assert not _kernels.takes("idm_leaders", x.half())
    assert not _kernels.takes("idm_leaders", x, torch.zeros(3, dtype=torch.float64))
    assert not _kernels.takes("idm_leaders", torch.zeros(3, requires_grad=True))


def test_pairs_by_group_equal_the_dense_nonzero():
    from nutruck.agents.idm import _pairs_by_group

    g = torch.Generator().manual_seed(0)
    for _ in range(100):
        B = int(torch.randint(1, 6, (1,), generator=g))
        left = torch.randint(B, (int(torch.randint(0, 20, (1,), generator=g)),), generator=g)
        right = torch.randint(B, (int(torch.randint(0, 20, (1,), generator=g)),), generator=g)
        i, j = _pairs_by_group(left, right, B)
        ei, ej = torch.nonzero(left[:, None] == right[None, :], as_tuple=True)
        assert torch.equal(i, ei) and torch.equal(j, ej)
