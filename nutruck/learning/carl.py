"""Training CaRL in nuTruck: the scenario pools, the evaluation of a policy during training, and the run
(``nutruck train carl``).

A run trains :class:`~nutruck.planning.carl.network.CarlNetwork` with PPO (:mod:`.ppo`) in :class:`.env.TruckEnv`
and evaluates the deterministic policy (the Beta mode, through :class:`~nutruck.planning.carl.planner.CaRLPlanner`,
as ``nutruck benchmark --planner carl`` does) on held scenarios every ``eval_interval`` updates: the mean EPAR, NRS,
score and CLS-Safe go to ``evals.csv`` (the training curves, ``nutruck train-curves``).  ``policy.pt`` (the last
policy) is written beside the trainer's checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch

from ..metrics import compute_metrics
from ..planning.carl.network import save_policy
from ..planning.carl.planner import CaRLPlanner
from ..scenario.batch import collate
from ..sim.engine import simulate
from .env import TruckEnv
from .ppo import PPOConfig, train

EVAL_METRICS = {"epar": "ego_progress_along_expert_route", "nrs": "nrs", "score": "score", "cls_safe": "cls_safe",
                "max_ltr": "max_ltr"}


@torch.no_grad()
def evaluate(model, pattern: str, obs_kind: str, scenarios, challenge: str = "static", batch_size: int = 64) -> dict[str, float]:
    """The deterministic policy closed-loop on ``scenarios`` (whole windows, the benchmark's engine and metrics):
    the means over scenarios of EPAR, NRS, the score, CLS-Safe and max LTR, and the share of failed rows."""
    was_training = model.training
    model.eval()
    values: dict[str, list[float]] = {k: [] for k in EVAL_METRICS}
    failed = []
    for i in range(0, len(scenarios), batch_size):
        batch = collate(scenarios[i : i + batch_size])
        m = compute_metrics(simulate(batch, CaRLPlanner.from_model(model, pattern, obs_kind), None, challenge=challenge), batch)
        for k, name in EVAL_METRICS.items():
            values[k] += m[name].double().tolist()
        failed += m["failed"].tolist()
    model.train(was_training)
    out = {k: float(np.nanmean(v)) if not all(math.isnan(x) for x in v) else math.nan for k, v in values.items()}
    out["failed"] = float(np.mean(failed)) if failed else 0.0
    return out


def train_carl(train_scenarios, eval_scenarios, out_dir: str | Path, pattern: str = "A2-FRO", obs: str = "vector",
               challenge: str = "static", steps: int = 1_000_000, num_envs: int = 256, seed: int = 1,
               eval_interval: int = 10, ppo: dict | None = None, env_options: dict | None = None, progress: bool = True,
               stop_after_updates: int | None = None):
    """Train one CaRL variant; resumes ``out_dir`` if it holds a run.  ``ppo``: overrides of :class:`PPOConfig`;
    ``env_options``: of :class:`TruckEnv`.  Returns the trained network."""
    out_dir = Path(out_dir)
    config = dataclasses.replace(PPOConfig(), total_timesteps=int(steps), seed=int(seed), eval_interval=int(eval_interval), **(ppo or {}))
    env = TruckEnv(train_scenarios, num_envs=num_envs, pattern=pattern, obs=obs, challenge=challenge, seed=seed, **(env_options or {}))
    meta = {"pattern": pattern, "obs": obs, "challenge": challenge, "num_envs": num_envs, "seed": seed,
            "train_scenarios": len(train_scenarios), "eval_scenarios": [s.id for s in eval_scenarios],
            "ppo": dataclasses.asdict(config), "env": {k: str(v) for k, v in (env_options or {}).items()}}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "train.json").write_text(json.dumps(meta, indent=2) + "\n")

    def eval_fn(model, global_step):
        return evaluate(model, pattern, obs, eval_scenarios, challenge="static")

    model = train(env, config, out_dir, eval_fn=eval_fn if eval_scenarios else None, progress=progress,
                  stop_after_updates=stop_after_updates)
    save_policy(out_dir / "policy.pt", model, pattern, {"ppo": dataclasses.asdict(config), "challenge": challenge})
    return model
