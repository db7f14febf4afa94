"""Parity with the nuplan-devkit: the car ego played back from the log scores what the devkit scores.

The shipped nuScenes scenes (all eight hold nuPlan's 2 s of history plus a 15 s window) are written as nuPlan
logs with nuTruck's writer, read back with nuTruck's reader, run with the expert planner, the log-playback
controller and the car (non-reactive agents), and evaluated in nuPlan parity mode.  Every metric and the
scenario score must equal the devkit's to within 1e-3.

The DEVKIT numbers were produced by the real nuplan-devkit (commit e9241677997dd86bfc0bcd44817ab04fe631405b, run
beside the project, never a dependency of it) on the same logs: its NuPlanScenarioBuilder, its Simulation loop
with LogFuturePlanner + LogPlaybackController + TracksObservation, the closed-loop metrics built from its own
YAML configs and its closed_loop_nonreactive_agents_weighted_average aggregator.  docs/parity.md says exactly
how, with the commands, the adaptations and the full comparison table.
"""

from __future__ import annotations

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
from nutruck.sim.engine import simulate

DATA = Path(__file__).resolve().parent.parent / "data" / "scenarionet_nuscenes"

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
COMFORT = ("ego_lon_acceleration", "ego_lat_acceleration", "ego_jerk", "ego_lon_jerk", "ego_yaw_rate", "ego_yaw_acceleration")
TOL = 1e-3


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    """``{offset: {scene: {metric: value}}}`` of nuTruck on the nuPlan logs it wrote and read back (offset 0:
    plain log playback; the others: the played-back ego shifted sideways by that many metres)."""
    scenes = [read_scenarionet(p)[0] for p in sorted(DATA.glob("*.pkl"))]
    assert len(scenes) == len(DEVKIT)
    out = tmp_path_factory.mktemp("nuplan_logs")
    write_nuplan(scenes, out, strict=True)  # strict: every scene has the full 2 s + 15 s
    back = []
    for s in scenes:
        got = read_nuplan(out / f"{log_name_for(s)}.db")
        assert len(got) == 1
        back.append(got[0])
    # one batch: the log-playback scenes, then a copy per shifted variant (the metrics loop over time, not scenes)
    offsets = (0.0, *DEVKIT_SHIFTED)
    batch = collate(back * len(offsets), dtype=torch.float64)
    history = simulate(batch, ExpertPlanner(), LogPlaybackController(), challenge="nonreactive", vehicle="car")
    shift = torch.tensor(offsets, dtype=torch.float64).repeat_interleave(len(back))[:, None, None]
    normal = torch.stack([-history.ego_heading.sin(), history.ego_heading.cos()], -1)
    m = compute_metrics(replace(history, ego_xy=history.ego_xy + shift * normal), batch, MetricConfig(nuplan_parity=True))
    names = [log_name_for(s).removeprefix("scenarionet_") for s in scenes]  # the log names, e.g. scene-0061
    keys = COLUMNS + COMFORT + ("min_time_to_collision",)
    return {off: {name: {k: float(m[k][j * len(back) + i]) for k in keys} for i, name in enumerate(names)}
            for j, off in enumerate(offsets)}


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

