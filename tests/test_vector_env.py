"""The Gymnasium interface, proven with a real client: skrl's PPO trains on TruckVectorEnv through skrl's own
Gymnasium wrapper (no adapter of ours)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from engine_scenarios import straight_scenario

from nutruck.learning.vector_env import TruckVectorEnv

gymnasium = pytest.importorskip("gymnasium")


def test_vector_env_spaces_and_same_step_reset():
    env = TruckVectorEnv([straight_scenario("s", num_steps=45)], num_envs=3, random_start=False)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    for i in range(25):  # window of 24 steps
        obs, r, term, trunc, info = env.step(np.zeros((3, 2), np.float32))
        assert r.shape == (3,) and env.observation_space.contains(obs)
        if (term | trunc).any():
            assert info["_final_obs"].any() and info["episode"]["l"][info["_episode"]].min() >= 1
            break
    else:
        pytest.fail("no episode ended within its window")


def test_skrl_ppo_trains_on_the_gymnasium_interface():
    skrl_ppo = pytest.importorskip("skrl.agents.torch.ppo")
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
    from skrl.trainers.torch import SequentialTrainer

    torch.manual_seed(0)
    env = wrap_env(TruckVectorEnv([straight_scenario("s", num_steps=80)], num_envs=16, random_start=False, min_steps=10), wrapper="gymnasium")

    class Policy(GaussianMixin, Model):
        def __init__(self, observation_space, action_space, device):
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            GaussianMixin.__init__(self, clip_actions=True)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(), torch.nn.Linear(64, self.num_actions))
            self.log_std = torch.nn.Parameter(torch.full((self.num_actions,), -0.5))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {"log_std": self.log_std}

    class Value(DeterministicMixin, Model):
        def __init__(self, observation_space, action_space, device):
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            DeterministicMixin.__init__(self)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {}

    models = {"policy": Policy(env.observation_space, env.action_space, env.device),
              "value": Value(env.observation_space, env.action_space, env.device)}
    memory = RandomMemory(memory_size=32, num_envs=env.num_envs, device=env.device)
    cfg = skrl_ppo.PPO_CFG(rollouts=32, learning_epochs=2, mini_batches=4, learning_rate=3e-4)
    cfg.experiment.write_interval = 0
    cfg.experiment.checkpoint_interval = 0
    agent = skrl_ppo.PPO(models=models, memory=memory, observation_space=env.observation_space, action_space=env.action_space,
                         device=env.device, cfg=cfg)
    before = [p.detach().clone() for p in models["policy"].parameters()]
    trainer_cfg = {"timesteps": 192, "headless": True, "disable_progressbar": True, "close_environment_at_exit": False}
    SequentialTrainer(env=env, agents=agent, cfg=trainer_cfg).train()  # 3,072 environment steps
    after = list(models["policy"].parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))  # the updates ran
    assert all(torch.isfinite(p).all() for p in after)
