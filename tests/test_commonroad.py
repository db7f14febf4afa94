"""The CommonRoad reader on the shipped XML files (2018b and 2020a), and its bad-input errors."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import shapely

from nutruck.scenario import mapgeom
from nutruck.scenario.commonroad import LICENCE, expand_cycle, read_commonroad
from nutruck.scenario.io import detect, load_scenarios
from nutruck.scenario.schema import DEFAULT_SPEED_LIMITS, DT, LaneType, ObjectType, ScenarioError, TrafficLightState
from nutruck.scenario.synthetic_expert import IDM, PULL_AWAY_SPEED

DATA = Path(__file__).resolve().parents[1] / "data" / "commonroad"
FILES = sorted(DATA.glob("*.xml"))

# benchmark id -> (version, source time step, steps at 0.1 s, vehicles)
EXPECTED = {
    "DEU_A9-3_1_T-1": ("2018b", 0.2, 61, 9),
    "USA_Lanker-1_1_T-1": ("2018b", 0.1, 41, 24),
    "USA_Peach-4_8_T-1": ("2020a", 0.1, 61, 9),
    "USA_US101-4_1_T-1": ("2020a", 0.1, 101, 22),
}


@pytest.fixture(scope="module")
def scenes():
    return {s.metadata.scene_id: s for f in FILES for s in read_commonroad(f)}


def _xml(name: str) -> ET.Element:
    return ET.parse(DATA / f"{name}.xml").getroot()


def _union(rings):
    return shapely.union_all([mapgeom.make_valid_polygon(r) for r in rings])


# ------------------------------------------------------------------------------------------- counts, time
def test_scene_counts(scenes):
    assert set(scenes) == set(EXPECTED)
    for name, (version, dt, steps, vehicles) in EXPECTED.items():
        s = scenes[name]
        assert _xml(name).get("commonRoadVersion") == version == s.metadata.extra["commonroad_version"]
        assert s.metadata.extra["source_time_step_s"] == dt
        assert s.id == f"commonroad:{name}" and s.metadata.source == "commonroad" and s.metadata.licence == LICENCE
        assert s.num_steps == steps
        assert s.tracks.num_tracks == vehicles and np.all(s.tracks.types == ObjectType.VEHICLE)
        assert set(s.tracks.source_types) == {"car"}
        assert np.all(np.diff(s.timestamps_us) == 100_000)
        assert s.sim_start_index == 0 and s.sim_num_steps == steps - 1  # short scenes: no history, whole span


def test_tracks_match_the_file_at_0_1s(scenes):
    s = scenes["USA_Lanker-1_1_T-1"]
    ob = next(o for o in _xml("USA_Lanker-1_1_T-1").findall("obstacle") if o.get("id") == "1213")
    i = s.tracks.ids.index("1213")
    st = ob.find("trajectory").findall("state")[4]  # time step 5
    t = int(st.find("time").findtext("exact"))
    assert t == 5 and s.tracks.valid[i, t]
    assert s.tracks.x[i, t] == pytest.approx(float(st.find("position/point/x").text))
    assert s.tracks.y[i, t] == pytest.approx(float(st.find("position/point/y").text))
    v, h = float(st.find("velocity/exact").text), float(st.find("orientation/exact").text)
    assert s.tracks.vx[i, t] == pytest.approx(v * np.cos(h)) and s.tracks.vy[i, t] == pytest.approx(v * np.sin(h))
    assert s.tracks.length[i, t] == pytest.approx(3.1699) and s.tracks.width[i, t] == pytest.approx(2.0726)


def test_deu_a9_resampled_from_0_2s(scenes):
    """Source step k (0.2 s) lands on grid step 2k; odd steps are the midpoints (linear interpolation)."""
    s = scenes["DEU_A9-3_1_T-1"]
    ob = next(o for o in _xml("DEU_A9-3_1_T-1").findall("obstacle") if o.get("id") == "3536")
    i = s.tracks.ids.index("3536")
    centres = {int(st.find("time/exact").text): (float(st.find("position/rectangle/center/x").text),
                                                 float(st.find("position/rectangle/center/y").text))
               for st in [ob.find("initialState")] + ob.find("trajectory").findall("state")}
    for k in (0, 1, 7):
        assert (s.tracks.x[i, 2 * k], s.tracks.y[i, 2 * k]) == pytest.approx(centres[k])
        mid = 0.5 * (np.array(centres[k]) + np.array(centres[k + 1]))
        assert (s.tracks.x[i, 2 * k + 1], s.tracks.y[i, 2 * k + 1]) == pytest.approx(tuple(mid))
    last = max(centres)
    assert s.tracks.valid[i, : 2 * last + 1].all() and s.num_steps == 2 * 30 + 1
    # interval-valued orientation -> its midpoint
    o0 = ob.find("initialState/orientation")
    assert s.tracks.heading[i, 0] == pytest.approx(0.5 * (float(o0.findtext("intervalStart")) + float(o0.findtext("intervalEnd"))))


def test_headings_continuous(scenes):
    for s in scenes.values():
        tr = s.tracks
        both = tr.valid[:, 1:] & tr.valid[:, :-1]
        assert np.abs(np.diff(tr.heading, axis=1))[both].max() < 0.7  # NGSIM yaw noise; a wrap would be > 5
        assert np.abs(np.diff(s.ego.heading)).max() < 0.2


# ------------------------------------------------------------------------------------------- map
def test_speed_limits_from_signs(scenes):
    def limits(name):
        return {(round(l.speed_limit, 2), l.speed_limit_is_default) for l in scenes[name].map.lanes.values()}

    assert limits("USA_Lanker-1_1_T-1") == {(13.41, False), (11.18, False)}  # 2018b <speedLimit>
    assert limits("USA_Peach-4_8_T-1") == {(15.65, False), (11.18, False)}  # 2020a R2-1 signs
    assert limits("DEU_A9-3_1_T-1") == {(27.78, False)}
    assert limits("USA_US101-4_1_T-1") == {(round(DEFAULT_SPEED_LIMITS[LaneType.VEHICLE], 2), True)}  # no sign
    # a lanelet's limit is its own sign's value
    root = _xml("USA_Peach-4_8_T-1")
    signs = {t.get("id"): float(t.find("trafficSignElement/additionalValue").text) for t in root.findall("trafficSign")}
    for el in root.findall("lanelet"):
        ref = el.find("trafficSignRef").get("ref")
        assert scenes["USA_Peach-4_8_T-1"].map.lanes[el.get("id")].speed_limit == signs[ref]


def test_lanelet_topology(scenes):
    root = _xml("USA_Lanker-1_1_T-1")
    lanes = scenes["USA_Lanker-1_1_T-1"].map.lanes
    assert len(lanes) == len(root.findall("lanelet")) == 91
    el = next(e for e in root.findall("lanelet") if e.get("id") == "3419")
    lane = lanes["3419"]
    assert lane.successors == ("3432",)
    assert lane.right_neighbors == ("3422",) and "3419" in lanes["3422"].left_neighbors
    assert "3464" not in lane.left_neighbors  # adjacentLeft with drivingDir="opposite" is no neighbour
    assert lanes["3422"].roadblock_id == lane.roadblock_id != lanes["3464"].roadblock_id
    np.testing.assert_allclose(lane.left_boundary[0], [float(el.find("leftBound/point/x").text), float(el.find("leftBound/point/y").text)])
    np.testing.assert_allclose(lane.centerline[0], 0.5 * (lane.left_boundary[0] + lane.right_boundary[0]))
    for l in lanes.values():
        for s in l.successors:
            assert l.id in lanes[s].predecessors
        for n in l.left_neighbors:
            assert l.id in lanes[n].right_neighbors


def test_intersections_and_stop_lines(scenes):
    m = scenes["USA_Peach-4_8_T-1"].map
    root = _xml("USA_Peach-4_8_T-1")
    members = {e.get("ref") for tag in ("successorsRight", "successorsStraight", "successorsLeft") for e in root.iter(tag)}
    assert members and all(m.lanes[i].is_connector and m.lanes[i].is_intersection for i in members)
    assert not any(l.is_connector for l in m.lanes.values() if l.id not in members)
    assert m.intersections and len(m.stop_lines) == 13
    sl = next(s for s in m.stop_lines if s.id == "stop-43343")
    assert sl.kind == "traffic_light" and sl.lane_ids == ("43594", "43640")


def test_moving_vehicles_on_the_lanelets(scenes):
    for s in scenes.values():
        area = _union([a.polygon for a in s.map.drivable_areas])
        tr = s.tracks
        speed = np.hypot(tr.vx, tr.vy)
        moving = np.array([speed[i][tr.valid[i]].mean() > 1.0 for i in range(tr.num_tracks)])
        pts = np.stack([tr.x[moving][tr.valid[moving]], tr.y[moving][tr.valid[moving]]], 1)
        assert len(pts) > 100
        assert shapely.contains_xy(area, pts[:, 0], pts[:, 1]).mean() >= 0.9, s.id
        lanes = _union([l.polygon for l in s.map.lanes.values()])
        assert abs(area.area - lanes.area) < 0.01 * lanes.area  # the drivable area is the lanelet union


# ------------------------------------------------------------------------------------------- lights
def test_expand_cycle():
    d, st = np.array([400, 30, 570]), np.array([0, 1, 2])
    steps = np.array([0, 399, 400, 429, 430, 999, 1000, 1400])
    np.testing.assert_array_equal(expand_cycle(d, st, 0, steps), [0, 0, 1, 1, 2, 2, 0, 1])
    # with an offset the cycle starts there and also runs backwards before it
    np.testing.assert_array_equal(expand_cycle(d, st, 590, np.array([590, 989, 990, 1019, 1020, 0, 19, 20])),
                                  [0, 0, 1, 1, 2, 1, 1, 2])


def test_peachtree_light_cycles(scenes):
    s = scenes["USA_Peach-4_8_T-1"]
    tl = s.traffic_lights
    root = _xml("USA_Peach-4_8_T-1")
    # the lights go to the lanes they let in: the successors of the lanelets that reference them
    referencing = {e.get("id"): e.find("trafficLightRef").get("ref") for e in root.findall("lanelet") if e.find("trafficLightRef") is not None}
    controlled = {succ: light for lid, light in referencing.items() for succ in s.map.lanes[lid].successors}
    assert set(tl.lane_ids) == set(controlled) and tl.states.shape == (61, 16)
    assert all(s.map.lanes[i].is_connector for i in tl.lane_ids)
    col = dict(zip(tl.lane_ids, tl.states.T))
    # light 43920: green 400, yellow 30, red 570 from offset 590 -> phase 410 at step 0: yellow until step 19
    assert [i for i in tl.lane_ids if controlled[i] == "43920"] == ["43590", "43592", "43594", "43640"]
    for lid in ("43590", "43592", "43594", "43640"):
        assert (col[lid][:20] == TrafficLightState.YELLOW).all() and (col[lid][20:] == TrafficLightState.RED).all()
    # light 43919: offset 1090 -> phase 910 at step 0: red throughout
    for lid in (i for i in tl.lane_ids if controlled[i] == "43919"):
        assert (col[lid] == TrafficLightState.RED).all()
    assert scenes["USA_US101-4_1_T-1"].traffic_lights.lane_ids == []


def test_light_direction_limits_the_controlled_turns(tmp_path):
    root = _xml("USA_Peach-4_8_T-1")
    light = next(t for t in root.findall("trafficLight") if t.get("id") == "43918")
    light.find("direction").text = "right"  # incoming 43923: right turn 43646, straight 43836/43838, left 43834
    f = tmp_path / "right.xml"
    ET.ElementTree(root).write(f)
    tl = read_commonroad(f)[0].traffic_lights
    base = [i for i in read_commonroad(DATA / "USA_Peach-4_8_T-1.xml")[0].traffic_lights.lane_ids]
    assert {"43834", "43836", "43646", "43838"} <= set(base)
    assert "43646" in tl.lane_ids and not {"43834", "43836", "43838"} & set(tl.lane_ids)


# ------------------------------------------------------------------------------------------- ego
def _box(x, y, h, length, width):
    c, s = np.cos(h), np.sin(h)
    corners = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2
    return shapely.Polygon(corners @ np.array([[c, s], [-s, c]]) + [x, y])


def test_ego_from_planning_problem(scenes):
    for name, s in scenes.items():
        init = _xml(name).find("planningProblem/initialState")
        e = s.ego
        assert (e.x[0], e.y[0]) == pytest.approx((float(init.find("position/point/x").text), float(init.find("position/point/y").text)))
        assert e.heading[0] == pytest.approx(float(init.find("orientation/exact").text))
        v0 = float(init.find("velocity/exact").text)
        speed = np.hypot(e.vx, e.vy)
        assert speed[0] == pytest.approx(v0)
        # the speed is the distance driven per step, with IDM's bounded acceleration
        np.testing.assert_allclose(speed[1:], np.hypot(np.diff(e.x), np.diff(e.y)) / DT, rtol=0.05, atol=0.05)
        acc = np.diff(speed) / DT
        assert acc.max() <= IDM["a_max"] + 1e-6 and acc.min() >= -IDM["b_max"] - 1e-6
        assert speed.max() <= max(v0, PULL_AWAY_SPEED) + 1e-6
        assert e.valid.all() and s.metadata.extra["expert"] == "synthetic-lane-following"
        assert s.metadata.extra["recorded_ego_steps"] == [0]
        area = _union([a.polygon for a in s.map.drivable_areas])
        assert shapely.contains_xy(area, e.x, e.y).all(), name
        route_area = _union([s.map.lanes[i].polygon for i in s.route.lane_ids])
        assert shapely.contains_xy(route_area.buffer(0.5), e.x, e.y).mean() >= 0.9, name
        for a, b in zip(s.route.lane_ids[:-1], s.route.lane_ids[1:]):
            assert b in s.map.lanes[a].successors


def test_synthetic_expert_keeps_clear_of_recorded_vehicles(scenes):
    for name, s in scenes.items():
        e, tr = s.ego, s.tracks
        for t in range(s.num_steps):
            ego = _box(e.x[t], e.y[t], e.heading[t], e.length, e.width)
            for i in np.flatnonzero(tr.valid[:, t]):
                assert not ego.intersects(_box(tr.x[i, t], tr.y[i, t], tr.heading[i, t], tr.length[i, t], tr.width[i, t])), (name, t, tr.ids[i])


def test_expert_speed_profiles(scenes):
    peach = scenes["USA_Peach-4_8_T-1"]  # starts at 0.012 m/s inside the intersection: pulls away
    assert np.hypot(peach.ego.vx, peach.ego.vy)[-1] > 2.0
    us101 = scenes["USA_US101-4_1_T-1"]  # congested motorway: slows behind the recorded lead vehicle
    assert np.hypot(us101.ego.vx, us101.ego.vy).min() < 0.8 * 5.331


def test_goals(scenes):
    lanker = scenes["USA_Lanker-1_1_T-1"]
    assert lanker.goal[:2] == pytest.approx((13.083, 26.9093))
    assert lanker.goal[2] == pytest.approx(0.5 * (1.0206 + 1.1951))
    assert lanker.metadata.extra["expert_reaches_goal"] is True
    peach = scenes["USA_Peach-4_8_T-1"]  # goal given as lanelets: the left turn is found
    assert peach.metadata.extra["goal"] == "goal-lanelet-43616-midpoint" and peach.route.lane_ids[-1] == "43616"
    assert peach.metadata.extra["expert_reaches_goal"] is True
    deu = scenes["DEU_A9-3_1_T-1"]  # goal only in time: the expert's end
    assert deu.metadata.extra["goal"] == "expert-end"
    assert deu.goal == pytest.approx([deu.ego.x[-1], deu.ego.y[-1], deu.ego.heading[-1]])


def test_load_through_io():
    assert detect(FILES[0]) == "commonroad"
    assert [s.id for s in load_scenarios([DATA])] == [f"commonroad:{n}" for n in sorted(EXPECTED)]


# ------------------------------------------------------------------------------------------- bad input
def _write(tmp_path: Path, name: str, text: str) -> Path:
    f = tmp_path / name
    f.write_text(text)
    return f


def test_truncated_and_corrupt(tmp_path):
    text = (DATA / "USA_Peach-4_8_T-1.xml").read_text()
    for name, content in (("truncated.xml", text[: len(text) // 3]), ("empty.xml", ""), ("junk.xml", "\x00\x01 not xml")):
        with pytest.raises(ScenarioError, match=f"{name}: not well-formed XML"):
            read_commonroad(_write(tmp_path, name, content))
    with pytest.raises(ScenarioError, match="other.xml: root element is <osm>"):
        read_commonroad(_write(tmp_path, "other.xml", "<osm version='0.6'/>"))


def test_unknown_version(tmp_path):
    text = (DATA / "USA_US101-4_1_T-1.xml").read_text().replace('commonRoadVersion="2020a"', 'commonRoadVersion="2030x"')
    with pytest.raises(ScenarioError, match=r"future.xml: unknown CommonRoad version '2030x'"):
        read_commonroad(_write(tmp_path, "future.xml", text))
    text = (DATA / "USA_US101-4_1_T-1.xml").read_text().replace('commonRoadVersion="2020a"', "")
    with pytest.raises(ScenarioError, match="noversion.xml: unknown CommonRoad version None"):
        read_commonroad(_write(tmp_path, "noversion.xml", text))


def _drop_planning_problem(root):
    root.remove(root.find("planningProblem"))


def _drop_left_bound(root):
    root.find("lanelet").remove(root.find("lanelet/leftBound"))


def _purple_light(root):
    root.find("trafficLight/cycle/cycleElement/color").text = "purple"


def _bad_number(root):
    root.find("obstacle/trajectory/state/position/point/x").text = "abc"


@pytest.mark.parametrize("scene, mutate, name, message", [
    ("USA_US101-4_1_T-1", _drop_planning_problem, "noproblem.xml", "no <planningProblem>"),
    ("USA_US101-4_1_T-1", _drop_left_bound, "nobound.xml", "missing lanelet 2 leftBound"),
    ("USA_Peach-4_8_T-1", _purple_light, "badlight.xml", "trafficLight 43918 has unknown colour 'purple'"),
    ("USA_Lanker-1_1_T-1", _bad_number, "badnum.xml", "obstacle 1213 position x is not a number"),
])
def test_missing_parts(tmp_path, scene, mutate, name, message):
    root = _xml(scene)
    mutate(root)
    f = tmp_path / name
    ET.ElementTree(root).write(f)
    with pytest.raises(ScenarioError, match=f"{name}: {message}"):
        read_commonroad(f)


def test_static_obstacle_and_circle_shape(tmp_path):
    root = _xml("USA_US101-4_1_T-1")
    root.append(ET.fromstring(
        "<staticObstacle id='9999'><type>parkedVehicle</type><shape><circle><radius>1.25</radius></circle></shape>"
        "<initialState><position><point><x>1.0</x><y>2.0</y></point></position>"
        "<orientation><exact>0.5</exact></orientation><time><exact>0</exact></time></initialState></staticObstacle>"))
    f = tmp_path / "static.xml"
    ET.ElementTree(root).write(f)
    s = read_commonroad(f)[0]
    i = s.tracks.ids.index("9999")
    assert s.tracks.num_tracks == 23 and s.tracks.source_types[i] == "parkedVehicle"
    assert s.tracks.types[i] == ObjectType.VEHICLE and s.tracks.valid[i].all()
    assert np.all(s.tracks.x[i] == 1.0) and np.all(s.tracks.y[i] == 2.0) and np.all(s.tracks.heading[i] == 0.5)
    assert np.all(s.tracks.length[i] == 2.5) and np.all(s.tracks.width[i] == 2.5) and np.all(s.tracks.vx[i] == 0.0)
