"""nuPlan map reader: a GeoPackage ``map.gpkg`` (the vector layers nuPlan's map API reads) -> :class:`MapData`.

* the layout: ``<map_root>/nuplan-maps-v1.0.json`` lists every location and its version, the map is
  ``<map_root>/<location>/<version>/map.gpkg`` (:func:`resolve_map`);
* the GeoPackage is read with ``sqlite3`` and the reader's own geometry decoder (no GDAL); layers in WGS84
  lon/lat (real nuPlan maps) are projected to ``meta.projectedCoordSystem``, layers already in that CRS (maps
  written by nuTruck) are read as they are;
* fids are nuPlan's ids (as strings); lanes and lane connectors become :class:`Lane` s, lane groups and lane
  group connectors their roadblocks; the graph is the ``nutruck_*`` columns' exact lists where a map has them
  (written by nuTruck), else nuPlan's own: predecessors and successors through the connectors'
  ``exit_lane_fid`` / ``entry_lane_fid``, neighbours ``lane_index +- 1`` within a group;
* the drivable area is nuPlan's ``DRIVABLE_AREA`` layers (a nuTruck map keeps its intersections apart); the
  ``carpark_areas`` among them are :data:`~.schema.CARPARK` areas.

See docs/data.md, "nuPlan format".
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely

from . import nuplan_format as nf
from .common import lane_polygon
from .schema import CARPARK, DEFAULT_SPEED_LIMITS, Area, Lane, LaneType, MapData, ScenarioError, StopLine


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
class MapIds:
    """How the log reader resolves the fids a log refers to (traffic lights, the route) in this map."""

    lane: dict[int, str]
    """Lane / lane-connector fid -> lane id."""
    roadblock: dict[int, str]
    """Lane group / lane group connector fid -> roadblock id."""
    nutruck: bool
    """The map was written by nuTruck (it carries the ``nutruck_*`` columns)."""
    lane_group: frozenset = frozenset()
    """The fids of ``roadblock`` that are lane groups (the devkit looks a route id up among them first); the
    others are lane group connectors."""


class _Gpkg:
    """Reads the layers of one GeoPackage, projecting lon/lat layers to ``projectedCoordSystem``."""

    def __init__(self, path: Path):
        self.path = path
        nf.check_sqlite_file(path, "GeoPackage map")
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


def read_nuplan_map(path: Path) -> tuple[MapData, MapIds]:
    """The map of a nuPlan ``map.gpkg`` (cached per file and modification time)."""
    path = Path(path)
    st = path.stat() if path.exists() else None
    return _read_map_cached(str(path), st.st_mtime_ns if st else 0, st.st_size if st else 0)


@lru_cache(maxsize=4)
def _read_map_cached(path_s: str, _mtime: int, _size: int) -> tuple[MapData, MapIds]:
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


def _read_map(g: _Gpkg) -> tuple[MapData, MapIds]:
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

    lane_rows = [r for r in L["lanes_polygons"] if not r.get("nutruck_synthetic")]  # the writer's stub lanes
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

    def areas(rows, kind: str = "") -> list[Area]:
        return [Area(rid(r, str(r["fid"])), _coords(r["geom"]), kind) for r in rows if r["geom"] is not None]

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
    # nuPlan's DRIVABLE_AREA includes the intersections; a nuTruck map keeps its drivable areas apart from them,
    # and its car parks among them in the map's order (the fids')
    layers = [layer for layer in nf.DRIVABLE_AREA_LAYERS if not (nutruck and layer == "intersections")]
    rows = [r for layer in layers for r in L[layer]]
    if nutruck:
        rows.sort(key=lambda r: r["fid"])
    carparks = {id(r) for r in L["carpark_areas"]}
    drivable = [a for r in rows for a in areas([r], CARPARK if id(r) in carparks else "")]
    m = MapData({l.id: l for _, l in lanes}, drivable, areas(L["crosswalks"]), stops, areas(L["intersections"]),
                g.meta.get("nutruck_map_name", g.path.parent.parent.name))
    return m, MapIds(lane_id, roadblock_ids, nutruck, frozenset(groups))
