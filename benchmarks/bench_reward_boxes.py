"""CPU time of CaRL's reward's collision + TTC box tests (``learning.reward._moving_collision``, ``_ttc_fails``)
at B = 1024 on six real environment states (random actions): the C kernel ``rw_boxes`` against the torch code
(``NUTRUCK_NO_FASTPATH=1`` around the timed calls only), outputs asserted equal.

    .venv/bin/python benchmarks/bench_reward_boxes.py
"""

from __future__ import annotations

import os
import time

import torch

from nutruck.learning.env import TruckEnv
from nutruck.learning.reward import RewardConfig, _moving_collision, _Nearby, _ttc_fails, ego_geometry
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import reassigned_scenarios


def main(B: int = 1024, states: int = 6, repeats: int = 10) -> None:
    torch.set_num_threads(1)
    base = load_scenarios()
    pool = base + [r for s in base for r in reassigned_scenarios(s, max_per_scene=1000)]
    env = TruckEnv(pool, num_envs=B, challenge="nonreactive", seed=0)
    env.reset(seed=0)
    g = torch.Generator().manual_seed(0)
    c = RewardConfig()
    cpu = {"c": 0.0, "torch": 0.0}
    for s in range(states):
        env.step(torch.rand(B, env.action_dim, generator=g) * 1.4 - 0.4)
        obs = env.sim.observe(agent_history=True)
        corners = ego_geometry(obs, env.sim).corners
        near = _Nearby(obs)
        outs = {}
        for mode in ("c", "torch"):
            if mode == "torch":
                os.environ["NUTRUCK_NO_FASTPATH"] = "1"
            t = time.process_time()
            for _ in range(repeats):
                outs[mode] = (_moving_collision(obs, corners, c.moving_speed, near), _ttc_fails(obs, corners, c, near))
            cpu[mode] += time.process_time() - t
            os.environ.pop("NUTRUCK_NO_FASTPATH", None)
        assert all(torch.equal(a, b) for a, b in zip(outs["c"], outs["torch"]))
        print(f"state {s}: {int(outs['c'][1].sum())} TTC failures, {int(outs['c'][0].sum())} collisions")
    n = states * repeats
    print(f"C {1000 * cpu['c'] / n:.2f} ms CPU per step, torch {1000 * cpu['torch'] / n:.2f} ms, "
          f"{cpu['torch'] / cpu['c']:.2f}x")


if __name__ == "__main__":
    main()
