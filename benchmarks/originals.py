"""The originals' closed loop beside nuTruck's, on the same scene in the same run (``bench_idm.py`` and
``bench_pdm.py --devkit-python PATH``).

One shipped nuScenes scene is written as a nuPlan log (``write_nuplan(strict=True)``, as the parity runs write
them, tools/parity/README.md) and run twice for its first ``steps`` planner steps after the first:

* the original: ``tools/parity/devkit_loop.py`` in the devkit's venv (``PATH``, a python with nuplan-devkit and,
  for PDM-Closed, tuplan_garage installed), on one core (``taskset -c 0`` where it exists, and one OpenMP / MKL /
  OpenBLAS thread): the devkit's ``Simulation`` with its IDM planner or tuplan_garage's PDM-Closed, the two-stage
  controller and its tracks or IDM agents; the planner's set-up (``initialize`` and the first call) timed apart;
* nuTruck's like-for-like run: that log read back (``read_nuplan``), B = 1, float64, the same planner with
  ``lqr`` on the car and the same challenge, the same steps (its first plan, with the route search, included).

Both in CPU seconds of their own process (the measure a loaded machine changes least) and in scenario-steps per
CPU second, loop and metrics apart; the ratios printed are nuTruck's throughput over the original's.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOOP = ROOT / "tools" / "parity" / "devkit_loop.py"
OBSERVATION = {"reactive": "idm_agents", "nonreactive": "tracks", "static": "tracks"}


def write_scene(scene: str, out: Path) -> str:
    """The shipped nuScenes scene whose file name holds ``scene`` written as a nuPlan log under ``out``; its log name."""
    from nutruck.scenario.nuplan_writer import write_nuplan
    from nutruck.scenario.scenarionet import read_scenarionet

    (pkl,) = [p for p in sorted((ROOT / "data" / "scenarionet_nuscenes").glob("*.pkl")) if scene in p.name]
    written = write_nuplan([read_scenarionet(pkl)[0]], out, strict=True)
    return next(Path(p).stem for p in written if Path(p).suffix == ".db")


def devkit_loop(python: str, logs: Path, log_name: str, planner: str, challenge: str, steps: int) -> dict:
    """The original's loop timed (``devkit_loop.py``'s JSON), on one core."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cmd = [python, str(LOOP), str(logs), log_name, "--planner", planner, "--observation", OBSERVATION[challenge],
           "--steps", str(steps), "--metrics"]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"devkit loop failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def nutruck_loop(logs: Path, log_name: str, planner: str, challenge: str, steps: int) -> dict:
    """nuTruck's like-for-like loop: the log read back, B = 1, float64, ``planner`` + ``lqr`` on the car."""
    import torch

    from nutruck.control.lqr import LQRController
    from nutruck.metrics import compute_metrics
    from nutruck.metrics.config import MetricConfig
    from nutruck.planning import PLANNERS
    from nutruck.scenario.batch import collate
    from nutruck.scenario.nuplan import read_nuplan
    from nutruck.sim.engine import simulate

    (scene,) = read_nuplan(logs / f"{log_name}.db")
    scene.sim_num_steps = min(scene.sim_num_steps, steps + 1)
    batch = collate([scene], dtype=torch.float64)
    warm = collate([scene], dtype=torch.float64)
    warm.sim_steps.clamp_(max=2)
    compute_metrics(simulate(warm, PLANNERS[planner](), LQRController(), challenge=challenge, vehicle="car"), warm,
                    MetricConfig(nuplan_parity=True))  # first-call costs
    w, c = time.perf_counter(), time.process_time()
    history = simulate(batch, PLANNERS[planner](), LQRController(), challenge=challenge, vehicle="car")
    w1, c1 = time.perf_counter(), time.process_time()
    compute_metrics(history, batch, MetricConfig(nuplan_parity=True))
    c2 = time.process_time()
    n = int(batch.sim_steps.sum())
    return {"steps": n, "loop_wall_s": w1 - w, "loop_cpu_s": c1 - c, "metrics_cpu_s": c2 - c1, "steps_per_s_cpu": n / (c1 - c)}


def compare(python: str | None, planner: str, devkit_planner: str, challenge: str, scene: str, steps: int,
            batched_rate: float | None = None, label: str = "") -> dict | None:
    """Runs both loops and prints their table and ratios; ``batched_rate``: the benchmark's own batched loop
    (scenario-steps per CPU second), also put over the original's.  None, with a message, without ``python``."""
    if not python:
        return None
    if not Path(python).exists():
        print(f"\n--devkit-python {python}: not found; the originals' loop is not timed")
        return None
    tmp = Path(tempfile.mkdtemp(prefix="nutruck_originals_"))
    try:
        log_name = write_scene(scene, tmp / "logs")
        dk = devkit_loop(python, tmp / "logs", log_name, devkit_planner, challenge, steps)
        nt = nutruck_loop(tmp / "logs", log_name, planner, challenge, steps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nThe original's loop beside nuTruck's on {log_name}, {challenge} ({OBSERVATION[challenge]} on the devkit), "
          f"the car, one core, CPU time:")
    print("| loop | steps | loop CPU s | scenario-steps/s (CPU) | planner CPU ms/step | set-up CPU s | metrics CPU s |")
    print("|:--|--:|--:|--:|--:|--:|--:|")
    print(f"| original ({devkit_planner} + two-stage) | {dk['steps']} | {dk['loop_cpu_s']:.2f} | {dk['steps_per_s_cpu']:.1f} | "
          f"{1e3 * dk['planner_cpu_s'] / max(dk['steps'], 1):.1f} | {dk['setup_cpu_s']:.2f} | {dk.get('metrics_cpu_s', float('nan')):.2f} |")
    print(f"| nuTruck B = 1 ({planner} + lqr, first plan included) | {nt['steps']} | {nt['loop_cpu_s']:.2f} | "
          f"{nt['steps_per_s_cpu']:.1f} | - | - | {nt['metrics_cpu_s']:.2f} |")
    print(f"nuTruck / original (B = 1, the same scene and steps): {nt['steps_per_s_cpu'] / dk['steps_per_s_cpu']:.2f}")
    if batched_rate is not None:
        print(f"nuTruck's batched loop above{label} / original: {batched_rate / dk['steps_per_s_cpu']:.1f}")
    return {"devkit": dk, "nutruck": nt}
