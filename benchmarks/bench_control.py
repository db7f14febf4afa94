"""Closed-loop throughput with each tracking controller, and where the time goes.

The expert's plans tracked by the truck (DET at 100 Hz) on the shipped scenes cycled to B scenarios, the
engine and the metrics; per controller the wall time split into planner, controller, vehicle, agents,
metrics and the rest of the engine (observation, records), scenario-steps per second, the ratio to the
first controller of the same run (pure pursuit by default), and the iLQR iteration counts.

    .venv/bin/python benchmarks/bench_control.py                        # B = 256, one thread
    .venv/bin/python benchmarks/bench_control.py --sizes 64 256 --controllers pure-pursuit ilqr ilqr-s
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import torch


def timed(clock: dict, key: str, fn):
    def wrapper(*a, **kw):
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            clock[key] += time.perf_counter() - t

    return wrapper


def run(batch, controller_name: str, challenge: str, planner_name: str):
    from nutruck.agents.idm import IDMAgents
    from nutruck.control import build_controller
    from nutruck.metrics import compute_metrics
    from nutruck.planning import PLANNERS
    from nutruck.sim import vehicles
    from nutruck.sim.engine import simulate

    clock = defaultdict(float)
    planner = PLANNERS[planner_name]()
    controller = build_controller(controller_name)
    planner.plan = timed(clock, "planner", planner.plan)
    planner.anchor = timed(clock, "planner", planner.anchor)
    controller.control = timed(clock, "controller", controller.control)
    saved = vehicles.DETVehicle.advance, IDMAgents.step
    vehicles.DETVehicle.advance = timed(clock, "vehicle", saved[0])
    IDMAgents.step = timed(clock, "agents", saved[1])
    try:
        t0 = time.perf_counter()
        history = simulate(batch, planner, controller, challenge=challenge)
        t1 = time.perf_counter()
        compute_metrics(history, batch)
        t2 = time.perf_counter()
    finally:
        vehicles.DETVehicle.advance, IDMAgents.step = saved
    clock["engine (other)"] = (t1 - t0) - sum(clock[k] for k in ("planner", "controller", "vehicle", "agents"))
    clock["metrics"] = t2 - t1
    its = torch.stack(controller.iterations).double() if getattr(controller, "iterations", None) else None
    return dict(clock), t2 - t0, its


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256])
    ap.add_argument("--controllers", nargs="+", default=["pure-pursuit", "ilqr", "ilqr-s"])
    ap.add_argument("--planner", default="expert")
    ap.add_argument("--challenge", default="nonreactive")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2, help="timed runs after one untimed one; the best is kept")
    args = ap.parse_args()

    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    torch.set_num_threads(args.threads)
    scenes = load_scenarios()
    print(f"planner {args.planner}, challenge {args.challenge}, DET, {args.threads} torch thread(s); load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    parts = ("planner", "controller", "vehicle", "agents", "engine (other)", "metrics")
    print()
    print("| B | controller | scenario-steps/s | ratio | " + " | ".join(f"{p} s" for p in parts) + " | iterations mean / p95 / max |")
    print("|--:|:--|--:|--:|" + "--:|" * len(parts) + ":--|")
    for B in args.sizes:
        batch = collate([scenes[i % len(scenes)] for i in range(B)])
        steps = int(batch.sim_steps.sum())
        base = None
        for name in args.controllers:
            run(batch, name, args.challenge, args.planner)  # untimed: caches, kernels
            best = min((run(batch, name, args.challenge, args.planner) for _ in range(max(1, args.repeats))), key=lambda r: r[1])
            clock, wall, its = best
            rate = steps / wall
            base = base or rate
            it = "-" if its is None else f"{its.mean():.2f} / {its.flatten().quantile(0.95):.0f} / {its.max():.0f}"
            print(f"| {B} | {name} | {rate:,.0f} | {rate / base:.2f}x | " + " | ".join(f"{clock.get(p, 0.0):.2f}" for p in parts)
                  + f" | {it} |", flush=True)
    print(f"\nload average after the run: {os.getloadavg()[0]:.1f} (compare only numbers of one run)")


if __name__ == "__main__":
    main()
