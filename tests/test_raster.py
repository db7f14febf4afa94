"""CaRL's bird's-eye-view raster (nutruck.features.raster): the pixels of a hand-made scene in every channel, the
orientation (a scene turned by 90 degrees gives the same image), and that batching does not mix rows.

The scene (local frame = map frame, the ego's box centre at the origin at the window's start, heading +x):
lane ``a`` (y from -1.9 to 1.7, centre y = -0.1) from x = -100 to 30, a connector ``c`` with a red light from 30 to 50,
lane ``d`` from 50 to 200 (all three the route), lane ``b`` beside them (y 1.7 to 5.3, centreline y = 3.4, no
speed limit in the map), a drivable area over the road, a car 30 m ahead, a pedestrian on the left, a traffic
cone behind on the right.  No coordinate lies on a pixel edge, so the expected pixels are exact.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from engine_scenarios import make_tracks

from nutruck.datatypes.interfaces import Observation
from nutruck.features.raster import (
    BACK_M,
    CHANNELS,
    FRONT_M,
    PIXELS_PER_METER,
    RASTER_SIZE,
    SIDE_M,
    BEVRenderer,
    speed_value,
)
from nutruck.scenario.batch import ScenarioBatch, collate
from nutruck.scenario.schema import (
    Area,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    StopLine,
    TrafficLights,
    TrafficLightState,
)

T = 40
START = 20
EGO_SPEED = 6.0
EGO_SIZE = (8.0, 2.6, 3.5)
CH = {name: i for i, name in enumerate(CHANNELS)}


def row_of(ahead: float) -> int:
    """The pixel row whose centre line lies ``ahead`` m in front of the ego (between pixel centres: the row holding it)."""
    return math.floor((FRONT_M - ahead) * PIXELS_PER_METER)


def col_of(left: float) -> int:
    return math.floor((SIDE_M - left) * PIXELS_PER_METER)


def _lane(lid: str, x0: float, x1: float, y: float, right: float, left: float, limit: float, default: bool = False,
          connector: bool = False, succ=(), pred=()) -> Lane:
    xs = np.linspace(x0, x1, 11)
    c = np.stack([xs, np.full_like(xs, y)], 1)
    lb = np.stack([xs, np.full_like(xs, left)], 1)
    rb = np.stack([xs, np.full_like(xs, right)], 1)
    return Lane(id=lid, centerline=c, left_boundary=lb, right_boundary=rb, polygon=np.concatenate([lb, rb[::-1]]),
                speed_limit=limit, speed_limit_is_default=default, is_connector=connector, successors=tuple(succ),
                predecessors=tuple(pred), roadblock_id=f"rb-{lid}")


def scene(sid: str = "raster", turn: bool = False, car_x: float = 30.0) -> Scenario:
    """The hand-made scene; ``turn``: everything rotated by +90 degrees about the origin ((x, y) -> (-y, x))."""
    lanes = {
        "a": _lane("a", -100.0, 30.0, -0.1, -1.9, 1.7, 15.0, succ=("c",)),
        "c": _lane("c", 30.0, 50.0, -0.1, -1.9, 1.7, 10.0, connector=True, succ=("d",), pred=("a",)),
        "d": _lane("d", 50.0, 200.0, -0.1, -1.9, 1.7, 15.0, pred=("c",)),
        "b": _lane("b", -100.0, 200.0, 3.4, 1.7, 5.3, 15.6464, default=True),
    }
    road = Area("road", np.array([[-100.0, -1.9], [200.0, -1.9], [200.0, 5.3], [-100.0, 5.3]]))
    t = (np.arange(T) - START) * 0.1
    ego = EgoTrack(x=EGO_SPEED * t, y=np.zeros(T), heading=np.zeros(T), vx=np.full(T, EGO_SPEED), vy=np.zeros(T),
                   valid=np.ones(T, bool), length=4.6, width=1.9, height=1.6, rear_axle_to_center=1.4)
    objects = [
        dict(x=car_x, y=-0.1, heading=0.0, vx=10.0, length=4.4, width=1.8, type=ObjectType.VEHICLE),
        dict(x=10.0, y=8.0, heading=0.0, vx=0.0, vy=1.0, length=0.6, width=0.6, type=ObjectType.PEDESTRIAN),
        dict(x=-10.1, y=-4.1, heading=0.0, length=0.4, width=0.4, type=ObjectType.TRAFFIC_CONE),
    ]
    tracks = make_tracks(T, objects)
    lights = TrafficLights(["c"], np.full((T, 1), TrafficLightState.RED, np.int8))
    stop = StopLine("stop-c", np.array([[28.0, -1.9], [30.0, -1.9], [30.0, 1.7], [28.0, 1.7]]), ("c",))  # before the red connector
    s = Scenario(id=sid, map=MapData(lanes=lanes, drivable_areas=[road], stop_lines=[stop], name="raster"), tracks=tracks, ego=ego,
                 traffic_lights=lights, route=Route(["a", "c", "d"], ["rb-a", "rb-c", "rb-d"], derived=False), goal=None,
                 start_time_us=0, sim_start_index=START, sim_num_steps=T - START - 1, metadata=Metadata(source="test", scene_id=sid))
    return _turned(s) if turn else s


def _turned(s: Scenario) -> Scenario:
    def pts(a: np.ndarray) -> np.ndarray:
        return np.stack([-a[:, 1], a[:, 0]], 1)

    lanes = {k: dataclasses.replace(v, centerline=pts(v.centerline), left_boundary=pts(v.left_boundary),
                                    right_boundary=pts(v.right_boundary), polygon=pts(v.polygon)) for k, v in s.map.lanes.items()}
    m = dataclasses.replace(s.map, lanes=lanes, drivable_areas=[Area(a.id, pts(a.polygon)) for a in s.map.drivable_areas],
                            stop_lines=[dataclasses.replace(st, polygon=pts(st.polygon)) for st in s.map.stop_lines])
    e = s.ego
    ego = dataclasses.replace(e, x=-e.y, y=e.x.copy(), heading=e.heading + math.pi / 2, vx=-e.vy, vy=e.vx.copy())
    tr = s.tracks
    tracks = dataclasses.replace(tr, x=np.where(tr.valid, -tr.y, 0.0), y=tr.x.copy(), heading=np.where(tr.valid, tr.heading + math.pi / 2, 0.0),
                                 vx=-tr.vy, vy=tr.vx.copy())
    return s.replace(map=m, ego=ego, tracks=tracks)


def observation(batch: ScenarioBatch, ego_size=EGO_SIZE) -> Observation:
    """The Observation at the window's first sample with the recorded ego as the simulated one (its pose, the size
    ``ego_size``) and the logged agents and lights."""
    B = batch.batch_size
    t = batch.sim_start
    b = torch.arange(B)
    K = 3
    f = batch.ego_xy.dtype
    hist = lambda x: x[b, t][:, None].expand(B, K, *x.shape[2:])  # noqa: E731
    agents = lambda x: x[b, :, t] if x.dim() == 3 else x[b, :, t]  # noqa: E731
    return Observation(
        step=0, time_s=torch.zeros(B, dtype=f), log_index=t, active=torch.ones(B, dtype=torch.bool),
        ego_xy=batch.ego_xy[b, t], ego_heading=batch.ego_heading[b, t], ego_vel=batch.ego_vel[b, t],
        ego_accel=torch.zeros(B, 2, dtype=f), ego_yaw_rate=torch.zeros(B, dtype=f),
        ego_size=torch.tensor(ego_size, dtype=f).expand(B, 3), rear_axle_to_center=torch.zeros(B, dtype=f),
        ego_history_xy=hist(batch.ego_xy), ego_history_heading=hist(batch.ego_heading), ego_history_vel=hist(batch.ego_vel),
        ego_history_valid=torch.ones(B, K, dtype=torch.bool), vehicle="det", vehicle_params=None,
        vehicle_state=torch.zeros(B, 6, dtype=f), control_prev=torch.zeros(B, 12, dtype=f),
        agent_xy=batch.agent_xy[b, :, t], agent_heading=agents(batch.agent_heading), agent_vel=batch.agent_vel[b, :, t],
        agent_size=batch.agent_size[b, :, t], agent_type=batch.agent_type, agent_valid=agents(batch.agent_valid),
        agent_history_xy=batch.agent_xy[b, :, t][:, :, None].expand(-1, -1, K, -1),
        agent_history_heading=agents(batch.agent_heading)[:, :, None].expand(-1, -1, K),
        agent_history_vel=batch.agent_vel[b, :, t][:, :, None].expand(-1, -1, K, -1),
        agent_history_valid=agents(batch.agent_valid)[:, :, None].expand(-1, -1, K),
        traffic_light=batch.lane_traffic_light[b, t], batch=batch,
        expert_xy=batch.ego_xy, expert_heading=batch.ego_heading, expert_vel=batch.ego_vel, expert_valid=batch.ego_valid,
    )


def render(scenarios: list[Scenario], rows=None, obs_batch: ScenarioBatch | None = None) -> torch.Tensor:
    batch = collate(scenarios, crop_radius=None)
    r = BEVRenderer()
    maps = r.prepare(batch)
    return r.render(observation(obs_batch or batch), maps, rows)


@pytest.fixture(scope="module")
def image() -> torch.Tensor:
    out = render([scene()])
    assert out.shape == (1, len(CHANNELS), RASTER_SIZE, RASTER_SIZE) and out.dtype == torch.uint8
    return out[0]


def test_the_area_and_the_ego_box(image):
    assert (FRONT_M + BACK_M) * PIXELS_PER_METER == 2 * SIDE_M * PIXELS_PER_METER == RASTER_SIZE
    ego = image[CH["ego"]]
    rows, cols = (ego > 0).nonzero(as_tuple=True)
    # 8.0 m x 2.6 m around the corner of pixels (155, 127) / (156, 128): rows 148-163, columns 125-130
    assert (rows.min().item(), rows.max().item(), cols.min().item(), cols.max().item()) == (148, 163, 125, 130)
    assert rows.numel() == 16 * 6
    assert (ego[ego > 0] == int(127.5 + 127.5 * EGO_SPEED / 30.0)).all()


def test_a_car_ahead_at_its_distance(image):
    cars = image[CH["vehicles"]]
    rows, cols = (cars > 0).nonzero(as_tuple=True)
    # 4.4 m x 1.8 m centred 30 m ahead and 0.1 m right: ahead 27.8..32.2 m -> rows 92-99, left -1.0..0.8 m -> columns 126-129
    assert (rows.min().item(), rows.max().item(), cols.min().item(), cols.max().item()) == (92, 99, 126, 129)
    assert rows.numel() == 8 * 4
    assert (cars[cars > 0] == 170).all()  # 10 m/s of 30


def test_pedestrians_and_static_objects(image):
    ped = image[CH["pedestrians_static"]]
    assert (ped[135:137, 111:113] == int(127.5 + 127.5 * 1.0 / 4.0)).all()  # 0.6 m pedestrian at 1 m/s: 2 x 2 pixels
    # the 0.4 m cone covers no pixel centre: the pixel under its centre, static value
    assert ped[row_of(-10.1), col_of(-4.1)] == 127
    assert (ped > 0).sum() == 5


def test_drivable_area_and_route_edges(image):
    r = row_of(10.2)
    drivable = image[CH["drivable_area"], r]
    # the road from y = 5.3 (left) to y = -1.9 (right): columns 117-131
    assert (drivable[117:132] == 255).all() and drivable[116] == 0 and drivable[132] == 0
    assert (drivable == 255).sum() == 15
    route = image[CH["route"], r]
    assert (route[125:132] == 255).all() and route[124] == 0 and route[132] == 0  # lane a only (y -1.9 .. 1.7)
    assert (image[CH["route"], row_of(40.2), 125:132] == 255).all()  # the connector is on the route


def test_lane_boundaries_only_on_lanes(image):
    b = image[CH["lane_boundaries"]]
    r = row_of(10.2)
    assert b[r].nonzero().flatten().tolist() == [col_of(5.3), col_of(1.7), col_of(-1.9)] == [117, 124, 131]
    # beside the connector (x 30..50) only lane b's boundaries: connectors have none
    assert b[row_of(40.2)].nonzero().flatten().tolist() == [117, 124]


def test_red_light_on_the_connector_and_speed_limits(image):
    light = image[CH["traffic_lights"]]
    col = col_of(-0.1)
    assert col == 128
    on = light[:, col].nonzero().flatten()
    assert on.min().item() == row_of(50.0) and on.max().item() == row_of(30.0)  # the connector from 30 to 50 m ahead
    assert (light[on, col] == 255).all() and (light > 0).sum() == on.numel()
    speed = image[CH["speed_limit"]]
    assert speed[row_of(10.2), col] == speed_value(torch.tensor(15.0), 30.0) == 191
    assert speed[row_of(40.2), col] == 170  # the connector's 10 m/s over the lanes'
    assert speed[row_of(60.2), col] == 191
    assert speed[row_of(10.2), col_of(3.4)] == 255  # lane b: no limit in the map
    assert (speed[row_of(10.2)] > 0).sum() == 2
    stop = image[CH["stop_lines"]]  # the stop polygon from 28 to 30 m ahead across lane a
    rows, cols = stop.nonzero(as_tuple=True)
    # the map layers are rasterised at 0.5 m, so the edges land within a pixel (0.5 m) of the polygon's
    assert abs(rows.min().item() - row_of(29.9)) <= 1 and abs(rows.max().item() - row_of(28.1)) <= 1
    assert abs(cols.min().item() - col_of(1.6)) <= 1 and abs(cols.max().item() - col_of(-1.8)) <= 1
    assert (stop[rows, cols] == 255).all() and stop.sum() == 255 * (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)


def test_heading_90_degrees_gives_the_same_image(image):
    turned = render([scene(turn=True)])[0]
    assert torch.equal(turned, image)


def test_rows_are_not_mixed():
    pool = [scene("near", car_x=30.0), scene("far", car_x=60.0)]
    alone = [render([s])[0] for s in pool]
    assert not torch.equal(alone[0], alone[1])
    batch = collate([pool[i] for i in (0, 1, 1, 0, 1)], crop_radius=None)  # observations of a pool of 2
    rows = torch.tensor([0, 1, 1, 0, 1])
    out = render(pool, rows=rows, obs_batch=batch)
    for i, p in enumerate(rows.tolist()):
        assert torch.equal(out[i], alone[p])
    same = render([scene()] * 4)
    assert all(torch.equal(same[i], same[0]) for i in range(4))


def test_chunking_and_out_buffer(monkeypatch):
    """The torch code of the static sampling (the C kernel off) in chunks of 1, 4 and all rows, into a given buffer."""
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    batch = collate([scene("near", car_x=30.0), scene("far", car_x=60.0)] * 3, crop_radius=None)
    obs = observation(batch)
    one = BEVRenderer(chunk_rows=1)
    maps = one.prepare(batch)
    ref = one.render(obs, maps)
    buf = torch.full_like(ref, 7)
    out = BEVRenderer(chunk_rows=4).render(obs, maps, out=buf)
    assert out.data_ptr() == buf.data_ptr() and torch.equal(out, ref)
    assert torch.equal(BEVRenderer(chunk_rows=None).render(obs, maps), ref)


def test_off_the_map_is_empty():
    batch = collate([scene()], crop_radius=None)
    obs = observation(batch)
    obs = dataclasses.replace(obs, ego_xy=obs.ego_xy + torch.tensor([0.0, 500.0]))
    r = BEVRenderer()
    out = r.render(obs, r.prepare(batch))[0]
    assert out[: CH["speed_limit"] + 1].sum() == 0 and out[CH["vehicles"]].sum() == 0
    assert (out[CH["ego"]] > 0).sum() == 16 * 6


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(image):
    batch = collate([scene()], crop_radius=None).to("cuda")
    r = BEVRenderer()
    out = r.render(observation(batch), r.prepare(batch))
    assert torch.equal(out[0].cpu(), image)


def test_the_c_sampling_equals_the_torch_code(monkeypatch, kernels):
    """The C static sampling (nutruck/features/raster_kernel.c) gives the torch code's pixels, at poses all over the
    map (headings of every quadrant, the ego off the map too)."""
    from nutruck import _kernels

    batch = collate([scene("near", car_x=30.0), scene("far", car_x=60.0, turn=True)], crop_radius=None)
    g = torch.Generator().manual_seed(0)
    rows = torch.arange(12) % 2
    obs = observation(collate([scene("near", car_x=30.0), scene("far", car_x=60.0, turn=True)] * 6, crop_radius=None))
    shift = torch.rand(12, 2, generator=g) * torch.tensor([200.0, 20.0]) - torch.tensor([50.0, 10.0])
    shift[-1] = torch.tensor([0.0, 300.0])
    obs = dataclasses.replace(obs, ego_xy=obs.ego_xy + shift, ego_heading=torch.rand(12, generator=g) * 2 * math.pi - math.pi)
    r = BEVRenderer()
    maps = r.prepare(batch)
    before = _kernels.taken()["raster_sample"]
    fast = r.render(obs, maps, rows)
    assert _kernels.taken()["raster_sample"] == before + 1
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    slow = r.render(obs, maps, rows)
    assert torch.equal(fast, slow)
    assert fast[:, CH["drivable_area"]].float().mean() > 5.0  # the poses see the road


def test_the_c_boxes_equal_the_torch_code(monkeypatch, kernels):
    """The C box filling (rk_boxes) paints the torch code's pixels: boxes of every size, heading and place, partly off
    the raster, overlapping, and smaller than a pixel."""
    from nutruck import _kernels
    from nutruck.features.raster import _fill_boxes

    g = torch.Generator().manual_seed(1)
    N, B = 600, 3
    kw = dict(batch=torch.randint(0, B, (N,), generator=g), channel=torch.randint(6, 9, (N,), generator=g),
              ahead=torch.rand(N, generator=g) * 160 - 70, left=torch.rand(N, generator=g) * 150 - 75,
              heading=torch.rand(N, generator=g) * 8 - 4, length=torch.rand(N, generator=g) ** 2 * 20,
              width=torch.rand(N, generator=g) * 3, value=torch.randint(1, 256, (N,), generator=g, dtype=torch.uint8))
    kw["heading"][:20] = torch.tensor([0.0, math.pi / 2, -math.pi / 2, math.pi] * 5)
    fast = torch.zeros(B * len(CHANNELS) * RASTER_SIZE**2, dtype=torch.uint8)
    before = _kernels.taken()["raster_boxes"]
    _fill_boxes(fast, **kw)
    assert _kernels.taken()["raster_boxes"] == before + 1
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    slow = torch.zeros_like(fast)
    _fill_boxes(slow, **kw)
    assert torch.equal(fast, slow) and (fast > 0).sum() > 10_000
