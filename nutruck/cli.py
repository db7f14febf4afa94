"""The ``nutruck`` command.  Each command is a thin wrapper over a library function of the package."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

app = typer.Typer(add_completion=False, no_args_is_help=True, help="nuTruck: closed-loop benchmark for planners on distributed electric-drive trucks.")
scenarios_app = typer.Typer(no_args_is_help=True, help="List and render scenarios.")
app.add_typer(scenarios_app, name="scenarios")
console = Console()


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}")
    raise typer.Exit(1)


@scenarios_app.command("list")
def scenarios_list(
    paths: Optional[List[Path]] = typer.Argument(None, help="Files or folders (default: the shipped data/)."),
    reassign: bool = typer.Option(False, "--reassign-ego", help="Also list the scenarios made by ego re-assignment."),
) -> None:
    """One row per scenario: id, source, duration, agents by type, map size, tags."""
    from .report.tables import scenario_table
    from .scenario.io import load_scenarios
    from .scenario.schema import ScenarioError

    try:
        scenarios = load_scenarios(paths)
        if reassign:
            from .scenario.reassign import reassigned_scenarios

            scenarios = scenarios + [r for s in scenarios for r in reassigned_scenarios(s)]
    except ScenarioError as e:
        _fail(str(e))
    console.print(scenario_table(scenarios))


@scenarios_app.command("render")
def scenarios_render(
    scenario_id: str = typer.Argument(..., help="Scenario id as `nutruck scenarios list` prints it."),
    out: Path = typer.Option(..., "--out", help="PNG file to write."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where to look (default: data/)."),
) -> None:
    """Render the map, the tracks over time, the ego path and its route."""
    from .report.scene import render_scenario
    from .scenario.io import load_scenarios
    from .scenario.schema import ScenarioError

    try:
        scenario = _find(load_scenarios(paths), scenario_id)
    except ScenarioError as e:
        _fail(str(e))
    out.parent.mkdir(parents=True, exist_ok=True)
    render_scenario(scenario, out)
    console.print(f"wrote {out}")


def _find(scenarios, scenario_id: str):
    from .scenario.schema import ScenarioError

    for s in scenarios:
        if s.id == scenario_id:
            return s
    if "@" in scenario_id:
        from .scenario.reassign import reassigned_scenarios

        base = scenario_id.split("@")[0]
        for s in scenarios:
            if s.id == base:
                for r in reassigned_scenarios(s):
                    if r.id == scenario_id:
                        return r
    raise ScenarioError(f"no scenario {scenario_id!r}; `nutruck scenarios list` shows the ids")


@app.command("convert")
def convert(
    scenario_ids: List[str] = typer.Argument(..., help="Scenario ids to convert."),
    to: str = typer.Option("nuplan", "--to", help="Target format (nuplan)."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where to look (default: data/)."),
) -> None:
    """Write scenarios in the nuPlan format: a log .db per scenario plus the map .gpkg."""
    from .scenario.io import load_scenarios
    from .scenario.nuplan_writer import write_nuplan
    from .scenario.schema import ScenarioError

    if to != "nuplan":
        _fail(f"unknown target format {to!r} (supported: nuplan)")
    try:
        scenarios = load_scenarios(paths)
        chosen = [_find(scenarios, i) for i in scenario_ids]
        written = write_nuplan(chosen, out)
    except ScenarioError as e:
        _fail(str(e))
    for p in written:
        console.print(f"wrote {p}")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
