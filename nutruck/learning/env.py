"""nuTruck as a batched RL environment: B scenario slots step together over the closed-loop engine, each
starting a new window on its own when its episode ends.

It runs the engine itself (:class:`nutruck.sim.engine.Simulation` with ``resettable=True``): the same DET at
100 Hz, the same log-replayed agents, the same observation; the reward (:mod:`.reward`) is CaRL's; the
observations are :mod:`nutruck.features`' (vectorised; CaRL's raster).  Interface, all batched tensors on the
environment's device::

    env = TruckEnv(scenarios, num_envs=256, pattern="A2-FRO", obs="vector", challenge="static", seed=0)
    obs = env.reset()                                       # dict of (B, ...) tensors, env.obs_shapes
    obs, reward, terminated, truncated, info = env.step(a)  # a (B, k) in [-1, 1]

Episodes end on termination (CaRL's hard constraints: a collision with a moving agent, leaving the drivable
area; or a failed simulation) or truncation (the window's end); a slot that ended is restarted at once (its
``obs`` is already the new episode's first, "same-step" auto-reset) and ``info`` holds the finished
episodes' return, length and route completion.  Windows are drawn by a seeded sampler from the scenarios:
a scene at random, then (``random_start``) a start at random among the log samples where the recorded ego is
valid for at least ``min_steps`` more steps, for up to ``window_steps`` steps.  See ``docs/learning.md``.
"""

from __future__ import annotations

import numpy as np
import torch

from ..datatypes.interfaces import ActionPlanner
from ..features.builder import OBS_KINDS, ObservationBuilder
from ..features.lanes import current_lane
from ..features.route import project
from ..scenario.batch import WindowSource, collate, put_rows
from ..scenario.schema import HISTORY_STEPS, SIM_STEPS
from ..sim.engine import Simulation
from ..vehicle.actions import ACTION_DIMS, expand_action, scale_action
from ..vehicle.params import DETParams, load_params
from .reward import CaRLReward, RewardConfig, ego_geometry, route_completion

ENV_CHALLENGES = ("static", "nonreactive", "reactive")


class _GivenAction(ActionPlanner):
    """The action planner of the environment's simulation: the environment gives each step's action to
    :meth:`Simulation.step` itself."""

    def __init__(self, pattern: str):
        self.pattern = pattern

    def act(self, obs):
        raise RuntimeError("the environment passes its actions to Simulation.step")


class WindowSampler:
    """Draws ``(scene, start, steps)`` windows from a pool of scenarios, seeded (its state is :attr:`generator`)."""

    def __init__(self, pool, window_steps: int, min_steps: int, random_start: bool, seed: int):
        self.window_steps, self.random_start = window_steps, random_start
        self.generator = torch.Generator().manual_seed(seed)
        valid = pool.ego_valid.cpu().numpy()
        T = valid.shape[1]
        n = pool.num_steps.cpu().numpy()
        # run[b, s]: valid samples from s on without a gap (0 where s is invalid)
        run = np.zeros_like(valid, dtype=np.int64)
        nxt = np.zeros(valid.shape[0], dtype=np.int64)
        for s in range(T - 1, -1, -1):
            nxt = np.where(valid[:, s] & (s < n), nxt + 1, 0)
            run[:, s] = nxt
        self.run = torch.from_numpy(run)
        if random_start:
            self.starts = self.run > min_steps  # (P, T): a start with at least min_steps steps after it
        else:
            start = pool.sim_start.cpu()
            self.starts = torch.zeros_like(self.run, dtype=torch.bool)
            self.starts[torch.arange(len(start)), start] = True
        self.scenes = torch.nonzero(self.starts.any(1)).flatten()
        if self.scenes.numel() == 0:
            raise ValueError(f"no scenario has a window of at least {min_steps} steps with a valid recorded ego")
        self.own_steps = pool.sim_steps.cpu()

    def draw(self, count: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``count`` windows: pool rows, start log indices, planner steps (each ``(count,)`` long, CPU)."""
        g = self.generator
        scene = self.scenes[torch.randint(len(self.scenes), (count,), generator=g)]
        start = torch.multinomial(self.starts[scene].float(), 1, generator=g)[:, 0]
        if self.random_start:
            steps = (self.run[scene, start] - 1).clamp_max(self.window_steps)
        else:
            steps = self.own_steps[scene].clamp_max(self.window_steps)
        return scene, start, steps


class TruckEnv:
    """The batched environment (module docstring).  ``scenarios``: a list of
    :class:`~nutruck.scenario.schema.Scenario` (collated once into the pool); ``pattern``: ``A12``, ``A4``,
    ``A2-FRO`` or ``A2-RWL``; ``obs``: ``vector`` or ``raster``; ``challenge``: ``static``, ``nonreactive`` or
    ``reactive`` (the benchmark's IDM agents, rebuilt for each restarted slot's window)."""

    def __init__(self, scenarios, num_envs: int = 64, pattern: str = "A2-FRO", obs: str = "vector", challenge: str = "static",
                 seed: int = 0, device: str | torch.device = "cpu", window_steps: int = SIM_STEPS, min_steps: int = 30,
                 random_start: bool = True, reward: RewardConfig | None = None, det_params: DETParams | None = None,
                 final_obs: bool = False, max_points: int = 32):
        if pattern not in ACTION_DIMS:
            raise ValueError(f"unknown action pattern {pattern!r}; expected one of {sorted(ACTION_DIMS)}")
        if obs not in OBS_KINDS:
            raise ValueError(f"unknown observation {obs!r}; expected one of {', '.join(OBS_KINDS)}")
        if challenge not in ENV_CHALLENGES:
            raise ValueError(f"the training environment runs the challenges {', '.join(ENV_CHALLENGES)}; got {challenge!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if not scenarios:
            raise ValueError("the environment needs at least one scenario")
        self.num_envs, self.pattern, self.obs_kind, self.challenge = num_envs, pattern, obs, challenge
        self.action_dim = ACTION_DIMS[pattern]
        self.device = torch.device(device)
        self.window_steps = window_steps
        self.final_obs = final_obs
        # the map at up to max_points vertices per lane (128 in the benchmark): the reward's lane distances and
        # the observation are then within about a centimetre, and each step tests a quarter of the segments
        self.pool = collate(list(scenarios), device=self.device, max_points=max_points)
        self.sampler = WindowSampler(self.pool, window_steps, min_steps, random_start, seed)
        self.windows = WindowSource(self.pool, HISTORY_STEPS, HISTORY_STEPS + window_steps + 1)
        self._given = _GivenAction(pattern)
        self._det_params = det_params
        self.reward_config = reward or RewardConfig()
        self.sim: Simulation | None = None
        p = det_params or load_params()  # the shipped det_params.yaml
        self.builder = ObservationBuilder(obs, self.action_dim, p.mass * p.gravity / 6)
        self.builder.prepare(self.pool)
        self.obs_shapes, self.obs_dtypes = self.builder.shapes, self.builder.dtypes

    # ----- windows -------------------------------------------------------------------------------------------
    def _windows(self, count: int):
        scene, start, steps = self.sampler.draw(count)
        return scene.to(self.device), start.to(self.device), self._take(scene, start, steps)

    @property
    def _reads_pool(self) -> bool:
        """The slots read the replayed agents' samples from the pool's time-major table (a restart copies none, the
        windows carry none); not reactive, whose IDM agents start from the windows' tracks and edit them."""
        return self.challenge != "reactive"

    def _take(self, scene: torch.Tensor, start: torch.Tensor, steps: torch.Tensor):
        """The windows' batch (without the agents' samples where :attr:`_reads_pool`)."""
        return self.windows.take(scene, start, steps, agents=not self._reads_pool)

    def _track_base(self, scene: torch.Tensor, start: torch.Tensor) -> torch.Tensor | None:
        """Each window's first row in the pool's time-major table where :attr:`_reads_pool`, else None."""
        return self.windows.track_base(scene, start) if self._reads_pool else None

    def _paths(self, sim: Simulation, rows: torch.Tensor):
        return self.builder.paths(sim.expert["xy"][rows], sim.expert["valid"][rows], sim.batch.sim_start[rows], sim.steps[rows],
                                  self.window_steps + 1)

    def reset(self, seed: int | None = None) -> dict[str, torch.Tensor]:
        """Start a new episode in every slot (``seed`` reseeds the window sampler)."""
        if seed is not None:
            self.sampler.generator.manual_seed(seed)
        B = self.num_envs
        self.scene, self.start, batch = self._windows(B)
        self._build(batch)
        return self._observe()

    def _build(self, batch) -> None:
        """A new simulation of the slots' windows ``batch``, every slot at its first step."""
        B = self.num_envs
        source = (self.windows.time_major(), self._track_base(self.scene, self.start)) if self._reads_pool else None
        self.sim = Simulation(batch, self._given, None, self.challenge, "det", det_params=self._det_params, horizon=self.window_steps,
                              resettable=True, track_source=source)
        f = dict(dtype=self.sim.dtype, device=self.device)
        self.path = self._paths(self.sim, torch.arange(B, device=self.device))
        self.reward = CaRLReward(B, self.device, self.sim.dtype, self.reward_config)
        self.reward.reset(torch.arange(B, device=self.device), route_completion(self.sim.ego_xy[:, self.sim.K], self.path))
        self.last_action = torch.zeros(B, self.action_dim, **f)
        self.prev_steer = torch.zeros(B, **f)
        self.episode_return = torch.zeros(B, **f)
        self.episode_length = torch.zeros(B, dtype=torch.long, device=self.device)

    def _observe(self, obs=None, lane=None, arc=None) -> dict[str, torch.Tensor]:
        sim = self.sim
        obs = obs if obs is not None else sim.observe(agent_history=False)
        return self.builder(obs, self.last_action, self.prev_steer, self.reward.value_inputs(sim), self.path, lane=lane, rows=self.scene,
                            arc=arc)

    # ----- one step ------------------------------------------------------------------------------------------
    def step(self, action: torch.Tensor):
        """Apply ``action`` ``(B, k)`` in ``[-1, 1]`` for 0.1 s.  Returns ``obs, reward (B,), terminated (B,),
        truncated (B,), info``."""
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        sim = self.sim
        a = torch.as_tensor(action, device=self.device)
        if a.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"action of shape {tuple(a.shape)}, expected ({self.num_envs}, {self.action_dim})")
        a = a.to(sim.dtype)
        bad = ~torch.isfinite(a).all(-1)
        a = torch.where(bad[:, None], torch.zeros_like(a), a).clamp(-1.0, 1.0)
        p = sim.veh.params
        self.prev_steer = sim.u_prev[:, 6:8].mean(-1)
        sim.step(scale_action(self.pattern, a, p.torque_drive_max, p.torque_brake_max))
        self.last_action = a
        obs = sim.observe(agent_history=False)
        # one lane-polygon test of the ego's corners and centre and the recorded ego's centre, one projection on
        # the path: the reward and the observation share them
        geometry = ego_geometry(obs, sim)
        lane = current_lane(obs.batch, obs.ego_xy, obs.ego_heading, inside=geometry.center_in_lanes)
        arc = project(obs.ego_xy, self.path[0])
        reward, terminated, parts = self.reward(sim, obs, lane, self.path, geometry, arc)
        terminated = terminated | bad  # a non-finite action ends its episode, with no reward (its step drove a zero action)
        reward = torch.where(bad, torch.zeros_like(reward), reward)
        truncated = (sim.t >= sim.steps) & ~terminated
        done = terminated | truncated
        self.episode_return += reward
        self.episode_length += 1
        info = {"episode_return": self.episode_return.clone(), "episode_length": self.episode_length.clone(),
                "route_completion": parts["route_completion"], "collision": parts["collision"], "off_road": parts["off_road"],
                "done": done, "reward_parts": parts}
        if self.final_obs and bool(done.any()):
            info["final_obs"] = self._observe(obs, lane, arc)
        if bool(done.any()):
            rows = done.nonzero().flatten()
            arc[rows], windows = self._restart(rows)
            obs = sim.refresh_observation(obs, rows)  # the restarted slots' first observation (the others' unchanged)
            if self.obs_kind == "vector":  # the current lane changes only in the restarted slots (on their windows' lanes)
                lane.put(rows, current_lane(windows, obs.ego_xy[rows], obs.ego_heading[rows]))
            out = self._observe(obs, lane, arc)
        else:
            out = self._observe(obs, lane, arc)
        return out, reward.float(), terminated, truncated, info

    def _restart(self, rows: torch.Tensor):
        """New windows in the slots ``rows``; returns the ego's projection on each new path ``(R,)`` (m) and the
        windows' batch (``R`` rows)."""
        scene, start, windows = self._windows(rows.numel())
        sim = self.sim
        sim.reset_rows(rows, windows, self._track_base(scene, start))
        self.scene[rows] = scene
        self.start[rows] = start
        pts, ok, cum = self._paths(sim, rows)
        for dst, src in zip(self.path, (pts, ok, cum)):
            put_rows(dst, rows, src)
        xy0 = sim.ego_xy[rows, sim.K]
        arc = project(xy0, pts)
        self.reward.reset(rows, route_completion(xy0, (pts, ok, cum), arc))
        self.last_action[rows] = 0.0
        self.prev_steer[rows] = 0.0
        self.episode_return[rows] = 0.0
        self.episode_length[rows] = 0
        return arc, windows

    # ----- resume --------------------------------------------------------------------------------------------
    @property
    def resumes_episodes(self) -> bool:
        """:meth:`load_state_dict` restores every running episode exactly (the trainer then continues bit for bit),
        in every challenge (reactive: the IDM agents' state with them)."""
        return True

    _ENV_STATE = ("scene", "start", "last_action", "prev_steer", "episode_return", "episode_length")
    _REWARD_STATE = ("rc", "ttc_failed", "comfort_bad")

    def state_dict(self) -> dict:
        """The sampler's state and, after :meth:`reset`, every slot's episode: its window (scene, start, steps) and
        the simulation's, the reward's and the environment's per-slot state (the windows' log samples are not
        stored: :meth:`load_state_dict` cuts them from the pool again); reactive, the IDM agents' state too
        (:meth:`~nutruck.agents.idm.IDMAgents.state_dict`: their paths and the samples they wrote)."""
        d = {"sampler": self.sampler.generator.get_state()}
        if self.sim is not None and self.resumes_episodes:
            sim = self.sim
            d["sim"] = {name: getattr(sim, name).clone() for name in Simulation._ROW_STATE}
            d["sim_meta"] = {"k": sim.k, "lockstep": sim._lockstep, "failure": list(sim.failure)}
            d["reward"] = {name: getattr(self.reward, name).clone() for name in self._REWARD_STATE}
            d["env"] = {name: getattr(self, name).clone() for name in self._ENV_STATE}
            if sim.idm is not None:
                d["idm"] = sim.idm.state_dict()
        return d

    def load_state_dict(self, state: dict) -> None:
        self.sampler.generator.set_state(state["sampler"])
        if "sim" not in state:
            return
        env, dev = state["env"], self.device
        windows = self._take(env["scene"].to(dev), env["start"].to(dev), state["sim"]["steps"].to(dev))
        self.scene, self.start = env["scene"].to(dev).clone(), env["start"].to(dev).clone()  # (_build reads them)
        self._build(windows)  # the windows' samples, placement and replay, as they were built
        sim = self.sim
        for name, value in state["sim"].items():
            getattr(sim, name).copy_(value.to(dev))
        sim.k, sim._lockstep, sim.failure = state["sim_meta"]["k"], state["sim_meta"]["lockstep"], list(state["sim_meta"]["failure"])
        for name, value in state["reward"].items():
            setattr(self.reward, name, value.to(dev).clone())
        for name, value in env.items():
            setattr(self, name, value.to(dev).clone())
        if sim.idm is not None:
            sim.idm.load_state_dict(state["idm"])


def expanded(pattern: str, action: torch.Tensor, params: DETParams) -> torch.Tensor:
    """The 12 wheel controls ``(B, 12)`` a normalised ``action`` ``(B, k)`` commands (before the actuator limits)."""
    return expand_action(pattern, scale_action(pattern, action, params.torque_drive_max, params.torque_brake_max))
