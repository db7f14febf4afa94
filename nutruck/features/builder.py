"""One observation for the training environment and for a learned planner at evaluation: the same code builds
both, so that a policy sees in ``nutruck benchmark`` exactly what it saw in training.

``ObservationBuilder(kind, action_dim, static_load)``: ``kind`` ``vector`` or ``raster``; ``prepare(pool)`` once
per pool of scenarios (the raster's static layers); ``paths(...)`` the recorded path of each slot's window;
``__call__(obs, ...)`` the dict of ``(B, ...)`` tensors (``measurements``, ``vector`` or ``raster``, ``value``).
"""

from __future__ import annotations

import torch

from ..datatypes.interfaces import Observation
from . import vector as vector_features
from .lanes import CurrentLane, current_lane
from .route import compact_path, window_path

OBS_KINDS = ("vector", "raster")


class ObservationBuilder:
    def __init__(self, kind: str, action_dim: int, static_load: float):
        if kind not in OBS_KINDS:
            raise ValueError(f"unknown observation {kind!r}; expected one of {', '.join(OBS_KINDS)}")
        self.kind, self.action_dim, self.static_load = kind, action_dim, static_load
        self.renderer = self.maps = None
        self.shapes = {"measurements": (action_dim + vector_features.MEASUREMENT_DIM,), "value": (4,)}
        self.dtypes = {"measurements": torch.float32, "value": torch.float32}
        if kind == "vector":
            self.shapes["vector"] = (vector_features.VECTOR_DIM,)
            self.dtypes["vector"] = torch.float32
        else:
            from .raster import CHANNELS, RASTER_SIZE, BEVRenderer  # noqa: PLC0415  (only the raster needs it)

            self.renderer = BEVRenderer()
            self.shapes["raster"] = (len(CHANNELS), RASTER_SIZE, RASTER_SIZE)
            self.dtypes["raster"] = torch.uint8

    def prepare(self, pool) -> None:
        """Pre-render the static raster layers of the scenarios of ``pool`` (a ScenarioBatch; nothing for ``vector``)."""
        if self.renderer is not None:
            self.maps = self.renderer.prepare(pool)

    @staticmethod
    def paths(expert_xy: torch.Tensor, expert_valid: torch.Tensor, start: torch.Tensor, steps: torch.Tensor, length: int):
        """The compact recorded path of each window (:func:`~.route.compact_path` of :func:`~.route.window_path`)."""
        return compact_path(*window_path(expert_xy, expert_valid, start, steps, length))

    def __call__(self, obs: Observation, last_action: torch.Tensor, prev_steer: torch.Tensor, value: torch.Tensor, path,
                 lane: CurrentLane | None = None, rows: torch.Tensor | None = None, arc: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The observation dict.  ``last_action`` ``(B, k)`` in ``[-1, 1]``; ``prev_steer`` ``(B,)`` rad; ``value``
        ``(B, 4)`` the critic's inputs; ``path`` from :meth:`paths`; ``lane`` the ego's current lane (computed when
        None); ``rows`` ``(B,)`` each row's scenario in the prepared pool (the raster); ``arc`` ``(B,)`` the ego's
        projection on ``path`` (:func:`~.route.project`; computed when None)."""
        out = {"measurements": vector_features.measurements(obs, last_action, self.static_load, prev_steer), "value": value.float()}
        if self.kind == "vector":
            lane = lane if lane is not None else current_lane(obs.batch, obs.ego_xy, obs.ego_heading)
            out["vector"] = vector_features.vector(obs, lane, path, arc)
        else:
            if self.maps is None:
                raise RuntimeError("ObservationBuilder.prepare(pool) must run before a raster observation")
            out["raster"] = self.renderer.render(obs, self.maps, rows=rows)
        return out
