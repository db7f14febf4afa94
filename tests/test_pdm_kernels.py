"""PDM-Closed's C kernels (nutruck/planning/pdm/pdm_kernels.c) against their torch code, on the shipped scenes: the
corridor test of the leading-agent search and the scorer's first at-fault-collision and time-to-collision slots,
equal bit for bit (the kernels are transcriptions; the torch code is the reference and the fallback); and the
scorer's ego areas on the lanes near the proposals against every lane."""

from __future__ import annotations

import pytest
import torch

from nutruck import _kernels
from nutruck.control import build_controller
from nutruck.geometry import box_corners, points_in_polygons_sparse, unit
from nutruck.planning import PLANNERS
from nutruck.planning.pdm import scorer
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import simulate

pytestmark = pytest.mark.skipif(_kernels.library() is None, reason="the C kernels are not built")


@pytest.fixture(scope="module")
def last():
    """PDM-Closed's last plan after 3 closed-loop steps on the shipped scenes (forecast, unroll, simulated states)."""
    scenes = load_scenarios()
    for s in scenes:
        s.sim_num_steps = min(s.sim_num_steps, 3)
    batch = collate(scenes)
    planner = PLANNERS["pdm-closed"]()
    simulate(batch, planner, build_controller("ilqr"), challenge="reactive", vehicle="det")
    return planner.last, batch


def _both(monkeypatch, fn, kernel):
    """``fn()`` with the kernel ``kernel`` off (torch) and on (C); checks that the C run really took it."""
    with monkeypatch.context() as m:
        m.setattr(_kernels, "takes", lambda name, *a, **k: False)
        ref = fn()
    before = _kernels.taken()[kernel]
    got = fn()
    assert _kernels.taken()[kernel] > before
    return ref, got


def test_corridor_kernel_equals_torch(last, monkeypatch):
    un = last[0]["unroll"]

    def corridor():
        un.__dict__.pop("_corr", None)
        return un._box_corridor_all()

    (ref_in, ref_s), (got_in, got_s) = _both(monkeypatch, corridor, "pdm_corridor")
    assert int(ref_in.sum()) > 100  # not vacuous: objects in the corridors
    assert torch.equal(ref_in, got_in)
    assert torch.equal(ref_s[ref_in], got_s[got_in])


def test_pairs_kernel_equals_torch(last, monkeypatch):
    pl, batch = last
    fc, states = pl["forecast"], pl["states"]
    B, N, T1, _ = states.shape
    rear, h, v = states[..., :2], states[..., 2], states[..., 3]
    length, width = torch.full((B,), 5.2, dtype=h.dtype), torch.full((B,), 2.3, dtype=h.dtype)  # a large box: many pairs
    center = rear + 1.4 * unit(h)
    corners = box_corners(center, h, length[:, None, None].expand(B, N, T1), width[:, None, None].expand(B, N, T1))
    ego_r, obj_r = torch.hypot(length, width) / 2, torch.hypot(fc.length, fc.width) / 2
    t_idx = torch.arange(T1)
    samples = fc.sample(t_idx).clamp_max(fc.center.shape[2] - 1)
    offs = torch.tensor(scorer.TTC_OFFSETS)
    slot_t = t_idx.repeat_interleave(len(offs))
    slot_s = fc.sample(t_idx[:, None] + offs[None]).reshape(-1).clamp_max(fc.center.shape[2] - 1)
    shift = (offs.to(h.dtype) * 0.1).repeat(T1)
    ud = v.abs()[..., None] * unit(h)
    moving = v.abs() >= 0.5  # some states left out
    for args, J in (((t_idx, samples), T1), ((slot_t, slot_s, ud, shift, moving), T1 * len(offs))):
        ref, got = _both(monkeypatch, lambda: scorer._first_overlaps(corners, center, ego_r, obj_r, fc, *args), "pdm_pairs")
        assert int((ref < J).sum()) > 10 and bool((ref == J).any())  # not vacuous
        assert torch.equal(ref, got)


def test_ego_areas_on_the_lanes_near_equal_every_lane(last):
    """The scorer's ego areas, tested on the lanes near each scenario's proposals only, equal the test on every lane."""
    pl, batch = last
    states = pl["states"]
    B, N, T1, _ = states.shape
    h = states[..., 2]
    center = states[..., :2] + 1.4 * unit(h)
    corners = box_corners(center, h, torch.full((B, N, T1), 5.2, dtype=h.dtype), torch.full((B, N, T1), 2.3, dtype=h.dtype))
    route = batch.lane_on_route & batch.lane_valid
    got = scorer.ego_areas(center, corners, batch, route)
    pts = torch.cat([corners, center[..., None, :]], -2).reshape(B, N * T1 * 5, 2).to(batch.lane_polygon.dtype)
    inside = points_in_polygons_sparse(pts, batch.lane_polygon, batch.lane_polygon_valid, batch.lane_bounds)
    inside = (inside & batch.lane_valid[:, None]).view(B, N, T1, 5, -1)
    ci, ce = inside[..., :4, :], inside[..., 4, :]
    per_poly = ci.sum(-2)
    ref = (((per_poly > 0).sum(-1) > 1) & (per_poly != 4).all(-1), ci.any(-1).sum(-1) < 4, ~(ce & route[:, None, None]).any(-1))
    for r, g in zip(ref, got):
        assert bool(r.any()) and bool((~r).any())  # not vacuous
        assert torch.equal(r, g)
