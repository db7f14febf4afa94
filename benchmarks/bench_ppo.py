"""The cost of one PPO update (``nutruck.learning.ppo.ppo_update``: CaRL's 2 epochs x 4 minibatches of 1024) per
4096-sample batch, alone, on fake observation tensors; and the cost of the rollout's policy forward passes over
the same 4096 samples (``get_action_and_value`` in chunks of B = 1024, no grad).

    .venv/bin/python benchmarks/bench_ppo.py --obs vector --threads 1 2
    .venv/bin/python benchmarks/bench_ppo.py --obs raster --threads 1 2 --samples 256 --repeats 1

Prints wall and CPU (process) seconds per 4096 samples, best of ``--repeats`` after one untimed warm-up, and the
parameter count. ``--samples N`` times a batch of N samples (minibatches of N / 4, as CaRL's 4096 / 1024) and
scales to 4096: the cost is matrix products and convolutions, linear in the samples (the raster network's full
batch would take minutes per repeat here).
"""

from __future__ import annotations

import argparse
import time

import torch

from nutruck.learning.ppo import PPOConfig, make_optimizer, ppo_update
from nutruck.planning.carl import CarlNetwork


def fake_batch(obs_shapes: dict[str, tuple[int, ...]], action_dim: int, n: int) -> dict:
    """A batch of ``n`` random samples with the shapes and dtypes of an environment's rollout."""
    g = torch.Generator().manual_seed(0)
    obs = {}
    for k, shape in obs_shapes.items():
        if k == "raster":
            obs[k] = torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)
        else:
            obs[k] = torch.randn((n, *shape), generator=g)
    return {"obs": obs, "actions": torch.rand((n, action_dim), generator=g) * 2 - 1, "logprobs": torch.randn(n, generator=g) - 2,
            "values": torch.randn(n, generator=g), "advantages": torch.randn(n, generator=g), "returns": torch.randn(n, generator=g)}


def timed(fn, repeats: int) -> tuple[float, float]:
    """Best (wall s, CPU s) of ``repeats`` calls after one untimed call."""
    fn()
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best = min(best, (time.perf_counter() - w, time.process_time() - c))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--obs", choices=("vector", "raster"), default="vector")
    ap.add_argument("--vector-dim", type=int, default=256, help="D of the vector observation")
    ap.add_argument("--measurements", type=int, default=16, help="M")
    ap.add_argument("--action-dim", type=int, default=12)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256], help="CarlNetwork MLP widths to time (256: CaRL's)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--samples", type=int, default=4096, help="batch size timed (scaled to 4096)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    shapes = {"measurements": (args.measurements,), "value": (4,)}
    shapes["raster" if args.obs == "raster" else "vector"] = (9, 256, 256) if args.obs == "raster" else (args.vector_dim,)
    config = PPOConfig(total_batch_size=args.samples, minibatch_size=args.samples // 4)
    scale = 4096 / args.samples
    chunk = min(1024, args.samples)
    dev = torch.device(args.device)
    batch = fake_batch(shapes, args.action_dim, config.total_batch_size)
    batch = {k: ({kk: vv.to(dev) for kk, vv in v.items()} if isinstance(v, dict) else v.to(dev)) for k, v in batch.items()}
    for hidden, threads in [(h, t) for h in args.hidden for t in args.threads]:
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        model = CarlNetwork(shapes, args.action_dim, hidden).to(dev)
        opt = make_optimizer(model, config)
        n_params = sum(p.numel() for p in model.parameters())

        def update():
            ppo_update(model, opt, batch, config)
            if dev.type == "cuda":
                torch.cuda.synchronize()

        def rollout_forward():
            with torch.no_grad():
                for s in range(0, config.total_batch_size, chunk):
                    model.get_action_and_value({k: v[s:s + chunk] for k, v in batch["obs"].items()})
            if dev.type == "cuda":
                torch.cuda.synchronize()

        uw, uc = (scale * t for t in timed(update, args.repeats))
        fw, fc = (scale * t for t in timed(rollout_forward, args.repeats))
        print(f"{args.obs:6s} hidden {hidden} threads {threads}  params {n_params:,}  update {uw:.3f} s wall {uc:.3f} s cpu  "
              f"rollout forward {fw:.3f} s wall {fc:.3f} s cpu  (per 4096 samples; "
              f"update alone caps training at {4096 / uw:,.0f} steps/s, update + forward at {4096 / (uw + fw):,.0f})", flush=True)


if __name__ == "__main__":
    main()
