"""Stage-1 (imitation) training of a small Plan-R1 on the shipped scenes and their ego-reassigned scenarios, one
torch thread, bounded wall time; copies ``model.pt`` to ``checkpoints/planr1-il-small.pt`` only when the model's
held-out ADE (all agents) beats constant velocity (``nutruck train planr1 --stage il`` runs the same training
without the copy rule):

    nice .venv/bin/python tools/train_planr1_il_small.py --out runs/planr1-il-small [--minutes 20 --hidden 32 --layers 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import torch

from nutruck.learning.planr1_il import ILConfig, train_planr1_il
from nutruck.planning.planr1.model import PlanR1Config
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import reassigned_scenarios

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "planr1-il-small")
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--hidden", type=int, default=32)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=1024)
    ap.add_argument("--eval-every", type=int, default=1)
    ap.add_argument("--init-from", type=Path, default=None, help="start from this stage-1 model.pt (same configuration)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--vocab", type=Path, default=ROOT / "checkpoints" / "planr1-tokens-1024.pt")
    a = ap.parse_args()
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    scenes = load_scenarios()
    scenarios = scenes + [r for s in scenes for r in reassigned_scenarios(s)]
    cfg = ILConfig(epochs=a.epochs, batch_size=a.batch, lr=a.lr, warmup_epochs=a.warmup, seed=a.seed,
                   time_budget_s=a.minutes * 60, eval_every=a.eval_every,
                   init_from=str(a.init_from) if a.init_from else None)
    mcfg = PlanR1Config(hidden_dim=a.hidden, num_attn_layers=a.layers, num_heads=a.heads)
    _, ev = train_planr1_il(scenarios, MotionVocabulary.load(a.vocab), a.out, cfg, mcfg, progress=False)
    took = {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - c0, 1)}
    print(json.dumps({"eval": ev, **took}, indent=2))
    if ev and ev["ade"] < ev["cv_ade"]:
        shutil.copy(a.out / "model.pt", ROOT / "checkpoints" / "planr1-il-small.pt")
        print("beats constant velocity: copied to checkpoints/planr1-il-small.pt")
    else:
        print("does not beat constant velocity: not copied")


if __name__ == "__main__":
    main()
