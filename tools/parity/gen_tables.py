"""The tables of docs/parity.md from a run_all.py output folder: ``gen_tables.py RUN_DIR DOC``.

Each table sits in DOC between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->`` and is replaced there;
a marker pair that has no table here, or a table whose marker pair is missing, is an error.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compare import COLUMNS, compare, load, pose_diffs, short  # noqa: E402
from run_all import VARIANTS, devkit_json  # noqa: E402

SHORT = {"no_ego_at_fault_collisions": "collisions", "drivable_area_compliance": "drivable",
         "driving_direction_compliance": "direction", "ego_is_making_progress": "making progress",
         "ego_progress_along_expert_route": "EPAR", "time_to_collision_within_bound": "TTC",
         "speed_limit_compliance": "speed limit", "ego_is_comfortable": "comfort", "score": "score"}


def g(x: float) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.6g}"


def e(x: float) -> str:
    return "0" if x == 0 else f"{x:.1e}"


def table(head: list[str], rows: list[list[str]], right_from: int = 1) -> str:
    out = ["| " + " | ".join(head) + " |",
           "| " + " | ".join("---" if i < right_from else "---:" for i in range(len(head))) + " |"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


class Run:
    def __init__(self, run_dir: Path):
        self.dir = run_dir
        self.pairs = {}
        for v in VARIANTS:
            dk, nt = devkit_json(run_dir, v), run_dir / "nutruck" / f"{v.name}.json"
            if dk.exists() and nt.exists():
                self.pairs[v.name] = (v, *load(str(dk), str(nt)), json.loads(dk.read_text())["scenarios"])

    def need(self, name: str):
        if name not in self.pairs:
            raise SystemExit(f"{self.dir}: no devkit and nuTruck results of variant {name!r} (run run_all.py)")
        return self.pairs[name]


def summary(run: Run) -> str:
    rows = []
    for name, (v, dk, nt, _) in run.pairs.items():
        res = compare(dk, nt, 1e-3)
        over = "; ".join(f"{short(n)} {SHORT[c]} ({g(a)} vs {g(b)})" for n, c, a, b in res["over"]) or "none"
        stats = "equal" if not res["statistics_differ"] else "; ".join(
            f"{short(n)} {c}" for n, c, _, _ in res["statistics_differ"])
        rows.append([v.title, "replay" if v.replay else "own playback"] + [e(res["worst"][c]) for c in COLUMNS]
                    + [e(res["progress_m"]), over, stats])
    return table(["variant", "nuTruck ego"] + [SHORT[c] for c in COLUMNS]
                 + ["progress totals (m)", "cells over 1e-3", "min TTC, at-fault collisions, comfort checks"], rows, 2)


def per_scene(run: Run, name: str) -> str:
    _, dk, nt, _ = run.need(name)
    rows = []
    for scene in dk:
        for c in COLUMNS:
            a, b = dk[scene][c], nt[scene][c]
            rows.append([short(scene), c, g(a), g(b), e(abs(a - b))])
    return table(["scene", "metric", "devkit", "nuTruck", "abs diff"], rows, 2)


def devkit_values(run: Run, names: list[str]) -> str:
    rows = []
    for name in names:
        v, dk, _, _ = run.need(name)
        for scene in dk:
            rows.append([v.title, short(scene)] + [g(dk[scene][c]) for c in COLUMNS])
    return table(["variant", "scene"] + [SHORT[c] for c in COLUMNS], rows, 2)


def scores(run: Run, names: list[str]) -> str:
    rows = []
    for name in names:
        v, dk, nt, _ = run.need(name)
        for scene in dk:
            worst = max(abs(dk[scene][c] - nt[scene][c]) for c in COLUMNS)
            failing = ", ".join(SHORT[c] for c in COLUMNS[:-1] if dk[scene][c] < 1) or "-"
            rows.append([v.title, short(scene), failing, g(dk[scene]["ego_progress_along_expert_route"]),
                         g(nt[scene]["ego_progress_along_expert_route"]), g(dk[scene]["score"]), g(nt[scene]["score"]),
                         e(worst)])
    return table(["variant", "scene", "devkit metrics below 1", "EPAR devkit", "EPAR nuTruck", "score devkit",
                  "score nuTruck", "largest abs diff"], rows, 3)


def speed(run: Run) -> str:
    rows = []
    for name in ("speed-playback", "speed-shift-1.5"):
        v, dk, nt, raw = run.need(name)
        for scene in dk:
            st = raw[scene]["metrics"]["speed_limit_compliance"]["statistics"]
            viol = st.get("number_of_violations", st.get("number_of_violations_of_speed_limit"))
            over = st.get("max_over_speed_limit", st.get("max_violation"))
            rows.append([v.title, short(scene), g(dk[scene]["speed_limit_compliance"]), g(nt[scene]["speed_limit_compliance"]),
                         g(dk[scene]["score"]), g(nt[scene]["score"]), g(viol), g(over) if viol else "-"])
    return table(["variant", "scene", "speed limit: devkit", "nuTruck", "score: devkit", "nuTruck",
                  "devkit violations", "devkit max overspeed (m/s)"], rows, 2)


def trajectory(run: Run, name: str) -> str:
    """Per scene: the two closed loops' ego positions and headings sample by sample, and their scores."""
    v, dk, nt, _ = run.need(name)
    poses = pose_diffs(str(devkit_json(run.dir, v)), str(run.dir / "nutruck" / f"{v.name}.json"))
    rows = []
    for scene in dk:
        p = poses[scene]
        worst = max(abs(dk[scene][c] - nt[scene][c]) for c in COLUMNS)
        rows.append([short(scene), str(p["samples"]), e(p["max_m"]), str(p["at_sample"]), e(p["mean_m"]), e(p["max_heading"]),
                     g(dk[scene]["score"]), g(nt[scene]["score"]), e(worst)])
    return table(["scene", "samples", "largest position diff (m)", "at sample", "mean (m)", "largest heading diff (rad)",
                  "score devkit", "score nuTruck", "largest metric diff"], rows, 1)


TABLES = {
    "summary": summary,
    "playback": lambda run: per_scene(run, "playback"),
    "shifted-devkit": lambda run: devkit_values(run, ["shift+1.5", "shift-1.5", "shift+3.5"]),
    "speed": speed,
    "closed-loop": lambda run: scores(run, ["log_future-two_stage", "idm-two_stage"]),
    "faster": lambda run: scores(run, ["straight-faster3", "faster3"]),
    "lqr-trajectory": lambda run: trajectory(run, "lqr-ego-future"),
    "lqr-trajectory-plain": lambda run: trajectory(run, "lqr-plain"),
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        raise SystemExit("usage: gen_tables.py RUN_DIR DOC")
    run, doc = Run(Path(argv[0])), Path(argv[1])
    text = doc.read_text()
    found = set(re.findall(r"<!-- table:([\w-]+) -->", text))
    if found != set(TABLES):
        raise SystemExit(f"{doc}: table markers {sorted(found)}, expected {sorted(TABLES)}")
    for name, make in TABLES.items():
        pattern = re.compile(rf"(<!-- table:{re.escape(name)} -->\n).*?(<!-- /table:{re.escape(name)} -->)", re.S)
        text, n = pattern.subn(lambda m: m.group(1) + make(run) + "\n" + m.group(2), text)
        if n != 1:
            raise SystemExit(f"{doc}: table {name!r} needs one opening and one closing marker")
    doc.write_text(text)
    print(f"{doc}: {len(TABLES)} tables regenerated from {argv[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
