"""nuTruck as a training environment and the learners trained in it: :mod:`.ppo` (CaRL's PPO)."""

from .ppo import PPOConfig, train

__all__ = ["PPOConfig", "train"]
