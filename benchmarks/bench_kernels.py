"""Per-family timings of the C kernels, for comparing build flags (BENCHMARKS.md, "C kernels: build flags").

    .venv/bin/python benchmarks/bench_kernels.py det metrics leaders       # CPU time, one torch thread
    valgrind --tool=callgrind '--toggle-collect=det_advance_f*' .venv/bin/python benchmarks/bench_kernels.py det --once

Compare builds by running each from its own tree (``setup.py build_ext --inplace`` with the flags changed, then
``PYTHONPATH=<tree>``), alternately in one session.  ``det``: ``DETModel(fast=True).advance`` at B = 256 and 4096
(M substeps/s); ``metrics``: ``compute_metrics`` of the shipped scenes cycled to B = 128 on the expert path;
``leaders``: ``IDMAgents._leaders`` at B = 64 after 20 steps.  Best of repeated runs by this process's CPU time
(the steadier number on a shared machine); ``--once``: one call each (for callgrind's instruction counts).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def best(fn, reps: int, inner: int = 1) -> float:
    fn()
    times = []
    for _ in range(reps):
        c = time.process_time()
        for _ in range(inner):
            fn()
        times.append((time.process_time() - c) / inner)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", nargs="+", choices=["det", "metrics", "leaders"])
    ap.add_argument("--once", action="store_true", help="one call of each (callgrind), no timing")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from nutruck import _kernels
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    print(_kernels.status())
    run = (lambda fn, reps, inner=1: (fn(), 0.0)[1]) if a.once else best
    if "det" in a.what:
        from bench_vehicle import inputs

        from nutruck.vehicle import DETModel

        m = DETModel(fast=True)
        for dt in (torch.float32, torch.float64):
            for B in ((4096,) if a.once else (256, 4096)):
                s, u0, u1 = inputs(B, dt)
                t = run(lambda: m.advance(s, u0, u1), 7, max(1, 20000 // B))
                print(f"det {str(dt)[6:]} B={B}: " + (f"{B * 10 / t / 1e6:.2f} M substeps/s" if t else "ran"))
    scenes = load_scenarios() if {"metrics", "leaders"} & set(a.what) else []
    if "metrics" in a.what:
        from nutruck.metrics import compute_metrics
        from nutruck.sim.engine import expert_history

        b = collate([scenes[i % len(scenes)] for i in range(16 if a.once else 128)])
        h = expert_history(b, vehicle="det")
        t = run(lambda: compute_metrics(h, b), 5)
        print(f"metrics B={b.batch_size}: " + (f"{t * 1000:.0f} ms" if t else "ran"))
    if "leaders" in a.what:
        from nutruck.planning.expert import ExpertPlanner
        from nutruck.sim.engine import Simulation

        for dt in (torch.float32, torch.float64):
            sim = Simulation(collate([scenes[i % len(scenes)] for i in range(64)], dtype=dt), ExpertPlanner(), challenge="reactive")
            for _ in range(20):
                sim.step()
            idm = sim.idm
            i, _ = idm._index(idm.s)
            v0 = idm.point_v0.gather(1, i[:, None])[:, 0]
            t = run(lambda: idm._leaders(sim.K + sim.k, v0), 7, 20)
            print(f"leaders {str(dt)[6:]} B=64 ({idm.n} agents): " + (f"{t * 1e3:.2f} ms" if t else "ran"))


if __name__ == "__main__":
    main()
