"""PDM-Closed closed-loop throughput: PDM-Closed + iLQR + the DET (100 Hz) + reactive IDM agents + the metrics, in
scenario-steps per second, against the expert + iLQR baseline in the same run.

    .venv/bin/python benchmarks/bench_pdm.py                          # B = 256, one thread, full windows
    .venv/bin/python benchmarks/bench_pdm.py --batch 256 --max-steps 20 --profile
    .venv/bin/python benchmarks/bench_pdm.py --batch 256 --max-steps 10 --stages     # CPU time per PDM stage
    .venv/bin/python benchmarks/bench_pdm.py --batch 16 --max-steps 5 --simulate-det  # + PDM with simulate: det

The shipped scenes are repeated to fill B scenarios; both planners first run untimed on 16 scenarios for 2 steps
(imports and first-call costs: the metrics' first call alone took 1 to 3 CPU s, charged to the expert row before).
``--max-steps N`` cuts every window to its first N planner steps (the same steps for both planners; throughput is
per step, PDM's first-plan route search included).  A
scenario-step is one 0.1 s planner step of one scenario inside its window.  Times are this process's CPU time
(one thread: the compute time, steadier than wall time on a shared machine) and wall time; the planner's own
time is measured around its ``plan`` calls, so "where the time goes" splits PDM from the rest of the loop, and
inside PDM by stage with ``--stages`` (CPU time, inclusive) or ``--profile`` (cProfile).  ``--simulate-det`` adds
a third row in the same run: PDM-Closed with ``simulate: det`` (its proposals simulated with the DET and iLQR).

``--devkit-python PATH`` (the devkit's venv with tuplan_garage, tools/parity/README.md): then tuplan_garage's own
PDM-Closed closed loop on one shipped scene (``--devkit-scene``, its first ``--devkit-steps`` steps after the
first, one core) beside nuTruck's like-for-like loop on it, and the ratios (``benchmarks/originals.py``);
skipped with a message when PATH is absent.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import torch

from nutruck.datatypes.interfaces import TrajectoryPlanner


class Timed(TrajectoryPlanner):
    """A planner whose ``plan`` calls are timed (CPU seconds)."""

    def __init__(self, planner):
        self.planner, self.cpu = planner, 0.0
        self.horizon = planner.horizon

    def reset(self, batch):
        self.planner.reset(batch)

    def anchor(self, obs):
        return self.planner.anchor(obs)

    def plan(self, obs):
        c = time.process_time()
        out = self.planner.plan(obs)
        self.cpu += time.process_time() - c
        return out


STAGES = (  # (module, attribute, label) of PDM-Closed's stages, timed by --stages
    ("planner", "PDMClosedPlanner._init", "route and centreline (first plan)"),
    ("planner", "build_forecast", "forecast"),
    ("proposals", "Unroll._red_corridor", "red lights' corridor (once per plan)"),
    ("proposals", "Unroll.leaders", "leading-agent search"),
    ("proposals", "Unroll._box_corridor_all", "  of which the corridor test"),
    ("proposals", "Unroll.idm", "IDM steps and path interpolation"),
    ("planner", "simulate", "LQR + bicycle simulation"),
    ("planner", "simulate_det", "DET + iLQR simulation (simulate: det)"),
    ("planner", "score", "scorer"),
    ("scorer", "ego_areas", "  ego areas"),
    ("scorer", "_first_overlaps", "  collision and TTC pairs"),
    ("scorer", "comfort", "  comfort"),
)


def time_stages() -> dict:
    """Wraps the functions of :data:`STAGES` with CPU-time counters (label -> seconds, filled as they run)."""
    import importlib

    spent = {label: 0.0 for _, _, label in STAGES}
    for mod, attr, label in STAGES:
        m = importlib.import_module(f"nutruck.planning.pdm.{mod}")
        owner, name = (getattr(m, attr.split(".")[0]), attr.split(".")[1]) if "." in attr else (m, attr)
        fn = getattr(owner, name)

        def timed(*a, _fn=fn, _label=label, **k):
            c = time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                spent[_label] += time.process_time() - c

        setattr(owner, name, timed)
    return spent


def run(batch, planner_name: str, challenge: str) -> dict:
    """``planner_name``: a PLANNERS name, or ``pdm-closed-det`` (PDM-Closed with ``simulate: det``)."""
    from nutruck.control import build_controller
    from nutruck.metrics import compute_metrics
    from nutruck.planning import PLANNERS
    from nutruck.sim.engine import simulate

    planner = Timed(PLANNERS["pdm-closed"](simulate="det") if planner_name == "pdm-closed-det" else PLANNERS[planner_name]())
    w, c = time.perf_counter(), time.process_time()
    history = simulate(batch, planner, build_controller("ilqr"), challenge=challenge, vehicle="det")
    sim_cpu = time.process_time() - c
    c2 = time.process_time()
    scores = compute_metrics(history, batch)
    met_cpu = time.process_time() - c2
    return dict(wall=time.perf_counter() - w, cpu=sim_cpu + met_cpu, planner=planner.cpu, sim=sim_cpu, metrics=met_cpu,
                failed=int(history.failed.sum()), score=float(scores["score"].mean()) if "score" in scores else float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--challenge", default="reactive")
    ap.add_argument("--max-steps", type=int, default=0, help="cut every window to its first N steps (0: full windows)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", action="store_true", help="cProfile the PDM run and print the top functions")
    ap.add_argument("--stages", action="store_true", help="CPU time of PDM-Closed's stages (inclusive) in the PDM run")
    ap.add_argument("--no-warmup", action="store_true", help="time the first runs too (imports, first-call costs)")
    ap.add_argument("--devkit-python", default=None, help="the devkit venv's python (with tuplan_garage): also time "
                    "tuplan_garage's own PDM-Closed loop")
    ap.add_argument("--devkit-scene", default="scene-0103", help="the shipped nuScenes scene of that comparison")
    ap.add_argument("--devkit-steps", type=int, default=20, help="its planner steps timed (after the first)")
    ap.add_argument("--simulate-det", action="store_true", help="also PDM-Closed with simulate: det (DET + iLQR proposals)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spent = time_stages() if args.stages else None

    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    scenes = load_scenarios()
    if args.max_steps:
        for s in scenes:
            s.sim_num_steps = min(s.sim_num_steps, args.max_steps)
    batch = collate([scenes[i % len(scenes)] for i in range(args.batch)])
    steps = int(batch.sim_steps.sum())
    print(f"B = {args.batch} ({len(scenes)} shipped scenes repeated), {steps} scenario-steps, challenge {args.challenge}, "
          f"iLQR + DET + metrics, {args.threads} thread(s)")
    names = ("expert", "pdm-closed") + (("pdm-closed-det",) if args.simulate_det else ())
    if not args.no_warmup:  # imports, the metrics' and kernels' first-call costs: not the loop's
        warm = collate([scenes[i % len(scenes)] for i in range(min(args.batch, len(scenes)))])
        warm.sim_steps.clamp_(max=2)
        for name in names:
            run(warm, name, args.challenge)
        if spent is not None:
            spent.update({k: 0.0 for k in spent})
    rows = {}
    for name in names:
        if name == "pdm-closed" and args.profile:
            prof = cProfile.Profile()
            prof.enable()
        rows[name] = run(batch, name, args.challenge)
        if name == "pdm-closed" and args.profile:
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(30)
            print(s.getvalue())
    print("| planner | scenario-steps/s (CPU) | CPU s | planner CPU s | engine (rest) CPU s | metrics CPU s | wall s | failed |")
    print("|---|--:|--:|--:|--:|--:|--:|--:|")
    for name, r in rows.items():
        print(f"| {name} | {steps / r['cpu']:,.1f} | {r['cpu']:.1f} | {r['planner']:.1f} | {r['sim'] - r['planner']:.1f} | "
              f"{r['metrics']:.1f} | {r['wall']:.1f} | {r['failed']} |")
    ratio = (steps / rows["pdm-closed"]["cpu"]) / (steps / rows["expert"]["cpu"])
    print(f"PDM-Closed / expert throughput: {ratio:.3f}")
    if args.devkit_python:
        from originals import compare

        compare(args.devkit_python, "pdm-closed", "pdm_closed", args.challenge, args.devkit_scene, args.devkit_steps,
                steps / rows["pdm-closed"]["cpu"], f" (B = {args.batch}, DET, iLQR, CPU)")
    if args.simulate_det:
        det = rows["pdm-closed-det"]
        print(f"simulate: det against bicycle: {det['planner'] / rows['pdm-closed']['planner']:.1f}x the planner CPU time, "
              f"{det['cpu'] / rows['pdm-closed']['cpu']:.1f}x the closed loop's")
    if spent is not None:
        print(f"PDM-Closed's stages, CPU s over the run(s) ({sum(rows[n]['planner'] for n in names if n != 'expert'):.2f} s in plan):")
        for label, sec in spent.items():
            print(f"  {label:36s} {sec:7.2f}")


if __name__ == "__main__":
    main()
