"""Console tables (rich) for scenarios and results."""

from __future__ import annotations

from collections import Counter

from rich.table import Table

from ..scenario.schema import ObjectType, Scenario


def scenario_row(s: Scenario) -> dict:
    """The facts `nutruck scenarios list` shows for one scenario."""
    counts = Counter(ObjectType(t).name.lower() for t in s.tracks.types)
    xmin, ymin, xmax, ymax = s.map.bounds()
    return {
        "id": s.id,
        "source": s.metadata.source,
        "duration_s": round(s.duration_s, 1),
        "window_s": round(s.sim_num_steps * 0.1, 1),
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
