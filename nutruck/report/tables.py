"""Tables: the scenario list (rich) and the benchmark summary in the paper's main-table layout (Markdown)."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

from rich.table import Table

from ..datatypes import CHALLENGES
from ..scenario.schema import DT, ObjectType, Scenario

CHALLENGE_TITLES = {"static": "Static", "nonreactive": "Nonreactive", "reactive": "Reactive"}

HEADLINE = ("CLS", "CLS-Safe", "NRS", "EPAR")
"""The four summary columns per challenge (x100 means of ``score``, ``cls_safe``, ``nrs``, EPAR)."""


def scenario_row(s: Scenario) -> dict:
    """The facts `nutruck scenarios list` shows for one scenario."""
    counts = Counter(ObjectType(t).name.lower() for t in s.tracks.types)
    xmin, ymin, xmax, ymax = s.map.bounds()
    return {
        "id": s.id,
        "source": s.metadata.source,
        "duration_s": round(s.duration_s, 1),
        "window_s": round(s.sim_num_steps * DT, 1),
        "agents": dict(sorted(counts.items())),
        "lanes": len(s.map.lanes),
        "map_size_m": (round(xmax - xmin), round(ymax - ymin)),
        "tags": list(s.metadata.tags),
    }


def _agent_summary(counts: dict[str, int]) -> str:
    static = sum(v for k, v in counts.items() if k not in ("vehicle", "pedestrian", "bicycle"))
    return f"V{counts.get('vehicle', 0)} P{counts.get('pedestrian', 0)} B{counts.get('bicycle', 0)} S{static}"


def scenario_table(scenarios: list[Scenario]) -> Table:
    table = Table(title=f"{len(scenarios)} scenarios", caption="agents: V vehicle, P pedestrian, B bicycle, S static objects", show_lines=False)
    table.add_column("id", overflow="fold", min_width=24)
    for col in ("source", "duration", "window", "agents", "lanes", "map size", "tags"):
        table.add_column(col, overflow="fold")
    for s in scenarios:
        r = scenario_row(s)
        agents = _agent_summary(r["agents"])
        table.add_row(
            r["id"], r["source"], f"{r['duration_s']:.1f} s", f"{r['window_s']:.1f} s", agents, str(r["lanes"]),
            f"{r['map_size_m'][0]}x{r['map_size_m'][1]} m", ",".join(r["tags"]) or "-",
        )
    return table


# ----- the benchmark summary ------------------------------------------------------------------------------


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"


def summary_table(planner: str, controller: str | None, summary: dict[str, dict[str, float]], vehicle: str = "det") -> str:
    """The paper's main-table layout in Markdown: Planner | Controller | per challenge CLS, CLS-Safe, NRS,
    EPAR (the x100 values of ``summary``), followed by the counts of scenarios and failures."""
    challenges = [c for c in CHALLENGES if c in summary]
    head = ["Planner", "Controller"] + [f"{CHALLENGE_TITLES[c]} {name}" for c in challenges for name in HEADLINE]
    row = [planner, controller or "-"] + [_fmt(summary[c].get(name)) for c in challenges for name in HEADLINE]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([":--", ":--"] + ["--:"] * (len(head) - 2)) + "|",
        "| " + " | ".join(row) + " |",
        "",
    ]
    vname = {"det": "DET", "car": "car"}.get(vehicle, vehicle)

    def n(k: int) -> str:
        return f"{k} scenario" + ("" if k == 1 else "s")

    counts = ", ".join(f"{c}: {n(summary[c]['scenarios'])}, {summary[c]['failed']} failed" for c in challenges)
    lines.append(f"Vehicle: {vname}. Scores x100; a failed scenario counts 0. {counts}.")
    return "\n".join(lines) + "\n"


def write_summary(out_dir: Path, planner: str, controller: str | None, summary: dict[str, dict[str, float]],
                  vehicle: str = "det") -> Path:
    """Write :func:`summary_table` to ``out_dir/summary.md`` (atomically); returns the path."""
    path = Path(out_dir) / "summary.md"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(summary_table(planner, controller, summary, vehicle))
    tmp.replace(path)
    return path
