"""Plan-R1's features on a hand-made scene: a straight two-lane road along +x, the ego (the truck's box on the
recorded car's path) at 8 m/s and one car 20 m ahead at the same speed."""

import math

import numpy as np
import torch
from engine_scenarios import LANE_WIDTH, make_tracks, straight_scenario

from nutruck.features import planr1 as F
from nutruck.planning.planr1.encode import TRUCK_BOX, build_inputs
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import TRACK_ARRAYS, ObjectType, Tracks

SPEED = 8.0


def scene():
    s = straight_scenario(speed=SPEED, num_steps=121, objects=[dict(x=20.0 + SPEED * (np.arange(121) - 20) * 0.1, vx=SPEED)])
    lanes = s.map.lanes
    for k, lane in list(lanes.items()):
        i = k[1:]
        if k[0] == "a":
            lanes[k] = lane.__class__(**{**lane.__dict__, "left_neighbors": (f"b{i}",)})
        else:
            lanes[k] = lane.__class__(**{**lane.__dict__, "right_neighbors": (f"a{i}",)})
    return s


def vocab():
    t = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [SPEED * 0.5, 0.0, 0.0], [6.0, 0.0, 0.0]])
    return MotionVocabulary(torch.stack([t, t, t]))


def test_hand_made_scene():
    b = collate([scene()], crop_radius=None)
    inp, agents = build_inputs(b, b.sim_start.clone(), vocab())
    L, W, rb = TRUCK_BOX
    # the truck's box centre stands on the recorded rear axle (the engine's placement): the frame's origin, the
    # truck's rear axle, lies r = rb + the recorded rear-axle offset behind the recorded box centre
    r = rb + float(b.ego_rear_axle_to_center[0])
    # agents: the ego (rear axle at the centre), the car 20 m + r ahead of it
    assert inp.agent_valid[0].tolist() == [True, True]
    assert torch.allclose(inp.agent_box[0, 0], torch.tensor([L / 2 + rb, L / 2 - rb, W / 2, W / 2]))
    assert torch.allclose(inp.agent_box[0, 1], torch.tensor([2.25, 2.25, 1.0, 1.0]))
    assert inp.agent_identity[0].tolist() == [0, 1] and inp.agent_type[0].tolist() == [0, 0]
    # tokens: 4 m every 0.5 s, every interval of the 2 s history and the 8 s future
    assert inp.token.shape == (1, 2, 20)
    assert (inp.token[0] == 2).all() and inp.token_valid[0].all()
    t_end = torch.arange(1, 21) * 0.5 - 2.0  # end of each interval, s from now
    assert torch.allclose(inp.position[0, 0, :, 0], SPEED * t_end, atol=1e-4)
    assert torch.allclose(inp.position[0, 1, :, 0], 20.0 + r + SPEED * t_end, atol=1e-4)
    assert torch.allclose(inp.position[0, :, :, 1], torch.zeros(2, 20), atol=1e-5)
    assert torch.allclose(inp.heading[0], torch.zeros(2, 20))
    # polygons: the lanes the training query box reaches (ego from -18.5 to 61.5 m, car to 86.5 m, +- 20 m)
    lane = inp.polygon_valid[0] & (inp.polygon_type[0] == F.LANE)
    assert lane.sum() == 6  # a0-a2, b0-b2
    ids = [b.lane_ids[0][i] for i in range(len(b.lane_ids[0]))]
    pos = inp.polygon_position[0][lane]
    # every lane: 21 vertices -> 10 index-interpolated points -> 9 segments; position the 5th segment's start
    seg = 100.0 / 9
    expect = sorted((float(x0 + 4 * seg + r), y) for x0, y in [(-100, 0.0), (0, 0.0), (100, 0.0), (-100, LANE_WIDTH), (0, LANE_WIDTH), (100, LANE_WIDTH)])
    got = sorted((round(float(p[0]), 3), round(float(p[1]), 3)) for p in pos)
    assert np.allclose(got, expect, atol=1e-3)
    assert (inp.segment_valid[0][lane].sum(-1) == 9).all()
    assert torch.allclose(inp.segment_length[0][lane][inp.segment_valid[0][lane]], torch.tensor(seg), atol=1e-4)
    assert torch.allclose(inp.polygon_heading[0][lane], torch.zeros(6), atol=1e-6)
    assert inp.polygon_heading_valid[0][lane].all()
    assert torch.allclose(inp.polygon_speed_limit[0][lane], torch.tensor(15.0)) and inp.polygon_speed_limit_valid[0][lane].all()
    assert (inp.polygon_traffic_light[0][inp.polygon_valid[0]] == F.LIGHT_NONE).all()
    assert inp.polygon_on_route[0][lane].sum() >= 2  # the ego's lanes
    # the drivable area: one rectangle (4 corners) -> one segment
    da = inp.polygon_valid[0] & (inp.polygon_type[0] == F.DRIVABLE_SEGMENT)
    assert da.sum() == 1 and inp.segment_valid[0][da].sum() == 4
    # relations: which polygon is which lane
    where = {}
    for g in range(inp.num_polygons):
        if lane[g]:
            p = inp.polygon_position[0, g] - torch.tensor([r, 0.0])
            where[("a" if abs(float(p[1])) < 1 else "b") + str(int(round((float(p[0]) - 4 * seg + 100) / 100)))] = g
    assert set(where) == {"a0", "a1", "a2", "b0", "b1", "b2"}
    assert inp.polygon_left[0, where["b1"], where["a1"]] and not inp.polygon_left[0, where["a1"], where["b1"]]
    assert inp.polygon_right[0, where["a1"], where["b1"]]
    assert inp.polygon_incoming[0, where["a0"], where["a1"]] and inp.polygon_outgoing[0, where["a2"], where["a1"]]
    assert not inp.polygon_incoming[0, where["a2"], where["a1"]]
    assert inp.polygon_left[0].sum() == 3 and inp.polygon_incoming[0].sum() == 4 and inp.polygon_outgoing[0].sum() == 4
    assert ids  # the batch keeps its lane ids


def test_simulation_step_history_only_and_static_objects():
    s = scene()
    cone = make_tracks(s.num_steps, [dict(x=30.0, y=-1.0, length=0.5, width=0.5, type=ObjectType.TRAFFIC_CONE)])
    tr = s.tracks
    arrays = {k: np.concatenate([getattr(tr, k), getattr(cone, k)]) for k in TRACK_ARRAYS}
    s = s.replace(tracks=Tracks(ids=tr.ids + ["cone"], types=np.concatenate([tr.types, cone.types]), source_types=tr.source_types + ["cone"], **arrays))
    b = collate([s], crop_radius=None)
    inp, _ = build_inputs(b, b.sim_start.clone(), vocab(), future=0, max_agents=F.MAX_AGENTS_SIM, simulation=True)
    assert inp.token.shape[2] == 4 and inp.agent_valid[0].sum() == 2  # the cone is not an agent
    st = inp.polygon_valid[0] & (inp.polygon_type[0] == F.STATIC_OBJECT)
    assert st.sum() == 1
    r = TRUCK_BOX[2] + float(b.ego_rear_axle_to_center[0])
    corners = inp.segment_position[0][st][0][:4]
    assert inp.segment_valid[0][st][0].sum() == 4
    assert torch.allclose(corners, torch.tensor([[30.25 + r, -0.75], [29.75 + r, -0.75], [29.75 + r, -1.25], [30.25 + r, -1.25]]), atol=1e-4)
    # the mean of the closed ring's five points (the first corner twice)
    assert torch.allclose(inp.polygon_position[0][st][0], (corners.sum(0) + corners[0]) / 5, atol=1e-5)
    assert not inp.polygon_heading_valid[0][st].any()
    # the 120 m square reaches lanes the training box does not (x from -122.5 to 117.5: a0-a2 and b0-b2 again,
    # and the drivable rectangle)
    assert (inp.polygon_valid[0] & (inp.polygon_type[0] == F.LANE)).sum() == 6
    assert math.isclose(float(inp.segment_length[0][st][0].sum()), 2.0, abs_tol=1e-4)
