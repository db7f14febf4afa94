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


def scenario_table(scenarios: list[Scenario]) -> Table:
    table = Table(title=f"{len(scenarios)} scenarios", show_lines=False)
    for col in ("id", "source", "duration", "window", "agents by type", "lanes", "map size", "tags"):
        table.add_column(col, overflow="fold")
    for s in scenarios:
        r = scenario_row(s)
        agents = " ".join(f"{k}:{v}" for k, v in r["agents"].items()) or "-"
        table.add_row(
            r["id"], r["source"], f"{r['duration_s']:.1f} s", f"{r['window_s']:.1f} s", agents, str(r["lanes"]),
            f"{r['map_size_m'][0]} x {r['map_size_m'][1]} m", ",".join(r["tags"]) or "-",
        )
    return table
