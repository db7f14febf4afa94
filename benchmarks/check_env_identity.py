"""Bit-identity check of a speed change to the training environment: every output of ``TruckEnv.step`` (the
observation, reward, terminated, truncated and every ``info`` tensor, the reward's parts included) over fixed
seeded action sequences, saved from one tree and compared on another (NaN compares equal to itself).

    git worktree add /tmp/before <commit>      # or a copy of its tree and built kernels
    PYTHONPATH=/tmp/before .venv/bin/python benchmarks/check_env_identity.py --save /tmp/env_ref.pt   # the old code
    .venv/bin/python benchmarks/check_env_identity.py /tmp/env_ref.pt                                 # this tree

The second call prints IDENTICAL per case or the differing tensors (largest absolute difference) and exits 1 on
any difference.  Cases: static B = 64 random actions 30 steps; non-reactive B = 256 random actions 25 steps (many
restarts); non-reactive B = 64 constant actions 30 steps; raster B = 8 random actions 8 steps; reactive B = 32
random actions 12 steps.
"""

from __future__ import annotations

import sys

import torch

from nutruck.learning.env import TruckEnv
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import reassigned_scenarios

CASES = (  # name, challenge, obs, B, steps, actions
    ("static_vec_64", "static", "vector", 64, 30, "random"),
    ("nonreactive_vec_256", "nonreactive", "vector", 256, 25, "random"),
    ("nonreactive_vec_64_const", "nonreactive", "vector", 64, 30, "constant"),
    ("nonreactive_raster_8", "nonreactive", "raster", 8, 8, "random"),
    ("reactive_vec_32", "reactive", "vector", 32, 12, "random"),
)


def _flat(prefix: str, x, out: dict) -> None:
    if isinstance(x, dict):
        for k in sorted(x):
            _flat(f"{prefix}.{k}", x[k], out)
    elif isinstance(x, torch.Tensor):
        out[prefix] = x.detach().clone()


def run_case(pool, challenge: str, obs: str, B: int, steps: int, actions: str) -> dict:
    env = TruckEnv(pool, num_envs=B, pattern="A2-FRO", obs=obs, challenge=challenge, seed=0)
    g = torch.Generator().manual_seed(1)
    out: dict = {}
    _flat("reset", env.reset(seed=0), out)
    for t in range(steps):
        if actions == "random":
            a = torch.rand(B, env.action_dim, generator=g) * 1.2 - 0.2
        else:
            a = torch.cat([torch.full((B, 1), 0.2), torch.zeros(B, env.action_dim - 1)], 1)
        o, r, term, trunc, info = env.step(a)
        _flat(f"{t}.obs", o, out)
        _flat(f"{t}.reward", r, out)
        _flat(f"{t}.terminated", term, out)
        _flat(f"{t}.truncated", trunc, out)
        _flat(f"{t}.info", info, out)
    return out


def main() -> None:
    torch.set_num_threads(1)
    base = load_scenarios()
    pool = base + [r for s in base for r in reassigned_scenarios(s, max_per_scene=1000)]
    results = {name: run_case(pool, *spec) for name, *spec in CASES}
    if sys.argv[1:2] == ["--save"]:
        torch.save(results, sys.argv[2])
        print(f"saved {sum(len(v) for v in results.values())} tensors of {len(results)} cases to {sys.argv[2]}")
        return
    ref = torch.load(sys.argv[1])
    bad = 0
    for name, got in results.items():
        want = ref[name]
        diffs = []
        for k in sorted(set(want) | set(got)):
            a, b = want.get(k), got.get(k)
            if a is None or b is None:
                diffs.append(f"{k}: only in {'new' if a is None else 'reference'}")
            elif a.shape != b.shape or a.dtype != b.dtype:
                diffs.append(f"{k}: {a.dtype}{tuple(a.shape)} vs {b.dtype}{tuple(b.shape)}")
            elif not torch.equal(a, b):
                if a.is_floating_point():
                    nan_same = torch.equal(torch.isnan(a), torch.isnan(b))
                    if nan_same and torch.equal(torch.nan_to_num(a), torch.nan_to_num(b)):
                        continue
                    err = (torch.nan_to_num(a) - torch.nan_to_num(b)).abs().max().item()
                    diffs.append(f"{k}: max |diff| {err:.3g}")
                else:
                    diffs.append(f"{k}: {(a != b).sum().item()} entries differ")
        print(f"{name}: " + ("IDENTICAL" if not diffs else f"{len(diffs)} tensors differ"))
        for d in diffs[:20]:
            print("   ", d)
        bad += bool(diffs)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
