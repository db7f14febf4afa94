"""The C kernels of the ego/track box tests of the collision and time-to-collision metrics on CPU
(``nutruck/metrics/box_kernels.c``).

They walk the dense ``(B, A, K)`` agent tensors directly (strided views of the history, no nonzero and no
gathers) and are faithful transcriptions of the torch code they replace, bit for bit:
:func:`nutruck.metrics.collisions.overlaps` (circle pre-check, then the separating-axis test of
:func:`nutruck.geometry.boxes_overlap` on :func:`nutruck.geometry.box_corners`) and the candidate rules,
elongated-box pre-check and :func:`nutruck.metrics.ttc.first_overlap_step` of
:func:`nutruck.metrics.ttc.time_to_collision`.

Only exact IEEE operations run in C (``+ - * /``, ``sqrt``, ``fma``, ``hypot``), in torch's order:
``torch.linalg.norm`` of a 2-vector ``(x, y)`` is ``sqrt(fma(y, y, x * x))``, a 2-long ``einsum`` / ``sum``
is ``a0 * b0 + a1 * b1``; float32 ``torch.hypot`` is libm's ``hypot``, float64 ``torch.hypot`` differs from
it by an ulp for about 0.5 % of inputs (its vectorised variant).  The kernels' ``hypot`` only enters the
circumscribed-circle pre-checks (collisions, TTC's elongated boxes), where an ulp changes the outcome only
when two boxes' circumscribed circles touch within an ulp, i.e. corners meeting exactly on the centre line.  The transcendental parts stay in
torch, whose vectorised ``cos`` / ``sin`` / ``arccos`` need not match libm's: each kernel runs in two
passes, the first lists the entries that need the cosine and sine of the track heading (and their
headings), torch computes those on the short list, the second pass uses them.  The angle rules compare
``arccos(dot)`` with a threshold; since ``arccos`` is monotone, that is a comparison of ``dot`` with the
boundary value found once per dtype and angle with torch's own ``arccos`` (:func:`dot_threshold`).
Far tracks are dropped early by conservative bounds (``hypot(l, w) <= |l| + |w|``, a track box moves
at most ``|v| * step`` per step) with margins far above rounding, so they only drop what the exact tests
reject.  The callers (:mod:`.collisions`, :mod:`.ttc`) call these wrappers where :func:`nutruck._kernels.takes`
lets the kernels take the frame (with ``norm2="fused"``: the kernels compute ``torch.linalg.norm`` in the fused
form), and run their torch code otherwise.
"""

from __future__ import annotations

import torch

from .._kernels import ctype, parallel, ptr, struct, variant

_THRESHOLDS: dict[tuple[torch.dtype, float, str], float | None] = {}
_MIN_ROWS_PER_THREAD = 16
_MAX_LISTED = 1 << 24


def _agent(t: torch.Tensor) -> torch.Tensor:
    """An agent tensor as the kernels read it: any strides on ``(B, A, K)``, the rest contiguous."""
    if t.dim() > 3 and not t[0, 0, 0].is_contiguous():
        return t.contiguous()
    return t


def dot_threshold(dtype: torch.dtype, angle: float, side: str) -> float | None:
    """The boundary ``d`` of ``arccos(clamp(dot, -1, 1))`` against ``angle`` (rad) as torch computes it in
    ``dtype``: ``side="lt"``: ``arccos(dot) < angle`` iff ``dot >= d``; ``side="gt"``: ``arccos(dot) >
    angle`` iff ``dot <= d``.  Found by bisection over the floats of ``dtype`` and checked on the 2 * 4096
    floats around it (farther off, ``arccos``'s 1-ulp accuracy settles the side); ``None`` where torch's
    ``arccos`` is not monotone there (the callers then run their torch code)."""
    key = (dtype, float(angle), side)
    if key in _THRESHOLDS:
        return _THRESHOLDS[key]

    def rule(d: torch.Tensor) -> torch.Tensor:
        ang = torch.arccos(d.clamp(-1.0, 1.0))
        return ang < angle if side == "lt" else ~(ang > angle)  # "gt": True on the not-behind side

    one = lambda x: torch.tensor([x], dtype=dtype)  # noqa: E731
    lo, hi = one(-1.0), one(1.0)  # rule(lo) False, rule(hi) True
    result = None
    if not bool(rule(lo)) and bool(rule(hi)):
        while True:
            mid = (lo + hi) * 0.5
            if bool(mid == lo) or bool(mid == hi):
                break
            if bool(rule(mid)):
                hi = mid
            else:
                lo = mid
        # lo and hi are adjacent floats: lo the last False, hi the first True
        ints = torch.int32 if dtype == torch.float32 else torch.int64
        window = (hi.view(ints) + torch.arange(-4096, 4096, dtype=ints)).view(dtype) if bool(hi > 0) else None
        if window is None:  # negative floats order reversed as integers: step through the magnitude
            window = -((-hi).view(ints) + torch.arange(-4096, 4096, dtype=ints).flip(0)).view(dtype)
        if bool((rule(window) == (window >= hi)).all()):
            result = float(hi) if side == "lt" else float(lo)
    _THRESHOLDS[key] = result
    return result


def _strides(*tensors: torch.Tensor) -> torch.Tensor:
    return torch.tensor([s for t in tensors for s in t.stride()[:3]], dtype=torch.long)


def _chunks(B: int, work) -> list:
    """``work(lo, hi)`` over row chunks of ``[0, B)``, in parallel threads (:func:`nutruck._kernels.parallel`)."""
    out: dict[int, object] = {}

    def run(lo: int, hi: int) -> None:
        out[lo] = work(lo, hi)

    parallel(run, B, _MIN_ROWS_PER_THREAD)
    return [out[k] for k in sorted(out)]


def _listed(list_fn, b0: int, b1: int, cap: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a listing pass ``list_fn(b0, b1, cap, idx, head)`` over rows ``[b0, b1)``: ``(flat indices, headings)``.
    ``cap`` is the most entries there can be (the buffers are only touched as far as they are filled), bounded by
    ``_MAX_LISTED``; the pass runs again with the count it returned where that is short."""
    cap = max(1, min(cap, _MAX_LISTED))
    while True:
        idx = torch.empty(cap, dtype=torch.long)
        head = torch.empty(cap, dtype=dtype)
        n = list_fn(b0, b1, cap, ptr(idx), ptr(head))
        if n <= cap:
            return idx[:n], head[:n]
        cap = n


def _tracks(frame, xy: torch.Tensor, heading: torch.Tensor, vel: torch.Tensor, size: torch.Tensor, valid: torch.Tensor,
            st: torch.Tensor):
    """The frame's track tensors as the kernels' ``bk_tracks`` (the tensors stay the caller's to keep alive)."""
    B, A, K = frame.agent_valid.shape
    return struct(ctype("bk_tracks", xy.dtype), A=A, K=K, valid=ptr(valid), xy=ptr(xy), heading=ptr(heading), vel=ptr(vel),
                  size=ptr(size), st=ptr(st))


def overlaps(frame, want_hit: bool):
    """:func:`nutruck.metrics.collisions.overlaps`: ``(hit (B, A, K) bool or None, first (B, A) long)``, ``first``
    the first valid sample of each track's overlap (-1 without)."""
    B, A, K = frame.agent_valid.shape
    agent_xy, agent_heading, agent_size = _agent(frame.agent_xy), frame.agent_heading, _agent(frame.agent_size)
    dtype = agent_xy.dtype
    valid, sample_valid = frame.agent_valid.contiguous(), frame.valid.contiguous()
    ctr, crn = frame.center.contiguous(), frame.corners.contiguous()
    ego_r = (0.5 * torch.hypot(frame.length, frame.width)).contiguous()
    st = _strides(agent_xy, agent_heading, agent_xy, agent_size)  # no velocities read: xy stands in
    tracks = _tracks(frame, agent_xy, agent_heading, agent_xy, agent_size, valid, st)
    hit = torch.zeros(B, A, K, dtype=torch.bool) if want_hit else None
    first = torch.full((B, A), -1, dtype=torch.long)
    near, boxes = variant("bk_near", dtype), variant("bk_boxes", dtype)

    def work(lo: int, hi: int) -> None:
        idx, head = _listed(lambda b0, b1, cap, i, h: near(tracks, ptr(ctr), ptr(ego_r), b0, b1, cap, i, h), lo, hi,
                            (hi - lo) * A * K, dtype)
        if idx.numel():
            cs, sn = head.cos(), head.sin()
            boxes(tracks, idx.numel(), ptr(idx), ptr(cs), ptr(sn), ptr(crn), ptr(sample_valid), ptr(hit), ptr(first))

    _chunks(B, work)
    return hit, first


def time_to_collision(frame, first: torch.Tensor, sample_ok: torch.Tensor, lateral_ok: torch.Tensor, moving: torch.Tensor,
                      d_ahead: float, d_behind: float, step: float, half: float, full: float, times: torch.Tensor) -> torch.Tensor:
    """The ``(B, K)`` time to collision of :func:`nutruck.metrics.ttc.time_to_collision` before the at-fault
    samples are set to 0 (inf where none); ``first`` ``(B, A)`` the collision samples, ``sample_ok`` /
    ``lateral_ok`` ``(B, K)``, ``moving`` ``(B, A)``, ``d_ahead`` / ``d_behind`` from :func:`dot_threshold`,
    ``times`` ``(steps + 1,)`` ending in inf."""
    B, A, K = frame.agent_valid.shape
    dtype = frame.center.dtype
    valid = frame.agent_valid.contiguous()
    xy, hd, vel, size = _agent(frame.agent_xy), frame.agent_heading, _agent(frame.agent_vel), _agent(frame.agent_size)
    st = _strides(xy, hd, vel, size)
    tracks = _tracks(frame, xy, hd, vel, size, valid, st)
    ecos, esin = frame.heading.cos().contiguous(), frame.heading.sin().contiguous()
    rear, ctr, speed = frame.rear_axle.contiguous(), frame.center.contiguous(), frame.speed.contiguous()
    length, width = frame.length.contiguous(), frame.width.contiguous()
    first, moving = first.contiguous(), moving.to(torch.uint8).contiguous()
    sample_ok, lateral_ok = sample_ok.contiguous(), lateral_ok.contiguous()
    times = times.contiguous()
    rules = struct(ctype("bk_ttc_args", dtype), first=ptr(first), sample_ok=ptr(sample_ok), lateral_ok=ptr(lateral_ok),
                   moving=ptr(moving), rear=ptr(rear), center=ptr(ctr), ecos=ptr(ecos), esin=ptr(esin), speed=ptr(speed),
                   length=ptr(length), width=ptr(width), step=step, half=half, full=full, d_ahead=d_ahead,
                   d_behind=d_behind, steps=times.numel() - 1, times=ptr(times))
    ttc = torch.full((B, K), float("inf"), dtype=dtype)
    listing, project = variant("bk_ttc_tracks", dtype), variant("bk_ttc_steps", dtype)

    def work(lo: int, hi: int) -> None:
        idx, head = _listed(lambda b0, b1, cap, i, h: listing(tracks, rules, b0, b1, cap, i, h), lo, hi, (hi - lo) * A * K, dtype)
        if idx.numel():
            cs, sn = head.cos(), head.sin()
            project(tracks, rules, idx.numel(), ptr(idx), ptr(cs), ptr(sn), ptr(ttc))

    _chunks(B, work)
    return ttc
