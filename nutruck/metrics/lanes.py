"""Which lanes / lane connectors a pose belongs to, as nuPlan's ``route_extractor`` decides it.

A set of map objects is a ``(B, L)`` bool mask over the batch's lanes; "the first object" of a set is its
lowest lane index (nuPlan takes the first object its map query returns).  Every function is batched over
scenarios and loops only over time, as the devkit's rules are sequential.

* :func:`current_route_objects`: the lane containing the point, else every connector containing it;
* :func:`get_route`: the lane sequence of a path (centre poses), with the candidate, connector-proximity
  and extra-connector rules of ``get_route``;
* :func:`corners_route`: the same per box corner (``extract_corners_route``);
* :func:`in_common_or_connected_route`: all four corners in one lane, or in lanes connected rear to front
  (``extract_common_or_connecting_route_objs``); False when a corner is off-lane.

On CPU the sequential rules run as C kernels (:mod:`nutruck.metrics._lane_kernels`, same results); the
torch code below is the reference and the fallback.
"""

from __future__ import annotations

import torch

from .. import _kernels
from ..geometry import points_polygon_boundary_distance
from . import _lane_kernels


def first_index(mask: torch.Tensor) -> torch.Tensor:
    """Index of the first True along the last dim (0 where none)."""
    # argmax returns the first maximum; bytes, as argmax takes no bool
    return (mask if mask.dtype == torch.bool else mask != 0).view(torch.uint8).argmax(-1)


def one_hot_first(mask: torch.Tensor) -> torch.Tensor:
    """Mask keeping only the first True along the last dim."""
    out = torch.zeros_like(mask)
    out.scatter_(-1, first_index(mask).unsqueeze(-1), True)
    return out & mask.any(-1, keepdim=True)


def _edges(sets: torch.Tensor, lists: torch.Tensor) -> torch.Tensor:
    """Union over the objects in ``sets`` ``(B, ..., L)`` of their edges ``lists`` ``(B, L, S)`` (-1 padding)."""
    shape = sets.shape
    B, L = shape[0], shape[-1]
    flat = sets.reshape(B, -1, L)
    b, m, i = flat.nonzero(as_tuple=True)  # the (few) members of every set
    e = lists[b, i]  # (n, S)
    ok = e >= 0
    out = torch.zeros(B, flat.shape[1], L + 1, dtype=torch.bool, device=sets.device)
    S = e.shape[-1]
    out[b[:, None].expand(-1, S), m[:, None].expand(-1, S), torch.where(ok, e, L)] = True
    return out[..., :L].reshape(shape)


def outgoing(sets: torch.Tensor, successor: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Union of the outgoing edges of the objects in ``sets`` ``(B, ..., L)``; ``successor`` is the
    frame's ``(successor lists, predecessor lists)``."""
    return _edges(sets, successor[0])


def incoming(sets: torch.Tensor, successor: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Union of the incoming edges of the objects in ``sets``."""
    return _edges(sets, successor[1])


def current_route_objects(inside: torch.Tensor, is_connector: torch.Tensor) -> torch.Tensor:
    """nuPlan ``get_current_route_objects``: the (first) lane holding the point, else every connector holding it.

    ``inside`` ``(B, ..., L)`` point-in-lane; ``is_connector`` ``(B, L)``."""
    conn = is_connector.reshape(is_connector.shape[0], *([1] * (inside.dim() - 2)), is_connector.shape[-1])
    lanes = inside & ~conn
    return torch.where(lanes.any(-1, keepdim=True), one_hot_first(lanes), inside & conn)


def _with_candidates(inside: torch.Tensor, cand: torch.Tensor, successor, cand_out: torch.Tensor | None = None) -> torch.Tensor:
    """nuPlan ``get_route_obj_with_candidates`` (empty where ``cand`` is empty); ``cand_out`` the outgoing
    edges of ``cand`` when already known."""
    hit = inside & cand
    found = hit.any(-1, keepdim=True)
    single = cand.sum(-1, keepdim=True) == 1
    if not bool((single & ~found).any()):  # nobody needs the outgoing edges (the usual case)
        return hit
    out = outgoing(cand, successor) if cand_out is None else cand_out
    via_out = inside & out & single
    return torch.where(found, hit, via_out)


def get_route(inside: torch.Tensor, valid: torch.Tensor, points: torch.Tensor, in_intersection: torch.Tensor,
              is_connector: torch.Tensor, successor, lane_polygon: torch.Tensor,
              lane_polygon_valid: torch.Tensor, proximity: float) -> torch.Tensor:
    """nuPlan ``get_route`` over a path: ``(B, K, L)`` route-object sets per sample.

    ``inside`` ``(B, K, L)`` point-in-lane, ``valid`` ``(B, K)``, ``points`` ``(B, K, 2)``,
    ``in_intersection`` ``(B, K)``.  Invalid samples (only after a scenario's end) get empty sets.
    """
    if _kernels.takes("get_route", inside, points, lane_polygon):
        return _lane_kernels.get_route(inside, valid, points, in_intersection, is_connector, successor, lane_polygon,
                                       lane_polygon_valid, proximity)
    B, K, L = inside.shape
    conn = is_connector
    route = torch.zeros_like(inside)
    cur = torch.zeros(B, L, dtype=torch.bool, device=inside.device)
    # everything that does not depend on the carried set, for all samples at once
    fresh_all = current_route_objects(inside, conn)  # (B, K, L)
    fresh_any = fresh_all.any(-1)
    fresh_conn = fresh_any & conn.gather(1, first_index(fresh_all))
    rule_base = fresh_conn | (~fresh_any & in_intersection)
    rule_base[:, :2] = False
    rule_rows = rule_base.any(0).tolist()
    prev_conn = torch.zeros(B, dtype=torch.bool, device=inside.device)
    for k in range(K):
        ins = inside[:, k]
        cand = _with_candidates(ins, cur, successor)
        fresh_needed = ~cand.any(-1)
        obj = torch.where(fresh_needed[:, None], fresh_all[:, k], cand)
        if rule_rows[k]:
            rule = fresh_needed & prev_conn & rule_base[:, k]
            if bool(rule.any()):
                prev = route[:, k - 1]
                rows = rule.nonzero().flatten()
                dist = points_polygon_boundary_distance(points[rows, k][:, None], lane_polygon[rows], lane_polygon_valid[rows])[:, 0]
                inside_prev = ins[rows]  # a pose inside a polygon is at distance 0
                near = prev[rows] & ((dist < proximity) | inside_prev)
                keep = near.any(-1)
                obj[rows] = torch.where(keep[:, None], near, obj[rows])
        obj = obj & valid[:, k, None]
        route[:, k] = obj
        cur = obj
        if k + 1 < K and rule_rows[k + 1]:
            prev_conn = obj.any(-1) & conn.gather(1, first_index(obj)[:, None])[:, 0]
    return remove_extra_lane_connectors(route, valid, conn, successor)


def remove_extra_lane_connectors(route: torch.Tensor, valid: torch.Tensor, is_connector: torch.Tensor, successor) -> torch.Tensor:
    """nuPlan ``remove_extra_lane_connectors``: a backward pass that narrows multi-object sets to the one the
    path ends up in (including the devkit's behaviour of emptying a set whose successor sample is empty)."""
    if _kernels.takes("remove_extra", route, floats=False):
        return _lane_kernels.remove_extra_lane_connectors(route, valid, is_connector, successor)
    out = route.clone()
    n = route.sum(-1)
    active_all = valid[:, :-1] & valid[:, 1:] & (n[:, :-1] > 1)  # (B, K - 1): only these samples are narrowed
    for k in sorted(active_all.any(0).nonzero().flatten().tolist(), reverse=True):
        cur = route[:, k]
        nxt = out[:, k + 1]
        active = active_all[:, k]
        subset = ~(nxt & ~cur).any(-1)
        replace = active & (n[:, k] > nxt.sum(-1)) & subset
        new = torch.where(replace[:, None], nxt, cur)
        nxt_first = first_index(nxt)
        nxt_is_lane = nxt.any(-1) & ~is_connector.gather(1, nxt_first[:, None])[:, 0]
        inc = incoming(one_hot_first(nxt), successor)  # incoming edges of nxt's first lane
        keep = cur & inc
        cull = active & nxt_is_lane & keep.any(-1)
        new = torch.where(cull[:, None], keep, new)
        out[:, k] = torch.where(active[:, None], new, cur)
    return out


def corners_route(inside: torch.Tensor, valid: torch.Tensor, is_connector: torch.Tensor, successor) -> torch.Tensor:
    """nuPlan ``extract_corners_route``: ``inside`` ``(B, K, 4, L)`` -> route-object sets ``(B, K, 4, L)``,
    with the candidate set carried from one sample to the next (and its sample-1 update quirk)."""
    if _kernels.takes("corners_route", inside, floats=False):
        return _lane_kernels.corners_route(inside, valid, is_connector, successor)
    B, K, C, L = inside.shape
    out = torch.zeros_like(inside)
    cand = torch.zeros(B, L, dtype=torch.bool, device=inside.device)
    for k in range(K):
        if k != 1:
            # the candidate set is fixed within the sample: all corners at once
            ins = inside[:, k]  # (B, C, L)
            obj = _with_candidates(ins, cand[:, None], successor)
            obj = torch.where(obj.any(-1, keepdim=True), obj, current_route_objects(ins, is_connector))
            obj = obj & valid[:, k, None, None]
            out[:, k] = obj
            cand = obj.any(1)
            continue
        # sample 1: the devkit adds each corner's fresh result to the candidates of the next corners
        nxt = torch.zeros_like(cand)
        for c in range(C):
            ins = inside[:, k, c]
            obj = _with_candidates(ins, cand, successor)
            need = ~obj.any(-1, keepdim=True)
            fresh = current_route_objects(ins, is_connector)
            obj = torch.where(need, fresh, obj)
            cand = cand | (fresh & need)
            obj = obj & valid[:, k, None]
            out[:, k, c] = obj
            nxt = nxt | obj
        cand = nxt
    return out


def in_common_or_connected_route(corner_sets: torch.Tensor, successor) -> torch.Tensor:
    """``(B, K)`` bool: nuPlan's ``timestamps_in_common_or_connected_route_objs`` membership.

    ``corner_sets`` ``(B, K, 4, L)`` in FL, RL, RR, FR order."""
    if _kernels.takes("in_common", corner_sets, floats=False):
        return _lane_kernels.in_common_or_connected_route(corner_sets, successor)
    fl, rl, rr, fr = corner_sets.unbind(2)
    all_in = corner_sets.any(-1).all(-1)
    common = (fl & rl & rr & fr).any(-1)
    rr_o = rr | outgoing(rr, successor)
    rl_o = rl | outgoing(rl, successor)
    rear = ((rl & rr_o) | (rr & rl_o)).any(-1)
    fl_i = fl | incoming(fl, successor)
    fr_i = fr | incoming(fr, successor)
    connected = rear & ((fl_i & rr_o) & (fr_i & rl_o)).any(-1)
    return all_in & (common | connected)


def nonempty(sets: torch.Tensor) -> torch.Tensor:
    """``(B, ...)``: whether each set ``(B, ..., L)`` holds a lane (``sets.any(-1)``)."""
    if _kernels.takes("nonempty", sets, floats=False, when=sets.dtype == torch.bool and sets.dim() >= 2):
        return _lane_kernels.nonempty(sets)
    return sets.any(-1)


def lanes_touched(*sets: torch.Tensor) -> torch.Tensor:
    """``(B, L)``: the lanes that belong to at least one of the sets ``(B, ..., L)`` (any sample, any point)."""
    if _kernels.takes("lanes_touched", *sets, floats=False, when=all(s.dtype == torch.bool for s in sets)):
        return _lane_kernels.lanes_touched(*sets)
    out = torch.zeros(sets[0].shape[0], sets[0].shape[-1], dtype=torch.bool, device=sets[0].device)
    for s in sets:
        out |= s.reshape(s.shape[0], -1, s.shape[-1]).any(1)
    return out


def lane_subset(touched: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The lanes each scenario's sequential rules can reach, in their original order: ``touched`` ``(B, L)``
    -> indices ``(B, L')`` and whether each slot holds a touched lane ``(B, L')``.

    Every route-object set of :func:`get_route` and :func:`corners_route` is made of lanes that hold one
    of the path's points at some sample, so running them on those lanes only (with the graph restricted
    to them, see :func:`subset_graph`) gives the same sets at a fraction of the per-step cost."""
    order = torch.sort((~touched).to(torch.int8), dim=1, stable=True).indices
    n = max(int(touched.sum(-1).max()) if touched.numel() else 0, 1)
    idx = order[:, :n]
    return idx, torch.gather(touched, 1, idx)


def take_lanes(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x`` ``(B, ..., L)`` restricted to the subset ``idx`` ``(B, L')`` -> ``(B, ..., L')``."""
    if _kernels.takes("take_lanes", x, idx, floats=False, when=x.dtype == torch.bool):
        return _lane_kernels.take_lanes(x, idx)
    i = idx.reshape(idx.shape[0], *([1] * (x.dim() - 2)), idx.shape[1]).expand(*x.shape[:-1], idx.shape[1])
    return torch.gather(x, -1, i)


def put_lanes(x: torch.Tensor, idx: torch.Tensor, kept: torch.Tensor, L: int) -> torch.Tensor:
    """Inverse of :func:`take_lanes` for sets: ``x`` ``(B, ..., L')`` bool -> ``(B, ..., L)`` (False off the subset)."""
    if _kernels.takes("put_lanes", x, idx, floats=False, when=x.dtype == torch.bool):
        return _lane_kernels.put_lanes(x, idx, kept, L)
    shape = (idx.shape[0], *([1] * (x.dim() - 2)), idx.shape[1])
    i = torch.where(kept, idx, L).reshape(shape).expand(x.shape)
    out = torch.zeros(*x.shape[:-1], L + 1, dtype=x.dtype, device=x.device)
    out.scatter_(-1, i, x & kept.reshape(shape))
    return out[..., :L]


def subset_graph(successor: tuple[torch.Tensor, torch.Tensor], idx: torch.Tensor, kept: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The lane graph ``(successor lists, predecessor lists)`` restricted to the subset ``idx`` / ``kept``
    (local indices, -1 for edges leaving the subset)."""
    B, L = successor[0].shape[:2]
    Lt = idx.shape[1]
    local = torch.full((B, L + 1), -1, dtype=torch.long, device=idx.device)
    local.scatter_(1, torch.where(kept, idx, L), torch.where(kept, torch.arange(Lt, device=idx.device).expand(B, Lt), -1))
    local[:, L] = -1
    out = []
    for lists in successor:
        s = torch.gather(lists, 1, idx[..., None].expand(B, Lt, lists.shape[-1]))
        s = torch.gather(local, 1, torch.where(s >= 0, s, L).reshape(B, -1)).reshape(s.shape)
        out.append(torch.where(kept[..., None], s, -1))
    return out[0], out[1]
