"""Ego re-assignment on the shipped Argoverse 2 scenes and on a schema-only synthetic scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nutruck.scenario.av2 import read_av2_forecasting, read_av2_sensor
from nutruck.scenario.common import lane_polygon
from nutruck.scenario.reassign import (
    MIN_EGO_DISTANCE,
    MIN_EGO_STEPS,
    MIN_ROUTE_COVERAGE,
    candidate_ego_tracks,
    reassign_ego,
    reassigned_scenarios,
    route_coverage,
)
from nutruck.scenario.schema import (
    DT,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    ScenarioError,
    Tracks,
    TrafficLights,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "av2"

# scene -> re-assigned scenarios with the defaults (regression values of the documented rule)
EXPECTED = {
    "av2-sensor:3bffdcff-c3a7-38b6-a0f2-64196d130958": 18,
    "av2-sensor:7fab2350-7eaf-3b7e-a39d-6937a4c1bede": 14,
    "av2-sensor:adcf7d18-0510-35b0-a2fa-b4cea13a6d76": 7,
    "av2-forecasting:0a1e6f0a-1817-4a98-b02e-db8c9327d151": 1,
}


@pytest.fixture(scope="module")
def scenes():
    out = [read_av2_sensor(p)[0] for p in sorted((DATA / "sensor").iterdir())]
    return out + read_av2_forecasting(next((DATA / "forecasting").iterdir()))


@pytest.fixture(scope="module")
def reassigned(scenes):
    return {s.id: reassigned_scenarios(s) for s in scenes}


def test_counts(reassigned):
    assert {k: len(v) for k, v in reassigned.items()} == EXPECTED


def test_candidates_follow_the_rule(scenes):
    for s in scenes:
        w0, w1 = s.sim_start_index, s.sim_start_index + s.sim_num_steps
        need = min(MIN_EGO_STEPS, s.sim_num_steps + 1)
        cands = candidate_ego_tracks(s)
        assert cands, s.id
        reaches = []
        for tid in cands:
            i = s.tracks.ids.index(tid)
            assert s.tracks.types[i] == ObjectType.VEHICLE and "TRAILER" not in s.tracks.source_types[i]
            v = s.tracks.valid[i, w0:w1 + 1].astype(int)
            runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], v, [0]]))))[::2]
            assert runs.max() >= need
            k = np.flatnonzero(s.tracks.valid[i, w0:w1 + 1])
            reaches.append(np.hypot(s.tracks.x[i, w0 + k] - s.tracks.x[i, w0 + k[0]], s.tracks.y[i, w0 + k] - s.tracks.y[i, w0 + k[0]]).max())
        assert min(reaches) >= MIN_EGO_DISTANCE
        assert np.all(np.diff(np.round(reaches, 2)) <= 0)  # farthest first
        # stricter thresholds give a subset
        strict = candidate_ego_tracks(s, min_steps=s.sim_num_steps + 1, min_distance=30.0)
        assert set(strict) <= set(cands)


def test_deterministic(scenes, reassigned):
    s = scenes[0]
    again = reassigned_scenarios(s)
    assert [r.id for r in again] == [r.id for r in reassigned[s.id]]
    for a, b in zip(again, reassigned[s.id]):
        assert np.array_equal(a.ego.x, b.ego.x) and a.route.lane_ids == b.route.lane_ids
        assert a.tracks.ids == b.tracks.ids
    assert [r.id for r in reassigned_scenarios(s, max_per_scene=3)] == [r.id for r in reassigned[s.id][:3]]


def test_reassigned_ego_is_the_chosen_track(scenes, reassigned):
    for s in scenes:
        for r in reassigned[s.id]:
            tid = r.id.split("@", 1)[1]
            assert r.id == f"{s.id}@{tid}" and r.metadata.ego_track_id == tid
            assert r.metadata.extra["reassigned_from"] == s.id
            i = s.tracks.ids.index(tid)
            assert np.array_equal(r.ego.x, s.tracks.x[i]) and np.array_equal(r.ego.heading, s.tracks.heading[i])
            assert np.array_equal(r.ego.valid, s.tracks.valid[i])
            assert r.ego.length == pytest.approx(np.median(s.tracks.length[i, s.tracks.valid[i]]))
            # the chosen track left the traffic, the former ego joined it as a vehicle
            assert tid not in r.tracks.ids and r.tracks.num_tracks == s.tracks.num_tracks
            assert len(set(r.tracks.ids)) == r.tracks.num_tracks
            j = r.tracks.ids.index("ego")
            assert r.tracks.types[j] == ObjectType.VEHICLE
            assert np.array_equal(r.tracks.x[j], s.ego.x) and np.array_equal(r.tracks.valid[j], s.ego.valid)
            assert np.all(r.tracks.length[j][s.ego.valid] == s.ego.length)
            # window inside the old one, ego valid all through it, route followed, goal its last pose
            w0, w1 = r.sim_start_index, r.sim_start_index + r.sim_num_steps
            assert s.sim_start_index <= w0 and w1 <= s.sim_start_index + s.sim_num_steps
            assert r.ego.valid[w0:w1 + 1].all()
            assert route_coverage(r) >= MIN_ROUTE_COVERAGE
            end = w1 + np.flatnonzero(~np.append(r.ego.valid[w1:], False))[0] - 1
            assert np.allclose(r.goal, [r.ego.x[end], r.ego.y[end], r.ego.heading[end]])
            assert r.map is s.map and r.start_time_us == s.start_time_us


def test_reassign_back_restores_the_recorded_ego(scenes, reassigned):
    s = scenes[1]
    r = reassigned[s.id][0]
    back = reassign_ego(r, "ego")
    assert back.id == f"{r.id}@ego" and back.metadata.ego_track_id == "ego"
    assert np.array_equal(back.ego.x, s.ego.x) and np.array_equal(back.ego.y, s.ego.y)
    tid = r.metadata.ego_track_id
    assert tid in back.tracks.ids and "ego" not in back.tracks.ids
    i, j = back.tracks.ids.index(tid), s.tracks.ids.index(tid)
    assert np.array_equal(back.tracks.x[i], s.tracks.x[j])


def test_bad_track_is_refused(scenes):
    with pytest.raises(ScenarioError, match="no track 'nope'"):
        reassign_ego(scenes[0], "nope")
    with pytest.raises(ScenarioError, match="already the ego"):
        reassign_ego(scenes[0], "ego")


def _synthetic(num_steps: int = 31) -> Scenario:
    """A 60 m straight two-lane road, a moving car, a parked car and a pedestrian: schema only."""
    T = num_steps
    lanes = {}
    for k, y in enumerate((0.0, 3.5)):
        xs = np.linspace(-10, 60, 15)
        c = np.stack([xs, np.full_like(xs, y)], 1)
        left, right = c + [0, 1.75], c - [0, 1.75]
        lanes[f"l{k}"] = Lane(f"l{k}", c, left, right, lane_polygon(left, right), 15.0, False, roadblock_id="rb")
    t = np.arange(T) * DT
    z = np.zeros((3, T))
    x = np.stack([5 * t, np.full(T, 20.0), np.full(T, 10.0)])
    y = np.stack([np.full(T, 3.5), np.zeros(T), np.full(T, 6.0)])
    tracks = Tracks(
        ids=["car", "parked", "ped"], types=np.array([0, 0, 1], np.int8), source_types=["car", "car", "ped"],
        x=x, y=y, heading=z.copy(), vx=np.stack([np.full(T, 5.0), np.zeros(T), np.zeros(T)]), vy=z.copy(),
        length=np.full((3, T), 4.5), width=np.full((3, T), 2.0), height=np.full((3, T), 1.6), valid=np.ones((3, T), bool),
    )
    ego = EgoTrack(-5 + 8 * t, np.zeros(T), np.zeros(T), np.full(T, 8.0), np.zeros(T), np.ones(T, bool), 4.9, 2.0, 1.5, 1.4)
    return Scenario(
        id="synthetic:road", map=MapData(lanes), tracks=tracks, ego=ego, traffic_lights=TrafficLights.empty(T),
        route=Route(["l0"], ["rb"], derived=False), goal=None, start_time_us=0, sim_start_index=0,
        sim_num_steps=T - 1, metadata=Metadata(source="synthetic", scene_id="road"),
    )


def test_works_on_any_source_and_short_windows():
    s = _synthetic(31)  # a 3 s window: the whole window is required, not 10 s
    assert candidate_ego_tracks(s) == ["car"]  # the parked car does not move, the pedestrian is no vehicle
    (r,) = reassigned_scenarios(s)
    assert r.id == "synthetic:road@car" and r.route.lane_ids == ["l1"] and r.route.derived
    assert np.allclose(r.goal, [15.0, 3.5, 0.0])
    assert r.tracks.ids == ["parked", "ped", "ego"]
    s.tracks.valid[0, 10] = False  # a gap: no run covers the window
    assert candidate_ego_tracks(s) == []
    assert candidate_ego_tracks(s, min_steps=20) == []  # 9.5 m in the 20 samples after the gap
    assert candidate_ego_tracks(s, min_steps=20, min_distance=9.0) == ["car"]
    r = reassign_ego(s, "car")
    assert (r.sim_start_index, r.sim_num_steps) == (11, 19)  # the longest valid run, after the gap
