"""The benchmark runner, its commands and the rollout renderer, on short hand-made scenes.

The scenes: a straight 4 m lane, the recorded car at 10 m/s for a 3 s window, one vehicle 40 m ahead at the
same speed.  "pinch" adds a stopped car beside the lane that the recorded car passes but the truck's wider
footprint hits: the feasibility filter must drop it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from nutruck.benchmark import kept_list
from nutruck.benchmark.kept_list import feasibility_entries, read_kept_list, write_kept_list
from nutruck.benchmark.runner import RunConfigError, load_rollout, run_benchmark, safe_id
from nutruck.datatypes import CHALLENGES
from nutruck.datatypes.interfaces import MIN_HORIZON, TrajectoryPlanner
from nutruck.planning import PLANNERS
from nutruck.report.tables import summary_table, write_summary
from nutruck.scenario.io import DEFAULT_DATA
from nutruck.scenario.schema import (
    DT,
    Area,
    EgoTrack,
    Lane,
    MapData,
    Metadata,
    Route,
    Scenario,
    Tracks,
    TrafficLights,
    validate,
)

CONTROLLER = "pure-pursuit"


def make_scene(sid: str, pinch: bool = False, steps: int = 30, speed: float = 10.0) -> Scenario:
    T = steps + 6
    start = 3
    t = np.arange(T) * DT
    x = speed * (t - start * DT)
    y = np.zeros(T)
    cl = np.stack([np.linspace(-100.0, 400.0, 101), np.zeros(101)], 1)
    left, right = cl + [0.0, 2.0], cl - [0.0, 2.0]
    poly = np.concatenate([left, right[::-1]])
    lane = Lane("L0", cl, left, right, poly, 15.0, False, roadblock_id="R0")
    area = np.array([[-100.0, -6.0], [400.0, -6.0], [400.0, 6.0], [-100.0, 6.0]])
    mp = MapData({"L0": lane}, drivable_areas=[Area("D0", area)], crosswalks=[Area("C0", np.array([[60, -2], [64, -2], [64, 2], [60, 2.0]]))])
    xs, ys, vx = [x + 40.0], [y], [np.full(T, speed)]
    if pinch:  # a parked car whose near edge is 1.1 m from the lane centre: 0.1 m clear of the car, not of the truck
        xs.append(np.full(T, 15.0))
        ys.append(np.full(T, 2.0))
        vx.append(np.zeros(T))
    k = len(xs)
    tracks = Tracks(
        [f"a{i}" for i in range(k)], np.zeros(k, np.int8), ["car"] * k, np.stack(xs), np.stack(ys), np.zeros((k, T)),
        np.stack(vx), np.zeros((k, T)), 4.5 * np.ones((k, T)), 1.8 * np.ones((k, T)), 1.6 * np.ones((k, T)), np.ones((k, T), bool),
    )
    ego = EgoTrack(x, y, np.zeros(T), np.full(T, speed), np.zeros(T), np.ones(T, bool), 4.8, 2.0, 1.6, 1.4)
    s = Scenario(sid, mp, tracks, ego, TrafficLights.empty(T), Route(["L0"], ["R0"], False), np.array([x[-1], 0.0, 0.0]),
                 0, start, steps, Metadata("handmade", sid))
    return validate(s)


class _Delegating(TrajectoryPlanner):
    """The expert planner, with a hook that sees every batch it is reset for."""

    def __init__(self, hook=None, nan_for=None, raise_for=None, at_step: int = 5):
        self.inner = PLANNERS["expert"]() if callable(PLANNERS["expert"]) else PLANNERS["expert"]
        self.horizon = getattr(self.inner, "horizon", MIN_HORIZON)
        self.hook, self.nan_for, self.raise_for, self.at_step = hook, nan_for, raise_for, at_step

    def reset(self, batch):
        self.ids = list(batch.ids)
        if self.hook:
            self.hook(self.ids)
        self.inner.reset(batch)

    def plan(self, obs):
        p = self.inner.plan(obs)
        if self.raise_for in self.ids and obs.step == self.at_step:
            raise RuntimeError(f"planner exploded on {self.raise_for}")
        if self.nan_for in self.ids and obs.step == self.at_step:
            p = p.clone()
            p[self.ids.index(self.nan_for)] = float("nan")
        return p


def _register(monkeypatch, name, **kw):
    monkeypatch.setitem(PLANNERS, name, lambda: _Delegating(**kw))


@pytest.fixture
def scenes():
    return [make_scene(f"road/{i}") for i in range(5)]


def test_safe_ids_are_files_and_distinct():
    assert safe_id("plain-id_1.x") == "plain-id_1.x"
    a, b = safe_id("av2:a/b"), safe_id("av2:a_b")
    assert "/" not in a and ":" not in a and a != b


def test_resume_skips_finished_scenarios(tmp_path, monkeypatch, scenes):
    calls: list[list[str]] = []

    def interrupt_second(ids):
        calls.append(ids)
        if len(calls) == 2:
            raise KeyboardInterrupt

    _register(monkeypatch, "t-interrupt", hook=interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark("t-interrupt", CONTROLLER, ["static"], scenes, tmp_path, batch_size=2, progress=False)
    assert len(list((tmp_path / "results").glob("*.parquet"))) == 1  # the first batch is on disk

    calls.clear()
    _register(monkeypatch, "t-interrupt", hook=calls.append)
    res = run_benchmark("t-interrupt", CONTROLLER, ["static"], scenes, tmp_path, batch_size=2, progress=False)
    seen = [i for b in calls for i in b]
    assert sorted(seen) == ["road/2", "road/3", "road/4"]  # road/0 and road/1 were not recomputed
    assert res.resumed == 2 and res.computed == 3
    assert sorted(res.rows["scenario_id"]) == [s.id for s in scenes]
    assert not res.rows["failed"].any()

    calls.clear()
    again = run_benchmark("t-interrupt", CONTROLLER, ["static"], scenes, tmp_path, batch_size=2, progress=False)
    assert calls == [] and again.computed == 0
    pd.testing.assert_frame_equal(again.rows, res.rows)
    merged = pd.read_parquet(tmp_path / "results.parquet")
    assert len(merged) == 5 and set(merged["challenge"]) == {"static"}


def test_a_run_directory_keeps_one_configuration(tmp_path, scenes):
    run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False, save_rollouts=False)
    with pytest.raises(RunConfigError, match="planner"):
        run_benchmark("constant-velocity", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False)
    # another challenge in the same directory is allowed and recorded
    run_benchmark("expert", CONTROLLER, ["nonreactive"], scenes[:1], tmp_path, progress=False, save_rollouts=False)
    assert json.loads((tmp_path / "run.json").read_text())["challenges"] == ["static", "nonreactive"]


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_one_failing_scenario_is_one_failed_row(tmp_path, monkeypatch, scenes, mode):
    bad = "road/2"
    _register(monkeypatch, "t-bad", **({"raise_for": bad} if mode == "raise" else {"nan_for": bad}))
    res = run_benchmark("t-bad", CONTROLLER, ["nonreactive"], scenes, tmp_path / "bad", batch_size=4, progress=False)
    good = run_benchmark("expert", CONTROLLER, ["nonreactive"], scenes, tmp_path / "good", batch_size=4, progress=False)
    rows = res.rows.set_index("scenario_id")
    assert rows["failed"].tolist() == [i == bad for i in rows.index]
    reason = rows.loc[bad, "failure"]
    assert ("planner exploded on road/2" in reason) if mode == "raise" else reason != ""
    assert rows.loc[bad, "score"] == 0 and np.isnan(rows.loc[bad, "drivable_area_compliance"])
    ref = good.rows.set_index("scenario_id")
    ok = [i for i in rows.index if i != bad]
    np.testing.assert_allclose(rows.loc[ok, "score"].to_numpy(float), ref.loc[ok, "score"].to_numpy(float), atol=1e-6)
    # a failed scenario counts 0 in the summary
    n = len(scenes)
    assert res.summary["nonreactive"]["failed"] == 1
    assert res.summary["nonreactive"]["CLS"] == pytest.approx(100 * ref.loc[ok, "score"].sum() / n, abs=1e-4)
    assert not (tmp_path / "bad" / "rollouts" / "nonreactive" / f"{safe_id(bad)}.npz").exists()


def test_summary_table_layout():
    summary = {
        "static": {"CLS": 75.65, "CLS-Safe": 49.44, "NRS": 62.03, "EPAR": 85.63, "scenarios": 10, "failed": 1},
        "reactive": {"CLS": 63.28, "CLS-Safe": 41.75, "NRS": 63.43, "EPAR": 76.65, "scenarios": 10, "failed": 0},
        "nonreactive": {"CLS": 59.78, "CLS-Safe": 39.64, "NRS": 63.45, "EPAR": 77.02, "scenarios": 10, "failed": 0},
    }
    lines = summary_table("IDM", "iLQR", summary).splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    assert head[:2] == ["Planner", "Controller"]
    assert head[2:] == [f"{c} {m}" for c in ("Static", "Nonreactive", "Reactive") for m in ("CLS", "CLS-Safe", "NRS", "EPAR")]
    row = [c.strip() for c in lines[2].strip("|").split("|")]
    assert row == ["IDM", "iLQR", "75.65", "49.44", "62.03", "85.63", "59.78", "39.64", "63.45", "77.02", "63.28", "41.75", "63.43", "76.65"]
    assert "static: 10 scenarios, 1 failed" in lines[-1]
    action = summary_table("CaRL-A4", None, {"static": summary["static"]}).splitlines()
    assert [c.strip() for c in action[2].strip("|").split("|")][:2] == ["CaRL-A4", "-"]


def test_rows_summary_and_rollouts(tmp_path, scenes):
    res = run_benchmark("expert", CONTROLLER, list(CHALLENGES), scenes[:2], tmp_path, progress=False)
    assert len(res.rows) == 6
    for col in ("scenario_id", "source", "challenge", "planner", "controller", "score", "nrs", "cls_safe", "epar",
                "max_ltr", "mean_ltr", "failed", "failure", "batch_wall_s", "no_ego_at_fault_collisions",
                "drivable_area_compliance", "ego_progress_along_expert_route"):
        assert col in res.rows, col
    # the summary is the mean of the rows
    for c in CHALLENGES:
        sub = res.rows[res.rows["challenge"] == c]
        assert res.summary[c]["CLS"] == pytest.approx(100 * sub["score"].mean(), abs=1e-6)
        assert res.summary[c]["CLS-Safe"] == pytest.approx(100 * sub["cls_safe"].mean(), abs=1e-6)
    np.testing.assert_allclose(res.rows["cls_safe"], res.rows["score"] * res.rows["nrs"], atol=1e-6)
    path = write_summary(tmp_path, "expert", CONTROLLER, res.summary)
    assert path.read_text() == summary_table("expert", CONTROLLER, res.summary)
    ro = load_rollout(tmp_path, scenes[1].id, "static")
    assert str(ro["scenario_id"]) == scenes[1].id and ro["ego_xy"].shape == (scenes[1].sim_num_steps + 1, 2)
    assert ro["ltr"].shape[0] == scenes[1].sim_num_steps * int(ro["substeps"])
    assert ro["agent_xy"].shape[0] == 0  # static challenge: no agents
    nr = load_rollout(tmp_path, scenes[1].id, "nonreactive")
    assert nr["agent_xy"].shape[0] == 1
    # the truck starts where the expert (placed with the truck's footprint) starts: the origin
    np.testing.assert_allclose(nr["ego_xy"][0], 0.0, atol=5.0)


@pytest.mark.slow
@pytest.mark.parametrize("planner,controller", [("expert", CONTROLLER), ("idm", "ilqr"), ("pdm-closed", "ilqr"), ("carl", None)])
def test_ray_two_workers_equal_one_process(tmp_path, scenes, planner, controller):
    # the same rows from 2 Ray workers as from this process: the expert with pure pursuit, nuPlan's IDM planner and
    # PDM-Closed with the iLQR, and a shipped CaRL policy (each worker its own planner and controller state, the C
    # kernels in each)
    pytest.importorskip("ray")
    from nutruck.benchmark.runner import planner_options
    from nutruck.report.paper import CHECKPOINTS

    options = planner_options(planner, CHECKPOINTS / "carl-a2-fro.pt") if planner == "carl" else None
    kw = dict(batch_size=2, progress=False, planner_options=options)
    one = run_benchmark(planner, controller, ["reactive"], scenes[:3], tmp_path / "one", **kw)
    two = run_benchmark(planner, controller, ["reactive"], scenes[:3], tmp_path / "two", workers=2, **kw)
    assert len(two.rows) == 3 and not two.rows["failed"].any()
    key = ["challenge", "scenario_id"]
    a = one.rows.sort_values(key).reset_index(drop=True).drop(columns=["batch_wall_s"])
    b = two.rows.sort_values(key).reset_index(drop=True).drop(columns=["batch_wall_s"])
    pd.testing.assert_frame_equal(a, b, check_exact=False, atol=1e-5, rtol=1e-5)
    assert sorted(p.name for p in (tmp_path / "two" / "rollouts" / "reactive").iterdir()) == sorted(
        p.name for p in (tmp_path / "one" / "rollouts" / "reactive").iterdir())


def test_no_workers_starts_no_ray(tmp_path, monkeypatch, scenes):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # any `import ray` now raises ImportError
    res = run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False, save_rollouts=False)
    assert not res.rows["failed"].any()
    with pytest.raises(ImportError, match="ray"):
        run_benchmark("expert", CONTROLLER, ["nonreactive"], scenes[:1], tmp_path, progress=False, workers=2)


def test_filter_keeps_and_drops_with_reasons(tmp_path):
    scenes = [make_scene("clear"), make_scene("pinch", pinch=True)]
    entries = feasibility_entries(scenes)
    by = {e["id"]: e for e in entries}
    assert by["clear"]["kept"] and by["clear"]["reason"] == ""
    assert not by["pinch"]["kept"] and "collides with track 1 (VEHICLE)" in by["pinch"]["reason"]  # the parked car
    for suffix in ("json", "csv"):
        write_kept_list(entries, tmp_path / f"kept.{suffix}")
        assert read_kept_list(tmp_path / f"kept.{suffix}") == by


def test_render_rollout_writes_a_gif(tmp_path, scenes):
    from PIL import Image

    from nutruck.report.rollout import render_rollout, render_rollout_frame

    run_benchmark("expert", CONTROLLER, ["nonreactive"], scenes[:1], tmp_path, progress=False)
    ro = load_rollout(tmp_path, scenes[0].id)
    render_rollout(ro, scenes[0], tmp_path / "r.gif", every=10)
    with Image.open(tmp_path / "r.gif") as im:
        assert im.format == "GIF" and im.n_frames == 4  # steps 0, 10, 20, 30
    render_rollout_frame(ro, scenes[0], 15, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 10_000


def test_cli_filter_benchmark_render(tmp_path):
    """The three commands end to end on two shipped real scenes (CommonRoad recordings of 4 s and 6 s; the
    truck collides with a recorded vehicle on Peach's expert path)."""
    from nutruck.cli import app
    from nutruck.scenario.io import DEFAULT_DATA

    cli = CliRunner()
    srcs = [str(DEFAULT_DATA / "commonroad" / f"{n}.xml") for n in ("USA_Lanker-1_1_T-1", "USA_Peach-4_8_T-1")]
    data = [a for p in srcs for a in ("--data", p)]
    sid = "commonroad:USA_Lanker-1_1_T-1"
    kept = tmp_path / "kept.csv"
    r = cli.invoke(app, ["filter", *data, "--out", str(kept)])
    assert r.exit_code == 0, r.output
    table = pd.read_csv(kept, keep_default_na=False).set_index("id")
    assert table["kept"].to_dict() == {sid: True, "commonroad:USA_Peach-4_8_T-1": False}
    assert "collides" in table.loc["commonroad:USA_Peach-4_8_T-1", "reason"] and table.loc[sid, "reason"] == ""
    out = tmp_path / "run"
    r = cli.invoke(app, ["benchmark", "--planner", "expert", "--controller", CONTROLLER, "--challenge", "static",
                         *data, "--kept", str(kept), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "Static CLS" in (out / "summary.md").read_text()
    assert pd.read_parquet(out / "results.parquet")["scenario_id"].tolist() == [sid]
    gif = tmp_path / "r.gif"
    r = cli.invoke(app, ["render-rollout", str(out), sid, "--out", str(gif), "--every", "20"])
    assert r.exit_code == 0, r.output
    assert gif.stat().st_size > 10_000
    r = cli.invoke(app, ["benchmark", "--planner", "constant-velocity", "--controller", CONTROLLER, "--challenge", "static",
                         *data, "--no-filter", "--out", str(out)])
    assert r.exit_code == 1 and "planner" in r.output


# ----- bad input: options, names, devices, filter errors, failed steps, run directories ------------------------

LANKER, PEACH = (str(DEFAULT_DATA / "commonroad" / f"{n}.xml") for n in ("USA_Lanker-1_1_T-1", "USA_Peach-4_8_T-1"))
BENCHMARK = ["benchmark", "--planner", "expert", "--controller", CONTROLLER, "--challenge", "static"]


def _cli(*args):
    from nutruck.cli import app

    r = CliRunner().invoke(app, [str(a) for a in args])
    # a clear message, never a traceback: nothing but typer's own exit escapes the command
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert "Traceback" not in r.output
    return r


@pytest.fixture
def filter_calls(monkeypatch):
    """The ids of every batch the feasibility filter sees (it still runs)."""
    calls: list[list[str]] = []
    real = kept_list.feasibility

    def spy(history, batch):
        calls.append(list(batch.ids))
        return real(history, batch)

    monkeypatch.setattr(kept_list, "feasibility", spy)
    return calls


@pytest.mark.parametrize("args", [
    [*BENCHMARK, "--batch-size", "0"], [*BENCHMARK, "--batch-size", "-1"], [*BENCHMARK, "--reassign-ego", "-1"],
    [*BENCHMARK, "--workers", "0"], [*BENCHMARK, "--workers", "-1"],
    ["filter", "--batch-size", "0"], ["filter", "--batch-size", "-1"], ["filter", "--reassign-ego", "-1"],
])
def test_bad_numeric_options_fail_before_any_work(tmp_path, filter_calls, args):
    out = tmp_path / ("run" if args[0] == "benchmark" else "kept.json")
    r = _cli(*args, "--data", LANKER, "--out", out)
    assert r.exit_code == 2 and "Invalid value" in r.output and args[-2] in r.output, r.output
    assert not out.exists() and filter_calls == []


def test_bad_numbers_in_the_library_are_refused(tmp_path, scenes):
    from nutruck.scenario.reassign import reassigned_scenarios

    for kw, match in (({"batch_size": 0}, "batch_size"), ({"workers": 0}, "workers"), ({"workers": -1}, "workers"),
                      ({"ray_address": "auto"}, "ray_address needs workers")):
        with pytest.raises(ValueError, match=match):
            run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path / "r", progress=False, **kw)
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match="batch_size"):
        feasibility_entries(scenes[:1], batch_size=-1)
    with pytest.raises(ValueError, match="max_per_scene"):
        reassigned_scenarios(scenes[0], max_per_scene=-1)


@pytest.mark.parametrize("names, what", [(("nope", CONTROLLER), "planner 'nope'"), (("expert", "nope"), "controller 'nope'")])
def test_an_unknown_planner_or_controller_fails_before_the_filter(tmp_path, filter_calls, names, what):
    r = _cli("benchmark", "--planner", names[0], "--controller", names[1], "--data", LANKER, "--out", tmp_path / "run")
    assert r.exit_code == 1 and f"unknown {what}" in r.output and "known:" in r.output
    assert filter_calls == [] and not (tmp_path / "run" / "kept.json").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("command", ["benchmark", "filter"])
def test_cuda_without_cuda_fails_at_once(tmp_path, filter_calls, command):
    out = tmp_path / ("run" if command == "benchmark" else "kept.json")
    args = BENCHMARK if command == "benchmark" else ["filter"]
    r = _cli(*args, "--device", "cuda", "--data", LANKER, "--out", out)
    assert r.exit_code == 1 and "--device 'cuda'" in r.output and "CUDA" in r.output.split("--device 'cuda'")[1]
    assert filter_calls == [] and not out.exists() and not (out / "kept.json").exists()


def test_a_filter_that_raises_is_reported_and_never_cached(tmp_path, monkeypatch):
    real = kept_list.feasibility

    def raising_on_peach(history, batch):
        if any("Peach" in i for i in batch.ids):
            raise RuntimeError("filter exploded")
        return real(history, batch)

    monkeypatch.setattr(kept_list, "feasibility", raising_on_peach)
    out = tmp_path / "run"
    r = _cli(*BENCHMARK, "--data", LANKER, "--data", PEACH, "--out", out)
    assert r.exit_code == 0, r.output
    assert "raised on 1 scenario" in r.output and "commonroad:USA_Peach-4_8_T-1: RuntimeError: filter exploded" in r.output
    cached = read_kept_list(out / "kept.json")
    assert list(cached) == ["commonroad:USA_Lanker-1_1_T-1"] and cached["commonroad:USA_Lanker-1_1_T-1"]["kept"]
    assert pd.read_parquet(out / "results.parquet")["scenario_id"].tolist() == ["commonroad:USA_Lanker-1_1_T-1"]
    # `nutruck filter`: the error is printed, the list holds the verdicts only, and the command fails
    r = _cli("filter", "--data", LANKER, "--data", PEACH, "--out", tmp_path / "kept.json")
    assert r.exit_code == 1 and "filter exploded" in r.output and "raised on 1 of 2 scenario(s)" in r.output
    assert list(read_kept_list(tmp_path / "kept.json")) == ["commonroad:USA_Lanker-1_1_T-1"]


def test_filter_errors_cached_by_older_versions_are_filtered_again(tmp_path, scenes, filter_calls):
    cache = tmp_path / "kept.json"
    old = [{"id": scenes[0].id, "source": "handmade", "kept": False, "reason": "filter error: RuntimeError: boom"},
           {"id": scenes[1].id, "source": "handmade", "kept": True, "reason": ""}]
    cache.write_text(json.dumps({"vehicle": "det", "scenarios": old}))
    entries = kept_list.cached_entries(scenes[:2], cache)
    assert filter_calls == [[scenes[0].id]]  # only the scenario whose old entry was an error
    assert entries[scenes[0].id]["kept"] and entries[scenes[0].id]["reason"] == ""
    assert {i: e["kept"] for i, e in read_kept_list(cache).items()} == {scenes[0].id: True, scenes[1].id: True}


@pytest.mark.parametrize("vehicle", ["det", "car"])
@pytest.mark.parametrize("step", [0, 1, 2])
def test_a_planner_nan_at_the_first_steps_fails_only_its_scenario(tmp_path, monkeypatch, scenes, vehicle, step):
    bad = "road/1"
    _register(monkeypatch, "t-nan", nan_for=bad, at_step=step)
    res = run_benchmark("t-nan", CONTROLLER, ["reactive"], scenes[:3], tmp_path, batch_size=3, progress=False, vehicle=vehicle)
    rows = res.rows.set_index("scenario_id")
    assert rows["failed"].to_dict() == {"road/0": False, bad: True, "road/2": False}
    assert rows.loc[bad, "failure"] == f"planner returned non-finite trajectory at step {step}"
    assert rows["batch_size"].tolist() == [3, 3, 3]  # the batch was not rerun scenario by scenario
    assert (rows.loc[["road/0", "road/2"], "score"] > 0).all()


def test_a_scenario_too_short_for_the_comfort_filters_is_a_failed_row(tmp_path, scenes):
    res = run_benchmark("expert", CONTROLLER, ["static"], [scenes[0], make_scene("short", steps=2)], tmp_path, progress=False)
    rows = res.rows.set_index("scenario_id")
    assert rows["failed"].to_dict() == {scenes[0].id: False, "short": True}
    assert rows.loc["short", "failure"].startswith("NaN in metrics: ") and "ego_is_comfortable" in rows.loc["short", "failure"]
    assert rows.loc["short", "score"] == 0 and rows["batch_size"].tolist() == [2, 2]


def test_a_truncated_run_json_is_an_error_naming_it(tmp_path, scenes):
    run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False)
    path = tmp_path / "run.json"
    path.write_text(path.read_text()[:40])
    with pytest.raises(RunConfigError, match=f"{path}: cannot read the run's configuration"):
        run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False)
    r = _cli("render-rollout", tmp_path, scenes[0].id, "--out", tmp_path / "r.gif")
    assert r.exit_code == 1 and "run.json: cannot read" in r.output.replace("\n", "")


def test_a_truncated_results_part_is_an_error_naming_it(tmp_path, scenes):
    run_benchmark("expert", CONTROLLER, ["static"], scenes[:2], tmp_path, batch_size=1, progress=False, save_rollouts=False)
    part = sorted((tmp_path / "results").glob("*.parquet"))[0]
    part.write_bytes(part.read_bytes()[:100])
    with pytest.raises(RunConfigError, match=f"{part}: cannot read this batch's results.*delete the file"):
        run_benchmark("expert", CONTROLLER, ["static"], scenes[:2], tmp_path, progress=False, save_rollouts=False)


def test_another_dtype_in_a_run_directory_is_refused(tmp_path, scenes):
    run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False, save_rollouts=False)
    with pytest.raises(RunConfigError, match="dtype = 'float32', not 'float64'"):
        run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False, dtype="float64")
    assert json.loads((tmp_path / "run.json").read_text())["dtype"] == "float32"


def test_run_json_records_what_produced_the_run(tmp_path, scenes):
    import subprocess

    run_benchmark("expert", CONTROLLER, ["static"], scenes[:1], tmp_path, progress=False, save_rollouts=False, dtype="float64")
    run_benchmark("expert", CONTROLLER, ["nonreactive"], scenes[:1], tmp_path, progress=False, save_rollouts=False, dtype="float64")
    config = json.loads((tmp_path / "run.json").read_text())
    assert config["dtype"] == "float64" and len(config["calls"]) == 2  # one record per call
    call = config["calls"][-1]
    head = subprocess.run(["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert call["nutruck_commit"].split("+")[0] == head and call["nutruck_commit"] in (head, f"{head}+dirty")
    assert call["torch"] == torch.__version__ and call["threads"] == torch.get_num_threads()
    assert isinstance(call["cpu"], str) and call["cpu"]
    assert call["kernels"].startswith("nuTruck C kernels: built")  # this machine has a compiler (CI requires the kernels)
    assert call["kernels_taken"].get("det", 0) > 0 and call["kernels_taken"].get("pip", 0) > 0  # the truck and the metrics ran in C
