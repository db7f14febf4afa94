"""The C kernels of the collision and time-to-collision metrics (``nutruck.metrics._box_kernels``) against the
torch code they transcribe: random scenes with many touching and nearly touching boxes, tracks driving at
the ego, both dtypes, strided agent tensors, empty agent sets (each comparison checks that the kernels took the
calls); and the fallback to torch."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from kernel_checks import fast, kernel_calls, torch_only, without_library

from nutruck.geometry import box_corners
from nutruck.metrics import _box_kernels
from nutruck.metrics.collisions import classify_collisions, first_overlap, overlaps
from nutruck.metrics.config import MetricConfig
from nutruck.metrics.ttc import time_to_collision

pytestmark = pytest.mark.usefixtures("kernels")

DT = 0.1
CONFIG = MetricConfig()


def scene(B: int, A: int, K: int, dtype: torch.dtype, seed: int) -> SimpleNamespace:
    """A frame (the fields the two metrics read) of egos at constant velocity and tracks that touch the ego's
    box exactly or nearly (side by side, nose to tail, corner to corner, moving along), that drive at it or
    that are anywhere around; agent tensors are strided views of a longer time axis, as in the history."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=f64)  # noqa: E731
    pick = lambda values, *s: torch.tensor(values, dtype=f64)[torch.randint(len(values), s, generator=g)]  # noqa: E731
    # ego: axis-aligned headings (exact corners) or any; some stopped
    h0 = torch.where(rnd(B) < 0.5, pick([0.0, math.pi / 2, math.pi, -math.pi / 2], B), rnd(B) * 2 * math.pi - math.pi)
    v0 = torch.where(rnd(B) < 0.2, torch.zeros(B, dtype=f64), rnd(B) * 15)
    length, width = pick([4.0, 5.0, 12.5], B), pick([2.0, 2.5], B)
    t = torch.arange(K, dtype=f64) * DT
    d = torch.stack([h0.cos(), h0.sin()], -1)
    center = pick([0.0, 1.0], B, 1, 2) + (v0[:, None] * t)[..., None] * d[:, None]
    heading = h0[:, None].expand(B, K)
    # tracks: kind 0 touching and moving along, 1 driving at the ego, 2 anywhere
    kind = torch.randint(3, (B, A), generator=g)
    al, aw = pick([1.0, 2.0, 4.0, 4.5], B, A), pick([1.0, 2.0, 1.8], B, A)
    turn = pick([0.0, math.pi / 2, math.pi], B, A)
    side = pick([-1.0, 1.0], B, A)
    eps = torch.where(rnd(B, A) < 0.5, torch.zeros(B, A, dtype=f64), pick([1e-7, -1e-7, 1e-4, -1e-3, 0.05], B, A))
    ext_l = torch.where(turn == math.pi / 2, aw, al)  # the track's extent along the ego axis
    ext_w = torch.where(turn == math.pi / 2, al, aw)
    mode = torch.randint(3, (B, A), generator=g)  # nose to tail, side by side, corner to corner
    along = torch.where(mode == 1, rnd(B, A) * 0, side * (length[:, None] + ext_l) / 2)
    across = torch.where(mode == 0, torch.zeros(B, A, dtype=f64), side * (width[:, None] + ext_w) / 2)
    along = along + eps * side
    rel = torch.stack([along, across], -1)  # in the ego frame
    rot = lambda v, h: torch.stack([h.cos() * v[..., 0] - h.sin() * v[..., 1], h.sin() * v[..., 0] + h.cos() * v[..., 1]], -1)  # noqa: E731
    touch_xy = center[:, None] + rot(rel, h0[:, None])[:, :, None]  # (B, A, K, 2) moving with the ego
    touch_h = (h0[:, None] + turn)[..., None].expand(B, A, K)
    touch_v = (v0[:, None] * d)[:, None, None].expand(B, A, K, 2)
    # driving at the ego from ahead (head on or crossing), from 5 to 40 m
    dist, lat = 5 + rnd(B, A) * 35, (rnd(B, A) - 0.5) * 6
    start = center[:, None, 0] + rot(torch.stack([dist, lat], -1), h0[:, None])
    ah = h0[:, None] + pick([math.pi, math.pi / 2, -math.pi / 2, math.pi * 0.9], B, A)
    av = torch.where(rnd(B, A) < 0.2, torch.zeros(B, A, dtype=f64), rnd(B, A) * 12)
    vel = av[..., None] * torch.stack([ah.cos(), ah.sin()], -1)
    at_xy = start[:, :, None] + t[:, None] * vel[:, :, None]
    at_h = ah[..., None].expand(B, A, K)
    at_v = vel[:, :, None].expand(B, A, K, 2)
    # anywhere within 30 m, any heading and speed
    any_xy = center[:, None, :1] + (rnd(B, A, 1, 2) - 0.5) * 60 + t[:, None] * (rnd(B, A, 1, 2) - 0.5) * 8
    any_h = (rnd(B, A, 1) * 2 * math.pi - math.pi).expand(B, A, K)
    any_v = ((rnd(B, A, 1, 2) - 0.5) * 8).expand(B, A, K, 2)
    sel = lambda a, b_, c: torch.where((kind == 0).view(B, A, *[1] * (a.dim() - 2)), a, torch.where((kind == 1).view(B, A, *[1] * (a.dim() - 2)), b_, c))  # noqa: E731
    xy, h, v = sel(touch_xy, at_xy, any_xy), sel(touch_h, at_h, any_h), sel(touch_v, at_v, any_v)
    size = torch.stack([al, aw, torch.full_like(al, 1.5)], -1)[:, :, None].expand(B, A, K, 3)
    # strided like the history: a longer time axis, (B, A, T, ...) views
    pad = 5

    def strided(x: torch.Tensor) -> torch.Tensor:
        buf = torch.zeros(B, A, K + pad, *x.shape[3:], dtype=dtype)
        buf[:, :, :K] = x
        return buf[:, :, :K]

    n_valid = K - torch.randint(3, (B,), generator=g)
    valid = torch.arange(K)[None] < n_valid[:, None]
    appear, vanish = torch.randint(K // 2, (B, A), generator=g), K // 2 + torch.randint(K // 2 + 1, (B, A), generator=g)
    k = torch.arange(K)
    agent_valid = (k >= appear[..., None]) & (k < vanish[..., None]) & (rnd(B, A, 1) < 0.9) & valid[:, None]
    center, heading, length, width = center.to(dtype), heading.to(dtype), length.to(dtype), width.to(dtype)
    speed = (v0[:, None].expand(B, K) * torch.where(rnd(B, K) < 0.05, 0.0, 1.0)).to(dtype)
    rear_to_center = (length * 0.3)[:, None, None]
    return SimpleNamespace(
        valid=valid, center=center, heading=heading, length=length, width=width,
        corners=box_corners(center, heading, length[:, None].expand(B, K), width[:, None].expand(B, K)),
        rear_axle=center - rear_to_center * torch.stack([heading.cos(), heading.sin()], -1), speed=speed,
        rear_in_intersection=rnd(B, K) < 0.3,
        agent_xy=strided(xy), agent_heading=strided(h), agent_vel=strided(v), agent_size=strided(size),
        agent_type=torch.randint(7, (B, A), generator=g), agent_valid=agent_valid,
    )


def metrics(frame, in_common):
    col = classify_collisions(frame, in_common, CONFIG)
    ttc, score = time_to_collision(frame, in_common, col, CONFIG)
    return col, ttc, score, overlaps(frame)


def torch_path(monkeypatch, fn, *args):
    return torch_only(fn, *args)


def fast_metrics(frame, in_common):
    """:func:`metrics` on the C path: both kernels must have run."""
    return fast(metrics, frame, in_common, kernels=("box", "ttc"))


def assert_same(fast, slow):
    col_f, ttc_f, score_f, hit_f = fast
    col_s, ttc_s, score_s, hit_s = slow
    for name in ("score", "first_sample", "kind", "at_fault", "at_fault_sample", "counts"):
        assert torch.equal(getattr(col_f, name), getattr(col_s, name)), name
    assert torch.equal(ttc_f, ttc_s)
    assert torch.equal(score_f, score_s)
    assert torch.equal(hit_f, hit_s)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernels_match_torch(monkeypatch, dtype, seed):
    frame = scene(12, 40, 31, dtype, seed)
    in_common = torch.rand(frame.valid.shape, generator=torch.Generator().manual_seed(seed)) < 0.5
    got = fast_metrics(frame, in_common)
    slow = torch_path(monkeypatch, metrics, frame, in_common)
    assert_same(got, slow)
    fast = got
    # the scenes exercise every rule: collisions of several types, touching boxes, finite TTC below the bound
    col, ttc = fast[0], fast[1]
    assert (col.first_sample >= 0).sum() > 10
    assert len(set(col.kind[col.kind >= 0].tolist())) >= 3
    assert torch.isfinite(ttc).sum() > 10 and ((ttc > 0) & (ttc < CONFIG.least_min_ttc)).any()


def test_touching_boxes_overlap(monkeypatch):
    """Exact contact (axis-aligned, exact corners) counts as an overlap in both paths; 1e-4 m apart does not."""
    frame = scene(8, 30, 11, torch.float64, 5)
    B, A, K = frame.agent_valid.shape
    frame.heading = torch.zeros_like(frame.heading)
    frame.center = torch.stack(torch.broadcast_tensors(torch.arange(K) * 0.5, torch.arange(B)[:, None] * 0.25), -1).to(torch.float64)  # dyadic
    frame.corners = box_corners(frame.center, frame.heading, frame.length[:, None].expand(B, K), frame.width[:, None].expand(B, K))
    frame.agent_valid = frame.valid[:, None].expand(B, A, K).clone()
    gap = torch.tensor([0.0, 1e-4])[torch.arange(A) % 2]  # even tracks touch, odd ones do not
    xy = frame.center[:, None] + torch.stack([(frame.length[:, None] + 2.0) / 2 + gap, torch.zeros(B, A, dtype=torch.float64)], -1)[:, :, None]
    frame.agent_xy = xy.contiguous()
    frame.agent_heading = torch.zeros(B, A, K, dtype=torch.float64)
    frame.agent_size = torch.tensor([2.0, 2.0, 1.5], dtype=torch.float64).expand(B, A, K, 3).contiguous()
    hit = fast(overlaps, frame, kernels=("box",))
    assert torch.equal(hit, torch_path(monkeypatch, overlaps, frame))
    assert hit[:, 0::2][frame.agent_valid[:, 0::2]].all() and not hit[:, 1::2].any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_threads_and_long_batches(monkeypatch, dtype):
    """Rows split over threads give the same results."""
    frame = scene(40, 12, 21, dtype, 7)
    in_common = torch.zeros(frame.valid.shape, dtype=torch.bool)
    slow = torch_path(monkeypatch, metrics, frame, in_common)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        got = fast_metrics(frame, in_common)
    finally:
        torch.set_num_threads(n)
    assert_same(got, slow)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_empty_agent_sets(monkeypatch, dtype):
    frame = scene(3, 5, 9, dtype, 3)
    in_common = torch.ones(frame.valid.shape, dtype=torch.bool)
    for a in (0, 5):
        f = SimpleNamespace(**vars(frame))
        for name in ("agent_xy", "agent_heading", "agent_vel", "agent_size", "agent_type", "agent_valid"):
            setattr(f, name, getattr(frame, name)[:, :a])
        if a:
            f.agent_valid = torch.zeros_like(f.agent_valid)  # tracks, none valid
        got = fast_metrics(f, in_common) if a else metrics(f, in_common)  # no tracks at all: the torch code
        assert_same(got, torch_path(monkeypatch, metrics, f, in_common))
        assert torch.isinf(got[1]).all() and (got[0].first_sample == -1).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dot_threshold_is_the_arccos_rule(dtype):
    """The cosine bounds decide exactly as ``arccos`` against the angles, next to the bounds and anywhere."""
    ints = torch.int32 if dtype == torch.float32 else torch.int64
    for deg, side in ((CONFIG.ahead_angle_deg, "lt"), (CONFIG.behind_angle_deg, "gt"), (90.0, "lt"), (45.0, "gt")):
        angle = math.radians(deg)
        d = _box_kernels.dot_threshold(dtype, angle, side)
        assert d is not None
        at = torch.tensor([abs(d)], dtype=dtype).view(ints)
        near = (at + torch.arange(-300, 300, dtype=ints)).view(dtype) * (1 if d > 0 else -1)
        for x in (near, torch.rand(100_000, dtype=torch.float64).to(dtype) * 2.2 - 1.1):
            ang = torch.arccos(x.clamp(-1.0, 1.0))
            if side == "lt":
                assert torch.equal(ang < angle, x >= d)
            else:
                assert torch.equal(ang > angle, x <= d)


def test_fallback_without_library(monkeypatch):
    """NUTRUCK_NO_FASTPATH=1, no kernels, or no bound on the cosine run the torch code; the C path otherwise."""
    frame = scene(4, 10, 15, torch.float32, 11)
    in_common = torch.zeros(frame.valid.shape, dtype=torch.bool)
    got = fast_metrics(frame, in_common)
    assert_same(got, torch_only(metrics, frame, in_common))
    # no bound on the cosine (arccos not monotone): the TTC in torch, the collisions still in C
    with monkeypatch.context() as m:
        m.setattr(_box_kernels, "dot_threshold", lambda *a: None)
        col = classify_collisions(frame, in_common, CONFIG)
        with kernel_calls() as calls:
            ttc, _ = time_to_collision(frame, in_common, col, CONFIG)
        assert not calls and torch.equal(ttc, got[1])
    without_library(monkeypatch)
    with kernel_calls() as calls:
        assert_same(metrics(frame, in_common), got)
    assert not calls


def test_first_overlap_masks_invalid_samples(monkeypatch):
    """``first_overlap`` skips samples where the frame is not valid even if the track is marked valid there."""
    frame = scene(6, 20, 13, torch.float64, 4)
    frame.agent_valid = frame.agent_valid | (torch.rand(frame.agent_valid.shape, generator=torch.Generator().manual_seed(0)) < 0.5)
    frame.valid = frame.valid & (torch.arange(frame.valid.shape[1]) % 3 != 1)
    assert torch.equal(fast(first_overlap, frame, kernels=("box",)), torch_path(monkeypatch, first_overlap, frame))
