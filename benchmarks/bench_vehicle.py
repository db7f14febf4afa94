"""Wheel-model substeps per second of the DET model: the fused C fast path against the plain eager-torch
reference of the same equations, in the same run.

    .venv/bin/python benchmarks/bench_vehicle.py [--dtype float32|float64] [--batch 1 256 4096 65536] [--seconds 1.0]

One "substep" is one 100 Hz forward-Euler step of one truck (all six wheels); ``B * substeps / s`` is
reported for :meth:`DETModel.advance` (one 10 Hz interval = 10 substeps, control ramp, loads and LTR at
every substep).  The script also checks that both paths give the same numbers.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from nutruck import _kernels
from nutruck.vehicle import DETModel


def inputs(b: int, dtype: torch.dtype):
    g = torch.Generator().manual_seed(0)
    s = torch.zeros(b, 6, dtype=dtype)
    s[:, 0] = (torch.rand(b, generator=g) * 25).to(dtype)
    s[:, 1] = (torch.randn(b, generator=g) * 0.3).to(dtype)
    s[:, 2] = (torch.randn(b, generator=g) * 0.2).to(dtype)
    s[:, 5] = torch.randn(b, generator=g).to(dtype)
    u0 = torch.zeros(b, 12, dtype=dtype)
    u0[:, :6] = (torch.randn(b, 6, generator=g) * 800).to(dtype)
    u0[:, 6:] = (torch.randn(b, 6, generator=g) * 0.2).to(dtype)
    u1 = u0 + torch.cat((torch.randn(b, 6, generator=g) * 300, torch.randn(b, 6, generator=g) * 0.03), 1).to(dtype)
    return s, u0, u1


def rate(model: DETModel, args, seconds: float) -> float:
    model.advance(*args)  # warm-up
    n, t0 = 0, time.perf_counter()
    while True:
        model.advance(*args)
        n += 1
        el = time.perf_counter() - t0
        if el >= seconds and n >= 2:
            return args[0].shape[0] * model.params.substeps * n / el


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 256, 4096, 65536])
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum timing window per measurement")
    a = ap.parse_args()
    dtype = getattr(torch, a.dtype)
    fast, ref = DETModel(fast=True), DETModel(fast=False)
    if _kernels.library() is None:
        print("fast path unavailable (C kernels not built): both columns are eager torch")
    print(_kernels.status())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, dtype {a.dtype}, "
          f"load average {os.getloadavg()[0]:.1f}")
    threads = torch.get_num_threads()
    print(f"{'B':>7} {'eager Msub/s':>13} {'eager 1 thr':>12} {'fast Msub/s':>12} {'ratio':>7} {'max |diff| states':>18}")
    for b in a.batch:
        args = inputs(b, dtype)
        diff = (fast.advance(*args).states - ref.advance(*args).states).abs().max().item()
        r_ref = rate(ref, args, a.seconds)
        torch.set_num_threads(1)  # eager torch on a busy 2-core machine is often faster single-threaded
        r_ref1 = rate(ref, args, a.seconds)
        torch.set_num_threads(threads)
        r_fast = rate(fast, args, a.seconds)
        best = max(r_ref, r_ref1)
        print(f"{b:>7} {r_ref / 1e6:>13.3f} {r_ref1 / 1e6:>12.3f} {r_fast / 1e6:>12.3f} {r_fast / best:>7.1f} {diff:>18.2e}")
    print("ratio = fast / the better eager column")


if __name__ == "__main__":
    main()
