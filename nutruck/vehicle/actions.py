"""Action patterns: low-dimensional actions of the CaRL planners and the iLQR controllers expanded to the
DET's 12-dimensional control ``[T1..T6, d1..d6]`` (paper Sec. III-C).

Torque units: **N*m per wheel**.  In every pattern the one torque ``T`` is applied to each of the six
wheels (the paper's ``T_* = T``), so the total drive force is ``6 T / R``.  Steering angles in rad.
Wheels 1/2 front, 3/4 middle, 5/6 rear; left and right wheels of an axle get the same angle.

* ``A12``: ``[T1..T6, d1..d6]`` as is;
* ``A4``: ``[T, d_front, d_middle, d_rear]``;
* ``A2-FRO`` (front-rear opposite): ``[T, d]`` -> front ``d``, middle ``0``, rear ``-d``;
* ``A2-RWL`` (rear wheels locked): ``[T, d]`` -> front ``d``, middle ``atan(d / 2)``, rear ``0``.  This is the
  paper's formula; with the middle axle half way between front and rear axles the exact Ackermann angle
  would be ``atan(tan(d) / 2)``, which the paper's small-angle form matches within 1.5 % below 0.2 rad.
"""

from __future__ import annotations

import torch

ACTION_DIMS = {"A12": 12, "A4": 4, "A2-FRO": 2, "A2-RWL": 2}


def expand_action(pattern: str, action: torch.Tensor) -> torch.Tensor:
    """The control ``(..., 12)`` for an ``action`` ``(..., ACTION_DIMS[pattern])``."""
    if pattern not in ACTION_DIMS:
        raise ValueError(f"unknown action pattern {pattern!r}; expected one of {sorted(ACTION_DIMS)}")
    k = ACTION_DIMS[pattern]
    if action.shape[-1:] != (k,):
        raise ValueError(f"action pattern {pattern} takes (..., {k}) actions, got {tuple(action.shape)}")
    if pattern == "A12":
        return action
    torque = action[..., :1].expand(*action.shape[:-1], 6)
    if pattern == "A4":
        axles = action[..., 1:4]
    else:
        d = action[..., 1:2]
        zero = torch.zeros_like(d)
        axles = torch.cat((d, zero, -d) if pattern == "A2-FRO" else (d, torch.atan(d / 2), zero), -1)
    return torch.cat((torque, axles.repeat_interleave(2, dim=-1)), -1)


def reduce_control(pattern: str, control: torch.Tensor) -> torch.Tensor:
    """A least-squares inverse of :func:`expand_action` (mean torque, mean steering per axle): the action
    ``(..., k)`` whose expansion is closest to ``control`` ``(..., 12)`` for A12/A4, and the front angle for A2."""
    if pattern not in ACTION_DIMS:
        raise ValueError(f"unknown action pattern {pattern!r}; expected one of {sorted(ACTION_DIMS)}")
    if pattern == "A12":
        return control
    torque = control[..., :6].mean(-1, keepdim=True)
    axles = control[..., 6:].reshape(*control.shape[:-1], 3, 2).mean(-1)
    if pattern == "A4":
        return torch.cat((torque, axles), -1)
    return torch.cat((torque, axles[..., :1]), -1)


STEER_RANGE = 0.83775804
"""rad (48 deg): the steering angle an action of 1 commands, CaRL's steering scale (its target tyre angle for an
action of 1).  The DET's own limit is pi/2 (``steer_max``); the wheel actuators' slew rate (``steer_rate_max``)
still applies to every command."""


def scale_action(pattern: str, action: torch.Tensor, torque_drive_max: float, torque_brake_max: float,
                 steer_range: float = STEER_RANGE) -> torch.Tensor:
    """A normalised action ``(..., k)`` in ``[-1, 1]`` (a policy's Beta sample ``x`` in ``[0, 1]`` as ``2x - 1``) as
    the pattern's physical action: every torque entry ``a >= 0`` -> ``a * torque_drive_max``, ``a < 0`` ->
    ``a * torque_brake_max`` (N*m per wheel: drive and brake scaled apart, as CaRL scales acceleration 2.4 and
    deceleration 3.2 m/s^2), every steering entry -> ``a * steer_range`` rad.  Values outside ``[-1, 1]`` are
    clipped."""
    if pattern not in ACTION_DIMS:
        raise ValueError(f"unknown action pattern {pattern!r}; expected one of {sorted(ACTION_DIMS)}")
    k = ACTION_DIMS[pattern]
    if action.shape[-1:] != (k,):
        raise ValueError(f"action pattern {pattern} takes (..., {k}) actions, got {tuple(action.shape)}")
    a = action.clamp(-1.0, 1.0)
    n_torque = 6 if pattern == "A12" else 1
    t = a[..., :n_torque]
    torque = torch.where(t >= 0, t * torque_drive_max, t * torque_brake_max)
    return torch.cat([torque, a[..., n_torque:] * steer_range], -1)
