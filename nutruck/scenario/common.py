"""Helpers every reader shares: table files, lane geometry, resampling to 10 Hz, headings, routes from
recorded paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
from shapely import STRtree

from .schema import DT, HISTORY_STEPS, SIM_STEPS, EgoTrack, MapData, Route


def read_table_file(path: Path):
    """A Feather (Arrow IPC) or Parquet file (by its suffix) as a pandas DataFrame.

    The file is opened as Arrow's own file (``pyarrow.OSFile``), never as a Python file object: Arrow reads
    ahead on its IO threads, and when such a read of a Python file finishes after an error has sent the main
    thread into interpreter shutdown, the IO thread must take the GIL to release its Python buffer, is ended
    by the interpreter in the middle of C++ frames and aborts the process (``terminate called without an
    active exception``, exit 134, after the error was reported).  Errors are Arrow's (``OSError`` for a
    missing file, ``pyarrow.ArrowException`` / ``ValueError`` for a corrupt or truncated one)."""
    import pandas as pd
    import pyarrow as pa

    with pa.OSFile(str(path), "rb") as f:
        return pd.read_parquet(f) if Path(path).suffix == ".parquet" else pd.read_feather(f)


def lane_polygon(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Lane area from its boundaries (both in the driving direction): left, then right reversed."""
    return np.concatenate([left, right[::-1]], axis=0)


def resample_polyline(line: np.ndarray, num: int) -> np.ndarray:
    """``num`` points equally spaced by arc length along ``line`` ``(N, 2)``."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(line[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], axis=1)


def centerline_from_boundaries(left: np.ndarray, right: np.ndarray, num: int | None = None) -> np.ndarray:
    """Centreline as the mean of both boundaries resampled to the same number of points by arc length."""
    if num is None:
        length = max(np.linalg.norm(np.diff(left, axis=0), axis=1).sum(), np.linalg.norm(np.diff(right, axis=0), axis=1).sum())
        num = int(np.clip(np.ceil(length / 1.0), 2, 200)) + 1
    return 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))


def unwrap_heading(heading: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Unwrap ``(..., T)`` headings along time over the valid samples only (invalid samples are left as 0)."""
    out = np.zeros_like(heading, dtype=np.float64)
    flat_h = heading.reshape(-1, heading.shape[-1])
    flat_v = valid.reshape(-1, valid.shape[-1])
    flat_o = out.reshape(-1, heading.shape[-1])
    for i in range(flat_h.shape[0]):  # once per track at load time, not a hot path
        idx = np.flatnonzero(flat_v[i])
        if len(idx):
            flat_o[i, idx] = np.unwrap(flat_h[i, idx])
    return out


def uniform_times(t0_s: float, t1_s: float) -> np.ndarray:
    """The 10 Hz grid from ``t0_s`` covering up to ``t1_s`` (seconds)."""
    n = int(np.floor((t1_s - t0_s) / DT + 1e-6)) + 1
    return t0_s + np.arange(n) * DT


def interp_track(times_s: np.ndarray, values: np.ndarray, grid_s: np.ndarray, max_gap_s: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate a track sampled at ``times_s`` ``(N,)`` with ``values`` ``(N, C)`` onto ``grid_s``.

    A grid time is valid when it lies within the sampled span and its neighbouring samples are at most
    ``max_gap_s`` apart (no bridging over long occlusions).  Angles must be unwrapped beforehand.
    Returns ``(values (G, C), valid (G,))``.
    """
    order = np.argsort(times_s)
    times_s, values = times_s[order], values[order]
    out = np.zeros((len(grid_s), values.shape[1]))
    valid = np.zeros(len(grid_s), bool)
    if len(times_s) == 0:
        return out, valid
    if len(times_s) == 1:
        hit = np.abs(grid_s - times_s[0]) <= 0.5 * DT + 1e-6
        out[hit] = values[0]
        return out, hit
    j = np.clip(np.searchsorted(times_s, grid_s), 1, len(times_s) - 1)
    t_lo, t_hi = times_s[j - 1], times_s[j]
    inside = (grid_s >= times_s[0] - 1e-6) & (grid_s <= times_s[-1] + 1e-6)
    valid = inside & ((t_hi - t_lo) <= max_gap_s + 1e-9)
    w = np.clip((grid_s - t_lo) / np.maximum(t_hi - t_lo, 1e-9), 0.0, 1.0)[:, None]
    out = (1 - w) * values[j - 1] + w * values[j]
    out[~valid] = 0.0
    return out, valid


def velocity_from_positions(x: np.ndarray, y: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame velocity ``(A, T)`` by central differences over valid neighbours (one-sided at the ends)."""
    vx = np.zeros_like(x)
    vy = np.zeros_like(y)
    prev_ok = np.zeros_like(valid)
    prev_ok[..., 1:] = valid[..., 1:] & valid[..., :-1]
    next_ok = np.zeros_like(valid)
    next_ok[..., :-1] = valid[..., :-1] & valid[..., 1:]
    for arr, out in ((x, vx), (y, vy)):
        back = np.zeros_like(arr)
        back[..., 1:] = (arr[..., 1:] - arr[..., :-1]) / DT
        fwd = np.zeros_like(arr)
        fwd[..., :-1] = (arr[..., 1:] - arr[..., :-1]) / DT
        both = prev_ok & next_ok
        out[...] = np.where(both, 0.5 * (back + fwd), np.where(prev_ok, back, np.where(next_ok, fwd, 0.0)))
    return vx, vy


def _heading_at(line: np.ndarray, point: np.ndarray) -> float:
    """Heading of polyline ``line`` at the segment nearest ``point``."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - point, axis=1)
    k = int(np.argmin(d))
    return float(np.arctan2(ab[k, 1], ab[k, 0]))


def derive_route(ego: EgoTrack, map_data: MapData, start: int = 0, max_heading_error: float = np.pi / 3) -> Route:
    """The ordered lanes (and their roadblocks) the recorded ego drove through from step ``start`` on.

    At every valid step the ego centre is matched to the lanes whose polygon contains it and whose
    direction agrees with the ego heading within ``max_heading_error``; on ties the lane already on the
    route, then a successor of the last route lane, then the nearest centreline wins.  Consecutive
    duplicates are removed; steps on no lane add nothing.  Gaps between consecutive lanes that are not
    linked are then closed by :func:`repair_route`.
    """
    lanes = list(map_data.lanes.values())
    if not lanes:
        return Route([], [], derived=True)
    polys = [shapely.Polygon(l.polygon) if len(l.polygon) >= 3 else shapely.Point(l.centerline[0]).buffer(0.1) for l in lanes]
    polys = [p if p.is_valid else p.buffer(0) for p in polys]
    tree = STRtree(polys)
    idx = np.flatnonzero(ego.valid[start:]) + start
    pts = np.stack([ego.x[idx], ego.y[idx]], axis=1)
    hits = tree.query(shapely.points(pts), predicate="intersects")  # (2, K): point index, lane index
    route: list[str] = []
    for i in range(len(pts)):
        cand = hits[1][hits[0] == i]
        best, best_key = None, None
        for c in cand:
            lane = lanes[c]
            err = abs((_heading_at(lane.centerline, pts[i]) - ego.heading[idx[i]] + np.pi) % (2 * np.pi) - np.pi)
            if err > max_heading_error:
                continue
            on_route = bool(route) and lane.id == route[-1]
            successor = bool(route) and lane.id in map_data.lanes[route[-1]].successors
            dist = shapely.distance(shapely.LineString(lane.centerline), shapely.Point(pts[i]))
            key = (not on_route, not successor, dist)
            if best_key is None or key < best_key:
                best, best_key = lane.id, key
        if best is not None and (not route or route[-1] != best):
            route.append(best)
    return repair_route(route, map_data)


def repair_route(lane_ids: list[str], map_data: MapData, max_hops: int = 3, derived: bool = True) -> Route:
    """Close gaps in a route derived from the ego path where consecutive lanes are not linked.

    In intersections, lane connectors overlap, so the path-matched lanes can jump between parallel
    connectors.  Where lane ``b`` follows ``a`` without a successor or neighbour link, the lanes are re-linked
    through the shortest successor chain (at most ``max_hops`` lanes) from the lane before ``a`` to ``b``
    (which drops a spurious ``a``), else from ``a`` to ``b``; a gap that cannot be closed is kept.
    """
    lanes = map_data.lanes

    def linked(a: str, b: str) -> bool:
        la = lanes[a]
        return b in la.successors or b in la.left_neighbors or b in la.right_neighbors

    def chain(a: str, b: str) -> list[str] | None:  # intermediate lanes of the shortest successor chain a -> b
        frontier, seen = [[a]], {a}
        for _ in range(max_hops + 1):
            nxt = []
            for p in frontier:
                for s in lanes[p[-1]].successors:
                    if s == b:
                        return p[1:]
                    if s in lanes and s not in seen:  # successors may point outside a cropped map
                        seen.add(s)
                        nxt.append(p + [s])
            frontier = nxt
        return None

    out: list[str] = []
    for b in lane_ids:
        if out and not linked(out[-1], b):
            via = chain(out[-2], b) if len(out) >= 2 else None
            if via is not None:
                out[-1:] = via
            else:
                out += chain(out[-1], b) or []
        if not out or out[-1] != b:
            out.append(b)
    roadblocks: list[str] = []
    for lane_id in out:
        rb = lanes[lane_id].roadblock_id or lane_id
        if not roadblocks or roadblocks[-1] != rb:
            roadblocks.append(rb)
    return Route(out, roadblocks, derived=derived)


EGO_REACH_SPEED = 30.0
"""m/s (108 km/h): a bound on how fast an ego drives in a scenario, for how far it can get within the window
(:func:`reach_distance`): the map a scenario keeps (:func:`nutruck.scenario.batch.crop_map`) and the route
the nuPlan writer carries on past the expert (:func:`extend_route`) reach that far.  Above it on the
shipped data's urban roads (limits up to 28 m/s on the one motorway scene) the speed metric has long failed."""


def reach_distance(steps: int) -> float:
    """How far an ego at :data:`EGO_REACH_SPEED` gets in ``steps`` steps (m)."""
    return EGO_REACH_SPEED * steps * DT


def _length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def _end_heading(line: np.ndarray, at_end: bool) -> float:
    d = line[-1] - line[-2] if at_end else line[1] - line[0]
    return float(np.arctan2(d[1], d[0]))


def extend_route(lane_ids: list[str], map_data: MapData, length_m: float) -> list[str]:
    """``lane_ids`` followed by a successor chain from its last lane until the added lanes cover ``length_m``:
    at each step the successor (in the map) that continues most straight (smallest heading change from the
    lane's end to the successor's start), never a lane already on the route; it stops early where the map
    ends."""
    out = list(lane_ids)
    if not out:
        return out
    seen, added = set(out), 0.0
    lanes = map_data.lanes
    while added < length_m:
        last = lanes[out[-1]]
        h = _end_heading(last.centerline, True)
        nxt = [q for q in last.successors if q in lanes and q not in seen and len(lanes[q].centerline) >= 2]
        if not nxt:
            break
        turn = [abs((_end_heading(lanes[q].centerline, False) - h + np.pi) % (2 * np.pi) - np.pi) for q in nxt]
        best = nxt[int(np.argmin(turn))]
        out.append(best)
        seen.add(best)
        added += _length(lanes[best].centerline)
    return out


def default_window(num_steps: int) -> tuple[int, int]:
    """``(sim_start_index, sim_num_steps)`` for a log of ``num_steps`` samples.

    The window is nuPlan's 15 s (:data:`~.schema.SIM_STEPS`) with up to 2 s of history
    (:data:`~.schema.HISTORY_STEPS`) before it: the history shrinks first when the log is short (a 15.5 s
    Argoverse 2 log gets 0.5 s), then the window itself.
    """
    start = min(HISTORY_STEPS, max(0, num_steps - 1 - SIM_STEPS))
    return start, max(1, min(SIM_STEPS, num_steps - 1 - start))
