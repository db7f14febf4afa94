"""The one source-independent scenario representation of nuTruck.

Every reader (nuPlan, Argoverse 2, ScenarioNet, CommonRoad) returns :class:`Scenario`; everything downstream
(simulation, metrics, the nuPlan writer, rendering) consumes it.  A scenario is stored per scene in numpy,
float64, in the source's metric map frame (UTM for nuPlan, city frame for Argoverse 2, ...).  For batched
simulation, :func:`nutruck.scenario.batch.collate` turns B scenarios into padded torch tensors with validity
masks, expressed relative to a per-scenario origin so that float32 keeps centimetre precision.

Conventions (all readers must follow them):

* time is uniform at ``DT = 0.1`` s; ``timestamps_us[t] = start_time_us + t * 100_000``;
* positions ``x, y`` are the **centre of the bounding box** (not the rear axle), in metres;
* ``heading`` is the yaw of the box in radians, unwrapped over time per track (continuous);
* velocities ``vx, vy`` are in the **map frame**, m/s;
* lengths along the heading, widths across, heights up, metres;
* polylines are ``(N, 2)`` float64 arrays, polygons are closed-or-open ``(N, 2)`` rings (no repeated
  last point required), in the map frame;
* the ego is **not** one of ``tracks``; after ego re-assignment the former ego becomes a vehicle track.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

DT = 0.1
"""Time step of every scenario, seconds (10 Hz)."""

SIM_STEPS = 150
"""Planner steps in nuPlan's 15 s closed-loop window (151 samples including the start)."""

HISTORY_STEPS = 20
"""nuPlan's 2 s of history in steps: the log samples before the simulated window (when the log has them),
and the past samples a planner observes besides the current one."""


class ObjectType(IntEnum):
    """Object classes, nuPlan's tracked-object types (`tracked_objects_types.py`)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


AGENT_TYPES = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.BICYCLE)
"""Types that nuPlan treats as moving agents; the others are static objects."""
STATIC_TYPES = (ObjectType.TRAFFIC_CONE, ObjectType.BARRIER, ObjectType.CZONE_SIGN, ObjectType.GENERIC_OBJECT)
"""The static objects."""


class LaneType(IntEnum):
    """Lane use.  ``VEHICLE`` is a general traffic lane."""

    VEHICLE = 0
    BIKE = 1
    BUS = 2


class TrafficLightState(IntEnum):
    """nuPlan's ``TrafficLightStatusType`` enum values."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


DEFAULT_SPEED_LIMITS = {
    LaneType.VEHICLE: 15.6464,  # 35 mph: a common US urban default
    LaneType.BUS: 15.6464,
    LaneType.BIKE: 6.7056,  # 15 mph
}
"""Speed limit (m/s) used when the source has none for a lane, per lane type.  Lanes carrying a default
have ``speed_limit_is_default = True``: nuPlan skips the speed check where the map has no limit, and the
metrics do the same for default limits unless asked otherwise.  The IDM agents use the effective value."""


@dataclass
class Lane:
    """A lane or a lane connector (``is_connector``) of the map.

    ``centerline``, ``left_boundary`` and ``right_boundary`` are ``(N, 2)`` polylines in the driving
    direction; ``polygon`` is the lane area ``(K, 2)`` (left boundary followed by the reversed right
    boundary when the source has no polygon of its own).
    """

    id: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    polygon: np.ndarray
    speed_limit: float
    """Effective speed limit in m/s: the source's value, or ``DEFAULT_SPEED_LIMITS[lane_type]``."""
    speed_limit_is_default: bool
    lane_type: LaneType = LaneType.VEHICLE
    is_connector: bool = False
    is_intersection: bool = False
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()
    left_neighbors: tuple[str, ...] = ()
    right_neighbors: tuple[str, ...] = ()
    roadblock_id: str | None = None
    """Lane group (nuPlan roadblock / roadblock connector) id; lanes side by side share it."""


@dataclass
class StopLine:
    id: str
    polygon: np.ndarray
    lane_ids: tuple[str, ...] = ()
    """Lanes / connectors this stop line controls (for traffic-light stops, the connectors)."""
    kind: str = "traffic_light"  # nuPlan stop_polygon types: ped_crossing, stop_sign, traffic_light, turn_stop, yield, unknown


CARPARK = "carpark"
""":attr:`Area.kind` of a car park (nuPlan's ``CARPARK_AREA`` layer, ``carpark_areas``)."""


@dataclass
class Area:
    """A polygonal map element (drivable area, crosswalk, intersection)."""

    id: str
    polygon: np.ndarray
    kind: str = ""
    """What a drivable area is where a planner tells them apart: :data:`CARPARK` for a car park (PDM-Closed drives
    on car parks and lanes only), else ``""``."""


@dataclass
class MapData:
    lanes: dict[str, Lane]
    """All lanes and lane connectors, by id, in a stable order."""
    drivable_areas: list[Area] = field(default_factory=list)
    crosswalks: list[Area] = field(default_factory=list)
    stop_lines: list[StopLine] = field(default_factory=list)
    intersections: list[Area] = field(default_factory=list)
    name: str = ""
    """Map / city identifier (for nuPlan the map_version, e.g. ``us-nv-las-vegas-strip``)."""

    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` over every lane polygon and area."""
        pts = [lane.polygon for lane in self.lanes.values()] + [a.polygon for a in self.drivable_areas]
        if not pts:
            return (0.0, 0.0, 0.0, 0.0)
        allp = np.concatenate(pts)
        return (float(allp[:, 0].min()), float(allp[:, 1].min()), float(allp[:, 0].max()), float(allp[:, 1].max()))


@dataclass
class TrafficLights:
    """Traffic-light states over time, one column per controlled lane connector."""

    lane_ids: list[str]
    states: np.ndarray
    """``(T, L)`` int8 of :class:`TrafficLightState`; ``UNKNOWN`` where the source says nothing."""

    @staticmethod
    def empty(num_steps: int) -> "TrafficLights":
        return TrafficLights([], np.full((num_steps, 0), TrafficLightState.UNKNOWN, np.int8))


@dataclass
class Tracks:
    """Every non-ego object: arrays of shape ``(A, T)`` unless said otherwise."""

    ids: list[str]
    types: np.ndarray
    """``(A,)`` int8 :class:`ObjectType`."""
    source_types: list[str]
    """The source's own category per track (e.g. ``BOX_TRUCK``), for display and filtering."""
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    valid: np.ndarray
    """``(A, T)`` bool; the other arrays hold 0 where invalid."""

    @property
    def num_tracks(self) -> int:
        return len(self.ids)

    def speed(self) -> np.ndarray:
        return np.hypot(self.vx, self.vy)

    def select(self, index: np.ndarray | list[int]) -> "Tracks":
        """Tracks at ``index`` (an index array or a boolean mask over tracks)."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        return Tracks(
            ids=[self.ids[i] for i in index],
            types=self.types[index],
            source_types=[self.source_types[i] for i in index],
            **{f: getattr(self, f)[index] for f in TRACK_ARRAYS},
        )

    @staticmethod
    def empty(num_steps: int) -> "Tracks":
        z = np.zeros((0, num_steps))
        return Tracks([], np.zeros(0, np.int8), [], *(z.copy() for _ in TRACK_ARRAYS[:-1]), np.zeros((0, num_steps), bool))


TRACK_ARRAYS = ("x", "y", "heading", "vx", "vy", "length", "width", "height", "valid")


@dataclass
class EgoTrack:
    """The recorded ego (the expert), shape ``(T,)`` arrays; dimensions are scalars."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    length: float
    width: float
    height: float
    rear_axle_to_center: float
    """Distance (m) from the rear axle forward to the box centre; nuPlan poses are rear-axle poses."""


@dataclass
class Route:
    lane_ids: list[str]
    """Ordered lanes / connectors the ego is meant to drive."""
    roadblock_ids: list[str]
    """Ordered lane groups (nuPlan ``scene.roadblock_ids``)."""
    derived: bool
    """True when derived from the ego's recorded path (the source had no route)."""
    mission: list[tuple[str, bool]] | None = None
    """The route a planner follows, as nuPlan's planners get it (``scene.roadblock_ids``, the drive's mission,
    which runs on past the scenario): ordered (roadblock id, is a lane-group connector) pairs.  None where the
    source has none: :func:`nutruck.scenario.batch.collate` then extends the scenario's own route along the
    lane graph as nuTruck's nuPlan writer does."""


@dataclass
class Metadata:
    source: str
    """``nuplan``, ``av2-sensor``, ``av2-forecasting``, ``scenarionet``, ``commonroad``."""
    scene_id: str
    city: str = ""
    licence: str = ""
    tags: tuple[str, ...] = ()
    ego_track_id: str = "ego"
    """Id of the track that is the ego: ``ego`` for the recorded ego, else the re-assigned track's id."""
    log_name: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class Scenario:
    """One scenario: a map, a recorded ego, other tracks, traffic lights, a route and a goal.

    The closed-loop window is ``[sim_start_index, sim_start_index + sim_num_steps]`` (inclusive, so
    ``sim_num_steps + 1`` samples); the steps before it are history.
    """

    id: str
    map: MapData
    tracks: Tracks
    ego: EgoTrack
    traffic_lights: TrafficLights
    route: Route
    goal: np.ndarray | None
    """Mission goal ``(3,)`` as x, y, heading, or None."""
    start_time_us: int
    sim_start_index: int
    sim_num_steps: int
    metadata: Metadata

    @property
    def num_steps(self) -> int:
        return len(self.ego.x)

    @property
    def timestamps_us(self) -> np.ndarray:
        return self.start_time_us + np.arange(self.num_steps, dtype=np.int64) * int(DT * 1e6)

    @property
    def duration_s(self) -> float:
        return (self.num_steps - 1) * DT

    def replace(self, **changes) -> "Scenario":
        return dataclasses.replace(self, **changes)


class ScenarioError(ValueError):
    """A source file cannot be turned into a valid scenario; the message names the file and the problem."""


def validate(s: Scenario) -> Scenario:
    """Check the invariants every reader promises; raise :class:`ScenarioError` naming the scenario."""
    T = s.num_steps
    problems = []
    for f in ("x", "y", "heading", "vx", "vy", "valid"):
        if getattr(s.ego, f).shape != (T,):
            problems.append(f"ego.{f} has shape {getattr(s.ego, f).shape}, expected ({T},)")
    A = s.tracks.num_tracks
    for f in TRACK_ARRAYS:
        if getattr(s.tracks, f).shape != (A, T):
            problems.append(f"tracks.{f} has shape {getattr(s.tracks, f).shape}, expected ({A}, {T})")
    if s.tracks.types.shape != (A,) or len(s.tracks.source_types) != A:
        problems.append("tracks.types / source_types do not match the number of tracks")
    if s.traffic_lights.states.shape != (T, len(s.traffic_lights.lane_ids)):
        problems.append(f"traffic_lights.states has shape {s.traffic_lights.states.shape}")
    if s.sim_start_index < 0 or s.sim_num_steps < 1 or s.sim_start_index + s.sim_num_steps > T - 1:
        problems.append(f"simulation window [{s.sim_start_index}, +{s.sim_num_steps}] outside {T} steps")
    ego_vals = np.stack([s.ego.x, s.ego.y, s.ego.heading])[:, s.ego.valid]
    if not np.all(np.isfinite(ego_vals)):
        problems.append("ego has non-finite values where valid")
    if A:
        tv = np.stack([s.tracks.x, s.tracks.y, s.tracks.heading])[:, s.tracks.valid]
        if not np.all(np.isfinite(tv)):
            problems.append("tracks have non-finite values where valid")
    for lane in s.map.lanes.values():
        if lane.centerline.ndim != 2 or lane.centerline.shape[1] != 2 or len(lane.centerline) < 2:
            problems.append(f"lane {lane.id} centerline has shape {lane.centerline.shape}")
            break
    if problems:
        raise ScenarioError(f"scenario {s.id}: " + "; ".join(problems))
    return s
