"""Log replay: the recorded objects cut to the simulated window (with the history before it), batched.

The simulated window of scenario b starts at log index ``batch.sim_start[b]``; the engine keeps every
time-indexed record as ``(..., K + N + 1)`` buffers, where the first ``K`` samples are the history before
the window (for the observation) and the next ``N + 1`` the window itself.  :func:`window_index` gives the
log index of each buffer sample; :func:`replay_agents` cuts the tracks to it.
"""

from __future__ import annotations

import torch

from ..scenario.batch import ScenarioBatch


def window_index(batch: ScenarioBatch, num_samples: int, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, history + num_samples)`` log indices ``sim_start - history + j`` clamped into the log, and a
    bool mask of the indices that really lie inside the scenario's own log."""
    j = torch.arange(history + num_samples, device=batch.sim_start.device)
    t = batch.sim_start[:, None] - history + j[None, :]
    inside = (t >= 0) & (t < batch.num_steps[:, None])
    T = batch.ego_xy.shape[1]
    return t.clamp(0, T - 1), inside


def replay_agents(batch: ScenarioBatch, num_samples: int, history: int, copy: bool = False) -> dict[str, torch.Tensor]:
    """Every track replayed from the log over ``history + num_samples`` samples: ``xy (B, A, K', 2)``,
    ``heading (B, A, K')``, ``vel (B, A, K', 2)``, ``size (B, A, K', 3)``, ``valid (B, A, K')`` bool, with
    ``K' = history + num_samples``.  Samples outside the log are invalid and zero.

    When every scenario starts at the same index with enough log on both sides, the values are views into
    the batch (no copy; ``valid`` is always a fresh tensor); ``copy=True`` forces copies (for callers that
    edit them in place)."""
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
        return out
    # scenarios grouped by their start index: one slice copy per group (few groups: one per source)
    B, A = batch.agent_valid.shape[:2]
    names = ("xy", "heading", "vel", "size", "valid")
    out = {k: getattr(batch, f"agent_{k}").new_empty(B, A, K2, *getattr(batch, f"agent_{k}").shape[3:]) for k in names}
    starts = start.tolist()
    for s in sorted(set(starts)):
        rows = torch.tensor([b for b, x in enumerate(starts) if x == s], device=start.device)
        lo = s - history
        src_lo, src_hi = max(lo, 0), max(min(lo + K2, T), max(lo, 0))
        d0, d1 = src_lo - lo, src_hi - lo  # covered part of the window; the rest lies outside the log
        for k in names:
            src = getattr(batch, f"agent_{k}")
            out[k][rows, :, d0:d1] = src[rows, :, src_lo:src_hi]
            if d0 > 0:
                out[k][rows, :, :d0] = 0
            if d1 < K2:
                out[k][rows, :, d1:] = 0
    return out
