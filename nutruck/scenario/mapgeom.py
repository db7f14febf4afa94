"""Map derivations for sources whose maps lack what the schema holds (ScenarioNet, CommonRoad).

Everything here works on plain ``(N, 2)`` float64 polylines and polygons in the map frame and is run once per
scene at load time.  The thresholds are module constants, documented in ``docs/data.md``:

* **connectivity** (:func:`connect_by_endpoints`): lane B succeeds lane A when A's last centreline point lies
  within :data:`CONNECT_MAX_GAP_M` of B's first point and the centreline headings there differ by at most
  :data:`CONNECT_MAX_HEADING_RAD`;
* **lateral neighbours** (:func:`lateral_neighbors`): B is beside A when, at a majority of the probe points
  along A's centreline, B's centreline runs parallel (:data:`NEIGHBOR_MAX_HEADING_RAD`), level with the probe
  (longitudinal offset under :data:`NEIGHBOR_MAX_LONGITUDINAL_M`), at a lateral distance between
  :data:`NEIGHBOR_MIN_SPACING` and :data:`NEIGHBOR_MAX_SPACING` times the mean of both lane widths;
* **roadblocks** (:func:`roadblocks_from_adjacency`): connected components of the same-direction
  neighbour graph;
* **areas**: :class:`~nutruck.scenario.schema.Area` holds one ring, so unions (:func:`union_without_holes`,
  hairline gaps under :data:`UNION_GAP_M` closed) and even-odd regions of unlabelled outline rings
  (:func:`even_odd_region`) are cut into hole-free rings (:func:`polygons_without_holes`).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely import STRtree

CONNECT_MAX_GAP_M = 0.5
CONNECT_MAX_HEADING_RAD = 0.5  # about 29 degrees
NEIGHBOR_MAX_HEADING_RAD = np.deg2rad(20.0)
NEIGHBOR_MAX_LONGITUDINAL_M = 1.0
NEIGHBOR_MIN_SPACING = 0.6
NEIGHBOR_MAX_SPACING = 1.5
NEIGHBOR_PROBES = (0.2, 0.35, 0.5, 0.65, 0.8)
"""Arc-length fractions along lane A at which the lateral neighbour test probes."""


def dedupe_polyline(line: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """``line`` ``(N, 2)`` without consecutive points closer than ``eps`` (the first point is kept)."""
    line = np.asarray(line, dtype=np.float64)[:, :2]
    if len(line) < 2:
        return line
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > eps])
    return line[keep]


def polyline_tangents(line: np.ndarray) -> np.ndarray:
    """Unit tangents ``(N, 2)`` at the vertices of ``line`` (mean of the adjacent segment directions)."""
    seg = np.diff(line, axis=0)
    seg = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
    tan = np.empty_like(line)
    tan[0], tan[-1] = seg[0], seg[-1]
    tan[1:-1] = seg[:-1] + seg[1:]
    return tan / np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)


def offset_polyline(line: np.ndarray, offset: float | np.ndarray) -> np.ndarray:
    """``line`` ``(N, 2)`` moved sideways by ``offset`` metres (scalar or ``(N,)``), positive to the left."""
    tan = polyline_tangents(line)
    normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    return line + normal * np.reshape(offset, (-1, 1))


def polyline_length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def point_at_fraction(line: np.ndarray, frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(K, 2)`` and unit tangents ``(K, 2)`` at arc-length fractions ``frac`` ``(K,)`` of ``line``."""
    seg = np.diff(line, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seglen)])
    target = np.asarray(frac) * s[-1]
    k = np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(seg) - 1)
    w = (target - s[k]) / np.maximum(seglen[k], 1e-12)
    pts = line[k] + w[:, None] * seg[k]
    tan = seg[k] / np.maximum(seglen[k, None], 1e-12)
    return pts, tan


def project_points(line: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest points on ``line`` for ``pts`` ``(K, 2)``: ``(foot (K, 2), tangent (K, 2), interior (K,))``.

    ``interior`` is False where the foot falls on an end point of the polyline (the point lies beyond it).
    """
    a, b = line[:-1], line[1:]
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.einsum("kij,ij->ki", pts[:, None, :] - a[None], ab) / ab2[None]
    tc = np.clip(t, 0.0, 1.0)
    foot = a[None] + tc[..., None] * ab[None]
    d = np.linalg.norm(foot - pts[:, None, :], axis=2)
    k = np.argmin(d, axis=1)
    rows = np.arange(len(pts))
    interior = ~(((k == 0) & (t[rows, k] < 0)) | ((k == len(ab) - 1) & (t[rows, k] > 1)))
    tan = ab[k] / np.sqrt(ab2[k])[:, None]
    return foot[rows, k], tan, interior


def arc_position(line: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length ``(K,)`` of the nearest point on ``line`` and the signed lateral offset ``(K,)`` (left > 0)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seglen = np.linalg.norm(ab, axis=1)
    ab2 = np.maximum(seglen**2, 1e-12)
    t = np.clip(np.einsum("kij,ij->ki", pts[:, None, :] - a[None], ab) / ab2[None], 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]
    k = np.argmin(np.linalg.norm(foot - pts[:, None, :], axis=2), axis=1)
    rows = np.arange(len(pts))
    s = np.concatenate([[0.0], np.cumsum(seglen)])[k] + t[rows, k] * seglen[k]
    tan = ab[k] / np.maximum(seglen[k], 1e-12)[:, None]
    rel = pts - foot[rows, k]
    return s, tan[:, 0] * rel[:, 1] - tan[:, 1] * rel[:, 0]


def _angle_diff(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def connect_by_endpoints(
    centerlines: dict[str, np.ndarray],
    max_gap: float = CONNECT_MAX_GAP_M,
    max_heading: float = CONNECT_MAX_HEADING_RAD,
) -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, ...]]]:
    """Successors and predecessors from centreline end points; returns ``(successors, predecessors)``.

    Lane B is a successor of lane A when ``|end(A) - start(B)| <= max_gap`` and the heading of A's last
    segment and B's first segment differ by at most ``max_heading``.  A lane never succeeds itself.
    """
    ids = list(centerlines)
    if not ids:
        return {}, {}
    starts = np.array([centerlines[i][0] for i in ids])
    ends = np.array([centerlines[i][-1] for i in ids])
    h_start = np.array([np.arctan2(*(centerlines[i][1] - centerlines[i][0])[::-1]) for i in ids])
    h_end = np.array([np.arctan2(*(centerlines[i][-1] - centerlines[i][-2])[::-1]) for i in ids])
    tree = STRtree(shapely.points(starts))
    pairs = tree.query(shapely.points(ends), predicate="dwithin", distance=max_gap)  # (2, K): end lane, start lane
    succ: dict[str, list[str]] = {i: [] for i in ids}
    pred: dict[str, list[str]] = {i: [] for i in ids}
    for a, b in zip(*pairs):
        if a == b or _angle_diff(h_end[a], h_start[b]) > max_heading:
            continue
        succ[ids[a]].append(ids[b])
        pred[ids[b]].append(ids[a])
    return {k: tuple(v) for k, v in succ.items()}, {k: tuple(v) for k, v in pred.items()}


def lateral_neighbors(
    centerlines: dict[str, np.ndarray],
    widths: dict[str, float],
    exclude: dict[str, set[str]] | None = None,
) -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, ...]]]:
    """Same-direction lanes side by side; returns ``(left_neighbors, right_neighbors)``, made symmetric.

    ``exclude[a]`` lists lanes that can never be ``a``'s neighbours (its successors and predecessors).
    """
    ids = list(centerlines)
    lines = [shapely.LineString(centerlines[i]) for i in ids]
    tree = STRtree(lines)
    reach = NEIGHBOR_MAX_SPACING * max(widths.values(), default=3.5)
    cand = tree.query(lines, predicate="dwithin", distance=reach)
    frac = np.asarray(NEIGHBOR_PROBES)
    probes = [point_at_fraction(centerlines[i], frac) for i in ids]
    left: dict[str, set[str]] = {i: set() for i in ids}
    right: dict[str, set[str]] = {i: set() for i in ids}
    for a, b in zip(*cand):
        if a == b:
            continue
        ia, ib = ids[a], ids[b]
        if exclude and ib in exclude.get(ia, ()):
            continue
        pts, tan_a = probes[a]
        foot, tan_b, interior = project_points(centerlines[ib], pts)
        rel = foot - pts
        lon = np.einsum("ij,ij->i", rel, tan_a)
        lat = tan_a[:, 0] * rel[:, 1] - tan_a[:, 1] * rel[:, 0]  # > 0: B is to the left of A
        spacing = 0.5 * (widths[ia] + widths[ib])
        parallel = np.einsum("ij,ij->i", tan_a, tan_b) >= np.cos(NEIGHBOR_MAX_HEADING_RAD)
        beside = interior & parallel & (np.abs(lon) <= NEIGHBOR_MAX_LONGITUDINAL_M)
        beside &= (np.abs(lat) >= NEIGHBOR_MIN_SPACING * spacing) & (np.abs(lat) <= NEIGHBOR_MAX_SPACING * spacing)
        need = (len(frac) + 1) // 2
        if (beside & (lat > 0)).sum() >= need:
            left[ia].add(ib)
            right[ib].add(ia)
        elif (beside & (lat < 0)).sum() >= need:
            right[ia].add(ib)
            left[ib].add(ia)
    order = {i: k for k, i in enumerate(ids)}
    return (
        {i: tuple(sorted(v, key=order.get)) for i, v in left.items()},
        {i: tuple(sorted(v, key=order.get)) for i, v in right.items()},
    )


def roadblocks_from_adjacency(ids: list[str], neighbors: dict[str, tuple[str, ...]], prefix: str = "rb-") -> dict[str, str]:
    """Roadblock id per lane: connected components of the (symmetric) same-direction neighbour graph.

    A component is named ``prefix`` + the id of its first lane in ``ids`` order, so ids are deterministic.
    """
    parent = {i: i for i in ids}

    def find(i: str) -> str:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = {i: k for k, i in enumerate(ids)}
    for i in ids:
        for j in neighbors.get(i, ()):
            if j in parent:
                ri, rj = find(i), find(j)
                if ri != rj:
                    keep, drop = (ri, rj) if order[ri] < order[rj] else (rj, ri)
                    parent[drop] = keep
    return {i: prefix + find(i) for i in ids}


MAX_AREA_VERTICES = 200
"""Largest ring an area piece keeps; bigger pieces are bisected (``collate`` resamples rings above 256
points, which would cut corners of a kilometre-long outline)."""


def polygons_without_holes(geom, max_vertices: int = MAX_AREA_VERTICES) -> list[np.ndarray]:
    """Exterior rings ``(K, 2)`` covering exactly the (multi)polygon ``geom``: holes cut open, big pieces split.

    A polygon with holes is split by a vertical line through a point inside its first hole; each half has
    fewer holes, so the recursion ends.  A hole-free piece with more than ``max_vertices`` vertices is
    bisected across the longer side of its bounding box.  The pieces cover the same area as ``geom``.
    """
    out: list[np.ndarray] = []
    stack = [g for g in getattr(geom, "geoms", [geom])]
    while stack:
        g = stack.pop()
        if g.is_empty:
            continue
        if g.geom_type in ("MultiPolygon", "GeometryCollection"):
            stack.extend(g.geoms)
            continue
        if g.geom_type != "Polygon" or g.area <= 1e-6:
            continue
        xmin, ymin, xmax, ymax = g.bounds
        if g.interiors:
            x = shapely.Polygon(g.interiors[0]).representative_point().x
            halves = (shapely.box(xmin - 1, ymin - 1, x, ymax + 1), shapely.box(x, ymin - 1, xmax + 1, ymax + 1))
        elif len(g.exterior.coords) - 1 > max_vertices and max(xmax - xmin, ymax - ymin) > 1.0:
            if xmax - xmin >= ymax - ymin:
                x = 0.5 * (xmin + xmax)
                halves = (shapely.box(xmin - 1, ymin - 1, x, ymax + 1), shapely.box(x, ymin - 1, xmax + 1, ymax + 1))
            else:
                y = 0.5 * (ymin + ymax)
                halves = (shapely.box(xmin - 1, ymin - 1, xmax + 1, y), shapely.box(xmin - 1, y, xmax + 1, ymax + 1))
        else:
            out.append(np.asarray(g.exterior.coords)[:-1, :2].copy())
            continue
        stack.extend(shapely.intersection(g, h) for h in halves)
    out.sort(key=lambda r: (float(r[:, 0].min()), float(r[:, 1].min())))
    return out


def make_valid_polygon(ring: np.ndarray):
    """A valid shapely geometry for ring ``(K, 2)`` (self-intersections repaired by a zero buffer)."""
    p = shapely.Polygon(ring)
    return p if p.is_valid else p.buffer(0)


UNION_GAP_M = 0.05
"""Gaps narrower than about twice this between polygons of a union are closed (slivers between lanes whose
shared boundaries do not coincide exactly)."""


def union_without_holes(rings: list[np.ndarray], close_gaps: float = UNION_GAP_M) -> list[np.ndarray]:
    """The union of polygons ``rings`` as hole-free rings (see :func:`polygons_without_holes`).

    Before splitting, the union is closed morphologically by ``close_gaps`` metres (grown then shrunk with
    mitred joins), so hairline slivers between adjacent lanes do not become holes.
    """
    polys = [make_valid_polygon(r) for r in rings if len(r) >= 3]
    if not polys:
        return []
    union = shapely.union_all(polys)
    if close_gaps > 0:
        union = union.buffer(close_gaps, join_style="mitre").buffer(-close_gaps, join_style="mitre")
    return polygons_without_holes(union)


def even_odd_region(rings: list[np.ndarray], crop: tuple[float, float, float, float] | None = None) -> list[np.ndarray]:
    """The area inside an odd number of the closed, mutually non-crossing ``rings`` (the outline of a union:
    outer boundaries and holes given alike, unlabelled), as hole-free rings.

    A ring's depth is the number of other rings around it; even-depth rings are shells, and the odd-depth rings
    directly inside a shell are its holes.  ``crop`` ``(xmin, ymin, xmax, ymax)`` clips the region first.
    """
    polys = [make_valid_polygon(r) for r in rings if len(r) >= 3]
    polys = [p for p in polys if not p.is_empty and p.area > 1e-6]
    if not polys:
        return []
    reps = np.array([p.representative_point().coords[0] for p in polys])
    areas = np.array([p.area for p in polys])
    inside = np.zeros((len(polys), len(polys)), bool)  # inside[i, j]: ring j lies inside ring i
    for i, p in enumerate(polys):
        shapely.prepare(p)
        # rings do not cross, so a smaller ring with a point inside ring i lies wholly inside it
        inside[i] = shapely.contains_xy(p, reps[:, 0], reps[:, 1]) & (areas < areas[i])
    depth = inside.sum(axis=0)
    pieces = []
    for i in np.flatnonzero(depth % 2 == 0):
        holes = [polys[j] for j in np.flatnonzero(inside[i] & (depth == depth[i] + 1))]
        pieces.append(polys[i].difference(shapely.union_all(holes)) if holes else polys[i])
    region = shapely.union_all(pieces)
    if crop is not None:
        region = shapely.intersection(region, shapely.box(*crop))
    return polygons_without_holes(region)
