"""Ego re-assignment: make a recorded vehicle track the ego of a new scenario.

Every recorded vehicle that drives long enough on the map is an expert demonstration in its own right: its
recorded path becomes the expert trajectory, its route is derived from that path, its last pose is the goal,
and the former ego joins the traffic as an ordinary vehicle.  This turns each log into several real
scenarios for evaluation and training.  It uses the schema only, so it works for every source.

The selection is deterministic (:func:`candidate_ego_tracks`):

* type ``VEHICLE``, and not a towed trailer (source type containing ``trailer``);
* valid without a gap over the whole simulated window, or over at least ``min_steps`` consecutive samples
  of it (default: :data:`MIN_EGO_STEPS`, 10 s, or the whole window when it is shorter); the new scenario's
  window is then cut to that run;
* moving: it gets at least ``min_distance`` (default 10 m) away from its position at the start of that
  run (a maximum distance, robust to label jitter, unlike a path length);
* ordered by that distance, farthest first (rounded to the centimetre), ties by track id.

:func:`reassigned_scenarios` additionally keeps only the re-assigned egos that follow their derived route:
at least :data:`MIN_ROUTE_COVERAGE` of their window positions lie on a route lane (:func:`route_coverage`).
This drops tracks that leave the mapped area (AV2 log maps only cover the surroundings of the recording
vehicle's path) or drive where the map has no lane.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from .common import derive_route
from .schema import TRACK_ARRAYS, EgoTrack, ObjectType, Scenario, ScenarioError, Tracks, validate

MIN_EGO_STEPS = 101
"""Default minimum run of valid samples (10 s at 10 Hz, start included) for a re-assigned ego."""

MIN_EGO_DISTANCE = 10.0
"""Default minimum distance (m) the re-assigned ego gets from its start position within the window."""

MIN_ROUTE_COVERAGE = 0.9
"""Minimum share of the re-assigned ego's window positions on its route lanes (see :func:`route_coverage`)."""

ROUTE_TOLERANCE = 0.5
"""Metres around the route lanes' polygons that still count as on the route (label noise, lane edges)."""

REAR_AXLE_FRACTION = 0.29
"""Rear axle to box centre as a fraction of the box length, for vehicles whose axle position is unknown
(the AV2 Fusion: 1.425 / 4.877 = 0.29; nuPlan's Pacifica: 1.461 / 5.176 = 0.28)."""


def route_coverage(s: Scenario, tolerance: float = ROUTE_TOLERANCE) -> float:
    """Share of the ego's valid box centres in the simulated window that lie within ``tolerance`` metres of
    one of its route lanes' polygons (0 for an empty route)."""
    w = slice(s.sim_start_index, s.sim_start_index + s.sim_num_steps + 1)
    v = s.ego.valid[w]
    if not s.route.lane_ids or not v.any():
        return 0.0
    area = shapely.union_all([shapely.Polygon(s.map.lanes[i].polygon).buffer(0) for i in s.route.lane_ids]).buffer(tolerance)
    return float(shapely.contains_xy(area, s.ego.x[w][v], s.ego.y[w][v]).mean())


def _longest_run(valid: np.ndarray) -> tuple[int, int]:
    """``(first, last)`` indices of the longest run of True in ``valid`` ``(T,)``; ``(0, -1)`` if none.
    The earliest run wins ties."""
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    starts = np.flatnonzero(np.diff(v) == 1)
    ends = np.flatnonzero(np.diff(v) == -1) - 1
    if len(starts) == 0:
        return 0, -1
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def _window_run(s: Scenario, valid: np.ndarray) -> tuple[int, int]:
    """Longest run of ``valid`` ``(T,)`` inside the simulated window, as ``(first, last)`` indices."""
    w0, w1 = s.sim_start_index, s.sim_start_index + s.sim_num_steps
    a, b = _longest_run(valid[w0:w1 + 1])
    return w0 + a, w0 + b


def _reach(s: Scenario, i: int, first: int, last: int) -> float:
    """The largest distance (m) of track ``i`` from its position at ``first``, over ``first..last``."""
    tr = s.tracks
    dx = tr.x[i, first:last + 1] - tr.x[i, first]
    dy = tr.y[i, first:last + 1] - tr.y[i, first]
    return float(np.hypot(dx, dy).max())


def candidate_ego_tracks(s: Scenario, min_steps: int | None = None, min_distance: float = MIN_EGO_DISTANCE) -> list[str]:
    """Ids of the tracks of ``s`` that can become the ego, in the deterministic order of the module doc.

    ``min_steps`` is the minimum run of consecutive valid samples inside the simulated window
    (None: ``min(MIN_EGO_STEPS, sim_num_steps + 1)``, i.e. the whole window when it is shorter than 10 s).
    """
    need = min(MIN_EGO_STEPS, s.sim_num_steps + 1) if min_steps is None else int(min_steps)
    need = max(need, 2)
    tr = s.tracks
    scored: list[tuple[float, str]] = []
    for i in range(tr.num_tracks):  # per track at load time
        if tr.types[i] != ObjectType.VEHICLE or "trailer" in tr.source_types[i].lower():
            continue
        first, last = _window_run(s, tr.valid[i])
        if last - first + 1 < need:
            continue
        reach = _reach(s, i, first, last)
        if reach >= min_distance:
            scored.append((-round(reach, 2), tr.ids[i]))
    return [tid for _, tid in sorted(scored)]


def _former_ego_track(s: Scenario) -> Tracks:
    """The recorded ego of ``s`` as a one-vehicle :class:`Tracks`, id ``s.metadata.ego_track_id``."""
    e = s.ego
    v = e.valid

    def dim(value: float) -> np.ndarray:
        return np.where(v, value, 0.0)[None]

    return Tracks(
        ids=[s.metadata.ego_track_id], types=np.array([ObjectType.VEHICLE], np.int8), source_types=["EGO"],
        x=np.where(v, e.x, 0.0)[None], y=np.where(v, e.y, 0.0)[None], heading=np.where(v, e.heading, 0.0)[None],
        vx=np.where(v, e.vx, 0.0)[None], vy=np.where(v, e.vy, 0.0)[None],
        length=dim(e.length), width=dim(e.width), height=dim(e.height), valid=v.copy()[None],
    )


def _concat(a: Tracks, b: Tracks) -> Tracks:
    return Tracks(
        ids=a.ids + b.ids, types=np.concatenate([a.types, b.types]), source_types=a.source_types + b.source_types,
        **{f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in TRACK_ARRAYS},
    )


def reassign_ego(s: Scenario, track_id: str) -> Scenario:
    """``s`` with track ``track_id`` as the ego (the expert), id ``f"{s.id}@{track_id}"``.

    The track's recorded states become the ego trajectory (box centre, as every track); its size is the
    median of its valid boxes and its rear axle lies ``REAR_AXLE_FRACTION * length`` behind the centre.
    The simulated window becomes the longest run of the track's valid samples inside the old window; the
    route is derived from its path over that window; the goal is its pose at the end of that run of
    validity (which may extend past the window).  The former ego joins the tracks as a ``VEHICLE`` with id
    ``s.metadata.ego_track_id`` (``ego`` for a recorded ego).  Scenario tags describe the old ego and are
    dropped.
    """
    tr = s.tracks
    if track_id == s.metadata.ego_track_id:
        raise ScenarioError(f"scenario {s.id}: {track_id!r} is already the ego")
    if track_id not in tr.ids:
        raise ScenarioError(f"scenario {s.id}: no track {track_id!r} to make the ego")
    i = tr.ids.index(track_id)
    valid = tr.valid[i].copy()
    first, last = _window_run(s, valid)
    if last - first < 1:
        raise ScenarioError(f"scenario {s.id}: track {track_id!r} has fewer than 2 consecutive valid samples in the simulated window")
    run_end = first + _longest_run(valid[first:])[1]
    length = float(np.median(tr.length[i, valid]))
    ego = EgoTrack(
        x=tr.x[i].copy(), y=tr.y[i].copy(), heading=tr.heading[i].copy(), vx=tr.vx[i].copy(), vy=tr.vy[i].copy(),
        valid=valid, length=length, width=float(np.median(tr.width[i, valid])),
        height=float(np.median(tr.height[i, valid])), rear_axle_to_center=REAR_AXLE_FRACTION * length,
    )
    keep = np.array([k != i for k in range(tr.num_tracks)], bool)
    if s.metadata.ego_track_id in tr.ids:
        raise ScenarioError(f"scenario {s.id}: a track already has the ego's id {s.metadata.ego_track_id!r}")
    tracks = _concat(tr.select(keep), _former_ego_track(s))
    # facts about the old ego's expert (e.g. CommonRoad's synthetic lane-following expert) no longer hold
    extra = {k: v for k, v in s.metadata.extra.items() if k not in ("expert", "recorded_ego_steps")}
    extra["reassigned_from"] = s.id
    if "expert" in s.metadata.extra:
        extra["former_ego_expert"] = s.metadata.extra["expert"]
    metadata = dataclasses.replace(s.metadata, ego_track_id=track_id, tags=(), extra=extra)
    new = s.replace(
        id=f"{s.id}@{track_id}", tracks=tracks, ego=ego,
        route=derive_route(ego, s.map, start=first),
        goal=np.array([ego.x[run_end], ego.y[run_end], ego.heading[run_end]]),
        sim_start_index=first, sim_num_steps=last - first, metadata=metadata,
    )
    return validate(new)


def reassigned_scenarios(s: Scenario, max_per_scene: int | None = None) -> list[Scenario]:
    """The re-assigned scenarios of ``s``: one per candidate (:func:`candidate_ego_tracks`, in its order)
    that follows its derived route (``route_coverage >= MIN_ROUTE_COVERAGE``), at most ``max_per_scene``."""
    if max_per_scene is not None and max_per_scene < 0:
        raise ValueError(f"max_per_scene must be at least 0, got {max_per_scene}")
    out: list[Scenario] = []
    for tid in candidate_ego_tracks(s):
        if max_per_scene is not None and len(out) >= max_per_scene:
            break
        r = reassign_ego(s, tid)
        if route_coverage(r) >= MIN_ROUTE_COVERAGE:
            out.append(r)
    return out
