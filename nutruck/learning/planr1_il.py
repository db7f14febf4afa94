"""Plan-R1's stage 1: imitation of recorded traffic by next-token prediction (``nutruck train planr1 --stage il``).

Data (:func:`make_windows`): windows of the shipped scenes and their ego-reassigned scenarios (each reassigned
vehicle is a demonstration of its own as the ego; every vehicle, pedestrian and bicycle of a window is a target,
as in the original), one every ``stride`` samples from the first with 2 s of history, as long as at least one
future token remains; features and tokens precomputed once (:mod:`nutruck.planning.planr1.encode`) and cached
to one file, so that an epoch is only the network.  Held-out split by scene (:func:`split_scenes`: every
scenario of a held-out scene, reassigned ones included, is held out; deterministic).

Training (:func:`train_planr1_il`): the original's optimiser and schedule (AdamW, lr 3e-4, weight decay 1e-4 on
the linear layers' weights only, warm-up over ``warmup_epochs`` then cosine, per epoch), next-token
cross-entropy with label smoothing 0.1 over every valid agent and interval (targets: the tokens one interval on,
the last interval masked); validation: token accuracy and loss, and open-loop ADE / FDE of greedy 16-token
rollouts (the original's ``pred_inference``) for the ego and for all agents, beside constant velocity on the same
windows.  Progress bar with windows/s and losses, ``train.csv``, TensorBoard (``tb/``), ``latest.pt`` every epoch
(resume restores the model, optimiser, scheduler, RNG and the epoch, so a resumed run is bit-identical),
``model.pt`` (the network and its vocabulary) at the end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..features import planr1 as features
from ..planning.planr1.encode import TRUCK_BOX, build_inputs
from ..planning.planr1.inputs import PlanR1Inputs, cat
from ..planning.planr1.model import PlanR1Config, PlanR1Network, next_token_loss, next_token_targets
from ..planning.planr1.rollout import rollout
from ..planning.planr1.tokens import INTERVAL_STEPS, MotionVocabulary
from ..scenario.batch import collate
from ..scenario.schema import Scenario
from .ppo import CsvLog, _save, _tensorboard, rng_state, set_rng_state

HISTORY = features.HISTORY_STEPS
FUTURE = features.FUTURE_STEPS


# ---------------------------------------------------------------------------------------------------------------
# data


def split_scenes(scenarios: list[Scenario], val_fraction: float = 0.2) -> tuple[list[Scenario], list[Scenario]]:
    """(train, held out): the scenes ordered by the SHA-1 of their id, the first ``round(val_fraction * scenes)``
    (at least one when there are two or more) held out with every scenario made from them."""
    scenes = sorted({s.metadata.scene_id or s.id for s in scenarios}, key=lambda k: hashlib.sha1(k.encode()).hexdigest())
    n = max(1, round(val_fraction * len(scenes))) if len(scenes) > 1 and val_fraction > 0 else 0
    held = set(scenes[:n])
    return ([s for s in scenarios if (s.metadata.scene_id or s.id) not in held],
            [s for s in scenarios if (s.metadata.scene_id or s.id) in held])


@dataclasses.dataclass
class Windows:
    """Precomputed training windows: the network inputs (20 intervals) and, per agent row, what open-loop
    metrics compare with: the recorded positions at the end of the 16 future intervals ``target`` ``(W, N, 16,
    2)`` (scene frame), their validity, and the current position and velocity ``(W, N, 2)`` (constant
    velocity's start)."""

    inputs: PlanR1Inputs
    target: torch.Tensor
    target_valid: torch.Tensor
    now_position: torch.Tensor
    now_velocity: torch.Tensor
    scenario: list[str]

    def __len__(self) -> int:
        return len(self.scenario)

    def take(self, rows: torch.Tensor) -> "Windows":
        return Windows(self.inputs.take(rows), self.target[rows], self.target_valid[rows], self.now_position[rows],
                       self.now_velocity[rows], [self.scenario[i] for i in rows.tolist()])

    def save(self, path: Path, meta: dict) -> None:
        torch.save({"inputs": self.inputs.as_dict(), "target": self.target, "target_valid": self.target_valid,
                    "now_position": self.now_position, "now_velocity": self.now_velocity, "scenario": self.scenario,
                    "meta": meta}, path)

    @classmethod
    def load(cls, path: Path) -> tuple["Windows", dict]:
        d = torch.load(path, map_location="cpu", weights_only=False)
        return cls(PlanR1Inputs.from_dict(d["inputs"]), d["target"], d["target_valid"], d["now_position"], d["now_velocity"],
                   d["scenario"]), d["meta"]


def make_windows(scenarios: list[Scenario], vocab: MotionVocabulary, stride: int = 10, max_agents: int = features.MAX_AGENTS,
                 ego_box: tuple[float, float, float] = TRUCK_BOX, chunk: int = 16) -> Windows:
    """Every window of ``scenarios`` (module doc), ``chunk`` scenarios collated at a time, every window of a chunk
    at one offset built in one batched call."""
    parts: list[Windows] = []
    for c in range(0, len(scenarios), chunk):
        group = scenarios[c : c + chunk]
        batch = collate(group)
        polys = features.map_polygons(batch)
        first = torch.full((len(group),), HISTORY)
        last = batch.num_steps - 1 - INTERVAL_STEPS  # at least one future token
        k = 0
        while True:
            index = first + k * stride
            ok = (index <= last) & batch.ego_valid.gather(1, index.clamp(max=batch.ego_valid.shape[1] - 1)[:, None])[:, 0]
            if not (index <= last).any():
                break
            k += 1
            if not ok.any():
                continue
            inp, agents = build_inputs(batch, index, vocab, polys, ego_box=ego_box, max_agents=max_agents, future=FUTURE)
            rows = ok.nonzero().squeeze(1)
            fut = slice(HISTORY + INTERVAL_STEPS, None, INTERVAL_STEPS)
            parts.append(Windows(inp.take(rows), agents.position[rows][:, :, fut], agents.visible[rows][:, :, fut],
                                 agents.position[rows][:, :, HISTORY], agents.velocity[rows][:, :, HISTORY],
                                 [group[i].id for i in rows.tolist()]))
    inputs = cat([p.inputs for p in parts])
    N = inputs.num_agents

    def pad(x):
        return F.pad(x, [0, 0] * (x.dim() - 2) + [0, N - x.shape[1]]) if x.shape[1] < N else x

    return Windows(inputs, torch.cat([pad(p.target) for p in parts]), torch.cat([pad(p.target_valid) for p in parts]),
                   torch.cat([pad(p.now_position) for p in parts]), torch.cat([pad(p.now_velocity) for p in parts]),
                   [s for p in parts for s in p.scenario])


def cached_windows(path: Path, scenarios: list[Scenario], vocab: MotionVocabulary, **kwargs) -> Windows:
    """:func:`make_windows`, cached in ``path`` (rebuilt when the scenarios, the vocabulary or the options change)."""
    key = hashlib.sha1(json.dumps([sorted(s.id for s in scenarios), vocab.table.sum().item(), vocab.num_tokens,
                                   {k: str(v) for k, v in kwargs.items()}]).encode()).hexdigest()
    if path.exists():
        w, meta = Windows.load(path)
        if meta.get("key") == key:
            return w
    w = make_windows(scenarios, vocab, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    w.save(path, {"key": key})
    return w


# ---------------------------------------------------------------------------------------------------------------
# optimiser and schedule (the original's)


def optimizer_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """The original's parameter groups: weight decay on the weights of linear layers (and attention / recurrent
    ones), none on biases, norms and embeddings."""
    decay, no_decay = [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            (decay if name == "weight" and isinstance(module, (nn.Linear, nn.MultiheadAttention)) else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def warmup_cosine(warmup_epochs: int, total_epochs: int):
    """The original's per-epoch factor: ``(e + 1) / warmup`` for the warm-up epochs, then
    ``0.5 (1 + cos(pi (e - warmup + 1) / (T_max - warmup + 1)))``."""
    def f(epoch: int) -> float:
        if epoch < warmup_epochs:
            return (epoch + 1) / warmup_epochs
        return 0.5 * (1.0 + math.cos(math.pi * (epoch - warmup_epochs + 1) / (total_epochs - warmup_epochs + 1)))
    return f


# ---------------------------------------------------------------------------------------------------------------
# validation

EVAL_KEYS = ("val_loss", "val_token_acc", "ade", "fde", "cv_ade", "cv_fde", "cvh_ade", "cvh_fde",
             "ego_ade", "ego_fde", "ego_cv_ade", "ego_cv_fde", "ego_cvh_ade", "ego_cvh_fde")
"""What :func:`evaluate` returns, in order."""


@torch.no_grad()
def evaluate(model: PlanR1Network, windows: Windows, vocab: MotionVocabulary, batch_size: int = 64) -> dict[str, float]:
    """Held-out token accuracy and loss (teacher forcing) and open-loop ADE / FDE (m) of greedy rollouts from the
    4 history intervals, ego and all agents, beside constant velocity on the same windows, agents and intervals:
    ``cv_*`` from the recorded current position and velocity (the bar; a recorded velocity is the source's or a
    central difference, so it looks up to 0.1 s ahead), ``cvh_*`` from what the network sees (the
    token-reconstructed current pose and the displacement over the last 0.5 s of history)."""
    was = model.training
    model.eval()
    sums = dict.fromkeys(("loss", "correct", "tokens", "n", "nf", "ego_n", "ego_nf") + EVAL_KEYS[2:], 0.0)
    h = model.cfg.num_historical_intervals
    dt = torch.arange(1, model.cfg.num_future_intervals + 1, device=next(model.parameters()).device) * (INTERVAL_STEPS * 0.1)
    for i in range(0, len(windows), batch_size):
        w = windows.take(torch.arange(i, min(i + batch_size, len(windows))))
        dev = next(model.parameters()).device
        inp = w.inputs.to(dev)
        w = dataclasses.replace(w, target=w.target.to(dev), target_valid=w.target_valid.to(dev), now_position=w.now_position.to(dev),
                                now_velocity=w.now_velocity.to(dev))
        logits = model(inp)
        target, mask = next_token_targets(inp)
        if mask.any():
            sums["loss"] += float(F.cross_entropy(logits[mask], target[mask], label_smoothing=0.1, reduction="sum"))
            sums["correct"] += float((logits[mask].argmax(-1) == target[mask]).sum())
            sums["tokens"] += float(mask.sum())
        out = rollout(model, inp.intervals(0, h), vocab.table)
        cv = w.now_position[:, :, None] + w.now_velocity[:, :, None] * dt[None, None, :, None]
        # constant velocity from what the network sees: the last 0.5 s of the token-reconstructed history
        past = inp.pose_valid[:, :, h - 2, None]
        v_hist = torch.where(past, (inp.position[:, :, h - 1] - inp.position[:, :, h - 2]) / (INTERVAL_STEPS * 0.1), w.now_velocity)
        cvh = torch.where(past[..., None], inp.position[:, :, h - 1, None], w.now_position[:, :, None]) + v_hist[:, :, None] * dt[None, None, :, None]
        ok = w.target_valid & out.valid & inp.agent_valid[..., None]
        for prefix, rows in (("", slice(None)), ("ego_", slice(0, 1))):
            m = ok[:, rows]
            last = m[..., -1]
            for name, pred in (("", out.position), ("cv_", cv), ("cvh_", cvh)):
                e = torch.linalg.vector_norm(pred[:, rows] - w.target[:, rows], dim=-1)
                sums[prefix + name + "ade"] += float(e[m].sum())
                sums[prefix + name + "fde"] += float(e[..., -1][last].sum())
            sums[prefix + "n"] += float(m.sum())
            sums[prefix + "nf"] += float(last.sum())
    model.train(was)
    div = lambda a, b: sums[a] / sums[b] if sums[b] else math.nan  # noqa: E731
    out = {"val_loss": div("loss", "tokens"), "val_token_acc": div("correct", "tokens")}
    for k in EVAL_KEYS[2:]:
        out[k] = div(k, ("ego_" if k.startswith("ego_") else "") + ("n" if k.endswith("ade") else "nf"))
    return out


# ---------------------------------------------------------------------------------------------------------------
# the run


@dataclasses.dataclass
class ILConfig:
    """Stage-1 hyper-parameters (the original's where it has them: config/train/pred.yaml)."""

    epochs: int = 32
    batch_size: int = 8
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_epochs: int = 4
    label_smoothing: float = 0.1
    stride: int = 10
    val_fraction: float = 0.2
    seed: int = 1024
    eval_every: int = 1
    max_agents: int = features.MAX_AGENTS
    time_budget_s: float | None = None
    """Stop (after a checkpoint) once this much training time has passed in this call; the run resumes later."""
    init_from: str | None = None
    """A stage-1 ``model.pt`` (:func:`save_model`) of the same configuration to start from instead of the
    initialisation (a warm start: a new optimiser and schedule)."""


def train_planr1_il(scenarios: list[Scenario], vocab: MotionVocabulary, out_dir: str | Path, config: ILConfig = ILConfig(),
                    model_config: PlanR1Config = PlanR1Config(), progress: bool = True,
                    device: str | torch.device = "cpu", stop_after_epochs: int | None = None) -> tuple[PlanR1Network, dict[str, float]]:
    """Train ``pred`` of Plan-R1 by imitation on ``scenarios`` (the shipped scenes and their ego-reassigned
    scenarios); resumes ``out_dir`` when it holds ``latest.pt``; ``stop_after_epochs``: return after that many epochs
    of this call (the run resumes later).  Returns the network and its last validation."""
    if model_config.num_tokens != vocab.num_tokens:
        raise ValueError(f"the network has {model_config.num_tokens} tokens, the vocabulary {vocab.num_tokens}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(device)
    train_s, val_s = split_scenes(scenarios, config.val_fraction)
    opts = dict(stride=config.stride, max_agents=config.max_agents)
    t0 = time.perf_counter()
    train_w = cached_windows(out / "windows_train.pt", train_s, vocab, **opts)
    val_w = cached_windows(out / "windows_val.pt", val_s, vocab, **opts) if val_s else None
    prep_s = time.perf_counter() - t0
    meta = {"config": dataclasses.asdict(config), "model": dataclasses.asdict(model_config), "train_windows": len(train_w),
            "val_windows": len(val_w) if val_w else 0, "val_scenes": sorted({s.metadata.scene_id or s.id for s in val_s}),
            "windows_s": round(prep_s, 1)}
    (out / "train.json").write_text(json.dumps(meta, indent=2) + "\n")

    torch.manual_seed(config.seed)
    model = PlanR1Network(model_config)
    if config.init_from is not None:  # warm start: the weights of an earlier run's model.pt (not its optimiser)
        init, _, _ = load_model(config.init_from)
        if dataclasses.asdict(init.cfg) != dataclasses.asdict(model_config):
            raise ValueError(f"init_from {config.init_from}: another configuration ({init.cfg})")
        model.load_state_dict(init.state_dict())
    model = model.to(device)
    opt = torch.optim.AdamW(optimizer_groups(model, config.weight_decay), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(config.warmup_epochs, config.epochs))
    epoch, step, wall = 0, 0, 0.0
    ckpt_path = out / "latest.pt"
    log = CsvLog(out / "train.csv")
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        epoch, step, wall = ck["epoch"], ck["step"], ck["wall_s"]
        log.truncate_after(step)
        set_rng_state(ck["rng"], device)
    tb = _tensorboard(out, purge_step=step)
    vocab_dev = vocab.to(device)
    bar = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn  # noqa: PLC0415

        bar = Progress(TextColumn("Plan-R1 IL epoch {task.fields[epoch]}/{task.fields[epochs]}"), BarColumn(bar_width=16),
                       TextColumn("{task.completed}/{task.total} windows"), TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
        task = bar.add_task("il", total=len(train_w), epoch=epoch, epochs=config.epochs, info="")
        bar.start()
    last_eval: dict[str, float] = {}
    eval_epoch = -1  # the epoch ``last_eval`` is of
    started, done_here = time.perf_counter(), 0
    try:
        while epoch < config.epochs and (stop_after_epochs is None or done_here < stop_after_epochs):
            if config.time_budget_s is not None and time.perf_counter() - started >= config.time_budget_s:
                break
            done_here += 1
            model.train()
            perm = torch.randperm(len(train_w))
            t_epoch, n_done, loss_sum = time.perf_counter(), 0, 0.0
            if bar is not None:
                bar.update(task, completed=0, epoch=epoch + 1)
            for i in range(0, len(perm), config.batch_size):
                rows = perm[i : i + config.batch_size]
                inp = train_w.inputs.take(rows).to(device)
                loss = next_token_loss(model, inp, config.label_smoothing)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step += 1
                n_done += len(rows)
                loss_sum += float(loss.detach()) * len(rows)
                rate = n_done / max(time.perf_counter() - t_epoch, 1e-9)
                if tb is not None:
                    tb.add_scalar("train/loss", float(loss.detach()), step)
                if bar is not None:
                    bar.update(task, completed=n_done, info=f"{rate:.1f} windows/s  loss {float(loss.detach()):.3f}")
            wall += time.perf_counter() - t_epoch
            row = {"epoch": epoch + 1, "global_step": step, "lr": opt.param_groups[0]["lr"], "train_loss": loss_sum / max(n_done, 1),
                   "windows_per_s": n_done / max(time.perf_counter() - t_epoch, 1e-9), "wall_s": wall}
            sched.step()
            epoch += 1
            if val_w is not None and (epoch % config.eval_every == 0 or epoch == config.epochs):
                last_eval, eval_epoch = evaluate(model, val_w, vocab_dev), epoch
                row.update(last_eval)
            elif val_w is not None:  # every row has the columns (the CSV's header is its first row's)
                row.update(dict.fromkeys(EVAL_KEYS, math.nan))
            log.write(row)
            if tb is not None:
                for k, v in row.items():
                    if k not in ("epoch", "global_step"):
                        tb.add_scalar(f"il/{k}", v, step)
            if bar is not None:
                bar.update(task, info=" ".join(f"{k} {v:.3g}" for k, v in row.items() if k in ("train_loss", "val_token_acc", "ade", "cv_ade")))
            _save(ckpt_path, {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                              "epoch": epoch, "step": step, "wall_s": wall, "rng": rng_state(device)})
    finally:
        if bar is not None:
            bar.stop()
        if tb is not None:
            tb.close()
    if val_w is not None and eval_epoch != epoch and epoch > 0:  # stopped after the last evaluation: evaluate what was trained
        last_eval = evaluate(model, val_w, vocab_dev)
        (out / "eval.json").write_text(json.dumps({"epoch": epoch, **last_eval}, indent=2) + "\n")
    save_model(out / "model.pt", model, vocab, {"il": dataclasses.asdict(config), "epoch": epoch, "eval": last_eval,
                                               "val_scenes": meta["val_scenes"]})
    return model, last_eval


def save_model(path: Path, model: PlanR1Network, vocab: MotionVocabulary, info: dict) -> None:
    """The trained network (``pred``), its configuration and its vocabulary (the original's table layout) in one
    file; :func:`load_model` reads it."""
    torch.save({"config": dataclasses.asdict(model.cfg), "state_dict": model.state_dict(), "vocabulary": vocab.as_dict(), "info": info}, path)


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[PlanR1Network, MotionVocabulary, dict]:
    d = torch.load(path, map_location=device, weights_only=False)
    model = PlanR1Network(PlanR1Config(**d["config"])).to(device)
    model.load_state_dict(d["state_dict"])
    return model, MotionVocabulary.from_dict(d["vocabulary"]), d["info"]
