"""The Argoverse 2 readers on the shipped real logs: counts, time grid, frames, map, route, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely
from scipy.spatial.transform import Rotation

from nutruck.scenario.av2 import (
    AV2_EGO_LENGTH,
    AV2_EGO_REAR_AXLE_TO_CENTER,
    LICENCE,
    read_av2_forecasting,
    read_av2_map,
    read_av2_sensor,
)
from nutruck.scenario.common import read_table_file
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import route_coverage
from nutruck.scenario.schema import DEFAULT_SPEED_LIMITS, ObjectType, ScenarioError

DATA = Path(__file__).resolve().parents[1] / "data" / "av2"
SENSOR_LOGS = sorted((DATA / "sensor").iterdir())
FORECAST_DIR = next((DATA / "forecasting").iterdir())

# log id -> (steps, tracks): the distinct track_uuids of the annotations, less the EGO_VEHICLE box
EXPECTED_SENSOR = {
    "3bffdcff-c3a7-38b6-a0f2-64196d130958": (156, 115),
    "7fab2350-7eaf-3b7e-a39d-6937a4c1bede": (156, 114),
    "adcf7d18-0510-35b0-a2fa-b4cea13a6d76": (156, 146),
}


@pytest.fixture(scope="module")
def sensor():
    return {p.name: read_av2_sensor(p)[0] for p in SENSOR_LOGS}


@pytest.fixture(scope="module")
def forecasting():
    (s,) = read_av2_forecasting(FORECAST_DIR)
    return s


@pytest.fixture(scope="module")
def all_scenarios(sensor, forecasting):
    return list(sensor.values()) + [forecasting]


def test_scene_and_track_counts(sensor, forecasting):
    assert set(sensor) == set(EXPECTED_SENSOR)
    for log_id, s in sensor.items():
        assert s.id == f"av2-sensor:{log_id}"
        assert (s.num_steps, s.tracks.num_tracks) == EXPECTED_SENSOR[log_id]
        assert "EGO_VEHICLE" not in s.tracks.source_types
        assert (s.sim_start_index, s.sim_num_steps) == (5, 150)  # 15.5 s: 0.5 s of history + nuPlan's 15 s
        assert s.metadata.source == "av2-sensor" and s.metadata.city == "pittsburgh"
        assert s.metadata.licence == LICENCE and s.map.name.startswith("PIT_city_")
    assert forecasting.id == "av2-forecasting:0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    assert (forecasting.num_steps, forecasting.tracks.num_tracks) == (110, 57)  # 58 tracks less the AV
    assert "AV" not in forecasting.tracks.ids
    assert forecasting.metadata.city == "austin" and forecasting.metadata.source == "av2-forecasting"
    assert (forecasting.sim_start_index, forecasting.sim_num_steps) == (0, 109)


def test_io_finds_every_av2_scene():
    ids = sorted(s.id for s in load_scenarios([DATA]))
    assert len(ids) == 4 and sum(i.startswith("av2-sensor:") for i in ids) == 3


def test_categories_map_to_types(sensor):
    s = sensor["adcf7d18-0510-35b0-a2fa-b4cea13a6d76"]
    by_source = dict(zip(s.tracks.source_types, s.tracks.types))
    assert by_source["BUS"] == ObjectType.VEHICLE and by_source["BOX_TRUCK"] == ObjectType.VEHICLE
    assert by_source["BOLLARD"] == ObjectType.BARRIER and by_source["CONSTRUCTION_CONE"] == ObjectType.TRAFFIC_CONE
    assert by_source["SIGN"] == ObjectType.CZONE_SIGN and by_source["PEDESTRIAN"] == ObjectType.PEDESTRIAN
    assert by_source["BICYCLE"] == ObjectType.BICYCLE


def test_wheeled_devices_are_bicycles_like_their_riders(tmp_path):
    """A skateboard or scooter (WHEELED_DEVICE) and its rider (WHEELED_RIDER) are one class, BICYCLE (docs/data.md);
    a stroller stays a pedestrian."""
    log = _copy_log(tmp_path)
    f = log / "annotations.feather"
    ann = pd.read_feather(f)
    peds = ann.loc[ann["category"] == "PEDESTRIAN", "track_uuid"].unique()[:2]
    ann.loc[ann["track_uuid"] == peds[0], "category"] = "WHEELED_DEVICE"
    ann.loc[ann["track_uuid"] == peds[1], "category"] = "WHEELED_RIDER"
    ann.to_feather(f)
    tr = read_av2_sensor(log)[0].tracks
    by_source = {}
    for source, kind in zip(tr.source_types, tr.types):
        by_source.setdefault(source, set()).add(ObjectType(int(kind)))
    assert by_source["WHEELED_DEVICE"] == by_source["WHEELED_RIDER"] == {ObjectType.BICYCLE}
    assert by_source["STROLLER"] == by_source["PEDESTRIAN"] == {ObjectType.PEDESTRIAN}


def test_time_grid_uniform(all_scenarios):
    for s in all_scenarios:
        assert np.all(np.diff(s.timestamps_us) == 100_000)
        assert s.ego.valid.all(), s.id


def test_sensor_start_time_is_first_sweep(sensor):
    for log_id, s in sensor.items():
        ann = pd.read_feather(next((DATA / "sensor" / log_id).glob("annotations*.feather")), columns=["timestamp_ns"])
        assert s.start_time_us == ann["timestamp_ns"].min() // 1000


def test_headings_continuous(all_scenarios):
    for s in all_scenarios:
        tr = s.tracks
        both = tr.valid[:, 1:] & tr.valid[:, :-1]
        veh = (tr.types == ObjectType.VEHICLE)[:, None]
        step = np.degrees(np.abs(np.diff(tr.heading, axis=1)))[both & veh]
        assert step.max() < 10.0, s.id  # a 180-degree flip or a wrap at +-pi would show here
        assert np.percentile(step, 99) < 3.0, s.id
        assert np.degrees(np.abs(np.diff(s.ego.heading))).max() < 5.0, s.id


def _on_map_fraction(s, inside_bounds_only: bool = False) -> float:
    polys = [shapely.Polygon(l.polygon).buffer(0) for l in s.map.lanes.values()]
    polys += [shapely.Polygon(a.polygon).buffer(0) for a in s.map.drivable_areas]
    area = shapely.union_all(polys)
    tr = s.tracks
    mean_speed = np.where(tr.valid, tr.speed(), 0.0).sum(1) / np.maximum(tr.valid.sum(1), 1)
    moving = (tr.types == ObjectType.VEHICLE) & (mean_speed > 1.0)
    m = tr.valid & moving[:, None]
    x, y = tr.x[m], tr.y[m]
    if inside_bounds_only:
        x0, y0, x1, y1 = s.map.bounds()
        keep = (x > x0) & (x < x1) & (y > y0) & (y < y1)
        x, y = x[keep], y[keep]
    assert len(x) > 300, s.id
    return float(shapely.contains_xy(area, x, y).mean())


def test_moving_vehicles_on_drivable_area(sensor, forecasting):
    for s in sensor.values():
        assert _on_map_fraction(s) >= 0.90, s.id  # measured 0.937, 0.959, 0.937
    # the forecasting map is cropped around the ego's path: count only positions inside the map's extent
    assert _on_map_fraction(forecasting, inside_bounds_only=True) >= 0.90


def test_boxes_in_city_frame_match_independent_transform(sensor):
    """A box at a sweep, moved by the nearest ego pose with scipy's rotations, lands where the reader put it."""
    log_id = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    s = sensor[log_id]
    ann = pd.read_feather(DATA / "sensor" / log_id / "annotations.feather")
    poses = pd.read_feather(DATA / "sensor" / log_id / "city_SE3_egovehicle.feather")
    t0 = ann["timestamp_ns"].min()
    checked = 0
    for uuid in [s.tracks.ids[i] for i in np.flatnonzero(s.tracks.types == ObjectType.VEHICLE)[:10]]:
        rows = ann[ann["track_uuid"] == uuid]
        a = s.tracks.ids.index(uuid)
        for _, row in rows.iloc[::7].iterrows():
            k = int(round((row["timestamp_ns"] - t0) / 1e8))
            p = poses.iloc[int(np.argmin(np.abs(poses["timestamp_ns"].to_numpy() - row["timestamp_ns"])))]
            r_ego = Rotation.from_quat([p["qx"], p["qy"], p["qz"], p["qw"]])
            r_box = Rotation.from_quat([row["qx"], row["qy"], row["qz"], row["qw"]])
            city = r_ego.apply([row["tx_m"], row["ty_m"], row["tz_m"]]) + [p["tx_m"], p["ty_m"], p["tz_m"]]
            yaw = (r_ego * r_box).as_euler("zyx")[0]
            assert s.tracks.valid[a, k]
            # the 10 Hz grid is up to ~3 ms from the sweep time: a few cm at urban speeds
            assert np.hypot(s.tracks.x[a, k] - city[0], s.tracks.y[a, k] - city[1]) < 0.1
            assert abs((s.tracks.heading[a, k] - yaw + np.pi) % (2 * np.pi) - np.pi) < np.radians(1.0)
            checked += 1
    assert checked > 50


def test_ego_is_box_centre_ahead_of_rear_axle(sensor):
    log_id = "3bffdcff-c3a7-38b6-a0f2-64196d130958"
    s = sensor[log_id]
    poses = pd.read_feather(DATA / "sensor" / log_id / "city_SE3_egovehicle.feather")
    ann = pd.read_feather(DATA / "sensor" / log_id / "annotations_with_ego.feather", columns=["timestamp_ns", "category", "length_m"])
    assert np.allclose(ann.loc[ann["category"] == "EGO_VEHICLE", "length_m"], AV2_EGO_LENGTH)
    t_ns = s.start_time_us * 1000 + 50 * 100_000_000
    p = poses.iloc[int(np.argmin(np.abs(poses["timestamp_ns"].to_numpy() - t_ns)))]
    rear = np.array([p["tx_m"], p["ty_m"]])
    yaw = Rotation.from_quat([p["qx"], p["qy"], p["qz"], p["qw"]]).as_euler("zyx")[0]
    centre = np.array([s.ego.x[50], s.ego.y[50]])
    offset = centre - rear
    assert np.linalg.norm(offset) == pytest.approx(AV2_EGO_REAR_AXLE_TO_CENTER, abs=0.1)  # ~9 m/s * 5 ms of slack
    assert offset @ np.array([np.cos(yaw), np.sin(yaw)]) > 1.3
    assert s.ego.length == AV2_EGO_LENGTH and s.ego.rear_axle_to_center == AV2_EGO_REAR_AXLE_TO_CENTER


def test_ego_follows_its_route(all_scenarios):
    for s in all_scenarios:
        assert s.route.derived and len(s.route.lane_ids) >= 2, s.id
        assert route_coverage(s) >= 0.95, s.id
        lanes = s.map.lanes
        for a, b in zip(s.route.lane_ids, s.route.lane_ids[1:]):  # successors or lane changes
            assert b in lanes[a].successors + lanes[a].left_neighbors + lanes[a].right_neighbors, (s.id, a, b)
        last = np.flatnonzero(s.ego.valid)[-1]
        assert np.allclose(s.goal, [s.ego.x[last], s.ego.y[last], s.ego.heading[last]])


def test_map_lanes_speed_limits_and_roadblocks(all_scenarios):
    for s in all_scenarios:
        lanes = s.map.lanes
        assert len(lanes) > 50 and s.map.drivable_areas and s.map.crosswalks
        for lane in lanes.values():
            assert lane.speed_limit_is_default and lane.speed_limit == DEFAULT_SPEED_LIMITS[lane.lane_type]
            assert len(lane.polygon) == len(lane.left_boundary) + len(lane.right_boundary)
            assert lane.is_connector == lane.is_intersection
            for other in lane.successors + lane.predecessors + lane.left_neighbors + lane.right_neighbors:
                assert other in lanes  # references to lanes outside the local map are dropped
            # centreline between the boundaries: its midpoint is inside the (slightly grown) lane polygon
            mid = lane.centerline[len(lane.centerline) // 2]
            assert shapely.Polygon(lane.polygon).buffer(0.3).contains(shapely.Point(mid)), lane.id
            assert lane.roadblock_id and lane.roadblock_id.startswith("rb_")
        # same-direction neighbours share a roadblock; a roadblock never mixes intersection and road lanes
        groups: dict[str, set[bool]] = {}
        for lane in lanes.values():
            groups.setdefault(lane.roadblock_id, set()).add(lane.is_intersection)
            for nb in lane.left_neighbors + lane.right_neighbors:
                o = lanes[nb]
                d1 = lane.centerline[-1] - lane.centerline[0]
                d2 = o.centerline[-1] - o.centerline[0]
                if o.is_intersection == lane.is_intersection and d1 @ d2 > 0.5 * np.linalg.norm(d1) * np.linalg.norm(d2):
                    assert o.roadblock_id == lane.roadblock_id
        assert all(len(v) == 1 for v in groups.values())
        assert len(groups) < len(lanes)  # some lanes do share roadblocks


def test_forecasting_centrelines_from_file(forecasting):
    raw = json.loads(next(FORECAST_DIR.glob("log_map_archive_*.json")).read_text())["lane_segments"]
    seg = next(iter(raw.values()))
    lane = forecasting.map.lanes[str(seg["id"])]
    assert np.allclose(lane.centerline, [[p["x"], p["y"]] for p in seg["centerline"]])


def test_forecasting_ego_and_velocities(forecasting):
    df = pd.read_parquet(next(FORECAST_DIR.glob("scenario_*.parquet")))
    av = df[df["track_id"] == "AV"].sort_values("timestep")
    d = np.hypot(forecasting.ego.x - av["position_x"].to_numpy(), forecasting.ego.y - av["position_y"].to_numpy())
    assert np.allclose(d, AV2_EGO_REAR_AXLE_TO_CENTER, atol=1e-6)
    other = df[df["track_id"] == forecasting.tracks.ids[0]].sort_values("timestep")
    a = 0
    k = other["timestep"].to_numpy()
    assert np.allclose(forecasting.tracks.vx[a, k], other["velocity_x"].to_numpy())
    assert forecasting.tracks.valid[a].sum() == len(k)


# ---------------------------------------------------------------------------------------------- bad input
def _copy_log(tmp_path: Path) -> Path:
    dst = tmp_path / SENSOR_LOGS[1].name
    shutil.copytree(SENSOR_LOGS[1], dst)
    for p in dst.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    return dst


def test_truncated_feather_is_refused(tmp_path):
    log = _copy_log(tmp_path)
    f = log / "annotations.feather"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ScenarioError, match="annotations.feather.*corrupt or truncated"):
        read_av2_sensor(log)


def test_missing_column_is_refused(tmp_path):
    log = _copy_log(tmp_path)
    f = log / "city_SE3_egovehicle.feather"
    pd.read_feather(f).drop(columns=["qz"]).to_feather(f)
    with pytest.raises(ScenarioError, match="city_SE3_egovehicle.feather: missing column.*qz"):
        read_av2_sensor(log)


def test_map_json_missing_key_is_refused(tmp_path):
    log = _copy_log(tmp_path)
    f = next((log / "map").glob("log_map_archive_*.json"))
    m = json.loads(f.read_text())
    del m["drivable_areas"]
    f.write_text(json.dumps(m))
    with pytest.raises(ScenarioError, match=f"{f.name}.*drivable_areas"):
        read_av2_sensor(log)
    m = json.loads(next((SENSOR_LOGS[1] / "map").glob("log_map_archive_*.json")).read_text())
    del next(iter(m["lane_segments"].values()))["right_lane_boundary"]
    f.write_text(json.dumps(m))
    with pytest.raises(ScenarioError, match="lane segment .* has no .right_lane_boundary"):
        read_av2_map(f)


def test_missing_map_file_is_refused(tmp_path):
    log = _copy_log(tmp_path)
    for f in (log / "map").glob("log_map_archive_*.json"):
        f.unlink()
    with pytest.raises(ScenarioError, match="no map file"):
        read_av2_sensor(log)


def test_truncated_parquet_is_refused(tmp_path):
    dst = tmp_path / FORECAST_DIR.name
    shutil.copytree(FORECAST_DIR, dst)
    f = next(dst.glob("scenario_*.parquet"))
    f.chmod(0o644)
    f.write_bytes(f.read_bytes()[:5000])
    with pytest.raises(ScenarioError, match=f"{f.name}.*corrupt or truncated"):
        read_av2_forecasting(dst)


def test_table_files_are_read_through_arrows_own_file(monkeypatch):
    """The root cause of the exit-134 abort below: Arrow must never be handed a Python file object (its IO
    threads would need the GIL to release the buffers they read).  With Python's ``open`` gone, the shipped
    feather and parquet files still read, as the same frames."""
    import builtins

    files = [SENSOR_LOGS[0] / "city_SE3_egovehicle.feather", next(FORECAST_DIR.glob("scenario_*.parquet"))]
    want = [pd.read_feather(files[0]), pd.read_parquet(files[1])]

    def no_open(*args, **kwargs):
        raise AssertionError(f"a Python file object was opened: {args}")

    monkeypatch.setattr(builtins, "open", no_open)
    for f, w in zip(files, want):
        pd.testing.assert_frame_equal(read_table_file(f), w, check_exact=True)


def test_cli_on_a_truncated_feather_exits_1_every_time(tmp_path):
    """`nutruck scenarios list` on a truncated feather prints the reader's error and exits 1 in every run.
    Arrow's read-ahead thread, finishing a read of a Python file object during interpreter shutdown, used to
    abort the process after the message (exit 134, about one run in twelve on a loaded machine): twelve runs,
    two at a time."""
    log = _copy_log(tmp_path)
    f = log / "annotations.feather"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    cmd = [sys.executable, "-m", "nutruck.cli", "scenarios", "list", str(log)]
    for _ in range(6):
        runs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        for p in runs:
            out, err = p.communicate(timeout=300)
            assert p.returncode == 1, (p.returncode, out, err)
            assert f"{f}: cannot read" in out.replace("\n", "") and "corrupt or truncated" in out
            assert "terminate called" not in err and "Traceback" not in out + err
