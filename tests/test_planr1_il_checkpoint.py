"""The shipped stage-1 Plan-R1 model (``checkpoints/planr1-il-small.pt``, docs/planr1.md "What a stage-1 model must
beat"): on windows of the held-out scenes its greedy open-loop rollouts beat constant velocity.  Skipped while no
model that beats it is shipped (``tools/train_planr1_il_small.py`` copies one there only when it does)."""

from pathlib import Path

import pytest
from planr1_fixtures import one_thread  # noqa: F401

from nutruck.learning.planr1_il import evaluate, load_model, make_windows
from nutruck.scenario.io import DEFAULT_DATA, read_source

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "planr1-il-small.pt"
HELD_OUT = {"3bffdcff-c3a7-38b6-a0f2-64196d130958": ("av2-sensor", "av2/sensor/3bffdcff-c3a7-38b6-a0f2-64196d130958"),
            "scene-0553": ("scenarionet", "scenarionet_nuscenes/sd_nuscenes_v1.0-mini_scene-0553.pkl"),
            "scene-0796": ("scenarionet", "scenarionet_nuscenes/sd_nuscenes_v1.0-mini_scene-0796.pkl")}
"""``split_scenes(shipped + reassigned, 0.2)``'s held-out scenes and their files: the model never saw them."""


@pytest.mark.skipif(not CHECKPOINT.exists(), reason="no stage-1 model is shipped yet (docs/planr1.md)")
@pytest.mark.usefixtures("one_thread")
def test_shipped_stage1_model_beats_constant_velocity_on_held_out_windows():
    model, vocab, info = load_model(CHECKPOINT)
    assert sorted(info["val_scenes"]) == sorted(HELD_OUT)
    held = [read_source(kind, DEFAULT_DATA / path)[0] for kind, path in HELD_OUT.values()]
    assert sorted(s.metadata.scene_id or s.id for s in held) == sorted(HELD_OUT)
    w = make_windows(held, vocab, stride=40)  # every 4 s of the held-out scenes, their own egos
    assert len(w) >= 10
    ev = evaluate(model, w, vocab)
    assert ev["ade"] < ev["cv_ade"], ev  # all agents, on the same agents and intervals
