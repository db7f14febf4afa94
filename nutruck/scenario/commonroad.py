"""Reader for CommonRoad XML scenarios (versions 2018b and 2020a), parsed with the standard library.

A CommonRoad file is one scenario: a lanelet network, obstacles with recorded trajectories, traffic signs
and lights (2020a), and one or more planning problems.  The first planning problem becomes the ego.

* **Lanelets** become lanes: left/right bounds as given, centreline their arc-length mean, polygon left
  bound + reversed right bound; predecessors/successors as given; ``adjacentLeft/Right`` with
  ``drivingDir="same"`` are the neighbours (opposite-direction adjacency is not a neighbour); roadblocks are
  the connected groups of same-direction adjacency.  Lanelets of type ``crosswalk`` become crosswalks,
  ``sidewalk`` lanelets are dropped; lanelets an ``intersection`` lists as successors of its incomings are
  connectors inside an intersection.
* **Speed limits**: 2018b ``<speedLimit>`` (m/s) per lanelet; 2020a speed-limit signs (``R2-1``, ``274``)
  referenced by the lanelet, value in m/s.  A lanelet without one inherits its predecessors' limit when they
  agree (a sign holds until the next one); otherwise the default of its lane type, marked as default.
* **Traffic lights** (2020a): each cycle is expanded over the scenario's steps.  CommonRoad puts a light on
  the incoming lanelets that reference it (their stop line lies at their end); the schema, like nuPlan, keeps
  lights on the lanes they let in, so the states go to those lanelets' successors (the intersection
  lanelets), restricted to the light's ``direction`` where the intersection classifies the turns.
* **Obstacles**: rectangle/circle/polygon shapes, states with exact values or intervals (interval midpoints,
  shape centres), resampled to 0.1 s with :func:`~nutruck.scenario.common.interp_track` where the file's
  ``timeStepSize`` differs (``DEU_A9`` is at 0.2 s).
* **Ego**: a planning problem has no recorded trajectory.  The expert is synthesised from the initial state
  and the goal by :func:`nutruck.scenario.synthetic_expert.synthetic_expert` (lanelet centrelines to the
  goal, an IDM speed profile behind the recorded vehicles) as CommonRoad's default vehicle (:data:`EGO_LENGTH`,
  :data:`EGO_WIDTH`, :data:`EGO_REAR_AXLE_TO_CENTER`).  It is valid at every step and marked
  ``metadata.extra['expert'] = 'synthetic-lane-following'``; only step 0 is a recorded state
  (``extra['recorded_ego_steps'] = [0]``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import mapgeom
from .common import centerline_from_boundaries, default_window, interp_track, lane_polygon, uniform_times
from .schema import (
    DEFAULT_SPEED_LIMITS,
    Area,
    Lane,
    LaneType,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    ScenarioError,
    StopLine,
    Tracks,
    TrafficLights,
    TrafficLightState,
    validate,
)
from .synthetic_expert import goal_pose, synthetic_expert

LICENCE = "BSD-3-Clause (CommonRoad); NGSIM trajectories: US DOT"
SUPPORTED_VERSIONS = ("2018b", "2020a")

SPEED_LIMIT_SIGNS = {"274", "R2-1", "MAX_SPEED"}
"""Traffic-sign ids that are a maximum speed (Germany ``274``, USA ``R2-1``); their value is in m/s."""

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.508, 1.610, 1.5
"""CommonRoad's default vehicle (type 2, BMW 320i) in metres; height not given by CommonRoad."""
EGO_REAR_AXLE_TO_CENTER = 1.289
"""Half the BMW 320i wheelbase (2.578 m), i.e. equal overhangs assumed."""

TYPE_MAP = {
    "car": ObjectType.VEHICLE, "truck": ObjectType.VEHICLE, "bus": ObjectType.VEHICLE, "taxi": ObjectType.VEHICLE,
    "priorityVehicle": ObjectType.VEHICLE, "parkedVehicle": ObjectType.VEHICLE, "train": ObjectType.VEHICLE,
    "motorcycle": ObjectType.BICYCLE, "bicycle": ObjectType.BICYCLE, "pedestrian": ObjectType.PEDESTRIAN,
    "constructionZone": ObjectType.BARRIER, "roadBoundary": ObjectType.BARRIER, "building": ObjectType.BARRIER,
    "pillar": ObjectType.BARRIER, "median_strip": ObjectType.BARRIER, "unknown": ObjectType.GENERIC_OBJECT,
}
HEIGHTS = {"truck": 3.5, "bus": 3.2, "train": 4.0, "pedestrian": 1.75, "bicycle": 1.7, "motorcycle": 1.5}
"""Box heights (m) by CommonRoad type (CommonRoad has none); others 1.5 m."""

LIGHT_COLORS = {
    "red": TrafficLightState.RED, "redYellow": TrafficLightState.RED, "yellow": TrafficLightState.YELLOW,
    "green": TrafficLightState.GREEN, "inactive": TrafficLightState.UNKNOWN,
}
"""CommonRoad light colours; red-yellow still means stop."""


# --------------------------------------------------------------------------------------------------- parsing
class _Ctx:
    """The file being read, so that every error can name it."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {msg}")

    def num(self, elem: ET.Element | None, what: str) -> float:
        """A number from ``<exact>``, the midpoint of ``<intervalStart>/<intervalEnd>``, or the element text."""
        if elem is None:
            raise self.fail(f"missing {what}")
        try:
            exact = elem.find("exact")
            if exact is not None:
                return float(exact.text)
            lo, hi = elem.find("intervalStart"), elem.find("intervalEnd")
            if lo is not None and hi is not None:
                return 0.5 * (float(lo.text) + float(hi.text))
            return float(elem.text)
        except (TypeError, ValueError) as e:
            raise self.fail(f"{what} is not a number") from e

    def points(self, elem: ET.Element | None, what: str) -> np.ndarray:
        if elem is None:
            raise self.fail(f"missing {what}")
        try:
            pts = np.array([[float(p.findtext("x")), float(p.findtext("y"))] for p in elem.findall("point")], np.float64)
        except (TypeError, ValueError) as e:
            raise self.fail(f"{what} has a point without numeric x/y") from e
        if len(pts) < 2:
            raise self.fail(f"{what} has {len(pts)} points, needs at least 2")
        return pts

    def position(self, elem: ET.Element | None, what: str) -> np.ndarray:
        """Centre of a ``<position>``: a point, or the centre of a rectangle / circle / polygon."""
        if elem is None:
            raise self.fail(f"missing {what}")
        p = elem.find("point")
        if p is not None:
            return np.array([self.num(p.find("x"), f"{what} x"), self.num(p.find("y"), f"{what} y")])
        for shape in ("rectangle", "circle"):
            s = elem.find(shape)
            if s is not None:
                c = s.find("center")
                if c is None:
                    return np.zeros(2)  # CommonRoad: a shape without centre sits at the origin
                return np.array([self.num(c.find("x"), f"{what} centre x"), self.num(c.find("y"), f"{what} centre y")])
        poly = elem.find("polygon")
        if poly is not None:
            return self.points(poly, f"{what} polygon").mean(axis=0)
        raise self.fail(f"{what} has no point, rectangle, circle or polygon")


def _parse(path: Path) -> ET.Element:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ScenarioError(f"{path}: not well-formed XML (truncated or corrupt): {e}") from e
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read: {e}") from e
    if root.tag != "commonRoad":
        raise ScenarioError(f"{path}: root element is <{root.tag}>, not <commonRoad>")
    version = root.get("commonRoadVersion")
    if version not in SUPPORTED_VERSIONS:
        raise ScenarioError(f"{path}: unknown CommonRoad version {version!r} (supported: {', '.join(SUPPORTED_VERSIONS)})")
    return root


# --------------------------------------------------------------------------------------------------- reader
def read_commonroad(path: Path) -> list[Scenario]:
    """The scenario of one CommonRoad XML file ``path`` (a list, like every reader)."""
    path = Path(path)
    root = _parse(path)
    ctx = _Ctx(path)
    version = root.get("commonRoadVersion")
    benchmark = root.get("benchmarkID") or path.stem
    try:
        src_dt = float(root.get("timeStepSize", ""))
    except ValueError as e:
        raise ctx.fail(f"timeStepSize {root.get('timeStepSize')!r} is not a number") from e
    if not src_dt > 0:
        raise ctx.fail(f"timeStepSize {src_dt} must be positive")

    map_data, signs_used = _read_map(root, ctx, version)
    obstacles = _read_obstacles(root, ctx)
    problem = root.find("planningProblem")
    if problem is None:
        raise ctx.fail("no <planningProblem>: the ego start is missing")
    init = problem.find("initialState")
    if init is None:
        raise ctx.fail(f"planningProblem {problem.get('id')} has no <initialState>")
    goal_state = _goal(problem, ctx)

    end_step = max([int(o["steps"].max()) for o in obstacles] + [0])
    if end_step == 0 and goal_state["time_end"] is not None:
        end_step = int(goal_state["time_end"])
    if end_step == 0:
        raise ctx.fail("no time horizon: no obstacle trajectory and no goal time")
    grid = uniform_times(0.0, end_step * src_dt)
    T = len(grid)
    if T < 2:
        raise ctx.fail(f"scenario spans {end_step * src_dt:.2f} s, less than one 0.1 s step")

    tracks = _tracks(obstacles, grid, src_dt)
    lights = _traffic_lights(root, ctx, grid, src_dt, map_data)
    x0 = ctx.position(init.find("position"), "planningProblem initial position")
    h0 = ctx.num(init.find("orientation"), "planningProblem initial orientation")
    v0 = ctx.num(init.find("velocity"), "planningProblem initial velocity")
    ego, path_lanes, reaches_goal = synthetic_expert(map_data, x0, h0, v0, grid, goal_state, tracks, length=EGO_LENGTH,
                                                     width=EGO_WIDTH, height=EGO_HEIGHT,
                                                     rear_axle_to_center=EGO_REAR_AXLE_TO_CENTER)
    goal, goal_kind = goal_pose(goal_state, map_data, ego)
    start, steps = default_window(T)
    roadblocks: list[str] = []
    for lid in path_lanes:
        rb = map_data.lanes[lid].roadblock_id or lid
        if not roadblocks or roadblocks[-1] != rb:
            roadblocks.append(rb)

    tag_elem = root.find("scenarioTags")
    tags = root.get("tags", "").split() if tag_elem is None else [t.tag for t in tag_elem]
    scenario = Scenario(
        id=f"commonroad:{benchmark}",
        map=map_data,
        tracks=tracks,
        ego=ego,
        traffic_lights=lights,
        route=Route(path_lanes, roadblocks, derived=True),
        goal=goal,
        start_time_us=0,
        sim_start_index=start,
        sim_num_steps=steps,
        metadata=Metadata(
            source="commonroad",
            scene_id=benchmark,
            city=benchmark.split("-")[0],
            licence=LICENCE,
            ego_track_id="ego",
            log_name=path.stem,
            extra={
                "commonroad_version": version,
                "source_time_step_s": src_dt,
                "expert": "synthetic-lane-following",
                "recorded_ego_steps": [0],
                "expert_reaches_goal": reaches_goal,
                "goal": goal_kind,
                "planning_problem_id": problem.get("id", ""),
                "commonroad_tags": tags,
                "source": root.get("source", ""),
                "lanelets_with_source_speed_limit": signs_used,
                "file": path.name,
            },
        ),
    )
    return [validate(scenario)]


# --------------------------------------------------------------------------------------------------- map
def _ref_ids(elem: ET.Element, tag: str) -> list[str]:
    return [e.get("ref") for e in elem.findall(tag) if e.get("ref")]


def _sign_limits(root: ET.Element, ctx: _Ctx) -> dict[str, float]:
    """Speed limit (m/s) of every 2020a traffic sign that carries one, by sign id."""
    limits: dict[str, float] = {}
    for sign in root.findall("trafficSign"):
        for el in sign.findall("trafficSignElement"):
            if (el.findtext("trafficSignID") or "").strip() in SPEED_LIMIT_SIGNS:
                value = el.findtext("additionalValue")
                try:
                    limits[sign.get("id")] = float(value)
                except (TypeError, ValueError) as e:
                    raise ctx.fail(f"speed-limit sign {sign.get('id')} has no numeric value ({value!r})") from e
    return limits


def _read_map(root: ET.Element, ctx: _Ctx, version: str) -> tuple[MapData, int]:
    """The lanelet network; also the number of lanelets whose limit came from the file."""
    sign_limits = _sign_limits(root, ctx)
    connectors: set[str] = set()
    intersections_raw: list[list[str]] = []
    for inter in root.findall("intersection"):
        members: list[str] = []
        for inc in inter.findall("incoming"):
            for tag in ("successorsRight", "successorsStraight", "successorsLeft"):
                members += _ref_ids(inc, tag)
        connectors |= set(members)
        intersections_raw.append(members)

    raw: dict[str, dict] = {}
    crosswalks: list[Area] = []
    for el in root.findall("lanelet"):
        lid = el.get("id")
        if not lid:
            raise ctx.fail("a <lanelet> has no id")
        left = ctx.points(el.find("leftBound"), f"lanelet {lid} leftBound")
        right = ctx.points(el.find("rightBound"), f"lanelet {lid} rightBound")
        types = {(t.text or "").strip() for t in el.findall("laneletType")}
        if "crosswalk" in types:
            crosswalks.append(Area(lid, lane_polygon(left, right)))
            continue
        if "sidewalk" in types:
            continue
        limit = None
        if el.find("speedLimit") is not None:
            limit = ctx.num(el.find("speedLimit"), f"lanelet {lid} speedLimit")
        for ref in _ref_ids(el, "trafficSignRef"):
            if ref in sign_limits:
                limit = sign_limits[ref]
        adj = {}
        for side in ("adjacentLeft", "adjacentRight"):
            a = el.find(side)
            adj[side] = (a.get("ref"),) if a is not None and a.get("drivingDir") == "same" and a.get("ref") else ()
        raw[lid] = dict(
            left=left, right=right, types=types, limit=limit, pred=_ref_ids(el, "predecessor"),
            succ=_ref_ids(el, "successor"), left_n=adj["adjacentLeft"], right_n=adj["adjacentRight"],
            stop=el.find("stopLine"),
        )
    if not raw:
        raise ctx.fail("no drivable <lanelet> elements")

    ids = list(raw)
    known = set(ids)
    for lid in ids:  # keep links to lanelets that exist (crosswalk / sidewalk lanelets were dropped)
        for key in ("pred", "succ", "left_n", "right_n"):
            raw[lid][key] = tuple(r for r in raw[lid][key] if r in known)
    signed = sum(raw[i]["limit"] is not None for i in ids)
    limits = _propagate_limits(ids, raw)
    # adjacency is written on one side or both; make it symmetric before grouping
    for i in ids:
        for j in raw[i]["left_n"]:
            if i not in raw[j]["right_n"]:
                raw[j]["right_n"] += (i,)
        for j in raw[i]["right_n"]:
            if i not in raw[j]["left_n"]:
                raw[j]["left_n"] += (i,)
    neighbors = {i: raw[i]["left_n"] + raw[i]["right_n"] for i in ids}
    roadblock = mapgeom.roadblocks_from_adjacency(ids, neighbors)

    lanes: dict[str, Lane] = {}
    stop_lines: list[StopLine] = []
    for lid in ids:
        r = raw[lid]
        lane_type = LaneType.BUS if "busLane" in r["types"] else LaneType.BIKE if "bicycleLane" in r["types"] else LaneType.VEHICLE
        limit = limits[lid]
        is_default = limit is None
        in_intersection = lid in connectors or "intersection" in r["types"]
        lanes[lid] = Lane(
            id=lid, centerline=centerline_from_boundaries(r["left"], r["right"]), left_boundary=r["left"],
            right_boundary=r["right"], polygon=lane_polygon(r["left"], r["right"]),
            speed_limit=DEFAULT_SPEED_LIMITS[lane_type] if is_default else float(limit), speed_limit_is_default=is_default,
            lane_type=lane_type, is_connector=lid in connectors, is_intersection=in_intersection,
            predecessors=r["pred"], successors=r["succ"], left_neighbors=r["left_n"], right_neighbors=r["right_n"],
            roadblock_id=roadblock[lid],
        )
        if r["stop"] is not None:
            stop_lines.append(_stop_line(lid, r, ctx))

    intersections = []
    for k, members in enumerate(intersections_raw):
        rings = mapgeom.union_without_holes([lanes[m].polygon for m in members if m in lanes])
        intersections += [Area(f"intersection-{root.findall('intersection')[k].get('id')}-{j}", ring) for j, ring in enumerate(rings)]
    drivable = mapgeom.union_without_holes([l.polygon for l in lanes.values()])
    return MapData(
        lanes=lanes,
        drivable_areas=[Area(f"drivable-{i}", ring) for i, ring in enumerate(drivable)],
        crosswalks=crosswalks,
        stop_lines=stop_lines,
        intersections=intersections,
        name=root.get("benchmarkID", "").split("-")[0],
    ), signed


def _propagate_limits(ids: list[str], raw: dict) -> dict[str, float | None]:
    """Limits per lanelet; lanelets without one inherit their predecessors' limit when all known ones agree."""
    limits = {i: raw[i]["limit"] for i in ids}
    changed = True
    while changed:
        changed = False
        for i in ids:
            if limits[i] is not None:
                continue
            known = {limits[p] for p in raw[i]["pred"] if limits[p] is not None}
            if len(known) == 1:
                limits[i] = known.pop()
                changed = True
    return limits


def _stop_line(lid: str, r: dict, ctx: _Ctx) -> StopLine:
    """A thin polygon (0.5 m deep) across the lanelet at its stop line (given points, else the lanelet end)."""
    stop = r["stop"]
    pts = stop.findall("point")
    if len(pts) >= 2:
        a, b = ctx.points(stop, f"lanelet {lid} stopLine")[:2]
    else:
        a, b = r["left"][-1], r["right"][-1]
    across = b - a
    along = np.array([across[1], -across[0]]) / max(np.linalg.norm(across), 1e-9) * 0.25
    poly = np.array([a - along, b - along, b + along, a + along])
    kind = "traffic_light" if stop.find("trafficLightRef") is not None else "stop_sign" if stop.find("trafficSignRef") is not None else "unknown"
    return StopLine(f"stop-{lid}", poly, lane_ids=tuple(r["succ"]) or (lid,), kind=kind)


# --------------------------------------------------------------------------------------------------- obstacles
def _read_obstacles(root: ET.Element, ctx: _Ctx) -> list[dict]:
    """Every obstacle: id, type, dims, and source-step arrays ``steps``, ``x``, ``y``, ``heading``, ``v``."""
    elems = [(o, o.findtext("role", "dynamic").strip()) for o in root.findall("obstacle")]  # 2018b
    elems += [(o, "dynamic") for o in root.findall("dynamicObstacle")] + [(o, "static") for o in root.findall("staticObstacle")]
    out = []
    for o, role in elems:
        oid = o.get("id")
        what = f"obstacle {oid}"
        kind = (o.findtext("type") or "unknown").strip()
        length, width = _shape_dims(o.find("shape"), ctx, what)
        states = [o.find("initialState")] + (o.find("trajectory").findall("state") if o.find("trajectory") is not None else [])
        if states[0] is None:
            raise ctx.fail(f"{what} has no <initialState>")
        rows = []
        for s in states:
            t = s.find("time")
            step = ctx.num(t, f"{what} state time") if t is None or t.find("exact") is not None else float(t.findtext("intervalStart"))
            vel = s.find("velocity")
            rows.append((step, *ctx.position(s.find("position"), f"{what} position"),
                         ctx.num(s.find("orientation"), f"{what} orientation"), ctx.num(vel, f"{what} velocity") if vel is not None else 0.0))
        arr = np.array(rows, np.float64)
        arr = arr[np.argsort(arr[:, 0], kind="stable")]
        out.append(dict(id=oid, type=kind, role=role, length=length, width=width, height=HEIGHTS.get(kind, 1.5),
                        steps=arr[:, 0], x=arr[:, 1], y=arr[:, 2], heading=np.unwrap(arr[:, 3]), v=arr[:, 4]))
    return out


def _shape_dims(shape: ET.Element | None, ctx: _Ctx, what: str) -> tuple[float, float]:
    if shape is None or not len(shape):
        raise ctx.fail(f"{what} has no <shape>")
    s = shape[0]
    if s.tag == "rectangle":
        return ctx.num(s.find("length"), f"{what} length"), ctx.num(s.find("width"), f"{what} width")
    if s.tag == "circle":
        r = ctx.num(s.find("radius"), f"{what} radius")
        return 2 * r, 2 * r
    if s.tag == "polygon":
        pts = ctx.points(s, f"{what} polygon")
        ext = pts.max(axis=0) - pts.min(axis=0)
        return float(ext.max()), float(ext.min())
    raise ctx.fail(f"{what} has an unsupported shape <{s.tag}>")


def _tracks(obstacles: list[dict], grid: np.ndarray, src_dt: float) -> Tracks:
    """Obstacles on the 0.1 s ``grid``; static obstacles are valid at every step."""
    T = len(grid)
    if not obstacles:
        return Tracks.empty(T)
    A = len(obstacles)
    cols = {k: np.zeros((A, T)) for k in ("x", "y", "heading", "vx", "vy", "length", "width", "height")}
    valid = np.zeros((A, T), bool)
    for i, o in enumerate(obstacles):
        if o["role"] == "static":
            vals, ok = np.tile([o["x"][0], o["y"][0], o["heading"][0], 0.0], (T, 1)), np.ones(T, bool)
        else:
            vals, ok = interp_track(o["steps"] * src_dt, np.stack([o["x"], o["y"], o["heading"], o["v"]], 1), grid,
                                    max_gap_s=max(0.35, 1.5 * src_dt))
        valid[i] = ok
        cols["x"][i], cols["y"][i], cols["heading"][i] = vals[:, 0], vals[:, 1], vals[:, 2]
        cols["vx"][i], cols["vy"][i] = vals[:, 3] * np.cos(vals[:, 2]), vals[:, 3] * np.sin(vals[:, 2])
        for k in ("length", "width", "height"):
            cols[k][i] = np.where(ok, o[k], 0.0)
    for k in ("vx", "vy"):
        cols[k][~valid] = 0.0
    return Tracks(
        ids=[o["id"] for o in obstacles],
        types=np.array([TYPE_MAP.get(o["type"], ObjectType.GENERIC_OBJECT) for o in obstacles], np.int8),
        source_types=[o["type"] for o in obstacles],
        valid=valid,
        **cols,
    )


# --------------------------------------------------------------------------------------------------- lights
def expand_cycle(durations: np.ndarray, states: np.ndarray, offset: int, steps: np.ndarray) -> np.ndarray:
    """Light state at source time ``steps`` for a cycle of ``durations`` (steps) and ``states``, from ``offset``.

    The cycle starts at step ``offset`` and repeats (also backwards before it):
    ``phase = (step - offset) mod sum(durations)``, state = the element whose span contains ``phase``.
    """
    ends = np.cumsum(durations)
    phase = np.mod(np.asarray(steps) - offset, ends[-1])
    return states[np.searchsorted(ends, phase, side="right")]


def _traffic_lights(root: ET.Element, ctx: _Ctx, grid: np.ndarray, src_dt: float, map_data: MapData) -> TrafficLights:
    lights: dict[str, np.ndarray] = {}
    directions: dict[str, str] = {}
    src_steps = np.floor(grid / src_dt + 1e-6).astype(np.int64)
    for tl in root.findall("trafficLight"):
        lid = tl.get("id")
        directions[lid] = (tl.findtext("direction") or "all").strip()
        cycle = tl.find("cycle")
        active = (tl.findtext("active") or "true").strip().lower() != "false"
        if cycle is None or not active:
            lights[lid] = np.full(len(grid), TrafficLightState.UNKNOWN, np.int8)
            continue
        elems = cycle.findall("cycleElement")
        if not elems:
            raise ctx.fail(f"trafficLight {lid} has an empty cycle")
        try:
            durations = np.array([int(float(e.findtext("duration"))) for e in elems])
        except (TypeError, ValueError) as e:
            raise ctx.fail(f"trafficLight {lid} has a cycle element without a numeric duration") from e
        if (durations <= 0).any():
            raise ctx.fail(f"trafficLight {lid} has a non-positive cycle duration")
        colors = [(e.findtext("color") or "").strip() for e in elems]
        unknown = [c for c in colors if c not in LIGHT_COLORS]
        if unknown:
            raise ctx.fail(f"trafficLight {lid} has unknown colour {unknown[0]!r}")
        states = np.array([LIGHT_COLORS[c] for c in colors], np.int8)
        offset = int(float(cycle.findtext("timeOffset") or tl.findtext("timeOffset") or 0))
        lights[lid] = expand_cycle(durations, states, offset, src_steps)
    turns = _turn_successors(root)
    columns: dict[str, np.ndarray] = {}
    for el in root.findall("lanelet"):
        incoming = el.get("id")
        if incoming not in map_data.lanes:
            continue
        for ref in sorted({r for r in _ref_ids(el, "trafficLightRef") if r in lights}):
            targets = _controlled(map_data.lanes[incoming].successors, turns.get(incoming, {}), directions[ref])
            for lane_id in targets:
                col = lights[ref]
                if lane_id in columns:  # several heads on one lane: the most restrictive known state
                    prev = columns[lane_id]
                    col = np.where(prev == TrafficLightState.UNKNOWN, col,
                                   np.where(col == TrafficLightState.UNKNOWN, prev, np.maximum(prev, col)))
                columns[lane_id] = col.astype(np.int8)
    if not columns:
        return TrafficLights.empty(len(grid))
    ids = list(columns)
    return TrafficLights(ids, np.stack([columns[i] for i in ids], axis=1))


DIRECTIONS = {
    "left": ("left",), "straight": ("straight",), "right": ("right",), "leftStraight": ("left", "straight"),
    "straightRight": ("straight", "right"), "leftRight": ("left", "right"),
}
"""CommonRoad light directions -> the turns they govern; ``all`` (or none) governs every successor."""


def _turn_successors(root: ET.Element) -> dict[str, dict[str, set[str]]]:
    """Per incoming lanelet, its intersection successors by turn (``left``/``straight``/``right``)."""
    out: dict[str, dict[str, set[str]]] = {}
    for inc in root.iter("incoming"):
        turns = {turn: set(_ref_ids(inc, f"successors{turn.capitalize()}")) for turn in ("left", "straight", "right")}
        for lid in _ref_ids(inc, "incomingLanelet"):
            out[lid] = turns
    return out


def _controlled(successors: tuple[str, ...], turns: dict[str, set[str]], direction: str) -> list[str]:
    """The successors of an incoming lanelet that a light with ``direction`` governs (all if unclassified)."""
    wanted = DIRECTIONS.get(direction)
    if not wanted or not turns:
        return list(successors)
    allowed = set().union(*(turns[w] for w in wanted))
    return [s for s in successors if s in allowed or not any(s in t for t in turns.values())]


# --------------------------------------------------------------------------------------------------- goal
def _goal(problem: ET.Element, ctx: _Ctx) -> dict:
    """The first goal state's position centre or lanelets, orientation and time end (each possibly None)."""
    out = dict(center=None, lanelets=[], heading=None, time_end=None)
    for gs in problem.findall("goalState"):
        pos = gs.find("position")
        if pos is not None and out["center"] is None and not out["lanelets"]:
            refs = _ref_ids(pos, "lanelet")
            if refs:
                out["lanelets"] = refs
            else:
                out["center"] = ctx.position(pos, "goal position")
        if gs.find("orientation") is not None and out["heading"] is None:
            out["heading"] = ctx.num(gs.find("orientation"), "goal orientation")
        t = gs.find("time")
        if t is not None and out["time_end"] is None:
            end = t.find("intervalEnd") if t.find("intervalEnd") is not None else t.find("exact")
            out["time_end"] = float(end.text) if end is not None and end.text else None
    return out
