"""Engine-only speed: closed-loop scenario-steps per second (expert planner + pure pursuit, the DET at 100 Hz).

    .venv/bin/python benchmarks/bench_engine.py                 # B = 1, 64, 256 on the shipped scenes, 2 threads
    .venv/bin/python benchmarks/bench_engine.py --batch 256 --challenge reactive --threads 1 --eager

The shipped scenes are repeated to fill each batch (real maps, real agents, windows of 40-150 steps).
A scenario-step is one 0.1 s planner step of one scenario inside its own window (padding is not counted).
Each size runs once to warm up (the DET fast path's C build, caches, allocator) and is then timed over
``--repeats`` runs; the best run is reported, by wall time and by this process's CPU time (on a machine
shared with other jobs the CPU time is the steadier number; with one thread it is the compute time).
Metrics are not included (see the benchmark runner).
"""

from __future__ import annotations

import argparse
import time

import torch

from nutruck.datatypes import CHALLENGES, VEHICLES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64, 256])
    ap.add_argument("--challenge", default="nonreactive", choices=CHALLENGES)
    ap.add_argument("--vehicle", default="det", choices=VEHICLES)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--eager", action="store_true", help="the DET model's eager torch reference instead of its fused C fast path")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from nutruck.control import PurePursuitController
    from nutruck.planning import ExpertPlanner
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.sim.engine import simulate

    scenes = load_scenarios()
    dtype = getattr(torch, args.dtype)
    print("| B | challenge | vehicle | threads | DET fast path | scenario-steps | wall s | steps/s (wall) | CPU s | steps/s (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for B in args.batch:
        batch = collate([scenes[i % len(scenes)] for i in range(B)], dtype=dtype)
        steps = int(batch.sim_steps.sum().item())
        run = lambda: simulate(batch, ExpertPlanner(), PurePursuitController(), challenge=args.challenge,  # noqa: E731
                               vehicle=args.vehicle, fast=not args.eager)
        run()
        best, best_cpu = float("inf"), float("inf")
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            h = run()
            best, best_cpu = min(best, time.perf_counter() - t), min(best_cpu, time.process_time() - c)
        assert not h.failed.any(), h.failure
        print(f"| {B} | {args.challenge} | {args.vehicle} | {args.threads} | {not args.eager} | {steps} | {best:.2f} | "
              f"{steps / best:,.0f} | {best_cpu:.2f} | {steps / best_cpu:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
