"""Plan-R1's network on the CPU: a 16-token rollout (KV cache against recomputing every step) and a training
step (forward + backward), beside the original class in the same run when its venv is given.

Random scenes (``nutruck.planning.planr1.synthetic``: about 12 agents incl. the ego, 30 polygons with up to 10
segments and a lane graph), the original's configuration (5,036,288 parameters), one network (``pred``), one
torch thread by default, CPU seconds of this process (``time.process_time``) and wall seconds.  The original
runs in its own venv (``--original-python``, ``--original-repo``: tools/parity/planr1/README.md), on the same
scenes, from a subprocess.

    .venv/bin/python benchmarks/bench_planr1.py                          # rollouts at B = 4, 64; training at 4, 16
    .venv/bin/python benchmarks/bench_planr1.py --original-python /work/planr1-orig-venv/bin/python \\
        --original-repo /tmp/planr1_orig
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def timed(fn) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def original_times(args, inputs: dict, vocab: dict) -> dict | None:
    """The original's rollout and training step on ``inputs`` (None when its venv is not given)."""
    if not (args.original_python and args.original_repo and os.path.exists(args.original_python)):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        torch.save(inputs, Path(tmp) / "inputs.pt")
        torch.save(vocab, Path(tmp) / "vocab.pt")
        cmd = [args.original_python, str(ROOT / "tools/parity/planr1/original_side.py"), "--repo", args.original_repo,
               "--inputs", f"{tmp}/inputs.pt", "--vocab", f"{tmp}/vocab.pt", "--out", f"{tmp}/o", "--time",
               "--threads", str(args.threads)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rollout-sizes", type=int, nargs="+", default=[4, 64])
    ap.add_argument("--train-sizes", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--recompute-max-batch", type=int, default=4,
                    help="nuTruck's no-cache rollout only up to this batch (it is the slow reference)")
    ap.add_argument("--original-python", default=None)
    ap.add_argument("--original-repo", default=None)
    ap.add_argument("--vocab", default=None, help="a vocabulary file (default: random)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from nutruck.planning.planr1.model import PlanR1Network, next_token_loss
    from nutruck.planning.planr1.rollout import rollout
    from nutruck.planning.planr1.synthetic import random_batch

    sys.path.insert(0, str(ROOT / "tools/parity/planr1"))
    from nutruck_side import random_vocabulary

    g = torch.Generator().manual_seed(0)
    vocab = torch.load(args.vocab) if args.vocab else random_vocabulary(g, 1024)
    torch.manual_seed(0)
    net = PlanR1Network().eval()
    print(f"Plan-R1 network, {sum(p.numel() for p in net.parameters()):,} parameters, {args.threads} torch thread(s), "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    print()
    print("| what | B | nuTruck CPU s | nuTruck wall s | nuTruck no-cache CPU s | original CPU s | original wall s "
          "| original / nuTruck (CPU) | scenario-rollouts/s (CPU) |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|", flush=True)

    def row(what, b, t, rec, orig):
        (wall, cpu) = t
        rec_s = f"{rec[1]:.2f}" if rec else "-"
        o_cpu, o_wall = (f"{orig[1]:.2f}", f"{orig[0]:.2f}") if orig else ("-", "-")
        ratio = f"{orig[1] / cpu:.1f}x" if orig else (f"{rec[1] / cpu:.1f}x (no-cache)" if rec else "-")
        per_s = f"{b / cpu:.1f}" if what.startswith("16") else "-"
        print(f"| {what} | {b} | {cpu:.2f} | {wall:.2f} | {rec_s} | {o_cpu} | {o_wall} | {ratio} | {per_s} |", flush=True)

    for b in args.rollout_sizes:
        x = random_batch(torch.Generator().manual_seed(b), b)
        hist = x.intervals(0, 4)
        with torch.no_grad():
            rollout(net, hist, vocab, num_steps=2)  # warm-up
            cached = timed(lambda: rollout(net, hist, vocab))
            recompute = (timed(lambda: rollout(net, hist, vocab, use_cache=False))
                         if b <= args.recompute_max_batch else None)
        orig = original_times(args, x.as_dict(), vocab)
        row("16-token rollout", b, cached, recompute, orig and (orig["rollout_wall_s"], orig["rollout_cpu_s"]))
    for b in args.train_sizes:
        x = random_batch(torch.Generator().manual_seed(100 + b), b)
        net.train()

        def step():
            net.zero_grad(set_to_none=True)
            next_token_loss(net, x).backward()
        step()  # warm-up
        t = timed(step)
        net.eval()
        orig = original_times(args, x.as_dict(), vocab)
        row("training step (fwd + bwd)", b, t, None, orig and (orig["train_wall_s"], orig["train_cpu_s"]))


if __name__ == "__main__":
    main()
