"""nuPlan reader: a log ``.db`` (SQLite) plus its map ``.gpkg`` -> :class:`Scenario` (one per valid scenario tag).

What it reads, as the nuPlan devkit does (reference: docs/data.md, "nuPlan format"):

* candidates are the ``scenario_tag`` rows whose lidar_pc lies in a **valid scene**: scenes ordered by name,
  the first two and last two excluded (``row_num >= 3 AND row_num < cnt - 1``); several tags on one lidar_pc
  make one scenario (type ``MAX(type)``, all types as tags, the placeholder ``unknown`` dropped);
* the window is ``[t_tag - 3 s, t_tag + 12 s]`` of the ``MergedPointCloud`` lidar_pcs, every second one taken
  (20 Hz -> 10 Hz, nuPlan's ``(row - 1) % 2 = 0``), plus up to 2 s of history before it, every second lidar_pc
  counting back from the window start; the samples are put on the uniform 10 Hz grid from the first one
  (real nuPlan lidar timestamps deviate from it by a few ms, which nuPlan's own 0.1 s database interval
  ignores as well); nothing after the window is read;
* the ego: ``ego_pose`` is the rear-axle pose with vehicle-frame velocities; the box centre lies
  ``rear_axle_to_center`` ahead, and its velocity adds the yaw rate (``angular_rate_z``) times that lever arm.
  Real nuPlan logs get the Pacifica's dimensions (:class:`.nuplan_format.Pacifica`); logs written by
  :func:`nutruck.scenario.nuplan_writer.write_nuplan` carry the true ones in ``nutruck_meta``;
* tracks from ``lidar_box`` by ``track_token`` (category -> :class:`ObjectType`), traffic lights per lane
  connector from ``traffic_light_status``, the route from the tagged scene's ``roadblock_ids`` (lanes within
  them: the stored lane route, or the lanes of those roadblocks the recorded ego drives through), the goal from
  ``scene.goal_ego_pose_token`` (rear axle -> box centre like the ego);
* the map from the GeoPackage layers (see :func:`read_nuplan_map`).

The map root is ``map_root``, else the ``maps/`` folder next to the ``.db``, else ``$NUPLAN_MAPS_ROOT``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sqlite3
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely

from . import nuplan_format as nf
from .common import derive_route, lane_polygon, unwrap_heading
from .schema import (
    DEFAULT_SPEED_LIMITS, DT, Area, EgoTrack, Lane, LaneType, MapData, Metadata, ObjectType, Route, Scenario,
    ScenarioError, StopLine, TrafficLights, TrafficLightState, Tracks, validate,
)

LICENCE = "nuPlan dataset licence (CC BY-NC-SA 4.0, Motional)"

REAL_MAP_CROP_M = 200.0
"""Real nuPlan city maps hold tens of thousands of lanes: a scenario keeps the map elements within this
distance of the bounding box of its ego and tracks.  Maps written by nuTruck are read whole."""

_STATUS = {v: k for k, v in nf.TRAFFIC_LIGHT_STATUS.items()}


def read_nuplan(path: Path, map_root: Path | None = None) -> list[Scenario]:
    """Every valid tagged scenario of the nuPlan log ``path``; raises ScenarioError naming the file and problem."""
    path = Path(path)
    con = _open_db(path)
    try:
        return _read_log(con, path, map_root)
    except sqlite3.Error as e:
        raise ScenarioError(f"{path}: corrupt or truncated nuPlan log ({e})") from e
    finally:
        con.close()


# ---------------------------------------------------------------------------------------------- opening


def _check_sqlite_file(path: Path, what: str) -> None:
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


def _open_db(path: Path) -> sqlite3.Connection:
    _check_sqlite_file(path, "nuPlan log")
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table, cols in nf.LOG_TABLES.items():
            if table not in tables:
                raise ScenarioError(f"{path}: not a nuPlan log: table {table!r} is missing")
            have = {r[1] for r in con.execute(f"PRAGMA table_info({table})")}
            missing = [c for c, _ in cols if c not in have]
            if missing:
                raise ScenarioError(f"{path}: table {table!r} lacks column(s) {', '.join(missing)}")
    except sqlite3.Error as e:
        con.close()
        raise ScenarioError(f"{path}: corrupt or truncated nuPlan log ({e})") from e
    except ScenarioError:
        con.close()
        raise
    return con


def _meta(con: sqlite3.Connection, path: Path) -> dict:
    if not con.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (nf.NUTRUCK_META_TABLE,)).fetchone():
        return {}
    try:
        return {k: json.loads(v) for k, v in con.execute(f"SELECT key, value FROM {nf.NUTRUCK_META_TABLE}")}
    except ValueError as e:
        raise ScenarioError(f"{path}: table {nf.NUTRUCK_META_TABLE} holds invalid JSON ({e})") from e


def resolve_map(db_path: Path, location: str, map_root: Path | None = None) -> Path:
    """``<map_root>/<location>/<version>/map.gpkg`` with the version from ``nuplan-maps-v1.0.json``."""
    if map_root is None:
        near = db_path.parent / "maps"
        if (near / nf.MAPS_JSON).exists():
            map_root = near
        elif os.environ.get("NUPLAN_MAPS_ROOT"):
            map_root = Path(os.environ["NUPLAN_MAPS_ROOT"])
        else:
            raise ScenarioError(f"{db_path}: no map root: no {near / nf.MAPS_JSON} and $NUPLAN_MAPS_ROOT is not set")
    map_root = Path(map_root)
    catalogue_path = map_root / nf.MAPS_JSON
    try:
        catalogue = json.loads(catalogue_path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{db_path}: map catalogue {catalogue_path} not found") from None
    except ValueError as e:
        raise ScenarioError(f"{catalogue_path}: not valid JSON ({e})") from e
    entry = catalogue.get(location)
    if not isinstance(entry, dict) or "version" not in entry:
        raise ScenarioError(f"{db_path}: unknown map {location!r}: not listed in {catalogue_path}")
    gpkg = map_root / location / str(entry["version"]) / "map.gpkg"
    if not gpkg.exists():
        raise ScenarioError(f"{db_path}: map {location!r} version {entry['version']!r}: {gpkg} not found")
    return gpkg


# ---------------------------------------------------------------------------------------------- the log


def _read_log(con: sqlite3.Connection, path: Path, map_root: Path | None) -> list[Scenario]:
    meta = _meta(con, path)
    log = con.execute("SELECT token, vehicle_name, location, map_version, logfile FROM log").fetchall()
    if len(log) != 1:
        raise ScenarioError(f"{path}: expected one row in table log, found {len(log)}")
    _, _, location, map_name, logfile = log[0]
    log_name = logfile or path.stem
    pcs = con.execute(
        "SELECT lp.token, lp.ego_pose_token, lp.scene_token, lp.timestamp FROM lidar_pc lp JOIN lidar l"
        " ON lp.lidar_token = l.token WHERE l.channel = ? ORDER BY lp.timestamp", (nf.LIDAR_CHANNEL,)).fetchall()
    if not pcs:
        raise ScenarioError(f"{path}: no lidar_pc of channel {nf.LIDAR_CHANNEL}")
    for r in pcs[:1]:
        if not isinstance(r[0], bytes) or not isinstance(r[3], int):
            raise ScenarioError(f"{path}: lidar_pc tokens must be BLOBs and timestamps INTEGER microseconds")
    pc_tok = [r[0] for r in pcs]
    pc_time = np.array([r[3] for r in pcs], np.int64)
    pc_index = {t: i for i, t in enumerate(pc_tok)}

    tags = con.execute("""
        WITH ordered AS (SELECT token, ROW_NUMBER() OVER (ORDER BY name ASC) AS row_num, COUNT(*) OVER () AS cnt
                         FROM scene),
             valid AS (SELECT token FROM ordered WHERE row_num >= 3 AND row_num < cnt - 1)
        SELECT st.lidar_pc_token, st.type FROM scenario_tag st JOIN lidar_pc lp ON st.lidar_pc_token = lp.token
        WHERE lp.scene_token IN (SELECT token FROM valid) ORDER BY lp.timestamp, st.rowid""").fetchall()
    by_pc: dict[bytes, list[str]] = {}
    for tok, typ in tags:
        by_pc.setdefault(tok, []).append(typ)
    if not by_pc:
        return []

    gpkg = resolve_map(path, map_name, map_root)
    full_map, ids = read_nuplan_map(gpkg)
    out = []
    for tok, types in by_pc.items():
        if tok not in pc_index:
            raise ScenarioError(f"{path}: scenario tag on lidar_pc {tok.hex()} of another lidar channel")
        out.append(_scenario(con, path, meta, log_name, location, pcs, pc_time, pc_index[tok], types, full_map, ids))
    return out


def _select(pc_time: np.ndarray, tag: int) -> tuple[np.ndarray, int]:
    """lidar_pc indices of history + window for the tag at index ``tag``, and the number of history samples."""
    t_tag = pc_time[tag]
    win = np.flatnonzero((pc_time >= t_tag - nf.TAG_OFFSET_US) & (pc_time <= t_tag + nf.WINDOW_US - nf.TAG_OFFSET_US))
    win = win[::2]
    start = win[0]
    hist = []
    k = start - 2
    tol = nf.LIDAR_DT_US // 2
    while k >= 0 and len(hist) < nf.HISTORY_US // int(DT * 1e6) and pc_time[k] >= pc_time[start] - nf.HISTORY_US - tol:
        hist.append(k)
        k -= 2
    return np.concatenate([np.array(hist[::-1], np.int64), win]), len(hist)


def _in(con, sql: str, keys: list) -> list:
    """Run ``sql`` whose ``{}`` is a ``?`` list for ``keys``, in chunks."""
    out = []
    for i in range(0, len(keys), 500):
        chunk = keys[i:i + 500]
        out += con.execute(sql.format(", ".join("?" * len(chunk))), tuple(chunk)).fetchall()
    return out


def _ego_centre(rows, d: float) -> tuple[np.ndarray, ...]:
    """Rear-axle ego_pose rows ``(token, x, y, qw, qx, qy, qz, vx, vy, angular_rate_z)`` -> box centre pose and
    map-frame centre velocity."""
    a = np.array([r[1:] for r in rows], np.float64).reshape(-1, 9)
    x, y, qw, qx, qy, qz, vlon, vlat, omega = a.T
    h = nf.quaternion_to_yaw(qw, qx, qy, qz)
    c, s = np.cos(h), np.sin(h)
    vrx, vry = c * vlon - s * vlat, s * vlon + c * vlat
    return x + d * c, y + d * s, h, vrx - omega * d * s, vry + omega * d * c


def _scenario(con, path, meta, log_name, location, pcs, pc_time, tag, types, full_map: MapData, ids: "_MapIds") -> Scenario:
    sel, n_hist = _select(pc_time, tag)
    T = len(sel)
    tag_hex = pcs[tag][0].hex()
    sid = f"nuplan:{log_name}:{tag_hex}"
    if T - n_hist < 2:
        raise ScenarioError(f"{path}: scenario {tag_hex}: its window holds a single lidar_pc, nothing to simulate")
    sel_tok = [pcs[i][0] for i in sel]
    pos = {t: i for i, t in enumerate(sel_tok)}

    # ego
    ego_meta = meta.get("ego", {})
    dims = {k: float(ego_meta.get(k, getattr(nf.Pacifica, k))) for k in ("length", "width", "height", "rear_axle_to_center")}
    d = dims["rear_axle_to_center"]
    pose_tok = [pcs[i][1] for i in sel]
    rows = {r[0]: r for r in _in(con, "SELECT token, x, y, qw, qx, qy, qz, vx, vy, angular_rate_z FROM ego_pose"
                                      " WHERE token IN ({})", list(set(pose_tok)))}
    missing = [t.hex() for t in pose_tok if t not in rows]
    if missing:
        raise ScenarioError(f"{path}: lidar_pc refers to missing ego_pose {missing[0]}")
    ex, ey, eh, evx, evy = _ego_centre([rows[t] for t in pose_tok], d)
    ego_valid = np.ones(T, bool)
    bad = {2 * int(s) for s in ego_meta.get("invalid_steps", [])}
    ego_valid[[i for i, k in enumerate(sel) if int(k) in bad]] = False
    eh = unwrap_heading(eh, ego_valid)
    for a in (ex, ey, evx, evy):
        a[~ego_valid] = 0.0
    ego = EgoTrack(ex, ey, eh, evx, evy, ego_valid, dims["length"], dims["width"], dims["height"], d)

    # tracks
    boxes = _in(con, "SELECT lb.lidar_pc_token, lb.track_token, lb.x, lb.y, lb.yaw, lb.vx, lb.vy, lb.length, lb.width,"
                     " lb.height, c.name, t.rowid FROM lidar_box lb JOIN track t ON lb.track_token = t.token"
                     " JOIN category c ON t.category_token = c.token WHERE lb.lidar_pc_token IN ({})", sel_tok)
    track_info = {bytes.fromhex(h): (i, st) for h, i, st in meta.get("tracks", [])}
    order = sorted({(b[11], b[1], b[10]) for b in boxes})
    A = len(order)
    tindex = {tt: a for a, (_, tt, _) in enumerate(order)}
    arr = {f: np.zeros((A, T)) for f in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    valid = np.zeros((A, T), bool)
    if boxes:
        ai = np.array([tindex[b[1]] for b in boxes])
        ti = np.array([pos[b[0]] for b in boxes])
        vals = np.array([b[2:10] for b in boxes], np.float64)
        for j, f in enumerate(("x", "y", "heading", "vx", "vy", "length", "width", "height")):
            arr[f][ai, ti] = vals[:, j]
        valid[ai, ti] = True
    arr["heading"] = unwrap_heading(arr["heading"], valid)
    types_ = []
    for _, tt, cat in order:
        try:
            types_.append(ObjectType[cat.upper()])
        except KeyError:
            types_.append(ObjectType.GENERIC_OBJECT)
    tracks = Tracks(
        ids=[track_info.get(tt, (tt.hex(), None))[0] for _, tt, _ in order], types=np.array(types_, np.int8),
        source_types=[track_info.get(tt, (None, cat))[1] or cat for _, tt, cat in order], valid=valid, **arr)

    # traffic lights
    tl = _in(con, "SELECT lidar_pc_token, lane_connector_id, status FROM traffic_light_status WHERE lidar_pc_token IN ({})"
                  " ORDER BY rowid", sel_tok)
    # nuTruck writes a light of a lane (not a connector) on the connectors leaving it, in the order of
    # nutruck_meta["traffic_lights"] at every lidar_pc; otherwise each row is its connector's own light
    targets = meta.get("traffic_lights", [])
    per_pc: dict[bytes, list] = {}
    for tok, fid, status in tl:
        if status not in _STATUS:
            raise ScenarioError(f"{path}: traffic_light_status has an unknown status {status!r}")
        per_pc.setdefault(tok, []).append((int(fid), _STATUS[status]))
    lane_cols: dict[str, int] = {}
    cells = []
    for tok, rows_ in per_pc.items():
        if targets and [f for f, _ in rows_] == [int(f) for f, _ in targets]:
            named = [(lid, st) for (_, lid), (_, st) in zip(targets, rows_)]
        else:
            named = [(ids.lane.get(f, str(f)), st) for f, st in rows_]
        for lid, st in named:
            cells.append((pos[tok], lane_cols.setdefault(lid, len(lane_cols)), st))
    states = np.full((T, len(lane_cols)), TrafficLightState.UNKNOWN, np.int8)
    for t_i, j, st in cells:
        states[t_i, j] = st
    lights = TrafficLights(list(lane_cols), states)

    # route and goal from the tagged scene
    scene = con.execute("SELECT s.goal_ego_pose_token, s.roadblock_ids FROM scene s WHERE s.token = ?", (pcs[tag][2],)).fetchone()
    if scene is None:
        raise ScenarioError(f"{path}: lidar_pc {tag_hex} refers to a missing scene")
    goal_tok, rb_text = scene
    roadblocks: list[str] = []
    for f in (rb_text or "").split():
        rid = ids.roadblock.get(int(f), f) if f.lstrip("-").isdigit() else f
        if not roadblocks or roadblocks[-1] != rid:
            roadblocks.append(rid)
    goal = None
    if goal_tok is not None:
        g = con.execute("SELECT token, x, y, qw, qx, qy, qz, vx, vy, angular_rate_z FROM ego_pose WHERE token = ?",
                        (goal_tok,)).fetchone()
        if g is None:
            raise ScenarioError(f"{path}: scene goal refers to a missing ego_pose {bytes(goal_tok).hex()}")
        gx, gy, gh, _, _ = _ego_centre([g], d)
        goal = np.array([gx[0], gy[0], gh[0]])

    map_data = full_map if ids.nutruck else _crop(full_map, ego, tracks)
    if "route" in meta:
        route = Route(list(meta["route"]["lane_ids"]), roadblocks, bool(meta["route"]["derived"]))
    else:
        rb = set(roadblocks)
        sub = MapData({k: l for k, l in map_data.lanes.items() if (l.roadblock_id or k) in rb}, name=map_data.name)
        route = Route(derive_route(ego, sub, start=n_hist).lane_ids, roadblocks, derived=False)

    kept_tags = tuple(t for t in types if t != nf.DEFAULT_SCENARIO_TYPE)
    extra = {"nuplan_token": tag_hex, "nuplan_scenario_type": max(types), "nuplan_map": location}
    if meta:
        extra.update({"source_scenario_id": meta.get("scenario_id"), "source": meta.get("source"),
                      "source_scene_id": meta.get("scene_id"), "nutruck_nuplan": meta.get("nuplan", {}),
                      "source_extra": meta.get("extra", {})})
    md = Metadata(source="nuplan", scene_id=f"{log_name}:{tag_hex}", city=meta.get("city", location) or location,
                  licence=meta.get("licence", LICENCE) or LICENCE, tags=kept_tags,
                  ego_track_id=meta.get("ego_track_id", "ego"), log_name=log_name, extra=extra)
    return validate(Scenario(sid, map_data, tracks, ego, lights, route, goal, int(pc_time[sel[0]]), n_hist,
                             T - 1 - n_hist, md))


def _crop(m: MapData, ego: EgoTrack, tracks: Tracks) -> MapData:
    """The map elements whose vertices' bounding box lies within :data:`REAL_MAP_CROP_M` of the bounding box of
    the scenario's ego and tracks; relations to lanes outside are dropped."""
    xs = np.concatenate([ego.x[ego.valid], tracks.x[tracks.valid]])
    ys = np.concatenate([ego.y[ego.valid], tracks.y[tracks.valid]])
    lo = np.array([xs.min(), ys.min()]) - REAL_MAP_CROP_M
    hi = np.array([xs.max(), ys.max()]) + REAL_MAP_CROP_M

    def near(ring: np.ndarray) -> bool:
        return len(ring) > 0 and bool(np.all(ring.min(0) <= hi) and np.all(ring.max(0) >= lo))

    keep = {k for k, l in m.lanes.items() if near(l.polygon) or near(l.centerline)}
    rel = ("predecessors", "successors", "left_neighbors", "right_neighbors")
    lanes = {k: dataclasses.replace(l, **{f: tuple(x for x in getattr(l, f) if x in keep) for f in rel})
             for k, l in m.lanes.items() if k in keep}
    return MapData(lanes, [a for a in m.drivable_areas if near(a.polygon)], [a for a in m.crosswalks if near(a.polygon)],
                   [st for st in m.stop_lines if near(st.polygon)], [a for a in m.intersections if near(a.polygon)], m.name)


# ---------------------------------------------------------------------------------------------- the map

REQUIRED_LAYERS = {
    "lanes_polygons": ["lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps", "left_boundary_fid", "right_boundary_fid"],
    "lane_connectors": ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps",
                        "traffic_light_stop_line_fids"],
    "gen_lane_connectors_scaled_width_polygons": ["lane_connector_fid", "left_boundary_fid", "right_boundary_fid"],
    "baseline_paths": ["lane_fid", "lane_connector_fid"],
    "boundaries": [],
    "lane_groups_polygons": [],
    "lane_group_connectors": ["from_lane_group_fid", "to_lane_group_fid", "intersection_fid"],
    "intersections": [],
    "stop_polygons": ["stop_polygon_type_fid"],
    "crosswalks": [],
    "road_segments": [],
    "generic_drivable_areas": [],
    "carpark_areas": [],
}
"""Layers (and their columns) the reader needs; a missing one is an error."""


@dataclass
class _MapIds:
    lane: dict[int, str]
    """Lane / lane-connector fid -> lane id."""
    roadblock: dict[int, str]
    """Lane group / lane group connector fid -> roadblock id."""
    nutruck: bool
    """The map was written by nuTruck (it carries the ``nutruck_*`` columns)."""


class _Gpkg:
    """Reads the layers of one GeoPackage, projecting lon/lat layers to ``projectedCoordSystem``."""

    def __init__(self, path: Path):
        self.path = path
        _check_sqlite_file(path, "GeoPackage map")
        self.con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in self.con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            for t in ("gpkg_spatial_ref_sys", "gpkg_contents", "gpkg_geometry_columns"):
                if t not in tables:
                    raise ScenarioError(f"{path}: not a GeoPackage: table {t!r} is missing")
            self.tables = tables
            self.geom_cols = {r[0]: (r[1], r[2]) for r in self.con.execute(
                "SELECT table_name, column_name, srs_id FROM gpkg_geometry_columns")}
            self.srs = {r[0]: (str(r[1]).upper(), r[2]) for r in self.con.execute(
                "SELECT srs_id, organization, organization_coordsys_id FROM gpkg_spatial_ref_sys")}
            if "meta" not in tables:
                raise ScenarioError(f"{path}: map layer 'meta' is missing")
            self.meta = dict(self.con.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.Error as e:
            self.con.close()
            raise ScenarioError(f"{path}: corrupt or truncated GeoPackage ({e})") from e
        except ScenarioError:
            self.con.close()
            raise
        proj = str(self.meta.get("projectedCoordSystem", "")).lower()
        if not proj.startswith("epsg:") or not proj[5:].isdigit():
            raise ScenarioError(f"{path}: meta.projectedCoordSystem is {proj or 'missing'}, expected epsg:<code>")
        self.epsg = int(proj[5:])

    def columns(self, layer: str) -> list[str]:
        return [r[1] for r in self.con.execute(f"PRAGMA table_info({layer})")]

    def read(self, layer: str, cols: list[str], optional: tuple[str, ...] = ()) -> list[dict]:
        """Rows of ``layer`` as dicts with ``fid``, ``geom`` (shapely, projected) and ``cols`` (+ present optional)."""
        if layer not in self.tables or layer not in self.geom_cols:
            raise ScenarioError(f"{self.path}: map layer {layer!r} is missing")
        have = self.columns(layer)
        missing = [c for c in cols if c not in have]
        if missing:
            raise ScenarioError(f"{self.path}: map layer {layer!r} lacks column(s) {', '.join(missing)}")
        pk = next((r[1] for r in self.con.execute(f"PRAGMA table_info({layer})") if r[5]), "fid")
        gcol, srs_id = self.geom_cols[layer]
        use = cols + [c for c in optional if c in have]
        rows = self.con.execute(f"SELECT {pk}, {gcol}{''.join(', ' + c for c in use)} FROM {layer} ORDER BY {pk}").fetchall()
        org, code = self.srs.get(srs_id, ("NONE", srs_id))
        try:
            geoms = [nf.parse_gpkg_geometry(r[1]) for r in rows]
        except (ValueError, shapely.errors.GEOSException) as e:
            raise ScenarioError(f"{self.path}: map layer {layer!r} has a malformed geometry ({e})") from e
        if org == "EPSG" and code == 4326:
            geoms = [None if g is None else shapely.transform(g, self._project) for g in geoms]
        elif not (org == "EPSG" and code == self.epsg):
            raise ScenarioError(f"{self.path}: map layer {layer!r} is in {org}:{code}; only EPSG:4326 and the"
                                f" projectedCoordSystem EPSG:{self.epsg} are supported")
        return [{"fid": int(r[0]), "geom": g, **dict(zip(use, r[2:]))} for r, g in zip(rows, geoms)]

    def _project(self, xy: np.ndarray) -> np.ndarray:
        e, n = nf.lonlat_to_utm(xy[:, 0], xy[:, 1], self.epsg)
        return np.stack([e, n], axis=1)


def _coords(g) -> np.ndarray:
    """``(N, 2)`` vertices of a line, or of a polygon's exterior without the closing vertex (largest part)."""
    if g is None or g.is_empty:
        return np.zeros((0, 2))
    if hasattr(g, "geoms"):
        g = max(g.geoms, key=lambda p: p.area if p.area > 0 else p.length)
    if isinstance(g, shapely.Polygon):
        return np.asarray(g.exterior.coords)[:-1, :2]
    return np.asarray(g.coords)[:, :2]


def _limit(v, lane_type: LaneType) -> tuple[float, bool]:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return DEFAULT_SPEED_LIMITS[lane_type], True
    return float(v), False


def _orient(line: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``line`` in the direction of ``centre`` (real nuPlan boundaries may run against the lane)."""
    if len(line) < 2 or len(centre) < 2:
        return line
    fwd = np.linalg.norm(line[0] - centre[0]) + np.linalg.norm(line[-1] - centre[-1])
    back = np.linalg.norm(line[-1] - centre[0]) + np.linalg.norm(line[0] - centre[-1])
    return line[::-1].copy() if back < fwd else line


def read_nuplan_map(path: Path) -> tuple[MapData, _MapIds]:
    """The map of a nuPlan ``map.gpkg`` (cached per file and modification time)."""
    path = Path(path)
    st = path.stat() if path.exists() else None
    return _read_map_cached(str(path), st.st_mtime_ns if st else 0, st.st_size if st else 0)


@lru_cache(maxsize=4)
def _read_map_cached(path_s: str, _mtime: int, _size: int) -> tuple[MapData, _MapIds]:
    path = Path(path_s)
    g = _Gpkg(path)
    try:
        return _read_map(g)
    except sqlite3.Error as e:
        raise ScenarioError(f"{path}: corrupt or truncated GeoPackage ({e})") from e
    finally:
        g.con.close()


def _json_ids(v) -> tuple[str, ...]:
    return tuple(json.loads(v)) if v else ()


def _read_map(g: _Gpkg) -> tuple[MapData, _MapIds]:
    L = {name: g.read(name, cols, optional=tuple(c for c, _ in nf.NUTRUCK_LAYER_COLUMNS.get(name, [])))
         for name, cols in REQUIRED_LAYERS.items()}
    nutruck = "nutruck_format" in g.meta
    boundaries = {r["fid"]: _coords(r["geom"]) for r in L["boundaries"]}
    base_lane = {int(r["lane_fid"]): _coords(r["geom"]) for r in L["baseline_paths"] if r["lane_fid"] is not None}
    base_conn = {int(r["lane_connector_fid"]): _coords(r["geom"]) for r in L["baseline_paths"]
                 if r["lane_connector_fid"] is not None}
    conn_poly = {int(r["lane_connector_fid"]): r for r in L["gen_lane_connectors_scaled_width_polygons"]}

    def rid(row, default):
        return row.get("nutruck_id") or default

    groups = {r["fid"]: (rid(r, str(r["fid"])), bool(r.get("nutruck_synthetic"))) for r in L["lane_groups_polygons"]}
    gconns = {r["fid"]: (rid(r, str(r["fid"])), bool(r.get("nutruck_synthetic")), r["intersection_fid"])
              for r in L["lane_group_connectors"]}
    roadblock_ids = {f: v[0] for f, v in {**groups, **gconns}.items()}

    lane_rows = L["lanes_polygons"]
    conn_rows = [r for r in L["lane_connectors"] if not r.get("nutruck_synthetic")]
    lane_id = {r["fid"]: rid(r, str(r["fid"])) for r in lane_rows + conn_rows}
    for r in lane_rows:
        if r["lane_fid"] is not None and int(r["lane_fid"]) != r["fid"]:
            raise ScenarioError(f"{g.path}: lanes_polygons row {r['fid']} has lane_fid {r['lane_fid']} != fid")
    # nuPlan's own lane graph: lanes meet through connectors; neighbours are lane_index +- 1 within a group
    all_conn = L["lane_connectors"]
    succ = {f: [] for f in lane_id}
    pred = {f: [] for f in lane_id}
    for r in all_conn:
        if r["exit_lane_fid"] is not None and int(r["exit_lane_fid"]) in succ:
            succ[int(r["exit_lane_fid"])].append(r["fid"])
        if r["entry_lane_fid"] is not None and int(r["entry_lane_fid"]) in pred:
            pred[int(r["entry_lane_fid"])].append(r["fid"])
    by_group_index = {(r["lane_group_fid"], r["lane_index"]): r["fid"] for r in lane_rows}

    def need(table: dict, key, what: str, owner):
        if key is None or int(key) not in table:
            raise ScenarioError(f"{g.path}: {owner} refers to {what} {key}, which is missing")
        return table[int(key)]

    lanes: list[tuple[int, Lane]] = []
    for r in lane_rows + conn_rows:
        is_conn = "exit_lane_fid" in r
        f = r["fid"]
        owner = f"{'lane_connectors' if is_conn else 'lanes_polygons'} row {f}"
        lt = LaneType(int(r["nutruck_lane_type"])) if r.get("nutruck_lane_type") is not None else LaneType.VEHICLE
        if is_conn:
            centre = base_conn.get(f, _coords(r["geom"]))
            pr = conn_poly.get(f)
            lb_f, rb_f = (pr["left_boundary_fid"], pr["right_boundary_fid"]) if pr else (None, None)
            gid, _, inter = need(gconns, r["lane_group_connector_fid"], "lane group connector", owner)
            roadblock = gid
            is_inter = inter is not None
        else:
            centre = need(base_lane, f, "a baseline path of lane_fid", owner)
            lb_f, rb_f, pr = r["left_boundary_fid"], r["right_boundary_fid"], r
            gid, synthetic = need(groups, r["lane_group_fid"], "lane group", owner)
            roadblock = None if synthetic else gid
            is_inter = False
        left = need(boundaries, lb_f, "boundary", owner)
        right = need(boundaries, rb_f, "boundary", owner)
        if not nutruck:
            left, right = _orient(left, centre), _orient(right, centre)
        polygon = _coords(pr["geom"]) if pr is not None else lane_polygon(left, right)
        if len(polygon) < 3:
            polygon = lane_polygon(left, right)
        limit, is_default = _limit(r["speed_limit_mps"], lt)
        if r.get("nutruck_id") is not None:
            graph = {k: _json_ids(r["nutruck_" + k]) for k in ("predecessors", "successors", "left_neighbors", "right_neighbors")}
            is_inter = bool(r["nutruck_is_intersection"])
        elif is_conn:
            graph = {"predecessors": tuple(lane_id[int(x)] for x in (r["exit_lane_fid"],) if x is not None and int(x) in lane_id),
                     "successors": tuple(lane_id[int(x)] for x in (r["entry_lane_fid"],) if x is not None and int(x) in lane_id),
                     "left_neighbors": (), "right_neighbors": ()}
        else:
            li = r["lane_index"]
            nb = lambda k: tuple(lane_id[x] for x in [by_group_index.get((r["lane_group_fid"], k))] if x is not None)  # noqa: E731
            graph = {"predecessors": tuple(lane_id[x] for x in pred[f] if x in lane_id),
                     "successors": tuple(lane_id[x] for x in succ[f] if x in lane_id),
                     "left_neighbors": nb(li - 1) if li is not None else (),
                     "right_neighbors": nb(li + 1) if li is not None else ()}
        if len(centre) < 2:
            raise ScenarioError(f"{g.path}: {owner} has a baseline path of {len(centre)} point(s)")
        lanes.append((f, Lane(lane_id[f], centre, left, right, polygon, limit, is_default, lt, is_conn, is_inter,
                              roadblock_id=roadblock, **graph)))
    lanes.sort(key=lambda x: x[0])

    def areas(rows) -> list[Area]:
        return [Area(rid(r, str(r["fid"])), _coords(r["geom"])) for r in rows if r["geom"] is not None]

    stop_kinds = nf.STOP_POLYGON_TYPES
    tl_lanes: dict[int, list[str]] = {}
    for r in L["lane_connectors"]:
        for s in str(r["traffic_light_stop_line_fids"] or "").replace(" ", "").split(","):
            if s.lstrip("-").isdigit() and r["fid"] in lane_id:
                tl_lanes.setdefault(int(s), []).append(lane_id[r["fid"]])
    stops = []
    for r in L["stop_polygons"]:
        t = r["stop_polygon_type_fid"]
        kind = stop_kinds[int(t)] if t is not None and 0 <= int(t) < len(stop_kinds) else "unknown"
        lane_ids = _json_ids(r["nutruck_lane_ids"]) if r.get("nutruck_id") is not None else tuple(tl_lanes.get(r["fid"], ()))
        stops.append(StopLine(rid(r, str(r["fid"])), _coords(r["geom"]), lane_ids, kind))
    # nuPlan's DRIVABLE_AREA includes the intersections; a nuTruck map keeps its drivable areas apart from them
    drivable = [a for layer in nf.DRIVABLE_AREA_LAYERS if not (nutruck and layer == "intersections") for a in areas(L[layer])]
    m = MapData({l.id: l for _, l in lanes}, drivable, areas(L["crosswalks"]), stops, areas(L["intersections"]),
                g.meta.get("nutruck_map_name", g.path.parent.parent.name))
    return m, _MapIds(lane_id, roadblock_ids, nutruck)
