"""Metrics-only speed: ``compute_metrics`` scenario-steps per second.

    .venv/bin/python benchmarks/bench_metrics.py                       # synthetic and shipped scenes, B = 256, 1 thread
    .venv/bin/python benchmarks/bench_metrics.py --batch 64 256 --threads 2 --source synthetic

``synthetic``: straight multi-lane roads (24 lanes of 30 points), 30 tracks, a 150-step history per
scenario built by hand (no engine).  ``shipped``: the shipped real scenes, the truck on the expert path
(``expert_history``), cycled to fill the batch (real maps: up to 460 lanes and 225 tracks per scenario).
A scenario-step is one 0.1 s step inside a scenario's window.  Each size is warmed up once, then the best
of ``--repeats`` runs is reported by wall time and by this process's CPU time (the steadier number on a
shared machine).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def synthetic(B: int):
    from metrics_fixtures import LANE_W, make_history, make_scenario, road_map, straight_lane, straight_path

    from nutruck.scenario.batch import collate
    from nutruck.scenario.schema import MapData

    rng = np.random.default_rng(0)
    lanes = {}
    for i in range(12):
        lanes[f"E{i}"] = straight_lane(f"E{i}", i * LANE_W, -60.0, 400.0, n=30)
        lanes[f"W{i}"] = straight_lane(f"W{i}", -LANE_W * (i + 1), 400.0, -60.0, n=30)
    m = MapData(lanes=lanes, drivable_areas=road_map().drivable_areas)
    scs = []
    for b in range(B):
        p = straight_path(rng.uniform(3, 15))
        tracks = [dict(xy=(rng.uniform(-50, 300), LANE_W * rng.integers(-3, 3)), vel=(rng.uniform(0, 10), 0.0)) for _ in range(30)]
        scs.append(make_scenario(f"s{b}", p, tracks=tracks, map_data=m))
    batch = collate(scs)
    xy = torch.stack([torch.as_tensor(s.ego.x - batch.origin[i, 0]) for i, s in enumerate(scs)])
    return batch, make_history(batch, torch.stack([xy, torch.zeros_like(xy)], -1), dtype=torch.float32)


def shipped(B: int):
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.sim.engine import expert_history

    sc = [s for s in load_scenarios([ROOT / "data"])]
    sc = [sc[i % len(sc)].replace(id=f"{sc[i % len(sc)].id}#{i}") for i in range(B)]
    batch = collate(sc)
    return batch, expert_history(batch, vehicle="det")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[256])
    ap.add_argument("--source", nargs="+", default=["synthetic", "shipped"], choices=["synthetic", "shipped"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from nutruck.metrics import compute_metrics

    for source in args.source:
        for B in args.batch:
            batch, history = (synthetic if source == "synthetic" else shipped)(B)
            steps = int((history.sample_valid.sum(-1) - 1).sum())
            compute_metrics(history, batch)
            wall, cpu = [], []
            for _ in range(args.repeats):
                c, t = time.process_time(), time.perf_counter()
                compute_metrics(history, batch)
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            print(f"{source:9s} B={B:4d} threads={args.threads}: {steps} scenario-steps, wall {min(wall):.3f} s "
                  f"({steps / min(wall):,.0f} steps/s), cpu {min(cpu):.3f} s ({steps / min(cpu):,.0f} steps/s)")


if __name__ == "__main__":
    main()
