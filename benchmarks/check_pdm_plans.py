"""Same-plans check of a PDM-Closed speed change: the closed loop of PDM-Closed + iLQR + the DET on the shipped
scenes (reactive agents), every plan recorded (the returned poses, the chosen proposal, the brake flag and the 15
proposal scores), saved from one tree and compared on another.

    git worktree add /tmp/before <commit>
    PYTHONPATH=/tmp/before .venv/bin/python benchmarks/check_pdm_plans.py --save /tmp/pdm_ref.pt   # the old code
    .venv/bin/python benchmarks/check_pdm_plans.py /tmp/pdm_ref.pt                                 # this tree

The second call prints, per recorded quantity, the maximum absolute difference over every step and scenario
(float64 noise is fine), and the number of steps whose chosen proposal or brake flag differ; it exits 1 where a
choice differs or a difference exceeds ``--tol``.
"""

from __future__ import annotations

import argparse
import sys

import torch

from nutruck.datatypes.interfaces import TrajectoryPlanner


class Recorder(TrajectoryPlanner):
    """Records what the wrapped PDM-Closed planner returns and chooses at every ``plan``."""

    def __init__(self, planner):
        self.planner, self.horizon, self.rows = planner, planner.horizon, []

    def reset(self, batch):
        self.planner.reset(batch)

    def anchor(self, obs):
        return self.planner.anchor(obs)

    def plan(self, obs):
        out = self.planner.plan(obs)
        last = self.planner.last
        self.rows.append({"plan": out.clone(), "anchor": self.planner.anchor(obs).clone(), "best": last["best"].clone(),
                          "brake": last["brake"].clone(), "score": last["scores"].score.clone(),
                          "states": last["states"].clone()})
        return out


def record(batch_size: int, max_steps: int) -> dict:
    from nutruck.control import build_controller
    from nutruck.planning import PLANNERS
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios
    from nutruck.sim.engine import simulate

    scenes = load_scenarios()
    for s in scenes:
        s.sim_num_steps = min(s.sim_num_steps, max_steps)
    batch = collate([scenes[i % len(scenes)] for i in range(batch_size)])
    rec = Recorder(PLANNERS["pdm-closed"]())
    history = simulate(batch, rec, build_controller("ilqr"), challenge="reactive", vehicle="det")
    steps = {k: torch.stack([r[k] for r in rec.rows]) for k in rec.rows[0]}
    steps["ego_xy"] = history.ego_xy.clone() if hasattr(history, "ego_xy") else torch.zeros(0)
    return steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reference", nargs="?", help="the file saved by --save on the old tree")
    ap.add_argument("--save", help="record and save here")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--max-steps", type=int, default=20)
    ap.add_argument("--tol", type=float, default=1e-6, help="largest difference accepted (m, rad, score)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    import nutruck
    from nutruck import _kernels

    print(f"nutruck from {nutruck.__file__}; {_kernels.status()}")
    got = record(args.batch, args.max_steps)
    if args.save:
        torch.save(got, args.save)
        print(f"saved {len(got['plan'])} plans of {args.batch} scenarios to {args.save}")
        return
    ref = torch.load(args.reference)
    bad = False
    for k in ("best", "brake"):
        diff = int((ref[k] != got[k]).any(-1).sum()) if ref[k].shape == got[k].shape else -1
        print(f"{k}: {diff} of {len(ref[k])} steps differ" if diff >= 0 else f"{k}: shapes differ")
        bad |= diff != 0
    for k in ("plan", "anchor", "score", "states", "ego_xy"):
        if ref[k].shape != got[k].shape:
            print(f"{k}: shapes differ {tuple(ref[k].shape)} vs {tuple(got[k].shape)}")
            bad = True
            continue
        a, b = ref[k].double(), got[k].double()
        same = (a == b) | (a.isnan() & b.isnan()) | (a.isinf() & b.isinf() & (a == b))
        d = torch.where(same, torch.zeros_like(a), (a - b).abs().nan_to_num(torch.inf))
        m = float(d.max()) if d.numel() else 0.0
        print(f"{k}: max abs diff {m:.3e} ({int((~same).sum())} of {a.numel()} values not bit-equal)")
        bad |= m > args.tol
    print("SAME PLANS" if not bad else "DIFFERENT")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
