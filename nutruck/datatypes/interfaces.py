"""What a planner sees and what it returns: the observation and the three planning interfaces.

The engine (:mod:`nutruck.sim.engine`) runs B scenarios in lockstep at 10 Hz.  At each planner step it
builds one :class:`Observation` for the whole batch and asks

* a :class:`TrajectoryPlanner` for poses, then a :class:`Controller` for the vehicle control, or
* an :class:`ActionPlanner` for a low-dimensional action, expanded to the 12 wheel controls through one of
  the action patterns of :mod:`nutruck.vehicle.actions`.

Every tensor is batched over scenarios (first dimension B), in the batch's local frame (positions relative
to ``batch.origin``, see :class:`nutruck.scenario.batch.ScenarioBatch`), on the batch's device and dtype.
Poses are those of the **box centre** of the simulated ego (the truck, or the reference car), headings in
radians, velocities in the map frame unless said otherwise.

Shapes: B scenarios, A agents (the batch's track slots), K = ``HISTORY_STEPS + 1`` history samples
(:data:`nutruck.scenario.schema.HISTORY_STEPS`, 2 s; oldest first, the last one is the current sample), T log samples,
D the vehicle state size, C the control size.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

from ..scenario.batch import ScenarioBatch

MIN_HORIZON = 80
"""A trajectory planner returns at least this many poses (8 s at 10 Hz), as nuPlan requires."""


@dataclass
class Observation:
    """Everything a planner may use at one planner step, for the whole batch.

    History tensors cover the last 2 s: index ``-1`` is the current sample.  Samples before the start of
    the simulated window come from the log (the recorded ego placed with the simulated ego's footprint,
    see :mod:`nutruck.datatypes.placement`); samples before the log's start are invalid.
    """

    step: int
    """Planner step k (0 at the window's first sample); the same for every scenario (lockstep)."""
    time_s: torch.Tensor
    """``(B,)`` seconds since the window's first sample (``k * 0.1``)."""
    log_index: torch.Tensor
    """``(B,)`` long: the current sample's index into the log's time axis T (``sim_start + k``)."""
    active: torch.Tensor
    """``(B,)`` bool: the scenario is still running (inside its window and not failed)."""

    # the ego, box centre
    ego_xy: torch.Tensor
    """``(B, 2)``."""
    ego_heading: torch.Tensor
    """``(B,)``."""
    ego_vel: torch.Tensor
    """``(B, 2)`` map frame."""
    ego_accel: torch.Tensor
    """``(B, 2)`` longitudinal, lateral acceleration in the vehicle frame."""
    ego_yaw_rate: torch.Tensor
    """``(B,)``."""
    ego_size: torch.Tensor
    """``(B, 3)`` length, width, height of the simulated ego."""
    rear_axle_to_center: torch.Tensor
    """``(B,)`` the simulated ego's rear (reference) axle to box centre distance."""
    ego_history_xy: torch.Tensor
    """``(B, K, 2)``."""
    ego_history_heading: torch.Tensor
    """``(B, K)``."""
    ego_history_vel: torch.Tensor
    """``(B, K, 2)``."""
    ego_history_valid: torch.Tensor
    """``(B, K)`` bool."""
    vehicle: str
    """``det`` or ``car``."""
    vehicle_params: object
    """The vehicle's parameters (:class:`nutruck.vehicle.params.DETParams` or the car's), for controllers
    that roll a model out (iLQR builds its own model and Jacobians from them)."""
    vehicle_state: torch.Tensor
    """``(B, D)`` the model's own state (DET: vx, vy, wz, px, py, psi at the CoG; car: x, y, heading, v,
    steering angle, acceleration at the rear axle)."""
    control_prev: torch.Tensor
    """``(B, C)`` the control applied over the last interval (zeros at step 0)."""

    # agents as simulated (log replay or IDM), every track slot of the batch
    agent_xy: torch.Tensor
    """``(B, A, 2)``."""
    agent_heading: torch.Tensor
    """``(B, A)``."""
    agent_vel: torch.Tensor
    """``(B, A, 2)`` map frame."""
    agent_size: torch.Tensor
    """``(B, A, 3)`` length, width, height."""
    agent_type: torch.Tensor
    """``(B, A)`` long :class:`~nutruck.scenario.schema.ObjectType`, -1 for padding."""
    agent_valid: torch.Tensor
    """``(B, A)`` bool."""
    agent_history_xy: torch.Tensor
    """``(B, A, K, 2)``."""
    agent_history_heading: torch.Tensor
    """``(B, A, K)``."""
    agent_history_vel: torch.Tensor
    """``(B, A, K, 2)``."""
    agent_history_valid: torch.Tensor
    """``(B, A, K)`` bool."""

    # the map, route, lights and goal
    traffic_light: torch.Tensor
    """``(B, L)`` int8 :class:`~nutruck.scenario.schema.TrafficLightState` of every lane at the current
    sample (``UNKNOWN`` where the lane has no light)."""
    batch: ScenarioBatch
    """The scenarios themselves: lanes (``lane_centerline``, ``lane_successors``, ...), the route
    (``lane_on_route``), the drivable area, the goal (``goal``), the speed limits."""

    # the recorded ego, placed with the simulated ego's footprint (for the expert and for learning)
    expert_xy: torch.Tensor
    """``(B, T, 2)`` box-centre positions of the simulated ego placed on the recorded ego's poses."""
    expert_heading: torch.Tensor
    """``(B, T)``."""
    expert_vel: torch.Tensor
    """``(B, T, 2)`` map frame."""
    expert_valid: torch.Tensor
    """``(B, T)`` bool."""

    # the truck's loads at the end of the last interval (zeros at a window's first step and for the car)
    ego_ltr: torch.Tensor | None = None
    """``(B,)`` load transfer ratio at the last substep of the previous interval."""
    ego_wheel_load: torch.Tensor | None = None
    """``(B, 6)`` N: wheel loads at the last substep of the previous interval."""

    @property
    def batch_size(self) -> int:
        return self.ego_xy.shape[0]


class TrajectoryPlanner(ABC):
    """Plans poses; a :class:`Controller` turns them into the vehicle control."""

    horizon: int = MIN_HORIZON
    """Number of poses ``H`` returned by :meth:`plan` (at least :data:`MIN_HORIZON`)."""

    def reset(self, batch: ScenarioBatch) -> None:
        """Called once before the first step of a batch (clear per-scenario state here)."""

    @abstractmethod
    def plan(self, obs: Observation) -> torch.Tensor:
        """``(B, H, 3)`` future box-centre poses x, y, heading at ``t + 0.1 * (j + 1)``, j = 0..H-1.

        Rows of inactive scenarios are ignored.  A non-finite row marks that scenario failed.
        """

    def anchor(self, obs: Observation) -> torch.Tensor:
        """``(B, 3)`` the trajectory's own pose at the current time t, where the plan starts: the ego's pose for a
        planner that plans from the ego (the default), the recorded pose for the expert.  Controllers that fit
        the whole trajectory (nuPlan's LQR, the iLQR reference) start it there, as nuPlan's trajectories do."""
        return torch.cat([obs.ego_xy, obs.ego_heading[:, None]], -1)


class Controller(ABC):
    """Turns a planned trajectory into the vehicle's control at 10 Hz.

    A controller with ``plays_back_log = True`` (:class:`nutruck.control.log_playback.LogPlaybackController`)
    is not integrated through the vehicle model: the engine sets the ego exactly onto the log instead.
    """

    vehicle: str = "det"
    """The vehicle the control is for: ``det`` (C = 12 wheel torques and steering angles) or ``car``
    (C = 2: acceleration, steering rate)."""
    plays_back_log: bool = False

    def reset(self, batch: ScenarioBatch) -> None:
        """Called once before the first step of a batch."""

    @abstractmethod
    def control(self, obs: Observation, plan: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """``(B, C)`` control to apply over the next 0.1 s, from the observation, ``plan`` ``(B, H, 3)`` (as
        returned by :meth:`TrajectoryPlanner.plan`) and the plan's pose now, ``anchor`` ``(B, 3)``
        (:meth:`TrajectoryPlanner.anchor`).  A non-finite row fails that scenario."""


class ActionPlanner(ABC):
    """Returns the truck's control directly, through an action pattern (CaRL-style planners)."""

    pattern: str = "A4"
    """One of ``A12``, ``A4``, ``A2-FRO``, ``A2-RWL`` (see :func:`nutruck.vehicle.actions.expand_action`)."""

    def reset(self, batch: ScenarioBatch) -> None:
        """Called once before the first step of a batch."""

    @abstractmethod
    def act(self, obs: Observation) -> torch.Tensor:
        """``(B, k)`` action of the pattern (k = 12, 4 or 2), expanded by the engine to the 12 controls."""
