"""Trajectory planners: they return box-centre poses over at least 8 s (see :mod:`nutruck.datatypes.interfaces`).

``PLANNERS`` maps the names the command line accepts to planner classes (constructed without arguments, except
the learned ``carl`` and ``planr1``, which take their ``checkpoint``).  ``carl`` is an action planner (it drives the wheels through
an action pattern, no controller).
"""

from .carl import CaRLPlanner
from .constant_velocity import ConstantVelocityPlanner
from .expert import ExpertPlanner, LogFuturePlanner
from .idm import IDMPlanner
from .pdm import PDMClosedPlanner
from .planr1.planner import PlanR1Planner

PLANNERS = {
    "expert": ExpertPlanner,
    "log-future": LogFuturePlanner,
    "constant-velocity": ConstantVelocityPlanner,
    "idm": IDMPlanner,
    "pdm-closed": PDMClosedPlanner,
    "carl": CaRLPlanner,
    "planr1": PlanR1Planner,
}

__all__ = ["PLANNERS", "CaRLPlanner", "ConstantVelocityPlanner", "ExpertPlanner", "IDMPlanner", "LogFuturePlanner", "PDMClosedPlanner", "PlanR1Planner"]
