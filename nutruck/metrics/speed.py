"""``speed_limit_compliance``: nuPlan's overspeed integral against a 2.23 m/s budget.

Per sample, from the centre's route objects: off-lane -> no check; a lane -> its limit; connectors -> the
largest limit among the incoming and outgoing lanes of every connector (the connector's own limit is not
used).  If one of those limits is missing (a default limit, unless ``config.use_default_speed_limits``)
or zero, there is no check.  overspeed = max(0, speed - limit), speed = rear-axle speed.  Score 1 without
overspeed, else ``max(0, 1 - sum(overspeed) * mean dt / (2.23 * (t_last - t_first)))``.
The per-sample limit runs as a C kernel on CPU (:mod:`nutruck.metrics._lane_kernels`, same results).
"""

from __future__ import annotations

import torch

from .. import _kernels
from . import _lane_kernels
from .config import MetricConfig
from .frame import MetricFrame
from .lanes import first_index, incoming, outgoing


def speed_limits(frame: MetricFrame, center_route: torch.Tensor, config: MetricConfig) -> torch.Tensor:
    """``(B, K)`` the applicable limit, NaN where there is no check."""
    B, K, L = center_route.shape
    dtype = frame.center.dtype
    limit = frame.map.lane_speed_limit.to(dtype)
    usable = frame.map.lane_valid & (limit != 0)
    if not config.use_default_speed_limits:
        usable = usable & ~frame.map.lane_speed_limit_is_default
    if _kernels.takes("speed_limits", center_route, limit):
        return _lane_kernels.speed_limits(center_route, frame.valid, frame.map.lane_is_connector, usable, limit, frame.successor)
    first = first_index(center_route)
    first_conn = frame.map.lane_is_connector.gather(1, first)
    lane_limit = limit.gather(1, first)
    lane_ok = usable.gather(1, first)
    edges = outgoing(center_route, frame.successor) | incoming(center_route, frame.successor)
    conn_ok = edges.any(-1) & ~(edges & ~usable[:, None, :]).any(-1)
    conn_limit = torch.where(edges, limit[:, None, :], torch.full_like(limit[:, None, :], -float("inf"))).amax(-1)
    out = torch.where(first_conn, conn_limit, lane_limit)
    ok = center_route.any(-1) & torch.where(first_conn, conn_ok, lane_ok) & frame.valid
    return torch.where(ok, out, torch.full_like(out, float("nan")))


def speed_limit_compliance(frame: MetricFrame, center_route: torch.Tensor, config: MetricConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(overspeed (B, K), score (B,))``."""
    lim = speed_limits(frame, center_route, config)
    over = torch.nan_to_num(frame.speed - lim, nan=0.0).clamp_min(0.0) * frame.valid
    duration = (frame.n_valid - 1).to(over.dtype) * frame.dt
    thr = max(config.max_overspeed_value_threshold, 1e-3)
    loss = over.sum(-1) * frame.dt / (thr * duration.clamp_min(1e-12))
    score = torch.where((over > 0).any(-1) & (duration > 0), (1.0 - loss).clamp_min(0.0), torch.ones_like(loss))
    return over, score
