"""Trajectory planners: they return box-centre poses over at least 8 s (see :mod:`nutruck.datatypes.interfaces`).

``PLANNERS`` maps the names the command line accepts to planner classes (constructed without arguments).
"""

from .constant_velocity import ConstantVelocityPlanner
from .expert import ExpertPlanner, LogFuturePlanner
from .idm import IDMPlanner
from .pdm import PDMClosedPlanner

PLANNERS = {
    "expert": ExpertPlanner,
    "log-future": LogFuturePlanner,
    "constant-velocity": ConstantVelocityPlanner,
    "idm": IDMPlanner,
    "pdm-closed": PDMClosedPlanner,
}

__all__ = ["PLANNERS", "ConstantVelocityPlanner", "ExpertPlanner", "IDMPlanner", "LogFuturePlanner", "PDMClosedPlanner"]
