"""Plan-R1's autoregressive rollout: 16 motion tokens of 0.5 s from the 4 intervals of history, with a
key/value cache, the original's sampling, and the transition that turns a token into the next pose.

The original recomputes every earlier interval through all layers at every step (keeping each interval's
per-layer embeddings from the step that first computed it, so its result equals the training forward on the
whole sequence); :func:`rollout` computes only the new interval's tokens against cached per-layer keys and
values, which gives the same logits (``use_cache=False`` recomputes, for comparison).

A vocabulary is the original's ``tokens_1024.pt`` layout: ``{"Vehicle", "Pedestrian", "Bicycle"} -> (V, 3)``
float tensors of (dx, dy, dpsi) per 0.5 s in the previous pose's frame (m, m, rad).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping

import torch

from .inputs import AGENT_TYPES, PlanR1Inputs
from .model import PlanR1Network
from .tokens import transition


def vocabulary_table(vocabulary: Mapping[str, torch.Tensor] | torch.Tensor, device=None) -> torch.Tensor:
    """A vocabulary as one ``(3, V, 3)`` float32 table indexed by agent type (0 vehicle, 1 pedestrian,
    2 bicycle); accepts the original's dict or an already stacked table."""
    if isinstance(vocabulary, torch.Tensor):
        table = vocabulary
    else:
        table = torch.stack([torch.as_tensor(vocabulary[name]) for name in AGENT_TYPES])
    if table.dim() != 3 or table.shape[0] != 3 or table.shape[2] != 3:
        raise ValueError(f"vocabulary: expected (3, V, 3) or a dict of (V, 3), got {tuple(table.shape)}")
    return table.to(device=device, dtype=torch.float32)


def sample_top_k_top_p(logits: torch.Tensor, top_k: int = 0, top_p: float = 0.0,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """One token per row of ``logits`` ``(..., V)`` as the original's ``sample_with_top_k_top_p``: keep the
    ``top_k`` largest logits (ties kept) and the smallest set of probability mass ``top_p``, then sample.
    ``top_k == 1`` is the argmax (what the original's sampler returns there, without drawing); a ``top_k`` over the
    vocabulary's size keeps every token."""
    top_k = min(top_k, logits.shape[-1])
    if top_k == 1 and top_p <= 0.0:
        return logits.argmax(dim=-1)
    shape, v = logits.shape[:-1], logits.shape[-1]
    logits = logits.reshape(-1, v).clone()
    if top_k > 0:
        kth = logits.topk(top_k, dim=-1, largest=True, sorted=False).values.min(dim=-1, keepdim=True).values
        logits = logits.masked_fill(logits < kth, -torch.inf)
    if top_p > 0:
        sorted_logits, sorted_idx = logits.sort(dim=-1, descending=False)
        remove = sorted_logits.softmax(dim=-1).cumsum(dim=-1) <= (1 - top_p)
        remove[..., -1:] = False
        logits = logits.masked_fill(remove.scatter(-1, sorted_idx, remove), -torch.inf)
    out = torch.multinomial(logits.softmax(dim=-1), num_samples=1, replacement=True, generator=generator)
    return out.view(shape)


@dataclass
class Rollout:
    """A decoded rollout: per agent and future interval ``(B, N, F)`` the tokens, the poses at the end of each
    interval (``position`` ``(B, N, F, 2)`` m and ``heading`` rad, scene frame) and their validity; ``logits``
    ``(B, N, F, V)`` of the network that chose each token when asked for."""

    token: torch.Tensor
    position: torch.Tensor
    heading: torch.Tensor
    valid: torch.Tensor
    logits: torch.Tensor | None = None


def rollout(pred: PlanR1Network, inputs: PlanR1Inputs, vocabulary, num_steps: int | None = None,
            plan: PlanR1Network | None = None, pred_top_k: int = 1, plan_top_k: int = 1,
            generator: torch.Generator | None = None, use_cache: bool = True,
            return_logits: bool = False) -> Rollout:
    """Roll every agent forward ``num_steps`` tokens (default the config's 16) from the history ``inputs``
    (its ``T`` intervals, the last ending now), as the original's ``pred_inference`` (``plan`` None: every
    agent samples from ``pred``) or ``plan_inference`` (the ego, row 0, samples from ``plan`` with
    ``plan_top_k``, the others from ``pred``).  Valid agents stay valid, invalid ones invalid.

    Gradients flow where the caller enables them (the RL stage needs the ego's log-probabilities)."""
    cfg = pred.cfg
    steps = cfg.num_future_intervals if num_steps is None else num_steps
    table = vocabulary_table(vocabulary, inputs.device)
    nets = [pred] if plan is None else [pred, plan]
    ego = torch.zeros_like(inputs.agent_valid)
    ego[:, 0] = True

    def choose(all_logits: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        token = sample_top_k_top_p(all_logits[0], pred_top_k, generator=generator)
        logits = all_logits[0]
        if plan is not None:
            ego_token = sample_top_k_top_p(all_logits[1][:, 0], plan_top_k, generator=generator)
            token = torch.where(ego, ego_token.unsqueeze(1), token)
            logits = torch.where(ego.unsqueeze(-1), all_logits[1], logits)
        return token, logits

    pos, head = inputs.position[:, :, -1], inputs.heading[:, :, -1]
    valid = inputs.pose_valid[:, :, -1]
    tokens, positions, headings, logits_out = [], [], [], []
    rows = [slice(None), slice(0, 1)]  # ``plan`` chooses the ego's token only: its head on row 0
    if use_cache:
        states, logits = [], []
        for net, r in zip(nets, rows):
            feat, state = net.backbone(inputs, net.map_encoder(inputs), cache=True)
            states.append(state)
            logits.append(net.decoder_head(feat[:, r, -1]))
        for step in range(steps):
            token, chosen = choose(logits)
            pos, head = transition(pos, head, token, inputs.agent_type, table)
            tokens.append(token), positions.append(pos), headings.append(head)
            if return_logits:
                logits_out.append(chosen)
            if step + 1 < steps:
                logits = [net.decoder_head(net.backbone.step(state, inputs, token, pos, head, valid)[:, r])
                          for net, state, r in zip(nets, states, rows)]
    else:
        g_embs = [net.map_encoder(inputs) for net in nets]
        seq = inputs
        for step in range(steps):
            logits = [net.decoder_head(net.backbone(seq, g)[:, r, -1]) for net, g, r in zip(nets, g_embs, rows)]
            token, chosen = choose(logits)
            pos, head = transition(pos, head, token, inputs.agent_type, table)
            tokens.append(token), positions.append(pos), headings.append(head)
            if return_logits:
                logits_out.append(chosen)
            seq = append_interval(seq, token, pos, head, valid)
    valid_out = valid.unsqueeze(-1).expand(-1, -1, steps)
    return Rollout(torch.stack(tokens, 2), torch.stack(positions, 2), torch.stack(headings, 2), valid_out,
                   torch.stack(logits_out, 2) if return_logits else None)


def append_interval(inputs: PlanR1Inputs, token: torch.Tensor, position: torch.Tensor, heading: torch.Tensor,
                    valid: torch.Tensor) -> PlanR1Inputs:
    """``inputs`` with one more interval: tokens ``(B, N)``, poses ``(B, N, 2)``, ``(B, N)``, validity
    ``(B, N)`` (token and pose validity alike, as the original's ``transition``)."""
    return replace(inputs,
                   token=torch.cat([inputs.token, token.unsqueeze(2)], 2),
                   token_valid=torch.cat([inputs.token_valid, inputs.token_valid[:, :, -1:]], 2),
                   position=torch.cat([inputs.position, position.unsqueeze(2)], 2),
                   heading=torch.cat([inputs.heading, heading.unsqueeze(2)], 2),
                   pose_valid=torch.cat([inputs.pose_valid, valid.unsqueeze(2)], 2))
