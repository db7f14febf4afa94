"""What a closed-loop run leaves behind: the record the metrics and the renderer read.

Shapes: B scenarios, N planner steps (the longest window in the batch, at most 150), so N + 1 samples
per scenario including the start; A agents; H planned poses; S = N * substeps vehicle substeps (100 Hz).
Positions are local to ``origin`` exactly as in :class:`nutruck.scenario.batch.ScenarioBatch`.
Samples past a scenario's own window are padding, masked by ``sample_valid``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch


@dataclass
class SimHistory:
    ids: list[str]
    origin: np.ndarray
    """``(B, 2)`` float64."""
    dt: float
    """Planner step, seconds (0.1)."""
    substeps: int
    """Vehicle substeps per planner step (10 for 100 Hz)."""
    vehicle: str
    """``det`` (the truck) or ``car`` (the kinematic-bicycle reference)."""
    sample_valid: torch.Tensor
    """``(B, N + 1)`` bool: the sample lies inside the scenario's window."""
    # ego, (B, N + 1): box centre pose, map-frame velocity, vehicle-frame acceleration of the box centre
    ego_xy: torch.Tensor
    ego_heading: torch.Tensor
    ego_vel: torch.Tensor
    """``(B, N + 1, 2)`` map frame."""
    ego_accel: torch.Tensor
    """``(B, N + 1, 2)`` longitudinal, lateral acceleration in the vehicle frame (physically computed)."""
    ego_yaw_rate: torch.Tensor
    ego_size: torch.Tensor
    """``(B, 3)`` length, width, height of the simulated ego."""
    rear_axle_to_center: torch.Tensor
    """``(B,)`` distance from the rear axle (or reference axle) forward to the box centre."""
    vehicle_state: torch.Tensor
    """``(B, N + 1, D)`` the model's own state (DET: vx, vy, wz, px, py, psi at the CoG)."""
    control: torch.Tensor
    """``(B, N, C)`` the control applied after each planner step (DET: 12, car: 2)."""
    plan: torch.Tensor
    """``(B, N, H, 3)`` planned poses (x, y, heading of the box centre) at 0.1 s; zeros for action planners."""
    # agents as simulated (replayed or IDM-driven), (B, A, N + 1)
    agent_xy: torch.Tensor
    agent_heading: torch.Tensor
    agent_vel: torch.Tensor
    agent_size: torch.Tensor
    """``(B, A, N + 1, 3)``."""
    agent_type: torch.Tensor
    """``(B, A)`` long ObjectType, -1 padding."""
    agent_valid: torch.Tensor
    # vehicle substeps, (B, S): every 100 Hz value, so that no peak between planner steps is missed
    ltr: torch.Tensor
    wheel_load: torch.Tensor
    """``(B, S, 6)`` vertical loads, N (DET only; zeros for the car)."""
    substep_valid: torch.Tensor
    """``(B, S)`` bool."""
    failed: torch.Tensor = None  # type: ignore[assignment]
    """``(B,)`` bool: the scenario stopped with an error (NaN from the planner, an exception)."""
    failure: list[str] = field(default_factory=list)
    """Per scenario, the reason it failed ('' when it did not)."""

    @property
    def batch_size(self) -> int:
        return len(self.ids)

    def to(self, device) -> "SimHistory":
        kw = {f.name: (getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name)) for f in fields(self)}
        return SimHistory(**kw)

    def select(self, index: list[int]) -> "SimHistory":
        """The scenarios at ``index`` (for splitting results by scenario)."""
        idx = torch.as_tensor(index, dtype=torch.long)
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                kw[f.name] = v[idx.to(v.device)]
            elif isinstance(v, np.ndarray):
                kw[f.name] = v[np.asarray(index)]
            elif isinstance(v, list):
                kw[f.name] = [v[i] for i in index]
            else:
                kw[f.name] = v
        return SimHistory(**kw)
