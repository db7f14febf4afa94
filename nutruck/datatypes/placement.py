"""Where the simulated ego stands relative to the recorded ego: the placement rule shared by the engine and the metrics.

The recorded ego of every source is a passenger car; the simulated ego is the 8 m truck (or the reference
car).  The placement rule (``docs/simulation.md``):

* **truck**: the truck's box centre lies on the recorded ego's **rear-axle** pose, with the same heading.
  With the shipped DET geometry the box centre is the middle axle, the point that has no lateral slip under
  the front-rear-opposite (FRO) steering the tracking controller uses; the car's rear axle is its own
  zero-slip point.  So the truck placed on the recorded path moves like a rigid vehicle would (no side-slip
  at its reference point), and its front bumper ends where the car's was (4.0 m ahead of the car's rear
  axle against the Pacifica's 4.049 m): the truck never reaches further into a leading vehicle than the
  recorded car did, and its extra length lies on the road the car has just driven over.
* **car**: nuPlan's rule: the Pacifica's rear axle on the recorded rear-axle pose (``rear_axle_to_center``
  = 1.461 m ahead of it lies the box centre).

The recorded rear axle is ``centre - rear_axle_to_center * heading`` of the recorded ego (from the
scenario's ``EgoTrack.rear_axle_to_center``).  Every function is batched over leading dimensions and keeps
the device and dtype of its inputs.
"""

from __future__ import annotations

import torch

from ..geometry import unit
from ..scenario.batch import ScenarioBatch
from ..scenario.schema import DT
from . import VEHICLES


def log_yaw_rate(heading: torch.Tensor, valid: torch.Tensor, dt: float = DT, span: int = 1) -> torch.Tensor:
    """``(B, T)`` yaw rate of a recorded, unwrapped heading track: the heading change from ``t - span`` to
    ``t + span`` over that time, the span cut to the track's valid samples (one-sided at its ends).
    ``span = 1``: central differences (the recorded ego's yaw rate everywhere in the engine).

    The truck's initial state uses ``span = 3`` (0.6 s): it keeps the heading noise of recorded boxes (and
    of tracks resampled from coarser rates) from becoming a yaw rate; at 28 m/s a one-sample heading jitter
    of 0.02 rad reads as 0.2 rad/s, 6 m/s^2 of lateral acceleration.  0 where the track has fewer than
    2 valid samples.
    """
    B, T = heading.shape
    idx = torch.arange(T, device=heading.device).expand(B, T)
    first = torch.where(valid, idx, torch.full_like(idx, T)).amin(1, keepdim=True)
    last = torch.where(valid, idx, torch.full_like(idx, -1)).amax(1, keepdim=True)
    lo = torch.maximum(idx - span, first).clamp(0, T - 1)
    hi = torch.minimum(idx + span, last).clamp(0, T - 1)
    n = (hi - lo).clamp_min(0)
    rate = (heading.gather(1, hi) - heading.gather(1, lo)) / (n.clamp_min(1).to(heading.dtype) * dt)
    return torch.where(valid & (n > 0), rate, torch.zeros_like(rate))


def log_offset(batch: ScenarioBatch, vehicle: str, car_rear_axle_to_center: float) -> torch.Tensor:
    """``(B,)`` forward offset (m, along the heading) from the recorded ego's box centre to the simulated
    ego's box centre: truck box centre on the recorded rear axle, car rear axle on the recorded rear axle."""
    rac = batch.ego_rear_axle_to_center
    if rac is None:
        raise ValueError("ScenarioBatch has no ego_rear_axle_to_center; build it with nutruck.scenario.batch.collate")
    if vehicle == "det":
        return -rac
    if vehicle == "car":
        return car_rear_axle_to_center - rac
    raise ValueError(f"unknown vehicle {vehicle!r}; choose {' or '.join(VEHICLES)}")


def place_on_log(batch: ScenarioBatch, offset: torch.Tensor) -> dict[str, torch.Tensor]:
    """The simulated ego's box centre rigidly attached to the recorded ego, ``offset`` ``(B,)`` metres ahead
    of the recorded box centre.  Returns ``xy (B, T, 2)``, ``heading (B, T)``, ``vel (B, T, 2)`` (map
    frame: recorded velocity plus yaw rate cross offset), ``yaw_rate (B, T)``, ``valid (B, T)``."""
    valid = batch.ego_valid
    heading = batch.ego_heading
    yaw_rate = log_yaw_rate(heading, valid)
    h = unit(heading)
    n = torch.stack([-h[..., 1], h[..., 0]], dim=-1)
    off = offset[:, None, None]
    xy = batch.ego_xy + off * h
    vel = batch.ego_vel + off * yaw_rate[..., None] * n
    zero = torch.zeros_like(xy)
    return {
        "xy": torch.where(valid[..., None], xy, zero),
        "heading": torch.where(valid, heading, torch.zeros_like(heading)),
        "vel": torch.where(valid[..., None], vel, zero),
        "yaw_rate": torch.where(valid, yaw_rate, torch.zeros_like(yaw_rate)),
        "valid": valid,
    }
