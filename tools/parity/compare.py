"""Compare a devkit run (devkit_side.py JSON) with nuTruck's (nutruck_side.py JSON), metric by metric.

``compare.py DEVKIT_JSON NUTRUCK_JSON [--tol 1e-3] [-v]``: prints the largest |difference| of every scored
metric and the score over the scenes, the cells over ``--tol``, and (``-v``) every cell; exits 1 if a metric
or the score of a scene differs by more than ``--tol`` (the parity criterion), or if a statistic that the
comparison includes (min TTC, at-fault collisions, comfort sub-checks) differs, or if the runs do not hold
the same scenes.  Progress totals (m) are reported, not judged.  ``--json OUT`` writes the comparison.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

METRICS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "ego_is_making_progress", "ego_progress_along_expert_route", "time_to_collision_within_bound",
           "speed_limit_compliance", "ego_is_comfortable")
COLUMNS = METRICS + ("score",)
COMFORT = ("ego_lon_acceleration", "ego_lat_acceleration", "ego_jerk", "ego_lon_jerk", "ego_yaw_rate",
           "ego_yaw_acceleration")


def devkit_row(sc: dict) -> dict:
    """The devkit's numbers of one scenario in nutruck_side.py's names."""
    agg, m = sc["aggregator"], sc["metrics"]
    row = {k: agg[k] for k in METRICS}
    row["score"] = sc["score"]
    for c in COMFORT:
        row[c] = float(m[c]["statistics"][f"abs_{c}_within_bounds"])
    ttc = m["time_to_collision_within_bound"]["statistics"]["min_time_to_collision"]
    row["min_time_to_collision"] = math.inf if ttc is None else ttc
    prog = m["ego_progress_along_expert_route"]["statistics"]
    row["ego_progress"] = prog["ego_total_progress_along_route"]
    row["expert_progress"] = prog["expert_total_progress_along_route"]
    row["at_fault_collisions"] = m["no_ego_at_fault_collisions"]["statistics"]["number_of_all_at_fault_collisions"]
    return row


def load(devkit_path: str, nutruck_path: str) -> tuple[dict, dict]:
    dk = json.loads(Path(devkit_path).read_text())["scenarios"]
    nt = json.loads(Path(nutruck_path).read_text())["scenarios"]
    if set(dk) != set(nt):
        raise SystemExit(f"the runs hold different scenes: devkit only {sorted(set(dk) - set(nt))},"
                         f" nuTruck only {sorted(set(nt) - set(dk))}")
    return {k: devkit_row(v) for k, v in sorted(dk.items())}, {k: nt[k] for k in sorted(nt)}


def diff(a: float, b: float) -> float:
    if a is None or b is None:
        return math.inf if (a is None) != (b is None) else 0.0
    if math.isinf(a) or math.isinf(b):
        return 0.0 if a == b else math.inf
    return abs(a - b)


def compare(dk: dict, nt: dict, tol: float) -> dict:
    worst = {c: 0.0 for c in COLUMNS}
    over, stat_fails, cells = [], [], []
    prog = 0.0
    for name in dk:
        for c in COLUMNS:
            d = diff(dk[name][c], nt[name][c])
            worst[c] = max(worst[c], d)
            cells.append((name, c, dk[name][c], nt[name][c], d))
            if d > tol:
                over.append((name, c, dk[name][c], nt[name][c]))
        for c in COMFORT + ("at_fault_collisions",):
            if diff(dk[name][c], nt[name][c]) > 0:
                stat_fails.append((name, c, dk[name][c], nt[name][c]))
        if diff(dk[name]["min_time_to_collision"], nt[name]["min_time_to_collision"]) > 1e-6:  # 0.1 s steps; float32
            stat_fails.append((name, "min_time_to_collision", dk[name]["min_time_to_collision"],
                               nt[name]["min_time_to_collision"]))
        for c in ("ego_progress", "expert_progress"):
            prog = max(prog, diff(dk[name][c], nt[name][c]))
    return {"worst": worst, "over": over, "statistics_differ": stat_fails, "progress_m": prog, "cells": cells,
            "max": max(worst.values())}


def pose_diffs(devkit_path: str, nutruck_path: str) -> dict:
    """Per scene, where the nuTruck run carries its ego (``nutruck_side.py --closed-loop``): the largest distance
    between the two rear-axle positions over the samples both have (the devkit's history stops one sample
    short), the sample where it is, and the largest heading difference.  Empty for playback and replay runs."""
    import numpy as np

    dk = json.loads(Path(devkit_path).read_text())["scenarios"]
    nt = json.loads(Path(nutruck_path).read_text())["scenarios"]
    out = {}
    for name in sorted(nt):
        if "ego" not in nt[name]:
            continue
        a, b = np.array(dk[name]["ego"]["rear_axle"], np.float64), np.array(nt[name]["ego"]["rear_axle"], np.float64)
        n = min(len(a), len(b))
        d = np.linalg.norm(a[:n, :2] - b[:n, :2], axis=1)
        dh = np.abs((a[:n, 2] - b[:n, 2] + np.pi) % (2 * np.pi) - np.pi)
        out[name] = {"max_m": float(d.max()), "at_sample": int(d.argmax()), "mean_m": float(d.mean()),
                     "max_heading": float(dh.max()), "samples": n}
    return out


def short(name: str) -> str:
    return name.removeprefix("scenarionet_")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("devkit")
    p.add_argument("nutruck")
    p.add_argument("--tol", type=float, default=1e-3)
    p.add_argument("--pos-tol", type=float, default=0.05, help="m: the ego positions of a nuTruck closed loop")
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    dk, nt = load(args.devkit, args.nutruck)
    res = compare(dk, nt, args.tol)
    print(f"{args.devkit} vs {args.nutruck}: {len(dk)} scenes")
    print("largest |diff|: " + ", ".join(f"{c} {res['worst'][c]:.1e}" for c in COLUMNS))
    print(f"largest |diff| over the metrics and the score: {res['max']:.2e}; progress totals: {res['progress_m']:.2e} m")
    for name, c, a, b in res["over"]:
        print(f"  OVER {args.tol:g}: {short(name)} {c}: devkit {a} nuTruck {b}")
    for name, c, a, b in res["statistics_differ"]:
        print(f"  STATISTIC DIFFERS: {short(name)} {c}: devkit {a} nuTruck {b}")
    poses = pose_diffs(args.devkit, args.nutruck)
    res["poses"] = poses
    far = {k: v for k, v in poses.items() if v["max_m"] > args.pos_tol}
    if poses:
        print("ego positions, largest |diff| per scene: " + ", ".join(f"{short(k)} {v['max_m']:.1e} m" for k, v in poses.items()))
    for k, v in far.items():
        print(f"  POSITION OVER {args.pos_tol:g} m: {short(k)} {v['max_m']:.3g} m at sample {v['at_sample']}")
    if args.verbose:
        for name, c, a, b, d in res["cells"]:
            print(f"  {short(name)} {c}: devkit {a:.7g} nuTruck {b:.7g} |diff| {d:.1e}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    ok = not res["over"] and not res["statistics_differ"] and not far
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
