"""The originals' closed loop timed (run with the devkit's venv, tools/parity/README.md): one nuPlan log, the devkit's
``Simulation`` with its IDM planner or tuplan_garage's PDM-Closed, the two-stage controller (LQR tracker +
kinematic bicycle) and non-reactive tracks or the devkit's IDM agents, built as ``devkit_side.py`` builds them.

``devkit_loop.py LOGS LOG_NAME [--planner idm|pdm_closed] [--observation tracks|idm_agents] [--steps N] [--metrics]``

Prints one JSON object: the planner's ``initialize`` and first ``compute_trajectory`` (set-up: route search,
map queries) apart, then the next ``--steps`` iterations (0: to the scenario's end), each one planner call and
one ``propagate`` (controller, observation, history): wall and CPU seconds (``time.process_time``) of the loop and
of the planner's share, and scenario-steps per second; ``--metrics`` also times every metric of the challenge on
the history.  Run it on one core (``taskset -c 0``, ``OMP_NUM_THREADS=1``: the benchmarks'
``--devkit-python`` does).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from devkit_side import (  # noqa: E402
    build_scenarios,
    challenge_of,
    make_planner,
    make_simulation,
    metrics_config,
)
from nuplan.planning.script.builders.metric_builder import build_metrics_engines  # noqa: E402


def clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs")
    p.add_argument("log_name")
    p.add_argument("--planner", choices=("idm", "pdm_closed"), default="idm")
    p.add_argument("--observation", choices=("tracks", "idm_agents"), default="tracks")
    p.add_argument("--steps", type=int, default=0, help="time this many iterations after the first (0: all)")
    p.add_argument("--metrics", action="store_true", help="also time the challenge's metrics on the history")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    (scenario,) = build_scenarios(Path(args.logs), [args.log_name])
    sim = make_simulation(scenario, args.observation, "two_stage")
    planner = make_planner(args.planner, scenario)
    w0, c0 = clock()
    planner.initialize(sim.initialize())
    sim.propagate(planner.compute_trajectory(sim.get_planner_input()))
    w1, c1 = clock()
    steps, plan_w, plan_c = 0, 0.0, 0.0
    while sim.is_simulation_running() and (not args.steps or steps < args.steps):
        pw, pc = clock()
        trajectory = planner.compute_trajectory(sim.get_planner_input())
        qw, qc = clock()
        plan_w, plan_c = plan_w + qw - pw, plan_c + qc - pc
        sim.propagate(trajectory)
        steps += 1
    w2, c2 = clock()
    out = {"planner": args.planner, "observation": args.observation, "log": args.log_name, "steps": steps,
           "setup_wall_s": w1 - w0, "setup_cpu_s": c1 - c0, "loop_wall_s": w2 - w1, "loop_cpu_s": c2 - c1,
           "planner_wall_s": plan_w, "planner_cpu_s": plan_c,
           "steps_per_s_cpu": steps / (c2 - c1), "steps_per_s_wall": steps / (w2 - w1)}
    if args.metrics:
        engine = build_metrics_engines(metrics_config(Path(tempfile.mkdtemp()), challenge_of(args.observation)),
                                       [scenario])[scenario.scenario_type]
        mw, mc = clock()
        engine.compute(sim.history, scenario=scenario, planner_name=args.planner)
        nw, nc = clock()
        out.update(metrics_wall_s=nw - mw, metrics_cpu_s=nc - mc, metrics_samples=len(sim.history.data))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
