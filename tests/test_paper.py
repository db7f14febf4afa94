"""``nutruck paper-tables``: the tables' layout, the paper's numbers beside ours, resume, rows whose planner is not
built yet (report/paper.py)."""
from __future__ import annotations

import pandas as pd
from engine_scenarios import straight_scenario

from nutruck.report import paper
from nutruck.report.paper import TABLES, Row, Table, paper_tables


def test_the_main_table_carries_the_papers_rule_based_planr1_and_carl_rows():
    main = TABLES["main"]
    assert main.challenges == ("static", "nonreactive", "reactive") and main.metrics == ("CLS", "CLS-Safe", "NRS", "EPAR")
    keys = [(r.planner, r.controller, r.checkpoint) for r in main.rows]
    assert keys[:4] == [("idm", "ilqr", None), ("idm", "ilqr-s", None), ("pdm-closed", "ilqr", None), ("pdm-closed", "ilqr-s", None)]
    assert keys[4:6] == [("planr1", c, paper.PLANR1_CHECKPOINT) for c in ("ilqr", "ilqr-s")]
    assert keys[6:] == [("carl", None, f"checkpoints/carl-{p}.pt") for p in ("a12", "a2-fro", "a2-rwl", "a4")]
    idm = main.rows[0].paper
    assert len(idm) == 12 and idm["Static CLS"] == 75.65 and idm["Reactive EPAR"] == 76.65
    assert main.rows[4].paper["Nonreactive NRS"] == 9.17 and main.rows[5].paper["Static CLS-Safe"] == 52.87
    fro = main.rows[7].paper
    assert fro["Static NRS"] == 97.67 and fro["Reactive CLS-Safe"] == 68.17
    assert len({r.key for r in main.rows}) == len(main.rows)


def test_a_table_runs_writes_and_resumes(tmp_path, monkeypatch):
    table = Table("t", "A test table", ("static", "nonreactive"), ("CLS", "NRS"),
                  (Row({"Planner": "expert", "Controller": "PP"}, "expert", "pure-pursuit", "det", {"Static CLS": 50.0}),
                   Row({"Planner": "missing", "Controller": "PP"}, "no-such-planner", "pure-pursuit", "det"),
                   *(Row({"Planner": "Plan-R1", "Controller": c}, "planr1", c, "det", checkpoint="checkpoints/none.pt")
                     for c in ("ilqr", "ilqr-s"))))
    monkeypatch.setitem(paper.TABLES, "t", table)
    scenes = [straight_scenario("a", speed=6.0), straight_scenario("b", speed=9.0)]
    files = paper_tables(tmp_path, {"set": scenes}, ["t"], progress=False)
    assert sorted(f.name for f in files) == ["t-set.csv", "t-set.md", "t-set.png"]
    frame = pd.read_csv(tmp_path / "t-set.csv")
    assert list(frame["Planner"]) == ["expert"]  # the row without a planner is not run
    assert frame.loc[0, "Static CLS (paper)"] == 50.0 and frame.loc[0, "scenarios"] == 4 and frame.loc[0, "failed"] == 0
    assert 90.0 < frame.loc[0, "Static CLS"] <= 100.0 and frame.loc[0, "Nonreactive NRS"] == 100.0
    md = (tmp_path / "t-set.md").read_text()
    assert "/ 50.00" in md and "no-such-planner" in md
    assert md.count("planr1: checkpoints/none.pt (not trained)") == 1  # one note for the untrained policy's two rows
    calls = []
    real = paper.run_benchmark
    monkeypatch.setattr(paper, "run_benchmark", lambda *a, **k: calls.append(r := real(*a, **k)) or r)
    paper_tables(tmp_path, {"set": scenes}, ["t"], progress=False)  # resumes: nothing to rerun
    assert pd.read_csv(tmp_path / "t-set.csv").equals(frame)
    assert [(c.computed, c.resumed) for c in calls] == [(0, 4)]
