"""Schema validation and collate on hand-made scenarios."""

import numpy as np
import pytest
import torch

from nutruck.scenario.batch import collate
from nutruck.scenario.common import default_window, lane_polygon
from nutruck.scenario.schema import (
    DT,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    ScenarioError,
    Tracks,
    TrafficLights,
    validate,
)


def straight_scenario(n_steps: int, n_tracks: int, x0: float = 1000.0) -> Scenario:
    t = np.arange(n_steps) * DT
    ego = EgoTrack(x=x0 + 10 * t, y=np.full(n_steps, 5000.0), heading=np.zeros(n_steps), vx=np.full(n_steps, 10.0),
                   vy=np.zeros(n_steps), valid=np.ones(n_steps, bool), length=5.0, width=2.0, height=1.7, rear_axle_to_center=1.5)
    A = n_tracks
    z = np.zeros((A, n_steps))
    tracks = Tracks([f"t{i}" for i in range(A)], np.full(A, ObjectType.VEHICLE, np.int8), ["car"] * A,
                    x=z + x0 + 30 + np.arange(A)[:, None] * 10, y=z + 5000.0, heading=z.copy(), vx=z.copy(), vy=z.copy(),
                    length=z + 4.0, width=z + 2.0, height=z + 1.5, valid=np.ones((A, n_steps), bool))
    cl = np.array([[x0 - 10, 5000.0], [x0 + 300, 5000.0]])
    left, right = cl + [0, 1.75], cl - [0, 1.75]
    lane = Lane("L0", cl, left, right, lane_polygon(left, right), speed_limit=13.4, speed_limit_is_default=False, roadblock_id="R0")
    start, steps = default_window(n_steps)
    return validate(Scenario(id=f"test:{n_steps}", map=MapData({"L0": lane}), tracks=tracks, ego=ego,
                             traffic_lights=TrafficLights.empty(n_steps), route=Route(["L0"], ["R0"], derived=True),
                             goal=np.array([x0 + 100, 5000.0, 0.0]), start_time_us=0, sim_start_index=start,
                             sim_num_steps=steps, metadata=Metadata("test", "s")))


def test_default_window():
    assert default_window(201) == (20, 150)
    assert default_window(156) == (5, 150)
    assert default_window(50) == (0, 49)


def test_collate_pads_and_localises():
    a, b = straight_scenario(171, 2), straight_scenario(60, 0)
    batch = collate([a, b], dtype=torch.float32)
    assert batch.agent_xy.shape == (2, 2, 171, 2)
    assert batch.ego_valid[1, 60:].sum() == 0 and batch.ego_valid[1, :60].all()
    assert batch.agent_valid[1].sum() == 0
    # local frame: the ego starts at the origin at its first simulated step, in float32 without loss
    s0 = batch.sim_start[0]
    assert torch.allclose(batch.ego_xy[0, s0], torch.zeros(2))
    assert torch.allclose(batch.ego_xy[0, s0 + 10], torch.tensor([10.0, 0.0]), atol=1e-4)
    assert batch.origin[0, 0] == pytest.approx(1000.0 + 10 * 0.1 * int(s0))
    assert batch.lane_on_route[0, 0] and batch.lane_speed_limit[0, 0] == pytest.approx(13.4)
    assert torch.isnan(batch.goal).sum() == 0


def test_validate_rejects_bad_window():
    s = straight_scenario(40, 1)
    with pytest.raises(ScenarioError, match="window"):
        validate(s.replace(sim_num_steps=100))


def test_fit_polyline_keeps_corners_and_drops_collinear_points():
    from nutruck.scenario.batch import fit_polyline

    # an L of 201 points: 100 collinear points per leg, one corner
    leg = np.linspace(0.0, 50.0, 101)
    line = np.concatenate([np.stack([leg, 0 * leg], 1), np.stack([0 * leg[1:] + 50.0, leg[1:]], 1)])
    got = fit_polyline(line, 64)
    np.testing.assert_allclose(got, [[0, 0], [50, 0], [50, 50]], atol=1e-12)
    # a ring with a sharp notch: arc-length resampling to 8 points would cut the notch, the fit keeps it
    ring = np.array([[0, 0], [10, 0], [10, 10], [5.2, 10], [5, 2], [4.8, 10], [0, 10]], float)
    dense = np.concatenate([np.linspace(ring[i], ring[(i + 1) % len(ring)], 20, endpoint=False) for i in range(len(ring))])
    fitted = fit_polyline(dense, 8, ring=True)
    assert len(fitted) == 7 and np.abs(fitted - [5, 2]).sum(1).min() < 1e-12
    # over budget: the tolerance grows, the most significant vertices stay, the budget holds
    wiggle = np.stack([np.linspace(0, 100, 500), np.sin(np.linspace(0, 20, 500))], 1)
    assert len(fit_polyline(wiggle, 32)) <= 32
    np.testing.assert_allclose(fit_polyline(wiggle, 32)[[0, -1]], wiggle[[0, -1]])


def test_centrelines_keep_their_shape_to_a_micrometre():
    """The progress metrics measure along the centrelines: a gentle arc (radius 500 m, a vertex every 0.5 m, each
    0.06 mm off the chord of its neighbours) keeps every vertex; as a ring at the rings' 1 mm it would not."""
    from nutruck.scenario.batch import fit_polyline

    a = np.linspace(0.0, 0.2, 201)
    arc = 500.0 * np.stack([np.sin(a), 1.0 - np.cos(a)], 1)
    assert len(fit_polyline(arc, 256)) == 201
    assert len(fit_polyline(arc, 256, tolerance=1e-3)) < 100
    s = straight_scenario(171, 0)
    lane = s.map.lanes["L0"]
    s.map.lanes["L0"] = Lane(lane.id, arc, arc + [0, 1.75], arc - [0, 1.75], lane.polygon, speed_limit=lane.speed_limit,
                             speed_limit_is_default=False, roadblock_id="R0")
    b = collate([s], dtype=torch.float64, crop_radius=None, max_points=256)
    n = int(b.lane_point_valid[0, 0].sum())
    assert n == 201
    np.testing.assert_allclose(b.lane_centerline[0, 0, :n].numpy() + b.origin[0], arc, atol=1e-9)


def test_collate_carries_the_maps_lane_polygon():
    s = straight_scenario(171, 0)
    lane = s.map.lanes["L0"]
    # a lane polygon wider than its boundaries (as nuScenes' own polygons can be), densely sampled
    poly = np.array([[-20, -4], [400, -4], [400, 4], [-20, 4]], float) + [1000.0, 5000.0]
    dense = np.concatenate([np.linspace(poly[i], poly[(i + 1) % 4], 50, endpoint=False) for i in range(4)])
    s.map.lanes["L0"] = Lane(lane.id, lane.centerline, lane.left_boundary, lane.right_boundary, dense,
                             speed_limit=lane.speed_limit, speed_limit_is_default=False, roadblock_id="R0")
    b = collate([s], dtype=torch.float64, crop_radius=None)
    n = int(b.lane_polygon_valid[0, 0].sum())
    assert n == 4  # collinear vertices dropped, the four corners kept
    np.testing.assert_allclose(b.lane_polygon[0, 0, :n].numpy() + b.origin[0], poly, atol=1e-9)
    # the lane's bounding box covers its polygon (the metrics' map-view prefilter uses it)
    np.testing.assert_allclose(b.lane_bounds[0, 0].numpy() + np.tile(b.origin[0], 2), [980, 4996, 1400, 5004], atol=1e-9)
    assert b.lane_point_valid[0, 0].sum() == 2  # the straight centreline keeps its endpoints


def test_window_source_cuts_each_window_out_of_its_log():
    import torch
    from engine_scenarios import straight_scenario  # noqa: I001

    from nutruck.scenario.batch import WindowSource, collate
    from nutruck.scenario.schema import TrafficLightState

    a = straight_scenario("a", num_steps=80, objects=[{"x": 5.0 + torch.arange(80).numpy() * 0.5, "y": 3.5}])
    b = straight_scenario("b", speed=4.0, num_steps=50)
    pool = collate([a, b])
    src = WindowSource(pool, history=5, length=20)
    idx, start = torch.tensor([0, 1, 0]), torch.tensor([3, 40, 70])
    w = src.take(idx, start, torch.tensor([10, 9, 9]))
    assert w.sim_start.tolist() == [5, 5, 5] and w.sim_steps.tolist() == [10, 9, 9] and w.ego_xy.shape[1] == 20
    for r, (i, s0) in enumerate(zip(idx.tolist(), start.tolist())):
        for j in range(20):
            t = s0 - 5 + j
            inside = 0 <= t < int(pool.num_steps[i])
            assert bool(w.ego_valid[r, j]) == (inside and bool(pool.ego_valid[i, t]))
            assert bool(w.agent_valid[r, 0, j]) == (inside and bool(pool.agent_valid[i, 0, t]))
            if inside:
                assert torch.equal(w.ego_xy[r, j], pool.ego_xy[i, t]) and torch.equal(w.agent_xy[r, 0, j], pool.agent_xy[i, 0, t])
                assert torch.equal(w.lane_traffic_light[r, j], pool.lane_traffic_light[i, t])
            else:
                assert (w.ego_xy[r, j] == 0).all() and (w.lane_traffic_light[r, j] == int(TrafficLightState.UNKNOWN)).all()
    assert w.lane_centerline.shape[1:] == pool.lane_centerline.shape[1:] and w.ids == ["a", "b", "a"]
