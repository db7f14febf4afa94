"""The whole closed loop with nuPlan's IDM planner: scenario-steps per second, beside a baseline in the same run.

    .venv/bin/python benchmarks/bench_idm.py                        # B = 256, reactive, truck + iLQR, one thread
    .venv/bin/python benchmarks/bench_idm.py --batch 64 --repeats 1 --baseline expert
    .venv/bin/python benchmarks/bench_idm.py --repeats 1 --profile 30  # + cProfile (CPU time) of one IDM run

Each row is one closed loop over B scenarios (the shipped scenes repeated to fill the batch): the planner, the
controller (iLQR on the DET by default), the DET at 100 Hz, the reactive IDM agents and every metric
(``compute_metrics``).  A scenario-step is one 0.1 s planner step of one scenario inside its own window.  The
planner's and the controller's shares are timed by wrapping their ``plan`` and ``control`` calls; the rest is the
engine (vehicle, agents, observation, the agents' and the planner's set-up) and the metrics, timed apart, each in
wall and in this process's CPU time (the CPU time is what a loaded machine changes least).  Each configuration runs
once to warm up, then ``--repeats`` times; the best run is reported.  ``--profile N``: then one more IDM run under
cProfile (CPU-time clock), its N most expensive functions by own time and by cumulative time.

``--devkit-python PATH`` (the devkit's venv, tools/parity/README.md): then the devkit's own IDM closed loop on one
shipped scene (``--devkit-scene``, its first ``--devkit-steps`` steps after the first, one core) beside nuTruck's
like-for-like loop on it, and the ratios (``benchmarks/originals.py``); skipped with a message when PATH is absent.
"""

from __future__ import annotations

import argparse
import time

import torch


class _Timed:
    """Wraps a planner's ``plan`` or a controller's ``control`` and sums its wall and CPU time."""

    def __init__(self, obj, method: str):
        self.obj, self.total, self.cpu = obj, 0.0, 0.0
        inner = getattr(obj, method)

        def timed(*a, **k):
            t, c = time.perf_counter(), time.process_time()
            out = inner(*a, **k)
            self.total += time.perf_counter() - t
            self.cpu += time.process_time() - c
            return out

        setattr(obj, method, timed)


def run_once(batch, planner_name: str, controller_name: str, challenge: str, vehicle: str):
    from nutruck.control import build_controller
    from nutruck.metrics import compute_metrics
    from nutruck.planning import PLANNERS
    from nutruck.sim.engine import simulate

    planner = PLANNERS[planner_name]()
    controller = build_controller(controller_name)
    tp, tc = _Timed(planner, "plan"), _Timed(controller, "control")
    t0, c0 = time.perf_counter(), time.process_time()
    h = simulate(batch, planner, controller, challenge=challenge, vehicle=vehicle)
    t1, c1 = time.perf_counter(), time.process_time()
    compute_metrics(h, batch)
    t2, c2 = time.perf_counter(), time.process_time()
    assert not bool(h.failed.any()), h.failure
    return {"wall": t2 - t0, "cpu": c2 - c0, "plan": (tp.total, tp.cpu), "control": (tc.total, tc.cpu),
            "engine": ((t1 - t0) - tp.total - tc.total, (c1 - c0) - tp.cpu - tc.cpu), "metrics": (t2 - t1, c2 - c1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--challenge", default="reactive", choices=["static", "nonreactive", "reactive"])
    ap.add_argument("--vehicle", default="det", choices=["det", "car"])
    ap.add_argument("--controller", default="ilqr")
    ap.add_argument("--baseline", default="expert", help="the planner of the baseline row")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="then profile one IDM run: its N top functions")
    ap.add_argument("--devkit-python", default=None, help="the devkit venv's python: also time the devkit's own IDM loop")
    ap.add_argument("--devkit-scene", default="scene-0103", help="the shipped nuScenes scene of that comparison")
    ap.add_argument("--devkit-steps", type=int, default=40, help="its planner steps timed (after the first)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    scenes = load_scenarios()
    batch = collate([scenes[i % len(scenes)] for i in range(args.batch)])
    steps = int(batch.sim_steps.sum().item())
    print(f"B = {args.batch}, {steps} scenario-steps, {args.challenge}, vehicle {args.vehicle}, controller {args.controller}, "
          f"{args.threads} thread(s)\n")
    print("| planner | wall s | steps/s (wall) | CPU s | steps/s (CPU) | planner s | controller s | engine s | metrics s |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|")
    share = lambda x: f"{x[0]:.2f} / {x[1]:.2f}"  # noqa: E731  (wall / CPU)
    rate, cpu_rate = {}, {}
    for name in (args.baseline, "idm"):
        run_once(batch, name, args.controller, args.challenge, args.vehicle)  # warm-up
        best = min((run_once(batch, name, args.controller, args.challenge, args.vehicle) for _ in range(args.repeats)),
                   key=lambda r: r["wall"])
        rate[name] = steps / best["wall"]
        cpu_rate[name] = steps / best["cpu"]
        print(f"| {name} | {best['wall']:.2f} | {steps / best['wall']:,.0f} | {best['cpu']:.2f} | {steps / best['cpu']:,.0f} | "
              f"{share(best['plan'])} | {share(best['control'])} | {share(best['engine'])} | {share(best['metrics'])} |", flush=True)
    print(f"\n(planner, controller, engine, metrics: wall / CPU s)  IDM / {args.baseline} (wall): "
          f"{rate['idm'] / rate[args.baseline]:.2f}")
    if args.devkit_python:
        from originals import compare

        compare(args.devkit_python, "idm", "idm", args.challenge, args.devkit_scene, args.devkit_steps, cpu_rate["idm"],
                f" (B = {args.batch}, {args.vehicle}, {args.controller}, CPU)")
    if args.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile(time.process_time)
        prof.runcall(run_once, batch, "idm", args.controller, args.challenge, args.vehicle)
        stats = pstats.Stats(prof)
        stats.sort_stats("tottime").print_stats(args.profile)
        stats.sort_stats("cumulative").print_stats(args.profile)


if __name__ == "__main__":
    main()
