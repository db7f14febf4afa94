"""The nuPlan file formats, shared by the reader (:mod:`.nuplan`) and the writer (:mod:`.nuplan_writer`).

* the log ``.db`` (SQLite): the tables and columns the nuPlan devkit reads, with nuPlan's declared types
  (``token`` columns are 8-byte BLOBs, timestamps INTEGER microseconds), see :data:`LOG_TABLES`;
* the map ``.gpkg`` (GeoPackage = SQLite): the vector layers of :data:`MAP_LAYERS`, geometries in GeoPackage
  binary (:func:`gpkg_geometry` / :func:`parse_gpkg_geometry`), a key/value ``meta`` table;
* the layout ``<map_root>/nuplan-maps-v1.0.json`` + ``<map_root>/<location>/<version>/map.gpkg``;
* the nuPlan ego: the Chrysler Pacifica whose **rear-axle** pose ``ego_pose`` stores;
* WGS84 lon/lat -> UTM (real nuPlan maps store lon/lat and are projected with ``meta.projectedCoordSystem``).

Columns named ``nutruck_*`` and the table ``nutruck_meta`` are nuTruck's own additions (original ids, the
exact lane graph, ego dimensions, ...); the nuPlan devkit never reads them, and the reader falls back to
nuPlan's own semantics where they are absent (real nuPlan files).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import shapely

from .schema import ObjectType, ScenarioError, TrafficLightState

# --------------------------------------------------------------------------------------------- the log .db

LOG_TABLES: dict[str, list[tuple[str, str]]] = {
    "log": [("token", "BLOB"), ("vehicle_name", "VARCHAR(64)"), ("date", "VARCHAR(64)"), ("timestamp", "INTEGER"),
            ("logfile", "VARCHAR(64)"), ("location", "VARCHAR(64)"), ("map_version", "VARCHAR(64)")],
    "lidar": [("token", "BLOB"), ("log_token", "BLOB"), ("channel", "VARCHAR(64)"), ("model", "VARCHAR(64)"),
              ("translation", "BLOB"), ("rotation", "BLOB")],
    "lidar_pc": [("token", "BLOB"), ("next_token", "BLOB"), ("prev_token", "BLOB"), ("ego_pose_token", "BLOB"),
                 ("lidar_token", "BLOB"), ("scene_token", "BLOB"), ("filename", "VARCHAR(128)"),
                 ("timestamp", "INTEGER")],
    "ego_pose": [("token", "BLOB"), ("timestamp", "INTEGER")]
    + [(c, "FLOAT") for c in ("x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "acceleration_x",
                              "acceleration_y", "acceleration_z", "angular_rate_x", "angular_rate_y",
                              "angular_rate_z")]
    + [("epsg", "INTEGER"), ("log_token", "BLOB")],
    "track": [("token", "BLOB"), ("category_token", "BLOB"), ("width", "FLOAT"), ("length", "FLOAT"),
              ("height", "FLOAT")],
    "category": [("token", "BLOB"), ("name", "VARCHAR(64)"), ("description", "TEXT")],
    "lidar_box": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("track_token", "BLOB"), ("next_token", "BLOB"),
                  ("prev_token", "BLOB")]
    + [(c, "FLOAT") for c in ("x", "y", "z", "width", "length", "height", "vx", "vy", "vz", "yaw", "confidence")],
    "scene": [("token", "BLOB"), ("log_token", "BLOB"), ("name", "TEXT"), ("goal_ego_pose_token", "BLOB"),
              ("roadblock_ids", "TEXT")],
    "scenario_tag": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("type", "TEXT"), ("agent_track_token", "BLOB")],
    "traffic_light_status": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("lane_connector_id", "INTEGER"),
                             ("status", "VARCHAR(8)")],
}
"""Table -> ``(column, declared type)`` in nuPlan's order; ``token`` is the primary key of each table."""

LOG_NOT_NULL = {
    ("lidar", "log_token"), ("lidar_pc", "ego_pose_token"), ("lidar_pc", "lidar_token"), ("ego_pose", "log_token"),
    ("track", "category_token"), ("lidar_box", "lidar_pc_token"), ("lidar_box", "track_token"), ("scene", "log_token"),
    ("scenario_tag", "lidar_pc_token"), ("traffic_light_status", "lidar_pc_token"),
}
"""Foreign keys nuPlan declares NOT NULL (every ``token`` is NOT NULL and the primary key)."""

LOG_INDEXES = [
    ("lidar_pc", "timestamp"), ("lidar_pc", "scene_token"), ("lidar_box", "lidar_pc_token"),
    ("lidar_box", "track_token"), ("traffic_light_status", "lidar_pc_token"), ("scenario_tag", "lidar_pc_token"),
]

NUTRUCK_META_TABLE = "nutruck_meta"
"""Extra ``(key TEXT PRIMARY KEY, value TEXT)`` table of JSON values the writer adds; nuPlan ignores it."""

FORMAT_TAG = "nutruck-nuplan/1"

LIDAR_CHANNEL = "MergedPointCloud"
LIDAR_DT_US = 50_000
"""nuPlan's lidar_pc rate: 20 Hz."""

CATEGORY_NAMES: dict[ObjectType, str] = {t: t.name.lower() for t in ObjectType}
"""ObjectType <-> nuPlan category names (vehicle, pedestrian, bicycle, traffic_cone, barrier, czone_sign,
generic_object)."""

TRAFFIC_LIGHT_STATUS: dict[int, str] = {
    TrafficLightState.GREEN: "green", TrafficLightState.YELLOW: "yellow", TrafficLightState.RED: "red",
    TrafficLightState.UNKNOWN: "unknown",
}

SCENE_LIDAR_PCS = 20
"""Scenes the writer cuts: 1 s (20 lidar_pcs) each, aligned on the tagged lidar_pc."""

TAG_OFFSET_US = 3_000_000
"""nuPlan's ``extraction_offset = -3 s``: the window starts 3 s before the tagged lidar_pc."""

WINDOW_US = 15_000_000
HISTORY_US = 2_000_000
FUTURE_US = 8_000_000
"""The log after the window that the reader keeps: nuPlan's ``LogFuturePlanner`` (and so the devkit's expert
trajectory for a tracker) reads the recorded ego up to its 8 s horizon past the window's end."""

UNTAGGED_SCENARIO_TYPE = "medium_magnitude_speed"
"""The scenario type the writer tags an untagged scenario with.  nuPlan has no "untagged" type: the devkit
finds a tagged lidar_pc only under a type its scenario filter asks for, and extracts it as the type's entry in
``nuplan_scenario_mapping.yaml`` says; for a type missing there (such as ``unknown``, the devkit's own name
for untyped scenarios) it falls back to 20 s from the tag, not the ``[15 s, -3 s]`` that the writer's tag
placement assumes.  Every listed type has ``[15 s, -3 s]``; this one is not one of the 14 types of nuPlan's
challenges (so their scenario filters never take a converted scene for a mined one) and claims the least
about the scene.  The reader does not turn it back into a tag (``nutruck_meta`` keeps the true tags)."""


class Pacifica:
    """nuPlan's ego vehicle (``get_pacifica_parameters``), metres."""

    length = 5.176
    width = 2.297
    height = 1.777
    rear_axle_to_center = 1.461
    """Front 4.049 and rear 1.127 from the rear axle: the box centre lies 4.049 - 5.176 / 2 ahead of it."""


def yaw_to_quaternion(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(qw, qx, qy, qz)`` of a rotation by ``yaw`` about z."""
    return np.cos(0.5 * yaw), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw)


def quaternion_to_yaw(qw, qx, qy, qz) -> np.ndarray:
    """Yaw as pyquaternion's ``yaw_pitch_roll[0]``: ``atan2(2 (qw qz + qx qy), 1 - 2 (qy^2 + qz^2))``."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


# --------------------------------------------------------------------------------------------- SQLite files


def check_sqlite_file(path: Path, what: str) -> None:
    """Raise ScenarioError unless ``path`` is a whole SQLite file (``what`` names it in the message)."""
    if not path.is_file():
        raise ScenarioError(f"{path}: no such {what}")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(100)
    if len(head) < 100 or head[:16] != b"SQLite format 3\x00":
        raise ScenarioError(f"{path}: not an SQLite database ({what}); the file is corrupt or truncated")
    page_size = struct.unpack(">H", head[16:18])[0]
    page_size = 65536 if page_size == 1 else page_size
    pages, change, valid_for = struct.unpack(">I", head[28:32])[0], head[24:28], head[92:96]
    if pages and change == valid_for and size < pages * page_size:
        raise ScenarioError(f"{path}: truncated {what}: {size} bytes, the header says {pages * page_size}")



# --------------------------------------------------------------------------------------------- the map .gpkg

MAPS_JSON = "nuplan-maps-v1.0.json"

MAP_LAYERS: dict[str, tuple[str, list[tuple[str, str]]]] = {
    "lanes_polygons": ("POLYGON", [
        ("lane_fid", "INTEGER"), ("lane_group_fid", "INTEGER"), ("lane_index", "INTEGER"),
        ("speed_limit_mps", "REAL"), ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]),
    "lane_connectors": ("LINESTRING", [
        ("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"), ("lane_group_connector_fid", "INTEGER"),
        ("speed_limit_mps", "REAL"), ("traffic_light_stop_line_fids", "TEXT")]),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [
        ("lane_connector_fid", "INTEGER"), ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]),
    "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER")]),
    "boundaries": ("LINESTRING", [("boundary_type_fid", "INTEGER")]),
    "lane_groups_polygons": ("GEOMETRY", []),
    "lane_group_connectors": ("GEOMETRY", [
        ("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"), ("intersection_fid", "INTEGER")]),
    "intersections": ("POLYGON", [("intersection_type_fid", "INTEGER")]),
    "stop_polygons": ("POLYGON", [("stop_polygon_type_fid", "INTEGER")]),
    "crosswalks": ("POLYGON", []),
    "walkways": ("POLYGON", []),
    "carpark_areas": ("POLYGON", []),
    "road_segments": ("POLYGON", []),
    "generic_drivable_areas": ("POLYGON", []),
    "pudo_zones": ("POLYGON", []),
    "speed_bumps": ("POLYGON", []),
}
"""Layer -> (geometry type, nuPlan's columns besides ``fid`` and ``geom``) that the devkit's map API reads
(``pudo_zones`` and ``speed_bumps`` are written empty: the devkit knows them, nuTruck's sources have none)."""

NUTRUCK_LAYER_COLUMNS: dict[str, list[tuple[str, str]]] = {
    "lanes_polygons": [("nutruck_id", "TEXT"), ("nutruck_lane_type", "INTEGER"), ("nutruck_is_intersection", "INTEGER"),
                       ("nutruck_predecessors", "TEXT"), ("nutruck_successors", "TEXT"),
                       ("nutruck_left_neighbors", "TEXT"), ("nutruck_right_neighbors", "TEXT"),
                       ("nutruck_synthetic", "INTEGER")],
    "lane_connectors": [("nutruck_id", "TEXT"), ("nutruck_lane_type", "INTEGER"), ("nutruck_is_intersection", "INTEGER"),
                        ("nutruck_predecessors", "TEXT"), ("nutruck_successors", "TEXT"),
                        ("nutruck_left_neighbors", "TEXT"), ("nutruck_right_neighbors", "TEXT"),
                        ("nutruck_synthetic", "INTEGER")],
    "lane_groups_polygons": [("nutruck_id", "TEXT"), ("nutruck_synthetic", "INTEGER")],
    "lane_group_connectors": [("nutruck_id", "TEXT"), ("nutruck_synthetic", "INTEGER")],
    "intersections": [("nutruck_id", "TEXT")],
    "stop_polygons": [("nutruck_id", "TEXT"), ("nutruck_lane_ids", "TEXT")],
    "crosswalks": [("nutruck_id", "TEXT")],
    "generic_drivable_areas": [("nutruck_id", "TEXT")],
    "carpark_areas": [("nutruck_id", "TEXT")],
}
"""nuTruck's extra columns (JSON lists for the id lists); absent from real nuPlan maps."""

STOP_POLYGON_TYPES = ("ped_crossing", "stop_sign", "traffic_light", "turn_stop", "yield", "unknown")
"""``stop_polygon_type_fid`` 0..5 -> :attr:`StopLine.kind`."""

DRIVABLE_AREA_LAYERS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
"""nuPlan's ``DRIVABLE_AREA``: the concatenation of these layers."""

NUPLAN_MAP_VERSIONS = {
    "sg-one-north": "9.17.1964", "us-ma-boston": "9.12.1817", "us-nv-las-vegas-strip": "9.15.1915",
    "us-pa-pittsburgh-hazelwood": "9.17.1937",
}

UTM_EPSG_BY_CITY = (
    (("pittsburgh", "pit", "hazelwood"), 32617), (("boston",), 32619), (("singapore", "sg-", "one-north"), 32648),
    (("vegas",), 32611), (("austin", "atx"), 32614), (("miami", "mia"), 32617), (("detroit", "dtw"), 32617),
    (("palo", "pao", "washington", "wdc"), 32610), (("deu", "germany", "a9", "munich"), 32632),
    (("peach",), 32616), (("usa", "ngsim", "us101", "lanker"), 32611),
)
"""City keyword -> the UTM zone (EPSG) the writer declares for a scenario's map (see :func:`utm_epsg_for`)."""

FALLBACK_UTM_EPSG = 32631


def utm_epsg_for(city: str) -> int:
    """The UTM EPSG code declared for a map of ``city`` (a label only: coordinates stay the scenario's frame)."""
    c = city.lower()
    for words, epsg in UTM_EPSG_BY_CITY:
        if any(w in c for w in words):
            return epsg
    return FALLBACK_UTM_EPSG


def utm_wkt(epsg: int) -> str:
    """OGC WKT 1 of ``WGS 84 / UTM zone NN[N|S]`` for EPSG 326NN / 327NN."""
    zone, north = epsg % 100, epsg // 100 == 326
    name = f"WGS 84 / UTM zone {zone}{'N' if north else 'S'}"
    geog = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
            'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
            'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]]')
    return (f'PROJCS["{name}",{geog},PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
            f'PARAMETER["central_meridian",{6 * zone - 183}],PARAMETER["scale_factor",0.9996],'
            f'PARAMETER["false_easting",500000],PARAMETER["false_northing",{0 if north else 10000000}],'
            f'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],'
            f'AUTHORITY["EPSG","{epsg}"]]')


WGS84_WKT = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
             'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
             'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],'
             'AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]')


def lonlat_to_utm(lon: np.ndarray, lat: np.ndarray, epsg: int) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) -> UTM easting/northing (m) of zone ``epsg`` (326NN north, 327NN south).

    Krüger's series of the transverse Mercator projection to third order in the third flattening, accurate
    to well below a millimetre within a zone.
    """
    if epsg // 100 not in (326, 327):
        raise ValueError(f"EPSG:{epsg} is not a WGS 84 / UTM zone")
    zone, north = epsg % 100, epsg // 100 == 326
    a, f, k0 = 6378137.0, 1 / 298.257223563, 0.9996
    n = f / (2 - f)
    big_a = a / (1 + n) * (1 + n**2 / 4 + n**4 / 64)
    alpha = (n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16, 13 * n**2 / 48 - 3 * n**3 / 5, 61 * n**3 / 240)
    phi = np.radians(np.asarray(lat, np.float64))
    dlam = np.radians(np.asarray(lon, np.float64) - (6 * zone - 183))
    c = 2 * np.sqrt(n) / (1 + n)
    t = np.sinh(np.arctanh(np.sin(phi)) - c * np.arctanh(c * np.sin(phi)))
    xi = np.arctan2(t, np.cos(dlam))
    eta = np.arctanh(np.sin(dlam) / np.sqrt(1 + t * t))
    e = eta + sum(al * np.cos(2 * j * xi) * np.sinh(2 * j * eta) for j, al in enumerate(alpha, 1))
    nn = xi + sum(al * np.sin(2 * j * xi) * np.cosh(2 * j * eta) for j, al in enumerate(alpha, 1))
    return 500000.0 + k0 * big_a * e, (0.0 if north else 10_000_000.0) + k0 * big_a * nn


# GeoPackage binary: b"GP", version 0, flags (bit 0: little endian; bits 1-3: envelope kind, 1 = xy), srs_id,
# envelope (minx, maxx, miny, maxy), then the ISO WKB geometry.
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def gpkg_geometry(geom, srs_id: int) -> bytes:
    """GeoPackage binary of a shapely geometry (little endian, xy envelope)."""
    if geom.is_empty:
        return b"GP" + bytes([0, 0b00010001]) + struct.pack("<i", srs_id) + shapely.to_wkb(geom, byte_order=1)
    minx, miny, maxx, maxy = geom.bounds
    head = b"GP" + bytes([0, 0b00000011]) + struct.pack("<i", srs_id) + struct.pack("<4d", minx, maxx, miny, maxy)
    return head + shapely.to_wkb(geom, byte_order=1, output_dimension=2, flavor="iso")


def parse_gpkg_geometry(blob: bytes):
    """Shapely geometry of a GeoPackage binary blob; raises ValueError on a malformed blob."""
    if blob is None:
        return None
    blob = bytes(blob)
    if len(blob) < 8 or blob[:2] != b"GP":
        raise ValueError("not a GeoPackage geometry (no 'GP' header)")
    flags = blob[3]
    env = (flags >> 1) & 0b111
    if env not in _ENVELOPE_BYTES:
        raise ValueError(f"bad GeoPackage envelope indicator {env}")
    return shapely.from_wkb(blob[8 + _ENVELOPE_BYTES[env]:])


def gpkg_srs_id(blob: bytes) -> int:
    blob = bytes(blob)
    return struct.unpack("<i" if blob[3] & 1 else ">i", blob[4:8])[0]
