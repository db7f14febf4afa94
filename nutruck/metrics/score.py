"""Scenario score (nuPlan's weighted-average aggregator), the Non-Rollover Score and CLS-Safe.

``score = no_ego_at_fault_collisions * drivable_area_compliance * ego_is_making_progress *
driving_direction_compliance * (5 EPAR + 5 TTC + 4 speed_limit + 2 comfort) / 16``.

NRS from the 100 Hz LTR over the scenario's valid substeps (max and mean):

* ``max_ltr > s_max`` (a rollover): 0;
* ``max_ltr < s_safe``: 1;
* otherwise ``1 - x**2`` with ``x = clip((mean_ltr - s_safe) / (s_max - s_safe), 0, 1)``.

The middle branch is 1 while the mean LTR is at or below ``s_safe`` (a short peak above ``s_safe`` costs
nothing while the scenario's mean stays safe), so NRS is continuous where ``max_ltr`` crosses ``s_safe``
and non-increasing in both LTRs; it jumps to 0 above ``s_max`` by design (a rollover is a failure).
``cls_safe = score * nrs``.  A failed scenario scores 0 in score, NRS and CLS-Safe (nuPlan counts a failed
simulation as 0) and NaN in every per-metric column.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .config import MetricConfig

MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress", "driving_direction_compliance")
WEIGHTED = ("ego_progress_along_expert_route", "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable")


def scenario_score(metrics: dict[str, torch.Tensor], config: MetricConfig) -> torch.Tensor:
    """nuPlan ``_compute_scenario_score`` over ``(B,)`` metric tensors."""
    w = (config.weight_progress, config.weight_ttc, config.weight_speed_limit, config.weight_comfort)
    mult = torch.stack([metrics[m] for m in MULTIPLIERS], -1).prod(-1)
    total = sum(w)
    weighted = sum(wi * metrics[m] for wi, m in zip(w, WEIGHTED)) / total if total > 0 else torch.zeros_like(mult)
    return mult * weighted


def ltr_stats(ltr: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(max, mean)`` of ``|LTR|`` over valid substeps, ``(B,)`` each (0 without any valid substep)."""
    a = ltr.abs() * valid
    n = valid.sum(-1).clamp_min(1)
    return a.amax(-1) if a.shape[-1] else torch.zeros(a.shape[0], dtype=a.dtype, device=a.device), a.sum(-1) / n


def non_rollover_score(max_ltr: torch.Tensor, mean_ltr: torch.Tensor, config: MetricConfig) -> torch.Tensor:
    """The NRS formula of the module docstring, ``(B,)``."""
    if not 0 <= config.s_safe < config.s_max:
        raise ValueError(f"NRS needs 0 <= s_safe < s_max, got s_safe={config.s_safe}, s_max={config.s_max}")
    x = ((mean_ltr - config.s_safe) / (config.s_max - config.s_safe)).clamp(0.0, 1.0)
    mid = 1.0 - x**2
    return torch.where(max_ltr > config.s_max, torch.zeros_like(mid), torch.where(max_ltr < config.s_safe, torch.ones_like(mid), mid))


def _column(rows, name: str) -> np.ndarray:
    if isinstance(rows, dict):
        v = rows[name]
        return v.detach().cpu().numpy().astype(float) if isinstance(v, torch.Tensor) else np.asarray(v, dtype=float)
    if hasattr(rows, "columns"):  # a pandas DataFrame
        return rows[name].to_numpy(dtype=float)
    return np.asarray([float(r[name]) if r.get(name) is not None else math.nan for r in rows], dtype=float)


def summarize(rows) -> dict[str, float]:
    """CLS, CLS-Safe, NRS and EPAR (x100 means over all scenarios) of per-scenario results.

    ``rows``: the dict returned by :func:`nutruck.metrics.compute_metrics` (or several concatenated), a
    list of per-scenario dicts, or a DataFrame, with columns ``score``, ``cls_safe``, ``nrs``,
    ``ego_progress_along_expert_route`` and optionally ``failed``.  A failed scenario (``failed`` true, or a
    missing / NaN value) counts 0 in every mean.
    """
    score = _column(rows, "score")
    n = len(score)
    try:
        failed = _column(rows, "failed") > 0
    except (KeyError, TypeError):
        failed = np.zeros(n, bool)

    def mean(name):
        v = _column(rows, name)
        v = np.where(failed | ~np.isfinite(v), 0.0, v)
        return float(100.0 * v.mean()) if n else math.nan

    return {
        "CLS": mean("score"),
        "CLS-Safe": mean("cls_safe"),
        "NRS": mean("nrs"),
        "EPAR": mean("ego_progress_along_expert_route"),
        "scenarios": n,
        "failed": int(failed.sum()),
    }
