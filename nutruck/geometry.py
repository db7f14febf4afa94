"""Batched planar geometry on torch tensors: angles, oriented boxes, polygons, polylines.

Every function broadcasts over leading dimensions ``...`` and keeps the input's device and dtype.
"""

from __future__ import annotations

import math

import torch

from . import _kernels, _pip_kernel


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to ``[-pi, pi)``."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def norm2(v: torch.Tensor) -> torch.Tensor:
    """``(...)`` the lengths of 2-vectors ``v`` ``(..., 2)``: ``torch.linalg.norm(v, dim=-1)``, bit for bit.  On the
    CPU, for a contiguous finite ``v``, a C loop computes it in the form torch does on this machine
    (:func:`nutruck._kernels.norm2_mode`), about 3x faster than torch's reduction over a dimension of 2 on the
    environment's ``(B, A, 2)`` tables."""
    if v.shape[-1] == 2 and v.is_contiguous() and v.numel() >= 4096 and _kernels.takes("norm2", v, norm2="any", finite=True):
        out = torch.empty(v.shape[:-1], dtype=v.dtype)
        _kernels.variant("norm2", v.dtype)(out.numel(), _kernels.ptr(v), _kernels.norm2_mode(v.dtype), _kernels.ptr(out))
        return out
    return torch.linalg.norm(v, dim=-1)


def unit(heading: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` unit vectors of headings ``(...)``."""
    return torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)


def rotate(xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate ``(..., 2)`` vectors counter-clockwise by ``angle`` ``(...)``."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


def box_corners(center: torch.Tensor, heading: torch.Tensor, length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Corners ``(..., 4, 2)`` of oriented boxes in nuPlan's order: front-left, rear-left, rear-right, front-right."""
    half_l, half_w = 0.5 * length, 0.5 * width
    local = torch.stack(
        [torch.stack([half_l, half_w], -1), torch.stack([-half_l, half_w], -1), torch.stack([-half_l, -half_w], -1), torch.stack([half_l, -half_w], -1)],
        dim=-2,
    )  # (..., 4, 2)
    return rotate(local, heading.unsqueeze(-1)) + center.unsqueeze(-2)


def boxes_overlap(corners_a: torch.Tensor, corners_b: torch.Tensor) -> torch.Tensor:
    """Whether oriented boxes overlap (separating-axis test); ``(..., 4, 2)`` each, broadcast; returns ``(...)`` bool.

    Touching boxes (zero-area contact) count as overlapping, as shapely's ``intersects`` does.
    """
    def axes(c):
        e = c[..., [1, 3], :] - c[..., [0, 0], :]  # two edge directions of a rectangle: (..., 2, 2)
        return e / torch.linalg.norm(e, dim=-1, keepdim=True).clamp_min(1e-12)

    ax = torch.cat(torch.broadcast_tensors(axes(corners_a), axes(corners_b)), dim=-2)  # (..., 4, 2)
    pa = torch.einsum("...kd,...jd->...kj", ax, corners_a.expand(*ax.shape[:-2], 4, 2))  # (..., 4 axes, 4 corners)
    pb = torch.einsum("...kd,...jd->...kj", ax, corners_b.expand(*ax.shape[:-2], 4, 2))
    separated = (pa.amax(-1) < pb.amin(-1)) | (pb.amax(-1) < pa.amin(-1))
    return ~separated.any(-1)


def points_in_polygons(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor:
    """Whether each point lies inside each polygon (even-odd rule).

    ``points`` ``(..., M, 2)``; ``polygons`` ``(..., G, Q, 2)`` padded rings (not closed: the last valid
    vertex connects back to the first); ``point_valid`` ``(..., G, Q)``.  Returns ``(..., M, G)`` bool.
    Padding vertices are skipped by closing each ring at its last valid vertex.
    """
    Q = polygons.shape[-2]
    n = point_valid.sum(-1, keepdim=True).clamp_min(1)  # (..., G, 1)
    idx = torch.arange(Q, device=polygons.device)
    nxt = torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx)).clamp_max(Q - 1)  # next valid vertex, wrapping
    a = polygons  # (..., G, Q, 2)
    b = torch.gather(polygons, -2, nxt.unsqueeze(-1).expand(*nxt.shape, 2))
    px = points[..., :, None, None, 0]  # (..., M, 1, 1)
    py = points[..., :, None, None, 1]
    ax, ay = a[..., None, :, :, 0], a[..., None, :, :, 1]  # (..., 1, G, Q)
    bx, by = b[..., None, :, :, 0], b[..., None, :, :, 1]
    crosses = ((ay > py) != (by > py)) & (px < (bx - ax) * (py - ay) / torch.where((by - ay).abs() < 1e-12, torch.full_like(by, 1e-12), by - ay) + ax)
    crosses = crosses & point_valid[..., None, :, :]
    return (crosses.sum(-1) % 2) == 1


def project_on_polylines(points: torch.Tensor, lines: torch.Tensor, point_valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """Project points onto polylines.

    ``points`` ``(..., M, 2)``; ``lines`` ``(..., L, P, 2)`` padded; ``point_valid`` ``(..., L, P)``.
    Returns a dict of ``(..., M, L)`` tensors: ``distance`` (to the nearest point of the polyline, inf for
    empty lines), ``arc`` (arc length of that point from the line start), ``lateral`` (signed offset,
    left positive), ``heading`` (direction of the nearest segment), and ``length`` ``(..., L)``.
    """
    a, b = lines[..., :-1, :], lines[..., 1:, :]
    seg_ok = point_valid[..., :-1] & point_valid[..., 1:]
    d = b - a  # (..., L, P-1, 2)
    seg_len = torch.linalg.norm(d, dim=-1) * seg_ok
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)], dim=-1)  # (..., L, P)
    rel = points[..., :, None, None, :] - a[..., None, :, :, :]  # (..., M, L, P-1, 2)
    dd = (d * d).sum(-1).clamp_min(1e-12)[..., None, :, :]
    t = ((rel * d[..., None, :, :, :]).sum(-1) / dd).clamp(0, 1)
    foot = a[..., None, :, :, :] + t[..., None] * d[..., None, :, :, :]
    dist = torch.linalg.norm(points[..., :, None, None, :] - foot, dim=-1)
    dist = torch.where(seg_ok[..., None, :, :], dist, torch.full_like(dist, float("inf")))
    best = dist.argmin(-1, keepdim=True)  # (..., M, L, 1)
    distance = dist.gather(-1, best).squeeze(-1)
    seg_len_e = seg_len[..., None, :, :].expand_as(dist)
    arc = cum[..., None, :, :-1].expand_as(dist).gather(-1, best).squeeze(-1) + (t.gather(-1, best) * seg_len_e.gather(-1, best)).squeeze(-1)
    dx = d[..., None, :, :, 0].expand_as(dist).gather(-1, best).squeeze(-1)
    dy = d[..., None, :, :, 1].expand_as(dist).gather(-1, best).squeeze(-1)
    rx = rel[..., 0].gather(-1, best).squeeze(-1)
    ry = rel[..., 1].gather(-1, best).squeeze(-1)
    cross = dx * ry - dy * rx
    lateral = torch.sign(cross) * distance
    return {"distance": distance, "arc": arc, "lateral": lateral, "heading": torch.atan2(dy, dx), "length": cum[..., -1]}


def lane_polygons(left: torch.Tensor, right: torch.Tensor, point_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lane areas ``(..., L, 2P, 2)`` from padded boundaries: left boundary, then the right one reversed.

    Returns ``(polygons, valid)``; the valid vertices come first in each ring, as
    :func:`points_in_polygons` expects.
    """
    P = left.shape[-2]
    n = point_valid.sum(-1)  # (..., L)
    idx = torch.arange(P, device=left.device)
    # reversed right boundary over its valid prefix: index n-1-k for k < n
    rev = (n.unsqueeze(-1) - 1 - idx).clamp_min(0)
    right_rev = torch.gather(right, -2, rev.unsqueeze(-1).expand(*rev.shape, 2))
    valid_prefix = idx < n.unsqueeze(-1)
    # place the reversed right boundary right after the left boundary's valid prefix
    poly = torch.zeros(*left.shape[:-2], 2 * P, 2, dtype=left.dtype, device=left.device)
    pos = torch.arange(2 * P, device=left.device)
    in_left = pos < n.unsqueeze(-1)
    in_right = (pos >= n.unsqueeze(-1)) & (pos < 2 * n.unsqueeze(-1))
    left_src = pos.clamp_max(P - 1).expand(*n.shape, 2 * P)
    right_src = (pos - n.unsqueeze(-1)).clamp(0, P - 1)
    poly = torch.where(in_left.unsqueeze(-1), torch.gather(left, -2, left_src.unsqueeze(-1).expand(*left_src.shape, 2)), poly)
    poly = torch.where(in_right.unsqueeze(-1), torch.gather(right_rev, -2, right_src.unsqueeze(-1).expand(*right_src.shape, 2)), poly)
    del valid_prefix
    return poly, in_left | in_right


def polygon_bounds(polygons: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor:
    """Axis-aligned bounds ``(..., G, 4)`` (xmin, ymin, xmax, ymax) of padded rings ``(..., G, Q, 2)``.

    Empty rings get an empty box (``+inf`` minimum, ``-inf`` maximum) that contains no point.
    """
    inf = torch.tensor(float("inf"), dtype=polygons.dtype, device=polygons.device)
    v = point_valid.unsqueeze(-1)
    lo = torch.where(v, polygons, inf).amin(-2)
    hi = torch.where(v, polygons, -inf).amax(-2)
    return torch.cat([lo, hi], dim=-1)


def points_in_polygons_sparse(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor, bounds: torch.Tensor | None = None,
                              point_mask: torch.Tensor | None = None, chunk: int = 1024) -> torch.Tensor:
    """:func:`points_in_polygons` for ``points`` ``(B, M, 2)`` and ``polygons`` ``(B, G, Q, 2)``, testing only
    the point/polygon pairs whose bounding box holds the point (the same result, far cheaper on maps).

    Returns ``(B, M, G)`` bool.  ``bounds`` ``(B, G, 4)`` may be passed to reuse :func:`polygon_bounds`;
    points where ``point_mask`` ``(B, M)`` is False are not tested (reported outside).  Candidate pairs
    are found piece-wise: runs of ``PIECE`` consecutive points (paths) first select the polygons whose
    bounding box meets the run's, then each point is tested against those only.  On the CPU a C kernel runs
    the same filters and test (:mod:`nutruck._pip_kernel`).
    """
    if _kernels.takes("pip", points, polygons, point_valid, point_mask, when=polygons.shape[0] == points.shape[0] and polygons.shape[2] > 0
                      and (bounds is None or bounds.device.type == "cpu")):  # bounds of any float dtype: the kernel converts
        return _pip_kernel.points_in_polygons_sparse(points, polygons, point_valid, bounds, point_mask, PIECE, EDGE_GROUP)
    B, M, _ = points.shape
    G = polygons.shape[1]
    out = torch.zeros(B, M, G, dtype=torch.bool, device=points.device)
    if G == 0 or M == 0:
        return out
    # work on x / y planes (B, G, Q): reductions and gathers run along the contiguous vertex dim
    vx, vy = polygons[..., 0].contiguous(), polygons[..., 1].contiguous()
    Q = polygons.shape[-2]
    E = EDGE_GROUP
    C = -(-Q // E)
    # edges in groups of E consecutive ones; only groups holding a valid vertex are built (map polygons are
    # mostly padding), the others are all degenerate (never crossed) and get a box that is never live
    cols = torch.arange(C * E, device=polygons.device).view(C, E)
    has = torch.nn.functional.pad(point_valid, (0, C * E - Q)).view(B * G, C, E).any(-1)  # (B G, C)
    kept = has.view(-1).nonzero().squeeze(1)  # flat b G C + c
    pg, kc = kept // C, cols.index_select(0, kept % C)  # polygon (k,), columns (k, E)
    inq = kc < Q
    kq = kc.clamp_max(Q - 1)
    fx, fy, fv = vx.view(B * G, Q), vy.view(B * G, Q), point_valid.reshape(B * G, Q)
    rows = pg[:, None].expand_as(kq)
    zero = torch.zeros((), dtype=polygons.dtype, device=polygons.device)
    x0, y0 = torch.where(inq, fx[rows, kq], zero), torch.where(inq, fy[rows, kq], zero)
    kv = inq & fv[rows, kq]
    n = fv.sum(-1).clamp_min(1).index_select(0, pg)[:, None]
    nxt = torch.where(kc + 1 < n, kc + 1, torch.zeros_like(kc)).clamp_max(Q - 1)  # as polygon_edges
    x1, y1 = torch.where(kv, fx[rows, nxt], x0), torch.where(kv, fy[rows, nxt], y0)
    if bounds is None:  # over the valid vertices, from the built groups (min / max are exact)
        def reduce(w, how):  # (k, E) -> (B G,), empty polygons give +-inf
            fill = float("inf") if how == "amin" else float("-inf")
            part = torch.where(kv, w, torch.full_like(w, fill))
            part = part.amin(-1) if how == "amin" else part.amax(-1)
            return torch.full((B * G,), fill, dtype=w.dtype, device=w.device).scatter_reduce(0, pg, part, how)

        bounds = torch.stack([reduce(x0, "amin"), reduce(y0, "amin"), reduce(x0, "amax"), reduce(y0, "amax")], -1).view(B, G, 4)
    b, m, g, slot, run = _bbox_candidates(points, bounds, point_mask)
    if b.numel() == 0:
        return out
    dy = y1 - y0
    slope = (x1 - x0) / torch.where(dy.abs() < 1e-12, torch.full_like(dy, 1e-12), dy)
    edge = torch.stack([x0, y0, y1, slope], -2)  # (k, 4, E)
    slot_of = torch.full((B * G * C,), -1, dtype=torch.long, device=polygons.device)
    slot_of[kept] = torch.arange(kept.numel(), device=polygons.device)
    # a horizontal ray to +x crosses an edge of a group only if the group's y-range holds the point's y
    # and the group reaches right of the point: most groups of a map polygon are skipped
    inf = torch.tensor(float("inf"), dtype=polygons.dtype, device=polygons.device)
    g_box = torch.stack([inf, -inf, -inf]).repeat(B * G * C, 1)
    g_box[kept] = torch.stack([torch.minimum(y0, y1).amin(-1), torch.maximum(y0, y1).amax(-1), torch.maximum(x0, x1).amax(-1)], -1)
    g_box = g_box.view(B * G, C, 3)
    # groups that can be live for some point of a run (the run's box meets the group's y-range and x-reach);
    # every pair then tests only its run's groups
    rbox, rpoly, rhas = run
    rg = g_box.index_select(0, rpoly)  # (S, C, 3)
    rlive = (rg[..., 0] <= rbox[:, None, 3]) & (rg[..., 1] > rbox[:, None, 1]) & (rg[..., 2] > rbox[:, None, 0]) & rhas[:, None]
    rcount = rlive.sum(-1)
    Cl = max(int(rcount.max()), 1)
    rgroups = torch.sort((~rlive).to(torch.int8), dim=-1, stable=True).indices[:, :Cl]  # (S, Cl) live groups first
    rgroups = torch.where(torch.arange(Cl, device=rgroups.device) < rcount[:, None], rgroups, -1)
    n_pairs = 64 * chunk
    for s in range(0, b.numel(), n_pairs):
        bb, mm, gg, ss = b[s : s + n_pairs], m[s : s + n_pairs], g[s : s + n_pairs], slot[s : s + n_pairs]
        q = points.reshape(B * M, 2).index_select(0, bb * M + mm)  # (n, 2)
        qx, qy = q[:, 0], q[:, 1]
        bg = bb * G + gg
        grp = rgroups.index_select(0, ss)  # (n, Cl), -1 padding
        gb = g_box.view(-1, 3).index_select(0, (bg[:, None] * C + grp.clamp_min(0)).view(-1)).view(*grp.shape, 3)  # (n, Cl, 3)
        live = (gb[..., 0] <= qy[:, None]) & (gb[..., 1] > qy[:, None]) & (gb[..., 2] > qx[:, None]) & (grp >= 0)  # (n, Cl)
        p, c = live.nonzero(as_tuple=True)
        c = grp[p, c]
        ex0, ey0, ey1, esl = edge.index_select(0, slot_of.index_select(0, bg[p] * C + c)).unbind(-2)  # (k, E)
        px_, py_ = qx[p, None], qy[p, None]
        crosses = ((ey0 > py_) != (ey1 > py_)) & (px_ < esl * (py_ - ey0) + ex0)
        count = torch.zeros(bb.numel(), dtype=torch.int32, device=points.device)
        count.index_add_(0, p, crosses.sum(-1, dtype=torch.int32))
        out.view(-1)[(bb * M + mm) * G + gg] = (count % 2) == 1
    return out


PIECE = 64
"""Points per run in :func:`_bbox_candidates`."""
EDGE_GROUP = 8
"""Polygon edges per group in :func:`points_in_polygons_sparse`."""


def _bbox_candidates(points: torch.Tensor, bounds: torch.Tensor, point_mask: torch.Tensor | None):
    """Index triples ``(b, m, g)`` ``(n,)`` of the points ``(B, M, 2)`` lying in the boxes ``bounds`` ``(B, G, 4)``
    (closed boxes; masked points left out), found through the boxes of runs of ``PIECE`` points; also each
    pair's slot ``(n,)`` (its run and the run's candidate box) and per slot ``(S = B R Gc)``: the run's box
    ``(S, 4)``, the candidate box's flat index ``b G + g`` ``(S,)`` and whether the slot is used ``(S,)``."""
    B, M, _ = points.shape
    G = bounds.shape[1]
    R = -(-M // PIECE)
    pad = R * PIECE - M
    ok = torch.ones(B, M, dtype=torch.bool, device=points.device) if point_mask is None else point_mask
    p = torch.nn.functional.pad(points, (0, 0, 0, pad)).view(B, R, PIECE, 2)
    v = torch.nn.functional.pad(ok, (0, pad)).view(B, R, PIECE, 1)
    inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    lo, hi = torch.where(v, p, inf).amin(2), torch.where(v, p, -inf).amax(2)  # (B, R, 2)
    bnd = bounds.to(points.dtype)
    meet = ((lo[:, :, None, 0] <= bnd[:, None, :, 2]) & (hi[:, :, None, 0] >= bnd[:, None, :, 0])
            & (lo[:, :, None, 1] <= bnd[:, None, :, 3]) & (hi[:, :, None, 1] >= bnd[:, None, :, 1]))  # (B, R, G)
    n = meet.sum(-1)
    Gc = int(n.max()) if n.numel() else 0
    if Gc == 0:
        e = torch.zeros(0, dtype=torch.long, device=points.device)
        return e, e, e, e, None
    order = torch.sort((~meet).to(torch.int8), dim=-1, stable=True).indices[..., :Gc]  # (B, R, Gc) candidate boxes first
    has = torch.arange(Gc, device=points.device) < n[..., None]
    cb = torch.gather(bnd[:, None].expand(B, R, G, 4), 2, order[..., None].expand(B, R, Gc, 4))  # (B, R, Gc, 4)
    px, py = p[..., 0, None], p[..., 1, None]  # (B, R, PIECE, 1)
    cb = cb[:, :, None]
    inside = ((px >= cb[..., 0]) & (px <= cb[..., 2]) & (py >= cb[..., 1]) & (py <= cb[..., 3]) & v & has[:, :, None])  # (B, R, PIECE, Gc)
    fi = inside.view(-1).nonzero().squeeze(1)  # flat (b, r, i, j): one index column is cheaper than four
    brp, j = fi // Gc, fi % Gc
    br, i = brp // PIECE, brp % PIECE
    g = order.reshape(-1).index_select(0, br * Gc + j)
    # per slot (run, candidate box): the run's box and the box's index, for finer filters of the caller
    box_index = order.reshape(-1) + G * torch.arange(B, device=points.device).repeat_interleave(R * Gc)
    run = (torch.cat([lo, hi], -1)[:, :, None].expand(B, R, Gc, 4).reshape(-1, 4), box_index, has.reshape(-1))
    return br // R, (br % R) * PIECE + i, g, br * Gc + j, run


def points_polygon_boundary_distance(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor:
    """Distance from each point to each ring's boundary: ``points`` ``(..., M, 2)``, ``polygons``
    ``(..., G, Q, 2)`` padded rings, ``point_valid`` ``(..., G, Q)``; returns ``(..., M, G)`` (inf for empty
    rings).  For a point outside a polygon this is shapely's ``polygon.distance(point)``.  On the CPU a C kernel
    computes the same floats (:mod:`nutruck._pip_kernel`).
    """
    if _kernels.takes("pip_dist", points, polygons, point_valid, norm2="any", when=polygons.shape[-2] > 0):
        return _pip_kernel.points_polygon_boundary_distance(points, polygons, point_valid)
    Q = polygons.shape[-2]
    n = point_valid.sum(-1, keepdim=True).clamp_min(1)
    idx = torch.arange(Q, device=polygons.device)
    nxt = torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx)).clamp_max(Q - 1)
    a = polygons
    b = torch.gather(polygons, -2, nxt.unsqueeze(-1).expand(*nxt.shape, 2))
    d = (b - a)[..., None, :, :, :]  # (..., 1, G, Q, 2)
    rel = points[..., :, None, None, :] - a[..., None, :, :, :]  # (..., M, G, Q, 2)
    t = ((rel * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    dist = torch.linalg.norm(rel - t[..., None] * d, dim=-1)
    dist = torch.where(point_valid[..., None, :, :], dist, torch.full_like(dist, float("inf")))
    return dist.amin(-1)


def segment_box_overlap(p0: torch.Tensor, p1: torch.Tensor, corners: torch.Tensor) -> torch.Tensor:
    """Whether segments ``p0 -> p1`` ``(..., 2)`` touch oriented boxes ``(..., 4, 2)`` (separating axes:
    the box's two edge directions and the segment's normal); returns ``(...)`` bool, touching counts."""
    e = corners[..., [1, 3], :] - corners[..., [0, 0], :]
    seg = p1 - p0
    normal = torch.stack([-seg[..., 1], seg[..., 0]], -1)
    ax = torch.cat([e, normal.unsqueeze(-2)], dim=-2)  # (..., 3, 2)
    ax = ax / torch.linalg.norm(ax, dim=-1, keepdim=True).clamp_min(1e-12)
    pb = torch.einsum("...kd,...jd->...kj", ax, corners)  # (..., 3, 4)
    s0 = (ax * p0.unsqueeze(-2)).sum(-1)
    s1 = (ax * p1.unsqueeze(-2)).sum(-1)
    separated = (torch.maximum(s0, s1) < pb.amin(-1)) | (pb.amax(-1) < torch.minimum(s0, s1))
    return ~separated.any(-1)


def point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance ``(...)`` from points ``p`` to segments ``a``-``b`` (``(..., 2)`` each, broadcast)."""
    d = b - a
    t = (((p - a) * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-18)).clamp(0, 1)
    return torch.linalg.norm(p - (a + t[..., None] * d), dim=-1)


def box_segment_distance(o_xy: torch.Tensor, o_h: torch.Tensor, o_len: torch.Tensor, o_wid: torch.Tensor,
                         a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance between boxes ``(B, C)`` (centre ``(B, C, 2)``, heading, length, width) and segments ``a``-``b``
    ``(B, J, 2)`` of the same scenario: ``(B, C, J)``, 0 where they meet.  In each box's frame: the segment's
    end points against the rectangle, the rectangle's corners against the segment, and a separating-axis test."""
    c, s = torch.cos(o_h)[..., None], torch.sin(o_h)[..., None]
    def local(p):
        r = p[:, None] - o_xy[:, :, None]
        return r[..., 0] * c + r[..., 1] * s, -r[..., 0] * s + r[..., 1] * c  # (B, C, J)
    px, py = local(a)
    qx, qy = local(b)
    hl, hw = (0.5 * o_len)[..., None], (0.5 * o_wid)[..., None]
    def to_rect(x, y):
        return torch.hypot((x.abs() - hl).clamp_min(0.0), (y.abs() - hw).clamp_min(0.0))
    d = torch.minimum(to_rect(px, py), to_rect(qx, qy))
    dx, dy = qx - px, qy - py
    dd = (dx * dx + dy * dy).clamp_min(1e-18)
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        cx, cy = sx * hl, sy * hw
        t = (((cx - px) * dx + (cy - py) * dy) / dd).clamp(0.0, 1.0)
        d = torch.minimum(d, torch.hypot(px + t * dx - cx, py + t * dy - cy))
    meet = ((torch.minimum(px, qx) <= hl) & (torch.maximum(px, qx) >= -hl) & (torch.minimum(py, qy) <= hw)
            & (torch.maximum(py, qy) >= -hw) & ((px * -dy + py * dx).abs() <= hl * dy.abs() + hw * dx.abs()))
    return torch.where(meet, torch.zeros_like(d), d)


def polygons_distance(corners_a: torch.Tensor, corners_b: torch.Tensor, valid_b: torch.Tensor | None = None,
                      overlap: torch.Tensor | None = None) -> torch.Tensor:
    """Distance ``(...)`` between polygons ``(..., Na, 2)`` and ``(..., Nb, 2)`` (broadcast; ``valid_b``
    ``(..., Nb)``, with ``b``'s leading shape, marks its valid vertices, the ring closing at the last valid one), as shapely's
    ``distance``: the least vertex-to-edge distance both ways, 0 where ``overlap`` ``(...)`` (pass
    :func:`boxes_overlap` for boxes) says they intersect."""
    def edges(c, valid):
        nxt = torch.roll(c, -1, dims=-2)
        if valid is not None:  # close at the last valid vertex
            n = valid.sum(-1, keepdim=True).clamp_min(1)
            idx = torch.arange(c.shape[-2], device=c.device)
            j = torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx))
            nxt = torch.gather(c, -2, j[..., None].expand(*j.shape, 2))
        return c, nxt

    a0, a1 = edges(corners_a, None)
    b0, b1 = edges(corners_b, valid_b)
    d_ab = point_segment_distance(corners_a[..., :, None, :], b0[..., None, :, :], b1[..., None, :, :])  # (..., Na, Nb)
    d_ba = point_segment_distance(corners_b[..., :, None, :], a0[..., None, :, :], a1[..., None, :, :])  # (..., Nb, Na)
    if valid_b is not None:
        inf = torch.full_like(d_ab, math.inf)
        d_ab = torch.where(valid_b[..., None, :], d_ab, inf)
        d_ba = torch.where(valid_b[..., :, None], d_ba, inf.transpose(-1, -2))
    d = torch.minimum(d_ab.flatten(-2).amin(-1), d_ba.flatten(-2).amin(-1))
    if overlap is not None:
        d = torch.where(overlap, torch.zeros_like(d), d)
    return d


def project_on_paths(q: torch.Tensor, line: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project points ``q`` ``(b, V, J, 2)`` onto polylines ``line`` ``(b, V, W, 2)`` (one per agent; repeated
    points allowed, zero-length pieces are skipped).  Returns the arc length from the line's start, the
    signed lateral offset (left positive; inf where the line has no piece) and the direction of the nearest
    piece, each ``(b, V, J)``."""
    ax, ay = line[..., :-1, 0], line[..., :-1, 1]  # (b, V, W-1), x and y apart: no size-2 reductions
    dx, dy = line[..., 1:, 0] - ax, line[..., 1:, 1] - ay
    seg = torch.hypot(dx, dy)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)[..., :-1]], -1)
    ax, ay, dx, dy = (x[..., None, :] for x in (ax, ay, dx, dy))  # (b, V, 1, W-1)
    rx = q[..., 0, None] - ax  # (b, V, J, W-1)
    ry = q[..., 1, None] - ay
    t = ((rx * dx + ry * dy) / (dx * dx + dy * dy).clamp_min(1e-12)).clamp(0, 1)
    ex, ey = rx - t * dx, ry - t * dy
    dist2 = ex * ex + ey * ey
    dist2 = torch.where((seg > 1e-6)[..., None, :], dist2, torch.full_like(dist2, float("inf")))
    best = dist2.argmin(-1, keepdim=True)
    pick = lambda x: x.gather(-1, best)[..., 0]  # noqa: E731
    segb = lambda x: x.expand_as(dist2).gather(-1, best)[..., 0]  # noqa: E731
    dist = pick(dist2).sqrt()
    bdx, bdy = segb(dx), segb(dy)
    arc = segb(cum[..., None, :]) + pick(t) * segb(seg[..., None, :])
    cross = bdx * pick(ey) - bdy * pick(ex)
    lat = torch.where(torch.isfinite(dist), torch.where(cross < 0, -dist, dist), torch.full_like(dist, float("inf")))
    return arc, lat, torch.atan2(bdy, bdx)
