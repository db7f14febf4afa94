"""The ego's current lane, as CaRL's reward picks it, and the distances to it.

CaRL (``_find_current_and_intersecting_lanes`` of its default reward builder) takes the lanes and lane connectors
whose polygon holds the ego's box centre, prefers those on the route, and among them the one whose nearest
centreline point points closest to the ego's heading.  Its lane-distance term then measures the centre's distance
to that lane's centreline and to the nearer of its two boundaries (only on a lane, not a connector).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..geometry import points_in_polygons_sparse, polygon_bounds, project_on_paths, wrap_angle
from ..scenario.batch import ScenarioBatch, put_rows


@dataclass
class CurrentLane:
    """``(B,)`` tensors about the lane the ego's centre is in."""

    index: torch.Tensor
    """long: the lane (a row of the batch's lanes), -1 where the centre lies in no lane polygon."""
    on_route: torch.Tensor
    """bool: that lane belongs to the route."""
    is_connector: torch.Tensor
    """bool: that lane is a lane connector (in an intersection)."""
    center_distance: torch.Tensor
    """m: from the ego's centre to the lane's centreline (0 where no lane)."""
    boundary_distance: torch.Tensor
    """m: from the ego's centre to the nearer lane boundary (0 where no lane)."""
    lateral: torch.Tensor
    """m: signed offset from the centreline, left positive (0 where no lane)."""
    heading_error: torch.Tensor
    """rad: ego heading minus the centreline's direction at the nearest point, wrapped (0 where no lane)."""
    in_lanes: torch.Tensor
    """``(B, L)`` bool: every lane polygon holding the centre (the route test of the off-route term uses it)."""

    def put(self, rows: torch.Tensor, other: "CurrentLane") -> None:
        """Write ``other`` (of the scenarios ``rows``) into these rows, in place."""
        for f in fields(self):
            put_rows(getattr(self, f.name), rows, getattr(other, f.name))


def _segment_distance(p: torch.Tensor, line: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For points ``p`` ``(M, 2)`` and polylines ``line`` ``(M, P, 2)`` (``valid`` ``(M, P)``, the valid points first): the
    distance to the polyline, the signed lateral offset (left positive) and the direction of the nearest segment
    (:func:`nutruck.geometry.project_on_paths`, the padding turned into pieces of no length)."""
    n = int(valid.sum(1).max().item()) if valid.numel() else 0  # drop the padding all lines share
    line, valid = line[:, : max(n, 2)], valid[:, : max(n, 2)]
    last = line.gather(1, (valid.sum(1) - 1).clamp_min(0)[:, None, None].expand(-1, 1, 2))
    _, lat, direction = project_on_paths(p[:, None, None], torch.where(valid[..., None], line, last)[:, None])
    lat, direction = lat[:, 0, 0], direction[:, 0, 0]
    return lat.abs(), lat, direction


def current_lane(batch: ScenarioBatch, xy: torch.Tensor, heading: torch.Tensor, bounds: torch.Tensor | None = None,
                 inside: torch.Tensor | None = None) -> CurrentLane:
    """The current lane of the ego centres ``xy`` ``(B, 2)`` with headings ``heading`` ``(B,)`` on ``batch``'s lanes.

    ``bounds`` ``(B, L, 4)``: the lane polygons' bounding boxes, to reuse between steps
    (:func:`nutruck.geometry.polygon_bounds` of ``batch.lane_polygon``).  The heading test uses the nearest
    segment of each candidate's centreline (CaRL: the nearest vertex of the baseline path, sampled finely).
    ``inside`` ``(B, L)`` bool: the lane polygons that hold ``xy``, where the caller has tested them already
    (:func:`nutruck.geometry.points_in_polygons_sparse` of ``xy[:, None]``, e.g. in one test with other points).
    """
    B, L = batch.lane_valid.shape
    dev, dtype = xy.device, xy.dtype
    if inside is None:
        if bounds is None:  # the batch's lane boxes hold the polygons too (a larger box only tests more pairs)
            bounds = batch.lane_bounds if batch.lane_bounds is not None else polygon_bounds(batch.lane_polygon, batch.lane_polygon_valid)
        inside = points_in_polygons_sparse(xy[:, None], batch.lane_polygon.to(dtype), batch.lane_polygon_valid, bounds=bounds)[:, 0]  # (B, L)
    inside = inside & batch.lane_valid
    cb, cl = inside.nonzero(as_tuple=True)  # candidate (scenario, lane) pairs
    index = torch.full((B,), -1, dtype=torch.long, device=dev)
    zero = torch.zeros(B, dtype=dtype, device=dev)
    out = dict(center_distance=zero, boundary_distance=zero.clone(), lateral=zero.clone(), heading_error=zero.clone())
    if cb.numel():
        c_line = batch.lane_centerline[cb, cl].to(dtype)
        c_ok = batch.lane_point_valid[cb, cl]
        dist, lat, direction = _segment_distance(xy[cb], c_line, c_ok)
        err = wrap_angle(heading[cb] - direction)
        # on-route candidates first, then the smallest heading error (|err| < pi, so +4 ranks off-route last)
        key = err.abs() + 4.0 * (~batch.lane_on_route[cb, cl]).to(dtype)
        best_key = torch.full((B,), float("inf"), dtype=dtype, device=dev).scatter_reduce(0, cb, key, "amin")
        win = key == best_key[cb]
        # ties: the lowest lane index
        pick = torch.full((B,), L, dtype=torch.long, device=dev).scatter_reduce(0, cb[win], cl[win], "amin")
        index = torch.where(pick < L, pick, index)
        chosen = win & (cl == pick[cb])
        rows = cb[chosen]
        out["center_distance"] = zero.index_put((rows,), dist[chosen])
        out["lateral"] = zero.index_put((rows,), lat[chosen])
        out["heading_error"] = zero.index_put((rows,), err[chosen])
        # the boundaries of the chosen lanes only
        lanes = cl[chosen]
        pts = xy[rows]
        left, _, _ = _segment_distance(pts, batch.lane_left[rows, lanes].to(dtype), batch.lane_point_valid[rows, lanes])
        right, _, _ = _segment_distance(pts, batch.lane_right[rows, lanes].to(dtype), batch.lane_point_valid[rows, lanes])
        out["boundary_distance"] = zero.index_put((rows,), torch.minimum(left, right))
    has = index >= 0
    safe = index.clamp_min(0)[:, None]
    on_route = batch.lane_on_route.gather(1, safe)[:, 0] & has
    is_conn = batch.lane_is_connector.gather(1, safe)[:, 0] & has
    return CurrentLane(index=index, on_route=on_route, is_connector=is_conn, in_lanes=inside, **out)

