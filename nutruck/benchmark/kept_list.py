"""The kept list of the DET feasibility filter: which scenarios the benchmark runs, and why the others not.

The filter itself (the truck placed on the expert's recorded path with perfect tracking; a collision drops
the scenario) is :func:`nutruck.metrics.feasibility.feasibility`; this module runs it over many scenarios
in batches, writes the result as JSON or CSV, reads it back and applies it.

A kept list is one entry per scenario: ``{"id", "source", "kept", "reason"}``; ``reason`` is empty for a
kept scenario.  JSON files hold ``{"vehicle": "det", "scenarios": [entry, ...]}``; CSV files the columns
``id, source, kept, reason``.

A scenario whose filtering raises gets no verdict: its entry carries ``"error"`` (the exception) instead,
is never written to a kept list or a cache, and the callers report it.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from ..metrics.feasibility import feasibility
from ..scenario.batch import collate
from ..scenario.reassign import reassigned_scenarios
from ..scenario.schema import Scenario, ScenarioError
from ..sim.engine import expert_history


def _filter_batch(scenarios: list[Scenario], device: str) -> list[dict]:
    batch = collate(scenarios, device=device)
    keep, reasons = feasibility(expert_history(batch, vehicle="det"), batch)
    keep = [bool(k) for k in keep.tolist()]
    return [
        {"id": s.id, "source": s.metadata.source, "kept": k, "reason": "" if k else (r or "dropped by the feasibility filter")}
        for s, k, r in zip(scenarios, keep, reasons)
    ]


def feasibility_entries(scenarios: list[Scenario], batch_size: int = 64, device: str = "cpu", progress=None) -> list[dict]:
    """Run the feasibility filter over ``scenarios`` (in batches).  A batch that raises is filtered again one
    scenario at a time; a scenario whose filtering still raises gets an entry with ``"error"`` (not a
    verdict, see the module doc).  ``progress(n)`` is called after each batch."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    out: list[dict] = []
    for i in range(0, len(scenarios), batch_size):
        chunk = scenarios[i : i + batch_size]
        try:
            out += _filter_batch(chunk, device)
        except Exception:  # noqa: BLE001 - isolate the failing scenarios
            for s in chunk:
                try:
                    out += _filter_batch([s], device)
                except Exception as e:  # noqa: BLE001
                    out.append({"id": s.id, "source": s.metadata.source, "kept": False, "reason": "",
                                "error": f"{type(e).__name__}: {e}"})
        if progress:
            progress(len(chunk))
    return out


def filter_errors(entries) -> list[dict]:
    """The entries of ``entries`` (a list, or a dict by id) whose filtering raised."""
    return [e for e in (entries.values() if isinstance(entries, dict) else entries) if e.get("error")]


def write_kept_list(entries: list[dict], path: Path) -> None:
    """JSON (``.json``) or CSV (``.csv``) by the file's suffix.  Entries with an ``error`` are not verdicts and
    are refused."""
    path = Path(path)
    if filter_errors(entries):
        raise ValueError(f"{path}: a kept list holds verdicts only, not filter errors ({filter_errors(entries)[0]['id']})")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["id", "source", "kept", "reason"], lineterminator="\n")
        w.writeheader()
        for e in entries:
            w.writerow({k: e.get(k, "") for k in ("id", "source", "kept", "reason")})
        text = buf.getvalue()
    elif path.suffix == ".json":
        text = json.dumps({"vehicle": "det", "scenarios": entries}, indent=1) + "\n"
    else:
        raise ValueError(f"{path}: a kept list is .json or .csv")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def read_kept_list(path: Path) -> dict[str, dict]:
    """Entries by scenario id."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError(f"{path}: no such kept list (write one with `nutruck filter --out {path}`)")
    if path.suffix == ".csv":
        entries = []
        for r in csv.DictReader(path.read_text().splitlines()):
            if "id" not in r or "kept" not in r:
                raise ScenarioError(f"{path}: a kept-list CSV needs the columns id and kept")
            kept = r["kept"].strip().lower() in ("true", "1", "yes")
            entries.append({"id": r["id"], "source": r.get("source", ""), "kept": kept, "reason": r.get("reason", "")})
    else:
        try:
            data = json.loads(path.read_text())
            entries = data["scenarios"] if isinstance(data, dict) else data
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ScenarioError(f"{path}: not a kept list ({e})") from e
    return {e["id"]: e for e in entries}


def feasible_scenarios(base: list[Scenario], reassign_per_scene: int = 0, batch_size: int = 64) -> tuple[list[Scenario], list[Scenario]]:
    """The scenarios of ``base`` the filter keeps, and the kept ego-reassigned ones (up to ``reassign_per_scene``
    per scene; none for 0): the scenario sets of the tuning scripts, filtered without a cache."""
    extra = [r for s in base for r in reassigned_scenarios(s, max_per_scene=reassign_per_scene)] if reassign_per_scene else []
    kept = {e["id"] for e in feasibility_entries(base + extra, batch_size) if e["kept"]}
    return [s for s in base if s.id in kept], [s for s in extra if s.id in kept]


def cached_entries(scenarios: list[Scenario], cache: Path, batch_size: int = 64, device: str = "cpu", progress=None) -> dict[str, dict]:
    """The kept list of ``scenarios``, reading ``cache`` and filtering only the scenarios it lacks.  Only
    verdicts are cached: the entries of scenarios whose filtering raised are returned (with ``error``) but
    not written, so a later call filters them again."""
    known = read_kept_list(cache) if Path(cache).exists() else {}
    # caches written before errors were kept apart recorded them as drops: filter those scenarios again
    known = {i: e for i, e in known.items() if not str(e.get("reason", "")).startswith("filter error:")}
    missing = [s for s in scenarios if s.id not in known]
    if missing:
        new = feasibility_entries(missing, batch_size, device, progress)
        verdicts = [e for e in new if not e.get("error")]
        if verdicts:
            write_kept_list(list(known.values()) + verdicts, cache)
        known.update({e["id"]: e for e in new})
    return known


def apply_kept_list(scenarios: list[Scenario], entries: dict[str, dict], source: str = "the kept list") -> list[Scenario]:
    """The kept scenarios (not those whose filtering raised); a scenario the list does not mention is an
    error (the list is for other data)."""
    missing = [s.id for s in scenarios if s.id not in entries]
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ScenarioError(f"{source} has no entry for {', '.join(missing[:3])}{more}; rerun `nutruck filter` on this data")
    return [s for s in scenarios if entries[s.id]["kept"]]
