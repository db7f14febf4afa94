"""Trajectory planners: they return box-centre poses over at least 8 s (see :mod:`nutruck.datatypes.interfaces`).

``PLANNERS`` maps the names the command line accepts to planner classes (constructed without arguments, except
the learned ``carl``, which takes its ``checkpoint``).  ``carl`` is an action planner (it drives the wheels through
an action pattern, no controller).
"""

from .carl import CaRLPlanner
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
    "carl": CaRLPlanner,
}

__all__ = ["PLANNERS", "CaRLPlanner", "ConstantVelocityPlanner", "ExpertPlanner", "IDMPlanner", "LogFuturePlanner", "PDMClosedPlanner"]
