"""Reader for ScenarioNet pickles (``sd_*.pkl``): one scenario per file.

ScenarioNet stores a scene as a pickled plain ``dict`` of numpy arrays (``tracks``, ``map_features``,
``dynamic_map_states``, ``metadata``, ``length``); the shipped files are nuScenes-mini scenes, but the same
format carries Waymo, nuPlan and others.  A pickle can run code when loaded, so :func:`safe_load` uses an
allow-list unpickler: numpy array reconstruction and plain containers only.

What the format lacks and how it is derived (details and thresholds in ``docs/data.md``):

* lane connectivity, neighbours and roadblocks: geometric (:mod:`nutruck.scenario.mapgeom`) unless the file
  has ``entry_lanes`` / ``exit_lanes`` / neighbour lists of its own;
* lane boundaries: the centreline offset by half the lane width, the width being the lane polygon's area
  over the centreline length (connectors, which have no polygon, take their neighbours' width);
* drivable area: the even-odd region of the closed ``boundary_*`` rings (the nuScenes converter writes the
  outline of nuScenes' drivable area there), else the union of the lane polygons;
* speed limits: the nuScenes converter writes a placeholder (100 km/h on connectors), so nuScenes lanes get
  ``DEFAULT_SPEED_LIMITS`` with ``speed_limit_is_default=True``;
* the ego: the nuScenes converter records the rear-axle pose and swaps the ego's length and width; the box
  centre is moved forward by :data:`NUSCENES_REAR_AXLE_TO_CENTER` and the larger extent is the length.
"""

from __future__ import annotations

import datetime as _dt
import pickle
from pathlib import Path

import numpy as np

from . import mapgeom
from .common import default_window, derive_route, unwrap_heading, velocity_from_positions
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
    StopLine,
    Tracks,
    TrafficLights,
    TrafficLightState,
    validate,
)

LICENCE = "CC BY-NC-SA 4.0 (nuScenes)"

NUSCENES_REAR_AXLE_TO_CENTER = 1.385
"""Renault Zoe (the nuScenes ego): half its 4.084 m length minus its 0.657 m rear overhang, metres."""

DRIVABLE_MARGIN_M = 30.0
"""The drivable area from the boundary rings is cropped to the lanes' bounding box grown by this (the rings
outline whole city districts, far beyond the converter's 500 m lane crop)."""

DEFAULT_LANE_WIDTH = 3.5
"""Lane width (m) where neither the lane nor its neighbours give one."""

TYPE_MAP = {
    "VEHICLE": ObjectType.VEHICLE,
    "PEDESTRIAN": ObjectType.PEDESTRIAN,
    "CYCLIST": ObjectType.BICYCLE,
    "TRAFFIC_CONE": ObjectType.TRAFFIC_CONE,
    "TRAFFIC_BARRIER": ObjectType.BARRIER,
    "TRAFFIC_OBJECT": ObjectType.GENERIC_OBJECT,
    "OTHER": ObjectType.GENERIC_OBJECT,
    "UNSET": ObjectType.GENERIC_OBJECT,
}
"""ScenarioNet (MetaDrive) object types -> :class:`ObjectType`; anything else is a generic object."""

LANE_TYPES = {
    "LANE_SURFACE_STREET": LaneType.VEHICLE,
    "LANE_SURFACE_UNSTRUCTURE": LaneType.VEHICLE,
    "LANE_FREEWAY": LaneType.VEHICLE,
    "LANE_UNKNOWN": LaneType.VEHICLE,
    "LANE_BIKE_LANE": LaneType.BIKE,
}

PLACEHOLDER_SPEED_LIMIT_DATASETS = {"nuscenes"}
"""Datasets whose converter writes a made-up speed limit (nuScenes maps have none)."""

LIGHT_STATES = (
    ("STOP", TrafficLightState.RED),
    ("RED", TrafficLightState.RED),
    ("CAUTION", TrafficLightState.YELLOW),
    ("YELLOW", TrafficLightState.YELLOW),
    ("GO", TrafficLightState.GREEN),
    ("GREEN", TrafficLightState.GREEN),
)
"""Substrings of Waymo / MetaDrive light-state names, checked in order (``LANE_STATE_ARROW_STOP`` -> RED)."""


# --------------------------------------------------------------------------------------------------- loading
class _AllowListUnpickler(pickle.Unpickler):
    """Resolves only the globals that numpy arrays and plain containers need; refuses everything else."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),  # protocol 5 arrays
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("builtins", "bytearray"),
        ("builtins", "complex"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),  # protocol-2 pickles spell bytes as _codecs.encode(str, 'latin1')
    }

    def __init__(self, file, path: Path):
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str):
        if (module if module != "__builtin__" else "builtins", name) in self.ALLOWED:  # protocol 2 spells it __builtin__
            return super().find_class(module, name)
        raise ScenarioError(f"{self.path}: refused to unpickle global {module}.{name} (only numpy arrays and plain containers are allowed)")


def safe_load(path: Path) -> dict:
    """Unpickle ``path`` allowing numpy arrays and plain containers only; anything else raises ScenarioError."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = _AllowListUnpickler(f, path).load()
    except ScenarioError:
        raise
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read: {e}") from e
    except Exception as e:  # truncated or corrupt: EOFError, UnpicklingError, ValueError, ...
        raise ScenarioError(f"{path}: not a readable ScenarioNet pickle ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a ScenarioNet pickle holds a dict, found {type(data).__name__}")
    return data


def _require(d: dict, key: str, path: Path, where: str = "") -> object:
    if not isinstance(d, dict) or key not in d:
        raise ScenarioError(f"{path}: missing {where}{key!r}")
    return d[key]


# --------------------------------------------------------------------------------------------------- reader
def read_scenarionet(path: Path) -> list[Scenario]:
    """The scenario of one ScenarioNet pickle ``path`` (a list, like every reader)."""
    path = Path(path)
    data = safe_load(path)
    meta = _require(data, "metadata", path)
    tracks_raw = _require(data, "tracks", path)
    features = _require(data, "map_features", path)
    num_steps = int(_require(data, "length", path))
    sdc_id = str(_require(meta, "sdc_id", path, "metadata."))
    if sdc_id not in tracks_raw:
        raise ScenarioError(f"{path}: the ego track {sdc_id!r} (metadata.sdc_id) is not among the tracks")
    rate = float(meta.get("sample_rate", DT))
    if abs(rate - DT) > 1e-6:
        raise ScenarioError(f"{path}: sample_rate {rate} s; only {DT:g} s ScenarioNet files are supported")
    dataset = str(meta.get("dataset", ""))
    scene = str(meta.get("scenario_id") or meta.get("id") or data.get("id") or path.stem)

    try:
        map_data, drivable_source = _read_map(features, dataset, str(meta.get("map", "")), path)
        arrays = {k: _track_arrays(v, num_steps, k, path) for k, v in tracks_raw.items()}
    except ScenarioError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ScenarioError(f"{path}: malformed ScenarioNet content ({type(e).__name__}: {e})") from e

    ego = _ego(arrays[sdc_id], dataset, path)
    others = [k for k in tracks_raw if k != sdc_id and arrays[k]["valid"].any()]
    tracks = _tracks(others, tracks_raw, arrays, num_steps)
    lights = _traffic_lights(data.get("dynamic_map_states") or {}, num_steps, map_data, path)

    start, steps = default_window(num_steps)
    route = derive_route(ego, map_data, start=start)
    last = int(np.flatnonzero(ego.valid)[-1])
    goal = np.array([ego.x[last], ego.y[last], ego.heading[last]])
    scenario = Scenario(
        id=f"scenarionet:{scene}",
        map=map_data,
        tracks=tracks,
        ego=ego,
        traffic_lights=lights,
        route=route,
        goal=goal,
        start_time_us=_start_time_us(meta),
        sim_start_index=start,
        sim_num_steps=steps,
        metadata=Metadata(
            source="scenarionet",
            scene_id=scene,
            city=str(meta.get("map", "")),
            licence=LICENCE if dataset in ("nuscenes", "") else f"see the {dataset} licence",
            ego_track_id="ego",
            log_name=path.stem,
            extra={
                "dataset": dataset,
                "scenario_token": str(meta.get("scenario_token", "")),
                "version": str(data.get("version", "")),
                "file": path.name,
                "drivable_area": drivable_source,
                "speed_limits": "default" if dataset in PLACEHOLDER_SPEED_LIMIT_DATASETS else "source",
            },
        ),
    )
    return [validate(scenario)]


def _start_time_us(meta: dict) -> int:
    """Midnight UTC of the recording date (the pickle keeps no clock time), else 0."""
    try:
        day = _dt.date.fromisoformat(str(meta["date"]))
    except (KeyError, ValueError):
        return 0
    return int(_dt.datetime(day.year, day.month, day.day, tzinfo=_dt.timezone.utc).timestamp()) * 1_000_000


# --------------------------------------------------------------------------------------------------- tracks
def _track_arrays(track: dict, num_steps: int, tid: str, path: Path) -> dict[str, np.ndarray]:
    state = _require(track, "state", path, f"tracks[{tid!r}].")
    out = {}
    for key, cols in (("position", 2), ("heading", 0), ("valid", 0), ("length", 0), ("width", 0), ("height", 0)):
        arr = np.asarray(_require(state, key, path, f"tracks[{tid!r}].state."), dtype=np.float64)
        arr = arr.reshape(arr.shape[0], -1) if arr.ndim > 1 else arr
        if arr.shape[0] != num_steps:
            raise ScenarioError(f"{path}: tracks[{tid!r}].state.{key} has {arr.shape[0]} steps, the scene {num_steps}")
        out[key] = arr[:, :cols] if cols else arr.reshape(num_steps, -1)[:, 0]
    valid = out.pop("valid") > 0.5
    pos = out.pop("position")
    out.update(x=pos[:, 0], y=pos[:, 1], valid=valid)
    for k in ("x", "y", "heading", "length", "width", "height"):
        bad = valid & ~np.isfinite(out[k])
        if bad.any():
            raise ScenarioError(f"{path}: tracks[{tid!r}] has non-finite {k} at step {int(np.flatnonzero(bad)[0])}")
        out[k] = np.where(valid, out[k], 0.0)
    return out


def _ego(a: dict[str, np.ndarray], dataset: str, path: Path) -> EgoTrack:
    valid = a["valid"]
    if not valid.any():
        raise ScenarioError(f"{path}: the ego track has no valid step")
    heading = unwrap_heading(a["heading"][None], valid[None])[0]
    dims = np.stack([a["length"][valid], a["width"][valid]])
    length, width = float(np.median(dims.max(axis=0))), float(np.median(dims.min(axis=0)))
    height = float(np.median(a["height"][valid]))
    x, y = a["x"].copy(), a["y"].copy()
    rear_to_center = NUSCENES_REAR_AXLE_TO_CENTER if dataset == "nuscenes" else 0.0
    x[valid] += rear_to_center * np.cos(heading[valid])
    y[valid] += rear_to_center * np.sin(heading[valid])
    vx, vy = velocity_from_positions(x[None], y[None], valid[None])
    return EgoTrack(x=x, y=y, heading=heading, vx=vx[0], vy=vy[0], valid=valid.copy(), length=length, width=width,
                    height=height, rear_axle_to_center=rear_to_center)


def _tracks(ids: list[str], raw: dict, arrays: dict, num_steps: int) -> Tracks:
    if not ids:
        return Tracks.empty(num_steps)
    st = {k: np.stack([arrays[i][k] for i in ids]) for k in ("x", "y", "heading", "length", "width", "height", "valid")}
    heading = unwrap_heading(st["heading"], st["valid"])
    vx, vy = velocity_from_positions(st["x"], st["y"], st["valid"])
    types = np.array([TYPE_MAP.get(str(raw[i].get("type", "")), ObjectType.GENERIC_OBJECT) for i in ids], np.int8)
    source_types = [str((raw[i].get("metadata") or {}).get("type") or raw[i].get("type", "")) for i in ids]
    return Tracks(ids=[str(i) for i in ids], types=types, source_types=source_types, x=st["x"], y=st["y"],
                  heading=heading, vx=vx, vy=vy, length=st["length"], width=st["width"], height=st["height"],
                  valid=st["valid"])


# --------------------------------------------------------------------------------------------------- map
def _ids(value) -> tuple[str, ...]:
    if value is None:
        return ()
    return tuple(str(v) for v in np.asarray(value).ravel().tolist())


def _read_map(features: dict, dataset: str, map_name: str, path: Path) -> tuple[MapData, str]:
    """The map and how its drivable area was obtained (``boundary rings`` or ``lane polygon union``)."""
    lanes_raw = {str(k): v for k, v in features.items() if str(v.get("type", "")).startswith("LANE")}
    center: dict[str, np.ndarray] = {}
    source_poly: dict[str, np.ndarray] = {}
    for k, v in lanes_raw.items():
        line = mapgeom.dedupe_polyline(np.asarray(_require(v, "polyline", path, f"map_features[{k!r}]."), np.float64))
        if len(line) < 2:
            continue  # a degenerate centreline (one point) cannot be driven; skipped
        center[k] = line
        if v.get("polygon") is not None and len(v["polygon"]) >= 3:
            source_poly[k] = np.asarray(v["polygon"], np.float64)[:, :2]
    if not center:
        raise ScenarioError(f"{path}: no lane centrelines in map_features")

    has_topology = any(len(_ids(v.get("exit_lanes"))) or len(_ids(v.get("entry_lanes"))) for v in lanes_raw.values())
    if has_topology:
        succ = {k: tuple(i for i in _ids(lanes_raw[k].get("exit_lanes")) if i in center) for k in center}
        pred = {k: tuple(i for i in _ids(lanes_raw[k].get("entry_lanes")) if i in center) for k in center}
    else:
        succ, pred = mapgeom.connect_by_endpoints(center)

    widths = _lane_widths(center, source_poly, succ, pred)
    has_neighbors = any(len(_ids(v.get("left_neighbor"))) or len(_ids(v.get("right_neighbor"))) for v in lanes_raw.values())
    if has_neighbors:
        left = {k: tuple(i for i in _neighbor_ids(lanes_raw[k].get("left_neighbor")) if i in center) for k in center}
        right = {k: tuple(i for i in _neighbor_ids(lanes_raw[k].get("right_neighbor")) if i in center) for k in center}
    else:
        exclude = {k: set(succ[k]) | set(pred[k]) for k in center}
        left, right = mapgeom.lateral_neighbors(center, widths, exclude)
    ids = list(center)
    roadblock = mapgeom.roadblocks_from_adjacency(ids, {k: left[k] + right[k] for k in ids})

    any_polygon = bool(source_poly)
    placeholder = dataset in PLACEHOLDER_SPEED_LIMIT_DATASETS
    lanes: dict[str, Lane] = {}
    for k in ids:
        v = lanes_raw[k]
        lane_type = LANE_TYPES.get(str(v["type"]), LaneType.VEHICLE)
        lb = mapgeom.offset_polyline(center[k], 0.5 * widths[k])
        rb = mapgeom.offset_polyline(center[k], -0.5 * widths[k])
        poly = source_poly.get(k)
        if poly is None:
            poly = np.concatenate([lb, rb[::-1]])
        limit, is_default = _speed_limit(v, lane_type, placeholder)
        connector = any_polygon and k not in source_poly  # nuScenes lane connectors come without a polygon
        lanes[k] = Lane(
            id=k, centerline=center[k], left_boundary=lb, right_boundary=rb, polygon=poly, speed_limit=limit,
            speed_limit_is_default=is_default, lane_type=lane_type, is_connector=connector, is_intersection=connector,
            predecessors=pred[k], successors=succ[k], left_neighbors=left[k], right_neighbors=right[k],
            roadblock_id=roadblock[k],
        )

    rings = [mapgeom.dedupe_polyline(np.asarray(v["polyline"], np.float64)) for k, v in features.items()
             if str(k).startswith("boundary_") and v.get("polyline") is not None and len(v["polyline"]) >= 4]
    closed = [r for r in rings if np.linalg.norm(r[0] - r[-1]) < 1e-3]
    explicit = [np.asarray(v["polygon"], np.float64)[:, :2] for v in features.values()
                if str(v.get("type", "")) == "DRIVEWAY" and v.get("polygon") is not None]
    if closed:
        pts = np.concatenate([l.polygon for l in lanes.values()])
        crop = (*(pts.min(axis=0) - DRIVABLE_MARGIN_M), *(pts.max(axis=0) + DRIVABLE_MARGIN_M))
        drivable = mapgeom.even_odd_region(closed, crop) + explicit
        drivable_source = "boundary rings"
    else:
        drivable = mapgeom.union_without_holes([l.polygon for l in lanes.values()] + explicit)
        drivable_source = "lane polygon union"
    crosswalks = [Area(str(k), np.asarray(v["polygon"], np.float64)[:, :2]) for k, v in features.items()
                  if str(v.get("type", "")) == "CROSSWALK" and v.get("polygon") is not None and len(v["polygon"]) >= 3]
    stop_lines = [_stop_sign(str(k), v) for k, v in features.items() if str(v.get("type", "")) == "STOP_SIGN" and "position" in v]
    return MapData(
        lanes=lanes,
        drivable_areas=[Area(f"drivable-{i}", r) for i, r in enumerate(drivable)],
        crosswalks=crosswalks,
        stop_lines=[s for s in stop_lines if s is not None],
        name=map_name,
    ), drivable_source


def _neighbor_ids(value) -> tuple[str, ...]:
    """Waymo-style neighbour lists hold dicts with ``feature_id``; plain id lists are taken as they are."""
    if value is None:
        return ()
    items = value if isinstance(value, (list, tuple)) else np.asarray(value).ravel().tolist()
    return tuple(str(i.get("feature_id", i.get("id", ""))) if isinstance(i, dict) else str(i) for i in items)


def _lane_widths(center, polys, succ, pred) -> dict[str, float]:
    """Width per lane: polygon area over centreline length (clipped to 2-6 m); else neighbours' mean."""
    widths: dict[str, float] = {}
    for k, poly in polys.items():
        length = mapgeom.polyline_length(center[k])
        area = mapgeom.make_valid_polygon(poly).area
        if length > 1.0 and area > 0:
            widths[k] = float(np.clip(area / length, 2.0, 6.0))
    for k in center:
        if k not in widths:
            near = [widths[j] for j in succ[k] + pred[k] if j in widths]
            widths[k] = float(np.mean(near)) if near else DEFAULT_LANE_WIDTH
    return widths


def _speed_limit(v: dict, lane_type: LaneType, placeholder: bool) -> tuple[float, bool]:
    if not placeholder:
        if v.get("speed_limit_mph") is not None and float(v["speed_limit_mph"]) > 0:
            return float(v["speed_limit_mph"]) * 0.44704, False
        if v.get("speed_limit_kmh") is not None and float(v["speed_limit_kmh"]) > 0:
            return float(v["speed_limit_kmh"]) / 3.6, False
    return DEFAULT_SPEED_LIMITS[lane_type], True


def _stop_sign(fid: str, v: dict) -> StopLine | None:
    p = np.asarray(v["position"], np.float64).ravel()[:2]
    if not np.all(np.isfinite(p)):
        return None
    square = p + 0.5 * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    return StopLine(fid, square, lane_ids=_ids(v.get("lane")), kind="stop_sign")


# --------------------------------------------------------------------------------------------------- lights
def _light_state(name: str) -> TrafficLightState:
    name = str(name).upper()
    for key, state in LIGHT_STATES:
        if key in name:
            return state
    return TrafficLightState.UNKNOWN


def _traffic_lights(states: dict, num_steps: int, map_data: MapData, path: Path) -> TrafficLights:
    """One column per controlled lane from ``dynamic_map_states`` (``state.object_state`` per step)."""
    columns: dict[str, np.ndarray] = {}
    for key, light in states.items():
        lane = light.get("lane")
        lane_id = str(np.asarray(lane).ravel()[0]) if lane is not None and np.asarray(lane).size else str(key)
        seq = (light.get("state") or {}).get("object_state")
        if seq is None:
            continue
        seq = list(np.asarray(seq, dtype=object).ravel())
        col = np.full(num_steps, TrafficLightState.UNKNOWN, np.int8)
        for t, s in enumerate(seq[:num_steps]):
            col[t] = _light_state(s) if s is not None else TrafficLightState.UNKNOWN
        if lane_id not in map_data.lanes:
            continue  # a light on a lane outside the extracted map controls nothing here
        if lane_id in columns:  # two heads on one lane: keep the known, more restrictive state
            prev = columns[lane_id]
            both = (prev != TrafficLightState.UNKNOWN) & (col != TrafficLightState.UNKNOWN)
            col = np.where(both, np.maximum(prev, col), np.where(col == TrafficLightState.UNKNOWN, prev, col)).astype(np.int8)
        columns[lane_id] = col
    if not columns:
        return TrafficLights.empty(num_steps)
    ids = list(columns)
    return TrafficLights(ids, np.stack([columns[i] for i in ids], axis=1))
