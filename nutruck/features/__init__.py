"""What a learned planner sees: observation features built from the batched scenarios and the engine's
:class:`~nutruck.datatypes.interfaces.Observation`, batched over scenarios as tensors.

- :mod:`nutruck.features.raster`: CaRL's bird's-eye-view raster, ``(B, 9, 256, 256)`` uint8
  (:class:`~nutruck.features.raster.BEVRenderer`; ``docs/learning.md``, "The raster observation").
"""
