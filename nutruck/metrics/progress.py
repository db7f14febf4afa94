"""``ego_progress_along_expert_route`` (EPAR) and ``ego_is_making_progress``.

The expert route is nuPlan's: ``get_route`` of the expert's centre poses over the simulated window,
simplified (consecutive repeats dropped), and turned into a list of (roadblock of the first object,
baseline of the first object) with consecutive equal roadblocks merged.  Progress of a path along it
(``PerFrameProgressAlongRouteComputer``): while the pose stays in the current roadblock, the change of its
projection on the current baseline; when it leaves, the next roadblock ahead that holds the pose (searching
to the end of the route) becomes current, credited with the rest of the old baseline, the part of the new
one up to the pose, and the baseline lengths of the roadblocks skipped in between; a pose in no roadblock
ahead makes no progress.  A roadblock holds a pose when one of its lanes / connectors does (nuPlan tests
the lane-group polygon, which is the union of its lanes on nuPlan maps).
ratio = 0 if ego progress < -2 m, else ``min(1, max(ego, 2) / max(expert, 2))``; 1 without an expert route.
``ego_is_making_progress`` = ratio >= 0.2.

The sequential parts (the route's linked list, the roadblock walk) and the projections run as C kernels
on CPU (:mod:`nutruck.metrics._lane_kernels`, same results), else as the torch loops below.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import _kernels
from ..geometry import project_on_polylines
from . import _lane_kernels
from .config import MetricConfig
from .frame import MapView, MetricFrame
from .lanes import first_index, get_route


@dataclass
class ExpertRoute:
    roadblock: torch.Tensor
    """``(B, R)`` long roadblock index per route entry (-1 padding)."""
    lane: torch.Tensor
    """``(B, R)`` long lane whose baseline the entry uses."""
    count: torch.Tensor
    """``(B,)`` long."""


def expert_route(frame: MetricFrame, config: MetricConfig, route: torch.Tensor | None = None) -> ExpertRoute:
    """nuPlan ``get_route`` + ``get_route_simplified`` + ``get_route_baseline_roadblock_linkedlist``;
    ``route`` ``(B, K, L)``: the expert's ``get_route`` when already computed."""
    if route is None:
        route = get_route(frame.expert_in_lane, frame.expert_valid, frame.expert_center, frame.expert_in_intersection,
                          frame.map.lane_is_connector, frame.successor, frame.lane_polygon, frame.lane_polygon_valid, config.connector_proximity)
    out_rb, out_lane, count = _route_entries(route, frame.map.lane_roadblock)
    R = max(int(count.max()), 1)
    return ExpertRoute(out_rb[:, :R], out_lane[:, :R], count)


def _route_entries(route: torch.Tensor, rb_of: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The linked list of :func:`expert_route` before trimming: roadblock and lane per entry ``(B, K)``, and
    the entry count ``(B,)``."""
    if _kernels.takes("expert_route", route, rb_of, floats=False):
        return _lane_kernels.expert_route_entries(route, rb_of)
    B, K, L = route.shape
    dev = route.device
    out_rb = torch.full((B, K), -1, dtype=torch.long, device=dev)
    out_lane = torch.zeros((B, K), dtype=torch.long, device=dev)
    count = torch.zeros(B, dtype=torch.long, device=dev)
    last = torch.zeros(B, L, dtype=torch.bool, device=dev)
    started = torch.zeros(B, dtype=torch.bool, device=dev)
    prev_rb = torch.full((B,), -1, dtype=torch.long, device=dev)
    rows = torch.arange(B, device=dev)
    for k in range(K):
        r = route[:, k]
        nonempty = r.any(-1)
        append = nonempty & (~started | ~(r & last).any(-1))
        started = started | nonempty
        last = torch.where(append[:, None], r, last)
        lane = first_index(r)
        rb = rb_of.gather(1, lane[:, None])[:, 0]
        new = append & (rb != prev_rb)
        prev_rb = torch.where(new, rb, prev_rb)
        pos = count.clamp_max(K - 1)
        out_rb[rows[new], pos[new]] = rb[new]
        out_lane[rows[new], pos[new]] = lane[new]
        count = count + new.long()
    return out_rb, out_lane, count


def _project(points: torch.Tensor, lines: torch.Tensor, pv: torch.Tensor) -> torch.Tensor:
    """Arc of ``points`` ``(B, 2)`` on polylines ``(B, P, 2)``."""
    if _kernels.takes("polyline_arc", points, lines, norm2="any"):
        return _lane_kernels.polyline_arc(points, lines, pv)
    return project_on_polylines(points[:, None], lines[:, None], pv[:, None])["arc"][:, 0, 0]


def route_progress(points: torch.Tensor, valid: torch.Tensor, inside: torch.Tensor, route: ExpertRoute, view: MapView,
                   map_row: torch.Tensor | None = None) -> torch.Tensor:
    """Total progress ``(B,)`` of a path ``points`` ``(B, K, 2)`` (``inside`` ``(B, K, L)`` its lane membership)
    along ``route``; ``view`` supplies ``lane_centerline``, ``lane_point_valid``, ``lane_roadblock``, ``lane_valid``,
    path ``i`` using its row ``map_row[i]`` (default ``i``)."""
    B, K, _ = points.shape
    dev, dtype = points.device, points.dtype
    R = route.roadblock.shape[1]
    Bm, L, P = view.lane_centerline.shape[:3]
    map_row = torch.arange(B, device=dev) if map_row is None else map_row
    flat = (map_row[:, None] * L + route.lane).reshape(-1)
    lines = view.lane_centerline.to(dtype).reshape(Bm * L, P, 2).index_select(0, flat).view(B, R, P, 2)
    pv = view.lane_point_valid.reshape(Bm * L, P).index_select(0, flat).view(B, R, P)
    n_pts = pv.sum(-1).clamp_min(1)
    first_pt = lines[:, :, 0]
    last_pt = torch.gather(lines, 2, (n_pts - 1)[..., None, None].expand(B, R, 1, 2))[:, :, 0]
    seg = torch.linalg.norm(lines[:, :, 1:] - lines[:, :, :-1], dim=-1) * (pv[:, :, 1:] & pv[:, :, :-1])
    length = seg.sum(-1)  # (B, R)
    entry_ok = torch.arange(R, device=dev)[None] < route.count[:, None]
    # progress credited for skipping entry j: project(first of j+1) - project(last of j-1), both on j
    gain = torch.zeros(B, R, dtype=dtype, device=dev)
    if R > 2:
        flat_l, flat_v = lines[:, 1:-1].reshape(-1, P, 2), pv[:, 1:-1].reshape(-1, P)
        a = _project(first_pt[:, 2:].reshape(-1, 2), flat_l, flat_v)
        b = _project(last_pt[:, :-2].reshape(-1, 2), flat_l, flat_v)
        gain[:, 1:-1] = (a - b).view(B, R - 2)
    cgain = gain.cumsum(-1)
    # membership of each route entry's roadblock, per sample
    member = (view.lane_roadblock[map_row, None, :] == route.roadblock[:, :, None]) & view.lane_valid[map_row, None, :] & entry_ok[..., None]  # (B, R, L)

    # Only the visited entry changes sequentially; the per-frame increments telescope to
    #   total = d_last - d_first + sum over transitions e -> m of (len[e] - proj(last[e] on m) + skipped(e, m)),
    # with d_first the start projection on entry 0 and d_last the projection at the last sample that
    # updated the state (in the current roadblock, or entering a new one).
    has_route = route.count > 0
    from_e, to_e, moved, last_update, cur = _walk(inside, member, valid, has_route)
    rows = torch.arange(B, device=dev)
    d_first = _project(points[:, 0], lines[:, 0], pv[:, 0])
    p_last = points[rows, last_update]
    d_last = _project(p_last, lines[rows, cur], pv[rows, cur])
    rr, kk = moved.nonzero(as_tuple=True)
    fl, tl = from_e[rr, kk], to_e[rr, kk]
    last_on_m = _project(last_pt[rr, fl], lines[rr, tl], pv[rr, tl])
    skipped = cgain[rr, (tl - 1).clamp_min(0)] - cgain[rr, fl]
    trans = torch.zeros(B, dtype=dtype, device=dev).index_add_(0, rr, length[rr, fl] - last_on_m + skipped)
    total = d_last - d_first + trans
    return torch.where(has_route, total, torch.zeros_like(total))


def _walk(inside: torch.Tensor, member: torch.Tensor, valid: torch.Tensor, has_route: torch.Tensor):
    """The sequential roadblock walk of :func:`route_progress` over ``inside`` ``(B, K, L)`` with the route
    entries' lanes ``member`` ``(B, R, L)``: per sample the entry left and the one entered and whether the
    walk moved ``(B, K)``, the last sample that updated the state and the final entry ``(B,)``."""
    if _kernels.takes("route_walk", inside, member, floats=False):
        return _lane_kernels.route_walk(inside, member, valid, has_route)
    B, K, _ = inside.shape
    R = member.shape[1]
    dev = inside.device
    in_rb = torch.bmm(inside.to(torch.float32), member.transpose(1, 2).to(torch.float32)) > 0  # (B, K, R)
    ar = torch.arange(R, device=dev)
    cur = torch.zeros(B, dtype=torch.long, device=dev)
    last_update = torch.zeros(B, dtype=torch.long, device=dev)
    from_e = torch.zeros(B, K, dtype=torch.long, device=dev)
    to_e = torch.zeros(B, K, dtype=torch.long, device=dev)
    moved = torch.zeros(B, K, dtype=torch.bool, device=dev)
    kk = torch.arange(K, device=dev)
    for k in range(1, K):
        ok = valid[:, k] & has_route
        rb_k = in_rb[:, k]
        in_cur = rb_k.gather(1, cur[:, None])[:, 0]
        ahead = rb_k & (ar[None] > cur[:, None])
        go = ok & ~in_cur & ahead.any(-1)
        m = first_index(ahead)
        from_e[:, k], to_e[:, k], moved[:, k] = cur, m, go
        last_update = torch.where(ok & (in_cur | go), kk[k], last_update)
        cur = torch.where(go, m, cur)
    return from_e, to_e, moved, last_update, cur


def progress_along_expert_route(frame: MetricFrame, config: MetricConfig, expert_route_sets: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """EPAR ratio, the two progress totals and ``ego_is_making_progress``, each ``(B,)``.

    The ego's and the expert's progress run as one batch of 2B paths."""
    route = expert_route(frame, config, expert_route_sets)
    B = frame.valid.shape[0]
    two = lambda a, b: torch.cat([a, b], 0)  # noqa: E731
    rows = torch.arange(B, device=frame.valid.device)
    both = route_progress(
        two(frame.center, frame.expert_center), two(frame.valid, frame.expert_valid),
        two(frame.center_in_lane & frame.valid[..., None], frame.expert_in_lane),
        ExpertRoute(two(route.roadblock, route.roadblock), two(route.lane, route.lane), two(route.count, route.count)),
        frame.map, two(rows, rows),
    )
    ego, expert = both[:B], both[B:]
    thr = config.score_progress_threshold
    ratio = torch.clamp(torch.clamp(ego, min=thr) / torch.clamp(expert, min=thr), max=1.0)
    ratio = torch.where(ego < -thr, torch.zeros_like(ratio), ratio)
    ratio = torch.where(route.count > 0, ratio, torch.ones_like(ratio))
    return {
        "ego_progress_along_expert_route": ratio,
        "ego_progress": ego,
        "expert_progress": expert,
        "ego_is_making_progress": (ratio >= config.min_progress_ratio).to(ratio.dtype),
    }
