"""Any :class:`Scenario` -> nuPlan-format files: a log ``.db`` and a map ``.gpkg`` (see docs/data.md, "nuPlan format").

Layout of ``out_dir``: ``<log_name>.db`` per scenario, ``maps/<location>/<MAP_VERSION>/map.gpkg`` per scenario
map (our maps are scene-local, so every scenario gets its own location, named like its log) and
``maps/nuplan-maps-v1.0.json`` listing every location written there (merged with what is already there), plus
an empty placeholder map for each nuPlan city the catalogue lacks (the devkit opens all four when it starts).
The files run in the unmodified nuplan-devkit (``tools/parity``).

The log, in nuPlan's time base:

* one ``lidar_pc`` (channel ``MergedPointCloud``) every 50 ms: the 10 Hz scenario is interpolated to 20 Hz
  (linear in the box centre, the unwrapped heading and the velocities; a half step is valid where both
  neighbours are; traffic-light states are held from the previous 10 Hz sample); the first and last link
  to tokens outside the file (never NULL, which the devkit cannot read);
* ``ego_pose`` is the **rear-axle** pose (``EgoTrack.rear_axle_to_center`` behind the box centre), ``z = 0``,
  quaternion from the yaw, the rear axle's velocity and acceleration in the vehicle frame and the yaw rate in
  ``angular_rate_z``;
* one ``scenario_tag`` row per tag of the scenario (``nuplan_format.UNTAGGED_SCENARIO_TYPE`` if it has none)
  on the lidar_pc 3 s after the window start, so that nuPlan's ``[t_tag - 3 s, t_tag + 12 s]`` extraction
  lands on the window;
* scenes of 1 s (20 lidar_pcs) aligned on the tagged lidar_pc (shorter when the rest of the log is under 3 s),
  named ``scene-0000``... in time order, so that the tagged scene has at least two scenes before and two after
  it (nuPlan's valid-scene rule); every scene carries the route (``roadblock_ids``: the lane groups of the
  route carried on past the expert, :func:`route_ahead`) and the goal;
* a window shorter than 15 s ends the log at the window end; history and window shorter than nuPlan's
  2 s + 15 s are written, flagged in ``nutruck_meta`` and warned about (``strict=True`` refuses them); a
  window under 3.1 s cannot carry nuPlan's -3 s tag offset and is refused.

The map: every lane connector names a lane at both ends (a stub lane where it meets none, :class:`_Stub`), so
that no id column the devkit reads is NULL.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import re
import sqlite3
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from . import nuplan_format as nf
from .common import extend_route, reach_distance
from .schema import CARPARK, DT, Lane, Scenario, ScenarioError, validate

MAP_VERSION = "nutruck-1"
"""The map version directory the writer uses for every location it writes."""

TAG_STEPS = nf.TAG_OFFSET_US // int(DT * 1e6)  # 30: the tag lies 3 s after the window start
MIN_WINDOW_STEPS = TAG_STEPS + 1  # the tag needs lidar_pcs after it for the two scenes that must follow


def write_nuplan(scenarios: list[Scenario], out_dir: Path, strict: bool = False) -> list[Path]:
    """Write every scenario as a nuPlan log plus its map; return the written paths (``.db``, ``.gpkg``, json).

    ``strict``: refuse (ScenarioError) a scenario with less than nuPlan's 2 s of history or a window shorter
    than 15 s instead of writing it flagged.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    maps_root = out_dir / "maps"
    json_path = maps_root / nf.MAPS_JSON
    catalogue = {}
    if json_path.exists():
        try:
            catalogue = json.loads(json_path.read_text())
        except ValueError as e:
            raise ScenarioError(f"{json_path}: not a valid maps catalogue ({e})") from e
    written: list[Path] = []
    names: dict[str, str] = {}
    for s in scenarios:
        validate(s)
        log_name = log_name_for(s)
        if log_name in names:
            raise ScenarioError(f"scenarios {names[log_name]!r} and {s.id!r} both map to log name {log_name!r}")
        names[log_name] = s.id
        plan = _plan(s, log_name, strict)
        gpkg = maps_root / log_name / MAP_VERSION / "map.gpkg"
        index = _write_map(s, gpkg)
        db = out_dir / f"{log_name}.db"
        _write_log(s, db, plan, index)
        catalogue[log_name] = {"version": MAP_VERSION, "layers": {}}
        written += [db, gpkg]
    if scenarios:
        written += _write_city_placeholders(maps_root, catalogue)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(catalogue, indent=1, sort_keys=True))
        written.append(json_path)
    return written


def _write_city_placeholders(maps_root: Path, catalogue: dict) -> list[Path]:
    """An empty map under each of nuPlan's four city names that the catalogue does not list yet.

    The devkit's map database (``GPKGMapsDB``) opens the map of every one of the four nuPlan cities when it
    starts, whatever map a log uses; a map root holding only scene-local maps would stop it there.  The
    placeholders are valid GeoPackages with every layer empty (``meta.nutruck_placeholder``); no log written
    here refers to them, and a city the catalogue already lists (a real nuPlan map root) is left alone."""
    out = []
    for city in sorted(nf.NUPLAN_MAP_VERSIONS):
        if city in catalogue:
            continue
        gpkg = maps_root / city / MAP_VERSION / "map.gpkg"
        if not gpkg.exists():
            epsg = nf.utm_epsg_for(city)
            _write_gpkg(gpkg, {}, [("geographicCoordSystem", "epsg:4326"), ("projectedCoordSystem", f"epsg:{epsg}"),
                                   ("nutruck_format", nf.FORMAT_TAG),
                                   ("nutruck_placeholder", "empty: the nuPlan devkit opens every city map when it starts")],
                        epsg)
            out.append(gpkg)
        catalogue[city] = {"version": MAP_VERSION, "layers": {}}
    return out


def log_name_for(s: Scenario) -> str:
    """The log (and map location) name of a scenario: its id with anything but ``[A-Za-z0-9_.-]`` as ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s.id).strip("_") or "scenario"


def route_ahead(s: Scenario) -> list[str]:
    """The lane route a log carries (``scene.roadblock_ids``, as lane groups): the scenario's route, then on
    along the lane graph for as far as an ego gets in the window (:func:`.common.extend_route`,
    :func:`.common.reach_distance`).  nuPlan's route is the drive's mission, which runs on past the scenario;
    a route that ends where the expert stopped would stop a planner there (the devkit's IDM planner drives to
    the end of its route and refuses a route of one roadblock).  ``nutruck_meta`` keeps the scenario's own
    route, which nuTruck's reader returns."""
    return extend_route(list(s.route.lane_ids), s.map, reach_distance(s.sim_num_steps))


# ------------------------------------------------------------------------------------------------ time plan


@dataclass
class _Plan:
    log_name: str
    steps: int
    """10 Hz samples written (the scenario up to ``end``)."""
    window_start: int
    window_steps: int
    tag_pc: int
    """Index of the tagged lidar_pc (20 Hz)."""
    scene_of_pc: np.ndarray
    """``(N20,)`` scene index of every lidar_pc."""
    flags: dict = field(default_factory=dict)


def _plan(s: Scenario, log_name: str, strict: bool) -> _Plan:
    h, n = s.sim_start_index, s.sim_num_steps
    if n > nf.WINDOW_US // int(DT * 1e6):
        raise ScenarioError(f"scenario {s.id}: window of {n * DT:.1f} s is longer than nuPlan's 15 s")
    if n < MIN_WINDOW_STEPS:
        raise ScenarioError(
            f"scenario {s.id}: window of {n * DT:.1f} s is too short for a nuPlan log: the tag lies 3 s after the"
            f" window start and needs at least {(MIN_WINDOW_STEPS - TAG_STEPS) * DT:.1f} s after it")
    end = s.num_steps - 1 if n == 150 else h + n  # a short window ends the log, so the reader finds it again
    history_s, window_s = min(h, 20) * DT, n * DT
    problems = []
    if h < 20:
        problems.append(f"{h * DT:.1f} s of history before the window (nuPlan's simulation buffer wants 2 s)")
    if n < 150:
        problems.append(f"a {n * DT:.1f} s window (nuPlan's is 15 s)")
    if problems and strict:
        raise ScenarioError(f"scenario {s.id}: too short for nuPlan: " + " and ".join(problems))
    if problems:
        warnings.warn(f"scenario {s.id}: written as a short nuPlan log: " + " and ".join(problems)
                      + "; flagged in nutruck_meta", stacklevel=3)
    n20 = 2 * end + 1
    tag_pc = 2 * (h + TAG_STEPS)
    block = min(nf.SCENE_LIDAR_PCS, (n20 - tag_pc) // 3)
    k = np.arange(n20)
    scene = (k - tag_pc) // block
    scene -= scene[0]
    flags = {"history_s": round(history_s, 3), "window_s": round(window_s, 3), "complete": not problems,
             "problems": problems}
    return _Plan(log_name, end + 1, h, n, tag_pc, scene, flags)


def _upsample(a: np.ndarray) -> np.ndarray:
    """``(..., T)`` at 10 Hz -> ``(..., 2T - 1)`` at 20 Hz, midpoints between samples."""
    out = np.empty(a.shape[:-1] + (2 * a.shape[-1] - 1,), dtype=np.float64)
    out[..., ::2] = a
    out[..., 1::2] = 0.5 * (a[..., :-1] + a[..., 1:])
    return out


def _upsample_valid(v: np.ndarray) -> np.ndarray:
    out = np.empty(v.shape[:-1] + (2 * v.shape[-1] - 1,), dtype=bool)
    out[..., ::2] = v
    out[..., 1::2] = v[..., :-1] & v[..., 1:]
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class _Tokens:
    """Deterministic 8-byte tokens: 3 bytes of the log name's hash, 1 byte per table, a 4-byte counter."""

    CODES = {t: i + 1 for i, t in enumerate(
        ["log", "lidar", "lidar_pc", "ego_pose", "track", "category", "lidar_box", "scene", "scenario_tag",
         "traffic_light_status"])}

    def __init__(self, log_name: str):
        self.prefix = hashlib.blake2b(log_name.encode(), digest_size=3).digest()

    def make(self, table: str, idx) -> list[bytes]:
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        head = self.prefix + bytes([self.CODES[table]])
        return [head + b for b in map(bytes, idx.astype(">u4").view(np.uint8).reshape(-1, 4))]

    def one(self, table: str, i: int) -> bytes:
        return self.make(table, [i])[0]


# ------------------------------------------------------------------------------------------------------ map


@dataclass
class _MapIndex:
    lane_fid: dict[str, int]
    roadblock_fids: dict[str, list[int]]
    epsg: int
    synthetic_out: dict[str, list[int]]
    """Lane id -> the synthetic connectors leaving it."""
    group_of: dict[str, int]
    """Lane id -> the fid of its nuPlan lane group or lane group connector."""
    pair_group: dict[tuple[int, int], int]
    """(lane group fid, lane group fid) -> the synthetic lane group connector of their lane -> lane edges."""

    def route_groups(self, lane_ids: list[str], lanes: dict[str, Lane]) -> list[int]:
        """nuPlan's route of a lane route: the lane groups and lane group connectors it passes, in order, the
        synthetic group connector of each lane -> lane step included (nuPlan's route search moves from group to
        group and only along the interior lanes of the route's groups)."""
        out: list[int] = []
        for i, lane_id in enumerate(lane_ids):
            g = self.group_of[lane_id]
            if i and not lanes[lane_id].is_connector and not lanes[lane_ids[i - 1]].is_connector:
                between = self.pair_group.get((self.group_of[lane_ids[i - 1]], g))
                if between is not None and (not out or out[-1] != between):
                    out.append(between)
            if not out or out[-1] != g:
                out.append(g)
        return out

    def light_fids(self, lane: Lane, lanes: dict[str, Lane]) -> list[int]:
        """Where a traffic light of ``lane`` goes in ``traffic_light_status`` (nuPlan keeps lights on lane
        connectors only): the lane itself if it is a connector, else the connectors leaving it (its connector
        successors and the synthetic connectors of its lane -> lane edges); a lane with none keeps its own fid."""
        if lane.is_connector:
            return [self.lane_fid[lane.id]]
        out = [self.lane_fid[q] for q in lane.successors if q in lanes and lanes[q].is_connector]
        return out + self.synthetic_out.get(lane.id, []) or [self.lane_fid[lane.id]]


STUB_LENGTH_M = 0.01
"""Length of the stub lane the writer puts at a lane connector's end that meets no lane (see :class:`_Stub`)."""

STUB_HALF_WIDTH_M = 1e-6
"""Half the width of a stub lane's polygon: the devkit's metrics take a point in two lanes for an error, and a
stub sits where a lane of the map may be; a polygon this thin is never found at a pose."""


class _Ref:
    """A fid that is given out after the map's other fids (so that adding stubs changes no other fid)."""

    fid: int | None = None


@dataclass
class _Stub:
    """A stub lane at the end of a lane connector that meets no lane: nuPlan's lane graph runs lane -> connector
    -> lane, every connector naming the lane it leaves (``exit_lane_fid``) and the lane it enters
    (``entry_lane_fid``), and the devkit fails on a missing one.  A connector at the edge of a scene-local map,
    or one chained to another connector, has none at that end; it gets a stub lane there, ``STUB_LENGTH_M``
    long, straight on from the connector's end (or back from its start), with the connector's boundaries but a
    polygon ``2 * STUB_HALF_WIDTH_M`` wide (no pose lies in it), in a lane group of its own, flagged
    ``nutruck_synthetic`` (nuTruck's reader skips it).  Its speed limit is that of the
    lane at the connector's other end (or none), so that nuPlan's rule for a connector (the largest limit of
    its entry and exit lanes) gives what nuTruck's gives (the largest limit of the lanes it has).  A
    connector that starts where a stubbed connector ends shares that stub, so the chain stays connected."""

    connector: Lane
    at_end: bool
    limit: float | None
    lane: _Ref = field(default_factory=_Ref)
    group: _Ref = field(default_factory=_Ref)

    def geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline, left and right boundary, two points each."""
        c = self.connector
        line = c.centerline if self.at_end else c.centerline[::-1]
        step = line[-1] - line[-2]
        norm = float(np.hypot(*step))
        step = step / norm if norm > 0 else np.array([1.0, 0.0])
        k = -1 if self.at_end else 0
        ends = [line[-1], c.left_boundary[k], c.right_boundary[k]]
        out = [np.stack([e, e + STUB_LENGTH_M * step]) for e in ends]
        return tuple(x if self.at_end else x[::-1] for x in out)


def _joint(a: Lane, b: Lane) -> shapely.LineString:
    """The centreline of the synthetic connector of a lane -> lane edge: from the end of ``a`` to the start of
    ``b``; where they meet (AV2, CommonRoad), ``STUB_LENGTH_M`` across the joint along both lanes, since the
    devkit refuses a baseline path of length 0."""
    p, q = a.centerline[-1], b.centerline[0]
    if np.hypot(*(q - p)) >= STUB_LENGTH_M:
        return shapely.LineString([p, q])

    def unit(d):
        n = float(np.hypot(*d))
        return d / n if n > 0 else np.array([1.0, 0.0])

    half = 0.5 * STUB_LENGTH_M
    return shapely.LineString([p - half * unit(a.centerline[-1] - a.centerline[-2]), q + half * unit(b.centerline[1] - b.centerline[0])])


def _resolve(rows: list[tuple]) -> list[tuple]:
    return [tuple(v.fid if isinstance(v, _Ref) else v for v in r) for r in rows]


def _write_map(s: Scenario, path: Path) -> _MapIndex:
    m = s.map
    epsg = nf.utm_epsg_for(s.metadata.city or m.name)
    counter = iter(range(1, 1 << 31))
    layers: dict[str, list[tuple]] = {name: [] for name in nf.MAP_LAYERS}
    lanes = list(m.lanes.values())
    fid = {lane.id: next(counter) for lane in lanes}

    # lane groups (roadblocks): one nuPlan group per (roadblock, is_connector); a lane without a roadblock gets
    # its own synthetic group named like the lane (what derive_route uses as its roadblock id)
    groups: dict[tuple[str, bool], list[Lane]] = {}
    for lane in lanes:
        groups.setdefault((lane.roadblock_id or lane.id, lane.is_connector), []).append(lane)
    group_fid = {key: next(counter) for key in groups}
    roadblock_fids: dict[str, list[int]] = {}
    for (gid, is_conn), members in groups.items():
        roadblock_fids.setdefault(gid, []).append(group_fid[(gid, is_conn)])

    def poly(ring: np.ndarray, lane: Lane | None = None):
        ring = np.asarray(ring, np.float64)
        if len(ring) >= 3:
            return shapely.Polygon(ring)
        if lane is not None:
            return shapely.Polygon(np.concatenate([lane.left_boundary, lane.right_boundary[::-1]]))
        return shapely.LineString(ring).buffer(0.05) if len(ring) == 2 else shapely.Point(ring[0]).buffer(0.05)

    def ids(xs) -> str:
        return json.dumps(list(xs))

    intersections = [(next(counter), a) for a in m.intersections]
    inter_polys = [(f, shapely.Polygon(a.polygon)) for f, a in intersections if len(a.polygon) >= 3]

    def intersection_of(lane: Lane):
        if not lane.is_intersection:
            return None
        mid = shapely.Point(lane.centerline[len(lane.centerline) // 2])
        for f, p in inter_polys:
            if p.buffer(0.5).contains(mid):
                return f
        return None

    stop_fids = {st.id: next(counter) for st in m.stop_lines}
    tl_stops: dict[str, list[int]] = {}
    for st in m.stop_lines:
        if st.kind == "traffic_light":
            for lid in st.lane_ids:
                tl_stops.setdefault(lid, []).append(stop_fids[st.id])

    def limit(lane: Lane):
        return None if lane.speed_limit_is_default else float(lane.speed_limit)

    # nuPlan's lane graph is lane -> connector -> lane, one exit and one entry lane per connector (a stub where
    # there is none); of several, the one on the route (the route must be a chain in nuPlan's graph), else
    # the first
    plain = {lane.id for lane in lanes if not lane.is_connector}
    on_route = set(route_ahead(s))
    connectors = [lane for lane in lanes if lane.is_connector]
    exit_of: dict[str, str | _Stub] = {}
    entry_of: dict[str, str | _Stub] = {}
    stubs: list[_Stub] = []

    def pick(ids) -> str | None:
        ids = [x for x in ids if x in plain]
        return next((x for x in ids if x in on_route), ids[0] if ids else None)

    for c in connectors:
        before, after = pick(c.predecessors), pick(c.successors)
        if after is None:
            after = _Stub(c, True, limit(m.lanes[before]) if before is not None else None)
            stubs.append(after)
        entry_of[c.id] = after
    for c in connectors:
        before = pick(c.predecessors)
        if before is None:  # after a connector that ends in a stub: share it
            before = next((entry_of[p] for p in c.predecessors if isinstance(entry_of.get(p), _Stub)), None)
        if before is None:
            after = entry_of[c.id]
            before = _Stub(c, False, limit(m.lanes[after]) if isinstance(after, str) else None)
            stubs.append(before)
        exit_of[c.id] = before

    def lane_ref(x: str | _Stub):
        return x.lane if isinstance(x, _Stub) else fid[x]

    def group_ref(x: str | _Stub):
        return x.group if isinstance(x, _Stub) else group_fid[(m.lanes[x].roadblock_id or x, False)]

    for (gid, is_conn), members in groups.items():
        geom = _union([poly(l.polygon, l) for l in members])
        synthetic = int(members[0].roadblock_id is None)
        if not is_conn:
            layers["lane_groups_polygons"].append((group_fid[(gid, False)], geom, gid, synthetic))
        else:
            first = next((x for x in members if x.id in on_route), members[0])
            frm, to = group_ref(exit_of[first.id]), group_ref(entry_of[first.id])
            inter = next((f for f in map(intersection_of, members) if f is not None), None)
            layers["lane_group_connectors"].append((group_fid[(gid, True)], geom, frm, to, inter, gid, synthetic))

    def boundary(line: np.ndarray) -> int:
        f = next(counter)
        layers["boundaries"].append((f, shapely.LineString(line), 0))
        return f

    for lane in lanes:
        lf, rf = boundary(lane.left_boundary), boundary(lane.right_boundary)
        extra = (lane.id, int(lane.lane_type), int(lane.is_intersection), ids(lane.predecessors),
                 ids(lane.successors), ids(lane.left_neighbors), ids(lane.right_neighbors))
        cl = shapely.LineString(lane.centerline)
        gkey = (lane.roadblock_id or lane.id, lane.is_connector)
        if not lane.is_connector:
            index = _lane_index(lane, groups[gkey])
            layers["lanes_polygons"].append(
                (fid[lane.id], poly(lane.polygon, lane), fid[lane.id], group_fid[gkey], index, limit(lane), lf, rf) + extra + (0,))
            layers["baseline_paths"].append((next(counter), cl, fid[lane.id], None))
        else:
            exit_f, entry_f = lane_ref(exit_of[lane.id]), lane_ref(entry_of[lane.id])
            stops = ",".join(str(f) for f in tl_stops.get(lane.id, []))
            layers["lane_connectors"].append(
                (fid[lane.id], cl, exit_f, entry_f, group_fid[gkey], limit(lane), stops) + extra + (0,))
            layers["gen_lane_connectors_scaled_width_polygons"].append(
                (next(counter), poly(lane.polygon, lane), fid[lane.id], lf, rf))
            layers["baseline_paths"].append((next(counter), cl, None, fid[lane.id]))

    # nuPlan joins lanes only through connectors: a lane -> lane edge gets a synthetic connector (flagged, so
    # that the reader restores the direct edge) inside a synthetic roadblock connector per pair of groups
    edges = list(dict.fromkeys([(a.id, b) for a in lanes for b in a.successors if a.id in plain and b in plain]
                               + [(p, a.id) for a in lanes for p in a.predecessors if a.id in plain and p in plain]))
    pair_conn: dict[tuple[int, int], tuple[int, list]] = {}
    synthetic_out: dict[str, list[int]] = {}
    for a_id, b_id in edges:
        a, b = m.lanes[a_id], m.lanes[b_id]
        ga, gb = group_fid[(a.roadblock_id or a.id, False)], group_fid[(b.roadblock_id or b.id, False)]
        gfid, geoms = pair_conn.setdefault((ga, gb), (next(counter), []))
        left = np.stack([a.left_boundary[-1], b.left_boundary[0]])
        right = np.stack([a.right_boundary[-1], b.right_boundary[0]])
        quad = shapely.Polygon(np.concatenate([left, right[::-1]]))
        if not quad.is_valid or quad.area < 1e-6:
            quad = shapely.LineString(np.concatenate([left, right[::-1]])).buffer(0.05)
        geoms.append(quad)
        cf = next(counter)
        joint = _joint(a, b)
        synthetic_out.setdefault(a_id, []).append(cf)
        limit_ab = limit(a) if a.speed_limit_is_default == b.speed_limit_is_default else None
        stops = ",".join(str(f) for f in tl_stops.get(a_id, []))
        layers["lane_connectors"].append(
            (cf, joint, fid[a_id], fid[b_id], gfid, limit_ab, stops)
            + (None, int(a.lane_type), 0, "[]", "[]", "[]", "[]", 1))
        layers["gen_lane_connectors_scaled_width_polygons"].append((next(counter), quad, cf, boundary(left), boundary(right)))
        layers["baseline_paths"].append((next(counter), joint, None, cf))
    for (ga, gb), (gfid, geoms) in pair_conn.items():
        layers["lane_group_connectors"].append((gfid, _union(geoms), ga, gb, None, None, 1))

    layers["intersections"] = [(f, shapely.Polygon(a.polygon), 0, a.id) for f, a in intersections if len(a.polygon) >= 3]
    kinds = {k: i for i, k in enumerate(nf.STOP_POLYGON_TYPES)}
    layers["stop_polygons"] = [(stop_fids[st.id], poly(st.polygon), kinds.get(st.kind, 5), st.id, ids(st.lane_ids))
                               for st in m.stop_lines]
    layers["crosswalks"] = [(next(counter), poly(a.polygon), a.id) for a in m.crosswalks]
    # car parks go to nuPlan's own layer (fids in the map's order, by which the reader restores it)
    for a in m.drivable_areas:
        layer = "carpark_areas" if a.kind == CARPARK else "generic_drivable_areas"
        layers[layer].append((next(counter), poly(a.polygon), a.id))

    for st in stubs:  # their fids come last, so that every other fid is as without them
        st.lane.fid, st.group.fid = next(counter), next(counter)
        centre, left, right = st.geometry()
        area = shapely.LineString(centre).buffer(STUB_HALF_WIDTH_M, cap_style="flat")
        layers["lane_groups_polygons"].append((st.group.fid, area, None, 1))
        layers["lanes_polygons"].append((st.lane.fid, area, st.lane.fid, st.group.fid, 0, st.limit, boundary(left),
                                         boundary(right), None, int(st.connector.lane_type), 0, "[]", "[]", "[]", "[]", 1))
        layers["baseline_paths"].append((next(counter), shapely.LineString(centre), st.lane.fid, None))
    layers = {name: _resolve(rows) for name, rows in layers.items()}

    meta = [("geographicCoordSystem", "epsg:4326"), ("projectedCoordSystem", f"epsg:{epsg}"),
            ("nutruck_format", nf.FORMAT_TAG),
            ("nutruck_frame", "coordinates are the scenario's own metric map frame, labelled with the UTM zone "
                              "of its city; they are not true UTM coordinates"),
            ("nutruck_map_name", m.name)]
    _write_gpkg(path, layers, meta, epsg)
    group_of = {lane.id: group_fid[(lane.roadblock_id or lane.id, lane.is_connector)] for lane in lanes}
    return _MapIndex(fid, roadblock_fids, epsg, synthetic_out, group_of, {k: v[0] for k, v in pair_conn.items()})


def _union(polys: list):
    """Union of polygons that may be invalid (self-touching source rings): a roadblock's area."""
    return shapely.union_all(shapely.make_valid(np.array(polys, dtype=object)))


def _lane_index(lane: Lane, members: list[Lane]) -> int:
    """nuPlan's ``lane_index`` (0 = leftmost) within the lane group, from the left-neighbour chain."""
    by_id = {l.id: l for l in members}
    i, cur, seen = 0, lane, {lane.id}
    while True:
        left = next((x for x in cur.left_neighbors if x in by_id and x not in seen), None)
        if left is None:
            return i
        seen.add(left)
        cur, i = by_id[left], i + 1


def _new_db(path: Path) -> sqlite3.Connection:
    """A fresh SQLite file written in one transaction, without a journal (an interrupted write leaves a file
    that the reader rejects as corrupt, never a half-written one that looks whole)."""
    if path.exists():
        path.unlink()
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("PRAGMA journal_mode = OFF")
    con.execute("PRAGMA synchronous = OFF")
    return con


def _write_gpkg(path: Path, layers: dict[str, list[tuple]], meta: list[tuple[str, str]], epsg: int) -> None:
    """A GeoPackage 1.3 file: the required tables, one feature table per layer, an attributes table ``meta``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    con = _new_db(path)
    try:
        con.execute("PRAGMA application_id = 1196444487")  # 'GPKG'
        con.execute("PRAGMA user_version = 10300")
        con.execute("BEGIN")
        for ddl in """
            CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY,
                organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL,
                description TEXT);
            CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL,
                identifier TEXT UNIQUE, description TEXT DEFAULT '',
                last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
                min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER,
                CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id));
            CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL,
                geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL,
                CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
                CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
                CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id));
        """.split(";")[:-1]:
            con.execute(ddl)
        zone = epsg % 100
        con.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", [
            ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
            ("WGS 84 geodetic", 4326, "EPSG", 4326, nf.WGS84_WKT, "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid"),
            (f"WGS 84 / UTM zone {zone}{'N' if epsg // 100 == 326 else 'S'}", epsg, "EPSG", epsg, nf.utm_wkt(epsg), None),
        ])
        for name, (gtype, cols) in nf.MAP_LAYERS.items():
            allcols = cols + nf.NUTRUCK_LAYER_COLUMNS.get(name, [])
            coldefs = "".join(f", {c} {t}" for c, t in allcols)
            con.execute(f"CREATE TABLE {name} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, geom {gtype}{coldefs})")
            rows = layers.get(name, [])
            width = 2 + len(allcols)
            for r in rows:
                if len(r) != width:
                    raise AssertionError(f"layer {name}: row of {len(r)} values, expected {width}")
            blobs = [(r[0], nf.gpkg_geometry(r[1], epsg)) + tuple(r[2:]) for r in rows]
            con.executemany(f"INSERT INTO {name} VALUES ({', '.join('?' * width)})", blobs)
            if rows:
                b = np.array([r[1].bounds for r in rows if not r[1].is_empty])
                ext = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
            else:
                ext = (None, None, None, None)
            con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, min_x, min_y, max_x, max_y, srs_id)"
                        " VALUES (?, 'features', ?, ?, ?, ?, ?, ?)", (name, name, *ext, epsg))
            con.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (name, gtype, epsg))
        con.execute("CREATE TABLE meta (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT, value TEXT)")
        con.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", meta)
        con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta', 'attributes', 'meta')")
        con.execute("COMMIT")
    finally:
        con.close()


# ------------------------------------------------------------------------------------------------------ log


def _fill_invalid(a: np.ndarray, valid: np.ndarray) -> np.ndarray:
    idx = np.flatnonzero(valid)
    return np.interp(np.arange(len(a)), idx, a[idx])


def _json_safe(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            json.dumps(v)
            out[str(k)] = v
        except (TypeError, ValueError):
            continue
    return out


def _write_log(s: Scenario, path: Path, plan: _Plan, index: _MapIndex) -> None:
    T = plan.steps
    n20 = 2 * T - 1
    tok = _Tokens(plan.log_name)
    t_us = int(s.start_time_us) + np.arange(n20, dtype=np.int64) * nf.LIDAR_DT_US
    ego, tracks = s.ego, s.tracks
    ev = ego.valid[:T].astype(bool)
    if not ev.any():
        raise ScenarioError(f"scenario {s.id}: the ego has no valid sample")

    # ego at 20 Hz: box centre -> rear axle; velocities and accelerations of the rear axle in the vehicle frame
    x, y = _fill_invalid(ego.x[:T], ev), _fill_invalid(ego.y[:T], ev)
    hd = np.unwrap(_fill_invalid(ego.heading[:T], ev))
    vx, vy = _fill_invalid(ego.vx[:T], ev), _fill_invalid(ego.vy[:T], ev)
    omega = np.gradient(hd, DT) if T > 1 else np.zeros(T)
    x, y, hd, vx, vy, omega = (_upsample(a) for a in (x, y, hd, vx, vy, omega))
    d = float(ego.rear_axle_to_center)
    c, sn = np.cos(hd), np.sin(hd)
    xr, yr = x - d * c, y - d * sn
    vrx, vry = vx + omega * d * sn, vy - omega * d * c  # v_rear = v_centre - omega x r
    ax, ay = (np.gradient(v, nf.LIDAR_DT_US * 1e-6) if n20 > 1 else np.zeros(n20) for v in (vrx, vry))
    qw, qx, qy, qz = nf.yaw_to_quaternion(_wrap(hd))
    log_tok = tok.one("log", 0)
    pose_tok = tok.make("ego_pose", np.arange(n20 + 1))
    zeros = np.zeros(n20)
    cols = [a.tolist() for a in (xr, yr, zeros, qw, qx, qy, qz, c * vrx + sn * vry, -sn * vrx + c * vry, zeros,
                                 c * ax + sn * ay, -sn * ax + c * ay, zeros, zeros, zeros, omega)]
    ego_rows = list(zip(pose_tok[:n20], t_us.tolist(), *cols, [index.epsg] * n20, [log_tok] * n20))
    goal_tok = None
    if s.goal is not None:
        gx, gy, gh = (float(v) for v in s.goal)
        gqw, gqx, gqy, gqz = (float(q) for q in nf.yaw_to_quaternion(np.array(_wrap(gh))))
        goal_tok = pose_tok[n20]
        ego_rows.append((goal_tok, int(t_us[-1]), gx - d * math.cos(gh), gy - d * math.sin(gh), 0.0, gqw, gqx, gqy, gqz,
                         0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, index.epsg, log_tok))

    # tracks at 20 Hz
    A = tracks.num_tracks
    tv = _upsample_valid(tracks.valid[:, :T].astype(bool)) if A else np.zeros((0, n20), bool)
    arrs = {f: _upsample(getattr(tracks, f)[:, :T]) if A else np.zeros((0, n20))
            for f in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    track_tok = tok.make("track", np.arange(A)) if A else []
    box_id = np.full((A, n20), -1, np.int64)
    tk, ta = np.nonzero(tv.T)  # boxes in (lidar_pc, track) order
    box_id[ta, tk] = np.arange(len(tk))
    box_tok = tok.make("lidar_box", np.arange(len(tk))) if len(tk) else []
    nxt = np.full(len(tk), -1)
    prv = np.full(len(tk), -1)
    ok = tk + 1 < n20
    nxt[ok] = box_id[ta[ok], tk[ok] + 1]
    ok = tk >= 1
    prv[ok] = box_id[ta[ok], tk[ok] - 1]
    pc_tok = tok.make("lidar_pc", np.arange(n20))
    vals = {f: a[ta, tk] for f, a in arrs.items()}
    zb = [0.0] * len(tk)
    box_rows = list(zip(box_tok, [pc_tok[k] for k in tk], [track_tok[a] for a in ta],
                        [box_tok[i] if i >= 0 else None for i in nxt], [box_tok[i] if i >= 0 else None for i in prv],
                        vals["x"].tolist(), vals["y"].tolist(), zb, vals["width"].tolist(), vals["length"].tolist(),
                        vals["height"].tolist(), vals["vx"].tolist(), vals["vy"].tolist(), zb,
                        _wrap(vals["heading"]).tolist(), [1.0] * len(tk)))
    cat_tok = {t: tok.one("category", i) for i, t in enumerate(nf.CATEGORY_NAMES)}
    track_rows = []
    for a in range(A):
        m = tracks.valid[a, :T]
        dims = [float(np.median(getattr(tracks, f)[a, :T][m])) if m.any() else 0.0 for f in ("width", "length", "height")]
        track_rows.append((track_tok[a], cat_tok[nf.ObjectType(int(tracks.types[a]))], *dims))

    # scenes, lidar_pcs, tags, traffic lights
    n_scenes = int(plan.scene_of_pc[-1]) + 1
    scene_tok = tok.make("scene", np.arange(n_scenes))
    for r in s.route.roadblock_ids:
        if r not in index.roadblock_fids:
            raise ScenarioError(f"scenario {s.id}: route roadblock {r!r} is not in the map")
    rb_text = " ".join(str(f) for f in index.route_groups(route_ahead(s), s.map.lanes))
    scene_rows = [(scene_tok[i], log_tok, f"scene-{i:04d}", goal_tok, rb_text) for i in range(n_scenes)]
    lidar_tok = tok.one("lidar", 0)
    # the log's first and last lidar_pc link to tokens outside the file (the log reads as cut from a longer
    # drive, as every real nuPlan scenario is): the devkit reads links as bytes and fails on NULL
    links = pc_tok + tok.make("lidar_pc", [n20, n20 + 1])
    pc_rows = [(pc_tok[k], links[k + 1] if k + 1 < n20 else links[n20 + 1], links[k - 1] if k else links[n20], pose_tok[k],
                lidar_tok, scene_tok[plan.scene_of_pc[k]], f"{plan.log_name}/{nf.LIDAR_CHANNEL}/{k:06d}.pcd", int(t_us[k]))
               for k in range(n20)]
    tags = list(s.metadata.tags) or [nf.UNTAGGED_SCENARIO_TYPE]
    tag_rows = [(tok.one("scenario_tag", i), pc_tok[plan.tag_pc], t, None) for i, t in enumerate(tags)]
    tl = s.traffic_lights
    tl_rows, targets = [], []
    for j, lid in enumerate(tl.lane_ids):
        if lid not in index.lane_fid:
            raise ScenarioError(f"scenario {s.id}: traffic light on lane {lid!r}, which is not in the map")
    if tl.lane_ids:
        st20 = np.repeat(tl.states[:T], 2, axis=0)[:n20]
        targets = [(j, f) for j, lid in enumerate(tl.lane_ids) for f in index.light_fids(s.map.lanes[lid], s.map.lanes)]
        tl_tok = tok.make("traffic_light_status", np.arange(n20 * len(targets)))
        tl_rows = [(tl_tok[k * len(targets) + i], pc_tok[k], f, nf.TRAFFIC_LIGHT_STATUS[int(st20[k, j])])
                   for k in range(n20) for i, (j, f) in enumerate(targets)]

    md = s.metadata
    meta = {
        "format": nf.FORMAT_TAG, "scenario_id": s.id, "source": md.source, "scene_id": md.scene_id, "city": md.city,
        "licence": md.licence, "tags": list(md.tags), "ego_track_id": md.ego_track_id, "log_name": md.log_name,
        "extra": _json_safe(md.extra),
        "ego": {"length": float(ego.length), "width": float(ego.width), "height": float(ego.height),
                "rear_axle_to_center": d, "invalid_steps": np.flatnonzero(~ev).tolist()},
        "tracks": [[track_tok[a].hex(), tracks.ids[a], tracks.source_types[a]] for a in range(A)],
        "route": {"lane_ids": list(s.route.lane_ids), "roadblock_ids": list(s.route.roadblock_ids),
                  "derived": bool(s.route.derived)},
        "traffic_lights": [[f, tl.lane_ids[j]] for j, f in targets],
        "nuplan": plan.flags,
    }
    con = _new_db(path)
    try:
        con.execute("BEGIN")
        for table, cols in nf.LOG_TABLES.items():
            defs = ", ".join(f"{c} {t}" + (" NOT NULL" if c == "token" or (table, c) in nf.LOG_NOT_NULL else "")
                             for c, t in cols)
            con.execute(f"CREATE TABLE {table} ({defs}, PRIMARY KEY (token))")
        for table, col in nf.LOG_INDEXES:
            con.execute(f"CREATE INDEX idx_{table}_{col} ON {table} ({col})")
        con.execute(f"CREATE TABLE {nf.NUTRUCK_META_TABLE} (key TEXT NOT NULL PRIMARY KEY, value TEXT)")

        def insert(table, rows):
            con.executemany(f"INSERT INTO {table} VALUES ({', '.join('?' * len(nf.LOG_TABLES[table]))})", rows)

        insert("log", [(log_tok, "nutruck:" + (md.source or "unknown"), "", int(s.start_time_us), plan.log_name,
                        md.city or plan.log_name, plan.log_name)])
        insert("lidar", [(lidar_tok, log_tok, nf.LIDAR_CHANNEL, "nutruck", pickle.dumps([0.0, 0.0, 0.0]),
                          pickle.dumps([1.0, 0.0, 0.0, 0.0]))])
        insert("ego_pose", ego_rows)
        insert("category", [(cat_tok[t], name, "") for t, name in nf.CATEGORY_NAMES.items()])
        insert("track", track_rows)
        insert("scene", scene_rows)
        insert("lidar_pc", pc_rows)
        insert("lidar_box", box_rows)
        insert("scenario_tag", tag_rows)
        insert("traffic_light_status", tl_rows)
        con.executemany(f"INSERT INTO {nf.NUTRUCK_META_TABLE} VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
        con.execute("COMMIT")
    finally:
        con.close()

