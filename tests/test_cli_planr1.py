"""`nutruck train planr1 --stage il|rl`, `nutruck train planr1-vocab` and `nutruck benchmark --planner planr1` wired end
to end on a tiny run (one scene, a small network)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from typer.testing import CliRunner

from nutruck.cli import app
from nutruck.planning.planr1.tokens import MotionVocabulary

SCENE = str(Path(__file__).resolve().parents[1] / "data" / "scenarionet_nuscenes" / "sd_nuscenes_v1.0-mini_scene-0061.pkl")


def test_vocabulary_imitation_rl_and_benchmark(tmp_path):
    run = CliRunner()
    vocab = tmp_path / "tokens.pt"
    r = run.invoke(app, ["train", "planr1-vocab", "--size", "64", "--data", SCENE, "--reassign-ego", "0", "--out", str(vocab)])
    assert r.exit_code == 0, r.output
    v = MotionVocabulary.load(vocab)
    assert v.table.shape == (3, 64, 3) and torch.isfinite(v.table).all()

    il = tmp_path / "il"
    r = run.invoke(app, ["train", "planr1", "--stage", "il", "--vocab", str(vocab), "--data", SCENE, "--reassign-ego", "2",
                         "--epochs", "1", "--batch-size", "8", "--hidden", "16", "--layers", "1", "--heads", "2", "--out", str(il)])
    assert r.exit_code == 0, r.output
    assert (il / "model.pt").is_file() and (il / "latest.pt").is_file()
    assert json.loads((il / "train.json").read_text())["train_windows"] > 0

    rl = tmp_path / "rl"
    r = run.invoke(app, ["train", "planr1", "--stage", "rl", "--model", str(il / "model.pt"), "--vocab", str(vocab), "--data", SCENE,
                         "--reassign-ego", "0", "--updates", "1", "--scenes-per-update", "1", "--controller", "pure-pursuit", "--challenge", "static",
                         "--out", str(rl)])
    assert r.exit_code == 0, r.output
    assert (rl / "last.pt").is_file() and (rl / "log.jsonl").read_text().strip()
    sp = tmp_path / "rl-self-play"  # the original's token rollout instead of the closed loop
    r = run.invoke(app, ["train", "planr1", "--stage", "rl", "--model", str(il / "model.pt"), "--vocab", str(vocab), "--data", SCENE,
                         "--reassign-ego", "0", "--updates", "1", "--scenes-per-update", "1", "--rollout", "self-play", "--out", str(sp)])
    assert r.exit_code == 0, r.output
    assert json.loads((sp / "log.jsonl").read_text().splitlines()[0])["reward"] >= 0

    r = run.invoke(app, ["benchmark", "--planner", "planr1", "--checkpoint", str(rl / "last.pt"), "--controller", "pure-pursuit",
                         "--challenge", "static", "--scenarios", "scenarionet:scene-0061", "--no-filter",
                         "--out", str(tmp_path / "bench")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "bench" / "results.parquet").is_file()


def test_bad_planr1_options_are_refused(tmp_path):
    run = CliRunner()
    r = run.invoke(app, ["train", "planr1", "--stage", "xx", "--out", str(tmp_path / "a")])
    assert r.exit_code != 0 and "choose il or rl" in r.output, r.output
    r = run.invoke(app, ["train", "planr1", "--stage", "rl", "--out", str(tmp_path / "b")])
    assert r.exit_code != 0 and "--model" in r.output, r.output
    r = run.invoke(app, ["train", "planr1", "--stage", "rl", "--model", "m.pt", "--rollout", "tokens", "--out", str(tmp_path / "d")])
    assert r.exit_code != 0 and "rollout" in r.output, r.output
    r = run.invoke(app, ["benchmark", "--planner", "planr1", "--challenge", "static", "--out", str(tmp_path / "c")])
    assert r.exit_code != 0 and "checkpoint" in r.output, r.output
