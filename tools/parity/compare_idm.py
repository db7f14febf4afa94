"""nuTruck's IDM planner + LQR tracker on the car against the devkit's IDMPlanner + two-stage controller.

``compare_idm.py LOGS DEVKIT.json [--challenge nonreactive|reactive] [--out OUT.json]`` (nuTruck's venv): reads the
nuPlan logs of ``LOGS`` (``write_logs.py`` / ``nutruck convert``), runs ``simulate(batch, IDMPlanner(),
LQRController(), challenge, vehicle='car')`` on all of them in one float64 batch, scores them with
``compute_metrics(..., MetricConfig(nuplan_parity=True))`` and compares with the devkit run ``DEVKIT.json``
(``devkit_side.py LOGS OUT --planner idm --controller two_stage [--observation idm_agents]``, or its compact copy in
``tests/data/parity/``): per scene the largest distance between the two egos' centres over the devkit's samples,
the first sample where it passes 0.05 m, and both scenario scores.  Exit 1 when a scene misses ``--tol-m`` or
``--tol-score``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from nutruck.control.lqr import LQRController
from nutruck.metrics import METRICS, compute_metrics
from nutruck.metrics.config import MetricConfig
from nutruck.planning.idm import IDMPlanner
from nutruck.scenario.batch import collate
from nutruck.sim.engine import simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from nutruck_side import centre, read_logs  # noqa: E402


def run(logs: Path, challenge: str = "nonreactive"):
    """``(names, batch, history, metrics)`` of nuTruck's IDM + LQR on the car on every log of ``logs``."""
    torch.set_num_threads(1)
    names, scenes = read_logs(logs)
    batch = collate(scenes, dtype=torch.float64)
    planner = IDMPlanner()
    history = simulate(batch, planner, LQRController(), challenge=challenge, vehicle="car")
    metrics = compute_metrics(history, batch, MetricConfig(nuplan_parity=True))
    return names, batch, history, metrics, planner


def compare(names, batch, history, metrics, devkit: dict) -> list[dict]:
    rows = []
    for b, name in enumerate(names):
        dk = devkit["scenarios"][name]
        scores = dk.get("scores") or {**dk.get("aggregator", {}), "score": dk["score"]}  # compact or full devkit_side file
        c = centre(dk["ego"], float(history.rear_axle_to_center[b]))  # (N, 3) map frame
        n = len(c)
        ours = history.ego_xy[b, :n].double().cpu().numpy() + batch.origin[b]
        err = np.linalg.norm(ours - c[:, :2], axis=1)
        over = np.nonzero(err > 0.05)[0]
        dh = np.abs((history.ego_heading[b, :n].double().cpu().numpy() - c[:, 2] + np.pi) % (2 * np.pi) - np.pi)
        row = {"scene": name.removeprefix("scenarionet_"), "samples": n, "max_pos_err_m": float(err.max()),
               "argmax": int(err.argmax()), "first_over_5cm": int(over[0]) if len(over) else None,
               "max_heading_err_rad": float(dh.max()), "score": float(metrics["score"][b]), "devkit_score": scores["score"]}
        row["score_diff"] = abs(row["score"] - row["devkit_score"])
        row["metrics"] = {k: float(metrics[k][b]) for k in METRICS}
        row["devkit_metrics"] = {k: scores.get(k) for k in METRICS}
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs")
    p.add_argument("devkit")
    p.add_argument("--challenge", choices=("nonreactive", "reactive"), default="nonreactive")
    p.add_argument("--out", default=None)
    p.add_argument("--tol-m", type=float, default=0.05)
    p.add_argument("--tol-score", type=float, default=1e-3)
    args = p.parse_args(argv)
    devkit = json.loads(Path(args.devkit).read_text())
    names, batch, history, metrics, _ = run(Path(args.logs), args.challenge)
    rows = compare(names, batch, history, metrics, devkit)
    print("| scene | samples | max position error (m) | at sample | first over 0.05 m | max heading error (rad) | "
          "nuTruck score | devkit score | difference |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|")
    bad = 0
    for r in rows:
        print(f"| {r['scene']} | {r['samples']} | {r['max_pos_err_m']:.2e} | {r['argmax']} | {r['first_over_5cm'] if r['first_over_5cm'] is not None else '-'}"
              f" | {r['max_heading_err_rad']:.1e} | {r['score']:.6f} | {r['devkit_score']:.6f} | {r['score_diff']:.1e} |")
        bad += r["max_pos_err_m"] > args.tol_m or r["score_diff"] > args.tol_score
    if args.out:
        Path(args.out).write_text(json.dumps({"challenge": args.challenge, "devkit": args.devkit, "rows": rows}, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
