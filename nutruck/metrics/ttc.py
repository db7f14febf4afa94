"""``time_to_collision_within_bound``: nuPlan's constant-velocity time to collision.

Per sample: TTC = 0 at an at-fault collision sample.  Otherwise the ego (box centre moved along its
heading at the rear-axle speed) and the selected tracks (moved along their box heading at ``|v|``, static
objects still) are projected at 0.1, 0.2, ... 2.9 s (``np.arange(step, horizon, step)``); the first time
the boxes overlap is the TTC (inf when none, when no track is selected, or when the ego speed is at most
5e-3 m/s).  Tracks: not collided with so far (including at this sample), and ahead (< 30 deg from the
rear-axle heading) or, while the ego is not in one common / connected lane or its rear axle is in an
intersection, not behind (<= 150 deg).  Only tracks whose boxes elongated over the horizon overlap the
ego's elongated box are projected.  Score: 1 iff every sample has TTC > 0.95 s.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..geometry import box_corners, boxes_overlap
from ..scenario.batch import of_types
from ..scenario.schema import AGENT_TYPES
from . import _box_kernels
from .collisions import CollisionResult, Rows, _kernel_ready, relative_angle
from .config import MetricConfig
from .frame import MetricFrame


def first_overlap_step(ego: torch.Tensor, track: torch.Tensor, shift: torch.Tensor, steps: int) -> torch.Tensor:
    """First ``i`` in ``0 .. steps - 1`` such that box ``ego`` ``(M, 4, 2)`` overlaps box ``track`` moved by
    ``(i + 1) * shift`` ``(M, 2)`` (separating axes of both boxes); ``steps`` where none."""
    def axes(c):
        e = c[:, [1, 3], :] - c[:, [0, 0], :]
        return e / torch.linalg.norm(e, dim=-1, keepdim=True).clamp_min(1e-12)

    ax = torch.cat([axes(ego), axes(track)], dim=1)  # (M, 4, 2)
    pe = torch.einsum("mkd,mjd->mkj", ax, ego)
    pt = torch.einsum("mkd,mjd->mkj", ax, track)
    ds = (ax * shift[:, None, :]).sum(-1)  # (M, 4)
    n = torch.arange(1, steps + 1, device=ego.device, dtype=ego.dtype)  # (steps,)
    t_lo = pt.amin(-1)[..., None] + n * ds[..., None]  # (M, 4, steps)
    t_hi = pt.amax(-1)[..., None] + n * ds[..., None]
    separated = (pe.amax(-1)[..., None] < t_lo) | (t_hi < pe.amin(-1)[..., None])
    hit = ~separated.any(1)  # (M, steps)
    return torch.where(hit.any(-1), hit.to(torch.int8).argmax(-1), steps)


def time_to_collision(frame: MetricFrame, in_common: torch.Tensor, collisions: CollisionResult, config: MetricConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(ttc (B, K) with inf where none, score (B,))``."""
    B, A, K = frame.agent_valid.shape
    dev, dtype = frame.center.device, frame.center.dtype
    ttc = torch.full((B, K), float("inf"), device=dev, dtype=dtype)
    times = np.arange(config.ttc_time_step, config.ttc_time_horizon, config.ttc_time_step)
    half_steps = (config.ttc_time_horizon / config.ttc_time_step) / 2
    full_steps = config.ttc_time_horizon / config.ttc_time_step
    step_time = torch.as_tensor(np.append(times, np.inf), device=dev, dtype=dtype)  # inf: no overlap
    ahead_angle, behind_angle = math.radians(config.ahead_angle_deg), math.radians(config.behind_angle_deg)
    sample_ok = frame.valid & ~collisions.at_fault_sample & (frame.speed > config.ttc_stopped_speed_threshold)
    lateral_ok = ~in_common | frame.rear_in_intersection
    # the C kernels take the angle rules as bounds on the cosine (None where they cannot be found)
    bounds = (_box_kernels.dot_threshold(dtype, ahead_angle, "lt"), _box_kernels.dot_threshold(dtype, behind_angle, "gt")) \
        if dtype in (torch.float32, torch.float64) else (None, None)
    if _kernel_ready(frame, "ttc", when=None not in bounds):  # the same rules in C, straight on the (B, A, K) tensors
        ttc = _box_kernels.time_to_collision(frame, collisions.first_sample, sample_ok, lateral_ok, of_types(frame.agent_type, AGENT_TYPES),
                                             *bounds, config.ttc_time_step, half_steps, full_steps, step_time)
    elif A:
        k = torch.arange(K, device=dev)
        collided = (collisions.first_sample[..., None] >= 0) & (collisions.first_sample[..., None] <= k)
        b, a, kk = (frame.agent_valid & ~collided & sample_ok[:, None, :]).nonzero(as_tuple=True)
        at, bk = Rows(b, a, kk), Rows(b, kk)
        # the angle rules only on those (tracks ahead, or not behind while not in a common lane / in an intersection)
        ang = relative_angle(bk.take(frame.rear_axle), bk.take(frame.heading), at.take(frame.agent_xy))
        ahead = ang < ahead_angle
        not_behind = ~(ang > behind_angle)
        lateral_ok = bk.take(lateral_ok)
        keep = (ahead | (lateral_ok & not_behind)).nonzero().squeeze(1)
        b, a, kk = b[keep], a[keep], kk[keep]
        if b.numel():
            at, bk = Rows(b, a, kk), Rows(b, kk)
            h = bk.take(frame.heading)
            v = bk.take(frame.speed)
            e_d = torch.stack([h.cos() * v, h.sin() * v], -1) * config.ttc_time_step  # ego displacement per step
            th = at.take(frame.agent_heading)
            # track speed: |v| for agents, 0 for static objects (nuPlan reads no velocity from them)
            tv = torch.linalg.norm(at.take(frame.agent_vel), dim=-1) * Rows(b, a).take(of_types(frame.agent_type, AGENT_TYPES))
            t_d = torch.stack([th.cos() * tv, th.sin() * tv], -1) * config.ttc_time_step
            e_c, t_c = bk.take(frame.center), at.take(frame.agent_xy)
            e_l, e_w = frame.length[b], frame.width[b]
            size = at.take(frame.agent_size)
            t_l, t_w = size[:, 0], size[:, 1]
            # elongated boxes over the horizon (a circle test first, then the exact one)
            e_mid, t_mid = e_c + half_steps * e_d, t_c + half_steps * t_d
            e_len, t_len = e_l + torch.linalg.norm(e_d * full_steps, dim=-1), t_l + torch.linalg.norm(t_d * full_steps, dim=-1)
            near = torch.linalg.norm(e_mid - t_mid, dim=-1) <= 0.5 * (torch.hypot(e_len, e_w) + torch.hypot(t_len, t_w))
            rel = near.clone()
            rel[near] = boxes_overlap(box_corners(e_mid[near], h[near], e_len[near], e_w[near]), box_corners(t_mid[near], th[near], t_len[near], t_w[near]))
            b, kk, h, th, e_d, t_d, e_c, t_c = (x[rel] for x in (b, kk, h, th, e_d, t_d, e_c, t_c))
            e_l, e_w, t_l, t_w = e_l[rel], e_w[rel], t_l[rel], t_w[rel]
            # boxes translate without turning, so overlap at step i is the ego box against the track box
            # shifted by i * (t_d - e_d): on each separating axis the projections move linearly in i
            first = first_overlap_step(box_corners(e_c, h, e_l, e_w), box_corners(t_c, th, t_l, t_w), t_d - e_d, len(times))
            tt = step_time[first]
            flat = torch.full((B * K,), float("inf"), device=dev, dtype=dtype)
            flat.scatter_reduce_(0, b * K + kk, tt, reduce="amin")
            ttc = flat.view(B, K)
    ttc = torch.where(collisions.at_fault_sample, torch.zeros_like(ttc), ttc)
    within = (ttc > config.least_min_ttc) | ~frame.valid
    return ttc, within.all(-1).to(dtype)
