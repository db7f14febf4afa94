"""What a learned planner sees: observations built from an :class:`~nutruck.datatypes.interfaces.Observation`.

* :mod:`.vector`: the vectorised observation (the ego's measurements, the nearest agents, the route and the
  current lane in the ego frame) and the measurements vector CaRL's networks take;
* :mod:`.raster`: CaRL's 9-channel bird's-eye-view raster;
* :mod:`.lanes` and :mod:`.route`: the current lane and the recorded path that both the observations and the
  training environment's reward (:mod:`nutruck.learning.reward`) use.

Everything is batched over scenarios and device-agnostic.  Shapes and units: ``docs/learning.md``.
"""
