"""Tune nuPlan's IDM planner for the truck: the IDM parameters over a small grid, the truck (DET) tracking the plans
with the iLQR, on the shipped scenes the feasibility filter keeps and on ego-reassigned scenarios.

    .venv/bin/python tools/tune_idm.py [--reassign 1] [--challenge reactive] [--out tuning.md]

Prints (and writes) one row per candidate: CLS, CLS-Safe, NRS, EPAR (x100 means over the scenarios), the share
of scenarios without an at-fault collision, the mean of the scenarios' max LTR.  Each candidate changes one or two
values of nuPlan's car defaults (``planners.yaml``, section ``idm``); the chosen one (highest CLS-Safe; ties to
the one closest to nuPlan's) goes into section ``idm-truck``.  The table in docs/planning.md ("## IDM") is this
script's output.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import torch

from nutruck.benchmark.kept_list import feasible_scenarios
from nutruck.control import build_controller
from nutruck.metrics import compute_metrics
from nutruck.metrics.score import summarize
from nutruck.planning.idm import IDMPlanner, planner_params
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import simulate

CANDIDATES = {
    # name: overrides of nuPlan's car defaults (planners.yaml, idm)
    "nuPlan (car)": {},
    "headway 2.0 s": {"headway_time": 2.0},
    "headway 2.5 s": {"headway_time": 2.5},
    "min gap 2 m": {"min_gap_to_lead_agent": 2.0},
    "min gap 3 m": {"min_gap_to_lead_agent": 3.0},
    "accel 0.7": {"accel_max": 0.7},
    "decel 2.0": {"decel_max": 2.0},
    "target 8 m/s": {"target_velocity": 8.0},
    "headway 2.0 s, min gap 2 m": {"headway_time": 2.0, "min_gap_to_lead_agent": 2.0},
}


def scenes(reassign: int) -> list:
    kept, reassigned = feasible_scenarios(load_scenarios(), reassign)
    return kept + reassigned


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reassign", type=int, default=1, help="ego-reassigned scenarios per scene (0: shipped only)")
    ap.add_argument("--challenge", default="reactive", choices=["nonreactive", "reactive"])
    ap.add_argument("--controller", default="ilqr")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sc = scenes(args.reassign)
    batch = collate(sc)
    base = planner_params("idm")
    head = ("| candidate | target v | s0 | T | a | b | CLS | CLS-Safe | NRS | EPAR | no at-fault collision | mean max LTR | s |\n"
            "|:--|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|")
    lines = [f"{len(sc)} scenarios ({args.reassign} re-assigned per scene), IDM planner, {args.controller} on the DET, "
             f"{args.challenge}.", "", head]
    print("\n".join(lines), flush=True)
    best = None
    for name, over in CANDIDATES.items():
        p = replace(base, **over)
        t = time.perf_counter()
        h = simulate(batch, IDMPlanner(params=p), build_controller(args.controller), challenge=args.challenge, vehicle="det")
        m = compute_metrics(h, batch)
        s = summarize(m)
        coll = float((m["no_ego_at_fault_collisions"] == 1).double().mean())
        ltr = float(m["max_ltr"].double().mean()) if "max_ltr" in m else float("nan")
        row = (f"| {name} | {p.target_velocity:g} | {p.min_gap_to_lead_agent:g} | {p.headway_time:g} | {p.accel_max:g} | "
               f"{p.decel_max:g} | {s['CLS']:.2f} | {s['CLS-Safe']:.2f} | {s['NRS']:.2f} | {s['EPAR']:.2f} | {coll:.2f} | "
               f"{ltr:.3f} | {time.perf_counter() - t:.0f} |")
        print(row, flush=True)
        lines.append(row)
        key = (round(s["CLS-Safe"], 2), -len(over))
        if best is None or key > best[0]:
            best = (key, name, over)
    lines += ["", f"chosen: {best[1]} ({best[2] or 'nuPlan defaults'})"]
    print(lines[-1])
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
