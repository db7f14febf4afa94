"""Shared pieces of the geometric tracking controllers: planned reference points, lookahead points, planned speeds.

``plan`` is always ``(B, H, 3)`` box-centre poses at ``t + 0.1 (j + 1)`` (see
:class:`nutruck.datatypes.interfaces.TrajectoryPlanner`).
"""

from __future__ import annotations

import torch

from ..scenario.schema import DT


def _pair(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``torch.stack([x, y], -1)``, written component by component: on the CPU a stack (or any broadcast
    op) onto a trailing dimension of 2 runs a 2-element inner loop, several times slower."""
    if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad):
        return torch.stack([x, y], -1)
    out = x.new_empty(*x.shape, 2)
    out[..., 0] = x
    out[..., 1] = y
    return out


def plan_heading_unit(plan: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos``, ``sin`` ``(B, H)`` of the planned headings."""
    h = plan[..., 2].contiguous()
    return torch.cos(h), torch.sin(h)


def reference_xy(plan: torch.Tensor, offset: float, heading_unit: tuple[torch.Tensor, torch.Tensor] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """x and y ``(B, H)`` of the points ``offset`` metres ahead of the planned box centres along their
    headings (``heading_unit``: :func:`plan_heading_unit` where the caller has it already)."""
    c, s = plan_heading_unit(plan) if heading_unit is None else heading_unit
    return plan[..., 0] + offset * c, plan[..., 1] + offset * s


def reference_points(plan: torch.Tensor, offset: float) -> torch.Tensor:
    """``(B, H, 2)`` points ``offset`` metres ahead of the planned box centres along their headings."""
    return _pair(*reference_xy(plan, offset))


def planned_speed_xy(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(B, H)`` speed of the planned reference points with coordinates ``x``, ``y`` ``(B, H)``:
    ``|p_{j+1} - p_j| / 0.1`` (the last one repeated); independent of where the vehicle is now."""
    v = torch.linalg.norm(_pair(x[:, 1:] - x[:, :-1], y[:, 1:] - y[:, :-1]), dim=-1) / DT
    return torch.cat([v, v[:, -1:]], dim=1)


def planned_speed(ref: torch.Tensor) -> torch.Tensor:
    """:func:`planned_speed_xy` of reference points ``(B, H, 2)``."""
    return planned_speed_xy(ref[..., 0], ref[..., 1])


def lookahead_point_xy(x: torch.Tensor, y: torch.Tensor, point: torch.Tensor, cos_h: torch.Tensor, sin_h: torch.Tensor,
                       distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lookahead_point` for reference points with coordinates ``x``, ``y`` ``(B, H)`` and a heading
    given by its ``cos_h``, ``sin_h`` ``(B,)``."""
    dx, dy = x - point[:, 0, None], y - point[:, 1, None]
    c, s = cos_h[:, None], sin_h[:, None]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    dist = torch.hypot(lx, ly)
    far = (dist >= distance[:, None]) & (lx > 0)
    first = far.to(torch.uint8).argmax(dim=1, keepdim=True)  # argmax returns the first of equal maxima
    # far at `first` holds exactly when some point is far (else argmax returned 0, which is not)
    j = torch.where(far.gather(1, first), first, dist.argmax(dim=1, keepdim=True))
    return torch.cat([lx.gather(1, j), ly.gather(1, j)], dim=1), dist.gather(1, j)[:, 0]


def lookahead_point(ref: torch.Tensor, point: torch.Tensor, heading: torch.Tensor, distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The first planned reference point ``ref`` ``(B, H, 2)`` at least ``distance`` ``(B,)`` from ``point``
    ``(B, 2)`` and ahead of it (positive along ``heading``), else the farthest one.  Returns the point in
    the vehicle frame ``(B, 2)`` and its distance ``(B,)``."""
    return lookahead_point_xy(ref[..., 0], ref[..., 1], point, torch.cos(heading), torch.sin(heading), distance)
