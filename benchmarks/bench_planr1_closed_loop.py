"""Plan-R1 in the closed loop on the CPU: Plan-R1 + iLQR with the DET (nonreactive agents), scenario-steps per
second at batch B, and the time of one closed-loop RL update (stage 2).

The shipped scenes (``data/``) repeated to B rows; a randomly initialised model (the timing does not depend on
the weights) of the original's configuration (``--config full``: hidden 128, 6 layers, 8 heads, 1024 tokens) or a
small one (``--config small``: hidden 32, 2 layers, 2 heads, 1024 tokens); one torch thread by default.  Reports
wall and CPU seconds (``time.process_time``) of ``--steps`` simulation steps after a first (warm-up) step, and
the share of the time in the planner.

    .venv/bin/python benchmarks/bench_planr1_closed_loop.py --config small --batch 64 --steps 10
    .venv/bin/python benchmarks/bench_planr1_closed_loop.py --config full --batch 64 --steps 5 --replan-every 5
    .venv/bin/python benchmarks/bench_planr1_closed_loop.py --config small --rl --scenes 4 --decisions 4
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from nutruck.control import build_controller
from nutruck.learning.planr1_rl import RLConfig, make_optimizer, rl_update
from nutruck.planning.planr1.model import PlanR1, PlanR1Config
from nutruck.planning.planr1.planner import PlanR1Planner
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import Simulation

CONFIGS = {"small": dict(hidden_dim=32, num_attn_layers=2, num_heads=2), "full": {}}


def vocabulary(n: int = 1024) -> MotionVocabulary:
    """A grid of arcs, 0.5 s at -2..26 m/s and -0.4..0.4 rad (32 x 32 for n = 1024), every type alike."""
    k = int(round(n ** 0.5))
    d, psi = torch.meshgrid(torch.linspace(-1.0, 13.0, k), torch.linspace(-0.4, 0.4, n // k), indexing="ij")
    t = torch.stack([d * torch.cos(psi / 2), d * torch.sin(psi / 2), psi], -1).reshape(-1, 3)
    return MotionVocabulary(torch.stack([t, t, t]))


def scenes(n: int):
    base = load_scenarios()
    return [base[i % len(base)] for i in range(n)]


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def closed_loop(args, model, vocab) -> dict:
    batch = collate(scenes(args.batch))
    planner = PlanR1Planner.from_model(model, vocab, replan_every=args.replan_every)
    spent = {"plan": 0.0}
    plan = planner.plan

    def timed_plan(obs):
        t = time.perf_counter()
        out = plan(obs)
        spent["plan"] += time.perf_counter() - t
        return out

    planner.plan = timed_plan
    sim = Simulation(batch, planner, build_controller("ilqr"), challenge="nonreactive")
    sim.step()  # warm-up
    spent["plan"] = 0.0
    running = []

    def run():
        for _ in range(args.steps):
            if sim.done:
                break
            running.append(int(sim.active.sum()))
            sim.step()

    _, wall, cpu = timed(run)
    steps = sum(running)
    return dict(what="closed loop", config=args.config, batch=args.batch, replan_every=args.replan_every, steps=len(running),
                scenario_steps=steps, wall_s=wall, cpu_s=cpu, planner_share=spent["plan"] / wall,
                scenario_steps_per_s_wall=steps / wall, scenario_steps_per_cpu_s=steps / cpu)


def rl(args, model, vocab) -> dict:
    cfg = RLConfig(decisions=args.decisions)
    pool = collate(scenes(args.scenes))
    model.init_plan_from_pred()
    opt = make_optimizer(model, cfg)
    stats, wall, cpu = timed(lambda: rl_update(model, vocab, pool, opt, cfg, torch.Generator().manual_seed(0)))
    return dict(what="rl update", config=args.config, scenes=args.scenes, group=cfg.group_size, decisions=args.decisions,
                wall_s=wall, cpu_s=cpu, rollout_s=stats["rollout_s"], gradient_s=stats["update_s"],
                scenario_steps=stats["scenario_steps"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", choices=sorted(CONFIGS), default="small")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--replan-every", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rl", action="store_true", help="time one RL update instead")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--decisions", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vocab = vocabulary()
    model = PlanR1(PlanR1Config(num_tokens=vocab.num_tokens, **CONFIGS[args.config])).eval()
    out = rl(args, model, vocab) if args.rl else closed_loop(args, model, vocab)
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()}))


if __name__ == "__main__":
    main()
