"""PDM-Closed's route and centreline, once per scenario at the first plan (tuplan_garage ``route_utils.py``,
``graph_search/dijkstra.py``, ``abstract_pdm_planner.py``), and the batched paths that every later step uses.

Per scenario (host, numpy and shapely; the only per-scenario Python of the planner):

1. Route roadblocks: the route's own ordered roadblocks (``batch.route_roadblocks``, nuPlan's
   ``route_roadblock_ids``: a nuPlan log's mission, which runs on past the expert) where the batch has them;
   else the roadblocks (``batch.lane_roadblock``) of the on-route lanes, ordered along the lane graph (the
   roadblock graph's breadth-first order from the route's first roadblock); the route's lanes are **every** lane of those roadblocks, as nuPlan's
   ``route_lane_dict``.
2. Route correction (``route_roadblock_correction``'s three fixes, with tuplan_garage's breadth-first search,
   :func:`_bfs`):

   a. the starting roadblock among those with a lane polygon within 1 m of the rear axle whose nearest
      centreline vertex is within 3 m with a heading error under pi/4 (on-route ones preferred, then the
      least displacement); when it is off the route, a backward search (depth 15) from the route's first
      roadblock to the candidates, else a forward one (depth 30) from it to the route's first three
      roadblocks, joins it to the route;
   b. gaps: where a route roadblock is not a predecessor of the next one, a forward search (depth 30) from
      it to the next inserts the roadblocks between them (a path of at least 3 roadblocks; the searches
      run on the route of step a, the insertions follow);
   c. loops: the route ends before the first roadblock connector whose polygon overlaps that of an earlier
      route connector by more than 1 m^2 (only connectors are compared, as the original's occupancy map
      holds only them).  A roadblock's polygon is the union of its lanes' polygons (what nuTruck's nuPlan
      writer stores as a lane group connector's geometry).
3. Starting lane: among the route lanes whose polygon holds the rear axle the least heading error at the
   nearest centreline vertex; else the first route lane holding the centre; else the nearest to the centre.
4. Dijkstra over the route lanes from the starting lane (edge cost: the successor's length, start cost 1,
   the goal tested when a lane is popped) to any lane of the last roadblock of the window of ``search_depth``
   route roadblocks from the start's; if none is reached, the cheapest of the deepest expanded lanes.
5. The centreline: the lanes' discrete paths concatenated as they are (each vertex's heading from the segment
   leaving it within its lane, the last repeating the one before; the vertex two lanes share kept twice, once
   per lane), headings unwrapped.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import shapely
import torch

from ... import _kernels
from . import _pdm_kernels


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


class _Lazy:
    """A read-only list of ``n`` items, each made by ``make(i)`` on first access."""

    def __init__(self, n: int, make):
        self.n, self.make, self.items = n, make, {}

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        i = int(i)
        if i not in self.items:
            self.items[i] = self.make(i)
        return self.items[i]

    def __iter__(self):
        return (self[i] for i in range(self.n))


class ScenarioMap:
    """One scenario's lane graph on the host (from the batch row ``b``)."""

    def __init__(self, batch, b: int):
        valid = batch.lane_valid[b].cpu().numpy()
        self.valid = valid
        cl = batch.lane_centerline[b].double().cpu().numpy()
        pv = batch.lane_point_valid[b].cpu().numpy()
        # the map's own vertices where the batch has them (nuPlan's discrete paths: the centreline, the starting
        # lane's and the route correction's nearest vertex, the corridor's vertices), else the fitted ones;
        # centrelines, polygons and lengths are made on first use (most lanes of a map are never looked at)
        src = batch.lane_centerline_source[b] if batch.lane_centerline_source is not None else None
        line = (lambda i: np.asarray(src[i], np.float64)) if src is not None else (lambda i: cl[i][pv[i]])
        self.lines = _Lazy(len(valid), lambda i: line(i) if valid[i] else np.zeros((0, 2)))
        poly = batch.lane_polygon[b].double().cpu().numpy()
        ppv = batch.lane_polygon_valid[b].cpu().numpy()
        self.polys = _Lazy(len(valid), lambda i: shapely.Polygon(poly[i][ppv[i]]) if valid[i] and ppv[i].sum() >= 3 else None)
        inf = np.full_like(poly, np.inf)
        self.box = np.concatenate([np.where(ppv[..., None], poly, inf).min(1), np.where(ppv[..., None], poly, -inf).max(1)], 1)
        self.rb = batch.lane_roadblock[b].cpu().numpy()
        self.is_connector = batch.lane_is_connector[b].cpu().numpy()
        self.rb_poly: dict[int, shapely.Geometry] = {}
        self.on_route = batch.lane_on_route[b].cpu().numpy() & valid
        # the route's roadblocks in order, where the batch has them (nuPlan's route_roadblock_ids: the scene's
        # mission, which a nuPlan log carries on past the expert); else ordered from the on-route lanes
        rr = batch.route_roadblocks[b].cpu().numpy() if batch.route_roadblocks is not None else np.zeros(0, np.int64)
        self.mission = [int(r) for r in rr if r >= 0]
        succ = batch.lane_successors[b].cpu().numpy()
        self.succ = [[int(j) for j in succ[i] if j >= 0] if valid[i] else [] for i in range(len(valid))]
        self.length = _Lazy(len(valid), lambda i: np.linalg.norm(np.diff(x, axis=0), axis=1).sum() if len(x := self.lines[i]) > 1 else 0.0)
        self.rb_lanes: dict[int, list[int]] = {}
        for i in range(len(valid)):
            if valid[i]:
                self.rb_lanes.setdefault(int(self.rb[i]), []).append(i)
        self.rb_succ: dict[int, set[int]] = {r: set() for r in self.rb_lanes}
        self.rb_pred: dict[int, set[int]] = {r: set() for r in self.rb_lanes}
        for i in range(len(valid)):
            for j in self.succ[i]:
                if self.rb[i] != self.rb[j]:
                    self.rb_succ[int(self.rb[i])].add(int(self.rb[j]))
                    self.rb_pred[int(self.rb[j])].add(int(self.rb[i]))

    def rb_is_connector(self, r: int) -> bool:
        """Roadblock ``r`` is a roadblock connector (its lanes are lane connectors: the batch keys roadblocks on
        the lanes' ``is_connector``)."""
        return bool(self.is_connector[self.rb_lanes[r][0]]) if r in self.rb_lanes else False

    def rb_polygon(self, r: int):
        """Roadblock ``r``'s area: the union of its lanes' polygons (made valid)."""
        if r not in self.rb_poly:
            polys = [self.polys[i] for i in self.rb_lanes.get(r, []) if self.polys[i] is not None]
            self.rb_poly[r] = shapely.union_all(shapely.make_valid(np.array(polys, dtype=object))) if polys else shapely.Polygon()
        return self.rb_poly[r]

    def near(self, i: int, point: np.ndarray, dist: float) -> bool:
        """Whether lane ``i``'s polygon can lie within ``dist`` of ``point``: its bounding box, grown by ``dist`` (and a
        margin far above rounding), holds it."""
        d = dist * (1 + 1e-9) + 1e-9
        x0, y0, x1, y1 = self.box[i]
        return bool(x0 - d <= point[0] <= x1 + d and y0 - d <= point[1] <= y1 + d)

    def headings(self, i: int) -> np.ndarray:
        x = self.lines[i]
        if len(x) < 2:
            return np.zeros(len(x))
        d = np.diff(x, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        return np.concatenate([h, h[-1:]])

    def nearest_vertex(self, i: int, point: np.ndarray) -> tuple[float, float]:
        """Distance to, and heading at, lane ``i``'s centreline vertex nearest ``point``."""
        d = np.linalg.norm(self.lines[i] - point, axis=1)
        k = int(np.argmin(d))
        return float(d[k]), float(self.headings(i)[k])


def _bfs(start: int, graph: dict[int, set[int]], targets: set[int], max_depth: int) -> list[int] | None:
    """tuplan_garage's ``BreadthFirstSearchRoadBlock.search``: the path ``[start, ..., target]`` of at most
    ``max_depth`` roadblocks (the start is depth 1), or None.  Its rules are kept: no visited set (a roadblock
    is queued once per edge into it), the goal tested when a roadblock is taken from the queue (the first
    target of the shallowest level), and the parent of a roadblock at a level the **last** one of the level
    before to reach it.  A level is kept here as its distinct roadblocks in the order of their first and of
    their last place in the original's queue (what those two rules read), so that the search does not grow
    with the number of paths; neighbours in ascending index order."""
    first, last = [start], [start]
    parent: dict[tuple[int, int], int] = {}
    depth = 1
    while first and depth <= max_depth:
        hit = next((r for r in first if r in targets), None)
        if hit is not None:
            path = [hit]
            for d in range(depth, 1, -1):
                path.append(parent[(path[-1], d)])
            return path[::-1]
        nxt_first = list(dict.fromkeys(n for r in first for n in sorted(graph.get(r, ()))))
        place: dict[int, tuple[int, int]] = {}
        for k, r in enumerate(last):
            for j, n in enumerate(sorted(graph.get(r, ()))):
                place[n] = (k, j)
                parent[(n, depth + 1)] = r
        first, last = nxt_first, sorted(place, key=place.__getitem__)
        depth += 1
    return None


def route_roadblocks(m: ScenarioMap, rear: np.ndarray, heading: float, depth_backward: int, depth_forward: int) -> list[int]:
    """The ordered, corrected route roadblocks (steps 1-2: 2a here, then :func:`link_gaps`, :func:`cut_loops`)."""
    if m.mission:
        order = list(dict.fromkeys(r for r in m.mission if r in m.rb_lanes))
        route_set = set(order)
    else:
        on = sorted({int(m.rb[i]) for i in np.flatnonzero(m.on_route)})
        route_set = set(on)
        # order: breadth-first along the roadblock graph from the route roadblocks without a route predecessor
        sources = [r for r in on if not (m.rb_pred[r] & route_set)] or on[:1]
        order, seen = [], set()
        q = deque(sources)
        while q:
            r = q.popleft()
            if r in seen:
                continue
            seen.add(r)
            order.append(r)
            q.extend(sorted(m.rb_succ[r] & route_set - seen))
    # starting roadblock candidates
    pt = shapely.Point(*rear)
    cand, on_c, off_c, disp_all = [], [], [], []
    for r, lanes in m.rb_lanes.items():
        if not any(m.near(i, rear, 1.0) and m.polys[i] is not None and m.polys[i].distance(pt) <= 1.0 for i in lanes):
            continue
        cand.append(r)
        best = math.inf
        for i in lanes:
            if len(m.lines[i]) == 0:
                continue
            dist, h = m.nearest_vertex(i, rear)
            best = min(best, dist)
            if abs(_wrap(h - heading)) < math.pi / 4 and dist < 3.0:
                (on_c if r in route_set else off_c).append((dist, r))
        disp_all.append((best, r))
    start = min(on_c)[1] if on_c else min(off_c)[1] if off_c else min(disp_all)[1] if disp_all else None
    if start is not None and start not in route_set and order:
        cands = {r for _, r in on_c + off_c} or set(cand)
        path = _bfs(order[0], m.rb_pred, cands, depth_backward)
        if path is not None:
            order = path[::-1][:-1] + order
        else:
            path = _bfs(start, m.rb_succ, set(order[:3]), depth_forward)
            if path is not None:
                end = order.index(path[-1])
                order = path + order[end + 1:]
    return cut_loops(m, link_gaps(m, order, depth_forward))


def link_gaps(m: ScenarioMap, order: list[int], depth: int) -> list[int]:
    """Step 2b: the roadblocks between consecutive route roadblocks that are not joined, by forward searches
    (``depth``) on ``order`` as it is; a path found of fewer than 3 roadblocks adds nothing."""
    fills = {}
    for i in range(len(order) - 1):
        if order[i] in m.rb_pred.get(order[i + 1], ()):
            continue
        path = _bfs(order[i], m.rb_succ, {order[i + 1]}, depth)
        if path is not None and len(path) >= 3:
            fills[i] = path[1:-1]
    out = []
    for i, r in enumerate(order):
        out += [r] + fills.get(i, [])
    return out


def cut_loops(m: ScenarioMap, order: list[int]) -> list[int]:
    """Step 2c: ``order`` up to (without) the first roadblock connector whose polygon overlaps an earlier route
    connector's by more than 1 m^2 (tuplan_garage ``remove_route_loops``: the first connector only starts the
    comparison)."""
    seen: list[shapely.Geometry] = []
    for k, r in enumerate(order):
        if not m.rb_is_connector(r):
            continue
        poly = m.rb_polygon(r)
        if seen and any(g.intersects(poly) and g.intersection(poly).area > 1.0 for g in seen):
            return order[:k]
        seen.append(poly)
    return order


def starting_lane(m: ScenarioMap, route_lanes: np.ndarray, rear: np.ndarray, heading: float, center: np.ndarray) -> int:
    """Step 3 (the host twin of :func:`starting_lanes`)."""
    pr, pc = shapely.Point(*rear), shapely.Point(*center)
    best, best_err = -1, math.inf
    for i in np.flatnonzero(route_lanes):
        if m.near(i, rear, 0.0) and m.polys[i] is not None and m.polys[i].covers(pr) and len(m.lines[i]):
            err = abs(_wrap(m.nearest_vertex(i, rear)[1] - heading))
            if err < best_err:
                best, best_err = int(i), err
    if best >= 0:
        return best
    near, near_d = -1, math.inf
    for i in np.flatnonzero(route_lanes):
        if m.near(i, center, 0.0) and m.polys[i] is not None and m.polys[i].covers(pc):
            return int(i)
        d = m.polys[i].distance(pc) if m.polys[i] is not None else math.inf
        if d < near_d:
            near, near_d = int(i), d
    return near


def dijkstra(m: ScenarioMap, start: int, route_lanes: np.ndarray, target_rb: int) -> list[int]:
    """Step 4: the lanes from ``start`` to the target roadblock (tuplan_garage's search, its quirks kept)."""
    parent = {start: None}
    queue, dist, depth = [start], [1.0], [1]
    expanded, exp_dist, exp_depth = [], [], []
    end, found = start, False
    while queue:
        k = min(range(len(dist)), key=lambda j: (dist[j], j))
        cur, d, dep = queue.pop(k), dist.pop(k), depth.pop(k)
        if int(m.rb[cur]) == target_rb:
            end, found = cur, True
            break
        expanded.append(cur)
        exp_dist.append(d)
        exp_depth.append(dep)
        for n in m.succ[cur]:
            if not route_lanes[n]:
                continue
            alt = d + m.length[n]
            if n not in expanded and n not in queue:
                parent[n] = cur
                queue.append(n)
                dist.append(alt)
                depth.append(dep + 1)
            elif n in queue:
                j = queue.index(n)
                if alt < dist[j]:
                    parent[n] = cur
                    dist[j] = alt
                    depth[j] = dep + 1
    if not found and expanded:
        top = max(exp_depth)
        end = min((exp_dist[j], j) for j in range(len(expanded)) if exp_depth[j] == top)
        end = expanded[end[1]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


def centreline(m: ScenarioMap, lanes: list[int]) -> np.ndarray:
    """Step 5: ``(P, 3)`` x, y, unwrapped heading: the lanes' discrete paths (nuPlan's ``discrete_path``: each
    vertex's heading the segment leaving it, the last vertex repeating the one before) concatenated as they are,
    as tuplan_garage's ``_get_discrete_centerline``: the vertex two lanes share appears twice, once with each
    lane's heading (so the heading holds the lane's last segment's up to the joint, and an offset path steps
    there from one lane's normal to the next's)."""
    rows = [np.concatenate([m.lines[i], m.headings(i)[:, None]], 1) for i in lanes if len(m.lines[i])]
    path = np.concatenate(rows, 0)
    if len(path) == 1:
        path = np.concatenate([path, path + [1e-3, 0.0, 0.0]])
    path[:, 2] = np.unwrap(path[:, 2])
    return path


def offset_path(path: np.ndarray, offset: float) -> np.ndarray:
    """Every vertex moved ``offset`` m along heading + pi/2 (tuplan_garage ``parallel_discrete_path``)."""
    out = path.copy()
    out[:, 0] += offset * np.cos(path[:, 2] + math.pi / 2)
    out[:, 1] += offset * np.sin(path[:, 2] + math.pi / 2)
    return out


class Paths:
    """Padded batched paths ``(B, K, P)``: vertices ``xyh`` ``(B, K, P, 3)``, arc length ``cum`` ``(B, K, P)``
    (padding continues past ``length`` so that it stays sorted), ``length`` ``(B, K)``."""

    def __init__(self, paths: list[list[np.ndarray]], device, dtype=torch.float64):
        B, K = len(paths), len(paths[0])
        P = max(len(p) for row in paths for p in row)
        xyh = np.zeros((B, K, P, 3))
        cum = np.zeros((B, K, P))
        valid = np.zeros((B, K, P), bool)
        for b, row in enumerate(paths):
            for k, p in enumerate(row):
                n = len(p)
                c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
                xyh[b, k, :n], cum[b, k, :n], valid[b, k, :n] = p, c, True
                xyh[b, k, n:] = p[-1]
                cum[b, k, n:] = c[-1] + 1.0 + np.arange(P - n)
        f = dict(device=device, dtype=dtype)
        self.xyh = torch.as_tensor(xyh, **f)
        self.cum = torch.as_tensor(cum, **f)
        self.valid = torch.as_tensor(valid, device=device)
        self.length = torch.as_tensor(np.array([[c[v].max() for c, v in zip(cb, vb)] for cb, vb in zip(cum, valid)]), **f)

    def interpolate(self, s: torch.Tensor) -> torch.Tensor:
        """``(B, K, M, 3)`` poses at arc lengths ``s`` ``(B, K, M)`` (clipped to ``[1e-5, length]``, heading
        wrapped), linear in x, y and the unwrapped heading (``PDMPath.interpolate``).  On the CPU a C kernel
        (:mod:`._pdm_kernels`, bit for bit)."""
        if self.cum.shape[-1] > 1 and _kernels.takes("pdm_interpolate", self.xyh, self.cum, self.length, s):
            return _pdm_kernels.interpolate(self.xyh, self.cum, self.length, s)
        s = torch.minimum(s.clamp_min(1e-5), self.length[..., None])
        P = self.cum.shape[-1]
        i = torch.searchsorted(self.cum.contiguous(), s.contiguous(), right=True).clamp(1, P - 1)
        c0, c1 = self.cum.gather(-1, i - 1), self.cum.gather(-1, i)
        w = ((s - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)[..., None]
        idx = lambda j: j[..., None].expand(*j.shape, 3)  # noqa: E731
        p0, p1 = self.xyh.gather(-2, idx(i - 1)), self.xyh.gather(-2, idx(i))
        out = p0 + w * (p1 - p0)
        h = torch.remainder(out[..., 2] + math.pi, 2 * math.pi) - math.pi
        return torch.cat([out[..., :2], h[..., None]], -1)

    def project(self, points: torch.Tensor, path: int | None = None, mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Projection of ``points`` ``(B, K, M, 2)`` on each path (shapely ``project``: the nearest point's arc
        length): ``arc``, ``lateral`` (signed, left positive), ``heading`` of the nearest segment, ``(B, K, M)``;
        with ``path``, ``points`` ``(B, 1, M, 2)`` on that path only (``(B, 1, M)``).  ``mask`` ``(B, K, M)``: only
        those points are needed (the others may come back as anything, NaN from the C kernel)."""
        fits = points.shape[1] == (1 if path is not None else self.cum.shape[1])
        if fits and points.shape[-2] and self.cum.shape[-1] > 1 and _kernels.takes("pdm_project", self.xyh, points):
            B, Kp, M = points.shape[:3]
            arc, d2, side, sdx, sdy = _pdm_kernels.project(self.xyh, self.cum, self.valid, points.expand(B, Kp, M, 2),
                                                           0 if path is None else path, mask)
            dist = d2.sqrt()
            return {"arc": arc, "lateral": torch.where(side >= 0, dist, -dist), "heading": torch.atan2(sdy, sdx)}
        if path is not None:
            k = slice(path, path + 1)
            return project_polyline(self.xyh[:, k, :, :2], self.cum[:, k], self.valid[:, k], points)
        return project_polyline(self.xyh[..., :2], self.cum, self.valid, points)

    def window(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The vertices ``(B, K, W, 2)``, arc lengths and validity of the segments of each path that meet the
        arc-length interval ``[lo, hi]`` ``(B, K)`` (W: the most over the batch; shorter windows repeat their last
        vertex, a zero-length segment)."""
        P = self.cum.shape[-1]
        cum = self.cum.contiguous()
        first = (torch.searchsorted(cum, lo[..., None].contiguous()) - 1).clamp(0, P - 1)[..., 0]
        last = torch.searchsorted(cum, hi[..., None].contiguous()).clamp(0, P - 1)[..., 0]
        last = torch.maximum(last, (first + 1).clamp_max(P - 1))
        W = int((last - first).max()) + 1 if last.numel() else 1
        idx = torch.minimum(first[..., None] + torch.arange(W, device=lo.device), last[..., None])  # (B, K, W)
        xy = self.xyh[..., :2].gather(-2, idx[..., None].expand(*idx.shape, 2))
        return xy, cum.gather(-1, idx), self.valid.gather(-1, idx)


def project_polyline(xy: torch.Tensor, cum: torch.Tensor, valid: torch.Tensor, points: torch.Tensor) -> dict[str, torch.Tensor]:
    """:meth:`Paths.project` on polylines ``xy`` ``(..., P, 2)`` with arc lengths ``cum`` ``(..., P)``; ``points``
    ``(..., M, 2)``."""
    ax, ay = xy[..., :-1, 0, None], xy[..., :-1, 1, None]  # (..., P-1, 1)
    dx, dy = xy[..., 1:, 0, None] - ax, xy[..., 1:, 1, None] - ay
    seg_ok = (valid[..., :-1] & valid[..., 1:])[..., None]  # (..., P-1, 1)
    dd = (dx * dx + dy * dy).clamp_min(1e-18)
    qx, qy = points[..., None, :, 0], points[..., None, :, 1]  # (..., 1, M)
    rx, ry = qx - ax, qy - ay  # (..., P-1, M)
    t = ((rx * dx + ry * dy) / dd).clamp(0, 1)
    ex, ey = rx - t * dx, ry - t * dy
    dist2 = ex * ex + ey * ey
    dist2 = torch.where(seg_ok, dist2, torch.full_like(dist2, math.inf))
    k = dist2.argmin(-2, keepdim=True)  # (..., 1, M)
    M = points.shape[-2]
    pick = lambda v: v.expand(*v.shape[:-1], M).gather(-2, k) if v.shape[-1] == 1 else v.gather(-2, k)  # noqa: E731
    seg_len = (cum[..., 1:] - cum[..., :-1])[..., None]
    arc = pick(cum[..., :-1, None]) + t.gather(-2, k) * pick(seg_len)
    sdx, sdy = pick(dx), pick(dy)
    dist = dist2.gather(-2, k).sqrt()
    lateral = torch.where(sdx * ry.gather(-2, k) - sdy * rx.gather(-2, k) >= 0, dist, -dist)
    return {"arc": arc[..., 0, :], "lateral": lateral[..., 0, :], "heading": torch.atan2(sdy, sdx)[..., 0, :]}


def starting_lanes(batch, route_lanes: torch.Tensor, rear: torch.Tensor, heading: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
    """Step 3 batched (every step, for the speed limit): ``(B,)`` lane index, -1 where no route lane."""
    from ...geometry import points_in_polygons_sparse, project_on_polylines

    pts = torch.stack([rear, center], 1).to(batch.lane_polygon.dtype)  # (B, 2, 2)
    inside = points_in_polygons_sparse(pts, batch.lane_polygon, batch.lane_polygon_valid, batch.lane_bounds) & route_lanes[:, None]
    line, pv = batch.lane_centerline, batch.lane_point_valid
    # heading at the nearest centreline vertex, for the lanes that hold the rear axle only
    bi, li = inside[:, 0].nonzero(as_tuple=True)
    ln, lv = line[bi, li].double(), pv[bi, li]  # (n, P, 2)
    dv = torch.linalg.norm(ln - rear[bi, None, :].double(), dim=-1)
    dv = torch.where(lv, dv, torch.full_like(dv, math.inf))
    k = dv.argmin(-1)  # (n,)
    nxt = torch.minimum(k + 1, lv.sum(-1).clamp_min(1) - 1)
    prv = torch.where(nxt == k, (k - 1).clamp_min(0), k)
    ar = torch.arange(len(k), device=k.device)
    seg = ln[ar, nxt] - ln[ar, prv]
    e = ((torch.atan2(seg[..., 1], seg[..., 0]) - heading[bi].double() + math.pi).remainder(2 * math.pi) - math.pi).abs()
    err = torch.full(inside.shape[::2], math.inf, dtype=torch.float64, device=rear.device)
    err[bi, li] = e
    by_rear = err.argmin(-1)
    has_rear = torch.isfinite(err.min(-1).values)
    L = route_lanes.shape[1]
    first_c = torch.where(inside[:, 1], torch.arange(L, device=rear.device), L).min(-1).values
    out = torch.where(has_rear, by_rear, first_c)
    rest = (~has_rear & (first_c >= L)).nonzero(as_tuple=True)[0]  # the nearest route lane, only where needed
    if rest.numel():
        proj = project_on_polylines(center[rest, None].double(), line[rest].double(), pv[rest])["distance"][:, 0]
        proj = torch.where(route_lanes[rest], proj, torch.full_like(proj, math.inf))
        out[rest] = proj.argmin(-1)
    return torch.where(route_lanes.any(-1), out, torch.full_like(out, -1))
