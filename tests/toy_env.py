"""A tiny batched environment with the interface of :class:`nutruck.learning.env.TruckEnv`, for the PPO tests.

"Drive forward to a target": each of B slots is a point on a line with a speed v (m/s, kept in [0, V_MAX]) and a
goal distance g (m, drawn in [G_MIN, G_MAX]). Action dimension 0 in [-1, 1] is an acceleration of ``2 a`` m/s^2
(the other dimensions are ignored); one step is DT s. The reward is CaRL-like route progress,
``100 * (min(x', g) - min(x, g)) / g``, so a whole route is worth 100. An episode terminates when the goal is
reached and is truncated after T_MAX steps; done slots reset on the same step (their returned observation is
the next episode's first). A random policy (mean acceleration 0) reaches about half of the route in T_MAX
steps; accelerating flat out reaches every goal in about 18 steps.

``state_dict`` holds the sampler's generator and, with ``restore_episodes=True``, the whole batch state, so a
trainer can resume every running episode exactly (``resumes_episodes``); with False it behaves as TruckEnv is
specified to: after ``load_state_dict`` the running episodes are lost and ``reset()`` starts new ones.
"""

from __future__ import annotations

import torch

DT = 0.5
V_MAX = 15.0
G_MIN, G_MAX = 40.0, 80.0
T_MAX = 30


class ToyDriveEnv:
    """B independent 1-D driving tasks as tensors on ``device``; see the module docstring.

    Args:
        num_envs: B.
        action_dim: the action width (only dimension 0 acts).
        obs_kind: "vector" (measurements (4,), vector (6,), value (4,)) or "raster" (a (9, 256, 256) uint8 image
            whose channel 0 has a bar as long as the progress, plus measurements and value).
        device: the tensor device.
        restore_episodes: whether ``load_state_dict`` restores the running episodes too.
    """

    def __init__(self, num_envs: int = 16, action_dim: int = 2, obs_kind: str = "vector", device: str | torch.device = "cpu",
                 restore_episodes: bool = True):
        self.num_envs = int(num_envs)
        self.action_dim = int(action_dim)
        self.pattern = {12: "A12", 4: "A4"}.get(self.action_dim, "A2-FRO")
        self.device = torch.device(device)
        self.obs_kind = obs_kind
        self.resumes_episodes = bool(restore_episodes)
        self.obs_shapes = {"measurements": (4,), "value": (4,)}
        if obs_kind == "raster":
            self.obs_shapes["raster"] = (9, 256, 256)
        else:
            self.obs_shapes["vector"] = (6,)
        self.obs_dtypes = {k: (torch.uint8 if k == "raster" else torch.float32) for k in self.obs_shapes}
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0)
        z = torch.zeros(self.num_envs, device=self.device)
        self.x, self.v, self.g, self.a_prev, self.ret = z.clone(), z.clone(), z.clone(), z.clone(), z.clone()
        self.t = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    def _start(self, mask: torch.Tensor) -> None:
        """New episodes in the slots of ``mask`` (B,) bool (the goal is drawn for every slot to keep the
        generator's stream independent of which slots reset)."""
        g = G_MIN + (G_MAX - G_MIN) * torch.rand(self.num_envs, generator=self.generator, device=self.device)
        self.g = torch.where(mask, g, self.g)
        for name in ("x", "v", "a_prev", "ret"):
            setattr(self, name, torch.where(mask, 0.0, getattr(self, name)))
        self.t = torch.where(mask, 0, self.t)

    def _obs(self) -> dict[str, torch.Tensor]:
        frac = (self.x / self.g).clamp(max=1.0)
        left = (self.g - self.x).clamp(min=0.0) / G_MAX
        tt = self.t.float() / T_MAX
        meas = torch.stack([self.v / V_MAX, frac, left, tt], dim=-1)
        obs = {"measurements": meas, "value": torch.stack([1.0 - tt, 1.0 - frac, torch.ones_like(tt), torch.ones_like(tt)], dim=-1)}
        if self.obs_kind == "raster":
            raster = torch.zeros(self.num_envs, 9, 256, 256, dtype=torch.uint8, device=self.device)
            cols = torch.arange(256, device=self.device)
            raster[:, 0] = torch.where(cols[None, :] < (frac * 256)[:, None], 255, 0).to(torch.uint8)[:, None, :]
            obs["raster"] = raster
        else:
            obs["vector"] = torch.cat([meas, self.a_prev[:, None], torch.ones_like(tt)[:, None]], dim=-1)
        return obs

    def reset(self, seed: int | None = None) -> dict[str, torch.Tensor]:
        """New episodes in every slot; ``seed`` reseeds the sampler. Returns the observations (B, *shape)."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self._start(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self._obs()

    def step(self, action: torch.Tensor):
        """One DT step of every slot; ``action`` (B, action_dim) in [-1, 1]. Returns obs, reward (B,), terminated
        (B,), truncated (B,), info (``episode_return``, ``episode_length``, ``progress``: the route fraction
        reached, meaningful where done)."""
        a = action[:, 0].clamp(-1.0, 1.0)
        self.v = (self.v + 2.0 * a * DT).clamp(0.0, V_MAX)
        x_new = self.x + self.v * DT
        reward = 100.0 * (torch.minimum(x_new, self.g) - torch.minimum(self.x, self.g)) / self.g
        self.x, self.a_prev = x_new, a
        self.t = self.t + 1
        self.ret = self.ret + reward
        terminated = self.x >= self.g
        truncated = ~terminated & (self.t >= T_MAX)
        done = terminated | truncated
        info = {"episode_return": self.ret.clone(), "episode_length": self.t.clone(), "progress": (self.x / self.g).clamp(max=1.0)}
        self._start(done)
        return self._obs(), reward, terminated, truncated, info

    def state_dict(self) -> dict:
        d = {"generator": self.generator.get_state()}
        if self.resumes_episodes:
            d["batch"] = {k: getattr(self, k).clone() for k in ("x", "v", "g", "a_prev", "ret", "t")}
        return d

    def load_state_dict(self, d: dict) -> None:
        self.generator.set_state(d["generator"])
        if self.resumes_episodes and "batch" in d:
            for k, v in d["batch"].items():
                setattr(self, k, v.clone().to(self.device))
