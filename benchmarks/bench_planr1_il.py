"""Speed of Plan-R1's stage 1 on this CPU: tokenisation (agent-intervals/s), feature building (windows/s, the
static map part once per batch apart), and the training step (windows/s: forward, loss, backward, AdamW) at batch
sizes B, on windows built from the shipped scenes; CPU time (time.process_time) and wall time.

    .venv/bin/python benchmarks/bench_planr1_il.py --threads 1 --sizes 16 64 [--hidden 128 --layers 6 --heads 8]
"""

from __future__ import annotations

import argparse
import time

import torch

from nutruck.features import planr1 as features
from nutruck.learning.planr1_il import make_windows, optimizer_groups
from nutruck.planning.planr1.encode import TRUCK_BOX, build_inputs, tokenize_agents
from nutruck.planning.planr1.model import PlanR1Config, PlanR1Network, next_token_loss
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios


def timed(fn, repeat: int = 1):
    fn()  # warm
    c, w = time.process_time(), time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.process_time() - c) / repeat, (time.perf_counter() - w) / repeat


def time_features(b, vocab: MotionVocabulary) -> None:
    """Map polygons, tokenisation and one step's features + tokens on the batch ``b``."""
    index = b.sim_start.clone()
    cpu, wall = timed(lambda: features.map_polygons(b))
    print(f"map polygons: {b.batch_size / cpu:.1f} scenarios/s CPU ({b.batch_size / wall:.1f} wall), once per batch")
    polys = features.map_polygons(b)
    ag = features.agents_at(b, index, *TRUCK_BOX)
    n = int(ag.valid.sum()) * 20
    cpu, wall = timed(lambda: tokenize_agents(vocab, ag), 3)
    print(f"tokenise: {n / cpu:,.0f} agent-intervals/s CPU ({n / wall:,.0f} wall), B={b.batch_size}, {int(ag.valid.sum())} agents, 20 intervals")
    cpu, wall = timed(lambda: build_inputs(b, index, vocab, polys), 3)
    print(f"features + tokens per step: {b.batch_size / cpu:.1f} windows/s CPU ({b.batch_size / wall:.1f} wall)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--layers", type=int, default=6)
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--vocab", default="checkpoints/planr1-tokens-1024.pt")
    ap.add_argument("--repeats", type=int, default=2, help="timed training steps per size (after one untimed)")
    ap.add_argument("--no-features", action="store_true", help="time only the training step")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    vocab = MotionVocabulary.load(a.vocab)
    scenes = load_scenarios()
    if not a.no_features:
        time_features(collate(scenes), vocab)
    w = make_windows(scenes, vocab, stride=10)
    cfg = PlanR1Config(hidden_dim=a.hidden, num_attn_layers=a.layers, num_heads=a.heads)
    model = PlanR1Network(cfg)
    opt = torch.optim.AdamW(optimizer_groups(model, 1e-4), lr=3e-4)
    print(f"model hidden {a.hidden}, {a.layers} layers, {a.heads} heads: {sum(p.numel() for p in model.parameters()):,} parameters; "
          f"{len(w)} windows, N={w.inputs.num_agents} agents, M={w.inputs.num_polygons} polygons")
    for B in a.sizes:
        inp = w.inputs.take(torch.arange(B) % len(w))

        def step():
            loss = next_token_loss(model, inp)
            opt.zero_grad()
            loss.backward()
            opt.step()

        cpu, wall = timed(step, a.repeats)
        print(f"train step B={B}: {B / cpu:.2f} windows/s CPU ({B / wall:.2f} wall), {cpu:.2f} s CPU per step")


if __name__ == "__main__":
    main()
