"""PDM-Closed (tuplan_garage), batched over scenarios and proposals: route and centreline (:mod:`.route`),
forecast (:mod:`.forecast`), proposals and their IDM unroll (:mod:`.proposals`), simulation (:mod:`.simulation`),
PDM's own scorer (:mod:`.scorer`), the planner (:mod:`.planner`); parameters in ``planners.yaml``
(:mod:`.config`)."""

from .config import PDMParams, load_params
from .planner import PDMClosedPlanner

__all__ = ["PDMClosedPlanner", "PDMParams", "load_params"]
