"""nuTruck vehicles: the DET truck model (:mod:`.det`), its parameters (:mod:`.params`), the kinematic-bicycle
car (:mod:`.bicycle`) and the action patterns (:mod:`.actions`)."""

from .actions import ACTION_DIMS, expand_action, reduce_control
from .bicycle import KinematicBicycle
from .det import AdvanceResult, DETModel, RolloutResult
from .params import BicycleParams, DETParams, ParamsError, load_params

__all__ = ["ACTION_DIMS", "AdvanceResult", "BicycleParams", "DETModel", "DETParams", "KinematicBicycle", "ParamsError",
           "RolloutResult", "expand_action", "load_params", "reduce_control"]
