"""The ``nutruck`` command.  Each command is a thin wrapper over a library function of the package."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

app = typer.Typer(add_completion=False, no_args_is_help=True, help="nuTruck: closed-loop benchmark for planners on distributed electric-drive trucks.")
scenarios_app = typer.Typer(no_args_is_help=True, help="List and render scenarios.")
app.add_typer(scenarios_app, name="scenarios")
console = Console(width=None if sys.stdout.isatty() else 160)  # full rows when piped or logged


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}", markup=True, highlight=False)
    raise typer.Exit(1)


def _check_device(device: str) -> None:
    """Fail before any work on a torch device that does not exist here (``cuda`` without CUDA, a typo)."""
    import torch

    try:
        torch.empty(1, device=device)
    except (RuntimeError, AssertionError, ValueError) as e:
        _fail(f"--device {device!r} is not usable here: {str(e).splitlines()[0]}")


def _report_filter_errors(entries, consequence: str) -> None:
    """Print the scenarios whose feasibility filtering raised (no verdict; never cached), and ``consequence``."""
    from .benchmark.kept_list import filter_errors

    errors = filter_errors(entries)
    if errors:
        console.print(f"[yellow]the feasibility filter raised on {len(errors)} scenario(s); {consequence}:[/yellow]")
        for e in errors[:10]:
            console.print(f"  {e['id']}: {e['error']}", markup=False, highlight=False)
        if len(errors) > 10:
            console.print(f"  ... and {len(errors) - 10} more")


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


def _benchmark_scenarios(paths, scenario_ids, reassign_ego: int):
    """The scenarios a benchmark or filter command works on: every scenario under ``paths`` (default
    data/), plus up to ``reassign_ego`` re-assigned ones per scene, or only those named by ``scenario_ids``;
    and the source file of each (by id, for ``render-rollout``)."""
    from .scenario.io import DEFAULT_DATA, find_sources, read_source

    scenarios, files = [], {}
    for kind, p in find_sources(list(paths) if paths else [DEFAULT_DATA]):
        for s in read_source(kind, p):
            scenarios.append(s)
            files[s.id] = str(Path(p).resolve())
    if reassign_ego:
        from .scenario.reassign import reassigned_scenarios

        extra = [r for s in scenarios for r in reassigned_scenarios(s, max_per_scene=reassign_ego)]
        files.update({r.id: files[r.id.split("@")[0]] for r in extra if r.id.split("@")[0] in files})
        scenarios = scenarios + extra
    if scenario_ids:
        scenarios = [_find(scenarios, i) for i in scenario_ids]
        files.update({s.id: files[s.id.split("@")[0]] for s in scenarios if s.id not in files and s.id.split("@")[0] in files})
    return scenarios, {s.id: files.get(s.id) for s in scenarios}


CHALLENGE_HELP = "static | nonreactive | reactive | all (repeatable)."


@app.command("benchmark")
def benchmark(
    planner: str = typer.Option(..., "--planner", help="Planner name (nutruck.planning.PLANNERS)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A learned planner's policy file (carl: from `nutruck train carl`)."),
    planner_param: Optional[List[str]] = typer.Option(
        None, "--planner-param", help="KEY=VALUE overriding a parameter of the planner's section of nutruck/planning/planners.yaml "
                                      "(pdm-closed, e.g. simulate=det; repeatable)."),
    controller: Optional[str] = typer.Option(None, "--controller", help="Controller name (nutruck.control.CONTROLLERS); none for action planners."),
    controller_param: Optional[List[str]] = typer.Option(
        None, "--controller-param", help="KEY=VALUE overriding a parameter of nutruck/control/controllers.yaml (repeatable; lists comma-separated)."),
    challenge: List[str] = typer.Option(["all"], "--challenge", help=CHALLENGE_HELP),
    out: Path = typer.Option(..., "--out", help="Run directory (results.parquet, summary.md, rollouts/); rerun to resume."),
    scenario_ids: Optional[List[str]] = typer.Option(None, "--scenarios", help="Only these scenario ids (repeatable)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where to look (default: data/)."),
    reassign_ego: int = typer.Option(0, "--reassign-ego", min=0, help="Add up to N scenarios per scene by ego re-assignment."),
    no_filter: bool = typer.Option(False, "--no-filter", help="Run every scenario, not only the feasibility filter's kept list."),
    kept: Optional[Path] = typer.Option(None, "--kept", help="Kept list from `nutruck filter` (default: computed and cached in the run directory)."),
    vehicle: str = typer.Option("det", "--vehicle", help="det (the truck) or car (the nuPlan car reference)."),
    batch_size: int = typer.Option(64, "--batch-size", min=1, help="Scenarios simulated together."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Run batches on N Ray workers (default: this process, no Ray)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="An existing Ray cluster (with --workers)."),
    device: str = typer.Option("cpu", "--device", help="Torch device."),
    dtype: str = typer.Option("float32", "--dtype", help="float32 or float64 (nutruck.benchmark.runner.DTYPES)."),
    no_rollouts: bool = typer.Option(False, "--no-rollouts", help="Do not save the per-scenario rollouts."),
) -> None:
    """Simulate and score a planner (and controller) on the challenges; resumes an interrupted run."""
    from .benchmark.kept_list import apply_kept_list, cached_entries, read_kept_list
    from .benchmark.runner import DTYPES, RunConfigError, check_names, planner_options, run_benchmark
    from .control import ControllerConfigError
    from .control.config import parse_overrides
    from .datatypes import CHALLENGES, VEHICLES
    from .report.tables import write_summary
    from .scenario.schema import ScenarioError

    challenges = list(CHALLENGES) if "all" in challenge else challenge
    bad = [c for c in challenges if c not in CHALLENGES]
    if bad:
        _fail(f"unknown challenge {bad[0]!r}; choose from {', '.join(CHALLENGES)} or all")
    if ray_address and not workers:
        _fail("--ray-address needs --workers N")
    if vehicle not in VEHICLES:
        _fail(f"unknown vehicle {vehicle!r}; choose {' or '.join(VEHICLES)}")
    if dtype not in DTYPES:
        _fail(f"unknown dtype {dtype!r}; choose {' or '.join(DTYPES)}")
    try:
        overrides = parse_overrides(controller_param)
        options = planner_options(planner, checkpoint, parse_overrides(planner_param))
        check_names(planner, controller, vehicle, overrides, options)
    except KeyError as e:
        _fail(str(e.args[0]))
    except (ControllerConfigError, ValueError) as e:
        _fail(str(e))
    _check_device(device)
    try:
        scenarios, files = _benchmark_scenarios(paths, scenario_ids, reassign_ego)
        total = len(scenarios)
        if not no_filter:
            if kept is not None:
                entries, where = read_kept_list(kept), str(kept)
            else:
                console.print(f"feasibility filter over {total} scenarios (cached in {out / 'kept.json'})")
                entries, where = cached_entries(scenarios, out / "kept.json", batch_size, device), str(out / "kept.json")
                _report_filter_errors(entries, "they are left out of this run and filtered again next time")
            scenarios = apply_kept_list(scenarios, entries, where)
            console.print(f"{len(scenarios)} of {total} scenarios kept by the feasibility filter")
        if not scenarios:
            _fail("no scenario to run")
        run_info = {"data": [str(p) for p in paths] if paths else None, "reassign_ego": reassign_ego,
                    "sources": {s.id: files[s.id] for s in scenarios}}
        result = run_benchmark(
            planner, controller, challenges, scenarios, out, batch_size=batch_size, workers=workers,
            ray_address=ray_address, device=device, save_rollouts=not no_rollouts, vehicle=vehicle, dtype=dtype,
            run_info=run_info, console=console, controller_params=overrides, planner_options=options,
        )
    except (ScenarioError, RunConfigError, KeyError, ValueError) as e:
        _fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    if result.resumed:
        console.print(f"resumed: {result.resumed} finished (challenge, scenario) pairs found in {out}, {result.computed} computed now")
    summary = write_summary(out, planner, controller, result.summary, vehicle)
    console.print(summary.read_text(), markup=False, highlight=False, soft_wrap=True)
    console.print(f"wrote {out / 'results.parquet'} and {summary}")


@app.command("paper-tables")
def paper_tables_cmd(
    out: Path = typer.Option(..., "--out", help="Folder for the tables (Markdown, CSV, PNG) and their runs (runs/; rerun to resume)."),
    tables: Optional[List[str]] = typer.Option(None, "--table", help="Which tables (repeatable; default all: intro, main)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where to look (default: data/)."),
    reassign_ego: int = typer.Option(1000, "--reassign-ego", min=0, help="Re-assigned scenarios per scene in the 'reassigned' set (0: no such set)."),
    batch_size: int = typer.Option(64, "--batch-size", min=1, help="Scenarios simulated together."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Run batches on N Ray workers."),
    only: Optional[List[str]] = typer.Option(None, "--planner", help="Only the rows of these planners (repeatable: idm, pdm-closed, planr1, carl, expert)."),
    sets: Optional[List[str]] = typer.Option(None, "--set", help="Only these scenario sets (repeatable: kept, reassigned)."),
) -> None:
    """The paper's tables on the shipped scenes (the DET filter's kept set) and on the ego-reassigned scenarios."""
    from .benchmark.kept_list import apply_kept_list, cached_entries
    from .report.paper import paper_tables
    from .scenario.reassign import reassigned_scenarios
    from .scenario.schema import ScenarioError

    try:
        base, files = _benchmark_scenarios(paths, None, 0)
        extra = [r for s in base for r in reassigned_scenarios(s, max_per_scene=reassign_ego)] if reassign_ego else []
        console.print(f"feasibility filter over {len(base) + len(extra)} scenarios (cached in {out / 'kept.json'})")
        entries = cached_entries(base + extra, out / "kept.json")
        _report_filter_errors(entries, "they are left out of the tables and filtered again next time")
        chosen = {"kept": apply_kept_list(base, entries), "reassigned": apply_kept_list(extra, entries)}
        bad = [s for s in sets or [] if s not in chosen]
        if bad:
            _fail(f"unknown scenario set {bad[0]!r}; choose kept or reassigned")
        chosen = {k: v for k, v in chosen.items() if not sets or k in sets}
        for k, v in chosen.items():
            console.print(f"scenario set {k}: {len(v)} scenarios")
        run_info = {"data": [str(p) for p in paths] if paths else None, "reassign_ego": reassign_ego}
        written = paper_tables(out, chosen, tables, batch_size=batch_size, workers=workers, console=console, run_info=run_info,
                               planners=only)
    except (ScenarioError, KeyError, ValueError) as e:
        _fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))
    for p in written:
        if p.suffix == ".md":
            console.print(p.read_text(), markup=False, highlight=False, soft_wrap=True)
    for p in written:
        console.print(f"wrote {p}")


@app.command("filter")
def filter_cmd(
    out: Path = typer.Option(..., "--out", help="Kept list to write (.json or .csv)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where to look (default: data/)."),
    scenario_ids: Optional[List[str]] = typer.Option(None, "--scenarios", help="Only these scenario ids."),
    reassign_ego: int = typer.Option(0, "--reassign-ego", min=0, help="Add up to N scenarios per scene by ego re-assignment."),
    batch_size: int = typer.Option(64, "--batch-size", min=1, help="Scenarios filtered together."),
    device: str = typer.Option("cpu", "--device", help="Torch device."),
) -> None:
    """The DET feasibility filter: the truck on the expert's recorded path; drop the scenarios where it collides."""
    from .benchmark.kept_list import feasibility_entries, filter_errors, write_kept_list
    from .scenario.schema import ScenarioError

    if out.suffix not in (".json", ".csv"):
        _fail(f"{out}: the kept list is written as .json or .csv")
    _check_device(device)
    try:
        scenarios, _ = _benchmark_scenarios(paths, scenario_ids, reassign_ego)
    except ScenarioError as e:
        _fail(str(e))
    entries = feasibility_entries(scenarios, batch_size, device)
    verdicts = [e for e in entries if not e.get("error")]
    write_kept_list(verdicts, out)
    dropped = [e for e in verdicts if not e["kept"]]
    for e in dropped:
        console.print(f"dropped {e['id']}: {e['reason']}", markup=False, highlight=False)
    console.print(f"kept {len(verdicts) - len(dropped)} of {len(verdicts)} filtered scenarios; wrote {out}")
    if filter_errors(entries):
        _report_filter_errors(entries, f"{out} does not list them")
        _fail(f"the filter raised on {len(filter_errors(entries))} of {len(entries)} scenario(s)")


@app.command("render-rollout")
def render_rollout_cmd(
    run_dir: Path = typer.Argument(..., help="A benchmark run directory."),
    scenario_id: str = typer.Argument(..., help="Scenario id."),
    out: Path = typer.Option(..., "--out", help="Animation to write (.gif, or .mp4 where ffmpeg is installed)."),
    challenge: Optional[str] = typer.Option(None, "--challenge", help="Which challenge's rollout (default: the first saved)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Where the scenario's map is (default: as in the run's run.json)."),
    every: int = typer.Option(2, "--every", min=1, help="Draw every n-th planner step."),
) -> None:
    """Animate a saved rollout: map, agents, the truck with its planned trajectory, and its LTR over time."""
    from .benchmark.runner import RunConfigError, load_rollout, read_run_config
    from .report.rollout import render_rollout
    from .scenario.schema import ScenarioError

    try:
        info = read_run_config(run_dir)
        rollout = load_rollout(run_dir, scenario_id, challenge)
        data = paths or ([Path(p) for p in info["data"]] if info.get("data") else None)
        scenario = _find_lazy(data, scenario_id, None if paths else info.get("sources", {}).get(scenario_id))
    except (FileNotFoundError, ScenarioError, RunConfigError) as e:
        _fail(str(e))
    out.parent.mkdir(parents=True, exist_ok=True)
    render_rollout(rollout, scenario, out, every=every, title=f"{info['planner']} + {info.get('controller') or '-'}")
    console.print(f"wrote {out}")


def _find_lazy(paths, scenario_id: str, source_file: str | None = None):
    """The scenario ``scenario_id``: read from ``source_file`` when it is known, else the sources under
    ``paths`` one at a time until it is found."""
    from .scenario.io import DEFAULT_DATA, detect, find_sources, read_source
    from .scenario.schema import ScenarioError

    if source_file and Path(source_file).exists() and detect(Path(source_file)):
        candidates = [(detect(Path(source_file)), Path(source_file))]
    else:
        candidates = find_sources(list(paths) if paths else [DEFAULT_DATA])
    for kind, p in candidates:
        try:
            return _find(read_source(kind, p), scenario_id)
        except ScenarioError:  # not in this source
            continue
    return _find([], scenario_id)


@app.command("fidelity")
def fidelity_cmd(
    out: Path = typer.Option(..., "--out", help="Folder for fidelity.md, fidelity.csv and s_curve.png."),
    clips: int = typer.Option(124, "--clips", min=1, help="Number of sine-curve clips (batched in one rollout)."),
    duration: float = typer.Option(15.0, "--duration", help="Clip length, s (a multiple of 0.1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the clip signals."),
    ablation: bool = typer.Option(True, "--ablation/--no-ablation", help="Also one hi-fi reference per single effect."),
) -> None:
    """Prediction accuracy of the DET model (Euler, 100 Hz) against RK4 at 1 kHz and a higher-fidelity variant."""
    from .report.fidelity import markdown_table, write_fidelity
    from .vehicle.fidelity import run_fidelity

    try:
        result = run_fidelity(num_clips=clips, duration_s=duration, seed=seed, ablation=ablation)
    except ValueError as e:
        _fail(str(e))
    files = write_fidelity(result, out)
    for ref in ("rk4-1kHz", "hifi"):
        console.print(f"against {ref}:\n{markdown_table(result.table[ref])}")
    for p in files.values():
        console.print(f"wrote {p}")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()


train_app = typer.Typer(no_args_is_help=True, help="Train learned planners in nuTruck.")
app.add_typer(train_app, name="train")

PATTERNS = {"a12": "A12", "a4": "A4", "a2-fro": "A2-FRO", "a2-rwl": "A2-RWL"}


def _training_pool(base, reassign_ego: int):
    """The scenes ``base`` and up to ``reassign_ego`` ego-reassigned scenarios of each."""
    if not reassign_ego:
        return base
    from .scenario.reassign import reassigned_scenarios

    return base + [r for s in base for r in reassigned_scenarios(s, max_per_scene=reassign_ego)]


@train_app.command("carl")
def train_carl_cmd(
    pattern: str = typer.Option("a2-fro", "--pattern", help="Action pattern: a12 | a4 | a2-fro | a2-rwl."),
    obs: str = typer.Option("vector", "--obs", help="Observation: vector | raster."),
    steps: int = typer.Option(1_000_000, "--steps", min=1, help="Environment steps to train for (all slots counted)."),
    out: Path = typer.Option(..., "--out", help="Run folder (checkpoints/, train.csv, evals.csv, policy.pt, TensorBoard logs); rerun to resume."),
    seed: int = typer.Option(1, "--seed", help="Seeds the network, the sampling and the scenario windows."),
    num_envs: int = typer.Option(256, "--num-envs", min=1, help="Scenario slots stepped together (must divide the PPO batch of 4096)."),
    challenge: str = typer.Option("static", "--challenge", help="Training challenge: static | nonreactive | reactive."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Scenes to train on (default: data/)."),
    reassign_ego: int = typer.Option(1000, "--reassign-ego", min=0, help="Add up to N ego-reassigned scenarios per scene to the training pool."),
    eval_interval: int = typer.Option(10, "--eval-interval", min=0, help="Updates between evaluations on the kept shipped scenes (0: at the end only)."),
    hidden: int = typer.Option(256, "--hidden", min=8, help="Width of the network's MLPs (256: CaRL's)."),
    lr: float = typer.Option(2.5e-4, "--lr", help="Adam learning rate (annealed linearly to 0)."),
    device: str = typer.Option("cpu", "--device", help="Torch device."),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads (one is fastest on a small CPU: the steps are many small operations)."),
) -> None:
    """Train CaRL (PPO, Beta policy) with an action pattern in the batched DET environment; resumes an interrupted run."""
    from .benchmark.kept_list import feasible_scenarios
    from .learning.carl import train_carl
    from .scenario.schema import ScenarioError

    if pattern.lower() not in PATTERNS:
        _fail(f"unknown pattern {pattern!r}; choose from {', '.join(PATTERNS)}")
    if obs not in ("vector", "raster"):
        _fail(f"unknown observation {obs!r}; choose vector or raster")
    if challenge not in ("static", "nonreactive", "reactive"):
        _fail(f"training runs the static, nonreactive or reactive challenge, not {challenge!r}")
    _check_device(device)
    import torch

    torch.set_num_threads(threads)
    try:
        base, _ = _benchmark_scenarios(paths, None, 0)
        train_pool = _training_pool(base, reassign_ego)
        eval_set = feasible_scenarios(base)[0]
        console.print(f"training pool: {len(train_pool)} scenarios; evaluation: the {len(eval_set)} scenes the filter keeps (static)")
        train_carl(train_pool, eval_set, out, pattern=PATTERNS[pattern.lower()], obs=obs, challenge=challenge, steps=steps,
                   num_envs=num_envs, seed=seed, eval_interval=eval_interval, ppo={"hidden": hidden, "learning_rate": lr},
                   env_options={"device": device})
    except (ScenarioError, ValueError) as e:
        _fail(str(e))
    console.print(f"wrote {out / 'policy.pt'} (use: nutruck benchmark --planner carl --checkpoint {out / 'policy.pt'} ...)")


DEFAULT_VOCABULARY = Path(__file__).resolve().parents[1] / "checkpoints" / "planr1-tokens-1024.pt"


@train_app.command("planr1")
def train_planr1_cmd(
    stage: str = typer.Option(..., "--stage", help="il: imitation (stage 1, trains pred) | rl: closed-loop RL fine-tuning (stage 2, trains plan)."),
    out: Path = typer.Option(..., "--out", help="Run folder (checkpoints, TensorBoard logs, train.csv / log.jsonl); rerun to resume."),
    model: Optional[Path] = typer.Option(None, "--model", help="rl: the stage-1 model.pt, or a nuTruck / original Plan-R1 checkpoint."),
    vocab: Path = typer.Option(DEFAULT_VOCABULARY, "--vocab", help="Motion-token vocabulary (the original's file format)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Scenes to train on (default: data/)."),
    reassign_ego: int = typer.Option(1000, "--reassign-ego", min=0, help="Add up to N ego-reassigned scenarios per scene."),
    seed: int = typer.Option(1024, "--seed", help="Seeds the network, the sampling and the windows."),
    epochs: int = typer.Option(32, "--epochs", min=1, help="il: epochs (the original's 32)."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="il: windows per step."),
    minutes: Optional[float] = typer.Option(None, "--minutes", help="il: stop (after a checkpoint) after this much training time; rerun resumes."),
    hidden: int = typer.Option(128, "--hidden", min=8, help="il: hidden width (128: the original's)."),
    layers: int = typer.Option(6, "--layers", min=1, help="il: attention layers (6: the original's)."),
    heads: int = typer.Option(8, "--heads", min=1, help="il: attention heads (8: the original's)."),
    updates: int = typer.Option(100, "--updates", min=1, help="rl: RL updates."),
    scenes_per_update: int = typer.Option(4, "--scenes-per-update", min=1, help="rl: scenario windows per update (each run in a group of 4 copies)."),
    controller: str = typer.Option("ilqr", "--controller", help="rl: the tracking controller in the loop (ilqr | ilqr-s | pure-pursuit)."),
    challenge: str = typer.Option("nonreactive", "--challenge", help="rl: static | nonreactive | reactive."),
    rollover: bool = typer.Option(False, "--rollover", help="rl: multiply the reward by a no-rollover factor from the truck's LTR (off: the paper's)."),
    rollout: str = typer.Option("closed-loop", "--rollout",
                                help="rl: closed-loop (the DET and the controller in the simulation) | self-play (the original's token rollout)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Learning rate (il: 3e-4, rl: 4e-6, the original's)."),
    device: str = typer.Option("cpu", "--device", help="Torch device."),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads."),
) -> None:
    """Train Plan-R1 (docs/planr1.md): stage 1 by imitation of every recorded track, stage 2 by group-relative RL in the closed loop with the DET."""
    from .scenario.schema import ScenarioError

    if stage not in ("il", "rl"):
        _fail(f"unknown stage {stage!r}; choose il or rl")
    if stage == "rl" and model is None:
        _fail("--stage rl needs --model (the stage-1 model.pt or a Plan-R1 checkpoint)")
    if rollout not in ("closed-loop", "self-play"):
        _fail(f"unknown rollout {rollout!r}; choose closed-loop or self-play")
    if challenge not in ("static", "nonreactive", "reactive"):
        _fail(f"unknown challenge {challenge!r}; choose static, nonreactive or reactive")
    if not vocab.is_file():
        _fail(f"no vocabulary file {vocab}")
    _check_device(device)
    import torch

    from .planning.planr1.tokens import MotionVocabulary

    torch.set_num_threads(threads)
    try:
        pool = _training_pool(_benchmark_scenarios(paths, None, 0)[0], reassign_ego)
        console.print(f"training pool: {len(pool)} scenarios")
        vocabulary = MotionVocabulary.load(vocab)
        if stage == "il":
            from .learning.planr1_il import ILConfig, train_planr1_il
            from .planning.planr1.model import PlanR1Config

            cfg = ILConfig(epochs=epochs, batch_size=batch_size, seed=seed, time_budget_s=None if minutes is None else minutes * 60,
                           **({} if lr is None else {"lr": lr}))
            net = PlanR1Config(num_tokens=vocabulary.num_tokens, hidden_dim=hidden, num_attn_layers=layers, num_heads=heads)
            _, ev = train_planr1_il(pool, vocabulary, out, cfg, net, device=device)
            if ev:
                console.print("held out: " + ", ".join(f"{k} {v:.3f}" for k, v in ev.items()))
            console.print(f"wrote {out / 'model.pt'} (next: nutruck train planr1 --stage rl --model {out / 'model.pt'} --out DIR)")
        else:
            from .learning.planr1_rl import RLConfig, train_planr1_rl

            cfg = RLConfig(controller=controller, challenge=challenge, rollover=rollover, rollout=rollout,
                           **({} if lr is None else {"lr": lr}))
            train_planr1_rl(pool, model, vocabulary, out, updates=updates, scenes_per_update=scenes_per_update, config=cfg,
                            seed=seed, device=device)
            console.print(f"wrote {out / 'last.pt'} (use: nutruck benchmark --planner planr1 --checkpoint {out / 'last.pt'} --controller ilqr ...)")
    except (ScenarioError, ValueError) as e:
        _fail(str(e))


@train_app.command("planr1-vocab")
def train_planr1_vocab_cmd(
    out: Path = typer.Option(..., "--out", help="The vocabulary file (the original's format: {Vehicle, Pedestrian, Bicycle} -> (size, 3))."),
    size: int = typer.Option(1024, "--size", min=2, help="Tokens per agent type (the original's 1024)."),
    paths: Optional[List[Path]] = typer.Option(None, "--data", help="Scenes whose tracks make the vocabulary (default: data/)."),
    reassign_ego: int = typer.Option(1000, "--reassign-ego", min=0, help="Add up to N ego-reassigned scenarios per scene (each track counts once)."),
    seed: int = typer.Option(0, "--seed", help="Seeds the k-disks clustering."),
) -> None:
    """Build Plan-R1's motion-token vocabulary from the recorded tracks by k-disks clustering (docs/planr1.md, "Motion tokens")."""
    from .planning.planr1.vocabulary import build_vocabulary
    from .scenario.schema import ScenarioError

    try:
        vocabulary, report = build_vocabulary(_training_pool(_benchmark_scenarios(paths, None, 0)[0], reassign_ego), size=size, seed=seed)
    except (ScenarioError, ValueError) as e:
        _fail(str(e))
    out.parent.mkdir(parents=True, exist_ok=True)
    vocabulary.save(out)
    for name, n, eps, worst, mean in zip(("vehicle", "pedestrian", "bicycle"), report.samples, report.eps, report.max_error, report.mean_error):
        console.print(f"{name}: {n} motions, k-disk radius {eps:.3f} m, nearest token within {worst:.3f} m (mean {mean:.3f} m)")
    console.print(f"wrote {out}")


@app.command("train-curves")
def train_curves_cmd(
    runs: List[Path] = typer.Argument(..., help="Training run folders (each with evals.csv)."),
    out: Path = typer.Option(..., "--out", help="The figure (PNG)."),
) -> None:
    """EPAR, NRS and CLS-Safe against training steps for several runs (the paper's scaling figure)."""
    from .report.curves import plot_training_curves

    missing = [str(r) for r in runs if not (Path(r) / "evals.csv").is_file()]
    if missing:
        _fail(f"no evals.csv in {', '.join(missing)}")
    plot_training_curves(runs, out)
    console.print(f"wrote {out}")
