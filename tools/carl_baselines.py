"""Reference action policies for the CaRL rows: what a trained policy must beat.  On the scenes the filter keeps,
closed loop (the benchmark's engine and metrics), static challenge by default: standing still (full brake),
coasting (zero torque, straight wheels: the truck keeps the recorded initial speed), and uniform random actions
(seeded), each through the A2-FRO pattern.

    .venv/bin/python tools/carl_baselines.py [--challenge static]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from nutruck.benchmark.kept_list import feasible_scenarios
from nutruck.datatypes.interfaces import ActionPlanner
from nutruck.metrics import compute_metrics
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import simulate
from nutruck.vehicle.actions import scale_action


class Fixed(ActionPlanner):
    """A2-FRO actions in [-1, 1]: a constant one, or uniform random ones (``action=None``)."""

    pattern = "A2-FRO"

    def __init__(self, action=None, seed: int = 0):
        self.action, self.g = action, torch.Generator().manual_seed(seed)

    def act(self, obs):
        B, p = obs.batch_size, obs.vehicle_params
        if self.action is None:
            a = torch.rand(B, 2, generator=self.g) * 2 - 1
        else:
            a = torch.tensor(self.action).expand(B, 2)
        return scale_action(self.pattern, a.to(obs.ego_xy.dtype), p.torque_drive_max, p.torque_brake_max)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--challenge", default="static")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenes = feasible_scenarios(load_scenarios())[0]
    batch = collate(scenes)
    print(f"{len(scenes)} kept scenes, {args.challenge}; scores x100")
    print("| policy | CLS | CLS-Safe | NRS | EPAR | max LTR | failed |")
    print("|:--|--:|--:|--:|--:|--:|--:|")
    for name, planner in (("standing still (full brake)", Fixed([-1.0, 0.0])), ("coasting (zero action)", Fixed([0.0, 0.0])),
                          ("uniform random actions", Fixed(None))):
        m = compute_metrics(simulate(batch, planner, None, challenge=args.challenge), batch)

        def mean(k):
            return float(np.nanmean(m[k].double().numpy()))

        print(f"| {name} | {100 * mean('score'):.2f} | {100 * mean('cls_safe'):.2f} | {100 * mean('nrs'):.2f} | "
              f"{100 * mean('ego_progress_along_expert_route'):.2f} | {float(m['max_ltr'].max()):.2f} | {int(m['failed'].sum())} |")


if __name__ == "__main__":
    main()
