"""Log replay: the recorded objects cut to the simulated window (with the history before it), batched.

The simulated window of scenario b starts at log index ``batch.sim_start[b]``; the engine keeps every
time-indexed record as ``(..., K + N + 1)`` buffers, where the first ``K`` samples are the history before
the window (for the observation) and the next ``N + 1`` the window itself.  :func:`window_index` gives the
log index of each buffer sample; :func:`replay_agents` cuts the tracks to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..scenario.batch import ScenarioBatch

_FIELDS = ("xy", "heading", "vel", "size", "valid")


@dataclass
class AgentTracks:
    """The objects of a run over its buffer samples ``J = history + N + 1`` (the ``history`` samples before
    the window, then the window's N + 1), every track slot of the batch: what the observation shows and the
    history records.  Log replay fills them once; reactive agents (:class:`nutruck.agents.idm.IDMAgents`)
    own them and write each next sample.  Samples outside the log, and padding slots, are invalid and zero.
    """

    xy: torch.Tensor
    """``(B, A, J, 2)``."""
    heading: torch.Tensor
    """``(B, A, J)``."""
    vel: torch.Tensor
    """``(B, A, J, 2)`` map frame."""
    size: torch.Tensor
    """``(B, A, J, 3)`` length, width, height."""
    valid: torch.Tensor
    """``(B, A, J)`` bool."""
    type: torch.Tensor
    """``(B, A)`` long :class:`~nutruck.scenario.schema.ObjectType`, -1 for padding."""
    history: int
    """K: the buffer index of the window's first sample."""


def window_index(batch: ScenarioBatch, num_samples: int, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, history + num_samples)`` log indices ``sim_start - history + j`` clamped into the log, and a
    bool mask of the indices that really lie inside the scenario's own log."""
    j = torch.arange(history + num_samples, device=batch.sim_start.device)
    t = batch.sim_start[:, None] - history + j[None, :]
    inside = (t >= 0) & (t < batch.num_steps[:, None])
    T = batch.ego_xy.shape[1]
    return t.clamp(0, T - 1), inside


def track_counts(agent_type: torch.Tensor) -> list[int]:
    """Per scenario, the track slots up to its last real track (type not -1); the slots after it are the
    batch's padding, zero and invalid throughout (:mod:`nutruck.scenario.batch`)."""
    A = agent_type.shape[1]
    slot = torch.arange(1, A + 1, device=agent_type.device)
    return torch.where(agent_type != -1, slot, torch.zeros_like(slot)).amax(1).tolist() if A else [0] * agent_type.shape[0]


def lazy_zeros(shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """Zeros of ``like``'s dtype and device.  On the CPU from calloc'd memory (numpy's zeros), whose pages
    the kernel maps on first touch: most of a replay buffer is padding that stays zero, and
    ``torch.zeros`` would write every page of it (the engine's other large records are written once, step
    by step, and need no zero pass either)."""
    if like.device.type == "cpu":
        try:
            import numpy as np

            return torch.from_numpy(np.zeros(shape, dtype=torch.empty(0, dtype=like.dtype).numpy().dtype))
        except (TypeError, RuntimeError, ImportError):  # a dtype numpy lacks (bfloat16): torch's own zeros
            pass
    return torch.zeros(shape, dtype=like.dtype, device=like.device)


def replay_agents(batch: ScenarioBatch, num_samples: int, history: int, copy: bool = False) -> AgentTracks:
    """Every track replayed from the log over ``K' = history + num_samples`` samples (:class:`AgentTracks`).
    Samples outside the log are invalid and zero.

    When every scenario starts at the same index with enough log on both sides, the values are views into
    the batch (no copy; ``valid`` is always a fresh tensor); ``copy=True`` forces copies (for callers that
    edit them in place).  Otherwise they are fresh buffers, into which only each scenario's real tracks
    are copied (:func:`track_counts`): the padding slots after them are zero and invalid in the batch too."""
    K2 = history + num_samples
    start = batch.sim_start
    T = batch.agent_valid.shape[2]
    s0 = int(start[0].item()) if start.numel() else history
    if bool((start == s0).all()) and s0 >= history and s0 - history + K2 <= T:
        w = slice(s0 - history, s0 - history + K2)
        out = {"xy": batch.agent_xy[:, :, w], "heading": batch.agent_heading[:, :, w], "vel": batch.agent_vel[:, :, w],
               "size": batch.agent_size[:, :, w]}
        if copy:
            out = {k: v.clone() for k, v in out.items()}
        out["valid"] = batch.agent_valid[:, :, w].clone()  # padding past a scenario's own end is already invalid
        return AgentTracks(**out, type=batch.agent_type, history=history)
    # zero buffers, then per scenario one slice copy of its real tracks over the part of the window that
    # lies inside the log (the rest, and the padding slots, stay zero)
    B, A = batch.agent_valid.shape[:2]
    src = {k: getattr(batch, f"agent_{k}") for k in _FIELDS}
    out = {k: lazy_zeros((B, A, K2, *v.shape[3:]), v) for k, v in src.items()}
    for b, (s, n) in enumerate(zip(start.tolist(), track_counts(batch.agent_type))):
        lo = s - history
        src_lo, src_hi = max(lo, 0), min(lo + K2, T)
        if n == 0 or src_hi <= src_lo:
            continue
        for k in _FIELDS:
            out[k][b, :n, src_lo - lo : src_hi - lo] = src[k][b, :n, src_lo:src_hi]
    return AgentTracks(**out, type=batch.agent_type, history=history)
