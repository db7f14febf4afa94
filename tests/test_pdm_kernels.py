"""PDM-Closed's C kernels (nutruck/planning/pdm/pdm_kernels.c) against their torch code, on the shipped scenes: the
corridor test of the leading-agent search and the scorer's first at-fault-collision and time-to-collision slots,
equal bit for bit (the kernels are transcriptions; the torch code is the reference and the fallback); and the
scorer's ego areas on the lanes near the proposals against every lane."""

from __future__ import annotations

import pytest
import torch
from engine_scenarios import pdm_on_shipped_scenes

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
    planner, batch = pdm_on_shipped_scenes(3)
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


def _ego_area_inputs(last):
    """The last plan's simulated proposal states as the scorer's ego areas read them: box centres ``(B, N, T1, 2)``,
    corners of a 5.2 x 2.3 m box 1.4 m ahead of the rear axle, the batch, its route lanes."""
    pl, batch = last
    states = pl["states"]
    B, N, T1, _ = states.shape
    h = states[..., 2]
    center = states[..., :2] + 1.4 * unit(h)
    corners = box_corners(center, h, torch.full((B, N, T1), 5.2, dtype=h.dtype), torch.full((B, N, T1), 2.3, dtype=h.dtype))
    return center, corners, batch, batch.lane_on_route & batch.lane_valid


def test_ego_areas_on_the_lanes_near_equal_every_lane(last):
    """The scorer's ego areas, tested on the lanes near each scenario's proposals only, equal the test on every lane."""
    center, corners, batch, route = _ego_area_inputs(last)
    B, N, T1 = center.shape[:3]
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


def test_leaders_kernel_equals_torch(last, monkeypatch):
    """The leading-object search in C (pdm_leaders) against the torch code: the same leaders, bit for bit, for all
    15 proposals at every search step of the unroll, and for one proposal per scenario (the chosen one's tail)."""
    un = last[0]["unroll"]
    B, N = un.B, un.K * un.Np
    M = un.p.proposal_poses

    def unroll(rows, t0, t1):
        un.lead.zero_()
        un.run(t0, t1, rows)
        return un.lead.clone(), un.poses.clone()

    for rows, t0, t1 in ((torch.arange(N)[None].expand(B, N), 1, M), (last[0]["best"][:, None], M + 1, un.p.trajectory_poses)):
        (ref_l, ref_p), (got_l, got_p) = _both(monkeypatch, lambda: unroll(rows, t0, t1), "pdm_leaders")
        has = ref_l[..., 2] == 0  # an object ahead (rear length 0), not the free road
        assert int(has.sum()) > 100 and bool((~has).any())  # not vacuous
        assert torch.equal(ref_l, got_l) and torch.equal(ref_p, got_p)


def _simulate_inputs(seed: int, B: int = 24, N: int = 15, M1: int = 41):
    g = torch.Generator().manual_seed(seed)
    f64 = dict(dtype=torch.float64)
    steps = torch.rand(B, N, M1, 3, generator=g, **f64) * torch.tensor([1.5, 0.3, 0.08], **f64)
    steps[..., 2] -= 0.04
    poses = torch.cumsum(steps, 2)
    poses[..., 2] = poses[..., 2] + 3.0  # headings across the +-pi seam
    speed_steer_accel = torch.rand(B, 3, generator=g, **f64) * torch.tensor([8.0, 0.4, 2.0], **f64) - torch.tensor([0, 0.2, 1.0], **f64)
    state0 = torch.cat([poses[:, 0, 0, :3], speed_steer_accel], -1)
    poses[:3] = poses[:3, :, :1]  # standing proposals (every pose the same), from rest and from a roll
    state0[:2, 3:] = 0
    poses[3, :, :, :2] = poses[3, :, :1, :2] + torch.linspace(0, 1e-3, M1, **f64)[:, None]  # creeping: a near-singular fit
    return poses, state0


@pytest.mark.parametrize("vehicle", ["car", "det"])
@pytest.mark.parametrize("seed", [0, 1])
def test_simulate_kernel_equals_torch(vehicle, seed):
    """The proposals' simulation in C (pdm_simulate: profile fit, LQR and bicycle steps) against the torch code, on
    random proposals with standing, creeping and seam-crossing ones: equal to rounding (libm's transcendental
    functions, the curvature fit by Cholesky on its normal equations in closed form)."""
    from nutruck.control.config import controller_params
    from nutruck.control.lqr import LQRParams
    from nutruck.planning.pdm.simulation import simulate as sim
    from nutruck.vehicle.bicycle import KinematicBicycle
    from nutruck.vehicle.params import BicycleParams

    lqr = controller_params("lqr", LQRParams)
    model = KinematicBicycle(BicycleParams() if vehicle == "car" else BicycleParams.for_det())
    poses, state0 = _simulate_inputs(seed)
    ref = sim(poses, state0, model, lqr, fast=False)
    before = _kernels.taken()["pdm_simulate"]
    got = sim(poses, state0, model, lqr)
    assert _kernels.taken()["pdm_simulate"] > before
    assert got.shape == ref.shape and bool(torch.isfinite(ref).all())
    assert float((got - ref).abs().max()) < 1e-9
    assert bool((got[:2, :, :, 3].abs() < 1e-12).all())  # standing from rest stays put


def test_simulate_kernel_profiles_equal_torch_loop():
    """With the torch fit's profiles passed in, the C steps alone equal the torch loop to rounding."""
    from nutruck.control.config import controller_params
    from nutruck.control.lqr import LQRParams, fit_profiles
    from nutruck.planning.pdm import _pdm_kernels
    from nutruck.planning.pdm.simulation import simulate as sim
    from nutruck.vehicle.bicycle import KinematicBicycle

    lqr = controller_params("lqr", LQRParams)
    model = KinematicBicycle()
    poses, state0 = _simulate_inputs(2)
    B, N, M1, _ = poses.shape
    flat = poses.reshape(B * N, M1, 3)
    v, k = fit_profiles(flat, lqr, tuplan=True)
    state = state0[:, None].expand(B, N, 6).reshape(B * N, 6)
    got = _pdm_kernels.simulate(flat, state, lqr, model.params, True, v_prof=v, k_prof=k).view(B, N, M1, 6)
    ref = sim(poses, state0, model, lqr, fast=False)
    assert float((got - ref).abs().max()) < 1e-11


def test_areas_kernel_equals_torch(last, monkeypatch):
    """The ego areas' reduction in C (pdm_areas) against the torch code, on the last plan's simulated states."""
    center, corners, batch, route = _ego_area_inputs(last)
    ref, got = _both(monkeypatch, lambda: scorer.ego_areas(center, corners, batch, route), "pdm_areas")
    for r, g in zip(ref, got):
        assert bool(r.any()) and bool((~r).any())  # not vacuous
        assert torch.equal(r, g)


def test_project_kernel_equals_torch(last, monkeypatch):
    """The path projection in C (pdm_project) against route.project_polyline, bit for bit: the proposals' ends on
    the centreline and random points (near, far, beyond the ends) on every path."""
    un = last[0]["unroll"]
    paths = un.paths
    B, K = paths.length.shape
    g = torch.Generator().manual_seed(0)
    pick = paths.xyh[..., :2].gather(2, torch.randint(0, paths.xyh.shape[2], (B, K, 12, 1), generator=g).expand(B, K, 12, 2))
    pts = pick + torch.randn(B, K, 12, 2, generator=g, dtype=pick.dtype) * torch.tensor([0.5, 5.0, 60.0]).repeat(4)[None, None, :, None]
    ends = un.poses[:, :, [0, -1], :2].reshape(B, 1, -1, 2)
    for args in ((pts,), (ends, 0), (pts[:, 2:3], 2)):
        ref, got = _both(monkeypatch, lambda: paths.project(*args), "pdm_project")
        for key in ("arc", "lateral", "heading"):
            assert torch.equal(ref[key], got[key]), key


def test_interpolate_kernel_equals_torch(last, monkeypatch):
    """The path interpolation in C (pdm_interpolate) against route.Paths.interpolate's torch code, bit for bit: the
    proposals' progress, and arc lengths before the start, on the vertices, beyond the end."""
    un = last[0]["unroll"]
    paths = un.paths
    B, K = paths.length.shape
    g = torch.Generator().manual_seed(1)
    s = torch.cat([un.progress.view(B, K, -1), paths.cum[..., :7], paths.length[..., None] * torch.rand(B, K, 20, generator=g,
                   dtype=paths.cum.dtype) * 1.3 - 2.0], -1)
    ref, got = _both(monkeypatch, lambda: paths.interpolate(s), "pdm_interpolate")
    assert torch.equal(ref, got)


def test_idm_kernel_equals_torch(last, monkeypatch):
    """The IDM steps in C (pdm_idm: the step and the pose on the path, torch's pow) against Unroll.idm's torch code,
    bit for bit, over the 4 s unroll of every proposal and the 8 s of one per scenario."""
    un = last[0]["unroll"]
    B, N = un.progress.shape[:2]
    rows = torch.arange(N)[None].expand(B, N)

    def unroll():
        un.run(1, un.p.proposal_poses, rows)
        un.run(un.p.proposal_poses + 1, un.p.trajectory_poses, rows[:, 3:4] + torch.arange(B)[:, None] % 2)  # some rows
        return un.progress.clone(), un.speed.clone(), un.poses.clone(), un.lead.clone()

    ref, got = _both(monkeypatch, unroll, "pdm_idm")
    for r, g in zip(ref, got):
        assert torch.equal(r, g)


def test_red_lights_holding_the_path_by_bounding_box_equal_every_vertex(monkeypatch):
    """The red lights' test of the path vertices (proposals.Unroll._red_holds_path) on the vertices in each polygon's
    bounding box equals the test of every vertex, and the corridor test of the polygons' vertices projected only near
    the path's window (Unroll._red_corridor) that of every vertex, at every plan of a closed loop where red lights
    are on the route."""
    from nutruck.planning.pdm.proposals import Unroll

    seen = {"red": 0, "held": 0, "corridor": 0}
    orig, orig_corridor = Unroll._red_holds_path, Unroll._red_corridor

    def both(self, dense=False):
        got, ref = orig(self), orig(self, dense=True)
        assert torch.equal(got, ref)
        seen["red"] += int(self.fc.red_valid.sum())
        seen["held"] += int(got.sum())
        return got

    def both_corridor(self):
        got, ref = orig_corridor(self), orig_corridor(self, dense=True)
        assert torch.equal(got, ref)
        seen["corridor"] += int(got.sum())
        return got

    monkeypatch.setattr(Unroll, "_red_holds_path", both)
    monkeypatch.setattr(Unroll, "_red_corridor", both_corridor)
    scenes = load_scenarios()
    for s in scenes:
        s.sim_num_steps = min(s.sim_num_steps, 25)
    simulate(collate(scenes), PLANNERS["pdm-closed"](), build_controller("ilqr"), challenge="reactive", vehicle="det")
    assert seen["red"] > 0 and seen["held"] > 0 and seen["corridor"] > 0  # not vacuous
