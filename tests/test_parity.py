"""Parity with the nuplan-devkit: nuTruck's metrics score what the devkit scores.

The shipped nuScenes scenes (all eight hold nuPlan's 2 s of history plus a 15 s window) are written as nuPlan
logs with nuTruck's writer, read back with nuTruck's reader, run with the expert planner, the log-playback
controller and the car (non-reactive agents), and evaluated in nuPlan parity mode.  Every metric and the
scenario score must equal the devkit's to within 1e-3.

The DEVKIT numbers were produced by the real nuplan-devkit (commit e9241677997dd86bfc0bcd44817ab04fe631405b, run
beside the project, never a dependency of it, with no runtime patch) on the same logs: its NuPlanScenarioBuilder,
its Simulation loop with LogFuturePlanner + LogPlaybackController + TracksObservation, the closed-loop metrics
built from its own YAML configs and its closed_loop_nonreactive_agents_weighted_average aggregator.
``tools/parity/run_all.py`` reproduces them (docs/parity.md has the commands and the full tables).

The shipped scenes carry no speed limits (every limit is a default, which nuPlan does not check), so
``speed_limit_compliance`` is 1 there.  A second set of the same scenes is given real limits (``with_speed_limits``:
20, 9, 6 and 3 m/s in turn over the lanes and connectors of each map), written and read back the same way, and
checked against the devkit's numbers on those logs (``DEVKIT_SPEED``).

The devkit's own closed-loop ego trajectories (its two-stage controller tracking the expert or its IDM planner,
and an ego driving three times as far as the expert on a straight road) are stored in ``tests/data/parity/``;
nuTruck's metrics of those trajectories must equal the devkit's scores.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from nutruck.control.log_playback import LogPlaybackController
from nutruck.metrics import METRICS, MetricConfig, compute_metrics
from nutruck.planning.expert import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.nuplan import read_nuplan
from nutruck.scenario.nuplan_writer import log_name_for, write_nuplan
from nutruck.scenario.scenarionet import read_scenarionet
from nutruck.scenario.schema import Scenario
from nutruck.sim.engine import simulate

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data" / "scenarionet_nuscenes"
DEVKIT_RUNS = Path(__file__).resolve().parent / "data" / "parity"
sys.path.insert(0, str(ROOT / "tools" / "parity"))

import nutruck_side  # noqa: E402  (tools/parity: nuTruck's side of the parity runs)
from scenes import SPEED_LIMITS, straight_road, with_ego_future, with_speed_limits  # noqa: E402

COLUMNS = METRICS + ("score",)
# devkit e9241677, closed_loop_nonreactive_agents_weighted_average, planner log_future_planner with the
# LogPlaybackController; one row per scene, in the order of COLUMNS:
# no_ego_at_fault_collisions, drivable_area_compliance, driving_direction_compliance, ego_is_making_progress,
# ego_progress_along_expert_route, time_to_collision_within_bound, speed_limit_compliance, ego_is_comfortable, score
DEVKIT = {
    "scene-0061": (1.0, 1.0, 1.0, 1.0, 0.9967236, 0.0, 1.0, 1.0, 0.6864761),
    "scene-0103": (1.0, 1.0, 1.0, 1.0, 0.9903888, 1.0, 1.0, 1.0, 0.9969965),
    "scene-0553": (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    "scene-0655": (1.0, 1.0, 1.0, 1.0, 0.9926787, 1.0, 1.0, 0.0, 0.8727121),
    "scene-0757": (1.0, 1.0, 1.0, 1.0, 0.9999999, 1.0, 1.0, 1.0, 1.0),
    "scene-0796": (1.0, 1.0, 1.0, 1.0, 0.9932519, 1.0, 1.0, 0.0, 0.8728912),
    "scene-0916": (1.0, 1.0, 1.0, 1.0, 0.9937181, 1.0, 1.0, 1.0, 0.9980369),
    "scene-1077": (1.0, 1.0, 1.0, 1.0, 0.992423, 1.0, 1.0, 0.0, 0.8726322),
}
# devkit statistics behind the scores (same run): min time to collision (s) where it is finite, and the
# comfort sub-checks (abs_<name>_within_bounds) that fail; every other sub-check passes
DEVKIT_MIN_TTC = {"scene-0061": 0.8, "scene-0916": 1.4}
DEVKIT_COMFORT_FAILS = {
    "scene-0655": {"ego_lon_acceleration"},
    "scene-0796": {"ego_lon_acceleration"},
    "scene-1077": {"ego_lon_acceleration", "ego_jerk", "ego_lon_jerk"},
}
# Stress variants (same devkit run, devkit_side.py with LATERAL_OFFSET_M): the played-back ego of every history
# sample shifted sideways (left positive; heading, velocities and accelerations unchanged), on both sides, so that
# collisions (0 and 0.5), drivable area, driving direction, making progress and TTC are exercised away from 1.
DEVKIT_SHIFTED = {
    -1.5: {
        "scene-0061": (0.0, 0.0, 1.0, 1.0, 0.9959284, 0.0, 1.0, 1.0, 0.0),
        "scene-0103": (1.0, 1.0, 1.0, 1.0, 0.9902531, 1.0, 1.0, 1.0, 0.9969541),
        "scene-0553": (1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0),
        "scene-0655": (1.0, 1.0, 1.0, 1.0, 0.9925695, 1.0, 1.0, 0.0, 0.872678),
        "scene-0757": (0.5, 1.0, 1.0, 1.0, 0.8009994, 0.0, 1.0, 1.0, 0.3126562),
        "scene-0796": (1.0, 1.0, 1.0, 1.0, 0.9932469, 1.0, 1.0, 0.0, 0.8728896),
        "scene-0916": (0.0, 0.0, 1.0, 1.0, 0.9899332, 0.0, 1.0, 1.0, 0.0),
        "scene-1077": (1.0, 1.0, 1.0, 1.0, 0.9928648, 1.0, 1.0, 0.0, 0.8727702),
    },
    3.5: {
        "scene-0061": (0.0, 0.0, 1.0, 1.0, 0.2744722, 0.0, 1.0, 1.0, 0.0),
        "scene-0103": (0.0, 1.0, 0.0, 0.0, 0.0244722, 0.0, 1.0, 1.0, 0.0),
        "scene-0553": (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
        "scene-0655": (0.0, 1.0, 0.0, 0.0, 0.0163233, 0.0, 1.0, 0.0, 0.0),
        "scene-0757": (1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0),
        "scene-0796": (1.0, 0.0, 1.0, 0.0, 0.0111022, 1.0, 1.0, 0.0, 0.0),
        "scene-0916": (0.0, 0.0, 1.0, 1.0, 0.948005, 0.0, 1.0, 1.0, 0.0),
        "scene-1077": (0.5, 0.0, 1.0, 1.0, 0.9801636, 0.0, 1.0, 0.0, 0.0),
    },
}
# The speed-limited variant (docs/parity.md, "Real speed limits"): the i-th lane or connector of each map, in the
# map's own order, carries SPEED_LIMITS[i % 4] m/s as a real (non-default) limit (tools/parity/scenes.py,
# with_speed_limits; write_logs.py speed wrote the devkit's logs).  Devkit numbers on those logs, plain log
# playback and shifted -1.5 m.
DEVKIT_SPEED = {
    0.0: {
        "scene-0061": (1.0, 1.0, 1.0, 1.0, 0.9967236, 0.0, 0.878894, 1.0, 0.6561996),
        "scene-0103": (1.0, 1.0, 1.0, 1.0, 0.9903888, 1.0, 0.5604649, 1.0, 0.8871127),
        "scene-0553": (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
        "scene-0655": (1.0, 1.0, 1.0, 1.0, 0.9926787, 1.0, 0.8407519, 0.0, 0.8329001),
        "scene-0757": (1.0, 1.0, 1.0, 1.0, 0.9999999, 1.0, 0.9945871, 1.0, 0.9986468),
        "scene-0796": (1.0, 1.0, 1.0, 1.0, 0.9932519, 1.0, 0.0, 0.0, 0.6228912),
        "scene-0916": (1.0, 1.0, 1.0, 1.0, 0.9937181, 1.0, 0.3234945, 1.0, 0.8289105),
        "scene-1077": (1.0, 1.0, 1.0, 1.0, 0.992423, 1.0, 0.0, 0.0, 0.6226322),
    },
    -1.5: {
        "scene-0061": (0.0, 0.0, 1.0, 1.0, 0.9959284, 0.0, 0.7344332, 1.0, 0.0),
        "scene-0103": (1.0, 1.0, 1.0, 1.0, 0.9902531, 1.0, 0.5511325, 1.0, 0.8847372),
        "scene-0553": (1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0),
        "scene-0655": (1.0, 1.0, 1.0, 1.0, 0.9925695, 1.0, 0.8407519, 0.0, 0.8328659),
        "scene-0757": (0.5, 1.0, 1.0, 1.0, 0.8009994, 0.0, 0.93067, 1.0, 0.3039899),
        "scene-0796": (1.0, 1.0, 1.0, 1.0, 0.9932469, 1.0, 0.0, 0.0, 0.6228896),
        "scene-0916": (0.0, 0.0, 1.0, 1.0, 0.9899332, 0.0, 0.3234945, 1.0, 0.0),
        "scene-1077": (1.0, 1.0, 1.0, 1.0, 0.9928648, 1.0, 0.0, 0.0, 0.6227702),
    },
}
COMFORT = ("ego_lon_acceleration", "ego_lat_acceleration", "ego_jerk", "ego_lon_jerk", "ego_yaw_rate", "ego_yaw_acceleration")
TOL = 1e-3


def evaluate(scenes: list[Scenario], out: Path, offsets: tuple[float, ...]) -> dict:
    """``{offset: {scene: {metric: value}}}`` of nuTruck on the nuPlan logs it wrote of ``scenes`` and read back
    (offset 0: plain log playback; the others: the played-back ego shifted sideways by that many metres)."""
    write_nuplan(scenes, out, strict=True)  # strict: every scene has the full 2 s + 15 s
    back = []
    for s in scenes:
        got = read_nuplan(out / f"{log_name_for(s)}.db")
        assert len(got) == 1
        back.append(got[0])
    # one batch: a copy of the scenes per variant (the metrics loop over time, not scenes)
    batch = collate(back * len(offsets), dtype=torch.float64)
    history = simulate(batch, ExpertPlanner(), LogPlaybackController(), challenge="nonreactive", vehicle="car")
    shift = torch.tensor(offsets, dtype=torch.float64).repeat_interleave(len(back))[:, None, None]
    normal = torch.stack([-history.ego_heading.sin(), history.ego_heading.cos()], -1)
    m = compute_metrics(replace(history, ego_xy=history.ego_xy + shift * normal), batch, MetricConfig(nuplan_parity=True))
    names = [log_name_for(s).removeprefix("scenarionet_") for s in scenes]  # the log names, e.g. scene-0061
    keys = COLUMNS + COMFORT + ("min_time_to_collision",)
    return {off: {name: {k: float(m[k][j * len(back) + i]) for k in keys} for i, name in enumerate(names)}
            for j, off in enumerate(offsets)}


@pytest.fixture(scope="module")
def scenes():
    got = [read_scenarionet(p)[0] for p in sorted(DATA.glob("*.pkl"))]
    assert len(got) == len(DEVKIT)
    return got


@pytest.fixture(scope="module")
def parity(scenes, tmp_path_factory):
    """nuTruck on the shipped scenes (default speed limits): log playback and the shifted variants."""
    return evaluate(scenes, tmp_path_factory.mktemp("nuplan_logs"), (0.0, *DEVKIT_SHIFTED))


@pytest.fixture(scope="module")
def parity_speed(scenes, tmp_path_factory):
    """nuTruck on the speed-limited scenes: log playback and the -1.5 m shift."""
    return evaluate([with_speed_limits(s) for s in scenes], tmp_path_factory.mktemp("nuplan_logs_speed"), tuple(DEVKIT_SPEED))


@pytest.mark.parametrize("scene", sorted(DEVKIT))
def test_metrics_and_score_equal_the_devkit(parity, scene):
    ours = parity[0.0][scene]
    bad = {c: (ours[c], want) for c, want in zip(COLUMNS, DEVKIT[scene]) if abs(ours[c] - want) > TOL}
    assert not bad, f"{scene}: (nuTruck, devkit) differ by more than {TOL}: {bad}"


@pytest.mark.parametrize("scene", sorted(DEVKIT))
def test_ttc_and_comfort_checks_equal_the_devkit(parity, scene):
    ours = parity[0.0][scene]
    want_ttc = DEVKIT_MIN_TTC.get(scene, float("inf"))
    assert ours["min_time_to_collision"] == pytest.approx(want_ttc, abs=1e-6)
    fails = {c for c in COMFORT if ours[c] < 0.5}
    assert fails == DEVKIT_COMFORT_FAILS.get(scene, set())


def test_the_comparison_is_not_vacuous(parity):
    """The scenes exercise the weighted metrics away from 1: a TTC violation, comfort failures, EPAR < 1."""
    played = parity[0.0].values()
    assert min(v["time_to_collision_within_bound"] for v in played) == 0.0
    assert sum(v["ego_is_comfortable"] == 0.0 for v in played) == 3
    assert min(v["ego_progress_along_expert_route"] for v in played) < 0.995
    shifted = [v for off in DEVKIT_SHIFTED for v in parity[off].values()]
    for metric, values in (("no_ego_at_fault_collisions", {0.0, 0.5, 1.0}), ("driving_direction_compliance", {0.0, 1.0}),
                           ("drivable_area_compliance", {0.0, 1.0}), ("ego_is_making_progress", {0.0, 1.0})):
        assert {v[metric] for v in shifted} == values, metric


@pytest.mark.parametrize("offset, scene", [(o, s) for o in DEVKIT_SHIFTED for s in sorted(DEVKIT_SHIFTED[o])])
def test_shifted_ego_equals_the_devkit(parity, offset, scene):
    ours = parity[offset][scene]
    bad = {c: (ours[c], want) for c, want in zip(COLUMNS, DEVKIT_SHIFTED[offset][scene]) if abs(ours[c] - want) > TOL}
    assert not bad, f"{scene} shifted {offset} m: (nuTruck, devkit) differ by more than {TOL}: {bad}"


def test_speed_limits_are_written_as_real_limits(scenes, tmp_path):
    """The writer stores the limits as real ones (a default limit would be read back as a default, i.e. unchecked)."""
    s = with_speed_limits(scenes[0])
    write_nuplan([s], tmp_path, strict=True)
    back = read_nuplan(tmp_path / f"{log_name_for(s)}.db")[0]
    assert not any(lane.speed_limit_is_default for lane in back.map.lanes.values())
    assert {lane.speed_limit for lane in back.map.lanes.values()} == set(SPEED_LIMITS)
    assert {k: v.speed_limit for k, v in back.map.lanes.items()} == {k: v.speed_limit for k, v in s.map.lanes.items()}


@pytest.mark.parametrize("offset, scene", [(o, s) for o in DEVKIT_SPEED for s in sorted(DEVKIT_SPEED[o])])
def test_speed_limited_scenes_equal_the_devkit(parity_speed, offset, scene):
    ours = parity_speed[offset][scene]
    bad = {c: (ours[c], want) for c, want in zip(COLUMNS, DEVKIT_SPEED[offset][scene]) if abs(ours[c] - want) > TOL}
    assert not bad, f"{scene} with speed limits, shifted {offset} m: (nuTruck, devkit) differ by more than {TOL}: {bad}"


def test_the_speed_limit_comparison_is_not_vacuous(parity_speed):
    """Every moving scene overspeeds somewhere (scene-0553 stands still), by varied amounts: scores of 0, of
    strictly between 0 and 1, and ones that the shift changes (the shifted ego is on other lanes)."""
    for off, devkit in DEVKIT_SPEED.items():
        values = [parity_speed[off][s]["speed_limit_compliance"] for s in sorted(devkit)]
        assert sum(v < 1.0 for v in values) == 7, off
        assert sum(0.0 < v < 0.99 for v in values) >= 4 and 0.0 in values, off
    plain, shifted = parity_speed[0.0], parity_speed[-1.5]
    moved = [s for s in sorted(plain) if abs(plain[s]["speed_limit_compliance"] - shifted[s]["speed_limit_compliance"]) > TOL]
    assert moved == ["scene-0061", "scene-0103", "scene-0757"]


# ------------------------------------------------------------------------ the devkit's own ego trajectories
# tests/data/parity/: devkit runs whose ego nuTruck scores (nutruck_side.py --replay; README there)


def replay(scenes: list, out: Path, run: str) -> tuple[dict, dict]:
    """(devkit, nuTruck) per log name: the devkit's scores and statistics of the run ``run``, and nuTruck's metrics
    of the devkit's ego of that run on the logs nuTruck writes of ``scenes`` and reads back."""
    devkit = json.loads((DEVKIT_RUNS / run).read_text())
    write_nuplan(scenes, out, strict=True)
    return devkit["scenarios"], nutruck_side.evaluate(out, replay=devkit)


def assert_equal_to_the_devkit(devkit: dict, ours: dict) -> None:
    assert set(devkit) == set(ours)
    for name, dk in devkit.items():
        want = {**dk["scores"], **dk["statistics"]}
        bad = {c: (ours[name][c], want[c]) for c in COLUMNS if abs(ours[name][c] - want[c]) > TOL}
        assert not bad, f"{name}: (nuTruck, devkit) differ by more than {TOL}: {bad}"
        assert {c: ours[name][c] for c in COMFORT} == {c: want[c] for c in COMFORT}, name
        ttc = want["min_time_to_collision"]
        assert ours[name]["min_time_to_collision"] == pytest.approx(float("inf") if ttc is None else ttc, abs=1e-6), name
        assert ours[name]["at_fault_collisions"] == want["at_fault_collisions"], name
        assert ours[name]["ego_progress"] == pytest.approx(want["ego_progress"], abs=1e-3), name


@pytest.mark.parametrize("run", ["devkit_log_future_two_stage.json", "devkit_idm_two_stage.json"])
def test_the_devkits_closed_loop_scores_the_same_in_nutruck(scenes, tmp_path, run):
    """The devkit's default car closed loop (two-stage controller: LQR tracker + kinematic bicycle) tracking the
    expert (LogFuturePlanner) or driving its IDM planner: nuTruck's metrics of those ego trajectories equal the
    devkit's, metric by metric, with every comfort sub-check, min TTC, at-fault collisions and progress."""
    devkit, ours = replay(scenes, tmp_path, run)
    assert_equal_to_the_devkit(devkit, ours)
    scores = [v["scores"] for v in devkit.values()]
    assert min(v["score"] for v in scores) < 0.9 and min(v["ego_progress_along_expert_route"] for v in scores) < 0.99


def test_an_ego_far_ahead_of_the_expert_stays_on_the_road_as_in_the_devkit(tmp_path):
    """The straight road of tools/parity/scenes.py: the devkit's ego drives the expert's path three times as far
    (225 m against 75 m, 150 m past the map around the expert's path); the devkit keeps it on the drivable area,
    and so does nuTruck (the map reaches as far as the ego can drive, batch.crop_map)."""
    road = straight_road()
    devkit, ours = replay([road], tmp_path, "devkit_straight_faster3.json")
    assert_equal_to_the_devkit(devkit, ours)
    (dk,) = devkit.values()
    # the expert ends at x = 85 m, the map around its path at 185 m; the ego's rear axle ends past 230 m
    assert dk["scores"]["drivable_area_compliance"] == 1.0 and dk["ego"]["rear_axle"][-1][0] > 230.0


@pytest.mark.parametrize("run, padded, heading_tol", [("devkit_lqr_ego_future.json", True, 1e-5),
                                                      ("devkit_log_future_two_stage.json", False, 1e-3)])
def test_nutrucks_lqr_closed_loop_drives_where_the_devkits_does(scenes, tmp_path, run, padded, heading_tol):
    """nuTruck's own car closed loop, the ``log-future`` planner + nuPlan's LQR tracker and kinematic bicycle
    (``nutruck.control.lqr``), on the same logs as the devkit's LogFuturePlanner + TwoStageController: the rear
    axle within 1 mm at every sample the devkit records, the scores within 1e-5.  On logs whose ego record runs
    on 8.5 s past their end (``scenes.with_ego_future``, the devkit's planner never runs out of future) the
    heading within 1e-5 rad; on the plain logs within 1e-3 rad (the last second, where the two trajectories' ends
    differ: docs/parity.md)."""
    import numpy as np

    devkit = json.loads((DEVKIT_RUNS / run).read_text())
    assert devkit["meta"]["planner"] == "log_future" and devkit["meta"]["controller"] == "two_stage"
    write_nuplan([with_ego_future(s) for s in scenes] if padded else scenes, tmp_path, strict=True)
    ours = nutruck_side.evaluate(tmp_path, closed_loop="log-future:lqr")
    assert set(ours) == set(devkit["scenarios"])
    moved = []
    for name, dk in devkit["scenarios"].items():
        a, b = np.array(dk["ego"]["rear_axle"]), np.array(ours[name]["ego"]["rear_axle"])
        assert len(a) == 150 and len(b) == 151, name
        d = np.linalg.norm(a[:, :2] - b[:150, :2], axis=1)
        assert d.max() < 1e-3, f"{name}: {d.max():.2e} m at sample {d.argmax()}"
        assert np.abs((a[:, 2] - b[:150, 2] + np.pi) % (2 * np.pi) - np.pi).max() < heading_tol, name
        for c in COLUMNS:
            assert ours[name][c] == pytest.approx(dk["scores"][c], abs=1e-5), (name, c)
        moved.append(np.linalg.norm(a[-1, :2] - a[0, :2]))
    assert sorted(moved)[1] > 15.0  # every car but scene-0553's (its expert stands) drives: not a comparison of standing cars
