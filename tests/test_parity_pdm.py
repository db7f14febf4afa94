"""PDM-Closed parity with tuplan_garage: nuTruck's ``pdm-closed`` + ``lqr`` on the car beside tuplan_garage's
PDM-Closed in the real nuplan-devkit (two-stage controller: LQR tracker + kinematic bicycle, non-reactive tracks).

The devkit's run is stored in ``tests/data/parity/devkit_pdm_closed.json`` (made by ``tools/parity/devkit_side.py
LOGS DK.json --planner pdm_closed --controller two_stage --logs-named ...`` and ``pdm_side.py --write-compact``;
docs/parity.md, "PDM-Closed", has the commands): per log the ego at every sample, the chosen proposal and the
brake flag per step, the metric scores.  Here the same shipped nuScenes scenes are written as nuPlan logs with
nuTruck's writer, read back and driven by nuTruck's PDM-Closed (float64); the ego poses, the chosen proposals and
the scores are compared, and nuTruck's metrics of the devkit's own PDM ego trajectory must equal the devkit's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from nutruck.scenario.nuplan_writer import log_name_for, write_nuplan
from nutruck.scenario.scenarionet import read_scenarionet

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data" / "scenarionet_nuscenes"
DEVKIT = Path(__file__).resolve().parent / "data" / "parity" / "devkit_pdm_closed.json"
sys.path.insert(0, str(ROOT / "tools" / "parity"))
import nutruck_side  # noqa: E402
import pdm_side  # noqa: E402

TOL_SCORE = 1e-3
# measured 2026-12-17 (docs/parity.md, "PDM-Closed"), all eight nuScenes scenes: seven equal at every sample (within
# 0.4 mm) and every step (scene-0757 since the leading-agent row's stale fields are tuplan_garage's,
# proposals.Unroll._carried: before, it parted at step 50); scene-0061 within 3e-6 m at every sample, choosing alike
# up to step 98 (there proposals 5-9 tie: equal trajectories and scores, the argmax decided by rounding)
EQUAL = ("scenarionet_scene-0103", "scenarionet_scene-0553", "scenarionet_scene-0655", "scenarionet_scene-0757",
         "scenarionet_scene-0796", "scenarionet_scene-0916", "scenarionet_scene-1077")
CLOSE_SAMPLES = {**{n: 150 for n in EQUAL}, "scenarionet_scene-0061": 150}
SAME_CHOICES = {**{n: 150 for n in EQUAL}, "scenarionet_scene-0061": 98}
FIRST_SCORES = 1e-5  # the first step's 15 scores (stored to 1e-6)

pytestmark = pytest.mark.skipif(not DEVKIT.exists(), reason="no stored tuplan_garage run")


@pytest.fixture(scope="module")
def devkit():
    return json.loads(DEVKIT.read_text())


@pytest.fixture(scope="module")
def logs(devkit, tmp_path_factory):
    names = set(devkit["scenarios"])
    scenes = [s for s in (read_scenarionet(p)[0] for p in sorted(DATA.glob("*.pkl"))) if log_name_for(s) in names]
    assert len(scenes) == len(names)
    out = tmp_path_factory.mktemp("pdm_logs")
    write_nuplan(scenes, out, strict=True)
    return out


@pytest.fixture(scope="module")
def ours(logs):
    return pdm_side.evaluate(logs)


def test_the_devkits_pdm_trajectory_scores_the_same_in_nutruck(devkit, logs):
    got = nutruck_side.evaluate(logs, replay=devkit)
    for name, dk in devkit["scenarios"].items():
        bad = {k: (got[name][k], v) for k, v in dk["scores"].items() if abs(got[name][k] - v) > TOL_SCORE}
        assert not bad, f"{name}: (nuTruck, devkit) {bad}"


def test_ego_poses_and_choices_against_the_devkit(devkit, ours):
    rows = pdm_side.compare(ours, devkit)
    for name, n in CLOSE_SAMPLES.items():
        first = rows[name]["first_sample_over_0.05m"]
        assert first is None or first >= n, (name, rows[name])
        dk = devkit["scenarios"][name]
        same = SAME_CHOICES[name]
        assert [c[0] for c in ours[name]["choices"][:same]] == [c[0] for c in dk["choices"][:same]], name
        diff = np.abs(np.array(ours[name]["choices"][0][2]) - np.array(dk["first_scores"])).max()
        assert diff <= FIRST_SCORES, (name, diff)
    for name in EQUAL:
        assert rows[name]["max_position_diff_m"] < 1e-3 and rows[name]["choice_differs"] == 0, (name, rows[name])
        assert abs(rows[name]["score_nutruck"] - rows[name]["score_devkit"]) <= TOL_SCORE, name


def test_the_comparison_is_not_vacuous(devkit, ours):
    for name, dk in devkit["scenarios"].items():
        b = np.array(dk["ego"]["rear_axle"])
        assert np.linalg.norm(b[-1, :2] - b[0, :2]) > 5.0, name  # the devkit's ego moved
        assert len(dk["choices"]) >= 140
    for name in CLOSE_SAMPLES:  # and nuTruck's
        a = np.array(ours[name]["rear_axle"])
        assert np.linalg.norm(a[-1, :2] - a[0, :2]) > 5.0, name


REACTIVE = Path(__file__).resolve().parent / "data" / "parity" / "devkit_pdm_closed_reactive.json"


@pytest.mark.skipif(not REACTIVE.exists(), reason="no stored tuplan_garage reactive run")
def test_reactive_scenes_without_agents_in_the_way_or_with_agents_alike(tmp_path):
    """The reactive challenge (the devkit's IDMAgents, nuTruck's IDM agents): scene-0655, where no agent meets the
    proposals, agrees at every sample and step; scene-1077, whose agents start and drive alike since nuTruck's take
    the target velocity where the map has no limit and the map's lane polygons, chooses alike at every step (before:
    6 steps apart from step 144, scores 0.934 / 0.895); on the other scenes the agents differ (docs/parity.md)."""
    run = json.loads(REACTIVE.read_text())
    names = ("scenarionet_scene-0655", "scenarionet_scene-1077")
    scenes = [s for s in (read_scenarionet(p)[0] for p in sorted(DATA.glob("*.pkl"))) if log_name_for(s) in names]
    write_nuplan(scenes, tmp_path, strict=True)
    ours = pdm_side.evaluate(tmp_path, challenge="reactive")
    rows = pdm_side.compare(ours, {"scenarios": {n: run["scenarios"][n] for n in names}})
    for name, within in zip(names, (1e-3, 0.2)):
        row = rows[name]
        assert row["samples"] == 150 and row["max_position_diff_m"] < within and row["choice_differs"] == 0, (name, row)
        assert abs(row["score_nutruck"] - row["score_devkit"]) <= TOL_SCORE, (name, row)
