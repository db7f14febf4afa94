"""The paper's tables on the scenes at hand: what ``nutruck paper-tables`` writes.

A table is a list of rows, each row one benchmark run (planner, controller, vehicle) over the table's
challenges, kept in ``out/runs/<scenario set>/<row>/`` so that a rerun computes only what is missing (the
runner's resume).  The scenario sets: ``kept``, the shipped scenes the DET feasibility filter keeps, and
``reassigned``, the ego-reassigned scenarios it keeps.  Per table and set: ``<table>-<set>.md`` and
``.csv`` with the paper's numbers beside ours, and ``<table>-<set>.png``, per row the scenarios' max LTR
against their score.

Tables (:data:`TABLES`): ``intro``, the paper's introductory table (the nuPlan car with nuPlan's tracker,
the DET with iLQR and with iLQR-S, all tracking the expert, non-reactive); ``main``, the paper's main table
(Tab. "Closed-loop performance of existing planners"): the rule-based rows (IDM and PDM-Closed, each with iLQR and
iLQR-S), the Plan-R1 rows (:data:`PLANR1_CHECKPOINT` with iLQR and iLQR-S) and the CaRL rows (the policies
shipped in ``checkpoints/``, one per action pattern), in the three challenges.  A row whose planner is not
registered (:data:`nutruck.planning.PLANNERS`) or whose checkpoint is not there is left out of the table with a
note, not run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ..benchmark.runner import planner_options, run_benchmark  # noqa: E402
from ..planning import PLANNERS  # noqa: E402
from ..scenario.schema import Scenario  # noqa: E402
from .tables import CHALLENGE_TITLES, write_summary  # noqa: E402

METRIC_COLUMNS = {"CLS": "score", "CLS-Safe": "cls_safe", "NRS": "nrs", "EPAR": "ego_progress_along_expert_route"}
"""Summary name -> per-scenario column."""


@dataclass(frozen=True)
class Row:
    label: dict[str, str]
    """The row's label columns, as the paper writes them."""
    planner: str
    controller: str | None
    vehicle: str = "det"
    paper: dict[str, float] = field(default_factory=dict)
    """The paper's numbers, ``{"<challenge> <metric>": value}`` (or ``{"<metric>": value}`` for one challenge)."""
    checkpoint: str | None = None
    """A learned planner's policy file, relative to the repository root (:data:`CHECKPOINTS`)."""

    @property
    def key(self) -> str:
        name = self.planner if self.checkpoint is None else f"{self.planner}-{Path(self.checkpoint).stem}"
        return "-".join(x for x in (name, self.controller or "none", self.vehicle))

    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.checkpoint is None else CHECKPOINTS.parent / self.checkpoint


CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
"""Where the shipped policies lie (``checkpoints/carl-<pattern>.pt``, with ``checkpoints/README.md``)."""


PLANR1_CHECKPOINT = "checkpoints/planr1-rl-small.pt"
"""The Plan-R1 rows' model: nuTruck's own, stage 2 (the paper ran the released nuPlan checkpoint, which cannot be
had here); until it is shipped the rows are left out with a note."""


def _paper_cells(values: tuple[float, ...]) -> dict[str, float]:
    """The paper's main-table row (static, non-reactive, reactive; CLS, CLS-Safe, NRS, EPAR each) by column name."""
    keys = [f"{CHALLENGE_TITLES[c]} {m}" for c in ("static", "nonreactive", "reactive") for m in ("CLS", "CLS-Safe", "NRS", "EPAR")]
    return dict(zip(keys, values, strict=True))


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    challenges: tuple[str, ...]
    metrics: tuple[str, ...]
    rows: tuple[Row, ...]


TABLES = {
    "intro": Table(
        "intro", "The closed-loop performance of tracking collision-free trajectories (the expert's) in nuPlan and nuTruck",
        ("nonreactive",), ("CLS", "CLS-Safe", "NRS"),
        (Row({"Benchmark": "nuPlan", "Vehicle": "Car", "Controller": "LQR (nuPlan's)"}, "expert", "lqr", "car",
             {"CLS": 96.24}),
         Row({"Benchmark": "nuTruck", "Vehicle": "DET", "Controller": "iLQR"}, "expert", "ilqr", "det",
             {"CLS": 77.55, "CLS-Safe": 65.75, "NRS": 83.76}),
         Row({"Benchmark": "nuTruck", "Vehicle": "DET", "Controller": "iLQR-S"}, "expert", "ilqr-s", "det",
             {"CLS": 74.36, "CLS-Safe": 70.25, "NRS": 92.10}))),
    "main": Table(
        "main", "Closed-loop performance of existing planners on the nuTruck benchmark",
        ("static", "nonreactive", "reactive"), ("CLS", "CLS-Safe", "NRS", "EPAR"),
        tuple(Row({"Planner": label, "Controller": ctl_label}, planner, ctl, "det", _paper_cells(values))
              for label, planner, ctl_label, ctl, values in (
                  ("IDM", "idm", "iLQR", "ilqr", (75.65, 49.44, 62.03, 85.63, 59.78, 39.64, 63.45, 77.02, 63.28, 41.75, 63.43, 76.65)),
                  ("IDM", "idm", "iLQR-S", "ilqr-s", (73.67, 59.22, 74.85, 83.28, 57.94, 47.12, 75.06, 74.08, 62.04, 50.35, 75.53, 73.73)),
                  ("PDM", "pdm-closed", "iLQR", "ilqr", (69.96, 14.90, 20.79, 68.77, 56.72, 18.94, 31.54, 60.11, 59.72, 17.02, 28.54, 59.53)),
                  ("PDM", "pdm-closed", "iLQR-S", "ilqr-s", (70.60, 23.62, 32.92, 74.69, 59.40, 26.92, 44.14, 65.60, 61.36, 27.28, 42.33, 64.05)),
              ))
        + tuple(Row({"Planner": "Plan-R1", "Controller": ctl_label}, "planr1", ctl, "det", _paper_cells(values), PLANR1_CHECKPOINT)
                for ctl_label, ctl, values in (
                    ("iLQR", "ilqr", (77.93, 8.76, 9.84, 82.35, 73.67, 8.16, 9.17, 88.76, 71.84, 7.25, 9.18, 84.59)),
                    ("iLQR-S", "ilqr-s", (83.44, 52.87, 61.21, 84.28, 71.92, 42.82, 60.04, 87.97, 69.71, 44.78, 62.39, 84.47)),
                ))
        + tuple(Row({"Planner": label, "Controller": "-"}, "carl", None, "det", _paper_cells(values), f"checkpoints/carl-{pattern}.pt")
                for label, pattern, values in (
                    ("CaRL-A12", "a12", (75.09, 67.11, 89.83, 68.99, 68.33, 55.83, 81.77, 70.99, 70.14, 59.16, 85.28, 69.72)),
                    ("CaRL-A2-FRO", "a2-fro", (78.80, 77.36, 97.67, 73.71, 71.09, 64.44, 90.38, 74.62, 73.44, 68.17, 92.85, 73.25)),
                    ("CaRL-A2-RWL", "a2-rwl", (92.61, 68.70, 74.24, 90.39, 82.47, 61.99, 74.84, 86.35, 81.73, 61.58, 75.17, 84.87)),
                    ("CaRL-A4", "a4", (78.29, 66.45, 84.51, 75.05, 67.43, 53.82, 74.36, 76.96, 72.85, 59.27, 80.18, 73.51)),
                ))),
}


def paper_tables(out: Path, scenario_sets: dict[str, list[Scenario]], names: list[str] | None = None, batch_size: int = 64,
                 workers: int | None = None, progress: bool = True, console=None, run_info: dict | None = None,
                 planners: list[str] | None = None) -> list[Path]:
    """Run (or resume) every row of the tables ``names`` (default: all) on every scenario set and write the
    tables; returns the written files.  ``planners``: only the rows of these planners (the tables then hold those
    rows alone)."""
    out = Path(out)
    written = []
    for name in names or list(TABLES):
        if name not in TABLES:
            raise KeyError(f"unknown paper table {name!r}; known: {', '.join(TABLES)}")
        table = TABLES[name]
        if planners:
            table = replace(table, rows=tuple(r for r in table.rows if r.planner in planners))
        for set_name, scenarios in scenario_sets.items():
            if not scenarios:
                continue
            results = {}
            rows = [r for r in table.rows if r.planner in PLANNERS and (r.checkpoint is None or r.checkpoint_path.is_file())]
            missing = sorted({r.planner for r in table.rows if r.planner not in PLANNERS})
            missing += sorted({f"{r.planner}: {r.checkpoint} (not trained)" for r in table.rows if r.planner in PLANNERS and r not in rows})
            table = replace(table, rows=tuple(rows))
            stem = out / f"{name}-{set_name}"
            if not rows:
                stem.with_suffix(".md").write_text(f"**{table.title}**: no row can run yet (planners not built: {', '.join(missing)}).\n")
                written.append(stem.with_suffix(".md"))
                continue
            for row in table.rows:
                run_dir = out / "runs" / set_name / row.key
                res = run_benchmark(row.planner, row.controller, list(table.challenges), scenarios, run_dir, batch_size=batch_size,
                                    workers=workers, progress=progress, vehicle=row.vehicle, run_info=run_info, console=console,
                                    planner_options=planner_options(row.planner, row.checkpoint_path))
                write_summary(run_dir, row.planner, row.controller, res.summary, row.vehicle)
                results[row.key] = res
            frame = _frame(table, results)
            frame.to_csv(stem.with_suffix(".csv"), index=False)
            note = f"\nNot in this table yet (planner not built or policy not trained): {', '.join(missing)}.\n" if missing else ""
            stem.with_suffix(".md").write_text(_markdown(table, frame, set_name, len(scenarios)) + note)
            _plot(table, results, stem.with_suffix(".png"), set_name)
            written += [stem.with_suffix(s) for s in (".md", ".csv", ".png")]
    return written


def _frame(table: Table, results: dict) -> pd.DataFrame:
    """One row per table row: the labels, then ours and the paper's per (challenge, metric), then counts."""
    recs = []
    one = len(table.challenges) == 1
    for row in table.rows:
        res = results[row.key]
        rec = dict(row.label)
        for c in table.challenges:
            s = res.summary.get(c, {})
            for m in table.metrics:
                key = m if one else f"{CHALLENGE_TITLES[c]} {m}"
                ours = s.get(m, math.nan)
                if row.vehicle == "car" and m in ("CLS-Safe", "NRS"):
                    ours = math.nan  # the car has no rollover model: nuPlan has no such column either
                rec[key] = ours
                rec[f"{key} (paper)"] = row.paper.get(key, math.nan)
        rec["scenarios"] = sum(res.summary.get(c, {}).get("scenarios", 0) for c in table.challenges)
        rec["failed"] = sum(res.summary.get(c, {}).get("failed", 0) for c in table.challenges)
        rec["max LTR (max over scenarios)"] = float(res.rows["max_ltr"].max()) if row.vehicle == "det" and len(res.rows) else math.nan
        recs.append(rec)
    return pd.DataFrame(recs)


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"


def _markdown(table: Table, frame: pd.DataFrame, set_name: str, n: int) -> str:
    labels = list(table.rows[0].label)
    values = [c for c in frame.columns if c not in labels and not c.endswith("(paper)") and c not in ("scenarios", "failed")]
    head = labels + [f"{c} ours / paper" if f"{c} (paper)" in frame else c for c in values] + ["scenarios", "failed"]
    lines = [f"**{table.title}** (scenario set `{set_name}`: {n} scenarios; scores x100, a failed scenario counts 0)", "",
             "| " + " | ".join(head) + " |", "|" + "|".join([":--"] * len(labels) + ["--:"] * (len(head) - len(labels))) + "|"]
    for _, r in frame.iterrows():
        cells = [str(r[c]) for c in labels]
        for c in values:
            paper = r.get(f"{c} (paper)", math.nan)
            cells.append(f"{_fmt(r[c])} / {_fmt(paper)}" if f"{c} (paper)" in frame else _fmt(r[c]))
        cells += [str(int(r["scenarios"])), str(int(r["failed"]))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot(table: Table, results: dict, path: Path, set_name: str) -> None:
    rows = [r for r in table.rows if r.vehicle == "det"]
    if not rows:
        return
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 3.8), squeeze=False)
    for ax, row in zip(axes[0], rows):
        df = results[row.key].rows
        ok = ~df["failed"].astype(bool)
        for c in table.challenges:
            sel = ok & (df["challenge"] == c) if "challenge" in df else ok
            label = "scenario" if len(table.challenges) == 1 else CHALLENGE_TITLES[c]
            ax.scatter(df.loc[sel, "max_ltr"], 100 * df.loc[sel, "score"], s=14, alpha=0.7, label=label)
        ax.axvline(0.9, color="tab:red", lw=1, ls="--", label="s_max (rollover)")
        ax.axvline(0.5, color="tab:orange", lw=1, ls=":", label="s_safe")
        ax.set_xlabel("max LTR")
        ax.set_ylabel("scenario score x100")
        ax.set_xlim(0, max(1.05, float(df["max_ltr"].max()) + 0.05) if len(df) else 1.05)
        ax.set_ylim(-5, 105)
        ax.set_title(f"{row.planner} + {row.controller} ({ok.sum()} scenarios)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower left", fontsize=7)
    fig.suptitle(f"{table.name}: max LTR against the scenario score ({set_name})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
