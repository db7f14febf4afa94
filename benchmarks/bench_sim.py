"""Closed-loop throughput: scenario-steps per second of the engine and of the metrics, at several batch sizes.

The expert planner drives the truck (DET, 100 Hz vehicle substeps) through a tracking controller on the
shipped real scenes, cycled to fill B scenarios; the engine (``simulate``) and the metrics
(``compute_metrics``) are timed separately and together.  A scenario-step is one 0.1 s planner step of one
scenario inside its window.  Each size runs once untimed (imports, kernel builds, caches), then the best
of ``--repeats`` runs (by engine + metrics wall time) is reported.  Ratios are against the first size of
the same run.

    .venv/bin/python benchmarks/bench_sim.py                      # B = 1, 64, 256 on 2 threads
    .venv/bin/python benchmarks/bench_sim.py --sizes 1 64 --profile   # plus a cProfile of the largest B
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import time

import torch


def _build(registry: dict, name: str | None):
    if name is None:
        return None
    entry = registry[name]
    return entry() if callable(entry) else entry


def run_once(batch, planner_name: str, controller_name: str | None, challenge: str):
    from nutruck.control import CONTROLLERS
    from nutruck.metrics import compute_metrics
    from nutruck.planning import PLANNERS
    from nutruck.sim.engine import simulate

    planner, controller = _build(PLANNERS, planner_name), _build(CONTROLLERS, controller_name)
    t0 = time.perf_counter()
    history = simulate(batch, planner, controller, challenge=challenge, vehicle="det")
    t1 = time.perf_counter()
    compute_metrics(history, batch)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 256])
    ap.add_argument("--planner", default="expert")
    ap.add_argument("--controller", default="pure-pursuit")
    ap.add_argument("--challenge", default="nonreactive")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per size after one untimed run; the best is reported")
    ap.add_argument("--profile", action="store_true", help="cProfile the largest batch and print the top functions")
    args = ap.parse_args()

    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    scenes = load_scenarios()
    print(f"{len(scenes)} shipped scenes, windows {min(s.sim_num_steps for s in scenes)}-{max(s.sim_num_steps for s in scenes)} steps; "
          f"planner {args.planner}, controller {args.controller}, challenge {args.challenge}, DET, "
          f"{args.threads} torch threads, {args.device}, {args.dtype}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    rows = []
    for B in args.sizes:
        chosen = [scenes[i % len(scenes)] for i in range(B)]
        batch = collate(chosen, dtype=dtype, device=args.device)
        steps = int(batch.sim_steps.sum())
        run_once(batch, args.planner, args.controller, args.challenge)  # untimed
        if args.profile and B == max(args.sizes):
            prof = cProfile.Profile()
            prof.enable()
        t_sim, t_met = min((run_once(batch, args.planner, args.controller, args.challenge) for _ in range(max(args.repeats, 1))),
                           key=sum)
        if args.profile and B == max(args.sizes):
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(25)
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(20)
            print(s.getvalue())
        rows.append((B, steps, t_sim, t_met))
    print(f"load average after the run: {os.getloadavg()[0]:.1f} (other processes share the cores: compare only numbers of one run)")

    base = {k: rows[0][1] / v for k, v in (("sim", rows[0][2]), ("met", rows[0][3]), ("all", rows[0][2] + rows[0][3]))}
    print()
    print("| B | scenario-steps | engine s | metrics s | engine steps/s | metrics steps/s | engine + metrics steps/s | ratio to first size |")
    print("|--:|--:|--:|--:|--:|--:|--:|--:|")
    for B, steps, t_sim, t_met in rows:
        allr = steps / (t_sim + t_met)
        print(f"| {B} | {steps} | {t_sim:.2f} | {t_met:.2f} | {steps / t_sim:,.0f} | {steps / t_met:,.0f} | {allr:,.0f} | {allr / base['all']:.1f}x |")


if __name__ == "__main__":
    main()
