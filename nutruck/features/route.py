"""The recorded path over the simulated window: the reference of CaRL's route-completion reward and the route
polyline of the vectorised observation.

CaRL measures route completion as the normalised projection of the ego's centre onto the logged ego's centre
path (``calculate_route_completion_human``).  Here the path is the recorded ego placed with the simulated ego's
footprint (``Observation.expert_xy``) over the window ``sim_start .. sim_start + sim_steps``.
"""

from __future__ import annotations

import torch

from ..geometry import project_on_paths


def window_path(expert_xy: torch.Tensor, expert_valid: torch.Tensor, start: torch.Tensor, steps: torch.Tensor,
                length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, length, 2)`` the recorded path from log index ``start`` over ``steps + 1`` samples (padded to
    ``length``) and its ``(B, length)`` validity (valid samples of the window only)."""
    T = expert_xy.shape[1]
    j = torch.arange(length, device=expert_xy.device)
    t = start[:, None] + j[None]
    inside = (j[None] <= steps[:, None]) & (t < T)
    t = t.clamp_max(T - 1)
    valid = expert_valid.gather(1, t) & inside
    xy = expert_xy.gather(1, t[..., None].expand(-1, -1, 2))
    return xy, valid


def compact_path(xy: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The valid samples moved to the front (a gap in the record joins its ends) and the last one repeated over the
    padding after them (pieces of no length, which the projections skip), their validity and their cumulative arc
    length ``(B, P)``."""
    order = torch.sort((~valid).to(torch.int8), dim=1, stable=True).indices
    pts = xy.gather(1, order[..., None].expand(-1, -1, 2))
    ok = valid.gather(1, order)
    last = pts.gather(1, (ok.sum(1) - 1).clamp_min(0)[:, None, None].expand(-1, 1, 2))
    pts = torch.where(ok[..., None], pts, last)
    seg = torch.linalg.norm(pts[:, 1:] - pts[:, :-1], dim=-1)
    cum = torch.cat([torch.zeros_like(seg[:, :1]), seg.cumsum(1)], 1)
    return pts, ok, cum


def project(points: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """Arc length ``(B,)`` of the nearest point of the compact ``path`` ``(B, P, 2)`` to ``points`` ``(B, 2)``
    (:func:`nutruck.geometry.project_on_paths`; 0 for a path of no length)."""
    arc, lat, _ = project_on_paths(points[:, None, None], path[:, None])
    return torch.where(torch.isfinite(lat), arc, torch.zeros_like(arc))[:, 0, 0]


def points_at(path: torch.Tensor, ok: torch.Tensor, cum: torch.Tensor, arc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``(B, M, 2)`` of the compact ``path`` at arc lengths ``arc`` ``(B, M)`` (linear between samples),
    and whether each lies on the path (``0 <= arc <= length``)."""
    total = cum.gather(1, (ok.sum(1, keepdim=True) - 1).clamp_min(0))
    i = torch.searchsorted(cum.contiguous(), arc.contiguous(), right=True).clamp(1, max(path.shape[1] - 1, 1)) - 1
    c0 = cum.gather(1, i)
    c1 = cum.gather(1, (i + 1).clamp_max(path.shape[1] - 1))
    w = ((arc - c0) / (c1 - c0).clamp_min(1e-9)).clamp(0, 1)[..., None]
    p0 = path.gather(1, i[..., None].expand(-1, -1, 2))
    p1 = path.gather(1, (i + 1).clamp_max(path.shape[1] - 1)[..., None].expand(-1, -1, 2))
    on = (arc >= 0) & (arc <= total) & (ok.sum(1, keepdim=True) > 1)
    return p0 + w * (p1 - p0), on
