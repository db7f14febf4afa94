"""PPO as CaRL configures it, in the CleanRL manner: the config, the storage, the rollout, GAE, the update and the
training loop with its logs, checkpoints and resume, top to bottom in one file.

The environment is any object with nuTruck's batched tensor interface (``nutruck.learning.env.TruckEnv``, or
``tests/toy_env.py``): ``num_envs`` (B), ``pattern``, ``action_dim``, ``obs_shapes`` / ``obs_dtypes`` (per-env),
``device``, ``reset(seed) -> obs``, ``step(action) -> obs, reward, terminated, truncated, info`` with same-step
auto-reset, and ``state_dict`` / ``load_state_dict``. The policy is :class:`nutruck.planning.carl.CarlNetwork`
(a Beta per action dimension).

Choices and conventions:

- One update uses ``total_batch_size`` = B x T samples (T = rollout length, so B must divide the batch), split
  into minibatches of ``minibatch_size``, ``update_epochs`` passes, the learning rate annealed linearly to 0 over
  ``total_timesteps // total_batch_size`` updates.
- ``dones[t]`` is True where ``obs[t]`` is the first observation of a new episode (the previous step ended it;
  same-step reset). GAE stops at those boundaries. Truncation is treated as termination (no bootstrap), as in
  CaRL, which sets both; the observation needed to bootstrap a truncated episode is gone with same-step reset.
- Rollout storage lives on ``env.device`` with the environment's dtypes (the raster stays uint8:
  4096 x 9 x 256 x 256 bytes = 2.4 GB per batch).
- Everything random (Beta samples, minibatch permutations) draws from torch's global generators, seeded from
  ``config.seed`` and saved in every checkpoint with numpy's, Python's and the environment's state: on CPU the
  same seed gives bitwise the same run, and a resumed run continues the RNG streams exactly.

Outputs in ``out_dir``: ``train.csv`` (one row per update), ``evals.csv`` (one row per ``eval_fn`` call),
``checkpoints/latest.pt`` (every ``save_interval`` updates) and ``checkpoints/step_XXXXXXXX.pt`` (every
``checkpoint_interval`` updates, named by the global step), and TensorBoard event files in ``tb/`` when the
``tensorboard`` package is importable (the ``train`` extra). A checkpoint's ``"policy"`` entry is a
:func:`nutruck.planning.carl.policy_dict`, so :func:`nutruck.planning.carl.load_policy` reads any of them.
"""

from __future__ import annotations

import csv
import dataclasses
import random
import time
import warnings
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from ..planning.carl import CarlNetwork, policy_dict


@dataclasses.dataclass
class PPOConfig:
    """Every PPO setting in one place; the defaults are CaRL's (learned-planners.md §1)."""

    total_timesteps: int = 10_000_000  # environment steps (all B slots counted) to train for
    learning_rate: float = 2.5e-4
    anneal_lr: bool = True  # linear decay to 0 over the run
    adam_eps: float = 1e-5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    update_epochs: int = 2
    clip_coef: float = 0.1
    clip_vloss: bool = True
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    norm_adv: bool = True
    total_batch_size: int = 4096  # samples per update (B x rollout length)
    minibatch_size: int = 1024
    seed: int = 1
    hidden: int = 256  # CarlNetwork's MLP width (256: CaRL's network; 64 is about 16x cheaper per update)
    eval_interval: int = 0  # updates between eval_fn calls (0: only at the end)
    save_interval: int = 1  # updates between writes of checkpoints/latest.pt
    checkpoint_interval: int = 100  # updates between kept checkpoints/step_XXXXXXXX.pt (0: none)
    stats_window: int = 10  # the running episode means cover the episodes of this many last updates


RESUMABLE_CHANGES = ("total_timesteps", "eval_interval", "save_interval", "checkpoint_interval", "stats_window")
"""Config fields that may differ between a checkpoint and the config of the run that resumes it."""


def rollout_length(config: PPOConfig, num_envs: int) -> int:
    """T = total_batch_size / num_envs; raises unless it divides and the minibatch divides the batch."""
    if config.total_batch_size % num_envs or config.total_batch_size % config.minibatch_size:
        raise ValueError(f"total_batch_size {config.total_batch_size} must be a multiple of num_envs {num_envs} "
                         f"and of minibatch_size {config.minibatch_size}")
    return config.total_batch_size // num_envs


# ---------------------------------------------------------------------------------------------------------------
# storage, GAE, update


def make_storage(env, T: int) -> dict[str, Any]:
    """Rollout buffers on ``env.device``: ``obs`` (a dict, each (T, B, *shape) in the env's dtype), ``actions``
    (T, B, action_dim), ``logprobs``, ``rewards``, ``values`` (T, B) float32 and ``dones`` (T, B) float32."""
    B, dev = env.num_envs, env.device
    f = dict(dtype=torch.float32, device=dev)
    return {
        "obs": {k: torch.zeros((T, B, *shape), dtype=env.obs_dtypes[k], device=dev) for k, shape in env.obs_shapes.items()},
        "actions": torch.zeros((T, B, env.action_dim), **f),
        "logprobs": torch.zeros((T, B), **f),
        "rewards": torch.zeros((T, B), **f),
        "values": torch.zeros((T, B), **f),
        "dones": torch.zeros((T, B), **f),
    }


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                next_done: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout.

    Args:
        rewards, values, dones: (T, B); ``dones[t]`` = 1 where ``obs[t]`` starts a new episode.
        next_value, next_done: (B,) the value and start flag of the observation after the rollout.
    Returns:
        advantages and returns (= advantages + values), (T, B).
    """
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        if t == T - 1:
            nonterminal, next_v = 1.0 - next_done.float(), next_value
        else:
            nonterminal, next_v = 1.0 - dones[t + 1], values[t + 1]
        delta = rewards[t] + gamma * next_v * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        advantages[t] = last
    return advantages, advantages + values


def ppo_update(model: CarlNetwork, optimizer: torch.optim.Optimizer, batch: dict[str, Any], config: PPOConfig) -> dict[str, float]:
    """``update_epochs`` passes of clipped PPO over a flattened batch.

    Args:
        batch: ``obs`` (dict, each (N, *shape)), ``actions`` (N, action_dim) in [-1, 1], ``logprobs``,
            ``values``, ``advantages``, ``returns`` (N,).
    Returns:
        the last minibatch's losses, the mean clip fraction, the last approx KL and the explained variance.
    """
    N = batch["logprobs"].shape[0]
    device = batch["logprobs"].device
    clipfracs = []
    for _ in range(config.update_epochs):
        perm = torch.randperm(N, device=device)
        for start in range(0, N, config.minibatch_size):
            mb = perm[start: start + config.minibatch_size]
            obs = {k: v[mb] for k, v in batch["obs"].items()}
            _, newlogprob, entropy, newvalue = model.get_action_and_value(obs, batch["actions"][mb])
            logratio = newlogprob - batch["logprobs"][mb]
            ratio = logratio.exp()
            with torch.no_grad():
                approx_kl = ((ratio - 1.0) - logratio).mean()  # http://joschu.net/blog/kl-approx.html
                clipfracs.append(((ratio - 1.0).abs() > config.clip_coef).float().mean())

            adv = batch["advantages"][mb]
            if config.norm_adv:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)).mean()

            ret = batch["returns"][mb]
            if config.clip_vloss:
                old_v = batch["values"][mb]
                v_clipped = old_v + (newvalue - old_v).clamp(-config.clip_coef, config.clip_coef)
                v_loss = 0.5 * torch.max((newvalue - ret) ** 2, (v_clipped - ret) ** 2).mean()
            else:
                v_loss = 0.5 * ((newvalue - ret) ** 2).mean()
            entropy_loss = entropy.mean()
            loss = pg_loss + config.vf_coef * v_loss
            if config.ent_coef:  # CaRL's is 0: no backward through the digammas
                loss = loss - config.ent_coef * entropy_loss

            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            optimizer.step()

    y_pred, y_true = batch["values"], batch["returns"]
    var_y = y_true.var()
    explained_var = (1.0 - (y_true - y_pred).var() / var_y) if var_y > 0 else torch.tensor(float("nan"))
    return {"pg_loss": pg_loss.item(), "v_loss": v_loss.item(), "entropy": entropy_loss.item(), "approx_kl": approx_kl.item(),
            "clipfrac": torch.stack(clipfracs).mean().item(), "explained_var": float(explained_var)}


def make_optimizer(model: nn.Module, config: PPOConfig) -> torch.optim.Adam:
    """Adam (betas 0.9, 0.999, eps ``config.adam_eps``, no weight decay); the fused kernel where torch has one for
    the device (one kernel for all parameters instead of a dozen small ops each)."""
    try:
        return torch.optim.Adam(model.parameters(), lr=config.learning_rate, eps=config.adam_eps, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(model.parameters(), lr=config.learning_rate, eps=config.adam_eps)


# ---------------------------------------------------------------------------------------------------------------
# logs and checkpoints


TRAIN_COLUMNS = ("global_step", "update", "wall_s", "sps", "rollout_s", "update_s", "lr", "pg_loss", "v_loss", "entropy",
                 "approx_kl", "clipfrac", "explained_var", "episodes", "mean_return", "mean_length")
"""``train.csv``'s first columns; the means of extra per-episode ``info`` entries (``mean_<key>``) follow."""


class CsvLog:
    """An append-only CSV whose header is fixed by the first row written (or read from an existing file)."""

    def __init__(self, path: Path):
        self.path = path
        self.columns: list[str] | None = None
        if path.exists() and path.stat().st_size:
            with open(path, newline="") as f:
                self.columns = next(csv.reader(f), None)

    def truncate_after(self, global_step: int) -> None:
        """Drop rows logged after ``global_step`` (a run that died between a log row and its checkpoint)."""
        if self.columns is None:
            return
        with open(self.path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(float(r["global_step"])) <= global_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict[str, Any]) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row)
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def _tensorboard(out_dir: Path, purge_step: int | None):
    """A SummaryWriter into ``out_dir/tb``, or None (with a warning) when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        warnings.warn("tensorboard is not installed (pip install -e '.[train]'): logging to train.csv only", stacklevel=3)
        return None
    return SummaryWriter(str(out_dir / "tb"), purge_step=purge_step)


def rng_state(device: torch.device) -> dict[str, Any]:
    """torch (CPU and, on CUDA, the device's), numpy and Python RNG states."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)


def _save(path: Path, ckpt: dict[str, Any]) -> None:
    """Write atomically (a killed run never leaves a torn latest.pt)."""
    tmp = path.with_suffix(".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------------------------
# training


def train(env, config: PPOConfig, out_dir: str | Path, eval_fn: Callable[[CarlNetwork, int], dict[str, float]] | None = None,
          resume: bool = True, progress: bool = True, stop_after_updates: int | None = None) -> CarlNetwork:
    """Train CaRL's network with PPO in ``env``; see the module docstring for the files written.

    Args:
        env: a batched environment (module docstring).
        config: the PPO settings.
        out_dir: the run folder; with ``resume`` and an existing ``checkpoints/latest.pt`` the run continues from it
            (model, optimizer, update count, RNG streams, the environment's state; the environment's running
            episodes restart unless it sets ``resumes_episodes = True`` and restores them in ``load_state_dict``).
        eval_fn: ``eval_fn(model, global_step) -> {name: value}``, called every ``config.eval_interval`` updates and
            after the last one (under ``torch.no_grad``, the model in eval mode); rows go to ``evals.csv``.
        resume: continue from ``latest.pt`` if there is one (else start afresh, overwriting the logs).
        progress: show a rich progress bar.
        stop_after_updates: return after this many updates of this call (an interruption on purpose; the run
            resumes later as if it had not stopped).
    Returns:
        the trained network.
    """
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    device = torch.device(env.device)
    B = env.num_envs
    T = rollout_length(config, B)
    num_updates = config.total_timesteps // config.total_batch_size
    if num_updates < 1:
        raise ValueError(f"total_timesteps {config.total_timesteps} is less than one batch ({config.total_batch_size})")

    random.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)
    torch.backends.cudnn.deterministic = True

    model = CarlNetwork(env.obs_shapes, env.action_dim, config.hidden).to(device)
    optimizer = make_optimizer(model, config)
    update, global_step, wall_before = 0, 0, 0.0
    windows: deque = deque(maxlen=config.stats_window)  # per update: (count, sums of return, length and extras)

    latest = ckpt_dir / "latest.pt"
    if resume and latest.exists():
        ckpt = torch.load(latest, map_location="cpu", weights_only=False)
        saved = PPOConfig(**ckpt["config"])
        diff = [f.name for f in dataclasses.fields(PPOConfig)
                if f.name not in RESUMABLE_CHANGES and getattr(saved, f.name) != getattr(config, f.name)]
        if diff:
            raise ValueError(f"{latest} was trained with other settings ({', '.join(diff)}); use another out_dir or resume=False")
        model.load_state_dict(ckpt["policy"]["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        update, global_step, wall_before = ckpt["update"], ckpt["global_step"], ckpt["wall_s"]
        windows.extend(ckpt["stats_windows"])
        env.load_state_dict(ckpt["env"])
        if getattr(env, "resumes_episodes", False):
            next_obs = {k: v.to(device) for k, v in ckpt["next_obs"].items()}
            next_done = ckpt["next_done"].to(device)
        else:
            next_obs = env.reset()
            next_done = torch.ones(B, dtype=torch.bool, device=device)
        set_rng_state(ckpt["rng"], device)  # last: nothing above may draw from the restored streams
    else:
        next_obs = env.reset(seed=config.seed)
        next_done = torch.zeros(B, dtype=torch.bool, device=device)
        for name in ("train.csv", "evals.csv"):
            (out_dir / name).unlink(missing_ok=True)

    train_log, eval_log = CsvLog(out_dir / "train.csv"), CsvLog(out_dir / "evals.csv")
    train_log.truncate_after(global_step)
    eval_log.truncate_after(global_step)
    writer = _tensorboard(out_dir, purge_step=global_step or None)
    storage = make_storage(env, T)
    start_time = time.perf_counter()

    def wall_s() -> float:
        return wall_before + time.perf_counter() - start_time

    def run_eval() -> None:
        model.eval()
        with torch.no_grad():
            results = eval_fn(model, global_step)
        model.train()
        eval_log.write({"global_step": global_step, "wall_s": round(wall_s(), 3), **results})
        if writer is not None:
            for k, v in results.items():
                writer.add_scalar(f"eval/{k}", v, global_step)

    def checkpoint() -> dict[str, Any]:
        return {"policy": policy_dict(model, env.pattern, dataclasses.asdict(config), global_step=global_step),
                "optimizer": optimizer.state_dict(), "config": dataclasses.asdict(config), "update": update,
                "global_step": global_step, "wall_s": wall_s(), "rng": rng_state(device), "env": env.state_dict(),
                "next_obs": {k: v.cpu() for k, v in next_obs.items()}, "next_done": next_done.cpu(),
                "stats_windows": list(windows)}

    bar = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        bar = Progress(TextColumn("PPO {task.completed:,.0f}/{task.total:,.0f} steps"), BarColumn(bar_width=16), TimeElapsedColumn(),
                       TextColumn("<"), TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
        task = bar.add_task("train", total=num_updates * config.total_batch_size, completed=global_step, info="")
        bar.start()
    extra_keys: list[str] | None = None
    done_this_call = 0
    try:
        while update < num_updates and (stop_after_updates is None or done_this_call < stop_after_updates):
            update += 1
            if config.anneal_lr:
                optimizer.param_groups[0]["lr"] = (1.0 - (update - 1.0) / num_updates) * config.learning_rate

            # --- rollout: T steps of all B slots
            t0 = time.perf_counter()
            ep_sums = None
            for step in range(T):
                global_step += B
                for k, v in next_obs.items():
                    storage["obs"][k][step] = v
                storage["dones"][step] = next_done.float()
                with torch.no_grad():
                    action, logprob, _, value = model.get_action_and_value(next_obs)
                storage["actions"][step] = action
                storage["logprobs"][step] = logprob
                storage["values"][step] = value
                next_obs, reward, terminated, truncated, info = env.step(action)
                next_done = terminated | truncated
                storage["rewards"][step] = reward
                # per-episode sums over the slots that ended, kept on the device (one transfer per update)
                if extra_keys is None:
                    extra_keys = sorted(k for k, v in info.items() if k not in ("episode_return", "episode_length")
                                        and torch.is_tensor(v) and v.shape == (B,) and (v.is_floating_point() or v.dtype == torch.bool))
                d = next_done.float()
                sums = torch.stack([d.sum(), (info["episode_return"] * d).sum(), (info["episode_length"].float() * d).sum()]
                                   + [(info[k].float() * d).sum() for k in extra_keys])
                ep_sums = sums if ep_sums is None else ep_sums + sums
            rollout_s = time.perf_counter() - t0

            # --- advantages and the update
            t1 = time.perf_counter()
            with torch.no_grad():
                next_value = model.get_value(next_obs)
            advantages, returns = compute_gae(storage["rewards"], storage["values"], storage["dones"], next_value, next_done,
                                              config.gamma, config.gae_lambda)
            flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731  (T, B, ...) -> (T*B, ...)
            batch = {"obs": {k: flat(v) for k, v in storage["obs"].items()}, "actions": flat(storage["actions"]),
                     "logprobs": flat(storage["logprobs"]), "values": flat(storage["values"]),
                     "advantages": flat(advantages), "returns": flat(returns)}
            stats = ppo_update(model, optimizer, batch, config)
            update_s = time.perf_counter() - t1
            done_this_call += 1

            # --- logs
            windows.append(tuple(ep_sums.tolist()))
            count = sum(w[0] for w in windows)
            means = [sum(w[i] for w in windows) / count if count else float("nan") for i in range(1, 3 + len(extra_keys))]
            row = {"global_step": global_step, "update": update, "wall_s": round(wall_s(), 3),
                   "sps": round(config.total_batch_size / (rollout_s + update_s), 1), "rollout_s": rollout_s, "update_s": update_s,
                   "lr": optimizer.param_groups[0]["lr"], **stats, "episodes": int(windows[-1][0]),
                   "mean_return": means[0], "mean_length": means[1], **{f"mean_{k}": m for k, m in zip(extra_keys, means[2:])}}
            train_log.write(row)
            if writer is not None:
                for k, v in row.items():
                    if k not in ("global_step", "update"):
                        writer.add_scalar(f"train/{k}", v, global_step)
            if bar is not None:
                bar.update(task, completed=global_step,
                           info=f"{row['sps']:,.0f}/s  return {means[0]:.2f}  length {means[1]:.1f}")

            # --- evaluations and checkpoints (the evaluation first: a checkpoint covers its row)
            last = update == num_updates
            if eval_fn is not None and ((config.eval_interval and update % config.eval_interval == 0) or last):
                run_eval()
            if config.checkpoint_interval and update % config.checkpoint_interval == 0:
                _save(ckpt_dir / f"step_{global_step:08d}.pt", checkpoint())
            if update % config.save_interval == 0 or last:
                _save(latest, checkpoint())
        if done_this_call and update % config.save_interval and update != num_updates:
            _save(latest, checkpoint())  # a stop between two saves (stop_after_updates)
    finally:
        if bar is not None:
            bar.stop()
        if writer is not None:
            writer.close()
    return model
