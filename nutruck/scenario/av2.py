"""Argoverse 2 readers: sensor-dataset logs and motion-forecasting scenarios -> :class:`Scenario`.

Sensor logs (``<log_id>/``): ``annotations*.feather`` holds one 3D box per object and lidar sweep
(``timestamp_ns``, ~10 Hz with a few ms of jitter) **in the ego-vehicle frame**;
``city_SE3_egovehicle.feather`` holds the ego pose in the city frame at ~200 Hz; ``map/log_map_archive_*.json``
holds the local vector map (lane segments with 3D boundaries, drivable areas, pedestrian crossings).

* every box goes to the city frame through the ego pose with the nearest timestamp,
  ``p_city = R_ego p_ego + t_ego`` and ``R_box,city = R_ego R_box`` (full 3D rotations; ``x, y`` and the yaw
  of the rotated box are kept);
* the AV2 ego-vehicle frame has its origin at the centre of the **rear axle**; the ego box centre is
  ``AV2_EGO_REAR_AXLE_TO_CENTER`` ahead of it along the heading;
* everything is resampled onto the uniform 10 Hz grid starting at the first sweep
  (:func:`nutruck.scenario.common.interp_track`, headings unwrapped first); a track's first and last samples
  are held for up to half a step so that sweep jitter does not drop its end points;
* velocities are central differences of the resampled box centres (the sensor data has none).

Forecasting scenarios (``<scenario_id>/``): ``scenario_<id>.parquet`` holds 110 steps at 10 Hz of
``position_x/y``, ``heading`` and ``velocity_x/y`` per track, the ego being track ``AV`` (also at the rear
axle: it is the ego pose); ``log_map_archive_<id>.json`` is the same map format plus lane centrelines.  The
format has no box sizes: :data:`FORECASTING_DIMENSIONS` gives documented defaults per object type.

Both map formats carry no speed limits (every lane gets ``DEFAULT_SPEED_LIMITS[lane_type]``, flagged as a
default), no traffic lights, no lane groups and no intersection polygons; :func:`read_av2_map` derives
roadblocks from the left/right neighbour relations and intersections from the intersection lanes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import shapely

from . import mapgeom
from .common import (
    centerline_from_boundaries,
    default_window,
    derive_route,
    interp_track,
    lane_polygon,
    read_table_file,
    unwrap_heading,
    velocity_from_positions,
)
from .schema import (
    DEFAULT_SPEED_LIMITS,
    DT,
    Area,
    EgoTrack,
    Lane,
    LaneType,
    MapData,
    Metadata,
    ObjectType,
    Scenario,
    ScenarioError,
    Tracks,
    TrafficLights,
    validate,
)

LICENCE = "CC BY-NC-SA 4.0 (Argoverse 2, Argo AI)"

AV2_EGO_LENGTH = 4.877
AV2_EGO_WIDTH = 2.0
AV2_EGO_HEIGHT = 1.473
"""The AV2 vehicle (a Ford Fusion Hybrid), metres: the ``EGO_VEHICLE`` box of ``annotations_with_ego.feather``."""

AV2_EGO_REAR_AXLE_TO_CENTER = 1.425
"""Rear axle to box centre, metres: an estimate.  The Fusion has a 2.85 m wheelbase and a 4.87 m length,
so about 1.01 m of overhang at each end; with equal overhangs the box centre lies half a wheelbase ahead of
the rear axle.  The real value is not published with the data; the error is likely below 0.1 m."""

SENSOR_CATEGORIES: dict[str, ObjectType] = {
    # vehicles (trucks, buses and trailers are vehicles, as in nuPlan)
    **{c: ObjectType.VEHICLE for c in (
        "REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS", "BOX_TRUCK", "TRUCK",
        "TRUCK_CAB", "VEHICULAR_TRAILER", "RAILED_VEHICLE")},
    # two-wheelers and personal-mobility devices (skateboards, scooters, segways), ridden or not: AV2 boxes a
    # device and its rider apart (WHEELED_DEVICE, WHEELED_RIDER), and both move at cycling speeds on the road
    **{c: ObjectType.BICYCLE for c in (
        "BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER")},
    # people, what they push or sit in at walking pace, and animals
    **{c: ObjectType.PEDESTRIAN for c in ("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR", "DOG", "ANIMAL")},
    # static objects
    "CONSTRUCTION_CONE": ObjectType.TRAFFIC_CONE,
    "CONSTRUCTION_BARREL": ObjectType.TRAFFIC_CONE,
    "BOLLARD": ObjectType.BARRIER,
    "SIGN": ObjectType.CZONE_SIGN,
    "STOP_SIGN": ObjectType.CZONE_SIGN,
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": ObjectType.CZONE_SIGN,
    "MESSAGE_BOARD_TRAILER": ObjectType.CZONE_SIGN,
}
"""AV2 sensor-dataset categories -> :class:`ObjectType`; any other category becomes ``GENERIC_OBJECT``.
The ``EGO_VEHICLE`` rows of ``annotations_with_ego.feather`` are the ego itself and are dropped."""

FORECASTING_TYPES: dict[str, ObjectType] = {
    "vehicle": ObjectType.VEHICLE,
    "bus": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "cyclist": ObjectType.BICYCLE,
    "motorcyclist": ObjectType.BICYCLE,
    "riderless_bicycle": ObjectType.BICYCLE,
    "construction": ObjectType.TRAFFIC_CONE,
    "static": ObjectType.GENERIC_OBJECT,
    "background": ObjectType.GENERIC_OBJECT,
    "unknown": ObjectType.GENERIC_OBJECT,
}
"""AV2 forecasting ``object_type`` -> :class:`ObjectType` (unknown strings become ``GENERIC_OBJECT``)."""

FORECASTING_DIMENSIONS: dict[str, tuple[float, float, float]] = {
    "vehicle": (4.5, 1.9, 1.6),
    "bus": (12.0, 2.6, 3.2),
    "pedestrian": (0.6, 0.6, 1.75),
    "cyclist": (1.8, 0.6, 1.7),
    "motorcyclist": (2.1, 0.8, 1.5),
    "riderless_bicycle": (1.8, 0.6, 1.1),
    "construction": (0.5, 0.5, 1.0),
    "static": (1.0, 1.0, 1.0),
    "background": (1.0, 1.0, 1.0),
    "unknown": (1.0, 1.0, 1.0),
}
"""Box sizes (length, width, height, metres) for forecasting tracks, which carry none: typical values per
object type (a mid-size car, a 12 m city bus, ...).  They are estimates, not measurements."""

CITY_CODES = {"PIT": "pittsburgh", "ATX": "austin", "MIA": "miami", "PAO": "palo-alto", "WDC": "washington-dc", "DTW": "detroit"}
"""City codes in AV2 map file names (``..._PIT_city_71109.json``)."""

_ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                       "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_FORECAST_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading",
                     "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "num_timestamps", "city")


# ----------------------------------------------------------------------------------------------- file access
def _read_table(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """A feather or parquet file as a DataFrame holding ``columns``; ScenarioError naming the file otherwise."""
    try:
        df = read_table_file(path)
    except (OSError, pa.ArrowException, ValueError) as e:
        raise ScenarioError(f"{path}: cannot read ({type(e).__name__}: {e}); the file is corrupt or truncated") from e
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ScenarioError(f"{path}: missing column(s) {', '.join(missing)}")
    if df.empty:
        raise ScenarioError(f"{path}: no rows")
    return df


def _key(d: dict, key: str, path: Path, what: str):
    if not isinstance(d, dict) or key not in d:
        raise ScenarioError(f"{path}: {what} has no {key!r}")
    return d[key]


def _section(data: dict, key: str, path: Path) -> dict:
    """A top-level map section (``lane_segments``, ...): a dict of elements by id."""
    sec = _key(data, key, path, "the map")
    if not isinstance(sec, dict):
        raise ScenarioError(f"{path}: {key!r} is a {type(sec).__name__}, expected an object of elements by id")
    return sec


def _xy(points, path: Path, what: str) -> np.ndarray:
    """``[{"x":..,"y":..,"z":..}, ...]`` -> ``(N, 2)`` float64."""
    try:
        arr = np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise ScenarioError(f"{path}: {what} is not a list of x/y points ({e})") from e
    if arr.ndim != 2 or len(arr) < 2 or not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{path}: {what} has fewer than 2 finite points")
    return arr


# ----------------------------------------------------------------------------------------------------- map
def _map_file(folder: Path) -> Path:
    files = sorted(folder.glob("log_map_archive_*.json"))
    if not files:
        raise ScenarioError(f"{folder}: no map file log_map_archive_*.json")
    return files[0]


def map_name_and_city(map_path: Path) -> tuple[str, str]:
    """``(map name, city)`` from an AV2 map file name, e.g. ``('PIT_city_71109', 'pittsburgh')``; the map
    name is the file stem and the city empty when the name carries no city code."""
    m = re.search(r"_([A-Z]{3})_city_(\d+)$", map_path.stem)
    if not m:
        return map_path.stem, ""
    return f"{m.group(1)}_city_{m.group(2)}", CITY_CODES.get(m.group(1), m.group(1).lower())


def _direction(line: np.ndarray) -> np.ndarray:
    d = line[-1] - line[0]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _roadblocks(lanes: dict[str, Lane]) -> dict[str, str]:
    """Lane id -> roadblock id: connected components of the left/right neighbour relation.

    Two neighbouring lanes join only when both are (or both are not) intersection lanes and they point the
    same way (end-to-end directions within 60 degrees): AV2 also names the opposing lane across a centre
    line as a neighbour.  The roadblock id is ``rb_<smallest lane id>`` of the component.
    """
    def joins(lane: Lane, other: Lane) -> bool:
        return other.is_intersection == lane.is_intersection and float(_direction(lane.centerline) @ _direction(other.centerline)) >= 0.5

    neighbors = {l.id: tuple(nb for nb in l.left_neighbors + l.right_neighbors if joins(l, lanes[nb])) for l in lanes.values()}
    return mapgeom.roadblocks_from_adjacency(sorted(lanes, key=_id_key), neighbors, prefix="rb_")


def _id_key(i: str):
    return (0, int(i), "") if i.isdigit() else (1, 0, i)


def _intersections(lanes: dict[str, Lane]) -> list[Area]:
    """Intersection polygons: the union of the intersection lanes' polygons, one area per connected piece."""
    polys = [shapely.Polygon(l.polygon).buffer(0) for l in lanes.values() if l.is_intersection and len(l.polygon) >= 3]
    if not polys:
        return []
    union = shapely.union_all([p.buffer(0.05) for p in polys if not p.is_empty])
    parts = list(union.geoms) if hasattr(union, "geoms") else [union]
    parts = sorted((p for p in parts if p.area > 1.0), key=lambda p: (round(p.centroid.x, 3), round(p.centroid.y, 3)))
    return [Area(f"intersection_{k}", np.asarray(p.exterior.coords)[:-1, :2]) for k, p in enumerate(parts)]


def read_av2_map(map_path: Path, name: str = "") -> MapData:
    """An AV2 ``log_map_archive_*.json`` as :class:`MapData`.

    Lanes keep their AV2 ids (as strings); centrelines are the file's own where it has them (forecasting
    maps), else the mean of the boundaries (sensor maps).  Relations pointing at lanes outside this local
    map are dropped.  Lanes with ``is_intersection`` are lane connectors.  Speed limits are the per-type
    defaults, flagged ``speed_limit_is_default``.
    """
    if not map_path.exists():
        raise ScenarioError(f"{map_path}: map file missing")
    try:
        data = json.loads(map_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ScenarioError(f"{map_path}: cannot parse the map JSON ({e})") from e
    segs = _section(data, "lane_segments", map_path)
    raw: list[tuple[str, dict]] = []
    for key, seg in segs.items():
        raw.append((str(_key(seg, "id", map_path, f"lane segment {key}")), seg))
    ids = {i for i, _ in raw}

    def refs(values) -> tuple[str, ...]:
        if values is None:
            return ()
        values = values if isinstance(values, list) else [values]
        return tuple(str(v) for v in values if v is not None and str(v) in ids)

    lanes: dict[str, Lane] = {}
    for lane_id, seg in sorted(raw, key=lambda r: _id_key(r[0])):
        what = f"lane segment {lane_id}"
        left = _xy(_key(seg, "left_lane_boundary", map_path, what), map_path, f"{what} left_lane_boundary")
        right = _xy(_key(seg, "right_lane_boundary", map_path, what), map_path, f"{what} right_lane_boundary")
        lane_type_name = _key(seg, "lane_type", map_path, what)
        try:
            lane_type = LaneType[lane_type_name]
        except KeyError:
            raise ScenarioError(f"{map_path}: {what} has unknown lane_type {lane_type_name!r}") from None
        if "centerline" in seg:
            center = _xy(seg["centerline"], map_path, f"{what} centerline")
        else:
            center = centerline_from_boundaries(left, right)
        is_int = bool(_key(seg, "is_intersection", map_path, what))
        lanes[lane_id] = Lane(
            id=lane_id, centerline=center, left_boundary=left, right_boundary=right,
            polygon=lane_polygon(left, right),
            speed_limit=DEFAULT_SPEED_LIMITS[lane_type], speed_limit_is_default=True, lane_type=lane_type,
            is_connector=is_int, is_intersection=is_int,
            predecessors=refs(_key(seg, "predecessors", map_path, what)),
            successors=refs(_key(seg, "successors", map_path, what)),
            left_neighbors=refs(_key(seg, "left_neighbor_id", map_path, what)),
            right_neighbors=refs(_key(seg, "right_neighbor_id", map_path, what)),
        )
    for lane_id, rb in _roadblocks(lanes).items():
        lanes[lane_id].roadblock_id = rb

    drivable = []
    for key, area in _section(data, "drivable_areas", map_path).items():
        aid = str(_key(area, "id", map_path, f"drivable area {key}"))
        drivable.append(Area(aid, _xy(_key(area, "area_boundary", map_path, f"drivable area {aid}"), map_path, f"drivable area {aid}")))
    crosswalks = []
    for key, pc in _section(data, "pedestrian_crossings", map_path).items():
        cid = str(_key(pc, "id", map_path, f"pedestrian crossing {key}"))
        e1 = _xy(_key(pc, "edge1", map_path, f"pedestrian crossing {cid}"), map_path, f"pedestrian crossing {cid} edge1")
        e2 = _xy(_key(pc, "edge2", map_path, f"pedestrian crossing {cid}"), map_path, f"pedestrian crossing {cid} edge2")
        crosswalks.append(Area(cid, np.concatenate([e1, e2[::-1]])))
    drivable.sort(key=lambda a: _id_key(a.id))
    crosswalks.sort(key=lambda a: _id_key(a.id))
    return MapData(lanes=lanes, drivable_areas=drivable, crosswalks=crosswalks, intersections=_intersections(lanes), name=name)


# -------------------------------------------------------------------------------------------------- frames
def quat_to_rotation(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` from unit quaternions ``(N,)`` (scalar first; normalised here)."""
    n = np.sqrt(qw**2 + qx**2 + qy**2 + qz**2)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _yaw(rot: np.ndarray) -> np.ndarray:
    """Yaw ``(N,)`` of rotation matrices ``(N, 3, 3)``: the heading of the rotated x axis in the x-y plane."""
    return np.arctan2(rot[:, 1, 0], rot[:, 0, 0])


def _resample(times_s: np.ndarray, values: np.ndarray, grid_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`interp_track` with the first and last sample held for half a step (sweep-time jitter)."""
    times_s = np.concatenate([[times_s[0] - 0.5 * DT], times_s, [times_s[-1] + 0.5 * DT]])
    values = np.concatenate([values[:1], values, values[-1:]])
    return interp_track(times_s, values, grid_s)


def _centre_from_rear_axle(x, y, heading, d: float):
    return x + d * np.cos(heading), y + d * np.sin(heading)


def _ego_track(x, y, heading, valid, vx=None, vy=None) -> EgoTrack:
    """The AV2 ego from rear-axle poses ``(T,)``: box centre, unwrapped heading, centre velocity.

    Without source velocities the centre velocity is differenced from the centre positions; with them (rear
    axle, forecasting) it gains the yaw-rate term ``omega x r`` of the lever arm to the centre.
    """
    heading = unwrap_heading(heading, valid)
    cx, cy = _centre_from_rear_axle(x, y, heading, AV2_EGO_REAR_AXLE_TO_CENTER)
    if vx is None:
        cvx, cvy = velocity_from_positions(cx, cy, valid)
    else:
        omega, _ = velocity_from_positions(heading, heading, valid)
        d = AV2_EGO_REAR_AXLE_TO_CENTER
        cvx, cvy = vx - omega * d * np.sin(heading), vy + omega * d * np.cos(heading)
    zero = ~valid
    for a in (cx, cy, heading, cvx, cvy):
        a[zero] = 0.0
    return EgoTrack(cx, cy, heading, cvx, cvy, valid.copy(), AV2_EGO_LENGTH, AV2_EGO_WIDTH, AV2_EGO_HEIGHT,
                    AV2_EGO_REAR_AXLE_TO_CENTER)


def _finish(sid: str, map_data: MapData, tracks: Tracks, ego: EgoTrack, start_time_us: int, metadata: Metadata) -> Scenario:
    """Window, route over the window, goal = the ego's last valid pose; validated."""
    T = len(ego.x)
    start, steps = default_window(T)
    last = int(np.flatnonzero(ego.valid)[-1])
    s = Scenario(
        id=sid, map=map_data, tracks=tracks, ego=ego, traffic_lights=TrafficLights.empty(T),
        route=derive_route(ego, map_data, start=start),
        goal=np.array([ego.x[last], ego.y[last], ego.heading[last]]),
        start_time_us=start_time_us, sim_start_index=start, sim_num_steps=steps, metadata=metadata,
    )
    return validate(s)


# ------------------------------------------------------------------------------------------------- sensor
def _annotation_file(log_dir: Path) -> Path:
    files = sorted(log_dir.glob("annotations*.feather"))
    if not files:
        raise ScenarioError(f"{log_dir}: no annotations*.feather")
    plain = log_dir / "annotations.feather"
    return plain if plain in files else files[0]


def read_av2_sensor(log_dir: Path) -> list[Scenario]:
    """One scenario per AV2 sensor log folder: id ``av2-sensor:<log_id>``, ~156 steps for a 15.5 s log."""
    log_dir = Path(log_dir)
    log_id = log_dir.name
    ann_path = _annotation_file(log_dir)
    pose_path = log_dir / "city_SE3_egovehicle.feather"
    if not pose_path.exists():
        raise ScenarioError(f"{pose_path}: ego pose file missing")
    ann = _read_table(ann_path, _ANNOTATION_COLUMNS)
    poses = _read_table(pose_path, _POSE_COLUMNS).sort_values("timestamp_ns", kind="stable")
    map_path = _map_file(log_dir / "map")
    map_name, city = map_name_and_city(map_path)
    map_data = read_av2_map(map_path, name=map_name)

    ann = ann[ann["category"] != "EGO_VEHICLE"]
    if ann.empty:
        raise ScenarioError(f"{ann_path}: no annotated objects besides the ego")
    sweep_ns = np.unique(ann["timestamp_ns"].to_numpy(np.int64))
    t0_ns = int(sweep_ns[0])
    num_steps = int(np.floor((sweep_ns[-1] - t0_ns) * 1e-9 / DT + 0.5)) + 1
    grid = np.arange(num_steps) * DT

    # the ego: rear-axle poses at ~200 Hz -> 10 Hz grid
    pose_ns = poses["timestamp_ns"].to_numpy(np.int64)
    pose_rot = quat_to_rotation(*(poses[c].to_numpy(np.float64) for c in ("qw", "qx", "qy", "qz")))
    pose_t = poses[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64)
    if pose_ns[0] > sweep_ns[0] + 50_000_000 or pose_ns[-1] < sweep_ns[-1] - 50_000_000:
        raise ScenarioError(f"{pose_path}: ego poses cover {pose_ns[0]}..{pose_ns[-1]} ns, not the annotated "
                            f"sweeps {sweep_ns[0]}..{sweep_ns[-1]} ns")
    pose_s = (pose_ns - t0_ns) * 1e-9
    pose_yaw = np.unwrap(_yaw(pose_rot))
    ego_vals, ego_valid = _resample(pose_s, np.column_stack([pose_t[:, :2], pose_yaw]), grid)
    ego = _ego_track(ego_vals[:, 0], ego_vals[:, 1], ego_vals[:, 2], ego_valid)

    # the boxes: ego frame -> city frame through the nearest ego pose
    ts = ann["timestamp_ns"].to_numpy(np.int64)
    j = np.clip(np.searchsorted(pose_ns, ts), 1, len(pose_ns) - 1)
    j = np.where(np.abs(pose_ns[j - 1] - ts) <= np.abs(pose_ns[j] - ts), j - 1, j)
    box_rot = quat_to_rotation(*(ann[c].to_numpy(np.float64) for c in ("qw", "qx", "qy", "qz")))
    box_t = ann[["tx_m", "ty_m", "tz_m"]].to_numpy(np.float64)
    city_t = np.einsum("nij,nj->ni", pose_rot[j], box_t) + pose_t[j]
    city_yaw = _yaw(pose_rot[j] @ box_rot)
    sizes = ann[["length_m", "width_m", "height_m"]].to_numpy(np.float64)
    if not (np.all(np.isfinite(city_t)) and np.all(np.isfinite(city_yaw)) and np.all(np.isfinite(sizes))):
        raise ScenarioError(f"{ann_path}: non-finite box values")

    track_codes, track_ids = pd.factorize(ann["track_uuid"], sort=True)
    categories = ann["category"].to_numpy()
    t_s = (ts - t0_ns) * 1e-9
    A = len(track_ids)
    arrays = {f: np.zeros((A, num_steps)) for f in ("x", "y", "heading", "length", "width", "height")}
    valid = np.zeros((A, num_steps), bool)
    source_types: list[str] = []
    order = np.lexsort((t_s, track_codes))
    bounds = np.searchsorted(track_codes[order], np.arange(A + 1))
    for a in range(A):  # once per track at load time
        rows = order[bounds[a]:bounds[a + 1]]
        vals = np.column_stack([city_t[rows, :2], np.unwrap(city_yaw[rows]), sizes[rows]])
        out, ok = _resample(t_s[rows], vals, grid)
        for k, f in enumerate(("x", "y", "heading", "length", "width", "height")):
            arrays[f][a] = out[:, k]
        valid[a] = ok
        source_types.append(str(categories[rows[0]]))
    arrays["heading"] = unwrap_heading(arrays["heading"], valid)
    vx, vy = velocity_from_positions(arrays["x"], arrays["y"], valid)
    tracks = Tracks(
        ids=[str(t) for t in track_ids],
        types=np.array([SENSOR_CATEGORIES.get(c, ObjectType.GENERIC_OBJECT) for c in source_types], np.int8),
        source_types=source_types, vx=vx, vy=vy, valid=valid, **arrays,
    )
    meta = Metadata(source="av2-sensor", scene_id=log_id, city=city, licence=LICENCE, log_name=log_id,
                    extra={"map_file": map_path.name, "annotation_file": ann_path.name})
    return [_finish(f"av2-sensor:{log_id}", map_data, tracks, ego, t0_ns // 1000, meta)]


# -------------------------------------------------------------------------------------------- forecasting
def read_av2_forecasting(scenario_dir: Path) -> list[Scenario]:
    """The AV2 motion-forecasting scenario in ``scenario_dir``: id ``av2-forecasting:<scenario_id>``, 110 steps."""
    scenario_dir = Path(scenario_dir)
    files = sorted(scenario_dir.glob("scenario_*.parquet"))
    if not files:
        raise ScenarioError(f"{scenario_dir}: no scenario_*.parquet")
    path = files[0]
    df = _read_table(path, _FORECAST_COLUMNS)
    scenario_id = str(df["scenario_id"].iloc[0])
    num_steps = int(df["num_timestamps"].iloc[0])
    step = df["timestep"].to_numpy(np.int64)
    if num_steps < 2 or step.min() < 0 or step.max() >= num_steps:
        raise ScenarioError(f"{path}: timesteps {step.min()}..{step.max()} outside num_timestamps={num_steps}")
    map_path = _map_file(scenario_dir)
    city = str(df["city"].iloc[0])
    map_id = str(df["map_id"].iloc[0]) if "map_id" in df.columns else ""
    code = {v: k for k, v in CITY_CODES.items()}.get(city, city.upper()[:3])
    map_data = read_av2_map(map_path, name=f"{code}_city_{map_id}" if map_id else map_path.stem)

    codes, ids = pd.factorize(df["track_id"], sort=True)
    A = len(ids)
    if df.duplicated(["track_id", "timestep"]).any():
        raise ScenarioError(f"{path}: a track has two rows for one timestep")
    fields = {"x": "position_x", "y": "position_y", "heading": "heading", "vx": "velocity_x", "vy": "velocity_y"}
    arr = {f: np.zeros((A, num_steps)) for f in fields}
    for f, col in fields.items():
        v = df[col].to_numpy(np.float64)
        if not np.all(np.isfinite(v)):
            raise ScenarioError(f"{path}: non-finite {col}")
        arr[f][codes, step] = v
    valid = np.zeros((A, num_steps), bool)
    valid[codes, step] = True
    obj_type = df.groupby("track_id", sort=True)["object_type"].first().reindex(ids).to_numpy()

    ids = [str(i) for i in ids]
    if "AV" not in ids:
        raise ScenarioError(f"{path}: no ego track 'AV'")
    e = ids.index("AV")
    ego = _ego_track(arr["x"][e].copy(), arr["y"][e].copy(), arr["heading"][e], valid[e],
                     arr["vx"][e].copy(), arr["vy"][e].copy())
    keep = np.array([i != e for i in range(A)], bool)
    heading = unwrap_heading(arr["heading"], valid)
    dims = np.array([FORECASTING_DIMENSIONS.get(str(t), FORECASTING_DIMENSIONS["unknown"]) for t in obj_type]).reshape(A, 3)
    size = {f: np.where(valid, dims[:, k:k + 1], 0.0) for k, f in enumerate(("length", "width", "height"))}
    tracks = Tracks(
        ids=ids, types=np.array([FORECASTING_TYPES.get(str(t), ObjectType.GENERIC_OBJECT) for t in obj_type], np.int8),
        source_types=[str(t) for t in obj_type], x=arr["x"], y=arr["y"], heading=heading, vx=arr["vx"], vy=arr["vy"],
        valid=valid, **size,
    ).select(keep)
    start_us = int(df["start_timestamp"].iloc[0]) // 1000
    extra = {"map_file": map_path.name, "map_id": map_id}
    if "focal_track_id" in df.columns:
        extra["focal_track_id"] = str(df["focal_track_id"].iloc[0])
    meta = Metadata(source="av2-forecasting", scene_id=scenario_id, city=city, licence=LICENCE, log_name=scenario_id, extra=extra)
    return [_finish(f"av2-forecasting:{scenario_id}", map_data, tracks, ego, start_us, meta)]
