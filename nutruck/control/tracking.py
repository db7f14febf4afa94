"""Shared pieces of the tracking controllers: planned reference points, lookahead points, planned speeds,
and reference DET states for model-based trackers.

``plan`` is always ``(B, H, 3)`` box-centre poses at ``t + 0.1 (j + 1)`` (see
:class:`nutruck.sim.interfaces.TrajectoryPlanner`).
"""

from __future__ import annotations

import torch

from ..sim.placement import det_state_from_pose, unit

DT = 0.1


def reference_points(plan: torch.Tensor, offset: float) -> torch.Tensor:
    """``(B, H, 2)`` points ``offset`` metres ahead of the planned box centres along their headings."""
    return plan[..., :2] + offset * unit(plan[..., 2])


def planned_speed(ref: torch.Tensor) -> torch.Tensor:
    """``(B, H)`` speed of the planned reference points ``(B, H, 2)``: ``|p_{j+1} - p_j| / 0.1`` (the last
    one repeated); independent of where the vehicle is now."""
    v = torch.linalg.norm(ref[:, 1:] - ref[:, :-1], dim=-1) / DT
    return torch.cat([v, v[:, -1:]], dim=1)


def lookahead_point(ref: torch.Tensor, point: torch.Tensor, heading: torch.Tensor, distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The first planned reference point at least ``distance`` ``(B,)`` from ``point`` ``(B, 2)`` and ahead
    of it (positive along ``heading``), else the farthest one.  Returns the point in the vehicle frame
    ``(B, 2)`` and its distance ``(B,)``."""
    d = ref - point[:, None]
    c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    dist = torch.hypot(lx, ly)
    far = (dist >= distance[:, None]) & (lx > 0)
    H = ref.shape[1]
    idx = torch.arange(H, device=ref.device).expand_as(dist)
    first = torch.where(far, idx, torch.full_like(idx, H)).amin(dim=1)
    farthest = dist.argmax(dim=1)
    j = torch.where(first < H, first, farthest)[:, None]
    return torch.cat([lx.gather(1, j), ly.gather(1, j)], dim=1), dist.gather(1, j)[:, 0]


def reference_det_states(plan: torch.Tensor, cog_to_center: float) -> torch.Tensor:
    """``(B, H, 6)`` DET reference states [vx, vy, wz, px, py, psi] at the CoG along a plan, with
    velocities and yaw rates from central differences of the poses (for model-based trackers such as
    iLQR, which track ``N`` of them)."""
    xy, psi = plan[..., :2], plan[..., 2]
    vel = torch.gradient(xy, spacing=DT, dim=1)[0] if plan.shape[1] > 1 else torch.zeros_like(xy)
    psi_u = psi  # planners return continuous headings; differences are wrapped below
    dpsi = torch.remainder(torch.diff(psi_u, dim=1) + torch.pi, 2 * torch.pi) - torch.pi
    wz = torch.cat([dpsi[:, :1], 0.5 * (dpsi[:, 1:] + dpsi[:, :-1]), dpsi[:, -1:]], dim=1) / DT if plan.shape[1] > 1 else torch.zeros_like(psi)
    return det_state_from_pose(xy, psi, vel, wz, cog_to_center)
