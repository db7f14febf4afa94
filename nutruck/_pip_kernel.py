"""The C point/polygon tests of :mod:`nutruck.geometry` (``nutruck/pip_kernel.c``): the even-odd point-in-polygon
test of :func:`~nutruck.geometry.points_in_polygons_sparse` and
:func:`~nutruck.geometry.points_polygon_boundary_distance`, bit-identical to the torch code (the C file says how).

The geometry functions call these wrappers where :func:`nutruck._kernels.takes` lets the kernel take the call
(the distance with ``norm2="any"``: the kernel computes the vector norm in the form torch uses on this machine);
otherwise they run their torch code.  Rows are split over ``torch.get_num_threads()`` threads.
"""

from __future__ import annotations

import math

import torch

from ._kernels import ctype, norm2_mode, parallel, ptr, struct, variant


def points_in_polygons_sparse(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor, bounds: torch.Tensor | None,
                              point_mask: torch.Tensor | None, piece: int, group: int) -> torch.Tensor:
    """The ``(B, M, G)`` result of :func:`nutruck.geometry.points_in_polygons_sparse` (runs of ``piece`` points, edge
    groups of ``group``)."""
    B, M, _ = points.shape
    G, Q = polygons.shape[1], polygons.shape[2]
    dt = points.dtype
    if B * M * G == 0:
        return torch.zeros(B, M, G, dtype=torch.bool)
    pts = points.detach().contiguous()
    poly = polygons.detach().contiguous()
    ok = point_valid.to(torch.bool).expand(B, G, Q).contiguous()
    mask = None if point_mask is None else point_mask.to(torch.bool).expand(B, M).contiguous()
    bnd = None if bounds is None else bounds.detach().to(dt).expand(B, G, 4).contiguous()
    out = torch.empty(B, M, G, dtype=torch.bool)  # every entry is written
    args = struct(ctype("pip_args", dt), points=ptr(pts), mask=ptr(mask), polygons=ptr(poly), valid=ptr(ok),
                  bounds=ptr(bnd), B=B, M=M, G=G, Q=Q, piece=piece, group=group, out=ptr(out))
    fn = variant("pip", dt)
    failed = []

    def run(lo: int, hi: int) -> None:
        if fn(args, lo, hi):
            failed.append((lo, hi))

    parallel(run, B, min_rows=16)
    if failed:
        raise MemoryError("points_in_polygons_sparse: the C kernel could not allocate its edge tables")
    return out


def points_polygon_boundary_distance(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor:
    """The ``(..., M, G)`` result of :func:`nutruck.geometry.points_polygon_boundary_distance`."""
    dt = points.dtype
    lead = torch.broadcast_shapes(points.shape[:-2], polygons.shape[:-3], point_valid.shape[:-2])
    M, (G, Q) = points.shape[-2], polygons.shape[-3:-1]
    N = math.prod(lead)
    pts = points.expand(*lead, M, 2).reshape(N, M, 2).contiguous()
    poly = polygons.expand(*lead, G, Q, 2).reshape(N, G, Q, 2).contiguous()
    ok = point_valid.to(torch.bool).expand(*lead, G, Q).reshape(N, G, Q).contiguous()
    out = torch.empty(N, M, G, dtype=dt)
    if N * M * G == 0:
        return out.view(*lead, M, G)
    args = struct(ctype("pip_dist_args", dt), points=ptr(pts), polygons=ptr(poly), valid=ptr(ok), N=N, M=M, G=G, Q=Q,
                  fused=norm2_mode(dt), out=ptr(out))
    fn = variant("pip_dist", dt)
    parallel(lambda lo, hi: fn(args, lo, hi), N, min_rows=16)
    return out.view(*lead, M, G)
