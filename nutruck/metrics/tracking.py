"""How closely the ego followed the recorded ego: the tracking errors of a controller on the expert's plan.

Against the recorded ego placed with the simulated vehicle's footprint, as the engine places it on the log
(:func:`~nutruck.datatypes.placement.place_on_log`: the truck's box centre on the recorded rear axle), at
the same time, over the valid samples of each scenario:

* ``lateral``: the ego's box centre off the placed pose, across its heading (m);
* ``heading``: the heading difference, wrapped (rad);
* ``speed``: the ego's speed minus the recorded one (m/s).

Each as the mean of the absolute value and its maximum, ``(B,)``.  A statistic of controller quality, not a
nuPlan metric: it is meaningful where the planner is the expert.
"""

from __future__ import annotations

import torch

from ..datatypes.history import SimHistory
from ..datatypes.placement import log_offset, place_on_log
from ..geometry import wrap_angle
from ..scenario.batch import ScenarioBatch

ERRORS = ("lateral", "heading", "speed")


@torch.no_grad()
def tracking_errors(history: SimHistory, batch: ScenarioBatch) -> dict[str, torch.Tensor]:
    """``{name}_mean`` and ``{name}_max`` ``(B,)`` for each of :data:`ERRORS` (NaN for a failed scenario)."""
    dtype = history.ego_xy.dtype
    placed = place_on_log(batch, log_offset(batch, history.vehicle, history.rear_axle_to_center.to(batch.ego_xy.dtype)))
    B, K = history.sample_valid.shape
    t = (batch.sim_start[:, None] + torch.arange(K, device=batch.sim_start.device)).clamp_max(batch.ego_xy.shape[1] - 1)
    take = lambda x: torch.gather(x.to(dtype), 1, t.view(B, K, *([1] * (x.dim() - 2))).expand(B, K, *x.shape[2:]))  # noqa: E731
    ref_xy, ref_h, ref_v, ref_ok = take(placed["xy"]), take(placed["heading"]), take(placed["vel"]), torch.gather(placed["valid"], 1, t)
    ok = history.sample_valid & ref_ok
    d = history.ego_xy - ref_xy
    lateral = -d[..., 0] * torch.sin(ref_h) + d[..., 1] * torch.cos(ref_h)
    heading = wrap_angle(history.ego_heading - ref_h)
    speed = torch.linalg.norm(history.ego_vel, dim=-1) - torch.linalg.norm(ref_v, dim=-1)
    out = {}
    n = ok.sum(-1).clamp_min(1).to(dtype)
    for name, e in zip(ERRORS, (lateral, heading, speed)):
        a = torch.where(ok, e.abs(), torch.zeros_like(e))
        out[f"{name}_mean"] = a.sum(-1) / n
        out[f"{name}_max"] = a.amax(-1)
    failed = history.failed if history.failed is not None else torch.zeros(B, dtype=torch.bool, device=ok.device)
    bad = failed | ~ok.any(-1)
    return {k: torch.where(bad, torch.full_like(v, float("nan")), v) for k, v in out.items()}
