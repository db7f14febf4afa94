"""CaRL (Jaeger et al., arXiv 2504.17838): its network (:mod:`.network`), the checkpoint format a planner loads at
evaluation time, and the planner that drives the truck with a trained policy (:mod:`.planner`).  The PPO trainer
that fits it lives in :mod:`nutruck.learning.ppo`."""

from .network import CarlNetwork, load_policy, policy_dict, save_policy
from .planner import CaRLPlanner

__all__ = ["CaRLPlanner", "CarlNetwork", "load_policy", "policy_dict", "save_policy"]
