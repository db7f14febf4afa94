"""nuTruck metrics: nuPlan's closed-loop metrics (batched over scenarios), the Non-Rollover Score and CLS-Safe.

``compute_metrics(history, batch, config)`` (:mod:`.compute`) returns one ``(B,)`` tensor per metric, named
as in nuPlan's parquet files, plus the comfort sub-checks, ``max_ltr``, ``mean_ltr``, ``rollover``, ``nrs``,
``score`` and ``cls_safe``; ``summarize`` turns per-scenario results into the paper's table row.  Every rule
lives in one module next to its thresholds (collected in :class:`MetricConfig`); ``docs/metrics.md`` lists
them.  The metrics read only the data types (:class:`~nutruck.datatypes.history.SimHistory`, the scenario
batch), never the engine.
"""

from .comfort import CHECKS as COMFORT_CHECKS
from .compute import ZERO_WHEN_FAILED, compute_metrics
from .config import MetricConfig
from .score import summarize

METRICS = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance", "ego_is_making_progress",
    "ego_progress_along_expert_route", "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable",
)
"""The eight scored nuPlan metrics."""

__all__ = ["COMFORT_CHECKS", "METRICS", "MetricConfig", "ZERO_WHEN_FAILED", "compute_metrics", "summarize"]
