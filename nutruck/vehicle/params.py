"""Vehicle parameters: the DET truck (:class:`DETParams`, loaded from ``det_params.yaml``) and the
kinematic-bicycle car (:class:`BicycleParams`, nuPlan's Chrysler Pacifica).

Units are SI throughout (kg, m, s, N, N*m, rad).  Frames: vehicle frame x forward, y left, z up; yaw
counter-clockwise positive.  Wheel order: 1 front-left, 2 front-right, 3 middle-left, 4 middle-right,
5 rear-left, 6 rear-right (index 0..5 in code).  Every choice the paper leaves open is explained in
``docs/vehicle_model.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml

DEFAULT_PARAMS_PATH = Path(__file__).with_name("det_params.yaml")

WHEEL_AXLE = (0, 0, 1, 1, 2, 2)
"""Axle index (0 front, 1 middle, 2 rear) of each wheel."""
WHEEL_SIDE = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
"""+1 for a left wheel, -1 for a right wheel."""


class ParamsError(ValueError):
    """A parameter file is malformed or a value is out of its physical range."""


@dataclass(frozen=True)
class DETParams:
    """Parameters of the three-axle, six-wheel distributed electric-drive truck.

    The paper's configuration table (m, B, C, D, E, Sh, Sv, s_max, R, Cr, Iz, rho, Cd, A, h, w) plus the
    geometry, load-sharing, actuator and integration choices.  Derived per-wheel quantities (positions,
    static loads, load-transfer coefficients, the slip speed floor) are cached properties.
    """

    # paper, configuration table
    mass: float = 10510.0  # kg
    yaw_inertia: float = 66090.0  # kg m^2
    pacejka_B: float = 6.876  # 1/rad
    pacejka_C: float = 1.6
    pacejka_D: float = 12712.3  # N
    pacejka_E: float = -0.2998
    pacejka_Sh: float = -0.00001  # rad
    pacejka_Sv: float = 1.4  # N
    ltr_max: float = 0.9  # s_max
    wheel_radius: float = 0.51  # m
    rolling_resistance: float = 0.004  # C_r
    air_density: float = 1.206  # kg/m^3
    drag_coefficient: float = 0.56  # C_d
    frontal_area: float = 10.0  # m^2
    cog_height: float = 1.5  # m
    track_width: float = 2.03  # m
    gravity: float = 9.81  # m/s^2
    # geometry
    length: float = 8.0  # m
    width: float = 2.5  # m
    height: float = 3.4  # m
    axle_x: tuple[float, float, float] = (2.25, -0.25, -2.75)  # m, ahead of the CoG
    cog_to_center: float = -0.25  # m, box centre = CoG + cog_to_center * heading
    # vertical loads
    axle_stiffness: tuple[float, float, float] = (1.0, 1.0, 1.0)
    roll_share: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3)
    # actuators (per wheel)
    torque_drive_max: float = 2000.0  # N m
    torque_brake_max: float = 5000.0  # N m, magnitude of the most negative torque
    steer_max: float = math.pi / 2  # rad
    steer_rate_max: float = 0.6  # rad/s
    # integration
    dt: float = 0.01  # s
    substeps: int = 10
    control_interp: str = "linear"  # "linear" | "zoh"
    allow_reverse: bool = False  # True lifts only the vx >= 0 projection; negative torque stays a brake
    slip_speed_floor: float | None = None  # m/s; None: the stability bound
    friction_speed: float | None = None  # m/s; None: the stability bound

    def __post_init__(self) -> None:
        _check_det(self)

    # ----- geometry ---------------------------------------------------------------------------------
    @property
    def interval(self) -> float:
        """Control interval, seconds (``dt * substeps`` = 0.1)."""
        return self.dt * self.substeps

    @cached_property
    def wheel_x(self) -> np.ndarray:
        """``(6,)`` wheel x positions relative to the CoG, m (forward positive)."""
        return np.array([self.axle_x[a] for a in WHEEL_AXLE])

    @cached_property
    def wheel_y(self) -> np.ndarray:
        """``(6,)`` wheel y positions relative to the CoG, m (left positive, +-w/2)."""
        return np.array(WHEEL_SIDE) * self.track_width / 2

    @property
    def rear_axle_to_center(self) -> float:
        """Distance from the rear axle forward to the box centre, m."""
        return self.cog_to_center - self.axle_x[2]

    # ----- vertical loads ---------------------------------------------------------------------------
    @cached_property
    def _axle_moments(self) -> tuple[float, float, float]:
        k, x = np.asarray(self.axle_stiffness, float), np.asarray(self.axle_x, float)
        return float(k.sum()), float((k * x).sum()), float((k * x * x).sum())

    @cached_property
    def static_axle_loads(self) -> np.ndarray:
        """``(3,)`` static axle loads, N: a rigid frame on axle springs of relative stiffness
        ``axle_stiffness`` (heave z, pitch theta; F_a = k_a (z - theta x_a), sum F = m g, sum F x = 0)."""
        k, x = np.asarray(self.axle_stiffness, float), np.asarray(self.axle_x, float)
        s0, s1, s2 = self._axle_moments
        z, theta = np.linalg.solve([[s0, -s1], [s1, -s2]], [self.mass * self.gravity, 0.0])
        return k * (z - theta * x)

    @cached_property
    def static_wheel_loads(self) -> np.ndarray:
        """``(6,)`` static wheel loads F^s_z, N (each axle's load split equally left/right)."""
        return np.array([self.static_axle_loads[a] / 2 for a in WHEEL_AXLE])

    @cached_property
    def lon_transfer(self) -> np.ndarray:
        """``(6,)`` wheel-load change per unit a_x, N/(m/s^2): the pitch moment m a_x h reacted by the same
        axle springs (sum dF = 0, sum dF x = -m a_x h); accelerating loads the rear."""
        k, x = np.asarray(self.axle_stiffness, float), np.asarray(self.axle_x, float)
        s0, s1, s2 = self._axle_moments
        dz, dtheta = np.linalg.solve([[s0, -s1], [s1, -s2]], [0.0, -self.mass * self.cog_height])
        per_axle = k * (dz - dtheta * x)
        return np.array([per_axle[a] / 2 for a in WHEEL_AXLE])

    @cached_property
    def lat_transfer(self) -> np.ndarray:
        """``(6,)`` wheel-load change per unit a_y, N/(m/s^2): the left-right difference totals
        2 m a_y h / w, shared over the axles by ``roll_share``; a_y > 0 (turning left) loads the right."""
        share = np.array([self.roll_share[a] for a in WHEEL_AXLE])
        return -np.array(WHEEL_SIDE) * share * self.mass * self.cog_height / self.track_width

    # ----- tyre -------------------------------------------------------------------------------------
    def cornering_force(self, alpha: np.ndarray) -> np.ndarray:
        """The simplified Pacejka cornering force (numpy, for checks and plots), N."""
        ba = self.pacejka_B * (np.asarray(alpha) + self.pacejka_Sh)
        return self.pacejka_D * np.sin(self.pacejka_C * np.arctan(ba - self.pacejka_E * (ba - np.arctan(ba)))) + self.pacejka_Sv

    @cached_property
    def cornering_stiffness_max(self) -> float:
        """Largest slope dF/dalpha of the cornering force over all slip angles, N/rad (at least B*C*D)."""
        a = np.linspace(-math.pi / 2, math.pi / 2, 200001)
        f = self.cornering_force(a)
        slope = np.max(np.abs(np.diff(f) / np.diff(a)))
        return float(max(slope, abs(self.pacejka_B * self.pacejka_C * self.pacejka_D)))

    @cached_property
    def slip_floor_bound(self) -> float:
        """The speed below which forward Euler over-damps the tyre lateral force, m/s.

        With a slip speed floor v_f, each tyre is a damper of at most C_max / v_f on its lateral velocity.
        The Euler map of the tyre-damping subsystem is a contraction without sign reversal (no overshoot,
        no oscillation) when dt times the largest eigenvalue of M^-1 * damping is at most 1; that
        eigenvalue is bounded by its trace, sum_i C_max (1/m + r_i^2 / I_z) / v_f, for any steering.
        """
        r2 = self.wheel_x**2 + self.wheel_y**2
        return float(self.dt * self.cornering_stiffness_max * np.sum(1.0 / self.mass + r2 / self.yaw_inertia))

    @cached_property
    def friction_speed_bound(self) -> float:
        """Regularisation speed of the resistive longitudinal forces (brake torque and rolling resistance), m/s.

        Those forces are Coulomb friction along each wheel plane, ``-F_max sat(v_long / v_c)``: below v_c they
        act as a damper of F_max / v_c, and the same trace bound as for the slip floor keeps Euler free of
        overshoot: v_c >= dt * sum_i F_max,i (1/m + r_i^2 / I_z), with F_max,i the full brake torque over R
        plus rolling resistance at twice the static load.
        """
        r2 = self.wheel_x**2 + self.wheel_y**2
        f_max = self.torque_brake_max / self.wheel_radius + self.rolling_resistance * 2 * self.static_wheel_loads
        return float(self.dt * np.sum(f_max * (1.0 / self.mass + r2 / self.yaw_inertia)))

    @property
    def friction_reg_speed(self) -> float:
        """The regularisation speed in use, m/s: ``friction_speed`` or its stability bound."""
        return self.friction_speed_bound if self.friction_speed is None else float(self.friction_speed)

    @property
    def slip_floor(self) -> float:
        """The slip speed floor in use, m/s: ``slip_speed_floor`` or the stability bound."""
        return self.slip_floor_bound if self.slip_speed_floor is None else float(self.slip_speed_floor)

    # ----- io ---------------------------------------------------------------------------------------
    def replace(self, **changes) -> "DETParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def _check_det(p: DETParams) -> None:
    positive = ("mass", "yaw_inertia", "pacejka_B", "pacejka_C", "pacejka_D", "wheel_radius", "air_density",
                "frontal_area", "cog_height", "track_width", "gravity", "length", "width", "height", "dt",
                "torque_drive_max", "torque_brake_max", "steer_max", "steer_rate_max")
    for name in positive:
        if not (float(getattr(p, name)) > 0 and math.isfinite(float(getattr(p, name)))):
            raise ParamsError(f"DET parameter {name} must be positive and finite, got {getattr(p, name)!r}")
    if not 0 < p.ltr_max <= 1:
        raise ParamsError(f"DET parameter ltr_max must lie in (0, 1], got {p.ltr_max!r}")
    if p.rolling_resistance < 0 or p.drag_coefficient < 0:
        raise ParamsError("DET parameters rolling_resistance and drag_coefficient must be non-negative")
    if int(p.substeps) != p.substeps or p.substeps < 1:
        raise ParamsError(f"DET parameter substeps must be a positive integer, got {p.substeps!r}")
    if p.control_interp not in ("linear", "zoh"):
        raise ParamsError(f"DET parameter control_interp must be 'linear' or 'zoh', got {p.control_interp!r}")
    for name in ("axle_x", "axle_stiffness", "roll_share"):
        if len(getattr(p, name)) != 3:
            raise ParamsError(f"DET parameter {name} needs three values (front, middle, rear), got {getattr(p, name)!r}")
    if not (p.axle_x[0] > p.axle_x[1] > p.axle_x[2]):
        raise ParamsError(f"DET axle_x must be ordered front > middle > rear, got {p.axle_x!r}")
    if min(p.axle_stiffness) <= 0:
        raise ParamsError(f"DET axle_stiffness must be positive, got {p.axle_stiffness!r}")
    if min(p.roll_share) < 0 or abs(sum(p.roll_share) - 1) > 1e-6:
        raise ParamsError(f"DET roll_share must be non-negative and sum to 1, got {p.roll_share!r}")
    for name in ("slip_speed_floor", "friction_speed"):
        v = getattr(p, name)
        if v is not None and not v > 0:
            raise ParamsError(f"DET {name} must be positive or null, got {v!r}")
    if np.any(p.static_wheel_loads <= 0):
        raise ParamsError(f"DET static wheel loads must be positive (CoG outside the axles?), got {p.static_wheel_loads}")


def load_params(path: Path | str | None = None) -> DETParams:
    """Read a DET parameter file (``det_params.yaml`` layout: ``name: {value, unit, note}``).

    ``None`` reads the shipped ``det_params.yaml``.  Every field of :class:`DETParams` must be present,
    no unknown key is accepted; errors name the file and the key.
    """
    path = Path(DEFAULT_PARAMS_PATH if path is None else path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ParamsError(f"{path}: cannot read DET parameters: {e}") from e
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: expected a mapping of parameter names, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(DETParams)}
    unknown = sorted(set(raw) - set(fields))
    missing = sorted(set(fields) - set(raw))
    if unknown:
        raise ParamsError(f"{path}: unknown DET parameter(s) {unknown}")
    if missing:
        raise ParamsError(f"{path}: missing DET parameter(s) {missing}")
    values = {}
    for name, entry in raw.items():
        if not isinstance(entry, dict) or "value" not in entry:
            raise ParamsError(f"{path}: parameter {name} must be a mapping with a 'value' (and 'unit'), got {entry!r}")
        v = entry["value"]
        default = fields[name].default
        try:
            if isinstance(default, tuple):
                v = tuple(float(x) for x in v)
            elif isinstance(default, bool):
                if not isinstance(v, bool):
                    raise TypeError("expected true or false")
            elif isinstance(default, int):
                v = int(v)
            elif isinstance(default, str):
                v = str(v)
            elif v is not None or name not in ("slip_speed_floor", "friction_speed"):
                v = float(v)
        except (TypeError, ValueError) as e:
            raise ParamsError(f"{path}: parameter {name} has a bad value {entry['value']!r}: {e}") from e
        values[name] = v
    try:
        return DETParams(**values)
    except ParamsError as e:
        raise ParamsError(f"{path}: {e}") from e


@dataclass(frozen=True)
class BicycleParams:
    """Kinematic bicycle car, nuPlan's defaults (``get_pacifica_parameters`` and ``KinematicBicycleModel``).

    The reference point is the rear axle.  ``rear_axle_to_center`` is the distance from the rear axle
    forward to the box centre (Pacifica: rear overhang 1.127 m, length 5.176 m).
    """

    wheelbase: float = 3.089  # m
    length: float = 5.176  # m
    width: float = 2.297  # m
    height: float = 1.777  # m
    rear_axle_to_center: float = 1.461  # m
    max_steering_angle: float = math.pi / 3  # rad
    accel_time_constant: float = 0.2  # s
    steering_time_constant: float = 0.05  # s

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (v > 0 and math.isfinite(v)) and f.name != "rear_axle_to_center":
                raise ParamsError(f"bicycle parameter {f.name} must be positive and finite, got {v!r}")

    @classmethod
    def for_det(cls, det: DETParams | None = None) -> "BicycleParams":
        """The DET's footprint on a kinematic bicycle (what PDM-Closed scores with for the truck): wheelbase
        front-to-rear axle, reference at the rear axle."""
        det = det or DETParams()
        return cls(wheelbase=det.axle_x[0] - det.axle_x[2], length=det.length, width=det.width, height=det.height,
                   rear_axle_to_center=det.rear_axle_to_center)
