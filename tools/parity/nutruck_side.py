"""nuTruck's side of the parity runs (run with nuTruck's venv): the same nuPlan logs -> nuTruck's metrics -> JSON.

``nutruck_side.py LOGS OUT_JSON [--offset M | --replay DEVKIT_JSON | --closed-loop PLANNER:CONTROLLER] [--float32]``

Every log is read with ``read_nuplan``, the scenes are collated together (``collate(..., dtype=float64)``,
the project's defaults otherwise) and run with ``simulate(batch, ExpertPlanner(), LogPlaybackController(),
challenge='nonreactive', vehicle='car')``; then ``compute_metrics(history, batch,
MetricConfig(nuplan_parity=True))``.  Before the metrics the ego of the history is either

* ``--offset M``: shifted sideways by M metres (left positive), heading, velocities and accelerations unchanged
  (the devkit side's ``--offset``), or
* ``--replay DEVKIT_JSON``: replaced by the devkit's ego of that run, sample by sample (its centre pose,
  the centre velocity ``v_rear + w x d`` in the map frame, the rear-axle acceleration and the yaw rate, which
  is what nuTruck's nuPlan-mode comfort signals read): the devkit's closed-loop trajectories (two-stage
  controller, IDM planner, the faster ego) scored by nuTruck's metrics on nuTruck's map; or
* ``--closed-loop PLANNER:CONTROLLER`` (e.g. ``log-future:lqr``): nuTruck's own closed loop instead of the
  playback, the planner from ``nutruck.planning.PLANNERS`` and the controller ``build_controller(CONTROLLER)``
  (a car controller: nuPlan's LQR tracker drives the kinematic bicycle), non-reactive; each scene's record
  then also holds ``ego.rear_axle``, the ego's rear-axle pose at every sample in the map frame (the devkit
  side's format), which ``compare.py`` compares sample by sample.

Output: per log name, the eight metrics and ``score``, the six comfort sub-checks, ``min_time_to_collision``,
``ego_progress``, ``expert_progress`` and ``at_fault_collisions``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from nutruck.control import build_controller
from nutruck.control.log_playback import LogPlaybackController
from nutruck.metrics import COMFORT_CHECKS, METRICS, compute_metrics
from nutruck.metrics.config import MetricConfig
from nutruck.planning import PLANNERS
from nutruck.planning.expert import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.nuplan import read_nuplan
from nutruck.sim.engine import simulate

KEYS = METRICS + ("score",) + COMFORT_CHECKS + ("min_time_to_collision", "ego_progress", "expert_progress",
                                                "at_fault_collisions")


def read_logs(logs: Path) -> tuple[list[str], list]:
    names, scenes = [], []
    for db in sorted(Path(logs).glob("*.db")):
        got = read_nuplan(db)
        if len(got) != 1:
            raise SystemExit(f"{db}: {len(got)} scenarios, expected 1")
        names.append(db.stem)
        scenes.append(got[0])
    return names, scenes


def shifted(history, offset: float):
    normal = torch.stack([-history.ego_heading.sin(), history.ego_heading.cos()], -1)
    return replace(history, ego_xy=history.ego_xy + offset * normal)


def centre(ego: dict, d: float) -> np.ndarray:
    """``(N, 3)`` centre poses of a devkit ego record: its ``center`` column, or (compact files) the rear axle
    moved ``d`` ahead along the heading."""
    if "center" in ego:
        return np.array(ego["center"], np.float64)
    r = np.array(ego["rear_axle"], np.float64)
    return np.stack([r[:, 0] + d * np.cos(r[:, 2]), r[:, 1] + d * np.sin(r[:, 2]), r[:, 2]], 1)


def replayed(history, batch, names: list[str], devkit: dict):
    """``history`` with the ego of the devkit run ``devkit`` (its JSON) at every sample."""
    xy, heading, vel, acc, yaw = (t.clone() for t in (history.ego_xy, history.ego_heading, history.ego_vel,
                                                      history.ego_accel, history.ego_yaw_rate))
    for b, name in enumerate(names):
        ego = devkit["scenarios"][name]["ego"]
        n = int(history.sample_valid[b].sum())
        d = float(history.rear_axle_to_center[b])
        # the devkit's history stops one sample short of the window's end; nuPlan parity drops that sample
        # from every metric, so it holds the last devkit state here
        if len(ego["rear_axle"]) != n - 1:
            raise ValueError(f"{name}: the devkit run has {len(ego['rear_axle'])} ego samples, expected {n - 1}")
        pick = np.minimum(np.arange(n), n - 2)
        c = centre(ego, d)[pick]
        h = np.unwrap(c[:, 2])
        v = np.array(ego["rear_axle_velocity"], np.float64)[pick]
        w = np.array(ego["angular_velocity"], np.float64)[pick]
        vlon, vlat = v[:, 0], v[:, 1] + d * w
        cos, sin = np.cos(h), np.sin(h)
        dt = history.ego_xy.dtype
        xy[b, :n] = torch.as_tensor(c[:, :2] - batch.origin[b], dtype=dt)
        heading[b, :n] = torch.as_tensor(h, dtype=dt)
        vel[b, :n] = torch.as_tensor(np.stack([cos * vlon - sin * vlat, sin * vlon + cos * vlat], 1), dtype=dt)
        acc[b, :n] = torch.as_tensor(np.array(ego["rear_axle_acceleration"], np.float64)[pick], dtype=dt)
        yaw[b, :n] = torch.as_tensor(w, dtype=dt)
    return replace(history, ego_xy=xy, ego_heading=heading, ego_vel=vel, ego_accel=acc, ego_yaw_rate=yaw)


def rear_axle_poses(history, batch, b: int) -> list[list[float]]:
    """The ego's rear-axle poses ``[x, y, heading]`` (map frame) at the valid samples of scenario ``b``."""
    n = int(history.sample_valid[b].sum())
    d = float(history.rear_axle_to_center[b])
    xy = history.ego_xy[b, :n].double().numpy() + batch.origin[b]
    h = history.ego_heading[b, :n].double().numpy()
    rear = np.stack([xy[:, 0] - d * np.cos(h), xy[:, 1] - d * np.sin(h), h], 1)
    return [[round(float(v), 6) for v in row] for row in rear]


def evaluate(logs: Path, offset: float = 0.0, replay: dict | None = None, dtype=torch.float64,
             closed_loop: str | None = None) -> dict:
    names, scenes = read_logs(logs)
    batch = collate(scenes, dtype=dtype)
    if closed_loop is not None:
        planner, controller = closed_loop.split(":")
        history = simulate(batch, PLANNERS[planner](), build_controller(controller), challenge="nonreactive", vehicle="car")
    else:
        history = simulate(batch, ExpertPlanner(), LogPlaybackController(), challenge="nonreactive", vehicle="car")
        history = replayed(history, batch, names, replay) if replay is not None else shifted(history, offset)
    m = compute_metrics(history, batch, MetricConfig(nuplan_parity=True))
    out = {name: {k: float(m[k][i]) for k in KEYS} for i, name in enumerate(names)}
    if closed_loop is not None:
        for i, name in enumerate(names):
            out[name]["ego"] = {"rear_axle": rear_axle_poses(history, batch, i)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs")
    p.add_argument("out")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--offset", type=float, default=0.0)
    g.add_argument("--replay", default=None, help="a devkit_side.py JSON whose ego to score")
    g.add_argument("--closed-loop", default=None, metavar="PLANNER:CONTROLLER", help="nuTruck's own closed loop (car), e.g. log-future:lqr")
    p.add_argument("--float32", action="store_true", help="collate in float32 (the project's default dtype)")
    args = p.parse_args(argv)
    replay = json.loads(Path(args.replay).read_text()) if args.replay else None
    res = evaluate(Path(args.logs), args.offset, replay, torch.float32 if args.float32 else torch.float64, args.closed_loop)
    meta = {"offset_m": args.offset, "replay": args.replay, "closed_loop": args.closed_loop,
            "dtype": "float32" if args.float32 else "float64"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "scenarios": res}, indent=1))
    print(f"wrote {args.out} ({len(res)} scenarios)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
