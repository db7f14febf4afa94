"""Every parity run of docs/parity.md, from the nuPlan logs to the tables: ``run_all.py --devkit-python PY --out DIR``.

Steps (each skipped when its output exists, unless ``--force``):

1. the logs, with nuTruck's writer (``write_logs.py``): ``DIR/logs/<set>`` for the sets the variants use;
2. every variant of :data:`VARIANTS` on the devkit side (``devkit_side.py``, run with ``PY``, the devkit's venv)
   -> ``DIR/devkit/<variant>.json``, and on nuTruck's (``nutruck_side.py``, this interpreter, nuTruck's venv)
   -> ``DIR/nutruck/<variant>.json``;
3. the comparison of each pair (``compare.py``): ``DIR/compare/<variant>.json``; a variant whose comparison
   fails makes the run fail;
4. the check that the unmodified devkit runs what ``nutruck convert`` writes of every shipped scene
   (``devkit_check.sh``);
5. the files the tests read (``compact.py`` -> ``tests/data/parity/``) and the tables of docs/parity.md
   (``gen_tables.py``), rewritten in place.

``--only NAME...`` runs only those variants (and skips steps 4 and 5 unless they are named: ``check``,
``tables``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


@dataclass(frozen=True)
class Variant:
    name: str
    logs: str
    """The log set (write_logs.py): nuscenes, speed, ego-future or straight."""
    devkit: tuple[str, ...]
    """devkit_side.py options."""
    nutruck: tuple[str, ...] = ()
    """nutruck_side.py options; ``--replay`` is added for variants that replay the devkit's ego."""
    replay: bool = False
    compare: tuple[str, ...] = ()
    """compare.py options."""
    title: str = ""
    tags: tuple[str, ...] = field(default=())


VARIANTS = (
    Variant("playback", "nuscenes", (), ("--offset", "0"), title="log playback"),
    Variant("shift+1.5", "nuscenes", ("--offset", "1.5"), ("--offset", "1.5"), title="shifted 1.5 m"),
    Variant("shift-1.5", "nuscenes", ("--offset", "-1.5"), ("--offset", "-1.5"), title="shifted -1.5 m"),
    Variant("shift+3.5", "nuscenes", ("--offset", "3.5"), ("--offset", "3.5"), title="shifted 3.5 m"),
    Variant("speed-playback", "speed", (), ("--offset", "0"), title="speed limits, log playback"),
    Variant("speed-shift-1.5", "speed", ("--offset", "-1.5"), ("--offset", "-1.5"), title="speed limits, shifted -1.5 m"),
    Variant("playback-float32", "nuscenes", (), ("--offset", "0", "--float32"), title="log playback, float32",
            tags=("reuses:playback",)),
    Variant("faster3", "nuscenes", ("--speed-factor", "3"), replay=True, title="ego 3x the expert's path (replayed)"),
    Variant("straight-faster3", "straight", ("--speed-factor", "3"), replay=True,
            title="straight road, ego 3x the expert's path (replayed)"),
    Variant("log_future-two_stage", "nuscenes", ("--planner", "log_future", "--controller", "two_stage"), replay=True,
            title="LogFuturePlanner + two-stage controller (replayed)"),
    Variant("lqr-ego-future", "ego-future", ("--planner", "log_future", "--controller", "two_stage"),
            ("--closed-loop", "log-future:lqr"), compare=("--pos-tol", "1e-3"),
            title="nuTruck's LQR tracker + bicycle vs the two-stage controller, both behind the log future (own closed loops)"),
    Variant("lqr-plain", "nuscenes", ("--planner", "log_future", "--controller", "two_stage"),
            ("--closed-loop", "log-future:lqr"), compare=("--pos-tol", "1e-3"), tags=("reuses:log_future-two_stage",),
            title="the same on the plain logs (the log's end within the planner's 8 s)"),
    Variant("idm-two_stage", "nuscenes", ("--planner", "idm", "--controller", "two_stage"), replay=True,
            title="IDM planner + two-stage controller (replayed)"),
)
"""Every comparison of docs/parity.md.  ``replay``: nuTruck scores the devkit's own ego trajectory
(``nutruck_side.py --replay``); otherwise nuTruck plays the log back itself and applies the same shift."""

COMPACT = {"log_future-two_stage": "devkit_log_future_two_stage.json", "idm-two_stage": "devkit_idm_two_stage.json",
           "straight-faster3": "devkit_straight_faster3.json", "lqr-ego-future": "devkit_lqr_ego_future.json"}
"""Variant -> the file under tests/data/parity/ that compact.py makes of its devkit run."""


def devkit_json(out: Path, v: Variant) -> Path:
    base = next((t.split(":", 1)[1] for t in v.tags if t.startswith("reuses:")), v.name)
    return out / "devkit" / f"{base}.json"


def run(cmd: list[str], log: Path | None = None) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    if log is None:
        return subprocess.call([str(c) for c in cmd])
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        return subprocess.call([str(c) for c in cmd], stdout=f, stderr=subprocess.STDOUT)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devkit-python", required=True, help="the python of the devkit's venv")
    p.add_argument("--out", required=True)
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--force", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out).resolve()
    py = sys.executable
    chosen = [v for v in VARIANTS if args.only is None or v.name in args.only]
    failed: list[str] = []

    for name in sorted({v.logs for v in chosen}):
        logs = out / "logs" / name
        if args.force or not logs.exists():
            if run([py, HERE / "write_logs.py", logs, name]) != 0:
                return 1

    for v in chosen:
        dk = devkit_json(out, v)
        if args.force or not dk.exists():
            if run([args.devkit_python, HERE / "devkit_side.py", out / "logs" / v.logs, dk, *v.devkit,
                    "--work", out / "work" / dk.stem], out / "log" / f"devkit_{dk.stem}.txt") != 0:
                print(f"devkit run {v.name} FAILED: {out / 'log' / f'devkit_{dk.stem}.txt'}")
                failed.append(f"devkit:{v.name}")
                continue
        nt = out / "nutruck" / f"{v.name}.json"
        if args.force or not nt.exists():
            extra = ["--replay", dk] if v.replay else []
            if run([py, HERE / "nutruck_side.py", out / "logs" / v.logs, nt, *v.nutruck, *extra]) != 0:
                failed.append(f"nutruck:{v.name}")
                continue
        if run([py, HERE / "compare.py", dk, nt, *v.compare, "--json", out / "compare" / f"{v.name}.json"]) != 0:
            failed.append(f"compare:{v.name}")

    if args.only is None or "check" in args.only:
        if run(["bash", HERE / "devkit_check.sh", args.devkit_python, out / "check"], out / "log" / "devkit_check.txt") != 0:
            print(f"devkit check FAILED: {out / 'log' / 'devkit_check.txt'}")
            failed.append("check")
    if args.only is None or "tables" in args.only:
        for name, target in COMPACT.items():
            dk = out / "devkit" / f"{name}.json"
            if dk.exists():
                run([py, HERE / "compact.py", dk, ROOT / "tests" / "data" / "parity" / target])
        if run([py, HERE / "gen_tables.py", out, ROOT / "docs" / "parity.md"]) != 0:
            failed.append("tables")

    print("FAILED: " + ", ".join(failed) if failed else "every parity run passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
