"""nuPlan reader: a log ``.db`` (SQLite) plus its map ``.gpkg`` -> :class:`Scenario` (one per valid scenario tag).

What it reads, as the nuPlan devkit does (reference: docs/data.md, "nuPlan format"):

* candidates are the ``scenario_tag`` rows whose lidar_pc lies in a **valid scene**: scenes ordered by name,
  the first two and last two excluded (``row_num >= 3 AND row_num < cnt - 1``); several tags on one lidar_pc
  make one scenario (type ``MAX(type)``, all types as tags, except the writer's placeholder type of a scenario
  it wrote untagged);
* the window is ``[t_tag - 3 s, t_tag + 12 s]`` of the ``MergedPointCloud`` lidar_pcs, every second one taken
  (20 Hz -> 10 Hz, nuPlan's ``(row - 1) % 2 = 0``), plus up to 2 s of history before it, every second lidar_pc
  counting back from the window start, and up to 8 s of the log after it (``FUTURE_US``, the horizon of nuPlan's
  ``LogFuturePlanner``, which reads the recorded ego past the window's end), every second lidar_pc; the samples
  are put on the uniform 10 Hz grid from the first one (real nuPlan lidar timestamps deviate from it by a few
  ms, which nuPlan's own 0.1 s database interval ignores as well);
* the ego: ``ego_pose`` is the rear-axle pose with vehicle-frame velocities; the box centre lies
  ``rear_axle_to_center`` ahead, and its velocity adds the yaw rate (``angular_rate_z``) times that lever arm.
  Real nuPlan logs get the Pacifica's dimensions (:class:`.nuplan_format.Pacifica`); logs written by
  :func:`nutruck.scenario.nuplan_writer.write_nuplan` carry the true ones in ``nutruck_meta``;
* tracks from ``lidar_box`` by ``track_token`` (category -> :class:`ObjectType`), traffic lights per lane
  connector from ``traffic_light_status``, the route from the tagged scene's ``roadblock_ids`` (lanes within
  them: the stored lane route, or the lanes of those roadblocks the recorded ego drives through), the goal from
  ``scene.goal_ego_pose_token`` (rear axle -> box centre like the ego);
* the map from the GeoPackage layers (:mod:`.nuplan_map`, :func:`~.nuplan_map.read_nuplan_map`).

The map root is ``map_root``, else the ``maps/`` folder next to the ``.db``, else ``$NUPLAN_MAPS_ROOT``.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import numpy as np

from . import nuplan_format as nf
from .common import derive_route, reach_distance, unwrap_heading
from .nuplan_map import MapIds, read_nuplan_map, resolve_map
from .schema import (
    DT,
    EgoTrack,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    ScenarioError,
    Tracks,
    TrafficLights,
    TrafficLightState,
    validate,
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




def _open_db(path: Path) -> sqlite3.Connection:
    nf.check_sqlite_file(path, "nuPlan log")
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


def _select(pc_time: np.ndarray, tag: int) -> tuple[np.ndarray, int, int]:
    """lidar_pc indices of history + window + future for the tag at index ``tag``, the number of history samples
    and the number of window samples."""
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
    fut = []
    k = win[-1] + 2
    while k < len(pc_time) and len(fut) < nf.FUTURE_US // int(DT * 1e6) and pc_time[k] <= pc_time[win[-1]] + nf.FUTURE_US + tol:
        fut.append(k)
        k += 2
    return np.concatenate([np.array(hist[::-1], np.int64), win, np.array(fut, np.int64)]), len(hist), len(win)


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


def _scenario(con, path, meta, log_name, location, pcs, pc_time, tag, types, full_map: MapData, ids: MapIds) -> Scenario:
    sel, n_hist, n_win = _select(pc_time, tag)
    T = len(sel)
    tag_hex = pcs[tag][0].hex()
    sid = f"nuplan:{log_name}:{tag_hex}"
    if n_win < 2:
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
    mission: list[tuple[str, bool]] = []
    for f in (rb_text or "").split():
        rid = ids.roadblock.get(int(f), f) if f.lstrip("-").isdigit() else f
        if not roadblocks or roadblocks[-1] != rid:
            roadblocks.append(rid)
        entry = (rid, not (f.lstrip("-").isdigit() and int(f) in ids.lane_group))
        if not mission or mission[-1] != entry:
            mission.append(entry)
    goal = None
    if goal_tok is not None:
        g = con.execute("SELECT token, x, y, qw, qx, qy, qz, vx, vy, angular_rate_z FROM ego_pose WHERE token = ?",
                        (goal_tok,)).fetchone()
        if g is None:
            raise ScenarioError(f"{path}: scene goal refers to a missing ego_pose {bytes(goal_tok).hex()}")
        gx, gy, gh, _, _ = _ego_centre([g], d)
        goal = np.array([gx[0], gy[0], gh[0]])

    map_data = full_map if ids.nutruck else _crop(full_map, ego, tracks, n_hist, reach_distance(n_win - 1))
    if "route" in meta:  # a log written by nuTruck: its scenario's own route (the scene's runs on past it)
        route = Route(list(meta["route"]["lane_ids"]), list(meta["route"].get("roadblock_ids", roadblocks)),
                      bool(meta["route"]["derived"]), mission=mission)
    else:
        rb = set(roadblocks)
        sub = MapData({k: l for k, l in map_data.lanes.items() if (l.roadblock_id or k) in rb}, name=map_data.name)
        route = Route(derive_route(ego, sub, start=n_hist).lane_ids, roadblocks, derived=False, mission=mission)

    # a scenario that nuTruck wrote untagged carries the writer's placeholder type, not a tag
    kept_tags = () if meta.get("tags") == [] else tuple(types)
    extra = {"nuplan_token": tag_hex, "nuplan_scenario_type": max(types), "nuplan_map": location}
    if meta:
        extra.update({"source_scenario_id": meta.get("scenario_id"), "source": meta.get("source"),
                      "source_scene_id": meta.get("scene_id"), "nutruck_nuplan": meta.get("nuplan", {}),
                      "source_extra": meta.get("extra", {})})
    md = Metadata(source="nuplan", scene_id=f"{log_name}:{tag_hex}", city=meta.get("city", location) or location,
                  licence=meta.get("licence", LICENCE) or LICENCE, tags=kept_tags,
                  ego_track_id=meta.get("ego_track_id", "ego"), log_name=log_name, extra=extra)
    return validate(Scenario(sid, map_data, tracks, ego, lights, route, goal, int(pc_time[sel[0]]), n_hist,
                             n_win - 1, md))


def _crop(m: MapData, ego: EgoTrack, tracks: Tracks, start: int, reach: float) -> MapData:
    """The map elements whose vertices' bounding box lies within :data:`REAL_MAP_CROP_M` of the bounding box of
    the scenario's ego and tracks, or within ``reach`` of the ego at the window's ``start`` (where an ego that
    drives on past the expert can get; ``batch.crop_map`` narrows it to the lanes it can reach); relations to
    lanes outside are dropped."""
    xs = np.concatenate([ego.x[ego.valid], tracks.x[tracks.valid]])
    ys = np.concatenate([ego.y[ego.valid], tracks.y[tracks.valid]])
    lo = np.array([xs.min(), ys.min()]) - REAL_MAP_CROP_M
    hi = np.array([xs.max(), ys.max()]) + REAL_MAP_CROP_M
    if ego.valid[start]:
        at = np.array([ego.x[start], ego.y[start]])
        lo, hi = np.minimum(lo, at - reach), np.maximum(hi, at + reach)

    def near(ring: np.ndarray) -> bool:
        return len(ring) > 0 and bool(np.all(ring.min(0) <= hi) and np.all(ring.max(0) >= lo))

    keep = {k for k, l in m.lanes.items() if near(l.polygon) or near(l.centerline)}
    rel = ("predecessors", "successors", "left_neighbors", "right_neighbors")
    lanes = {k: dataclasses.replace(l, **{f: tuple(x for x in getattr(l, f) if x in keep) for f in rel})
             for k, l in m.lanes.items() if k in keep}
    return MapData(lanes, [a for a in m.drivable_areas if near(a.polygon)], [a for a in m.crosswalks if near(a.polygon)],
                   [st for st in m.stop_lines if near(st.polygon)], [a for a in m.intersections if near(a.polygon)], m.name)
