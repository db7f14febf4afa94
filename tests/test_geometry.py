"""Batched geometry against shapely on random shapes."""

import math

import numpy as np
import shapely
import torch

from nutruck.geometry import box_corners, boxes_overlap, lane_polygons, points_in_polygons, project_on_polylines, wrap_angle


def test_wrap_angle():
    a = torch.tensor([0.0, math.pi + 0.1, -math.pi - 0.1, 7.0])
    w = wrap_angle(a)
    assert torch.all(w >= -math.pi) and torch.all(w < math.pi)
    assert torch.allclose(torch.cos(w), torch.cos(a), atol=1e-6)


def test_boxes_overlap_matches_shapely():
    rng = np.random.default_rng(0)
    n = 400
    c = torch.tensor(rng.uniform(-6, 6, (n, 2, 2)))
    h = torch.tensor(rng.uniform(-math.pi, math.pi, (n, 2)))
    L = torch.tensor(rng.uniform(1, 8, (n, 2)))
    W = torch.tensor(rng.uniform(0.5, 3, (n, 2)))
    corners = box_corners(c, h, L, W)  # (n, 2, 4, 2)
    got = boxes_overlap(corners[:, 0], corners[:, 1]).numpy()
    want = np.array([shapely.Polygon(corners[i, 0].numpy()).intersects(shapely.Polygon(corners[i, 1].numpy())) for i in range(n)])
    assert (got == want).all()
    assert 0.1 < want.mean() < 0.9  # both outcomes exercised


def test_box_corner_order_is_fl_rl_rr_fr():
    c = box_corners(torch.zeros(2), torch.tensor(0.0), torch.tensor(4.0), torch.tensor(2.0))
    assert torch.allclose(c, torch.tensor([[2.0, 1.0], [-2.0, 1.0], [-2.0, -1.0], [2.0, -1.0]]))


def test_points_in_padded_polygons_matches_shapely():
    rng = np.random.default_rng(1)
    polys = []
    for k in (5, 7, 9):
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        r = rng.uniform(2, 5, k)
        polys.append(np.stack([r * np.cos(ang), r * np.sin(ang)], 1))
    Q = max(len(p) for p in polys)
    pad = np.zeros((3, Q, 2))
    valid = np.zeros((3, Q), bool)
    for i, p in enumerate(polys):
        pad[i, : len(p)] = p
        valid[i, : len(p)] = True
    pts = rng.uniform(-5, 5, (300, 2))
    got = points_in_polygons(torch.tensor(pts), torch.tensor(pad), torch.tensor(valid)).numpy()
    want = np.array([[shapely.Polygon(p).contains(shapely.Point(q)) for p in polys] for q in pts])
    assert (got == want).mean() > 0.995  # boundary points may differ


def test_project_on_polylines():
    line = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 0.0]]])
    valid = torch.tensor([[True, True, True, False]])
    out = project_on_polylines(torch.tensor([[5.0, 1.0], [11.0, 5.0], [-3.0, 0.0]]), line, valid)
    assert torch.allclose(out["arc"][:, 0], torch.tensor([5.0, 15.0, 0.0]))
    assert torch.allclose(out["distance"][:, 0], torch.tensor([1.0, 1.0, 3.0]))
    assert out["lateral"][0, 0] > 0 and out["lateral"][1, 0] < 0
    assert torch.allclose(out["length"], torch.tensor([20.0]))


def test_lane_polygons_contain_centre():
    left = torch.tensor([[[0.0, 1.0], [10.0, 1.0], [20.0, 2.0], [0.0, 0.0]]])
    right = torch.tensor([[[0.0, -1.0], [10.0, -1.0], [20.0, 0.0], [0.0, 0.0]]])
    valid = torch.tensor([[True, True, True, False]])
    poly, pv = lane_polygons(left, right, valid)
    assert pv.sum() == 6
    inside = points_in_polygons(torch.tensor([[5.0, 0.0], [15.0, 0.5], [5.0, 1.5]]), poly, pv)[:, 0]
    assert inside.tolist() == [True, True, False]
