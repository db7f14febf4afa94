"""A Gymnasium ``VectorEnv`` over :class:`~nutruck.learning.env.TruckEnv`, for users who bring their own RL library.

Observations are a ``Dict`` space of the environment's parts (``measurements``, ``vector`` or ``raster``,
``value``) as numpy arrays; actions a ``Box(-1, 1, (k,))`` per slot.  The environment restarts finished slots in the
same step (``metadata["autoreset_mode"] = AutoresetMode.SAME_STEP``): the returned observation of a finished slot
is its new episode's first, the last one of the finished episode is in ``info["final_obs"]`` (with the mask
``info["_final_obs"]``), and ``info["episode"]`` holds the finished episodes' return ``r`` and length ``l``.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .env import TruckEnv


def _space(shape, dtype) -> gymnasium.spaces.Box:
    if dtype == torch.uint8:
        return gymnasium.spaces.Box(0, 255, shape, np.uint8)
    return gymnasium.spaces.Box(-np.inf, np.inf, shape, np.float32)


class TruckVectorEnv(VectorEnv):
    """``TruckVectorEnv(scenarios, num_envs=..., **TruckEnv options)``: the same environment behind Gymnasium's API."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, scenarios, num_envs: int = 64, **options):
        self.env = TruckEnv(scenarios, num_envs=num_envs, final_obs=True, **options)
        self.num_envs = num_envs
        self.single_observation_space = gymnasium.spaces.Dict(
            {name: _space(shape, self.env.obs_dtypes[name]) for name, shape in self.env.obs_shapes.items()})
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    @staticmethod
    def _numpy(obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        return {k: v.cpu().numpy() for k, v in obs.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self._numpy(self.env.reset(seed=seed)), {}

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(torch.as_tensor(np.asarray(actions), dtype=torch.float32))
        done = (terminated | truncated).cpu().numpy()
        infos: dict = {}
        if done.any():
            infos["final_obs"] = self._numpy(info["final_obs"])
            infos["_final_obs"] = done
            infos["episode"] = {"r": np.where(done, info["episode_return"].cpu().numpy(), 0.0).astype(np.float32),
                                "l": np.where(done, info["episode_length"].cpu().numpy(), 0)}
            infos["_episode"] = done
        return (self._numpy(obs), reward.cpu().numpy(), terminated.cpu().numpy(), truncated.cpu().numpy(), infos)
