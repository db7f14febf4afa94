"""The data types every layer shares, below the engine, the agents, the planners, the controllers and the
metrics: the planner's :class:`~.interfaces.Observation` and the planning interfaces
(:mod:`.interfaces`), the closed-loop record :class:`~.history.SimHistory` (:mod:`.history`), and the rule
that places the simulated ego on the recorded one (:mod:`.placement`)."""

CHALLENGES = ("static", "nonreactive", "reactive")
"""The paper's three challenges, in the order of its main table: no agents, the log replayed, IDM agents."""

VEHICLES = ("det", "car")
"""The simulated egos: the distributed electric-drive truck and nuPlan's reference car (the Pacifica on a
kinematic bicycle)."""
