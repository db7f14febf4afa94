"""The C kernels of nutruck.metrics._lane_kernels against the torch code they replace, on hand-made and
random lane graphs (each test runs the same call with the fast path on, checking that a kernel took it, and with
NUTRUCK_NO_FASTPATH=1)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from kernel_checks import fast, kernel_calls, torch_only, without_library
from metrics_fixtures import local, make_history, make_scenario, straight_path

import nutruck.geometry as geometry
from nutruck import _kernels
from nutruck.metrics import MetricConfig, compute_metrics, direction, lanes, progress, speed
from nutruck.metrics import _lane_kernels as lk
from nutruck.metrics.frame import adjacency_lists
from nutruck.scenario.batch import collate

pytestmark = pytest.mark.usefixtures("kernels")


def both(monkeypatch, fn, *args, kernels: tuple[str, ...] = ()):
    """``fn(*args)`` on the C path (``kernels``, or at least one kernel, took a call) and on the torch path."""
    return fast(fn, *args, kernels=kernels), torch_only(fn, *args)


def same(a, b):
    if isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            same(x, y)
        return
    assert a.dtype == b.dtype and a.shape == b.shape
    assert torch.equal(torch.nan_to_num(a.double(), 12345.0), torch.nan_to_num(b.double(), 12345.0))
    assert torch.equal(a.isnan(), b.isnan())


def random_graph(g: torch.Generator, B: int, L: int, S: int = 3, p_edge: float = 0.5):
    """Successor lists ``(B, L, S)`` (-1 padding, some slots empty) and the matching predecessor lists."""
    succ = torch.randint(0, L, (B, L, S), generator=g)
    succ = torch.where(torch.rand(B, L, S, generator=g) < p_edge, succ, -1)
    return adjacency_lists(succ, torch.ones(B, L, dtype=torch.bool))


def random_walk_sets(g: torch.Generator, B: int, K: int, L: int, extra: tuple[int, ...] = (), p_change: float = 0.15,
                     p_member: float = 0.12) -> torch.Tensor:
    """``(B, K, *extra, L)`` bool memberships that stay the same for a few samples, then change."""
    shape = (B, *extra, L)
    cur = torch.rand(shape, generator=g) < p_member
    out = []
    for _ in range(K):
        change = torch.rand((B, *extra, 1), generator=g) < p_change
        cur = torch.where(change, torch.rand(shape, generator=g) < p_member, cur)
        out.append(cur)
    return torch.stack(out, 1)


def trailing_valid(g: torch.Generator, B: int, K: int) -> torch.Tensor:
    n = torch.randint(1, K + 1, (B,), generator=g)
    return torch.arange(K)[None] < n[:, None]


def square_polygons(g: torch.Generator, B: int, L: int, Q: int = 6, dtype=torch.float64):
    """Axis-aligned squares (4 of ``Q`` ring points valid) around random centres in [0, 20]^2."""
    c = torch.rand(B, L, 1, 2, generator=g, dtype=dtype) * 20
    h = 1 + torch.rand(B, L, 1, 1, generator=g, dtype=dtype) * 3
    sq = torch.tensor([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=dtype)
    ring = torch.zeros(B, L, Q, 2, dtype=dtype)
    ring[:, :, :4] = c + h * sq
    ok = torch.zeros(B, L, Q, dtype=torch.bool)
    ok[:, :, :4] = True
    return ring, ok


@pytest.mark.parametrize("seed", range(6))
def test_get_route_matches_torch(monkeypatch, seed):
    g = torch.Generator().manual_seed(seed)
    B, K, L = 24, 40, 7 + seed
    succ = random_graph(g, B, L)
    conn = torch.rand(B, L, generator=g) < 0.6  # mostly connectors: the proximity rule fires
    inside = random_walk_sets(g, B, K, L, p_member=0.2)
    valid = trailing_valid(g, B, K)
    inside &= valid[..., None]
    isec = torch.rand(B, K, generator=g) < 0.3
    poly, poly_ok = square_polygons(g, B, L)
    points = torch.rand(B, K, 2, generator=g, dtype=torch.float64) * 20
    calls = []
    real = geometry.points_polygon_boundary_distance
    monkeypatch.setattr(geometry, "points_polygon_boundary_distance", lambda *a: calls.append(1) or real(*a))
    for prox in (0.0, 2.0, 1e9):
        got, ref = both(monkeypatch, lanes.get_route, inside, valid, points, isec, conn, succ, poly, poly_ok, prox,
                        kernels=("get_route", "pip_dist"))
        same(got, ref)
    assert calls, "the connector-proximity rule never fired"


def test_get_route_hand_made_graph(monkeypatch):
    """A lane 0 -> connector 1 -> lane 2 chain with a parallel connector 3 (0 -> 3 -> 2): the path's sets."""
    succ_lists = torch.tensor([[[1, 3], [2, -1], [-1, -1], [2, -1]]])
    succ = adjacency_lists(succ_lists, torch.ones(1, 4, dtype=torch.bool))
    conn = torch.tensor([[False, True, False, True]])
    K = 8
    inside = torch.zeros(1, K, 4, dtype=torch.bool)
    inside[0, :2, 0] = True
    inside[0, 2:5, 1] = True
    inside[0, 2:5, 3] = True  # on both connectors
    inside[0, 5:, 2] = True
    valid = torch.ones(1, K, dtype=torch.bool)
    poly, poly_ok = square_polygons(torch.Generator().manual_seed(1), 1, 4)
    points = torch.zeros(1, K, 2, dtype=torch.float64)
    fast, ref = both(monkeypatch, lanes.get_route, inside, valid, points, torch.zeros(1, K, dtype=torch.bool), conn, succ, poly, poly_ok, 1.0)
    same(fast, ref)
    assert fast[0, 0].tolist() == [True, False, False, False] and fast[0, -1].tolist() == [False, False, True, False]


@pytest.mark.parametrize("seed", range(4))
def test_remove_extra_lane_connectors_matches_torch(monkeypatch, seed):
    g = torch.Generator().manual_seed(100 + seed)
    B, K, L = 32, 30, 9
    succ = random_graph(g, B, L)
    conn = torch.rand(B, L, generator=g) < 0.5
    route = random_walk_sets(g, B, K, L, p_member=0.3, p_change=0.3)
    valid = trailing_valid(g, B, K)
    fast, ref = both(monkeypatch, lanes.remove_extra_lane_connectors, route, valid, conn, succ, kernels=("remove_extra",))
    same(fast, ref)


@pytest.mark.parametrize("seed", range(4))
def test_corners_route_and_common_route_match_torch(monkeypatch, seed):
    g = torch.Generator().manual_seed(200 + seed)
    B, K, L = 20, 35, 8 + 2 * seed
    succ = random_graph(g, B, L, p_edge=0.6)
    conn = torch.rand(B, L, generator=g) < 0.4
    inside = random_walk_sets(g, B, K, L, extra=(4,), p_member=0.2)
    valid = trailing_valid(g, B, K)
    fast, ref = both(monkeypatch, lanes.corners_route, inside, valid, conn, succ, kernels=("corners_route",))
    same(fast, ref)
    fast_c, ref_c = both(monkeypatch, lanes.in_common_or_connected_route, fast, succ, kernels=("in_common",))
    same(fast_c, ref_c)
    # random sets straight into the common-route rule (more connected pairs than corners_route leaves)
    sets = random_walk_sets(g, B, K, L, extra=(4,), p_member=0.35)
    same(*both(monkeypatch, lanes.in_common_or_connected_route, sets, succ, kernels=("in_common",)))


def test_single_sample_and_empty_sets(monkeypatch):
    g = torch.Generator().manual_seed(7)
    B, L = 5, 4
    succ = random_graph(g, B, L)
    conn = torch.zeros(B, L, dtype=torch.bool)
    for K in (1, 2):
        inside = torch.zeros(B, K, 4, L, dtype=torch.bool)
        valid = torch.ones(B, K, dtype=torch.bool)
        same(*both(monkeypatch, lanes.corners_route, inside, valid, conn, succ, kernels=("corners_route",)))
        poly, poly_ok = square_polygons(g, B, L)
        pts = torch.zeros(B, K, 2, dtype=torch.float64)
        same(*both(monkeypatch, lanes.get_route, inside[:, :, 0], valid, pts, valid, conn, succ, poly, poly_ok, 1.0))


@pytest.mark.parametrize("seed", range(4))
def test_expert_route_and_walk_match_torch(monkeypatch, seed):
    g = torch.Generator().manual_seed(300 + seed)
    B, K, L, R = 24, 50, 10, 6
    route = random_walk_sets(g, B, K, L, p_member=0.15)
    rb_of = torch.randint(0, 5, (B, L), generator=g)
    same(*both(monkeypatch, progress._route_entries, route, rb_of))
    inside = random_walk_sets(g, B, K, L, p_member=0.2)
    member = torch.rand(B, R, L, generator=g) < 0.2
    valid = trailing_valid(g, B, K)
    has_route = torch.rand(B, generator=g) < 0.8
    same(*both(monkeypatch, progress._walk, inside, member, valid, has_route))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_speed_limits_match_torch(monkeypatch, dtype):
    g = torch.Generator().manual_seed(400)
    B, K, L = 16, 40, 9
    succ = random_graph(g, B, L)
    limit = torch.randint(0, 4, (B, L), generator=g).to(dtype) * 5.0  # zeros: no check
    limit[0, 3] = float("nan")
    mv = SimpleNamespace(lane_speed_limit=limit, lane_valid=torch.rand(B, L, generator=g) < 0.9,
                         lane_speed_limit_is_default=torch.rand(B, L, generator=g) < 0.2,
                         lane_is_connector=torch.rand(B, L, generator=g) < 0.5)
    frame = SimpleNamespace(map=mv, successor=succ, valid=trailing_valid(g, B, K), center=torch.zeros(B, K, 2, dtype=dtype))
    route = random_walk_sets(g, B, K, L, p_member=0.2)
    for default in (False, True):
        cfg = MetricConfig(use_default_speed_limits=default)
        same(*both(monkeypatch, speed.speed_limits, frame, route, cfg, kernels=("speed_limits",)))


def arc_torch(points, lines, pv):
    return geometry.project_on_polylines(points[:, None], lines[:, None], pv[:, None])["arc"][:, 0, 0]


@pytest.mark.parametrize("P", [12, 99])  # long lines: the float32 cumulative sums
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_polyline_arc_matches_torch(dtype, P):
    g = torch.Generator().manual_seed(500)
    n = 3000
    lines = (torch.randn(n, P, 2, generator=g, dtype=torch.float64).cumsum(1) * 10.0 ** torch.randint(-2, 4, (n, 1, 1), generator=g)).to(dtype)
    npts = torch.randint(0, P + 1, (n,), generator=g)
    pv = torch.arange(P)[None] < npts[:, None]
    lines = torch.where(pv[..., None], lines, torch.zeros_like(lines))
    lines[::7, 3] = lines[::7, 2]  # zero-length segments
    pts = lines[torch.arange(n), torch.randint(0, P, (n,), generator=g)]  # on a vertex
    pts[1::3] = (lines[1::3, 1] + lines[1::3, 2]) / 2  # on a segment
    pts[2::3] += torch.randn(pts[2::3].shape, generator=g, dtype=torch.float64).to(dtype) * 3
    pv[:40, :4] = True
    lines[5, 2] = float("nan")  # a NaN distance in the middle of a line: argmin takes it
    pts[6] = float("nan")
    lines[7, 1] = float("inf")
    out = lk.polyline_arc(pts, lines, pv)
    same(out, torch_only(arc_torch, pts, lines, pv))
    rows = torch.randint(0, n, (500,), generator=g)
    same(lk.polyline_arc(pts[:500], lines, pv, rows), arc_torch(pts[:500], lines[rows], pv[rows]))


def test_baseline_arc_matches_torch(monkeypatch):
    g = torch.Generator().manual_seed(600)
    B, L, P, K = 6, 5, 40, 30
    lines = torch.randn(B, L, P, 2, generator=g).cumsum(2) * 4
    pv = torch.arange(P)[None, None] < torch.randint(1, P + 1, (B, L, 1), generator=g)
    view = SimpleNamespace(lane_centerline=lines, lane_point_valid=pv)
    pts = torch.randn(B, K, 2, generator=g) * 20
    lane = torch.randint(0, L, (B, K), generator=g)
    same(*both(monkeypatch, direction.baseline_arc, pts, lane, view, kernels=("polyline_arc",)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_near_boxes_matches_torch(monkeypatch, dtype):
    from nutruck.metrics import frame

    g = torch.Generator().manual_seed(700)
    B, G, M = 8, 60, 12
    lo = torch.rand(B, G, 2, generator=g, dtype=torch.float64) * 200
    bounds = torch.cat([lo, lo + torch.rand(B, G, 2, generator=g, dtype=torch.float64) * 30], -1).to(dtype)
    plo = torch.rand(B, M, 2, generator=g, dtype=torch.float64) * 200
    boxes = torch.cat([plo, plo + 10], -1).to(dtype)
    boxes_ok = torch.rand(B, M, generator=g) < 0.8
    bounds[0, :3] = float("nan")
    boxes[1, 0] = float("inf")
    bounds[2, 0] = boxes[2, 0] + torch.tensor([30.0, 0.0, 30.0, 0.0], dtype=dtype)  # exactly at the margin
    boxes_ok[2, 0] = True
    for margin in (0.0, 20.0, 0.1):
        same(*both(monkeypatch, frame._near, bounds, boxes, boxes_ok, margin, kernels=("near_boxes",)))


def test_lane_subset_plumbing_matches_torch(monkeypatch):
    g = torch.Generator().manual_seed(800)
    B, K, L = 10, 20, 30
    corners = random_walk_sets(g, B, K, L, extra=(4,), p_member=0.05)
    center = random_walk_sets(g, B, K, L, p_member=0.05)
    touched, ref = both(monkeypatch, lanes.lanes_touched, corners, center)
    same(touched, ref)
    same(touched, (corners.any(2) | center).any(1))
    idx, kept = lanes.lane_subset(touched)
    inl = torch.cat([corners, center[:, :, None]], 2)  # the frame's layout: its sets are strided views
    same(*both(monkeypatch, lanes.lanes_touched, inl[:, :, :4], inl[:, :, 4]))
    for x in (corners, center, center[:, 0], inl[:, :, :4], inl[:, :, 4], corners[:, :, :, None].expand(B, K, 4, 2, L)):
        same(*both(monkeypatch, lanes.nonempty, x))
        sub, sub_ref = both(monkeypatch, lanes.take_lanes, x, idx)
        same(sub, sub_ref)
        same(*both(monkeypatch, lanes.put_lanes, sub, idx, kept, L))
        back = lanes.put_lanes(sub, idx, kept, L)
        same(back, x & touched.reshape(B, *([1] * (x.dim() - 2)), L))


def test_norm_mode_found():
    assert _kernels.norm2_mode(torch.float32) is not None and _kernels.norm2_mode(torch.float64) is not None


def test_fallback_when_library_unavailable(monkeypatch):
    sets = torch.rand(3, 5, 9, generator=torch.Generator().manual_seed(1)) < 0.3
    without_library(monkeypatch)
    with kernel_calls() as calls:
        assert torch.equal(lanes.nonempty(sets), sets.any(-1))
    assert not calls


def test_compute_metrics_identical_on_both_paths(monkeypatch):
    """A drifting, swerving ego on the fixture road: every metric the same on both paths."""
    p = straight_path(10.0)
    drift = p.copy()
    drift[40:, 1] += torch.linspace(0, 6, len(p) - 40).numpy()
    swerve = p.copy()
    swerve[::-1] = p  # backwards
    sc = [make_scenario("a", p), make_scenario("b", p), make_scenario("c", p)]

    def run():
        batch = collate(sc, dtype=torch.float64)
        xy = torch.stack([local(batch, b, q) for b, q in enumerate([p, drift, swerve])])
        return compute_metrics(make_history(batch, xy, dtype=torch.float64), batch)

    got, ref = both(monkeypatch, run, kernels=("pip", "pip_dist", "get_route", "corners_route", "in_common",
                                                "expert_route", "route_walk", "polyline_arc", "speed_limits", "near_boxes",
                                                "take_lanes", "put_lanes", "lanes_touched", "nonempty"))
    assert got.keys() == ref.keys()
    for k in got:
        same(got[k], ref[k])
