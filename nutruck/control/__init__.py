"""Controllers: from a planned trajectory to the vehicle's control (see :mod:`nutruck.datatypes.interfaces`).

``CONTROLLERS`` maps the names the command line accepts to controller classes (constructed without
arguments).  ``pure-pursuit`` and ``log-playback`` work for both vehicles (they dispatch on
``Observation.vehicle``).
"""

from .log_playback import LogPlaybackController
from .pure_pursuit import PurePursuitController, PurePursuitGains

CONTROLLERS = {
    "pure-pursuit": PurePursuitController,
    "log-playback": LogPlaybackController,
}

__all__ = ["CONTROLLERS", "LogPlaybackController", "PurePursuitController", "PurePursuitGains"]
