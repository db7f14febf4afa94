"""The iLQR solver alone: microseconds per scenario-step of the C solver against the torch reference, on the
solver inputs of a real closed loop.

A closed loop (the expert tracked by iLQR on the shipped scenes cycled to B) records the inputs of
``ILQRSolver.solve`` at steps ``--from`` .. ``--to``; both backends then solve them again, timed (one torch
thread). The iterations are the accepted ones per scenario and step.

    .venv/bin/python benchmarks/bench_ilqr.py                 # B = 256, steps 20-40
    .venv/bin/python benchmarks/bench_ilqr.py --controller ilqr-s
"""

from __future__ import annotations

import argparse
import os
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--controller", default="ilqr", choices=["ilqr", "ilqr-s"])
    ap.add_argument("--from", dest="start", type=int, default=20)
    ap.add_argument("--to", type=int, default=40)
    ap.add_argument("--torch-steps", type=int, default=3, help="recorded steps the (slow) torch reference solves")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from nutruck.control import build_controller
    from nutruck.control import ilqr as il
    from nutruck.planning import ExpertPlanner
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.sim.engine import Simulation

    scenes = load_scenarios()
    batch = collate([scenes[i % len(scenes)] for i in range(args.batch)])
    controller = build_controller(args.controller)
    recorded = []
    solve = il.ILQRSolver.solve

    def record(self, *a, **kw):
        recorded.append((a, kw))
        return solve(self, *a, **kw)

    il.ILQRSolver.solve = record
    try:
        sim = Simulation(batch, ExpertPlanner(), controller, challenge="nonreactive")
        for _ in range(args.to):
            sim.step()
    finally:
        il.ILQRSolver.solve = solve
    inputs = recorded[args.start : args.to]
    det = sim.veh.params
    print(f"{args.controller}, B = {args.batch}, recorded steps {args.start}-{args.to}; load average {os.getloadavg()[0]:.1f}")
    rows = []
    for backend, chosen in (("c", inputs), ("torch", inputs[: args.torch_steps])):
        solver = il.ILQRSolver(det, controller.params, backend=backend)
        solver.solve(*chosen[0][0], **chosen[0][1])  # untimed: caches
        t = time.perf_counter()
        its = 0
        for a, kw in chosen:
            its += int(solver.solve(*a, **kw).iterations.sum())
        wall = time.perf_counter() - t
        n = len(chosen) * args.batch
        rows.append((backend, wall / n * 1e6, its / n))
    base = rows[-1][1]
    print("\n| backend | us per scenario-step | iterations | speed-up over torch |\n|:--|--:|--:|--:|")
    for backend, us, its in rows:
        print(f"| {backend} | {us:,.0f} | {its:.2f} | {base / us:.1f}x |")


if __name__ == "__main__":
    main()
