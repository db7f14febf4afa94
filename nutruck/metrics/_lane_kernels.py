"""The C kernels of the sequential lane-graph rules of the metrics on CPU (``nutruck/metrics/lane_kernels.c``).

nuPlan's route rules (:func:`nutruck.metrics.lanes.get_route`, ``corners_route``, the expert-route linked
list and the progress walk of :mod:`nutruck.metrics.progress`) carry a small set of lanes from one sample
to the next.  In torch that is a Python loop over the K samples with a dozen tiny batched ops per step;
here each rule is one C function that walks the samples of one scenario row after the other, on the same
``(B, ..., L)`` bool sets and ``-1``-padded edge lists as the torch code.  The set logic is exact; the
floating-point kernels transcribe the torch code operation by operation (built with exact IEEE
flags): :func:`near_boxes` the map view's box distances and :func:`polyline_arc`
:func:`nutruck.geometry.project_on_polylines`, with its cumulative sums accumulated in double as torch's
CPU ``cumsum`` does for float32, and ``torch.linalg.norm`` of 2-vectors as ``sqrt(fma(y, y, x * x))``
where torch's own kernels fuse it (checked against torch once per process, see :func:`nutruck._kernels.norm2_mode`), so
every result is bit-identical to the torch code.

The torch code stays the reference and the fallback: every entry point here is only called where
:func:`nutruck._kernels.takes` lets the kernel take the call (the set rules with ``floats=False``,
:func:`polyline_arc` with ``norm2="any"``); a distance that ``get_route``'s connector-proximity rule needs is
computed by the torch geometry between C calls.
"""

from __future__ import annotations

import math

import torch

from .._kernels import library, norm2_mode, parallel, ptr, variant


def _u8(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.uint8) if t.dtype == torch.bool else t.to(torch.uint8).contiguous()


def _i64(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.int64).contiguous()


def _rows(fn, n: int) -> None:
    parallel(fn, n)


def _strided(x: torch.Tensor) -> tuple[torch.Tensor, int, int, torch.Tensor]:
    """A bool ``(B, ..., L)`` set as a strided ``(B, N1, N2, L)`` byte view (copied only where the last dim
    is not contiguous or there are more than two middle dims): ``(bytes, N1, N2, strides)``."""
    if x.dim() > 4 or x.stride(-1) != 1:
        x = x.contiguous().reshape(x.shape[0], -1, 1, x.shape[-1])
    while x.dim() < 4:
        x = x.unsqueeze(1)
    return x.view(torch.uint8), x.shape[1], x.shape[2], torch.tensor(x.stride()[:3], dtype=torch.int64)


def take_lanes(x, idx):
    """:func:`nutruck.metrics.lanes.take_lanes` of a bool ``x``."""
    lib = library()
    B, L, Lt = x.shape[0], x.shape[-1], idx.shape[1]
    xs, N1, N2, st = _strided(x)
    ix = _i64(idx)
    out = torch.empty(*x.shape[:-1], Lt, dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_take_lanes(lo, hi, N1, N2, L, Lt, ptr(xs), ptr(st), ptr(ix), ptr(ot)), B)
    return out


def put_lanes(x, idx, kept, L):
    """:func:`nutruck.metrics.lanes.put_lanes` of a bool ``x``."""
    lib = library()
    B, Lt = x.shape[0], x.shape[-1]
    N = math.prod(x.shape[1:-1])
    xs, ix, kp = _u8(x), _i64(idx), _u8(kept)
    out = torch.zeros(*x.shape[:-1], L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_put_lanes(lo, hi, N, Lt, L, ptr(xs), ptr(ix), ptr(kp), ptr(ot)), B)
    return out


def lanes_touched(*sets):
    """:func:`nutruck.metrics.lanes.lanes_touched` of bool sets."""
    lib = library()
    B, L = sets[0].shape[0], sets[0].shape[-1]
    out = torch.zeros(B, L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    for x in sets:
        xs, N1, N2, st = _strided(x)
        _rows(lambda lo, hi: lib.lk_any_rows(lo, hi, N1, N2, L, ptr(xs), ptr(st), ptr(ot)), B)
    return out


def nonempty(x):
    """:func:`nutruck.metrics.lanes.nonempty` of a bool set."""
    lib = library()
    B, L = x.shape[0], x.shape[-1]
    xs, N1, N2, st = _strided(x)
    out = torch.empty(x.shape[:-1], dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_nonempty(lo, hi, N1, N2, L, ptr(xs), ptr(st), ptr(ot)), B)
    return out


def get_route(inside, valid, points, in_intersection, is_connector, successor, lane_polygon, lane_polygon_valid, proximity):
    """:func:`nutruck.metrics.lanes.get_route` (same arguments and result)."""
    from ..geometry import points_polygon_boundary_distance

    lib = library()
    B, K, L = inside.shape
    ins, val, isec, conn = _u8(inside), _u8(valid), _u8(in_intersection), _u8(is_connector)
    succ = _i64(successor[0])
    S = succ.shape[-1]
    route = torch.zeros(B, K, L, dtype=torch.bool)
    rt = route.view(torch.uint8)
    near = torch.zeros(B, L, dtype=torch.bool)
    pending = torch.zeros(B, dtype=torch.uint8)
    request = torch.zeros(B, dtype=torch.uint8)
    next_k = torch.zeros(B, dtype=torch.int64)
    while True:
        _rows(lambda lo, hi: lib.lk_get_route(lo, hi, K, L, S, ptr(ins), ptr(val), ptr(isec), ptr(conn), ptr(succ),
                                              ptr(near), ptr(pending), ptr(next_k), ptr(request), ptr(rt)), B)
        rows = request.nonzero().flatten()
        if rows.numel() == 0:
            break
        # the rows stopped at a connector-proximity rule: their distances, as the torch loop computes them
        ks = next_k[rows]
        dist = points_polygon_boundary_distance(points[rows, ks][:, None], lane_polygon[rows], lane_polygon_valid[rows])[:, 0]
        near[rows] = dist < proximity
        pending[rows] = 1
    return remove_extra_lane_connectors(route, valid, is_connector, successor)


def remove_extra_lane_connectors(route, valid, is_connector, successor):
    """:func:`nutruck.metrics.lanes.remove_extra_lane_connectors`."""
    lib = library()
    B, K, L = route.shape
    rt, val, conn, pred = _u8(route), _u8(valid), _u8(is_connector), _i64(successor[1])
    out = route.clone().contiguous()
    ot = out.view(torch.uint8)
    P = pred.shape[-1]
    _rows(lambda lo, hi: lib.lk_remove_extra(lo, hi, K, L, P, ptr(rt), ptr(val), ptr(conn), ptr(pred), ptr(ot)), B)
    return out


def corners_route(inside, valid, is_connector, successor):
    """:func:`nutruck.metrics.lanes.corners_route`."""
    lib = library()
    B, K, C, L = inside.shape
    ins, val, conn, succ = _u8(inside), _u8(valid), _u8(is_connector), _i64(successor[0])
    out = torch.zeros(B, K, C, L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    S = succ.shape[-1]
    _rows(lambda lo, hi: lib.lk_corners_route(lo, hi, K, C, L, S, ptr(ins), ptr(val), ptr(conn), ptr(succ), ptr(ot)), B)
    return out


def in_common_or_connected_route(corner_sets, successor):
    """:func:`nutruck.metrics.lanes.in_common_or_connected_route`."""
    lib = library()
    B, K, C, L = corner_sets.shape
    sets, succ, pred = _u8(corner_sets), _i64(successor[0]), _i64(successor[1])
    out = torch.zeros(B, K, dtype=torch.bool)
    ot = out.view(torch.uint8)
    S, P = succ.shape[-1], pred.shape[-1]
    _rows(lambda lo, hi: lib.lk_in_common(lo, hi, K, L, S, P, ptr(sets), ptr(succ), ptr(pred), ptr(ot)), B)
    return out


def expert_route_entries(route, rb_of):
    """The loop of :func:`nutruck.metrics.progress.expert_route`: ``(roadblock (B, K), lane (B, K), count (B,))``."""
    lib = library()
    B, K, L = route.shape
    rt, rb = _u8(route), _i64(rb_of)
    out_rb = torch.full((B, K), -1, dtype=torch.int64)
    out_lane = torch.zeros(B, K, dtype=torch.int64)
    count = torch.zeros(B, dtype=torch.int64)
    _rows(lambda lo, hi: lib.lk_expert_route(lo, hi, K, L, ptr(rt), ptr(rb), ptr(out_rb), ptr(out_lane), ptr(count)), B)
    return out_rb, out_lane, count


def route_walk(inside, member, valid, has_route):
    """The roadblock walk of :func:`nutruck.metrics.progress.route_progress`:
    ``(from_e (B, K), to_e (B, K), moved (B, K), last_update (B,), cur (B,))``."""
    lib = library()
    B, K, L = inside.shape
    R = member.shape[1]
    ins, mb, val, hr = _u8(inside), _u8(member), _u8(valid), _u8(has_route)
    from_e = torch.zeros(B, K, dtype=torch.int64)
    to_e = torch.zeros(B, K, dtype=torch.int64)
    moved = torch.zeros(B, K, dtype=torch.bool)
    last = torch.zeros(B, dtype=torch.int64)
    cur = torch.zeros(B, dtype=torch.int64)
    mv = moved.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_route_walk(lo, hi, K, R, L, ptr(ins), ptr(mb), ptr(val), ptr(hr), ptr(from_e), ptr(to_e),
                                           ptr(mv), ptr(last), ptr(cur)), B)
    return from_e, to_e, moved, last, cur


def speed_limits(route, valid, is_connector, usable_limit, limit, successor):
    """The per-sample limit of :func:`nutruck.metrics.speed.speed_limits`."""
    fn = variant("lk_speed_limits", limit.dtype)
    B, K, L = route.shape
    rt, val, conn, us, lim = _u8(route), _u8(valid), _u8(is_connector), _u8(usable_limit), limit.contiguous()
    succ, pred = _i64(successor[0]), _i64(successor[1])
    out = torch.empty(B, K, dtype=limit.dtype)
    S, P = succ.shape[-1], pred.shape[-1]
    _rows(lambda lo, hi: fn(lo, hi, K, L, S, P, ptr(rt), ptr(val), ptr(conn), ptr(us), ptr(lim), ptr(succ), ptr(pred), ptr(out)), B)
    return out


def near_boxes(bounds: torch.Tensor, boxes: torch.Tensor, boxes_ok: torch.Tensor, margin: float) -> torch.Tensor:
    """:func:`nutruck.metrics.frame._near`."""
    fn = variant("lk_near", bounds.dtype)
    B, G, M = bounds.shape[0], bounds.shape[1], boxes.shape[1]
    bd, bx, ok = bounds.contiguous(), boxes.contiguous(), _u8(boxes_ok)
    out = torch.empty(B, G, dtype=torch.bool)
    ot = out.view(torch.uint8)
    m2 = margin * margin  # a Python float, cast to the tensors' dtype as torch's comparison does
    _rows(lambda lo, hi: fn(lo, hi, G, M, ptr(bd), ptr(bx), ptr(ok), m2, ptr(ot)), B)
    return out


def polyline_arc(points: torch.Tensor, lines: torch.Tensor, point_valid: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``project_on_polylines(points[:, None], lines[:, None], point_valid[:, None])["arc"][:, 0, 0]``:
    ``points`` ``(n, 2)``, ``lines`` ``(n, P, 2)``, ``point_valid`` ``(n, P)`` -> ``(n,)`` (with ``rows``
    ``(n,)``: point i on line ``rows[i]``)."""
    fused = norm2_mode(points.dtype)
    fn = variant("lk_polyline_arc", points.dtype)
    n, P = points.shape[0], lines.shape[1]
    pts, ln, pv = points.contiguous(), lines.contiguous(), _u8(point_valid)
    idx = None if rows is None else _i64(rows)
    out = torch.empty(n, dtype=points.dtype)
    _rows(lambda lo, hi: fn(lo, hi, P, fused, ptr(pts), ptr(ln), ptr(pv), ptr(idx), ptr(out)), n)
    return out
