"""Raster speed: CaRL's bird's-eye-view raster (``nutruck.features.raster``), renders per second.

    .venv/bin/python benchmarks/bench_raster.py                        # B = 64, 256, 1024 on the shipped scenes, 1 thread
    .venv/bin/python benchmarks/bench_raster.py --batch 256 --reassign-ego --parts

The pool is the 16 shipped scenes (or, with ``--reassign-ego``, every ego-reassigned scenario as well), prepared once
(:meth:`BEVRenderer.prepare`, timed separately); the observation is the engine's, 3 s into the window (the expert
tracked by pure pursuit), its rows cycled to fill the batch through ``rows``, as an environment's slots point into
one prepared pool.  Each size is warmed up once, then the best of ``--repeats`` renders is reported by wall time and by
this process's CPU time (the steadier number on a shared machine).  ``--parts`` times the static sampling, the
lights and the boxes on their own.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def pool(reassign: bool):
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.scenario.reassign import reassigned_scenarios

    sc = load_scenarios([ROOT / "data"])
    if reassign:
        sc = sc + [r for s in sc for r in reassigned_scenarios(s)]
    return collate(sc)


def observation(batch, steps: int = 30):
    from nutruck.control import build_controller
    from nutruck.planning import PLANNERS
    from nutruck.sim.engine import Simulation

    sim = Simulation(batch, PLANNERS["expert"](), build_controller("pure-pursuit"), challenge="nonreactive")
    for _ in range(steps):
        sim.step()
    return sim.observe()


def tile(obs, rows: torch.Tensor):
    """The observation's rows ``rows`` (every per-row tensor indexed along its first dimension)."""
    P = obs.ego_xy.shape[0]
    kw = {}
    for f in dataclasses.fields(obs):
        v = getattr(obs, f.name)
        if isinstance(v, torch.Tensor) and v.dim() and v.shape[0] == P:
            kw[f.name] = v[rows]
    return dataclasses.replace(obs, **kw)


def best(fn, repeats: int) -> tuple[float, float]:
    fn()
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def main() -> None:
    from nutruck.features.raster import BEVRenderer

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--map-resolution", type=float, default=0.5)
    ap.add_argument("--chunk-rows", type=int, default=8)
    ap.add_argument("--reassign-ego", action="store_true")
    ap.add_argument("--parts", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    batch = pool(args.reassign_ego)
    obs = observation(batch)
    P = batch.batch_size
    r = BEVRenderer(map_resolution=args.map_resolution, chunk_rows=args.chunk_rows)
    t0, c0 = time.perf_counter(), time.process_time()
    maps = r.prepare(batch)
    print(f"pool of {P} scenarios, map resolution {args.map_resolution} m, {args.threads} thread(s); prepare: "
          f"{time.perf_counter() - t0:.2f} s wall, {time.process_time() - c0:.2f} s CPU, {maps.nbytes / 2**20:.1f} MiB "
          f"({maps.layers.shape[0] / 1e6:.1f} M world pixels, {maps.light_xy.shape[1]} light points per scenario at most)")
    print("| B | renders/s (wall) | renders/s (CPU) | ms per render call (CPU) |")
    print("|--:|--:|--:|--:|")
    for B in args.batch:
        rows = torch.arange(B) % P
        ob = tile(obs, rows)
        out = torch.empty(B, *r.shape, dtype=torch.uint8)
        wall, cpu = best(lambda: r.render(ob, maps, rows, out=out), args.repeats)
        print(f"| {B} | {B / wall:,.0f} | {B / cpu:,.0f} | {cpu * 1e3:.1f} |", flush=True)
        if args.parts:
            flat = out.view(-1)
            parts = {
                "zero the sparse channels": lambda: (out[:, 3:5].zero_(), out[:, 6:].zero_()),
                "static sampling": lambda: r._sample_static(ob, maps, rows, out),
                "lights": lambda: r._draw_lights(ob, maps, rows, flat),
                "boxes": lambda: r._draw_boxes(ob, flat),
            }
            for name, fn in parts.items():
                w, c = best(fn, args.repeats)
                print(f"|   {name} | | | {c * 1e3:.1f} |")
            out2 = r.render(ob, maps, rows)
            print(f"|   (with a new output tensor) | | | {best(lambda: r.render(ob, maps, rows), args.repeats)[1] * 1e3:.1f} |")
            del out2


if __name__ == "__main__":
    main()
