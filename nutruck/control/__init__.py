"""Controllers: from a planned trajectory to the vehicle's control (see :mod:`nutruck.datatypes.interfaces`).

``CONTROLLERS`` maps the names the command line accepts to controller classes; :func:`build_controller`
makes one with its parameters from ``controllers.yaml`` and any overrides.  ``pure-pursuit`` and
``log-playback`` work for both vehicles (they dispatch on ``Observation.vehicle``); ``ilqr`` and ``ilqr-s``
drive the DET, ``lqr`` (nuPlan's tracker) the car.
"""

from .config import ControllerConfigError, controller_params
from .ilqr import ILQRController, ILQRParams, ILQRSController
from .log_playback import LogPlaybackController
from .lqr import LQRController, LQRParams
from .pure_pursuit import PurePursuitController, PurePursuitGains

CONTROLLERS = {
    "ilqr": ILQRController,
    "ilqr-s": ILQRSController,
    "lqr": LQRController,
    "pure-pursuit": PurePursuitController,
    "log-playback": LogPlaybackController,
}

PARAMETERS = {"ilqr": ILQRParams, "ilqr-s": ILQRParams, "lqr": LQRParams, "pure-pursuit": PurePursuitGains}
"""The parameter dataclass of each controller that has parameters (a section of ``controllers.yaml``)."""


def build_controller(name: str, overrides: dict | None = None):
    """Controller ``name`` with its parameters from ``controllers.yaml`` and ``overrides`` (``{key: value}``)."""
    if name not in CONTROLLERS:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(sorted(CONTROLLERS))}")
    if name not in PARAMETERS:
        if overrides:
            raise ControllerConfigError(f"controller {name!r} has no parameters")
        return CONTROLLERS[name]()
    return CONTROLLERS[name](controller_params(name, PARAMETERS[name], overrides))


__all__ = ["CONTROLLERS", "PARAMETERS", "ControllerConfigError", "ILQRController", "ILQRSController", "LQRController",
           "LogPlaybackController", "PurePursuitController", "PurePursuitGains", "build_controller", "controller_params"]
