"""nuTruck: closed-loop benchmark and training environment for planners on distributed electric-drive trucks."""

__version__ = "0.1.0"
