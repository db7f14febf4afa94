"""The benchmark runner: scenarios in, per-scenario rows and the per-challenge summary out, resumable and scalable.

``run_benchmark`` splits the scenarios into batches, simulates and scores each batch (one process, or Ray
workers), and writes as it goes:

* ``out_dir/run.json``: the run's configuration (planner, controller, vehicle, dtype, challenges, data
  paths) and what produced it (nuTruck commit, torch version, CPU, threads, the fast kernels in use);
  a later call with the same ``out_dir`` must use the same planner, controller, vehicle and dtype;
* ``out_dir/results/<challenge>-<first id>-<n>.parquet``: one file per finished batch, written atomically.
  These parts are the run's record: on a rerun every (challenge, scenario) pair found in them is skipped;
* ``out_dir/results.parquet``: every part merged, written at the end of each call;
* ``out_dir/rollouts/<challenge>/<safe id>.npz``: one compact rollout per scenario (for render-rollout);

The per-challenge summary (CLS, CLS-Safe, NRS, EPAR) is returned with the rows; the Markdown table of the
paper's layout is written by :func:`nutruck.report.tables.write_summary` (``summary.md``).

A scenario that fails (an exception inside its batch, NaN from the planner or in its metrics) becomes a row
with ``failed = True`` and its reason; when a batch raises, its scenarios are rerun one by one so that only
the failing ones fail.  ``KeyboardInterrupt`` is not a failure: it stops the run, and the finished batches
stay on disk for the next call.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import torch

from .. import _kernels
from ..control import build_controller
from ..datatypes import CHALLENGES, VEHICLES
from ..datatypes.interfaces import ActionPlanner
from ..metrics import ZERO_WHEN_FAILED, compute_metrics, summarize
from ..planning import PLANNERS
from ..scenario.batch import collate
from ..scenario.common import read_table_file
from ..scenario.schema import Scenario
from ..sim.engine import simulate

ID_COLUMNS = ("scenario_id", "source", "challenge", "planner", "controller", "vehicle")
STATUS_COLUMNS = ("failed", "failure", "batch_wall_s", "batch_size")
DTYPES = ("float32", "float64")
"""The float types a run may simulate in (``--dtype``)."""


@dataclass
class BenchmarkResult:
    """What one call of :func:`run_benchmark` leaves: the rows of the requested scenarios and the summary."""

    out_dir: Path
    rows: pd.DataFrame
    """One row per requested (challenge, scenario), computed now or found from an earlier call."""
    summary: dict[str, dict[str, float]]
    """Per challenge: CLS, CLS-Safe, NRS, EPAR (x100), scenarios, failed."""
    config: dict
    """The run's ``run.json``."""
    computed: int = 0
    """(challenge, scenario) pairs simulated by this call."""
    resumed: int = 0
    """Pairs found finished in ``out_dir`` and not recomputed."""


class RunConfigError(ValueError):
    """``out_dir`` holds a run with another planner, controller, vehicle or dtype, or a broken ``run.json``."""


# ----------------------------------------------------------------------------------------------------------
# names and files


def safe_id(scenario_id: str) -> str:
    """A file-name-safe form of a scenario id (unchanged when already safe, else with a short hash)."""
    s = re.sub(r"[^A-Za-z0-9._-]", "_", scenario_id)
    if s != scenario_id or s.startswith("."):
        s = f"{s.lstrip('.')}-{hashlib.sha1(scenario_id.encode()).hexdigest()[:8]}"
    return s


def rollout_path(run_dir: Path, challenge: str, scenario_id: str) -> Path:
    return Path(run_dir) / "rollouts" / challenge / f"{safe_id(scenario_id)}.npz"


def _atomic_write_bytes(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` then rename, so that an interrupted write leaves no partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ----------------------------------------------------------------------------------------------------------
# run.json: one planner / controller / vehicle / dtype per run directory, and what produced it

RUN_KEYS = ("planner", "planner_options", "controller", "controller_params", "vehicle", "dtype")
"""What every row of a run directory shares; a later call with other values is refused."""


def _jsonable(values: dict) -> dict:
    """Parameter values as JSON keeps them (tuples as lists), so that a stored run compares equal."""
    return json.loads(json.dumps(values))


def provenance() -> dict:
    """What produces a run: the nuTruck commit (with ``+dirty`` for uncommitted changes; ``None`` outside a git
    checkout), the torch and Python versions, the CPU, torch's thread count, and whether the C kernels are
    built and enabled (``nutruck`` falls back to its torch code without them; :func:`run_benchmark` adds the
    calls each kernel took)."""
    root = Path(__file__).resolve().parents[2]

    def git(*args):
        try:
            r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit and git("status", "--porcelain", "--untracked-files=no"):
        commit += "+dirty"
    return {"nutruck_commit": commit, "torch": torch.__version__, "python": platform.python_version(), "cpu": _cpu_name(),
            "threads": torch.get_num_threads(), "kernels": _kernels.status()}


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _check_run_config(out_dir: Path, config: dict) -> dict:
    """Create ``run.json`` or check it against ``config``; new challenges are added to the stored list, and the
    provenance of every call is appended to ``calls``."""
    path = out_dir / "run.json"
    if path.exists():
        stored = read_run_config(out_dir)
        stored.setdefault("dtype", "float32")  # run directories written before the dtype was recorded
        stored.setdefault("controller_params", config["controller_params"])  # ... and before the controller parameters
        stored.setdefault("planner_options", {})  # ... and before planners took options (a checkpoint)
        for key in RUN_KEYS:
            if stored.get(key) != config[key]:
                raise RunConfigError(
                    f"{out_dir} holds a run with {key} = {stored.get(key)!r}, not {config[key]!r}; "
                    "use another --out directory (results of different runs are never mixed)"
                )
        merged = dict(stored)
        merged["challenges"] = [c for c in CHALLENGES if c in set(stored.get("challenges", [])) | set(config["challenges"])]
        for key in ("data", "reassign_ego"):
            if config.get(key) is not None:
                merged[key] = config[key]
        if config.get("sources"):
            merged["sources"] = {**stored.get("sources", {}), **config["sources"]}
    else:
        merged = dict(config)
    merged["calls"] = list(merged.get("calls", [])) + [{"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **provenance()}]
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(path, lambda p: p.write_text(json.dumps(merged, indent=2) + "\n"))
    return merged


def read_run_config(run_dir: Path) -> dict:
    """The run's ``run.json``; a missing file is ``FileNotFoundError``, an unreadable one ``RunConfigError``
    (both naming the file)."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: no run.json (not a benchmark run directory)")
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunConfigError(f"{path}: cannot read the run's configuration ({e}); repair or delete it") from e
    if not isinstance(config, dict) or "planner" not in config:
        raise RunConfigError(f"{path}: not a benchmark run configuration (no planner)")
    return config


# ----------------------------------------------------------------------------------------------------------
# one batch: simulate, score, turn into rows and rollouts (runs in the driver or in a Ray worker)


def _build_planner(name: str, options: dict | None = None):
    if name not in PLANNERS:
        raise KeyError(f"unknown planner {name!r}; known: {', '.join(sorted(PLANNERS))}")
    entry = PLANNERS[name]
    kwargs = {k: v for k, v in (options or {}).items() if k != "sha256"}
    return entry(**kwargs) if callable(entry) else entry


def planner_options(planner: str, checkpoint: str | Path | None = None, params: dict | None = None) -> dict:
    """The planner's options as a run stores them: a learned planner's checkpoint path and the SHA-256 of its file
    (a run directory never mixes the results of two policies), and ``params``, the ``--planner-param`` overrides of
    the planner's ``planners.yaml`` section (keyword arguments of its constructor, e.g. ``pdm-closed``'s
    ``simulate=det``)."""
    out = dict(params or {})
    if checkpoint is None:
        return out
    path = Path(checkpoint).resolve()
    if not path.is_file():
        raise ValueError(f"{checkpoint}: no such checkpoint file")
    return {**out, "checkpoint": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def check_names(planner: str, controller: str | None, vehicle: str = "det", controller_params: dict | None = None,
                options: dict | None = None) -> dict:
    """Fail before the run (not once per scenario) on a planner or controller that does not exist, a controller
    for the other vehicle, or a controller parameter that does not exist or has a bad value, and on planner
    options the planner refuses (a learned planner without its checkpoint, or a bad one).  Returns the
    controller's parameters in use (``{}`` for none)."""
    if planner not in PLANNERS:
        raise KeyError(f"unknown planner {planner!r}; known: {', '.join(sorted(PLANNERS))}")
    if options or getattr(PLANNERS[planner], "needs_options", False):
        try:
            built = _build_planner(planner, options)  # raises ValueError on a missing or bad checkpoint or parameter
        except TypeError as e:
            raise ValueError(f"planner {planner!r} does not take the options {sorted(options or {})}: {e}") from e
        if isinstance(built, ActionPlanner) and controller is not None:
            raise ValueError(f"planner {planner!r} drives the wheels itself (pattern {built.pattern}); pass no --controller")
        if isinstance(built, ActionPlanner) and vehicle != "det":
            raise ValueError(f"planner {planner!r} drives the DET's wheels; it cannot run --vehicle {vehicle}")
    if controller is None:
        if controller_params:
            raise ValueError("controller parameters given without a controller")
        return {}
    ctl = build_controller(controller, controller_params)  # raises on an unknown name or parameter
    if getattr(ctl, "vehicle", None) not in (None, vehicle):
        raise ValueError(f"controller {controller!r} drives the {ctl.vehicle}, not the {vehicle} (--vehicle {ctl.vehicle})")
    params = getattr(ctl, "params", None) or getattr(ctl, "gains", None)
    return dataclasses.asdict(params) if params is not None else {}


def _to_numpy(v) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().to("cpu", torch.float64).numpy()
    return np.asarray(v, dtype=np.float64)


def _simulate_and_score(scenarios: list[Scenario], spec: dict) -> tuple[dict[str, np.ndarray], object]:
    """Simulate one batch and compute its metrics: ``{metric: (B,) float64}`` and the SimHistory."""
    batch = collate(scenarios, dtype=getattr(torch, spec.get("dtype", "float32")), device=spec["device"])
    planner = _build_planner(spec["planner"], spec.get("planner_options"))
    controller = build_controller(spec["controller"], spec.get("controller_params")) if spec["controller"] else None
    history = simulate(batch, planner, controller, challenge=spec["challenge"], vehicle=spec["vehicle"])
    metrics = {k: _to_numpy(v) for k, v in compute_metrics(history, batch).items()}
    for k, v in metrics.items():
        if v.shape != (len(scenarios),):
            raise ValueError(f"metric {k!r} has shape {v.shape}, expected ({len(scenarios)},)")
    return metrics, history


def _rollout_arrays(history, i: int) -> dict[str, np.ndarray]:
    """Scenario ``i`` of a SimHistory, cut to its own window, float32 (positions local to ``origin``)."""
    valid = history.sample_valid[i].cpu().numpy().astype(bool)
    n = int(valid.sum()) if valid.any() else 1
    sub_valid = history.substep_valid[i].cpu().numpy().astype(bool)
    s = int(sub_valid.sum())
    agent_valid = history.agent_valid[i, :, :n].cpu().numpy().astype(bool)
    seen = agent_valid.any(1)

    def f32(t):
        return t[i].detach().cpu().numpy().astype(np.float32)

    return {
        "origin": np.asarray(history.origin[i], np.float64),
        "dt": np.float64(history.dt),
        "substeps": np.int64(history.substeps),
        "vehicle": np.str_(history.vehicle),
        "ego_xy": f32(history.ego_xy)[:n],
        "ego_heading": f32(history.ego_heading)[:n],
        "ego_vel": f32(history.ego_vel)[:n],
        "ego_accel": f32(history.ego_accel)[:n],
        "ego_size": f32(history.ego_size),
        "control": f32(history.control)[: n - 1],
        "plan": f32(history.plan)[: n - 1],
        "agent_xy": f32(history.agent_xy)[seen, :n],
        "agent_heading": f32(history.agent_heading)[seen, :n],
        "agent_size": f32(history.agent_size)[seen, :n],
        "agent_type": history.agent_type[i].cpu().numpy()[seen].astype(np.int8),
        "agent_valid": agent_valid[seen],
        "ltr": f32(history.ltr)[:s],
        "wheel_load": f32(history.wheel_load)[:s],
    }


def _rows(scenarios, spec, metrics, history, wall: float) -> tuple[list[dict], dict[str, dict]]:
    rows, rollouts = [], {}
    failed = np.zeros(len(scenarios), bool)
    for flags in (history.failed, metrics.pop("failed", None)):
        if flags is not None:
            failed |= _to_numpy(flags).astype(bool)
    for i, s in enumerate(scenarios):
        row = _base_row(s, spec)
        values = {k: float(v[i]) for k, v in metrics.items()}
        if "epar" not in values and "ego_progress_along_expert_route" in values:
            values["epar"] = values["ego_progress_along_expert_route"]
        reason = ""
        if failed[i]:
            reason = (history.failure[i] if i < len(history.failure) else "") or "the simulation stopped with an error"
        else:
            bad = [k for k, v in values.items() if math.isnan(v)]
            if bad:
                reason = "NaN in metrics: " + ", ".join(sorted(bad))
        if reason:
            values = {k: (0.0 if k in ZERO_WHEN_FAILED else math.nan) for k in values}
        row.update(values)
        row.update(failed=bool(reason), failure=reason, batch_wall_s=wall, batch_size=len(scenarios))
        rows.append(row)
        if spec["save_rollouts"] and not reason:
            rollouts[s.id] = _rollout_arrays(history, i)
    return rows, rollouts


def _base_row(s: Scenario, spec: dict) -> dict:
    return {
        "scenario_id": s.id, "source": s.metadata.source, "challenge": spec["challenge"],
        "planner": spec["planner"], "controller": spec["controller"] or "", "vehicle": spec["vehicle"],
    }


def _failed_row(s: Scenario, spec: dict, reason: str, wall: float) -> dict:
    row = _base_row(s, spec)
    row.update({k: 0.0 for k in ZERO_WHEN_FAILED})
    row.update(failed=True, failure=reason, batch_wall_s=wall, batch_size=1)
    return row


def _describe(e: Exception) -> str:
    frame = traceback.extract_tb(e.__traceback__)[-1] if e.__traceback__ else None
    where = f" ({Path(frame.filename).name}:{frame.lineno})" if frame else ""
    return f"{type(e).__name__}: {e}{where}"


def run_batch(scenarios: list[Scenario], spec: dict) -> tuple[list[dict], dict[str, dict]]:
    """Rows and rollouts of one batch; a batch that raises is rerun scenario by scenario.

    ``spec`` holds planner, controller, challenge, vehicle, device, dtype, save_rollouts.  Only ``Exception`` is
    caught: KeyboardInterrupt and SystemExit stop the run.
    """
    t0 = time.perf_counter()
    try:
        metrics, history = _simulate_and_score(scenarios, spec)
        return _rows(scenarios, spec, metrics, history, time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - isolate below
        if len(scenarios) == 1:
            return [_failed_row(scenarios[0], spec, _describe(e), time.perf_counter() - t0)], {}
    rows, rollouts = [], {}
    for s in scenarios:
        r, ro = run_batch([s], spec)
        rows += r
        rollouts.update(ro)
    return rows, rollouts


def _ray_batch(scenarios: list[Scenario], spec: dict):
    """The Ray task: one torch thread per worker (the workers already share the cores)."""
    torch.set_num_threads(1)
    return run_batch(scenarios, spec)


# ----------------------------------------------------------------------------------------------------------
# results on disk


def _part_path(out_dir: Path, challenge: str, scenarios: list[Scenario]) -> Path:
    key = hashlib.sha1("\n".join(s.id for s in scenarios).encode()).hexdigest()[:10]
    return out_dir / "results" / f"{challenge}-{safe_id(scenarios[0].id)[:60]}-{len(scenarios)}-{key}.parquet"


def _write_batch(out_dir: Path, challenge: str, scenarios: list[Scenario], rows: list[dict], rollouts: dict) -> None:
    """Rollouts first, then the part file: a part on disk means the whole batch is saved."""
    for sid, arrays in rollouts.items():
        _atomic_write_bytes(rollout_path(out_dir, challenge, sid), lambda p, a=arrays, sid=sid: _save_npz(p, sid, challenge, a))
    frame = pd.DataFrame(rows)
    _atomic_write_bytes(_part_path(out_dir, challenge, scenarios), lambda p: frame.to_parquet(p, engine="pyarrow", index=False))


def _save_npz(path: Path, scenario_id: str, challenge: str, arrays: dict) -> None:
    with open(path, "wb") as fh:
        np.savez_compressed(fh, scenario_id=np.str_(scenario_id), challenge=np.str_(challenge), **arrays)


def load_rollout(run_dir: Path, scenario_id: str, challenge: str | None = None) -> dict[str, np.ndarray]:
    """One saved rollout as a dict of arrays (see ``_rollout_arrays``); ``challenge`` defaults to the first
    challenge that has one."""
    names = [challenge] if challenge else list(CHALLENGES)
    for c in names:
        p = rollout_path(run_dir, c, scenario_id)
        if p.exists():
            with np.load(p) as z:
                return {k: z[k] for k in z.files}
    where = f" in challenge {challenge!r}" if challenge else ""
    raise FileNotFoundError(f"{run_dir}: no rollout of {scenario_id!r}{where} (was it run with save_rollouts, or did it fail?)")


def read_results(out_dir: Path) -> pd.DataFrame:
    """Every row found in ``out_dir/results/*.parquet`` (the last one wins for a repeated pair); a part that
    cannot be read is a ``RunConfigError`` naming it."""
    parts = sorted((Path(out_dir) / "results").glob("*.parquet"), key=lambda p: p.stat().st_mtime)
    frames = []
    for p in parts:
        try:
            frames.append(read_table_file(p))
        except (OSError, pa.ArrowException, ValueError) as e:
            raise RunConfigError(f"{p}: cannot read this batch's results ({type(e).__name__}: {e}); delete the file "
                                 "to compute its batch again") from e
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame(columns=list(ID_COLUMNS) + list(STATUS_COLUMNS))
    df = pd.concat(frames, ignore_index=True)
    return df.drop_duplicates(["challenge", "scenario_id"], keep="last").reset_index(drop=True)


def _ordered_columns(df: pd.DataFrame) -> pd.DataFrame:
    head = [c for c in ID_COLUMNS if c in df]
    tail = [c for c in STATUS_COLUMNS if c in df]
    headline = [c for c in ("score", "cls_safe", "nrs", "epar", "max_ltr", "mean_ltr", "rollover") if c in df]
    rest = sorted(c for c in df if c not in set(head) | set(tail) | set(headline))
    return df[head + headline + rest + tail]


# ----------------------------------------------------------------------------------------------------------
# the summary


def summarize_rows(rows: pd.DataFrame, challenges: list[str]) -> dict[str, dict[str, float]]:
    """Per challenge, :func:`nutruck.metrics.summarize` of its rows: CLS, CLS-Safe, NRS, EPAR (x100 means
    over every requested scenario, a failed one counting 0), ``scenarios`` and ``failed``."""
    rows = rows.copy()
    for col in ("score", "cls_safe", "nrs", "ego_progress_along_expert_route"):  # absent when every row failed
        if col not in rows:
            rows[col] = math.nan
    return {c: summarize(rows[rows["challenge"] == c].reset_index(drop=True)) for c in challenges if (rows["challenge"] == c).any()}


# ----------------------------------------------------------------------------------------------------------
# the run


def _batches(items: list, size: int) -> list[list]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def run_benchmark(
    planner: str,
    controller: str | None,
    challenges: list[str],
    scenarios: list[Scenario],
    out_dir: Path,
    batch_size: int = 64,
    workers: int | None = None,
    ray_address: str | None = None,
    device: str = "cpu",
    save_rollouts: bool = True,
    progress: bool = True,
    vehicle: str = "det",
    dtype: str = "float32",
    run_info: dict | None = None,
    console=None,
    controller_params: dict | None = None,
    planner_options: dict | None = None,
) -> BenchmarkResult:
    """Simulate and score every (challenge, scenario) pair not yet finished in ``out_dir``.

    ``workers=N`` runs batches as Ray tasks (``ray.init(address=ray_address)``, or a local Ray with N CPUs);
    without it everything runs in this process and Ray is never imported.  ``run_info`` (data paths,
    re-assignment) is stored in ``run.json`` for ``render-rollout``; ``controller_params`` overrides the
    controller's parameters of ``controllers.yaml`` (the values in use go to ``run.json``).  Returns the rows of the requested
    pairs and their summary (:func:`nutruck.report.tables.write_summary` turns it into ``summary.md``).
    """
    out_dir = Path(out_dir)
    unknown = [c for c in challenges if c not in CHALLENGES]
    if unknown:
        raise ValueError(f"unknown challenge(s) {unknown}; choose from {', '.join(CHALLENGES)}")
    challenges = [c for c in CHALLENGES if c in challenges]
    ids = [s.id for s in scenarios]
    dup = sorted(i for i, n in Counter(ids).items() if n > 1)
    if dup:
        raise ValueError(f"duplicate scenario ids: {dup[:5]}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1 (or None: no Ray), got {workers}")
    if ray_address and not workers:
        raise ValueError("ray_address needs workers")
    if vehicle not in VEHICLES:
        raise ValueError(f"unknown vehicle {vehicle!r}; choose {' or '.join(VEHICLES)}")
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; choose {' or '.join(DTYPES)}")
    options = _jsonable(planner_options or {})
    used = check_names(planner, controller, vehicle, controller_params, options)
    config = {"planner": planner, "planner_options": options, "controller": controller, "controller_params": _jsonable(used), "vehicle": vehicle,
              "dtype": dtype, "challenges": challenges, **(run_info or {})}
    stored = _check_run_config(out_dir, config)

    done = read_results(out_dir)
    finished = set(zip(done["challenge"], done["scenario_id"]))
    tasks = []
    for c in challenges:
        pending = [s for s in scenarios if (c, s.id) not in finished]
        spec = {"planner": planner, "planner_options": options, "controller": controller,
                "controller_params": dict(controller_params or {}), "challenge": c,
                "vehicle": vehicle, "device": device, "dtype": dtype, "save_rollouts": save_rollouts}
        tasks += [(spec, b) for b in _batches(pending, batch_size)]
    total = len(scenarios) * len(challenges)
    resumed = total - sum(len(b) for _, b in tasks)

    before = _kernels.taken()
    with _progress(progress, total, resumed, console) as advance:
        if workers:
            _run_ray(tasks, out_dir, workers, ray_address, advance)
        else:
            for spec, b in tasks:
                rows, rollouts = run_batch(b, spec)
                _write_batch(out_dir, spec["challenge"], b, rows, rollouts)
                advance(len(b), rows)
    # which C kernels this call's scenarios ran through (in this process; Ray workers count their own)
    stored["calls"][-1]["kernels_taken"] = "in Ray workers" if workers else dict(_kernels.taken() - before)
    _atomic_write_bytes(out_dir / "run.json", lambda p: p.write_text(json.dumps(stored, indent=2) + "\n"))

    everything = _ordered_columns(read_results(out_dir))
    _atomic_write_bytes(out_dir / "results.parquet", lambda p: everything.to_parquet(p, engine="pyarrow", index=False))
    wanted = set((c, i) for c in challenges for i in ids)
    mine = everything[[(c, i) in wanted for c, i in zip(everything["challenge"], everything["scenario_id"])]].reset_index(drop=True)
    summary = summarize_rows(mine, challenges)
    return BenchmarkResult(out_dir, mine, summary, stored, computed=total - resumed, resumed=resumed)


def _run_ray(tasks, out_dir: Path, workers: int, ray_address: str | None, advance) -> None:
    """Batches as Ray tasks, at most ``2 * workers`` in flight, written by the driver as they finish."""
    try:
        import ray
    except ImportError as e:  # pragma: no cover - ray is an optional dependency
        raise ImportError("workers need Ray: pip install 'nutruck[ray]'") from e
    started = False
    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address, log_to_driver=False)
        else:
            # Ray itself sets OMP_NUM_THREADS to the task's num_cpus (1) in workers that do not set it
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_batch)
        queue = list(tasks)
        flight = {}
        while queue or flight:
            while queue and len(flight) < 2 * workers:
                spec, b = queue.pop(0)
                flight[remote.remote(b, spec)] = (spec, b)
            ready, _ = ray.wait(list(flight), num_returns=1)
            for ref in ready:
                spec, b = flight.pop(ref)
                try:
                    rows, rollouts = ray.get(ref)
                except ray.exceptions.RayError as e:  # the worker itself died (memory, a crash): isolate
                    if len(b) > 1:
                        queue[:0] = [(spec, [s]) for s in b]
                        continue
                    rows, rollouts = [_failed_row(b[0], spec, f"Ray worker: {type(e).__name__}: {str(e).splitlines()[0]}", 0.0)], {}
                _write_batch(out_dir, spec["challenge"], b, rows, rollouts)
                advance(len(b), rows)
    finally:
        if started:
            ray.shutdown()


class _progress:
    """A rich progress bar over scenarios x challenges (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, done: int, console=None):
        self.enabled, self.total, self.done, self.console = enabled, total, done, console
        self.failed = 0

    def __enter__(self):
        if not self.enabled:
            return lambda n, rows: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("[bold]benchmark"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[failed]} failed"),
            TimeElapsedColumn(), TimeRemainingColumn(), console=self.console,
        )
        self.bar.__enter__()
        self.task = self.bar.add_task("run", total=self.total, completed=self.done, failed=0)

        def advance(n: int, rows: list[dict]) -> None:
            self.failed += sum(bool(r["failed"]) for r in rows)
            self.bar.update(self.task, advance=n, failed=self.failed)

        return advance

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False
