"""The C point/polygon kernels (:mod:`nutruck._pip_kernel`) against the torch code of :mod:`nutruck.geometry`:
bit-identical results on random and edge-case inputs (each comparison checks that the kernel took the call), and
the torch fallback where the kernels are unavailable or decline the inputs."""

import math

import pytest
import torch
from kernel_checks import fast, kernel_calls, torch_only, without_library

from nutruck import _kernels, _pip_kernel
from nutruck.geometry import points_in_polygons, points_in_polygons_sparse, points_polygon_boundary_distance, polygon_bounds

needs_c = pytest.mark.usefixtures("kernels")


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal bit for bit (NaN where the other is NaN, the same dtype and shape)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.is_floating_point():
        return torch.equal(a.isnan(), b.isnan()) and torch.equal(a.masked_fill(a.isnan(), 0), b.masked_fill(b.isnan(), 0))
    return torch.equal(a, b)


def check_pip(pts, poly, valid, **kw):
    got = fast(points_in_polygons_sparse, pts, poly, valid, kernels=("pip",), **kw)
    ref = torch_only(points_in_polygons_sparse, pts, poly, valid, **kw)
    assert same(got, ref)
    assert same(_pip_kernel.points_in_polygons_sparse(pts, poly, valid, kw.get("bounds"), kw.get("point_mask"), 64, 8), ref)
    return ref


def check_dist(pts, poly, valid):
    got = fast(points_polygon_boundary_distance, pts, poly, valid, kernels=("pip_dist",))
    ref = torch_only(points_polygon_boundary_distance, pts, poly, valid)
    assert same(got, ref)
    return ref


def star_rings(g, B, G, Q, dtype, concave=True):
    """Random rings ``(B, G, Q, 2)`` around random centres: star-shaped (concave) or regular (convex)."""
    if concave:
        ang = torch.sort(torch.rand(B, G, Q, generator=g, dtype=torch.float64) * 2 * math.pi, -1).values
        rad = 1 + 4 * torch.rand(B, G, Q, generator=g, dtype=torch.float64)
    else:
        ang = torch.arange(Q, dtype=torch.float64).expand(B, G, Q) * (2 * math.pi / Q)
        rad = 1 + 4 * torch.rand(B, G, 1, generator=g, dtype=torch.float64)
    centre = 20 * torch.rand(B, G, 1, 2, generator=g, dtype=torch.float64)
    return (centre + torch.stack([rad * ang.cos(), rad * ang.sin()], -1)).to(dtype)


def points_on_rings(poly, valid, g, per_edge=3):
    """Points ``(B, M, 2)`` exactly on the vertices (padding too) and, as rounded in the dtype, on the edges."""
    B, G, Q, _ = poly.shape
    n = valid.sum(-1, keepdim=True).clamp_min(1)
    idx = torch.arange(Q)
    nxt = torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx)).clamp_max(Q - 1)
    end = torch.gather(poly, -2, nxt.unsqueeze(-1).expand(B, G, Q, 2))
    t = torch.rand(B, G, Q, per_edge, 1, generator=g, dtype=torch.float64).to(poly.dtype)
    on_edges = poly[..., None, :] + t * (end - poly)[..., None, :]  # (B, G, Q, per_edge, 2)
    return torch.cat([poly[..., None, :], on_edges], -2).reshape(B, -1, 2)


@needs_c
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("concave", [True, False])
def test_pip_random_rings(dtype, concave):
    g = torch.Generator().manual_seed(3 + concave)
    B, G, Q, M = 4, 9, 45, 333  # Q not a multiple of the edge group, M not one of the run
    poly = star_rings(g, B, G, Q, dtype, concave)
    n = torch.randint(3, Q + 1, (B, G, 1), generator=g)
    n[0, 1] = 0  # empty rings
    n[3, 8] = 0
    n[2, 0] = Q  # a ring without padding
    valid = torch.arange(Q)[None, None] < n
    poly = torch.where(valid[..., None], poly, torch.full_like(poly, 7.0))  # padding inside the rings' area
    pts = (26 * torch.rand(B, M, 2, generator=g, dtype=torch.float64) - 3).to(dtype)
    ref = check_pip(pts, poly, valid)
    assert torch.equal(ref, points_in_polygons(pts, poly, valid))
    assert ref.any() and not ref.all() and not ref[0, :, 1].any()
    check_pip(pts, poly, valid, bounds=polygon_bounds(poly, valid))
    check_pip(pts, poly, valid, bounds=polygon_bounds(poly, valid).to(torch.float64 if dtype == torch.float32 else torch.float32))
    mask = torch.rand(B, M, generator=g) < 0.3
    check_pip(pts, poly, valid, point_mask=mask)
    mask[1] = False  # a row without any tested point
    check_pip(pts, poly, valid, point_mask=mask)


@needs_c
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pip_points_on_vertices_and_edges(dtype):
    g = torch.Generator().manual_seed(5)
    B, G, Q = 3, 6, 21
    poly = star_rings(g, B, G, Q, dtype)
    valid = torch.arange(Q)[None, None] < torch.randint(3, Q + 1, (B, G, 1), generator=g)
    pts = points_on_rings(poly, valid, g)
    check_pip(pts, poly, valid)
    check_pip(pts, poly, valid, bounds=polygon_bounds(poly, valid))


@needs_c
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pip_grid_polygons_horizontal_edges(dtype):
    """Axis-aligned rings on an integer grid (horizontal and vertical edges, L shapes, a repeated vertex, an
    edge with |dy| below 1e-12) and points on a half-integer grid: on vertices, on edges, on the boxes."""
    rings = [
        [(0, 0), (4, 0), (4, 3), (0, 3)],
        [(1, 1), (6, 1), (6, 2), (3, 2), (3, 5), (1, 5)],  # an L
        [(2, 0), (2, 0), (5, 0), (5, 4), (2, 4)],  # a repeated vertex: a zero-length edge
        [(0, 2), (7, 2 + 1e-13), (7, 3), (0, 3)],  # a slanted edge with a tiny dy (0 in float32)
        [(3, 3), (5, 1), (7, 3), (5, 5)],  # a diamond
        [(-1, -1), (8, -1), (8, 6), (-1, 6), (-1, 2), (4, 2), (4, 1), (-1, 1)],  # a C with a horizontal slot
    ]
    Q = 11
    poly = torch.zeros(1, len(rings), Q, 2, dtype=torch.float64)
    valid = torch.zeros(1, len(rings), Q, dtype=torch.bool)
    for i, r in enumerate(rings):
        poly[0, i, : len(r)] = torch.tensor(r, dtype=torch.float64)
        valid[0, i, : len(r)] = True
    poly = poly.to(dtype)
    xs = torch.arange(-3, 19, dtype=torch.float64) / 2
    pts = torch.cartesian_prod(xs, torch.arange(-3, 15, dtype=torch.float64) / 2)
    pts = torch.cat([pts, torch.stack([xs, torch.full_like(xs, 2 + 5e-14)], -1)]).to(dtype)[None]  # inside the tiny dy
    ref = check_pip(pts, poly, valid)
    assert ref.any() and not ref.all()
    check_pip(pts.expand(3, -1, -1), poly.expand(3, -1, -1, -1), valid.expand(3, -1, -1))  # broadcast rows


@needs_c
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pip_gaps_nan_and_empty_shapes(dtype):
    """Validity with gaps (not a prefix), NaN in points and padding, and empty dims."""
    g = torch.Generator().manual_seed(7)
    B, G, Q, M = 2, 5, 30, 150
    poly = star_rings(g, B, G, Q, dtype)
    valid = torch.rand(B, G, Q, generator=g) < 0.6
    pts = (26 * torch.rand(B, M, 2, generator=g, dtype=torch.float64) - 3).to(dtype)
    check_pip(pts, poly, valid)
    pts[0, 70, 0] = float("nan")  # kills its run's candidates in the torch code: the kernel does the same
    assert check_pip(pts, poly, valid)[0, 64:128].sum() == 0
    bad = poly.clone()
    bad[1, 2, valid[1, 2].nonzero()[0, 0], 0] = float("nan")  # NaN in valid vertices: no box, never inside
    bad[0, 3, valid[0, 3].nonzero()[1, 0], 1] = float("nan")
    assert points_in_polygons(pts, poly, valid)[1, :, 2].any() and points_in_polygons(pts, poly, valid)[0, :, 3].any()
    ref = check_pip(pts, bad, valid)
    assert not ref[1, :, 2].any() and not ref[0, :, 3].any()
    check_pip(pts, torch.where(valid[..., None], poly, torch.full_like(poly, float("nan"))), valid)  # NaN padding
    check_pip(pts[:, :0], poly, valid)  # no points
    check_pip(pts, poly[:, :0], valid[:, :0])  # no polygons


@needs_c
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_distance_random_and_on_edges(dtype):
    g = torch.Generator().manual_seed(11)
    N, G, Q, M = 5, 7, 23, 40
    poly = star_rings(g, N, G, Q, dtype)
    n = torch.randint(1, Q + 1, (N, G, 1), generator=g)  # single-vertex rings: degenerate edges
    n[1, 3] = 0
    valid = torch.arange(Q)[None, None] < n
    poly[2, 1, 1] = poly[2, 1, 0]  # a repeated vertex
    pts = (26 * torch.rand(N, M, 2, generator=g, dtype=torch.float64) - 3).to(dtype)
    d = check_dist(pts, poly, valid)
    assert torch.isinf(d[1, :, 3]).all() and torch.isfinite(d[0]).all()
    check_dist(points_on_rings(poly, valid, g)[:, :50], poly, valid)
    check_dist(pts[:, :1], poly, valid)  # one point per row, as the lane rule asks
    check_dist(pts[0, :3], poly[0], valid[0])  # no leading dims
    check_dist(pts[:1], poly, valid)  # points broadcast over the rows
    check_dist(pts[:, :0], poly, valid)
    check_dist(pts, poly[:, :0], valid[:, :0])
    gaps = torch.rand(N, G, Q, generator=g) < 0.5
    check_dist(pts, poly, gaps)
    check_dist(1e6 * pts, 1e6 * poly, valid)


def test_distance_under_autograd_uses_torch():
    g = torch.Generator().manual_seed(13)
    poly = star_rings(g, 2, 3, 9, torch.float64).requires_grad_()
    valid = torch.ones(2, 3, 9, dtype=torch.bool)
    pts = torch.rand(2, 4, 2, generator=g, dtype=torch.float64)
    with kernel_calls() as calls:
        d = points_polygon_boundary_distance(pts, poly, valid)
    assert not calls
    assert d.requires_grad
    d.sum().backward()
    assert poly.grad is not None
    with torch.no_grad():
        assert same(points_polygon_boundary_distance(pts, poly, valid), d.detach())


def test_fallback_without_library(monkeypatch):
    """Without the kernels (no compiler at install) or with ``NUTRUCK_NO_FASTPATH=1`` the torch code runs."""
    g = torch.Generator().manual_seed(17)
    poly = star_rings(g, 2, 4, 12, torch.float32)
    valid = torch.arange(12)[None, None] < torch.randint(3, 13, (2, 4, 1), generator=g)
    pts = 26 * torch.rand(2, 100, 2, generator=g) - 3
    want_in = points_in_polygons(pts, poly, valid)
    assert torch.equal(torch_only(points_in_polygons_sparse, pts, poly, valid), want_in)
    without_library(monkeypatch)
    assert _kernels.library() is None
    with kernel_calls() as calls:
        assert torch.equal(points_in_polygons_sparse(pts, poly, valid), want_in)
        assert points_polygon_boundary_distance(pts, poly, valid).shape == (2, 100, 4)
    assert not calls


def test_unsupported_inputs_use_torch():
    """Mixed dtypes, integer coordinates and empty rings are left to the torch code."""
    g = torch.Generator().manual_seed(19)
    poly = star_rings(g, 1, 2, 8, torch.float64)
    valid = torch.ones(1, 2, 8, dtype=torch.bool)
    pts = torch.rand(1, 5, 2, generator=g)
    with kernel_calls() as calls:
        assert torch.equal(points_in_polygons_sparse(pts, poly, valid), points_in_polygons(pts, poly, valid))
        points_polygon_boundary_distance(pts.long(), poly.long(), valid)
        points_in_polygons_sparse(pts.double(), poly[:, :, :0], valid[:, :, :0])
    assert not calls


@needs_c
@pytest.mark.parametrize("dtype, edge", [
    (torch.float32, (1.29873526096344, 7.222685813903809, 7.883491516113281, 1.1560906171798706, 1.1560909748077393)),
    (torch.float64, (2.3855508727123773, 4.313113622750913, 9.8453933990733, 0.7119912850647558, 0.7119912850647561)),
])
def test_pip_ray_end_on_box_edge(dtype, edge):
    """A point on the right side of a ring's box, next to the end of an edge whose rounded crossing lies right of
    the box: the edge group's x-reach skips that crossing in the torch code, and so must the kernel."""
    x0, y0, x1, y1, py = edge
    poly = torch.tensor([[[[x0, y0], [x1, y1], [0.0, 0.0]]]], dtype=dtype)
    valid = torch.ones(1, 1, 3, dtype=torch.bool)
    pts = torch.tensor([[[x1, py]]], dtype=dtype)
    dy = poly[0, 0, 1, 1] - poly[0, 0, 0, 1]
    crossing = (poly[0, 0, 1, 0] - poly[0, 0, 0, 0]) / dy * (pts[0, 0, 1] - poly[0, 0, 0, 1]) + poly[0, 0, 0, 0]
    assert crossing > pts[0, 0, 0]  # the case: the crossing test alone would count the edge
    assert not check_pip(pts, poly, valid).any()
