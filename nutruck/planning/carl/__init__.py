"""CaRL (Jaeger et al., arXiv 2504.17838): its network (:mod:`.network`) and the checkpoint format a planner loads
at evaluation time. The PPO trainer that fits it lives in :mod:`nutruck.learning.ppo`."""

from .network import CarlNetwork, load_policy, policy_dict, save_policy

__all__ = ["CarlNetwork", "load_policy", "policy_dict", "save_policy"]
