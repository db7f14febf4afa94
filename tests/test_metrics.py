"""Metrics on hand-made scenarios and histories whose scores are known (no engine involved)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from metrics_fixtures import LANE_W, local, make_history, make_scenario, road_map, straight_lane, straight_path

from nutruck.metrics import MetricConfig, compute_metrics, summarize
from nutruck.metrics.collisions import first_overlap
from nutruck.metrics.comfort import savgol
from nutruck.metrics.feasibility import feasibility
from nutruck.metrics.frame import build_frame
from nutruck.metrics.lanes import corners_route, in_common_or_connected_route
from nutruck.metrics.score import non_rollover_score
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import DT, SIM_STEPS, MapData, ObjectType

STEPS = SIM_STEPS


def run(scenarios, ego_paths, config=None, dtype=torch.float64, **hist):
    """compute_metrics for scenarios whose simulated ego follows ``ego_paths`` (map-frame ``(K, 2)`` each)."""
    batch = collate(scenarios, dtype=dtype)
    xy = torch.stack([local(batch, b, p) for b, p in enumerate(ego_paths)]).to(dtype)
    h = make_history(batch, xy, dtype=dtype, **hist)
    return compute_metrics(h, batch, config), batch, h


def first_contact(batch, h) -> list[list[int]]:
    """Per scenario and track, the first sample at which the track's box overlaps the ego's (-1: never): that a
    collision happened at all, at fault or not."""
    return first_overlap(build_frame(h, batch, MetricConfig())).tolist()


def braking_path(v0: float, decel: float, t_brake: float, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed ``v0`` until ``t_brake``, then ``decel`` until standstill: (positions (K, 2), speed (K,))."""
    t = np.arange(steps + 1) * DT
    tb = np.clip(t - t_brake, 0.0, v0 / decel)
    x = v0 * np.minimum(t, t_brake) + v0 * tb - 0.5 * decel * tb**2
    v = np.where(t < t_brake, v0, np.maximum(v0 - decel * (t - t_brake), 0.0))
    return np.stack([x, np.zeros_like(x)], -1), v


def test_smooth_drive_scores_one():
    p = straight_path(10.0)
    m, _, _ = run([make_scenario("smooth", p)], [p])
    for k in ("no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "ego_is_making_progress",
              "ego_progress_along_expert_route", "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable",
              "nrs", "score", "cls_safe"):
        assert m[k].item() == pytest.approx(1.0), k
    assert m["ego_progress"].item() == pytest.approx(150.0, abs=1e-6)
    assert m["expert_progress"].item() == pytest.approx(150.0, abs=1e-6)


def test_driving_off_the_road():
    p = straight_path(10.0)
    off = p.copy()
    off[60:, 1] = -8.0  # beyond the road edge at y = -1.8 (the truck is 2.5 m wide)
    m, _, _ = run([make_scenario("off", p)], [off])
    assert m["drivable_area_compliance"].item() == 0.0
    assert m["score"].item() == 0.0


def test_drivable_tolerance_of_03m():
    """Corners 0.2 m past the road edge are tolerated, 0.5 m are not."""
    p = straight_path(10.0)
    edge = -LANE_W / 2
    near, far = p.copy(), p.copy()
    near[:, 1] = edge + 1.25 - 0.2  # right corners 0.2 m outside
    far[:, 1] = edge + 1.25 - 0.5
    m, _, _ = run([make_scenario("a", p), make_scenario("b", p)], [near, far])
    assert m["drivable_area_compliance"].tolist() == [1.0, 0.0]


def test_rear_end_collision_with_a_stopped_car_is_at_fault():
    p = straight_path(10.0)
    s = make_scenario("rear_end", p, tracks=[dict(xy=(60.0, 0.0), type=ObjectType.VEHICLE)])
    m, batch, h = run([s], [p])
    # the truck's front (4 m ahead of its centre) reaches the car's rear (57.75 m) at 53.75 m: sample 54
    assert first_contact(batch, h) == [[54]]
    assert m["no_ego_at_fault_collisions"].item() == 0.0
    assert m["at_fault_collisions"].item() == 1.0
    assert m["time_to_collision_within_bound"].item() == 0.0
    assert m["score"].item() == 0.0


def test_hit_from_behind_is_not_at_fault():
    p = straight_path(5.0)
    t = np.arange(STEPS + 1) * DT
    chaser = np.stack([-20.0 + 10.0 * t, np.zeros_like(t)], -1)  # catches up at 10 m/s and drives through
    s = make_scenario("hit_from_behind", p, tracks=[dict(xy=chaser, vel=(10.0, 0.0))])
    m, batch, h = run([s], [p])
    assert first_contact(batch, h)[0][0] > 0  # the chaser does hit the truck ...
    assert m["at_fault_collisions"].item() == 0.0  # ... from behind: not the truck's fault
    assert m["no_ego_at_fault_collisions"].item() == 1.0
    assert m["time_to_collision_within_bound"].item() == 1.0  # a track behind is not considered in one lane
    assert m["score"].item() == pytest.approx(1.0)


def test_one_cone_costs_half():
    p = straight_path(10.0)
    s = make_scenario("cone", p, tracks=[dict(xy=(60.0, 0.5), type=ObjectType.TRAFFIC_CONE, size=(0.5, 0.5, 0.8))])
    m, batch, h = run([s], [p])
    assert first_contact(batch, h)[0][0] > 0 and m["at_fault_collisions"].item() == 1.0
    assert m["no_ego_at_fault_collisions"].item() == 0.5
    # the collision sample has TTC 0: weighted part (5 EPAR + 0 TTC + 4 speed + 2 comfort) / 16
    assert m["time_to_collision_within_bound"].item() == 0.0
    assert m["score"].item() == pytest.approx(0.5 * 11 / 16)


def test_two_cones_and_a_pedestrian_give_zero():
    p = straight_path(10.0)
    cones = [dict(xy=(x, 0.5), type=ObjectType.TRAFFIC_CONE, size=(0.5, 0.5, 0.8)) for x in (40.0, 80.0)]
    ped = [dict(xy=(60.0, 0.0), type=ObjectType.PEDESTRIAN, size=(0.6, 0.6, 1.7))]
    m, batch, h = run([make_scenario("cones", p, tracks=cones), make_scenario("ped", p, tracks=ped)], [p, p])
    contact = first_contact(batch, h)
    assert min(contact[0]) > 0 and contact[1][0] > 0
    assert m["at_fault_collisions"].tolist() == [2.0, 1.0]
    assert m["no_ego_at_fault_collisions"].tolist() == [0.0, 0.0]


def test_speeding_by_one_mps_over_the_whole_run():
    p = straight_path(10.0)
    m, _, _ = run([make_scenario("speeding", p, map_data=road_map(speed=9.0))], [p])
    expected = 1.0 - (STEPS + 1) * 1.0 * DT / (2.23 * STEPS * DT)  # 151 samples over 15 s: 0.5486
    assert m["speed_limit_compliance"].item() == pytest.approx(expected, abs=1e-9)
    assert m["score"].item() == pytest.approx((5 + 5 + 4 * expected + 2) / 16)


def test_speeding_for_a_known_time():
    t = np.arange(STEPS + 1) * DT
    v = np.where(t < 5.0 - 1e-9, 12.0, 8.0)  # 3 m/s over a 9 m/s limit for the first 50 samples
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    p = np.stack([x, np.zeros_like(x)], -1)
    vel = torch.as_tensor(np.stack([v, np.zeros_like(v)], -1))[None]
    m, _, _ = run([make_scenario("speeding", p, map_data=road_map(speed=9.0))], [p], vel=vel)
    assert m["speed_limit_compliance"].item() == pytest.approx(1.0 - 50 * 3.0 * DT / (2.23 * 15.0), abs=1e-9)


def test_default_speed_limits_are_skipped_unless_asked():
    p = straight_path(10.0)
    s = make_scenario("default", p, map_data=road_map(speed=9.0, default=True))
    m, _, _ = run([s], [p])
    assert m["speed_limit_compliance"].item() == 1.0
    m2, _, _ = run([s], [p], config=MetricConfig(use_default_speed_limits=True))
    assert m2["speed_limit_compliance"].item() < 0.6


def test_rollover_and_nrs():
    p = straight_path(10.0)
    S = STEPS * 10
    ltr = torch.full((3, S), 0.2, dtype=torch.float64)
    ltr[0, 700:720] = 0.95  # a sharp turn at speed: the peak rolls the truck over
    ltr[1] = 0.7
    ltr[1, 100] = 0.8  # max 0.8 in (s_safe, s_max), mean ~0.7
    ltr[2, 10] = 0.6  # a single peak above s_safe with a safe mean
    sc = [make_scenario(f"s{i}", p) for i in range(3)]
    m, _, _ = run(sc, [p] * 3, ltr=ltr)
    assert m["max_ltr"][0].item() == pytest.approx(0.95)
    assert m["rollover"].tolist() == [1.0, 0.0, 0.0]
    mean1 = (0.7 * (S - 1) + 0.8) / S
    x = (mean1 - 0.5) / 0.4
    assert m["nrs"].tolist() == pytest.approx([0.0, 1 - x**2, 1.0])
    assert m["score"].tolist() == pytest.approx([1.0, 1.0, 1.0])
    assert m["cls_safe"].tolist() == pytest.approx([0.0, 1 - x**2, 1.0])


def test_nrs_formula_is_continuous_and_monotone():
    cfg = MetricConfig()
    means = torch.linspace(0, 0.9, 91, dtype=torch.float64)
    nrs = non_rollover_score(torch.full_like(means, 0.9), means, cfg)  # max exactly s_max: not a rollover
    assert torch.all(nrs[1:] <= nrs[:-1])
    assert nrs[0] == 1.0 and nrs[-1] == pytest.approx(0.0)
    below = non_rollover_score(torch.tensor([0.4999999]), torch.tensor([0.3]), cfg)
    above = non_rollover_score(torch.tensor([0.5000001]), torch.tensor([0.3]), cfg)
    assert below.item() == above.item() == 1.0
    assert non_rollover_score(torch.tensor([0.95]), torch.tensor([0.1]), cfg).item() == 0.0
    with pytest.raises(ValueError):
        non_rollover_score(torch.tensor([0.5]), torch.tensor([0.5]), MetricConfig(s_safe=0.9, s_max=0.5))


def test_driving_the_wrong_way():
    p = straight_path(10.0)
    back = straight_path(-10.0, x0=200.0)
    m, _, _ = run([make_scenario("wrong_way", p)], [back], heading=torch.full((1, STEPS + 1), math.pi, dtype=torch.float64))
    assert m["driving_direction_compliance"].item() == 0.0
    assert m["ego_progress_along_expert_route"].item() == 0.0  # progress below -2 m
    assert m["ego_is_making_progress"].item() == 0.0


def test_slightly_backwards_gives_half():
    """Reversing at 3 m/s for 2 s: about 3 m backwards within 1 s (2 <= 3 < 6)."""
    t = np.arange(STEPS + 1) * DT
    x = 50.0 - 3.0 * np.minimum(t, 2.0)
    p = np.stack([x, np.zeros_like(x)], -1)
    m, _, _ = run([make_scenario("reverse", straight_path(10.0))], [p])
    assert m["driving_direction_compliance"].item() == 0.5


def test_epar_partial_progress_over_two_roadblocks():
    lanes = {"A": straight_lane("A", 0.0, -60.0, 100.0, successors=("B",), roadblock="rA"),
             "B": straight_lane("B", 0.0, 100.0, 400.0, predecessors=("A",), roadblock="rB")}
    m_map = MapData(lanes=lanes, drivable_areas=road_map().drivable_areas)
    expert = straight_path(10.0)  # 150 m, from roadblock rA into rB
    ego = straight_path(8.0)  # 120 m
    slow = straight_path(1.0)  # 15 m
    sc = [make_scenario(f"s{i}", expert, map_data=m_map) for i in range(2)]
    m, _, _ = run(sc, [ego, slow])
    assert m["expert_progress"].tolist() == pytest.approx([150.0, 150.0], abs=1e-6)
    assert m["ego_progress"].tolist() == pytest.approx([120.0, 15.0], abs=1e-6)
    assert m["ego_progress_along_expert_route"].tolist() == pytest.approx([0.8, 0.1])
    assert m["ego_is_making_progress"].tolist() == [1.0, 0.0]


def test_ttc_violation_when_braking_late_behind_a_stopped_car():
    p, v = braking_path(10.0, 4.0, 5.0)  # stops at x = 62.5
    stop_front = p[-1, 0] + 4.0  # ego front bumper (8 m truck)
    lead = dict(xy=(stop_front + 1.0 + 2.25, 0.0), vel=(0.0, 0.0))  # 1 m gap at standstill
    vel = torch.as_tensor(np.stack([v, np.zeros_like(v)], -1))[None]
    m, _, _ = run([make_scenario("late_brake", p, tracks=[lead])], [p], vel=vel)
    assert m["no_ego_at_fault_collisions"].item() == 1.0
    assert m["time_to_collision_within_bound"].item() == 0.0
    assert m["min_time_to_collision"].item() < 0.95


def test_harsh_braking_is_uncomfortable():
    p, v = braking_path(10.0, 6.0, 5.0)
    a = np.where((np.arange(STEPS + 1) * DT >= 5.0) & (v > 0), -6.0, 0.0)
    vel = torch.as_tensor(np.stack([v, np.zeros_like(v)], -1))[None]
    acc = torch.as_tensor(np.stack([a, np.zeros_like(a)], -1))[None]
    m, _, _ = run([make_scenario("harsh", p)], [p], vel=vel, accel=acc)
    assert m["ego_lon_acceleration"].item() == 0.0
    assert m["ego_is_comfortable"].item() == 0.0
    assert m["ego_progress_along_expert_route"].item() == pytest.approx(1.0)
    assert m["score"].item() == pytest.approx((5 + 5 + 4 + 0) / 16)


def test_lateral_acceleration_truck_vs_nuplan_car():
    """The truck's simulated lateral acceleration counts; nuPlan's car mode zeroes it after sample 0."""
    p = straight_path(10.0)
    acc = torch.zeros(1, STEPS + 1, 2, dtype=torch.float64)
    acc[0, 40:80, 1] = 6.0
    truck, _, _ = run([make_scenario("lat", p)], [p], accel=acc)
    car, _, _ = run([make_scenario("lat", p)], [p], accel=acc, vehicle="car", size=(4.6, 1.9, 1.8), config=MetricConfig(nuplan_parity=False))
    assert truck["ego_lat_acceleration"].item() == 0.0
    assert car["ego_lat_acceleration"].item() == 1.0


def test_nuplan_parity_drops_the_last_sample():
    """The devkit's history is one sample shorter than the expert trajectory: a moving expert replayed
    exactly loses its last 0.1 s of progress (149 / 150 m at 10 m/s over 15 s)."""
    p = straight_path(10.0)
    car = dict(vehicle="car", size=(4.6, 1.9, 1.8))
    parity, _, _ = run([make_scenario("replay", p)], [p], **car)
    exact, _, _ = run([make_scenario("replay", p)], [p], config=MetricConfig(nuplan_parity=False), **car)
    assert parity["ego_progress_along_expert_route"].item() == pytest.approx(149.0 / 150.0)
    assert exact["ego_progress_along_expert_route"].item() == pytest.approx(1.0)
    truck, _, _ = run([make_scenario("replay", p)], [p])
    assert truck["ego_progress_along_expert_route"].item() == pytest.approx(1.0)


def test_failed_scenario_counts_zero():
    p = straight_path(10.0)
    batch = collate([make_scenario("ok", p), make_scenario("bad", p)], dtype=torch.float64)
    xy = torch.stack([local(batch, b, p) for b in range(2)])
    h = make_history(batch, xy)
    h.ego_xy[1, 50:] = float("nan")
    with pytest.raises(ValueError, match="bad"):
        compute_metrics(h, batch)
    h.failed[1] = True
    m = compute_metrics(h, batch)
    assert m["score"].tolist() == [1.0, 0.0] and m["cls_safe"][1].item() == 0.0
    assert math.isnan(m["drivable_area_compliance"][1].item())
    s = summarize(m)
    assert s["CLS"] == pytest.approx(50.0) and s["CLS-Safe"] == pytest.approx(50.0) and s["failed"] == 1
    rows = [{k: float(v[i]) for k, v in m.items()} for i in range(2)]
    assert summarize(rows)["CLS"] == pytest.approx(50.0)


def test_savgol_matches_scipy():
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(0)
    y = torch.as_tensor(rng.normal(size=(3, 40)))
    n = torch.tensor([40, 12, 4])
    for window, poly, deriv in ((8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2)):
        out = savgol(y, n, window, poly, deriv, DT)
        for b in range(3):
            k = int(n[b])
            w = min(window, k)
            if poly >= w:
                continue
            ref = savgol_filter(y[b, :k].numpy(), w, poly, deriv=deriv, delta=DT)
            np.testing.assert_allclose(out[b, :k].numpy(), ref, rtol=1e-9, atol=1e-9)


def test_common_lane_membership():
    p = straight_path(10.0)
    batch = collate([make_scenario("a", p), make_scenario("b", p)], dtype=torch.float64)
    straddle = p.copy()
    straddle[:, 1] = LANE_W / 2  # on the line between the two (unconnected) lanes
    xy = torch.stack([local(batch, 0, p), local(batch, 1, straddle)])
    h = make_history(batch, xy)
    f = build_frame(h, batch, MetricConfig())
    common = in_common_or_connected_route(corners_route(f.corner_in_lane, f.valid, batch.lane_is_connector, f.successor), f.successor)
    assert bool(common[0].all()) and not bool(common[1].any())


def test_lateral_collision_fault_depends_on_lane_keeping():
    """A car drifting into the ego's side: not at fault in its lane, at fault while straddling lanes."""
    p = straight_path(10.0)
    t = np.arange(STEPS + 1) * DT
    # a car driving alongside at the ego's speed, then moving sideways into it at 1 m/s from t = 5 s
    side_y = 3.2 - np.clip(t - 5.0, 0.0, None) * 1.0
    car = dict(xy=np.stack([10.0 * t, side_y], -1), vel=(10.0, 0.0))
    in_lane = make_scenario("lane", p, tracks=[car])
    straddle_path = p.copy()
    straddle_path[:, 1] = 0.8  # left corners in the other lane
    straddle = make_scenario("straddle", p, tracks=[car])
    m, batch, h = run([in_lane, straddle], [p, straddle_path])
    assert all(c[0] > 0 for c in first_contact(batch, h))  # the car hits the truck's side in both
    assert m["at_fault_collisions"].tolist() == [0.0, 1.0]
    assert m["no_ego_at_fault_collisions"].tolist() == [1.0, 0.0]


def test_float32_matches_float64():
    p = straight_path(10.0)
    sc = [make_scenario("speeding", p, map_data=road_map(speed=9.0), tracks=[dict(xy=(60.0, 0.5), type=ObjectType.TRAFFIC_CONE, size=(0.5, 0.5, 0.8))])]
    m64, _, _ = run(sc, [p])
    m32, _, _ = run(sc, [p], dtype=torch.float32)
    assert m64["at_fault_collisions"].item() == m32["at_fault_collisions"].item() == 1.0  # the cone is hit in both
    for k in ("score", "speed_limit_compliance", "no_ego_at_fault_collisions", "ego_progress_along_expert_route"):
        assert m32[k].item() == pytest.approx(m64[k].item(), abs=1e-5), k


def test_feasibility_filter_names_the_colliding_track():
    p = straight_path(10.0)
    # a parked car 2.1 m beside the expert path (its near side at 1.15 m): clear of the 1.9 m wide car, hit by the 2.5 m truck
    parked = dict(xy=(80.0, 2.1), size=(4.5, 1.9, 1.6))
    sc = [make_scenario("clear", p), make_scenario("blocked", p, tracks=[parked])]
    batch = collate(sc, dtype=torch.float64)
    xy = torch.stack([local(batch, b, p) for b in range(2)])
    truck = make_history(batch, xy)
    keep, reasons = feasibility(truck, batch)
    assert keep.tolist() == [True, False]
    assert reasons[0] == "" and "track 0 (VEHICLE)" in reasons[1]
    car = make_history(batch, xy, size=(4.6, 1.9, 1.8), vehicle="car")
    assert feasibility(car, batch)[0].tolist() == [True, True]


def _chain_map(conn_limit: float = 5.0, a_limit: float = 10.0, b_limit: float = 12.0, conn_len: float = 20.0, a_default: bool = False) -> MapData:
    """Lane A (x < 100) -> connector C (x in [100, 100 + conn_len]) -> lane B, each its own roadblock."""
    x1 = 100.0 + conn_len
    lanes = {
        "A": straight_lane("A", 0.0, -60.0, 100.0, a_limit, a_default, successors=("C",)),
        "C": straight_lane("C", 0.0, 100.0, x1, conn_limit, connector=True, successors=("B",), predecessors=("A",)),
        "B": straight_lane("B", 0.0, x1, 400.0, b_limit, predecessors=("C",)),
    }
    return MapData(lanes=lanes, drivable_areas=road_map().drivable_areas)


def test_connector_speed_limit_is_the_max_of_its_lanes():
    """On a connector the limit is max(incoming, outgoing lane limits) = 12, not its own 5 m/s."""
    p = straight_path(11.0, x0=0.5)  # x = 0.5 + 1.1 k: 91 samples in A (limit 10), the rest in C and B
    m, _, _ = run([make_scenario("conn", p, map_data=_chain_map())], [p])
    assert m["speed_limit_compliance"].item() == pytest.approx(1.0 - 91 * 1.0 * DT / (2.23 * 15.0), abs=1e-9)
    # an incoming lane without a real limit disables the connector's check (and A's own check)
    m2, _, _ = run([make_scenario("conn", p, map_data=_chain_map(a_default=True))], [p])
    assert m2["speed_limit_compliance"].item() == 1.0


def test_epar_credits_a_skipped_roadblock():
    """A 0.5 m connector the expert (4 m/s) is seen in but the ego (10 m/s) jumps over: its baseline is
    credited, so the ego's progress is its full 150 m."""
    m_map = _chain_map(conn_len=0.5, conn_limit=15.0, a_limit=15.0, b_limit=15.0)
    m_map.lanes["A"] = straight_lane("A", 0.0, -60.0, 100.0, 15.0, successors=("C",))
    expert = straight_path(4.0, x0=80.05)  # samples at 100.05 and 100.45 lie in the connector
    ego = straight_path(10.0, x0=80.8)  # 99.8 in A, then 100.8 in B
    m, _, _ = run([make_scenario("skip", expert, map_data=m_map)], [ego])
    assert m["expert_progress"].item() == pytest.approx(60.0, abs=1e-6)
    assert m["ego_progress"].item() == pytest.approx(150.0, abs=1e-6)
    assert m["ego_progress_along_expert_route"].item() == 1.0


def test_intersections_count_as_drivable_area():
    """A corner outside the lanes but inside an intersection polygon is on the drivable area."""
    from nutruck.scenario.schema import Area

    p = straight_path(10.0)
    wide = p.copy()
    wide[:, 1] = -1.5  # right corners at -2.75: 0.95 m outside the lane E
    box = Area("x", np.array([[-60.0, -4.0], [400.0, -4.0], [400.0, 0.0], [-60.0, 0.0]]))
    lanes_only = MapData(lanes=road_map().lanes, drivable_areas=[])
    with_inter = MapData(lanes=road_map().lanes, drivable_areas=[], intersections=[box])
    m, _, _ = run([make_scenario("a", p, map_data=lanes_only), make_scenario("b", p, map_data=with_inter)], [wide, wide])
    assert m["drivable_area_compliance"].tolist() == [0.0, 1.0]


def test_sparse_point_in_polygon_matches_dense():
    from nutruck.geometry import points_in_polygons, points_in_polygons_sparse

    g = torch.Generator().manual_seed(0)
    B, G, Q, M = 3, 5, 40, 200
    ang = torch.sort(torch.rand(B, G, Q, generator=g) * 2 * math.pi, -1).values
    rad = 2 + 3 * torch.rand(B, G, Q, generator=g)  # star-shaped, non-convex rings
    centre = 10 * torch.rand(B, G, 1, 2, generator=g)
    poly = centre + torch.stack([rad * ang.cos(), rad * ang.sin()], -1)
    valid = torch.arange(Q)[None, None] < torch.randint(3, Q + 1, (B, G, 1), generator=g)  # prefixes of different sizes
    poly = torch.where(valid[..., None], poly, torch.zeros_like(poly))
    pts = 14 * torch.rand(B, M, 2, generator=g) - 2
    dense = points_in_polygons(pts, poly, valid)
    assert torch.equal(points_in_polygons_sparse(pts, poly, valid), dense)
    assert dense.any() and not dense.all()



def test_sparse_point_in_polygon_padding_and_empty_rings():
    """Rings of a few vertices in a long padded vertex dim (not a multiple of the edge group), empty rings,
    garbage in the padding, float64: the sparse test equals the dense one, with or without given bounds."""
    from nutruck.geometry import points_in_polygons, points_in_polygons_sparse, polygon_bounds

    g = torch.Generator().manual_seed(1)
    B, G, Q, M = 2, 7, 45, 300
    ang = torch.sort(torch.rand(B, G, Q, generator=g, dtype=torch.float64) * 2 * math.pi, -1).values
    rad = 1 + 4 * torch.rand(B, G, Q, generator=g, dtype=torch.float64)
    poly = 10 * torch.rand(B, G, 1, 2, generator=g, dtype=torch.float64) + torch.stack([rad * ang.cos(), rad * ang.sin()], -1)
    n = torch.randint(3, 12, (B, G, 1), generator=g)
    n[0, 2] = 0  # empty rings
    n[1, 5] = 0
    n[1, 0] = Q  # one full ring
    valid = torch.arange(Q)[None, None] < n
    poly = torch.where(valid[..., None], poly, torch.full_like(poly, 1e3))  # padding far away
    pts = 16 * torch.rand(B, M, 2, generator=g, dtype=torch.float64) - 3
    dense = points_in_polygons(pts, poly, valid)
    assert torch.equal(points_in_polygons_sparse(pts, poly, valid), dense)
    assert torch.equal(points_in_polygons_sparse(pts, poly, valid, bounds=polygon_bounds(poly, valid)), dense)
    mask = torch.rand(B, M, generator=g) < 0.5
    assert torch.equal(points_in_polygons_sparse(pts, poly, valid, point_mask=mask), dense & mask[..., None])
    assert dense.any() and not dense[0, :, 2].any() and not dense[1, :, 5].any()

def test_real_scenes_map_cropping_changes_nothing(monkeypatch):
    """On shipped nuScenes scenes (truck footprint on the recorded path): the metrics with the map cropped
    around the paths equal those on the whole map, and the replayed expert makes full progress."""
    from pathlib import Path

    import nutruck.metrics.frame as frame_module
    from nutruck.scenario.io import load_scenarios

    scenes = load_scenarios(sorted((Path(__file__).resolve().parents[1] / "data" / "scenarionet_nuscenes").glob("*"))[:2])
    batch = collate(scenes, dtype=torch.float64)
    K = int(batch.sim_steps.max()) + 1
    t = (batch.sim_start[:, None] + torch.arange(K)).clamp_max(batch.ego_xy.shape[1] - 1)
    xy = torch.gather(batch.ego_xy, 1, t[..., None].expand(-1, K, 2))
    heading = torch.gather(batch.ego_heading, 1, t)
    vel = torch.gather(batch.ego_vel, 1, t[..., None].expand(-1, K, 2))
    h = make_history(batch, xy, heading=heading, vel=vel)
    h.sample_valid = torch.arange(K)[None] <= batch.sim_steps[:, None]
    cropped = compute_metrics(h, batch)
    monkeypatch.setattr(frame_module, "RELEVANCE_MARGIN", 1e6)
    whole = compute_metrics(h, batch)
    for k, v in cropped.items():
        assert torch.equal(v.isnan(), whole[k].isnan()) and torch.equal(v.nan_to_num(0.0), whole[k].nan_to_num(0.0)), k  # bitwise
    assert torch.allclose(cropped["ego_progress_along_expert_route"], torch.ones(len(scenes), dtype=torch.float64))


def test_the_map_reaches_as_far_as_the_ego_can_drive():
    """A straight road of 50 m lane pieces; the expert drives 75 m at 5 m/s, the ego three times as far on the
    same lane.  collate keeps the lanes the ego can reach along the lane graph in the window (and the road
    around them), so the ego stays on the drivable area; the map around the expert's path alone (no reach)
    ends 100 m past the expert and scores the same drive off the road."""
    from nutruck.scenario.batch import crop_map
    from nutruck.scenario.schema import Area, Route

    n = 12
    lanes = {f"E{i}": straight_lane(f"E{i}", 0.0, -100.0 + 50 * i, -50.0 + 50 * i, successors=(f"E{i + 1}",) if i + 1 < n else (),
                                    predecessors=(f"E{i - 1}",) if i else ()) for i in range(n)}
    road = Area("road", np.array([[-100, -LANE_W / 2], [500, -LANE_W / 2], [500, LANE_W / 2], [-100, LANE_W / 2]], float))
    expert = straight_path(5.0, x0=10.0)
    s = make_scenario("ahead", expert, map_data=MapData(lanes=lanes, drivable_areas=[road])).replace(
        route=Route(["E2", "E3"], ["E2", "E3"], True))
    ego = straight_path(15.0, x0=10.0)
    m, batch, _ = run([s], [ego])
    kept = set(batch.lane_ids[0])
    assert {"E6", "E9"} <= kept and m["drivable_area_compliance"].item() == 1.0
    assert m["ego_progress_along_expert_route"].item() == 1.0 and m["score"].item() > 0.5
    near = s.replace(map=crop_map(s, reach=0.0))
    assert "E6" not in near.map.lanes
    b0 = collate([near], dtype=torch.float64, crop_radius=None)
    m0 = compute_metrics(make_history(b0, local(b0, 0, ego)[None]), b0)
    assert m0["drivable_area_compliance"].item() == 0.0 and m0["score"].item() == 0.0


def test_lane_membership_uses_the_maps_lane_polygon():
    """Point-in-lane tests use ``Lane.polygon`` (the devkit's lane geometry), not the polygon between the
    boundaries: a source polygon wider than the boundaries holds points the boundaries leave out."""
    import dataclasses

    from metrics_fixtures import Area

    m = road_map()
    e = m.lanes["E"]
    wide = np.array([[-60, -4.0], [400, -4.0], [400, LANE_W / 2], [-60, LANE_W / 2]])
    lanes = {"E": dataclasses.replace(e, polygon=wide), "W": m.lanes["W"]}
    area = Area("road", np.array([[-60, -4.0], [400, -4.0], [400, 1.5 * LANE_W], [-60, 1.5 * LANE_W]]))
    p = straight_path(10.0, y=-3.0)  # 1.2 m outside lane E's right boundary (y = -1.8), inside its polygon
    s = make_scenario("wide", p, map_data=MapData(lanes=lanes, drivable_areas=[area], name="test"))
    batch = collate([s], dtype=torch.float64)
    f = build_frame(make_history(batch, local(batch, 0, p)[None]), batch, MetricConfig())
    e_idx = batch.lane_ids[0].index("E")
    view = (f.map.lane_centerline[0, :, 0] - batch.lane_centerline[0, e_idx, 0]).abs().sum(-1).argmin()
    assert f.center_in_lane[0, :, view].all() and f.expert_in_lane[0, :, view].all()


def test_parity_expert_is_the_simulated_car_on_the_recorded_rear_axle():
    """In parity mode the expert path is the engine's placement of the simulated vehicle on the log (the car:
    its rear axle on the recorded rear axle); otherwise the recorded centre."""
    p = straight_path(10.0)
    s = make_scenario("placed", p)  # recorded rear axle 1.3 m behind the recorded centre, heading 0
    batch = collate([s], dtype=torch.float64)
    h = make_history(batch, local(batch, 0, p)[None], vehicle="car", size=(5.18, 2.3, 1.8), rear_to_center=1.461)
    recorded = local(batch, 0, p)
    parity = build_frame(h, batch, MetricConfig(nuplan_parity=True)).expert_center[0]
    plain = build_frame(h, batch, MetricConfig(nuplan_parity=False)).expert_center[0]
    torch.testing.assert_close(plain, recorded)
    torch.testing.assert_close(parity, recorded + torch.tensor([1.461 - 1.3, 0.0], dtype=torch.float64))
