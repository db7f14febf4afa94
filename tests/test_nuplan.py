"""nuPlan writer and reader: round trips of the shipped real scenes, nuPlan's schema, nuPlan's own semantics
(the files without nuTruck's extra columns), short logs and corrupt inputs."""

from __future__ import annotations

import json
import shutil
import sqlite3
import warnings
from pathlib import Path

import numpy as np
import pytest

from nutruck.scenario import nuplan_format as nf
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.nuplan import read_nuplan
from nutruck.scenario.nuplan_writer import MAP_VERSION, log_name_for, write_nuplan
from nutruck.scenario.schema import CARPARK, DT, Area, ScenarioError

DATA = Path(__file__).resolve().parents[1] / "data"
PEACH = DATA / "commonroad" / "USA_Peach-4_8_T-1.xml"
POS_TOL = 1e-9
"""Documented precision of the round trip for poses and velocities (metres, radians, m/s)."""

# nuPlan's log schema, written out independently of the writer's own table of it
NUPLAN_DB_SCHEMA = {
    "log": "token BLOB, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER, logfile VARCHAR(64), "
           "location VARCHAR(64), map_version VARCHAR(64)",
    "lidar": "token BLOB, log_token BLOB, channel VARCHAR(64), model VARCHAR(64), translation BLOB, rotation BLOB",
    "lidar_pc": "token BLOB, next_token BLOB, prev_token BLOB, ego_pose_token BLOB, lidar_token BLOB, "
                "scene_token BLOB, filename VARCHAR(128), timestamp INTEGER",
    "ego_pose": "token BLOB, timestamp INTEGER, x FLOAT, y FLOAT, z FLOAT, qw FLOAT, qx FLOAT, qy FLOAT, qz FLOAT, "
                "vx FLOAT, vy FLOAT, vz FLOAT, acceleration_x FLOAT, acceleration_y FLOAT, acceleration_z FLOAT, "
                "angular_rate_x FLOAT, angular_rate_y FLOAT, angular_rate_z FLOAT, epsg INTEGER, log_token BLOB",
    "track": "token BLOB, category_token BLOB, width FLOAT, length FLOAT, height FLOAT",
    "category": "token BLOB, name VARCHAR(64), description TEXT",
    "lidar_box": "token BLOB, lidar_pc_token BLOB, track_token BLOB, next_token BLOB, prev_token BLOB, x FLOAT, "
                 "y FLOAT, z FLOAT, width FLOAT, length FLOAT, height FLOAT, vx FLOAT, vy FLOAT, vz FLOAT, yaw FLOAT, "
                 "confidence FLOAT",
    "scene": "token BLOB, log_token BLOB, name TEXT, goal_ego_pose_token BLOB, roadblock_ids TEXT",
    "scenario_tag": "token BLOB, lidar_pc_token BLOB, type TEXT, agent_track_token BLOB",
    "traffic_light_status": "token BLOB, lidar_pc_token BLOB, lane_connector_id INTEGER, status VARCHAR(8)",
}
NUPLAN_MAP_LAYERS = {
    "lanes_polygons": ["lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps", "left_boundary_fid", "right_boundary_fid"],
    "lane_connectors": ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps", "traffic_light_stop_line_fids"],
    "gen_lane_connectors_scaled_width_polygons": ["lane_connector_fid", "left_boundary_fid", "right_boundary_fid"],
    "baseline_paths": ["lane_fid", "lane_connector_fid"],
    "boundaries": ["boundary_type_fid"],
    "lane_groups_polygons": [],
    "lane_group_connectors": ["from_lane_group_fid", "to_lane_group_fid", "intersection_fid"],
    "intersections": ["intersection_type_fid"],
    "stop_polygons": ["stop_polygon_type_fid"],
    "crosswalks": [], "walkways": [], "carpark_areas": [], "road_segments": [], "generic_drivable_areas": [],
}


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def real():
    return load_scenarios([DATA])


@pytest.fixture(scope="module")
def written(real, tmp_path_factory):
    out = tmp_path_factory.mktemp("nuplan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        paths = write_nuplan(real, out)
    back = {s.id: read_nuplan(out / f"{log_name_for(s)}.db") for s in real}
    return out, paths, back


def _edge_case(s):
    """The Peach scene with what the real scenes lack: a track with a gap, an invalid ego sample, a lane without
    roadblock, two tags, no goal, a car park between two other drivable areas."""
    tr = s.tracks
    valid = tr.valid.copy()
    a = int(np.argmax(valid.sum(1)))
    valid[a, 12:15] = False
    arrs = {f: np.where(valid, getattr(tr, f), 0.0) for f in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    tracks = type(tr)(tr.ids, tr.types, tr.source_types, valid=valid, **arrs)
    ev = s.ego.valid.copy()
    ev[7] = False
    ego = type(s.ego)(**{**s.ego.__dict__, "valid": ev})
    for f in ("x", "y", "heading", "vx", "vy"):
        getattr(ego, f)[7] = 0.0
    route_lanes = set(s.route.lane_ids)
    lanes = dict(s.map.lanes)
    lone = next(k for k, l in lanes.items() if k not in route_lanes and not l.is_connector)
    lanes[lone] = type(lanes[lone])(**{**lanes[lone].__dict__, "roadblock_id": None})
    md = type(s.metadata)(**{**s.metadata.__dict__, "tags": ("starting_left_turn", "near_multiple_vehicles")})
    x0, y0 = s.ego.x[0], s.ego.y[0]
    park = Area("park", np.array([[x0 + 5, y0 + 5], [x0 + 25, y0 + 5], [x0 + 25, y0 + 20], [x0 + 5, y0 + 20]]), CARPARK)
    small = lambda k, d: Area(k, np.array([[x0 - d, y0 - d], [x0 - d + 3, y0 - d], [x0 - d + 3, y0 - d + 3]]))  # noqa: E731
    drivable = [small("before", 40.0), park, small("after", 60.0)] + list(s.map.drivable_areas)
    return s.replace(id=s.id + "@edge", tracks=tracks, ego=ego, goal=None, metadata=md,
                     map=type(s.map)(**{**s.map.__dict__, "lanes": lanes, "drivable_areas": drivable})), a, lone


# ---------------------------------------------------------------------------------------------- helpers


def _ring(p):
    p = np.asarray(p)
    return p[:-1] if len(p) > 1 and np.array_equal(p[0], p[-1]) else p


def _ang(a, b):
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def assert_round_trip(s, r):
    """read(write(s)) == s over the steps the reader returns: up to 2 s of history, the window and up to 8 s of the
    log after it."""
    h = min(s.sim_start_index, 20)
    a = s.sim_start_index - h
    b = min(s.num_steps, s.sim_start_index + s.sim_num_steps + 1 + 80)
    assert (r.sim_start_index, r.sim_num_steps, r.num_steps) == (h, s.sim_num_steps, b - a)
    assert r.start_time_us == s.start_time_us + a * int(DT * 1e6)
    # ego
    e, o = r.ego, s.ego
    assert np.array_equal(e.valid, o.valid[a:b])
    v = e.valid
    for f in ("x", "y", "vx", "vy"):
        np.testing.assert_allclose(getattr(e, f)[v], getattr(o, f)[a:b][v], atol=POS_TOL, err_msg=f"ego.{f}")
    assert _ang(e.heading[v], o.heading[a:b][v]).max() < POS_TOL
    assert np.all(np.abs(np.diff(e.heading[v])) < np.pi)  # unwrapped again
    assert (e.length, e.width, e.height, e.rear_axle_to_center) == (o.length, o.width, o.height, o.rear_axle_to_center)
    # tracks: those valid somewhere in the returned steps, in the original order
    keep = np.flatnonzero(s.tracks.valid[:, a:b].any(1))
    t = s.tracks.select(keep)
    assert r.tracks.ids == t.ids and r.tracks.source_types == t.source_types
    assert np.array_equal(r.tracks.types, t.types)
    assert np.array_equal(r.tracks.valid, t.valid[:, a:b])
    tv = r.tracks.valid
    for f in ("x", "y", "vx", "vy", "length", "width", "height"):
        np.testing.assert_allclose(getattr(r.tracks, f)[tv], getattr(t, f)[:, a:b][tv], atol=POS_TOL, err_msg=f"tracks.{f}")
    if tv.any():
        assert _ang(r.tracks.heading[tv], t.heading[:, a:b][tv]).max() < POS_TOL
    # traffic lights, route, goal
    assert r.traffic_lights.lane_ids == s.traffic_lights.lane_ids
    assert np.array_equal(r.traffic_lights.states, s.traffic_lights.states[a:b])
    assert (r.route.lane_ids, r.route.roadblock_ids, r.route.derived) == (s.route.lane_ids, s.route.roadblock_ids, s.route.derived)
    if s.goal is None:
        assert r.goal is None
    else:
        np.testing.assert_allclose(r.goal[:2], s.goal[:2], atol=POS_TOL)
        assert _ang(r.goal[2], s.goal[2]) < POS_TOL
    # map: bit-exact geometry, ids, graph, limits and their default flags
    assert list(r.map.lanes) == list(s.map.lanes)
    for k, lo in s.map.lanes.items():
        lr = r.map.lanes[k]
        for f in ("centerline", "left_boundary", "right_boundary"):
            assert np.array_equal(getattr(lr, f), getattr(lo, f)), (k, f)
        if len(lo.polygon) >= 3:
            assert np.array_equal(lr.polygon, _ring(lo.polygon)), k
        for f in ("speed_limit", "speed_limit_is_default", "lane_type", "is_connector", "is_intersection", "predecessors",
                  "successors", "left_neighbors", "right_neighbors", "roadblock_id"):
            assert getattr(lr, f) == getattr(lo, f), (k, f)
    for f in ("drivable_areas", "crosswalks", "intersections"):
        got, want = getattr(r.map, f), getattr(s.map, f)
        assert [(x.id, x.kind) for x in got] == [(x.id, x.kind) for x in want], f
        assert all(np.array_equal(x.polygon, _ring(y.polygon)) for x, y in zip(got, want)), f
    assert [(x.id, x.lane_ids, x.kind) for x in r.map.stop_lines] == [(x.id, x.lane_ids, x.kind) for x in s.map.stop_lines]
    assert all(np.array_equal(x.polygon, _ring(y.polygon)) for x, y in zip(r.map.stop_lines, s.map.stop_lines))
    assert r.map.name == s.map.name
    # metadata
    md, mo = r.metadata, s.metadata
    assert md.source == "nuplan" and md.extra["source_scenario_id"] == s.id and md.extra["source"] == mo.source
    assert (md.tags, md.city, md.licence, md.ego_track_id) == (mo.tags, mo.city, mo.licence, mo.ego_track_id)
    assert r.id == f"nuplan:{log_name_for(s)}:{md.extra['nuplan_token']}" and len(md.extra["nuplan_token"]) == 16


def _strip_nutruck(out: Path, s) -> Path:
    """Copy the written files without nuTruck's extra table and columns: what a real nuPlan file holds."""
    name = log_name_for(s)
    dst = out.parent / (out.name + "-plain")
    shutil.rmtree(dst, ignore_errors=True)
    (dst / "maps" / name).mkdir(parents=True)
    shutil.copy(out / f"{name}.db", dst / f"{name}.db")
    shutil.copytree(out / "maps" / name, dst / "maps" / name, dirs_exist_ok=True)
    (dst / "maps" / nf.MAPS_JSON).write_text(json.dumps({name: {"version": MAP_VERSION, "layers": {}}}))
    con = sqlite3.connect(dst / f"{name}.db")
    con.execute(f"DROP TABLE {nf.NUTRUCK_META_TABLE}")
    con.commit()
    con.close()
    con = sqlite3.connect(dst / "maps" / name / MAP_VERSION / "map.gpkg")
    for layer, cols in nf.NUTRUCK_LAYER_COLUMNS.items():
        for c, _ in cols:
            con.execute(f"ALTER TABLE {layer} DROP COLUMN {c}")
    con.execute("DELETE FROM meta WHERE key LIKE 'nutruck%'")
    con.commit()
    con.close()
    return dst / f"{name}.db"


# ---------------------------------------------------------------------------------------------- round trips


def test_round_trip_every_shipped_scene(real, written):
    _, _, back = written
    assert len(real) >= 16
    for s in real:
        assert len(back[s.id]) == 1, s.id
        assert_round_trip(s, back[s.id][0])


def test_nuscenes_scenes_fit_nuplan_whole(real, written):
    """The ~20 s nuScenes scenes carry nuPlan's 2 s of history and the full 15 s window."""
    out, _, back = written
    nus = [s for s in real if s.metadata.source == "scenarionet"]
    assert len(nus) == 8
    for s in nus:
        r = back[s.id][0]
        assert (r.sim_start_index, r.sim_num_steps) == (20, 150)
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        flags = json.loads(con.execute("SELECT value FROM nutruck_meta WHERE key = 'nuplan'").fetchone()[0])
        assert flags["complete"] and flags["history_s"] == 2.0 and flags["window_s"] == 15.0
        con.close()


def test_edge_cases_round_trip(tmp_path):
    s, gap_track, lone = _edge_case(load_scenarios([PEACH])[0])
    assert s.traffic_lights.lane_ids and s.map.stop_lines
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_nuplan([s], tmp_path)
    (r,) = read_nuplan(tmp_path / f"{log_name_for(s)}.db")
    assert_round_trip(s, r)
    assert not r.ego.valid[7] and not r.tracks.valid[list(r.tracks.ids).index(s.tracks.ids[gap_track]), 12:15].any()
    assert r.map.lanes[lone].roadblock_id is None
    assert [a.kind for a in r.map.drivable_areas[:3]] == ["", CARPARK, ""]
    assert collate([r], crop_radius=None).drivable_is_carpark[0, :3].tolist() == [False, True, False]
    (plain,) = read_nuplan(_strip_nutruck(tmp_path, s))  # a real nuPlan map: its carpark_areas layer
    assert [a.kind for a in plain.map.drivable_areas].count(CARPARK) == 1
    assert r.metadata.extra["nuplan_scenario_type"] == "starting_left_turn"  # nuPlan's MAX(type)
    con = sqlite3.connect(tmp_path / f"{log_name_for(s)}.db")
    assert con.execute("SELECT COUNT(*), COUNT(DISTINCT lidar_pc_token) FROM scenario_tag").fetchone() == (2, 1)
    assert con.execute("SELECT COUNT(*) FROM scene WHERE goal_ego_pose_token IS NOT NULL").fetchone() == (0,)


def test_load_scenarios_finds_written_logs(real, written):
    out, _, _ = written
    got = load_scenarios([out])
    assert sorted(g.metadata.extra["source_scenario_id"] for g in got) == sorted(s.id for s in real)


# ---------------------------------------------------------------------------------------------- nuPlan's schema


def test_log_follows_nuplan_schema(real, written):
    out, _, _ = written
    for s in real[::3]:
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        for table, spec in NUPLAN_DB_SCHEMA.items():
            cols = [(r[1], r[2]) for r in con.execute(f"PRAGMA table_info({table})")]
            assert ", ".join(f"{c} {t}" for c, t in cols) == spec, table
            info = list(con.execute(f"PRAGMA table_info({table})"))
            assert [r[1] for r in info if r[5]] == ["token"] and info[0][3] == 1, table  # token: NOT NULL primary key
            for c, _ in cols:
                if c == "token" or c.endswith("_token"):
                    bad = con.execute(f"SELECT COUNT(*) FROM {table} WHERE {c} IS NOT NULL AND "
                                      f"(typeof({c}) != 'blob' OR length({c}) != 8)").fetchone()[0]
                    assert bad == 0, (table, c)
            assert con.execute(f"SELECT COUNT(*) FROM {table} WHERE token IS NULL").fetchone()[0] == 0
        t = np.array([r[0] for r in con.execute("SELECT timestamp FROM lidar_pc ORDER BY timestamp")])
        assert t.dtype == np.int64 and np.all(np.diff(t) == 50_000)  # 20 Hz, INTEGER microseconds
        assert con.execute("SELECT COUNT(*) FROM ego_pose WHERE typeof(timestamp) != 'integer'").fetchone()[0] == 0
        assert con.execute("SELECT channel FROM lidar").fetchall() == [("MergedPointCloud",)]
        (n_pc,) = con.execute("SELECT COUNT(*) FROM lidar_pc").fetchone()
        assert n_pc == 2 * (s.num_steps - 1) + 1 if s.sim_num_steps == 150 else True
        # the linked lists
        assert con.execute("SELECT COUNT(*) FROM lidar_pc a JOIN lidar_pc b ON a.next_token = b.token "
                           "WHERE b.prev_token != a.token").fetchone()[0] == 0
        assert con.execute("SELECT COUNT(*) FROM lidar_box a JOIN lidar_box b ON a.next_token = b.token "
                           "WHERE b.prev_token != a.token OR a.track_token != b.track_token").fetchone()[0] == 0
        assert {r[0] for r in con.execute("SELECT name FROM category")} == {
            "vehicle", "bicycle", "pedestrian", "traffic_cone", "barrier", "czone_sign", "generic_object"}
        # ego quaternions are unit yaw rotations, z = 0
        q = np.array(con.execute("SELECT qw, qx, qy, qz, z FROM ego_pose").fetchall())
        np.testing.assert_allclose(np.linalg.norm(q[:, :4], axis=1), 1.0, atol=1e-12)
        assert np.all(q[:, 1:3] == 0) and np.all(q[:, 4] == 0)
        con.close()


def test_tag_lies_in_a_valid_scene_three_seconds_into_the_window(real, written):
    out, _, _ = written
    for s in real:
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        rows = con.execute("""
            SELECT s.name, (SELECT COUNT(*) FROM scene s2 WHERE s2.name <= s.name), (SELECT COUNT(*) FROM scene),
                   lp.timestamp FROM scenario_tag st JOIN lidar_pc lp ON lp.token = st.lidar_pc_token
                   JOIN scene s ON s.token = lp.scene_token""").fetchall()
        assert rows
        for _, row_num, cnt, t_tag in rows:
            assert row_num >= 3 and row_num < cnt - 1, s.id  # at least two scenes before and two after
            assert t_tag - 3_000_000 == s.start_time_us + s.sim_start_index * 100_000, s.id
        # history before the window lies inside the log as far as the scenario has it
        (t0,) = con.execute("SELECT MIN(timestamp) FROM lidar_pc").fetchone()
        assert t0 == s.start_time_us
        # every scene carries the route (space-separated roadblock fids of the map) and the goal
        rb = {r[0] for r in con.execute("SELECT roadblock_ids FROM scene")}
        assert len(rb) == 1
        gp = sqlite3.connect(out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg")
        groups = {r[0] for r in gp.execute("SELECT fid FROM lane_groups_polygons UNION SELECT fid FROM lane_group_connectors")}
        conns = {r[0] for r in gp.execute("SELECT fid FROM lane_connectors")}
        assert {int(x) for x in rb.pop().split(" ")} <= groups
        assert {r[0] for r in con.execute("SELECT lane_connector_id FROM traffic_light_status")} <= conns
        gp.close()
        con.close()


def test_map_is_a_geopackage_with_nuplan_layers(real, written):
    out, _, _ = written
    for s in real[::3]:
        path = out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg"
        with open(path, "rb") as f:
            head = f.read(72)
        assert head[68:72] == b"GPKG"  # application_id
        con = sqlite3.connect(path)
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert {"gpkg_spatial_ref_sys", "gpkg_contents", "gpkg_geometry_columns", "meta"} <= tables
        contents = dict(con.execute("SELECT table_name, data_type FROM gpkg_contents"))
        meta = dict(con.execute("SELECT key, value FROM meta"))
        epsg = int(meta["projectedCoordSystem"].split(":")[1])
        assert meta["geographicCoordSystem"] == "epsg:4326" and epsg // 100 == 326
        assert contents["meta"] == "attributes"
        for layer, cols in NUPLAN_MAP_LAYERS.items():
            assert contents[layer] == "features", layer
            info = list(con.execute(f"PRAGMA table_info({layer})"))
            assert info[0][1:3] == ("fid", "INTEGER") and info[0][5] == 1, layer
            assert cols == [r[1] for r in info[2:2 + len(cols)]], layer
            srs = con.execute("SELECT srs_id FROM gpkg_geometry_columns WHERE table_name = ?", (layer,)).fetchone()
            assert srs == (epsg,)
            for (blob,) in con.execute(f"SELECT geom FROM {layer}"):
                assert blob[:2] == b"GP" and nf.gpkg_srs_id(blob) == epsg
        assert con.execute("SELECT COUNT(*) FROM lanes_polygons WHERE lane_fid != fid").fetchone() == (0,)
        # ids are the string fids, unique over all layers
        all_fids = [r[0] for layer in NUPLAN_MAP_LAYERS for r in con.execute(f"SELECT fid FROM {layer}")]
        assert len(all_fids) == len(set(all_fids))
        con.close()
        catalogue = json.loads((out / "maps" / nf.MAPS_JSON).read_text())
        assert catalogue[log_name_for(s)]["version"] == MAP_VERSION


def test_map_opens_in_gdal(real, written):
    pyogrio = pytest.importorskip("pyogrio")
    import shapely
    from pyogrio import raw

    from nutruck.scenario.nuplan_map import read_nuplan_map

    out, _, _ = written
    s = real[0]
    path = out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg"
    layers = dict(pyogrio.list_layers(path))
    assert set(NUPLAN_MAP_LAYERS) | {"meta"} <= set(layers)
    meta, fids, geoms, fields = raw.read(path, layer="lanes_polygons", return_fids=True)
    assert meta["crs"] == f"EPSG:{nf.utm_epsg_for(s.metadata.city)}"
    m, _ = read_nuplan_map(path)
    lanes = [l for l in m.lanes.values() if not l.is_connector]
    assert len(fids) == len(lanes)
    for g, lane in zip(shapely.from_wkb(geoms), lanes):
        assert np.array_equal(np.asarray(g.exterior.coords)[:-1], lane.polygon)
    _, kv_fids, _, kv = raw.read(path, layer="meta", return_fids=True)
    assert "projectedCoordSystem" in list(kv[0])
    for layer in NUPLAN_MAP_LAYERS:  # every layer reads in GDAL, fids and columns as written
        info, fids, _, _ = raw.read(path, layer=layer, return_fids=True)
        assert list(info["fields"][: len(NUPLAN_MAP_LAYERS[layer])]) == NUPLAN_MAP_LAYERS[layer], layer
        assert info["geometry_type"] in ("Polygon", "LineString", "Unknown"), layer


def test_cli_convert(tmp_path):
    from typer.testing import CliRunner

    from nutruck.cli import app

    with pytest.warns(UserWarning, match="short nuPlan log"):
        res = CliRunner().invoke(app, ["convert", "commonroad:USA_Peach-4_8_T-1", "--to", "nuplan", "--out",
                                       str(tmp_path), "--data", str(PEACH)])
    assert res.exit_code == 0, res.output
    (r,) = read_nuplan(tmp_path / "commonroad_USA_Peach-4_8_T-1.db")
    assert r.metadata.extra["source_scenario_id"] == "commonroad:USA_Peach-4_8_T-1"
    bad = CliRunner().invoke(app, ["convert", "commonroad:USA_Peach-4_8_T-1", "--to", "waymo", "--out", str(tmp_path)])
    assert bad.exit_code == 1 and "unknown target format" in bad.output


# ------------------------------------------------------------------------- what the unmodified devkit needs
# (tools/parity runs the devkit itself on these files: devkit_check.sh)

CHALLENGE_TYPES = {
    "starting_left_turn", "starting_right_turn", "starting_straight_traffic_light_intersection_traversal",
    "stopping_with_lead", "high_lateral_acceleration", "high_magnitude_speed", "low_magnitude_speed",
    "traversing_pickup_dropoff", "waiting_for_pedestrian_to_cross", "behind_long_vehicle", "stationary_in_traffic",
    "near_multiple_vehicles", "changing_lane", "following_lane_with_lead"}
"""nuPlan's 14 challenge scenario types (docs/competition.md of the devkit)."""


def test_untagged_scenarios_get_a_nuplan_type(real, written):
    """The devkit finds and extracts ([15 s, -3 s]) only the types of its scenario mapping; ``unknown`` is not
    one.  The placeholder is not a challenge type, and the reader does not return it as a tag."""
    out, _, back = written
    assert nf.UNTAGGED_SCENARIO_TYPE != "unknown" and nf.UNTAGGED_SCENARIO_TYPE not in CHALLENGE_TYPES
    for s in real:
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        assert {r[0] for r in con.execute("SELECT type FROM scenario_tag")} == {nf.UNTAGGED_SCENARIO_TYPE}, s.id
        con.close()
        assert back[s.id][0].metadata.tags == ()
        assert back[s.id][0].metadata.extra["nuplan_scenario_type"] == nf.UNTAGGED_SCENARIO_TYPE


def test_map_ids_the_devkit_reads_are_never_null(real, written):
    """Every id column the devkit turns into an id (``str(value)``) is set, in every row, and names a row of
    the right layer: a NULL makes GDAL read the whole column as float (ids like ``'27.0'``).  Connectors run
    lane -> connector -> lane: a connector end that meets no lane (the map's edge, a chained connector) has a
    stub lane, which nuTruck's reader skips (the round trip stays exact, test above)."""
    out, _, _ = written
    stubs = shared = 0
    for s in real:
        gp = sqlite3.connect(out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg")

        def fids(layer):
            return {r[0] for r in gp.execute(f"SELECT fid FROM {layer}")}

        lanes, conns, groups, gconns = (fids(x) for x in ("lanes_polygons", "lane_connectors", "lane_groups_polygons",
                                                           "lane_group_connectors"))
        bounds = fids("boundaries")
        checks = [("lane_connectors", "exit_lane_fid", lanes), ("lane_connectors", "entry_lane_fid", lanes),
                  ("lane_connectors", "lane_group_connector_fid", gconns), ("lanes_polygons", "lane_group_fid", groups),
                  ("lanes_polygons", "left_boundary_fid", bounds), ("lanes_polygons", "right_boundary_fid", bounds),
                  ("lane_group_connectors", "from_lane_group_fid", groups),
                  ("lane_group_connectors", "to_lane_group_fid", groups),
                  ("gen_lane_connectors_scaled_width_polygons", "lane_connector_fid", conns),
                  ("gen_lane_connectors_scaled_width_polygons", "left_boundary_fid", bounds),
                  ("gen_lane_connectors_scaled_width_polygons", "right_boundary_fid", bounds)]
        for layer, col, target in checks:
            values = [r[0] for r in gp.execute(f"SELECT {col} FROM {layer}")]
            assert None not in values, (s.id, layer, col)
            assert set(values) <= target, (s.id, layer, col)
        # every lane has its baseline path (of positive length: the devkit asserts it), every connector its polygon
        assert min(nf.parse_gpkg_geometry(r[0]).length for r in gp.execute("SELECT geom FROM baseline_paths")) > 0, s.id
        assert {r[0] for r in gp.execute("SELECT lane_fid FROM baseline_paths WHERE lane_fid IS NOT NULL")} == lanes
        assert {r[0] for r in gp.execute("SELECT lane_connector_fid FROM gen_lane_connectors_scaled_width_polygons")} == conns
        stub = {r[0] for r in gp.execute("SELECT fid FROM lanes_polygons WHERE nutruck_synthetic = 1")}
        # a stub is never found at a pose (the devkit's metrics stop on a pose in two lanes)
        assert all(nf.parse_gpkg_geometry(g).area < 1e-6 for (g,) in gp.execute(
            "SELECT geom FROM lanes_polygons WHERE nutruck_synthetic = 1")), s.id
        assert {r[0] for r in gp.execute("SELECT fid FROM lanes_polygons WHERE nutruck_id IS NULL")} == stub
        stubs += len(stub)
        used = [r[0] for r in gp.execute("SELECT exit_lane_fid FROM lane_connectors WHERE exit_lane_fid IN "
                                         "(SELECT entry_lane_fid FROM lane_connectors)")]
        shared += len(set(used) & stub)
        gp.close()
    assert stubs > 50 and shared > 0  # map-edge connectors and chained ones occur in the shipped scenes


def test_lidar_pc_links_are_never_null(real, written):
    """The devkit reads ``prev_token`` / ``next_token`` of every lidar_pc it queries as bytes (NULL fails);
    its 2.1 s history buffer reaches the first lidar_pc of a log with 2 s of history.  The log's ends link to
    tokens outside the file."""
    out, _, _ = written
    for s in real:
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        assert con.execute("SELECT COUNT(*) FROM lidar_pc WHERE next_token IS NULL OR prev_token IS NULL").fetchone() == (0,)
        outside = con.execute("SELECT lp.token, lp.next_token IS NOT NULL AND n.token IS NULL, lp.prev_token IS NOT NULL"
                              " AND p.token IS NULL FROM lidar_pc lp LEFT JOIN lidar_pc n ON lp.next_token = n.token"
                              " LEFT JOIN lidar_pc p ON lp.prev_token = p.token ORDER BY lp.timestamp").fetchall()
        assert [r[1] for r in outside] == [0] * (len(outside) - 1) + [1], s.id
        assert [r[2] for r in outside] == [1] + [0] * (len(outside) - 1), s.id
        con.close()


def test_the_four_city_maps_the_devkit_opens_are_there(real, written, tmp_path):
    """The devkit's map database opens nuPlan's four city maps whenever it starts (reads ``meta`` and
    ``lane_connectors`` of each); the writer puts an empty placeholder under each city name the catalogue lacks,
    and leaves a city the catalogue lists (a real nuPlan map root) alone."""
    pytest.importorskip("pyogrio")
    from pyogrio import raw

    out, _, _ = written
    catalogue = json.loads((out / "maps" / nf.MAPS_JSON).read_text())
    assert set(nf.NUPLAN_MAP_VERSIONS) <= set(catalogue)
    for city in nf.NUPLAN_MAP_VERSIONS:
        path = out / "maps" / city / catalogue[city]["version"] / "map.gpkg"
        _, _, _, kv = raw.read(path, layer="meta")
        assert dict(zip(kv[0], kv[1]))["projectedCoordSystem"] == f"epsg:{nf.utm_epsg_for(city)}"
        info, fids, _, _ = raw.read(path, layer="lane_connectors", return_fids=True)
        assert len(fids) == 0 and info["crs"] == f"EPSG:{nf.utm_epsg_for(city)}"
    # a real map root already lists the cities: nothing of theirs is touched
    real_root = tmp_path / "maps"
    real_root.mkdir()
    listed = {city: {"version": version, "layers": {"x": 1}} for city, version in nf.NUPLAN_MAP_VERSIONS.items()}
    (real_root / nf.MAPS_JSON).write_text(json.dumps(listed))
    written_paths = write_nuplan([real[-1]], tmp_path)
    after = json.loads((real_root / nf.MAPS_JSON).read_text())
    assert {c: after[c] for c in listed} == listed
    assert not any(city in str(p) for p in written_paths for city in listed)


def test_route_runs_on_past_the_expert_through_connected_groups(real, written):
    """nuPlan's route is the drive's mission, beyond the scenario; the devkit's IDM planner refuses a route of
    one roadblock and searches lane by lane along nuPlan's edges (lane -> connector with that ``exit_lane_fid``
    -> its ``entry_lane_fid``) through the route's groups in order.  scene-0757's expert stays inside one
    connector (one group): its written route starts with that group and carries on."""
    out, _, _ = written
    assert any(s.id == "scenarionet:scene-0757" and len(s.route.lane_ids) == 1 for s in real)
    for s in real:
        con = sqlite3.connect(out / f"{log_name_for(s)}.db")
        (text,) = {r[0] for r in con.execute("SELECT roadblock_ids FROM scene")}
        con.close()
        route = [int(x) for x in text.split()]
        gp = sqlite3.connect(out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg")
        group = dict(gp.execute("SELECT fid, lane_group_fid FROM lanes_polygons UNION ALL "
                                "SELECT fid, lane_group_connector_fid FROM lane_connectors"))
        edges = set()
        for c, a, b in gp.execute("SELECT fid, exit_lane_fid, entry_lane_fid FROM lane_connectors"):
            edges |= {(group[a], group[c]), (group[c], group[b])}
        (start,) = gp.execute("SELECT fid FROM lanes_polygons WHERE nutruck_id = ? UNION "
                              "SELECT fid FROM lane_connectors WHERE nutruck_id = ?", (s.route.lane_ids[0],) * 2).fetchone()
        gp.close()
        assert len(route) >= 2 and route[0] == group[start], s.id
        assert all((a, b) in edges for a, b in zip(route, route[1:])), s.id


# ---------------------------------------------------------------------------------------------- nuPlan semantics


def test_reader_on_plain_nuplan_files(written, monkeypatch):
    """Without nuTruck's extras the reader follows nuPlan alone: Pacifica ego, string-fid ids, the lane graph
    through connectors, roadblock routes, speed limits with NULL = default."""
    out, _, back = written
    s = load_scenarios([PEACH])[0]
    orig_back = back[s.id][0]
    db = _strip_nutruck(out, s)
    (r,) = read_nuplan(db)
    # the ego is the Pacifica about the same rear axle
    assert (r.ego.length, r.ego.width, r.ego.rear_axle_to_center) == (nf.Pacifica.length, nf.Pacifica.width, 1.461)
    e, o = r.ego, orig_back.ego
    for sign, f in ((np.cos, "x"), (np.sin, "y")):
        np.testing.assert_allclose(getattr(e, f) - 1.461 * sign(e.heading), getattr(o, f) - o.rear_axle_to_center * sign(o.heading), atol=1e-9)
    # ids are fids as strings; every original lane is there, plus the synthetic connectors of lane -> lane edges
    gp = sqlite3.connect(db.parent / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg")
    assert all(k.isdigit() for k in r.map.lanes)
    n_conn = gp.execute("SELECT COUNT(*) FROM lane_connectors").fetchone()[0]
    n_lane = gp.execute("SELECT COUNT(*) FROM lanes_polygons").fetchone()[0]
    assert len(r.map.lanes) == n_lane + n_conn and n_lane + n_conn > len(s.map.lanes)
    fid_of = {}
    orig_lanes = list(s.map.lanes.values())
    for k, lane in r.map.lanes.items():  # match originals by geometry
        for lo in orig_lanes:
            if np.array_equal(lo.centerline, lane.centerline):
                fid_of.setdefault(lo.id, k)
    assert len(fid_of) == len(s.map.lanes)
    for lo in orig_lanes:
        lr = r.map.lanes[fid_of[lo.id]]
        assert (lr.speed_limit, lr.speed_limit_is_default) == (lo.speed_limit, lo.speed_limit_is_default)
        if not lo.is_connector:  # lane -> lane edges run through one connector now
            succ = {q for c in lr.successors for q in r.map.lanes[c].successors}
            assert {fid_of[q] for q in lo.successors if not s.map.lanes[q].is_connector} <= succ
    # the route: the lane groups of the scenario's route in driving order, a lane -> lane step through its
    # synthetic group connector, then on along the lane graph past the expert; lanes within them
    rb_of_lane = {fid_of[l.id]: r.map.lanes[fid_of[l.id]].roadblock_id for l in orig_lanes}
    expected = []
    for a, b in zip([None] + list(s.route.lane_ids), s.route.lane_ids):
        if a is not None and not s.map.lanes[a].is_connector and not s.map.lanes[b].is_connector:
            via = [c for c in r.map.lanes[fid_of[a]].successors if fid_of[b] in r.map.lanes[c].successors]
            if via and rb_of_lane[fid_of[a]] != rb_of_lane[fid_of[b]]:
                expected.append(r.map.lanes[via[0]].roadblock_id)
        if not expected or expected[-1] != rb_of_lane[fid_of[b]]:
            expected.append(rb_of_lane[fid_of[b]])
    assert len(expected) >= 2 and r.route.roadblock_ids[: len(expected)] == expected
    assert len(r.route.roadblock_ids) > len(expected)  # carried on past the expert's last lane
    assert r.route.lane_ids and all(r.map.lanes[k].roadblock_id in r.route.roadblock_ids for k in r.route.lane_ids)
    # traffic lights live on connectors
    assert r.traffic_lights.lane_ids and all(r.map.lanes[k].is_connector for k in r.traffic_lights.lane_ids)
    # track ids are the track tokens
    assert all(len(i) == 16 for i in r.tracks.ids) and r.tracks.num_tracks == orig_back.tracks.num_tracks
    assert r.metadata.licence.startswith("nuPlan")
    gp.close()
    # a real city map is cropped around the scenario; relations to lanes outside are dropped
    import nutruck.scenario.nuplan as reader

    monkeypatch.setattr(reader, "REAL_MAP_CROP_M", 1.0)
    (near,) = read_nuplan(db)  # 1 m around the scenario, and as far as the ego gets in the window from its start
    assert len(near.map.lanes) == len(r.map.lanes)
    monkeypatch.setattr(reader, "reach_distance", lambda steps: 0.0)
    (small,) = read_nuplan(db)
    assert 0 < len(small.map.lanes) < len(r.map.lanes)
    assert all(x in small.map.lanes for l in small.map.lanes.values() for x in l.successors + l.predecessors)


def _inverse_utm(e, n, epsg):
    """lon/lat of UTM (e, n) by Newton's method on the forward projection (test helper)."""
    zone = epsg % 100
    lon, lat = np.full_like(e, 6.0 * zone - 183), np.zeros_like(n)
    for _ in range(8):
        fe, fn = nf.lonlat_to_utm(lon, lat, epsg)
        h = 1e-6
        e1, n1 = nf.lonlat_to_utm(lon + h, lat, epsg)
        e2, n2 = nf.lonlat_to_utm(lon, lat + h, epsg)
        j = np.array([[(e1 - fe) / h, (e2 - fe) / h], [(n1 - fn) / h, (n2 - fn) / h]]).transpose(2, 0, 1)
        d = np.linalg.solve(j, np.stack([e - fe, n - fn], axis=1)[..., None])[..., 0]
        lon, lat = lon + d[:, 0], lat + d[:, 1]
    return lon, lat


def test_utm_projection_matches_proj():
    # reference values from PROJ (pyproj 3.8, EPSG:4326 -> UTM, always_xy)
    for epsg, lon, lat, east, north in [
        (32611, -115.1728, 36.1147, 664450.9751, 3998216.3353), (32619, -71.0466, 42.3370, 331399.3127, 4689222.5193),
        (32648, 103.7870, 1.2990, 365047.7871, 143611.1651), (32617, -79.9422, 40.4120, 589749.3112, 4474023.9404),
        (32611, -119.5, 36.0, 274658.6568, 3986839.1830),
    ]:
        e, n = nf.lonlat_to_utm(lon, lat, epsg)
        assert abs(e - east) < 1e-3 and abs(n - north) < 1e-3


def test_lonlat_map_is_projected(written, tmp_path):
    """A real nuPlan map stores WGS84 lon/lat: the reader projects it with meta.projectedCoordSystem."""
    import shapely

    from nutruck.scenario.nuplan_map import read_nuplan_map

    out, _, _ = written
    s = load_scenarios([PEACH])[0]
    src = out / "maps" / log_name_for(s) / MAP_VERSION / "map.gpkg"
    dst = tmp_path / "map.gpkg"
    shutil.copy(src, dst)
    con = sqlite3.connect(dst)
    epsg = int(dict(con.execute("SELECT key, value FROM meta"))["projectedCoordSystem"].split(":")[1])
    for layer in NUPLAN_MAP_LAYERS:
        rows = con.execute(f"SELECT fid, geom FROM {layer}").fetchall()
        geoms = shapely.transform(np.array([nf.parse_gpkg_geometry(b) for _, b in rows], dtype=object),
                                  lambda xy: np.stack(_inverse_utm(xy[:, 0] + 5e5, xy[:, 1] + 4e6, epsg), axis=1))
        con.executemany(f"UPDATE {layer} SET geom = ? WHERE fid = ?",
                        [(nf.gpkg_geometry(g, 4326), fid) for (fid, _), g in zip(rows, geoms)])
        con.execute("UPDATE gpkg_geometry_columns SET srs_id = 4326 WHERE table_name = ?", (layer,))
    con.commit()
    con.close()
    m, _ = read_nuplan_map(dst)
    for k, lane in s.map.lanes.items():
        np.testing.assert_allclose(m.lanes[k].centerline, lane.centerline + [5e5, 4e6], atol=1e-6)


# ---------------------------------------------------------------------------------------------- short logs


def test_short_logs_are_flagged_or_refused(real, tmp_path):
    av2 = next(s for s in real if s.metadata.source == "av2-sensor")
    assert av2.sim_start_index < 20  # a 15.5 s log has 0.5 s of history before its 15 s window
    with pytest.warns(UserWarning, match="history"):
        db = write_nuplan([av2], tmp_path / "a")[0]
    con = sqlite3.connect(db)
    flags = json.loads(con.execute("SELECT value FROM nutruck_meta WHERE key = 'nuplan'").fetchone()[0])
    con.close()
    assert not flags["complete"] and flags["history_s"] == pytest.approx(0.5)
    with pytest.raises(ScenarioError, match="too short for nuPlan"):
        write_nuplan([av2], tmp_path / "b", strict=True)
    tiny = av2.replace(id="tiny", sim_start_index=5, sim_num_steps=20)
    with pytest.raises(ScenarioError, match="tiny.*too short"):
        write_nuplan([tiny], tmp_path / "c")
    # a 4 s CommonRoad window still carries the tag: 3 s after the start, two 1/3 s scenes after it
    lanker = next(s for s in real if s.id.endswith("Lanker-1_1_T-1"))
    with pytest.warns(UserWarning, match="window"):
        db = write_nuplan([lanker], tmp_path / "d")[0]
    (r,) = read_nuplan(db)
    assert r.sim_num_steps == lanker.sim_num_steps == 40


# ---------------------------------------------------------------------------------------------- bad input


@pytest.fixture
def copy_of(written, tmp_path):
    out, _, _ = written
    s = load_scenarios([PEACH])[0]
    name = log_name_for(s)
    dst = tmp_path / "copy"
    (dst / "maps").mkdir(parents=True)
    shutil.copy(out / f"{name}.db", dst / f"{name}.db")
    shutil.copytree(out / "maps" / name, dst / "maps" / name)
    (dst / "maps" / nf.MAPS_JSON).write_text(json.dumps({name: {"version": MAP_VERSION, "layers": {}}}))
    return dst / f"{name}.db", dst / "maps" / name / MAP_VERSION / "map.gpkg"


def _sql(path, *stmts):
    con = sqlite3.connect(path)
    for st in stmts:
        con.execute(st)
    con.commit()
    con.close()


def test_truncated_and_garbage_db(copy_of):
    db, _ = copy_of
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScenarioError, match=rf"{db.name}.*truncated"):
        read_nuplan(db)
    db.write_bytes(b"not a database" * 20)
    with pytest.raises(ScenarioError, match=rf"{db.name}.*not an SQLite"):
        read_nuplan(db)


def test_missing_table_and_column(copy_of):
    db, _ = copy_of
    _sql(db, "ALTER TABLE scene DROP COLUMN roadblock_ids")
    with pytest.raises(ScenarioError, match=r"table 'scene' lacks column\(s\) roadblock_ids"):
        read_nuplan(db)
    _sql(db, "DROP TABLE lidar_box")
    with pytest.raises(ScenarioError, match=rf"{db.name}.*table 'lidar_box' is missing"):
        read_nuplan(db)


def test_missing_map_layer_column_and_version(copy_of):
    db, gpkg = copy_of
    shutil.copy(gpkg, gpkg.with_suffix(".bak"))
    _sql(gpkg, "ALTER TABLE lanes_polygons DROP COLUMN speed_limit_mps")
    with pytest.raises(ScenarioError, match=r"map.gpkg: map layer 'lanes_polygons' lacks column\(s\) speed_limit_mps"):
        read_nuplan(db)
    shutil.copy(gpkg.with_suffix(".bak"), gpkg)
    _sql(gpkg, "DROP TABLE crosswalks")
    with pytest.raises(ScenarioError, match=r"map.gpkg: map layer 'crosswalks' is missing"):
        read_nuplan(db)
    gpkg.write_bytes(gpkg.with_suffix(".bak").read_bytes()[:4096])
    with pytest.raises(ScenarioError, match=r"map.gpkg.*(truncated|corrupt)"):
        read_nuplan(db)
    catalogue = db.parent / "maps" / nf.MAPS_JSON
    catalogue.write_text(json.dumps({"us-nv-las-vegas-strip": {"version": "9.15.1915"}}))
    with pytest.raises(ScenarioError, match=r"unknown map .*not listed"):
        read_nuplan(db)
    catalogue.write_text(json.dumps({log_name_for(load_scenarios([PEACH])[0]): {"version": "9.9.9"}}))
    with pytest.raises(ScenarioError, match=r"version '9.9.9'.*not found"):
        read_nuplan(db)
