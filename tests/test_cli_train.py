"""`nutruck train carl`, `nutruck train-curves` and `nutruck benchmark --planner carl` wired end to end on a tiny run."""

from __future__ import annotations

import csv

from typer.testing import CliRunner

from nutruck.cli import app


def test_train_a_policy_plot_its_curve_and_benchmark_it(tmp_path):
    run = CliRunner()
    out = tmp_path / "carl"
    r = run.invoke(app, ["train", "carl", "--pattern", "a2-rwl", "--steps", "4096", "--num-envs", "16", "--hidden", "16",
                         "--reassign-ego", "0", "--eval-interval", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for name in ("policy.pt", "train.csv", "evals.csv", "train.json", "checkpoints/latest.pt"):
        assert (out / name).is_file(), name
    evals = list(csv.DictReader(open(out / "evals.csv")))
    assert evals and {"epar", "nrs", "cls_safe"} <= set(evals[0]) and float(evals[-1]["failed"]) == 0.0
    r = run.invoke(app, ["train-curves", str(out), "--out", str(tmp_path / "curves.png")])
    assert r.exit_code == 0 and (tmp_path / "curves.png").stat().st_size > 1000, r.output
    r = run.invoke(app, ["benchmark", "--planner", "carl", "--checkpoint", str(out / "policy.pt"), "--challenge", "static",
                         "--scenarios", "scenarionet:scene-0061", "--no-filter", "--out", str(tmp_path / "bench")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "bench" / "results.parquet").is_file()


def test_bad_training_options_are_refused(tmp_path):
    run = CliRunner()
    for args, message in ((["--pattern", "a3"], "unknown pattern"), (["--obs", "lidar"], "unknown observation"),
                          (["--challenge", "interactive"], "static, nonreactive or reactive")):
        r = run.invoke(app, ["train", "carl", *args, "--out", str(tmp_path / "x")])
        assert r.exit_code != 0 and message in r.output, r.output
    r = run.invoke(app, ["benchmark", "--planner", "carl", "--challenge", "static", "--out", str(tmp_path / "b")])
    assert r.exit_code != 0 and "checkpoint" in r.output, r.output


def test_train_in_the_reactive_challenge(tmp_path):
    out = tmp_path / "reactive"
    r = CliRunner().invoke(app, ["train", "carl", "--challenge", "reactive", "--steps", "4096", "--num-envs", "16", "--hidden", "16",
                                 "--reassign-ego", "0", "--eval-interval", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(open(out / "train.csv")))
    assert rows and int(rows[-1]["global_step"]) == 4096  # 256 steps of each of the 16 slots, with restarts
    assert (out / "policy.pt").is_file()
