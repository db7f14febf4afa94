"""Schema validation and collate on hand-made scenarios."""

import numpy as np
import pytest
import torch

from nutruck.scenario.batch import collate
from nutruck.scenario.common import default_window, lane_polygon
from nutruck.scenario.schema import (
    EgoTrack, Lane, MapData, Metadata, ObjectType, Route, Scenario, ScenarioError, TrafficLights, Tracks, validate,
)


def straight_scenario(n_steps: int, n_tracks: int, x0: float = 1000.0) -> Scenario:
    t = np.arange(n_steps) * 0.1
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
