"""Speed of the training environment (nutruck.learning.env.TruckEnv): environment steps per second (one step of one
slot: the DET at 100 Hz for 0.1 s, the agents, CaRL's reward, the observation, the restarts), on the shipped scenes
and their ego-reassigned scenarios, against the engine alone (the same windows and actions through
Simulation.step without reward or observation) in the same run.

    .venv/bin/python benchmarks/bench_env.py --sizes 256 1024 --obs vector --threads 1 [--actions random|constant]
    .venv/bin/python benchmarks/bench_env.py --sizes 256 --obs raster
    .venv/bin/python benchmarks/bench_env.py --sizes 1024 --profile      # where the time goes
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import torch

from nutruck.learning.env import TruckEnv
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import reassigned_scenarios
from nutruck.vehicle.actions import scale_action


def run(env: TruckEnv, steps: int, engine_only: bool, actions_kind: str = "random") -> tuple[float, float, float]:
    """Env steps per CPU second and per wall second, and restarts per step."""
    B = env.num_envs
    g = torch.Generator().manual_seed(0)
    env.reset(seed=0)
    if actions_kind == "random":  # random steering: slots leave the road within seconds and restart often
        actions = [torch.rand(B, env.action_dim, generator=g) * 1.2 - 0.2 for _ in range(steps + 3)]
    else:  # a little torque, straight wheels: episodes mostly run to their window's end
        actions = [torch.cat([torch.full((B, 1), 0.2), torch.zeros(B, env.action_dim - 1)], 1)] * (steps + 3)
    for a in actions[:3]:  # untimed: first calls
        env.step(a)
    restarts = 0
    c0, w0 = time.process_time(), time.perf_counter()
    for a in actions[3:]:
        if engine_only:
            p = env.sim.veh.params
            env.sim.step(scale_action(env.pattern, a, p.torque_drive_max, p.torque_brake_max))
        else:
            _, _, term, trunc, _ = env.step(a)
            restarts += int((term | trunc).sum())
    return B * steps / (time.process_time() - c0), B * steps / (time.perf_counter() - w0), restarts / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--obs", default="vector")
    ap.add_argument("--pattern", default="A2-FRO")
    ap.add_argument("--challenge", default="nonreactive")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--actions", default="random", choices=("random", "constant"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    base = load_scenarios()
    pool = base + [r for s in base for r in reassigned_scenarios(s, max_per_scene=1000)]
    print(f"pool: {len(pool)} scenarios; obs {args.obs}, pattern {args.pattern}, {args.challenge}, {args.threads} thread(s), "
          f"{args.steps} timed steps, {args.actions} actions")
    print("| B | env steps/s (CPU) | env steps/s (wall) | restarts per step | engine alone steps/s (CPU) | env / engine |")
    print("|--:|--:|--:|--:|--:|--:|")
    for B in args.sizes:
        env = TruckEnv(pool, num_envs=B, pattern=args.pattern, obs=args.obs, challenge=args.challenge, seed=0)
        if args.profile:
            pr = cProfile.Profile()
            pr.enable()
        cpu, wall, restarts = run(env, args.steps, False, args.actions)
        if args.profile:
            pr.disable()
            pstats.Stats(pr).sort_stats("cumulative").print_stats(30)
        engine, _, _ = run(env, args.steps, True, args.actions)
        print(f"| {B} | {cpu:,.0f} | {wall:,.0f} | {restarts:.1f} | {engine:,.0f} | {cpu / engine:.2f} |")


if __name__ == "__main__":
    main()
