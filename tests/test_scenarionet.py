"""The ScenarioNet reader on the shipped nuScenes pickles, its allow-list unpickler, and the map derivations."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely

from nutruck.scenario import mapgeom
from nutruck.scenario.io import detect, load_scenarios
from nutruck.scenario.scenarionet import (
    DRIVABLE_MARGIN_M,
    LICENCE,
    NUSCENES_REAR_AXLE_TO_CENTER,
    read_scenarionet,
    safe_load,
)
from nutruck.scenario.schema import DEFAULT_SPEED_LIMITS, DT, LaneType, ObjectType, ScenarioError, TrafficLightState

DATA = Path(__file__).resolve().parents[1] / "data" / "scenarionet_nuscenes"
FILES = sorted(DATA.glob("*.pkl"))

# scene -> (steps, non-ego tracks by type), counted from the files' own `tracks` (ego excluded)
EXPECTED = {
    "scene-0061": (191, {"BARRIER": 65, "BICYCLE": 6, "PEDESTRIAN": 60, "TRAFFIC_CONE": 71, "VEHICLE": 23}),
    "scene-0103": (196, {"BICYCLE": 7, "PEDESTRIAN": 46, "TRAFFIC_CONE": 8, "VEHICLE": 60}),
    "scene-0553": (201, {"BARRIER": 16, "BICYCLE": 1, "PEDESTRIAN": 12, "VEHICLE": 27}),
    "scene-0655": (201, {"PEDESTRIAN": 7, "TRAFFIC_CONE": 23, "VEHICLE": 110}),
    "scene-0757": (201, {"BICYCLE": 1, "PEDESTRIAN": 2, "TRAFFIC_CONE": 5, "VEHICLE": 21}),
    "scene-0796": (196, {"BARRIER": 1, "BICYCLE": 1, "PEDESTRIAN": 11, "VEHICLE": 38}),
    "scene-0916": (201, {"BICYCLE": 10, "PEDESTRIAN": 23, "VEHICLE": 61}),
    "scene-1077": (201, {"BARRIER": 13, "BICYCLE": 1, "VEHICLE": 58}),
}


@pytest.fixture(scope="module")
def scenes():
    return {s.metadata.scene_id: s for f in FILES for s in read_scenarionet(f)}


@pytest.fixture(scope="module")
def raw():
    return {f.name.split("_")[-1][:-4]: safe_load(f) for f in FILES}


def _moving_vehicle_points(s):
    tr = s.tracks
    speed = np.hypot(tr.vx, tr.vy)
    mean_speed = np.array([speed[i][tr.valid[i]].mean() for i in range(tr.num_tracks)])
    sel = (tr.types == ObjectType.VEHICLE) & (mean_speed > 1.0)
    return np.stack([tr.x[sel][tr.valid[sel]], tr.y[sel][tr.valid[sel]]], axis=1)


def _union(rings):
    return shapely.union_all([mapgeom.make_valid_polygon(r) for r in rings])


# ------------------------------------------------------------------------------------------- counts, time
def test_scene_counts_and_types(scenes):
    assert len(FILES) == 8 and set(scenes) == set(EXPECTED)
    for name, (steps, by_type) in EXPECTED.items():
        s = scenes[name]
        assert s.id == f"scenarionet:{name}" and s.metadata.source == "scenarionet"
        assert s.metadata.licence == LICENCE and s.metadata.ego_track_id == "ego"
        assert s.num_steps == steps
        counts = {ObjectType(t).name: int(n) for t, n in zip(*np.unique(s.tracks.types, return_counts=True))}
        assert counts == by_type
        assert "ego" not in s.tracks.ids


def test_source_types_kept(scenes):
    s = scenes["scene-0061"]
    kinds = set(s.tracks.source_types)
    assert {"vehicle.truck", "vehicle.bus.rigid", "movable_object.trafficcone", "human.pedestrian.adult"} <= kinds
    trucks = [i for i, k in enumerate(s.tracks.source_types) if k == "vehicle.truck"]
    assert trucks and all(s.tracks.types[i] == ObjectType.VEHICLE for i in trucks)


def test_uniform_time_and_window(scenes, raw):
    for name, s in scenes.items():
        ts = np.asarray(raw[name]["metadata"]["ts"])
        assert len(ts) == s.num_steps
        np.testing.assert_allclose(np.diff(ts), 0.1, atol=1e-9)
        assert np.all(np.diff(s.timestamps_us) == 100_000)
        assert (s.sim_start_index, s.sim_num_steps) == (20, 150)  # 2 s history fits in every 19-20 s scene


def test_headings_continuous(scenes):
    for s in scenes.values():
        tr = s.tracks
        both = tr.valid[:, 1:] & tr.valid[:, :-1]
        assert np.abs(np.diff(tr.heading, axis=1))[both].max() < 0.5  # a 2*pi wrap would be > 5
        assert np.abs(np.diff(s.ego.heading)).max() < 0.5


def test_heading_agrees_with_motion(scenes):
    """Yaw and the direction of travel (from positions) agree for vehicles above 3 m/s: the frames are right."""
    for s in scenes.values():
        tr = s.tracks
        fast = tr.valid & (np.hypot(tr.vx, tr.vy) > 3.0) & (tr.types[:, None] == ObjectType.VEHICLE)
        err = np.abs((np.arctan2(tr.vy, tr.vx) - tr.heading + np.pi) % (2 * np.pi) - np.pi)[fast]
        assert (err < np.deg2rad(30)).mean() >= 0.99, s.id
        e = s.ego
        fast = e.valid & (np.hypot(e.vx, e.vy) > 3.0)
        err = np.abs((np.arctan2(e.vy, e.vx) - e.heading + np.pi) % (2 * np.pi) - np.pi)[fast]
        if s.metadata.scene_id == "scene-0553":  # the ego stands still: never above 3 m/s
            assert len(err) == 0
        else:
            assert (err < np.deg2rad(10)).mean() >= 0.95, s.id


def test_invalid_steps_zero(scenes):
    tr = scenes["scene-0103"].tracks
    for f in ("x", "y", "heading", "length", "width", "vx", "vy"):
        assert np.all(getattr(tr, f)[~tr.valid] == 0.0)


# ------------------------------------------------------------------------------------------- ego
def test_ego_dims_and_box_centre(scenes, raw):
    s = scenes["scene-0796"]
    e = s.ego
    assert (e.length, e.width, e.height) == (4.08, 1.73, 1.56)  # the converter stores them swapped
    assert e.rear_axle_to_center == NUSCENES_REAR_AXLE_TO_CENTER
    st = raw["scene-0796"]["tracks"]["ego"]["state"]
    v = e.valid
    np.testing.assert_allclose(e.x[v] - st["position"][v, 0], NUSCENES_REAR_AXLE_TO_CENTER * np.cos(e.heading[v]), atol=1e-9)
    np.testing.assert_allclose(e.y[v] - st["position"][v, 1], NUSCENES_REAR_AXLE_TO_CENTER * np.sin(e.heading[v]), atol=1e-9)
    # velocities are central differences of the box centre
    i = 50
    np.testing.assert_allclose(e.vx[i], (e.x[i + 1] - e.x[i - 1]) / 0.2)


def test_goal_is_last_ego_pose(scenes):
    for s in scenes.values():
        last = np.flatnonzero(s.ego.valid)[-1]
        np.testing.assert_allclose(s.goal, [s.ego.x[last], s.ego.y[last], s.ego.heading[last]])


def test_ego_follows_route_lanes(scenes):
    for s in scenes.values():
        lanes = s.map.lanes
        assert s.route.derived and s.route.lane_ids
        route_area = _union([lanes[i].polygon for i in s.route.lane_ids])
        w = slice(s.sim_start_index, s.sim_start_index + s.sim_num_steps + 1)
        assert shapely.contains_xy(route_area, s.ego.x[w], s.ego.y[w]).mean() >= 0.95, s.id
        for a, b in zip(s.route.lane_ids[:-1], s.route.lane_ids[1:]):  # a connected chain of lanes
            la = lanes[a]
            assert b in la.successors + la.left_neighbors + la.right_neighbors, (s.id, a, b)
        assert len(s.route.roadblock_ids) <= len(s.route.lane_ids)


# ------------------------------------------------------------------------------------------- map
def test_moving_vehicles_on_the_map(scenes):
    shares, points = {}, 0
    inside_all = []
    for name, s in scenes.items():
        area = _union([l.polygon for l in s.map.lanes.values()] + [a.polygon for a in s.map.drivable_areas])
        pts = _moving_vehicle_points(s)
        inside = shapely.contains_xy(area, pts[:, 0], pts[:, 1])
        shares[name] = inside.mean()
        inside_all.append(inside)
        points += len(pts)
    assert points > 10_000
    assert np.concatenate(inside_all).mean() >= 0.95
    # scene-0655 holds one car that pulls off the mapped road (87.5% for that scene)
    assert min(shares.values()) >= 0.85 and sum(v >= 0.9 for v in shares.values()) >= 7


def test_speed_limits_are_marked_default(scenes):
    for s in scenes.values():
        assert s.metadata.extra["speed_limits"] == "default"
        for lane in s.map.lanes.values():
            assert lane.speed_limit_is_default and lane.speed_limit == DEFAULT_SPEED_LIMITS[LaneType.VEHICLE]


def test_lanes_and_connectors(scenes, raw):
    s = scenes["scene-0061"]
    feats = raw["scene-0061"]["map_features"]
    lane_feats = {k: v for k, v in feats.items() if v["type"].startswith("LANE")}
    assert set(s.map.lanes) == set(lane_feats)
    for k, lane in s.map.lanes.items():
        assert lane.is_connector == ("polygon" not in lane_feats[k])
        np.testing.assert_allclose(lane.centerline[[0, -1]], np.asarray(lane_feats[k]["polyline"])[[0, -1], :2])
        # boundaries are the centreline offset by half the width: mean of both is the centreline
        np.testing.assert_allclose(0.5 * (lane.left_boundary + lane.right_boundary), lane.centerline, atol=1e-9)
        width = np.linalg.norm(lane.left_boundary - lane.right_boundary, axis=1)
        assert 2.0 - 1e-9 <= width.min() and width.max() <= 6.0 + 1e-9


def test_derived_connectivity(scenes):
    for s in scenes.values():
        lanes = s.map.lanes
        linked = 0
        for lane in lanes.values():
            for nxt in lane.successors:
                assert np.linalg.norm(lanes[nxt].centerline[0] - lane.centerline[-1]) <= mapgeom.CONNECT_MAX_GAP_M
                assert lane.id in lanes[nxt].predecessors
                linked += 1
            for n in lane.left_neighbors:
                assert lane.id in lanes[n].right_neighbors
            assert not set(lane.left_neighbors) & set(lane.right_neighbors)
            for n in lane.left_neighbors + lane.right_neighbors:
                assert lanes[n].roadblock_id == lane.roadblock_id
        # the 500 m map crop leaves only the border lanes without a successor
        assert sum(bool(l.successors) for l in lanes.values()) >= 0.85 * len(lanes)
        assert linked > 0


def test_drivable_area_is_hole_free_and_covers_lanes(scenes):
    for s in scenes.values():
        assert s.metadata.extra["drivable_area"] == "boundary rings"
        drivable = _union([a.polygon for a in s.map.drivable_areas])
        assert all(shapely.Polygon(a.polygon).is_valid and not shapely.Polygon(a.polygon).interiors for a in s.map.drivable_areas)
        lanes = _union([l.polygon for l in s.map.lanes.values() if not l.is_connector])
        assert lanes.intersection(drivable).area >= 0.98 * lanes.area
        assert max(len(a.polygon) for a in s.map.drivable_areas) <= mapgeom.MAX_AREA_VERTICES
        # cropped to the lanes' extent plus the margin
        lx0, ly0, lx1, ly1 = _union([l.polygon for l in s.map.lanes.values()]).bounds
        dx0, dy0, dx1, dy1 = drivable.bounds
        assert dx0 >= lx0 - DRIVABLE_MARGIN_M - 1e-6 and dy0 >= ly0 - DRIVABLE_MARGIN_M - 1e-6
        assert dx1 <= lx1 + DRIVABLE_MARGIN_M + 1e-6 and dy1 <= ly1 + DRIVABLE_MARGIN_M + 1e-6


def test_load_through_io():
    assert detect(FILES[0]) == "scenarionet"
    assert [s.id for s in load_scenarios([FILES[4]])] == ["scenarionet:scene-0757"]


# ------------------------------------------------------------------------------------------- traffic lights
def test_traffic_lights_from_dynamic_map_states(tmp_path, raw):
    data = dict(raw["scene-0757"])
    lane_id = next(k for k, v in data["map_features"].items() if v["type"].startswith("LANE"))
    T = int(data["length"])
    seq = ["LANE_STATE_GO"] * 50 + ["LANE_STATE_CAUTION"] * 30 + ["LANE_STATE_STOP"] * (T - 81) + ["LANE_STATE_UNKNOWN"]
    data["dynamic_map_states"] = {"tl-1": {"type": "TRAFFIC_LIGHT", "lane": lane_id, "state": {"object_state": seq}}}
    f = tmp_path / "lights.pkl"
    f.write_bytes(pickle.dumps(data))
    s = read_scenarionet(f)[0]
    assert s.traffic_lights.lane_ids == [lane_id]
    col = s.traffic_lights.states[:, 0]
    assert (col[:50] == TrafficLightState.GREEN).all() and (col[50:80] == TrafficLightState.YELLOW).all()
    assert (col[80:-1] == TrafficLightState.RED).all() and col[-1] == TrafficLightState.UNKNOWN


# ------------------------------------------------------------------------------------------- bad input
class _Evil:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    f = tmp_path / "evil.pkl"
    f.write_bytes(pickle.dumps({"metadata": {}, "tracks": _Evil(marker)}))
    with pytest.raises(ScenarioError) as e:
        read_scenarionet(f)
    assert str(f) in str(e.value) and "system" in str(e.value) and "refused" in str(e.value)
    assert not marker.exists()


@pytest.mark.parametrize("payload", [pickle.dumps(eval), pickle.dumps(Path("x")), pickle.dumps(np.load)])
def test_other_globals_are_refused(tmp_path, payload):
    f = tmp_path / "g.pkl"
    f.write_bytes(payload)
    with pytest.raises(ScenarioError, match="refused to unpickle"):
        safe_load(f)


def test_numpy_and_containers_allowed(tmp_path):
    obj = {"a": np.arange(3.0), "b": [np.float64(1.5), np.int64(2)], "c": {1, 2}, "d": (np.zeros((2, 2), np.float32),)}
    for protocol in (2, pickle.HIGHEST_PROTOCOL):
        f = tmp_path / f"ok{protocol}.pkl"
        f.write_bytes(pickle.dumps(obj, protocol=protocol))
        back = safe_load(f)
        np.testing.assert_array_equal(back["a"], obj["a"])
        assert back["b"][0] == 1.5 and back["c"] == {1, 2} and back["d"][0].dtype == np.float32


def test_truncated_and_corrupt_files(tmp_path):
    good = FILES[-1].read_bytes()
    for name, content in (("truncated.pkl", good[: len(good) // 2]), ("garbage.pkl", b"\x00not a pickle at all"),
                          ("empty.pkl", b"")):
        f = tmp_path / name
        f.write_bytes(content)
        with pytest.raises(ScenarioError, match=name):
            read_scenarionet(f)


def test_wrong_structure(tmp_path, raw):
    f = tmp_path / "list.pkl"
    f.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ScenarioError, match="holds a dict"):
        read_scenarionet(f)
    data = {k: v for k, v in raw["scene-0757"].items() if k != "tracks"}
    f = tmp_path / "notracks.pkl"
    f.write_bytes(pickle.dumps(data))
    with pytest.raises(ScenarioError, match="notracks.pkl: missing 'tracks'"):
        read_scenarionet(f)
    data = dict(raw["scene-0757"])
    data["length"] = 150
    f = tmp_path / "badlen.pkl"
    f.write_bytes(pickle.dumps(data))
    with pytest.raises(ScenarioError, match="badlen.pkl: tracks.*201 steps, the scene 150"):
        read_scenarionet(f)


# ------------------------------------------------------------------------------------------- mapgeom
def test_polygons_without_holes_keeps_the_area():
    outer = shapely.box(0, 0, 10, 10)
    geom = outer.difference(shapely.box(2, 2, 4, 4)).difference(shapely.box(6, 5, 8, 9))
    rings = mapgeom.polygons_without_holes(geom)
    assert len(rings) >= 2
    pieces = [shapely.Polygon(r) for r in rings]
    assert all(p.is_valid and not p.interiors for p in pieces)
    assert sum(p.area for p in pieces) == pytest.approx(geom.area)
    assert shapely.union_all(pieces).symmetric_difference(geom).area < 1e-9
    assert not shapely.contains_xy(shapely.union_all(pieces), 3.0, 3.0)


def test_big_pieces_are_bisected():
    disc = shapely.Point(0, 0).buffer(100.0, quad_segs=256)  # 1024 vertices
    rings = mapgeom.polygons_without_holes(disc, max_vertices=100)
    assert len(rings) > 1 and max(len(r) for r in rings) <= 100
    assert sum(shapely.Polygon(r).area for r in rings) == pytest.approx(disc.area)


def test_even_odd_region_makes_holes():
    rings = [np.asarray(shapely.box(0, 0, 10, 10).exterior.coords), np.asarray(shapely.box(3, 3, 5, 5).exterior.coords)]
    area = sum(shapely.Polygon(r).area for r in mapgeom.even_odd_region(rings))
    assert area == pytest.approx(96.0)


def test_connectivity_and_neighbours_on_a_toy_road():
    x = np.linspace(0, 30, 31)
    lanes = {
        "a": np.stack([x, np.zeros_like(x)], 1),           # eastbound, right lane
        "b": np.stack([x, np.full_like(x, 3.5)], 1),       # eastbound, left lane
        "c": np.stack([x + 30, np.zeros_like(x)], 1),      # continues a
        "d": np.stack([x[::-1], np.full_like(x, 7.0)], 1),  # westbound: opposite, not a neighbour
        "e": np.stack([np.full_like(x, 30.0), -x], 1),     # starts where a ends but turns 90 degrees
    }
    succ, pred = mapgeom.connect_by_endpoints(lanes)
    assert succ["a"] == ("c",) and pred["c"] == ("a",) and succ["b"] == ()
    left, right = mapgeom.lateral_neighbors(lanes, {k: 3.5 for k in lanes})
    assert left["a"] == ("b",) and right["b"] == ("a",) and left["b"] == () and right["d"] == ()
    rb = mapgeom.roadblocks_from_adjacency(list(lanes), {k: left[k] + right[k] for k in lanes})
    assert rb["a"] == rb["b"] != rb["c"] and rb["d"] != rb["b"]
    off = mapgeom.offset_polyline(lanes["a"], 1.75)
    np.testing.assert_allclose(off[:, 1], 1.75)


def _waymo_like_scene(T: int = 91) -> dict:
    """A minimal non-nuScenes ScenarioNet dict: topology and speed limits given, no lane polygons."""
    x = np.linspace(0.0, 50.0, 51)
    lane = lambda y, x0, exits, entries, left, right: {  # noqa: E731
        "type": "LANE_SURFACE_STREET", "polyline": np.stack([x + x0, np.full_like(x, y), np.zeros_like(x)], 1),
        "speed_limit_mph": 25.0, "exit_lanes": exits, "entry_lanes": entries,
        "left_neighbor": [{"feature_id": l} for l in left], "right_neighbor": [{"feature_id": r} for r in right],
    }
    t = np.arange(T) * DT
    def track(y0, speed, kind):
        return {"type": kind, "state": {
            "position": np.stack([5 + speed * t, np.full(T, y0), np.zeros(T)], 1), "heading": np.zeros(T),
            "velocity": np.stack([np.full(T, speed), np.zeros(T)], 1), "valid": np.ones(T),
            "length": np.full((T, 1), 4.5), "width": np.full((T, 1), 1.9), "height": np.full((T, 1), 1.5)},
            "metadata": {"type": kind}}
    return {
        "id": "toy", "length": T,
        "metadata": {"dataset": "waymo", "sdc_id": "7", "sample_rate": 0.1, "scenario_id": "toy"},
        "tracks": {"7": track(0.0, 8.0, "VEHICLE"), "8": track(3.7, 6.0, "VEHICLE")},
        "map_features": {
            "1": lane(0.0, 0.0, ["2"], [], ["3"], []), "2": lane(0.0, 50.0, [], ["1"], [], []),
            "3": lane(3.7, 0.0, [], [], [], ["1"]),
            "9": {"type": "CROSSWALK", "polygon": np.array([[20.0, -2], [23, -2], [23, 6], [20, 6]])},
            "10": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.stack([x, np.full_like(x, -2.0)], 1)},
        },
        "dynamic_map_states": {},
    }


def test_other_datasets_use_their_topology_and_limits(tmp_path):
    f = tmp_path / "sd_waymo_toy.pkl"
    f.write_bytes(pickle.dumps(_waymo_like_scene()))
    s = read_scenarionet(f)[0]
    lanes = s.map.lanes
    assert lanes["1"].successors == ("2",) and lanes["2"].predecessors == ("1",)
    assert lanes["1"].left_neighbors == ("3",) and lanes["3"].right_neighbors == ("1",)
    assert lanes["1"].roadblock_id == lanes["3"].roadblock_id != lanes["2"].roadblock_id
    assert all(l.speed_limit == pytest.approx(25 * 0.44704) and not l.speed_limit_is_default for l in lanes.values())
    assert not any(l.is_connector for l in lanes.values())  # no lane has a polygon: none is a connector
    # lanes of the default 3.5 m width, 3.7 m apart: two pieces with a 0.2 m gap (only hairlines are closed)
    assert s.metadata.extra["drivable_area"] == "lane polygon union" and len(s.map.drivable_areas) == 2
    assert sum(shapely.Polygon(a.polygon).area for a in s.map.drivable_areas) == pytest.approx(150 * 3.5)
    assert [c.id for c in s.map.crosswalks] == ["9"]
    assert s.ego.rear_axle_to_center == 0.0 and s.ego.x[0] == 5.0 and s.tracks.ids == ["8"]
    assert s.route.lane_ids[0] == "1" and s.metadata.licence != LICENCE
