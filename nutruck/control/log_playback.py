"""Log playback: the ego is set exactly onto the recorded ego (placed with the simulated footprint).

nuPlan's ``LogPlaybackController``; used for parity checks with the nuplan-devkit (the car's history then
equals the expert) and by :func:`nutruck.sim.engine.expert_history` for the DET feasibility filter.  The
engine recognises it by ``plays_back_log`` and integrates no dynamics; :meth:`control` only supplies a
placeholder (the engine records the control estimated from the log instead).
"""

from __future__ import annotations

import torch

from ..datatypes.interfaces import Controller, Observation


class LogPlaybackController(Controller):
    vehicle = None  # either
    plays_back_log = True

    def control(self, obs: Observation, plan: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(obs.control_prev)
