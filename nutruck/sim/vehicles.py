"""The simulated ego as the engine drives it: the DET truck at 100 Hz, or the kinematic-bicycle car at 10 Hz.

Both adapters have the same small surface: :meth:`initial_state` from a box-centre pose, :meth:`advance`
over one 0.1 s planner interval, :meth:`pose` of a state (box centre), and :meth:`state_from_pose` for log
playback.  Shapes: B scenarios, D the state size (6 for both), C the control size (DET 12, car 2),
S the substeps per interval (DET ``params.substeps`` = 10, car 1).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import torch

from ..datatypes import VEHICLES
from ..scenario.schema import DT
from ..vehicle import params as params_file
from ..vehicle import poses
from ..vehicle.bicycle import KinematicBicycle
from ..vehicle.det import DETModel
from ..vehicle.params import BicycleParams, DETParams


class Step(NamedTuple):
    """One planner interval of the vehicle."""

    state: torch.Tensor
    """``(B, D)`` after the interval."""
    control: torch.Tensor
    """``(B, C)`` the control actually applied (after the actuator limits)."""
    ltr: torch.Tensor
    """``(B, S)`` LTR at every substep (zeros for the car)."""
    fz: torch.Tensor
    """``(B, S, 6)`` wheel loads at every substep (zeros for the car)."""
    accel: torch.Tensor
    """``(B, 2)`` longitudinal, lateral acceleration of the box centre at the end of the interval."""
    accel_start: torch.Tensor | None = None
    """``(B, 2)`` the same at the start of the interval (the first substep), for the history's first sample
    (only when asked for: ``advance(..., start_accel=True)``)."""


_SHIPPED: tuple | None = None


def _shipped_params() -> DETParams:
    """The shipped ``det_params.yaml``, parsed once per process (a YAML parse costs as much as tens of
    simulated steps) and again only when the file changes; :class:`DETParams` is frozen, so one instance
    can be shared."""
    global _SHIPPED
    try:
        st = Path(params_file.DEFAULT_PARAMS_PATH).stat()
    except OSError:
        return params_file.load_params()  # raises its own error naming the file
    key = (str(params_file.DEFAULT_PARAMS_PATH), st.st_mtime_ns, st.st_size)
    if _SHIPPED is None or _SHIPPED[0] != key:
        _SHIPPED = (key, params_file.load_params())
    return _SHIPPED[1]


class DETVehicle:
    """The truck: :class:`nutruck.vehicle.det.DETModel`, ``substeps`` Euler substeps per planner step."""

    name = "det"
    control_dim = 12

    def __init__(self, params: DETParams | None = None, fast: bool = True):
        self.params = params if params is not None else _shipped_params()
        if abs(self.params.interval - DT) > 1e-9:
            raise ValueError(f"the DET parameters' control interval dt x substeps = {self.params.dt:g} x {self.params.substeps} s "
                             f"is not the engine's planner step {DT:g} s")
        self.model = DETModel(self.params, fast=fast)
        self.substeps = int(self.params.substeps)
        self.length, self.width, self.height = self.params.length, self.params.width, self.params.height
        self.rear_axle_to_center = float(self.params.rear_axle_to_center)

    def initial_state(self, xy, heading, vel, yaw_rate) -> torch.Tensor:
        """``(B, 6)`` CoG state from the box-centre pose, map-frame velocity and yaw rate."""
        return poses.det_state_from_pose(xy, heading, vel, yaw_rate, self.params.cog_to_center)

    state_from_pose = initial_state

    def advance(self, state: torch.Tensor, u_prev: torch.Tensor, u: torch.Tensor, start_accel: bool = True) -> Step:
        r = self.model.advance(state, u_prev, u)
        c2c = self.params.cog_to_center
        dt = self.params.dt

        def box_accel(a_cog, wz, wz_dot):  # a_cog + wz_dot x r - wz^2 r, with r = c2c along the body x axis
            return a_cog + torch.stack([-wz * wz * c2c, wz_dot * c2c], dim=-1)

        wz = r.states[:, -1, 2]
        wz_prev = r.states[:, -2, 2] if r.states.shape[1] > 1 else state[:, 2]
        acc = box_accel(r.accel[:, -1], wz, (wz - wz_prev) / dt)
        acc0 = box_accel(r.accel[:, 0], state[:, 2], (r.states[:, 0, 2] - state[:, 2]) / dt) if start_accel else None
        return Step(r.state, r.control, r.ltr, r.fz, acc, acc0)

    def pose(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        return poses.det_pose_from_state(state, self.params.cog_to_center)


class CarVehicle:
    """The nuPlan reference car: :class:`nutruck.vehicle.bicycle.KinematicBicycle` (Pacifica) stepped once
    per planner interval, as nuPlan's two-stage controller does; control = (acceleration, steering rate)."""

    name = "car"
    control_dim = 2
    substeps = 1

    def __init__(self, params: BicycleParams | None = None):
        self.params = params if params is not None else BicycleParams()
        self.model = KinematicBicycle(self.params, wrap_heading=False)  # continuous heading, as the schema keeps it
        self.length, self.width, self.height = self.params.length, self.params.width, self.params.height
        self.rear_axle_to_center = float(self.params.rear_axle_to_center)

    def initial_state(self, xy, heading, vel, yaw_rate) -> torch.Tensor:
        """``(B, 6)`` rear-axle state [x, y, heading, v, steering, accel]; steering and acceleration 0."""
        return poses.car_state_from_pose(xy, heading, vel, self.rear_axle_to_center)

    def state_from_pose(self, xy, heading, vel, yaw_rate) -> torch.Tensor:
        """As :meth:`initial_state`, with the steering angle that gives ``yaw_rate`` at that speed (log
        playback keeps the recorded curvature)."""
        s = self.initial_state(xy, heading, vel, yaw_rate)
        v = s[:, 3]
        safe_v = torch.where(v.abs() > 0.1, v, torch.ones_like(v))
        steer = torch.where(v.abs() > 0.1, torch.atan(yaw_rate * self.params.wheelbase / safe_v), torch.zeros_like(v))
        return torch.cat([s[:, :4], steer[:, None], s[:, 5:]], dim=-1)

    def advance(self, state: torch.Tensor, u_prev: torch.Tensor, u: torch.Tensor, start_accel: bool = True) -> Step:
        nxt = self.model.step(state, u, DT)
        z = state.new_zeros(state.shape[0], 1)
        v, a = nxt[:, 3], nxt[:, 5]
        wz = v * torch.tan(nxt[:, 4]) / self.params.wheelbase
        acc = torch.stack([a, v * wz], dim=-1)
        return Step(nxt, u, z, state.new_zeros(state.shape[0], 1, 6), acc)

    def pose(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        return poses.car_pose_from_state(state, self.params.wheelbase, self.rear_axle_to_center)


def make_vehicle(vehicle: str, det_params: DETParams | None = None, car_params: BicycleParams | None = None, fast: bool = True):
    """The adapter for ``vehicle``, one of :data:`nutruck.datatypes.VEHICLES`."""
    if vehicle == "det":
        return DETVehicle(det_params, fast=fast)
    if vehicle == "car":
        return CarVehicle(car_params)
    raise ValueError(f"unknown vehicle {vehicle!r}; choose {' or '.join(VEHICLES)}")
