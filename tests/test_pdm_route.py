"""PDM-Closed's route correction on hand-made maps: the gap fill and the loop cut of tuplan_garage's
``route_roadblock_correction`` (fixes 2 and 3), and its breadth-first search's rules."""

from __future__ import annotations

import numpy as np
import torch
from engine_scenarios import LANE_WIDTH, PACIFICA, straight_scenario

from nutruck.planning.pdm.route import ScenarioMap, _bfs, cut_loops, link_gaps, route_roadblocks
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import Lane, MapData, Route


def _lane(lid: str, x0: float, x1: float, rb: str, succ=(), pred=(), connector=False, y=0.0) -> Lane:
    xs = np.linspace(x0, x1, 11)
    c = np.stack([xs, np.full_like(xs, y)], 1)
    left, right = c + [0, LANE_WIDTH / 2], c - [0, LANE_WIDTH / 2]
    return Lane(lid, c, left, right, np.concatenate([left, right[::-1]]), 15.0, False, is_connector=connector,
                predecessors=tuple(pred), successors=tuple(succ), roadblock_id=rb)


def _map(lanes: list[Lane], mission: list[str]):
    """A ScenarioMap of ``lanes`` whose mission is the roadblocks ``mission`` (lane roadblock ids, in order)."""
    s = straight_scenario("route")
    s.map = MapData({lane.id: lane for lane in lanes}, name="hand-made")
    conn = {lane.roadblock_id: lane.is_connector for lane in lanes}
    s.route = Route([lane.id for lane in lanes], mission, derived=False, mission=[(r, conn[r]) for r in mission])
    batch = collate([s], dtype=torch.float64, crop_radius=None)
    m = ScenarioMap(batch, 0)
    index = {lid: int(m.rb[i]) for i, lid in enumerate(batch.lane_ids[0])}
    rb_of = {lane.roadblock_id: index[lane.id] for lane in lanes}
    return m, rb_of, batch.origin[0]


def _chain(n: int, length: float = 50.0) -> list[Lane]:
    return [_lane(f"l{i}", i * length, (i + 1) * length, f"r{i}", succ=(f"l{i + 1}",) if i + 1 < n else (),
                  pred=(f"l{i - 1}",) if i else ()) for i in range(n)]


def _rear(origin: np.ndarray, x: float) -> np.ndarray:
    return np.array([x, 0.0]) - origin


def test_a_route_with_a_missing_roadblock_gets_it_filled():
    lanes = _chain(6)
    m, rb, o = _map(lanes, ["r0", "r1", "r3", "r5"])  # r2 and r4 left out
    ids = {v: k for k, v in rb.items()}
    order = route_roadblocks(m, _rear(o, 10.0), 0.0, 15, 30)
    assert [ids[r] for r in order] == ["r0", "r1", "r2", "r3", "r4", "r5"]
    # the search's depth counts roadblocks, the start included: r1 -> r2 -> r3 is 3
    assert link_gaps(m, [rb["r1"], rb["r3"]], 3) == [rb["r1"], rb["r2"], rb["r3"]]
    assert link_gaps(m, [rb["r1"], rb["r3"]], 2) == [rb["r1"], rb["r3"]]
    # not joined in the graph (backwards): nothing to add
    assert link_gaps(m, [rb["r3"], rb["r1"]], 30) == [rb["r3"], rb["r1"]]


def test_a_looping_route_is_cut_at_the_connector_that_overlaps_an_earlier_one():
    def looped(overlap: float):
        # r0 -> k1 (connector, x 50..70) -> r1 -> k2 (connector back over k1's area by `overlap` m) -> r2
        return [
            _lane("l0", 0, 50, "r0", succ=("c1",)),
            _lane("c1", 50, 70, "k1", succ=("l1",), pred=("l0",), connector=True),
            _lane("l1", 70, 120, "r1", succ=("c2",), pred=("c1",)),
            _lane("c2", 70 - overlap, 90 - overlap, "k2", succ=("l2",), pred=("l1",), connector=True, y=0.0),
            _lane("l2", 120, 170, "r2", pred=("c2",), y=20.0),
        ]
    mission = ["r0", "k1", "r1", "k2", "r2"]
    m, rb, o = _map(looped(15.0), mission)  # 15 m x 3.5 m over k1
    ids = {v: k for k, v in rb.items()}
    assert [ids[r] for r in route_roadblocks(m, _rear(o, 10.0), 0.0, 15, 30)] == ["r0", "k1", "r1"]
    m, rb, o = _map(looped(0.25), mission)  # 0.25 m x 3.5 m = 0.875 m^2: not more than 1 m^2, kept
    assert cut_loops(m, [rb[r] for r in mission]) == [rb[r] for r in mission]
    m, rb, o = _map(looped(0.3), mission)  # 1.05 m^2: cut
    assert cut_loops(m, [rb[r] for r in mission]) == [rb[r] for r in mission[:3]]


def test_breadth_first_search_rules():
    # a diamond 0 -> {1, 2} -> 3: the parent of 3 is the last of its level to reach it (tuplan_garage overwrites it)
    g = {0: {1, 2}, 1: {3}, 2: {3}, 3: set()}
    assert _bfs(0, g, {3}, 3) == [0, 2, 3]
    assert _bfs(0, g, {3}, 2) is None  # 3 roadblocks needed
    assert _bfs(0, g, {0}, 1) == [0]
    # the first target of the shallowest level, in queue order
    assert _bfs(0, g, {1, 2}, 5) == [0, 1]
    # a cycle does not stop it (no visited set) and costs nothing extra
    ring = {i: {(i + 1) % 50} for i in range(50)}
    assert _bfs(0, ring, {49}, 50) == list(range(50))
    assert _bfs(0, ring, {49}, 49) is None
    # 4 is reached at depths 3 (from 1) and 4 (from 3): each depth keeps its own parent
    g = {0: {1, 2}, 1: {4}, 2: {3}, 3: {4}, 4: {5}, 5: set()}
    assert _bfs(0, g, {5}, 10) == [0, 1, 4, 5]


def test_a_whole_route_is_left_as_it_is():
    s = straight_scenario("whole")
    batch = collate([s])
    m = ScenarioMap(batch, 0)
    order = route_roadblocks(m, np.array([-PACIFICA["rear_axle_to_center"], 0.0]), 0.0, 15, 30)
    assert order == m.mission
