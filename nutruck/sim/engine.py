"""The batched closed-loop simulator: B scenarios in lockstep, planner and controller at 10 Hz, the truck at 100 Hz.

One planner step k (``0 <= k < N``, N the longest window of the batch):

1. :meth:`Simulation.observe` builds the :class:`~nutruck.datatypes.interfaces.Observation` of sample k;
2. the planner returns poses (then the controller a control) or an action (expanded through its pattern);
3. the vehicle advances one 0.1 s interval (DET: ``substeps`` Euler substeps with the control ramped
   from the previous command; car: one kinematic-bicycle step), or is set onto the log (log playback);
4. the agents move to sample k + 1 (log replay, or the IDM agents from the states at sample k).

A scenario runs while ``k < sim_steps[b]`` and it has not failed; after that it is frozen (its state no
longer changes) and its samples are masked out (``sample_valid``, ``substep_valid``).  A non-finite plan,
control or vehicle state fails only that scenario, with the reason in ``history.failure[b]``.

Everything is a tensor over the batch; the only Python loop is over planner steps.  See
``docs/simulation.md`` for the timing, the placement of the truck on the recorded pose and the challenges.

**Per-slot episodes** (``resettable=True``, what the training environment :mod:`nutruck.learning.env` runs):
every scenario slot keeps its own step ``t[b]`` and :meth:`Simulation.reset_rows` starts new windows in some
slots while the others run on.  The new windows' state is built by the same constructor (a simulation of
just those rows), then copied into the slots (the reactive IDM agents: :meth:`IDMAgents.replace_rows
<nutruck.agents.idm.IDMAgents.replace_rows>`); buffers are sized by ``horizon``.  Only action planners (no
controller) run this way so far, in all three challenges.
"""

from __future__ import annotations

import math
from dataclasses import fields

import torch

from ..agents.idm import IDMAgents
from ..agents.replay import AgentTracks, lazy_zeros, replay_agents, window_index
from ..control.log_playback import LogPlaybackController
from ..datatypes import CHALLENGES
from ..datatypes.history import SimHistory
from ..datatypes.interfaces import MIN_HORIZON, ActionPlanner, Controller, Observation, TrajectoryPlanner
from ..datatypes.placement import log_offset, log_yaw_rate, place_on_log
from ..planning.expert import ExpertPlanner
from ..scenario.batch import ScenarioBatch, assign_rows, put_rows
from ..scenario.schema import DT, HISTORY_STEPS
from ..vehicle.actions import expand_action
from .vehicles import DETVehicle, make_vehicle

_TRACK_FIELDS = ("xy", "heading", "vel", "size", "valid")

STANDSTILL_SPEED = 0.3
"""m/s: below this recorded speed the initial yaw rate and lateral velocity are set to 0 (heading jitter
of a standing car is not a rotation)."""


class Simulation:
    """The state of one batched closed-loop run; :func:`simulate` drives it from start to end.

    Kept as an object (rather than a single function) so that a training environment can step it:
    ``sim = Simulation(...); while not sim.done: sim.step()``; ``sim.history()`` at any time.
    """

    def __init__(self, batch: ScenarioBatch, planner, controller=None, challenge: str = "nonreactive", vehicle: str = "det",
                 det_params=None, car_params=None, fast: bool = True, horizon: int | None = None, resettable: bool = False,
                 _reset_components: bool = True, _for_rows: bool = False, track_source: tuple[dict, torch.Tensor] | None = None):
        if challenge not in CHALLENGES:
            raise ValueError(f"unknown challenge {challenge!r}; expected one of {', '.join(CHALLENGES)}")
        if not isinstance(planner, (TrajectoryPlanner, ActionPlanner)):
            raise TypeError(f"planner must be a TrajectoryPlanner or an ActionPlanner, got {type(planner).__name__}")
        if isinstance(planner, ActionPlanner) and vehicle != "det":
            raise ValueError("an action planner drives the DET through an action pattern; vehicle must be 'det'")
        if isinstance(planner, TrajectoryPlanner) and controller is None:
            raise ValueError(f"the trajectory planner {type(planner).__name__} needs a controller (nutruck.control.CONTROLLERS)")
        if isinstance(planner, ActionPlanner) and controller is not None:
            raise ValueError(f"the action planner {type(planner).__name__} drives the wheels itself; pass no controller")
        if controller is not None and not isinstance(controller, Controller):
            raise TypeError(f"controller must be a Controller, got {type(controller).__name__}")
        if controller is not None and getattr(controller, "vehicle", None) not in (None, vehicle):
            raise ValueError(f"controller {type(controller).__name__} is for vehicle {controller.vehicle!r}, not {vehicle!r}")
        if resettable and not isinstance(planner, ActionPlanner):
            raise NotImplementedError("per-slot episodes (resettable=True) run action planners; trajectory planners with "
                                      "controllers keep one clock per batch (nutruck.sim.engine)")
        self.batch, self.planner, self.controller = batch, planner, controller
        self.resettable = resettable
        self.challenge, self.vehicle_name = challenge, vehicle
        self.veh = make_vehicle(vehicle, det_params, car_params, fast=fast)
        self.playback = bool(controller is not None and controller.plays_back_log)

        ref = batch.ego_xy
        self.dtype, self.device = ref.dtype, ref.device
        B = batch.batch_size
        self.B, self.K = B, HISTORY_STEPS
        N = int(batch.sim_steps.max().item()) if B else 0
        if horizon is not None:
            if N > horizon:
                raise ValueError(f"a window of {N} steps does not fit the simulation's horizon of {horizon} steps")
            N = int(horizon)
        self.N = N
        self.S = S = self.veh.substeps
        self.steps = batch.sim_steps.to(self.device)
        self.k = 0
        self.t = torch.zeros(B, dtype=torch.long, device=self.device)
        """``(B,)`` each slot's own planner step (equal to ``k`` everywhere until :meth:`reset_rows` runs)."""
        self._lockstep = True
        self._rows = torch.arange(B, device=self.device)
        self._window_k, self._window = -1, None  # (k < steps) of step _window_k
        self._slot_obs = None  # the last observe's Observation where gathered per slot without history
        f = dict(dtype=self.dtype, device=self.device)
        self._ego_size = torch.tensor([self.veh.length, self.veh.width, self.veh.height], **f).expand(B, 3)
        self._rear_axle_to_center = torch.full((B,), self.veh.rear_axle_to_center, **f)
        # the lights as rows of a (B * T, L) table: a step picks B rows (index_select) instead of a (B, L)
        # advanced-index gather
        T_tl, L_tl = batch.lane_traffic_light.shape[1:]
        self._tl_rows = batch.lane_traffic_light.reshape(B * T_tl, L_tl)
        self._tl_base = torch.arange(B, device=self.device) * T_tl

        # the recorded ego placed with the simulated ego's footprint, over the whole log
        self.expert = place_on_log(batch, log_offset(batch, vehicle, getattr(self.veh.params, "rear_axle_to_center", 0.0)))
        index, inside = window_index(batch, N + 1, self.K)  # (B, K + N + 1)
        self.buf_index, self.buf_inside = index, inside
        b = torch.arange(B, device=self.device)[:, None]
        ego_valid = self.expert["valid"][b, index] & inside
        m = ego_valid[..., None]
        self.ego_xy = torch.where(m, self.expert["xy"][b, index], torch.zeros(2, **f))
        self.ego_heading = torch.where(ego_valid, self.expert["heading"][b, index], torch.zeros((), **f))
        self.ego_vel = torch.where(m, self.expert["vel"][b, index], torch.zeros(2, **f))
        self.ego_yaw_rate = torch.where(ego_valid, self.expert["yaw_rate"][b, index], torch.zeros((), **f))
        self.ego_accel = torch.zeros(B, self.K + N + 1, 2, **f)
        self.ego_valid = ego_valid.clone()
        self.ego_valid[:, self.K + 1 :] = False

        # the initial state: the logged ego at the window's first sample
        self.failed = torch.zeros(B, dtype=torch.bool, device=self.device)
        self.failure = [""] * B
        start_ok = ego_valid[:, self.K]
        for i in torch.nonzero(~start_ok).flatten().tolist():
            self._fail_one(i, "recorded ego is not valid at the window's first sample")
        xy0, h0, v0, w0 = self.ego_xy[:, self.K], self.ego_heading[:, self.K], self.ego_vel[:, self.K], self.ego_yaw_rate[:, self.K]
        truck_start = vehicle == "det" and not self.playback
        if truck_start:
            v0, w0 = self._robust_start(v0, w0)
        moving = (torch.linalg.norm(v0, dim=-1) > STANDSTILL_SPEED) | (not truck_start)  # the car starts as nuPlan's
        w0 = torch.where(moving, w0, torch.zeros_like(w0))
        v0 = torch.where(moving[:, None], v0, torch.zeros_like(v0))
        init = self.veh.state_from_pose if self.playback else self.veh.initial_state  # playback: the log's curvature too
        self.state = init(xy0, h0, v0, w0)
        self.u_prev = torch.zeros(B, self.veh.control_dim, **f)
        self.vehicle_state = torch.zeros(B, N + 1, self.state.shape[-1], **f)
        self.vehicle_state[:, 0] = self.state
        self.control = torch.zeros(B, N, self.veh.control_dim, **f)
        self.plan = None  # (B, N, H, 3), allocated at the first plan
        self.ltr = torch.zeros(B, N * S, **f)
        self.wheel_load = lazy_zeros((B, N * S, 6), self.ego_xy)
        self.substep_valid = torch.zeros(B, N * S, dtype=torch.bool, device=self.device)
        self.sample_valid = torch.zeros(B, N + 1, dtype=torch.bool, device=self.device)
        self.sample_valid[:, 0] = ~self.failed
        # the acceleration the ego has as the window starts: the recorded one (every tracker sees it at step 0,
        # and the car starts from it, as nuPlan's does); the truck's own replaces it in the history's first
        # sample once its first command is known (step)
        acc0 = self._log_accel(self.K)
        if self.playback:  # keep the placed log's exact pose and velocity at sample 0 too
            self.ego_accel[:, self.K] = acc0 if vehicle == "car" else torch.zeros(B, 2, **f)  # parity: see _log_accel
        else:
            if vehicle == "car":
                self.state = torch.cat([self.state[:, :5], acc0[:, :1]], -1)
                self.vehicle_state[:, 0] = self.state
            self._write_ego(0, self.state, acc0, torch.ones(B, dtype=torch.bool, device=self.device))

        # agents: the log replayed; none over the window (static); IDM agents that own the tracks (reactive)
        # IDM edits the tracks in place, and reset_rows writes into them: copies, except where the batch holds just the
        # window (window_rows: the tracks are then views of the whole time axis, and the batch's rows move with them)
        # per-slot episodes read one sample per slot each step: a time-major table makes that a row copy.  Each
        # slot's sample j is row _tm_base[b] + j of the flattened (rows, A, ...) tables _tm: the simulation's own
        # time-major copy of its tracks (base b J); or, with track_source (the replay of a pool's samples, not
        # reactive), the pool's time-major padded samples (WindowSource.time_major) at each window's first row,
        # read in place: the simulation then holds no agent samples of its own (its batch may hold none either,
        # WindowSource.take(agents=False)), and a restart copies none (a simulation built only to be copied into
        # another's slots, _for_rows, has no time-major copy)
        self._tm = self._tm_base = None
        self._tracks_tm = None
        self._pool_tracks = track_source is not None and resettable and challenge != "reactive"
        self._tracks = None
        if not self._pool_tracks:
            windowed = bool((batch.sim_start == self.K).all()) and batch.ego_xy.shape[1] == self.K + N + 1
            self._tracks = replay_agents(batch, N + 1, self.K, copy=challenge == "reactive" or (resettable and not windowed))
        self.idm = None
        if challenge == "static" and not self._pool_tracks:  # (the pool's reads apply the rule themselves)
            self._tracks.valid[:, :, self.K :] = False
        elif challenge == "reactive":
            self.idm = IDMAgents(batch, self._tracks, N, self.ego_xy[:, self.K], self.ego_heading[:, self.K], self.ego_size)
        if self._pool_tracks:
            tables, base = track_source
            self._track_tables = tables  # (what reset_rows's simulation of the new windows reads too)
            self._tm = {name: tables[name].flatten(0, 1) for name in _TRACK_FIELDS}
            self._tm_base = base.to(self.device).long().clone()
        elif resettable and not _for_rows:
            self._tracks_tm = {name: getattr(self.tracks, name).movedim(2, 1).contiguous() for name in _TRACK_FIELDS}
            self._tm = {name: v.flatten(0, 1) for name, v in self._tracks_tm.items()}
            self._tm_base = torch.arange(B, device=self.device) * (self.K + N + 1)
        # the track fields that are views of the batch's (the windowed replay): reset_rows's assign_rows writes them
        self._track_views = set() if self._pool_tracks else {
            name for name in (*_TRACK_FIELDS, "type") if _same_memory(getattr(self._tracks, name), getattr(batch, f"agent_{name}"))}
        if self.idm is not None and resettable:
            self.idm.mirror = self._tracks_tm  # the IDM agents write each new sample into the time-major copy too

        if _reset_components:
            self.planner.reset(batch)
            if self.controller is not None:
                self.controller.reset(batch)

    def _robust_start(self, v0: torch.Tensor, w0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The truck's initial velocity ``(B, 2)`` and yaw rate ``(B,)`` with the yaw rate measured over
        +-0.3 s (:func:`~nutruck.datatypes.placement.log_yaw_rate` with ``span=3``) and the recorded velocity moved
        rigidly to the truck's box centre with it (``v + w x r``)."""
        batch, b = self.batch, torch.arange(self.B, device=self.device)
        w = log_yaw_rate(batch.ego_heading, batch.ego_valid, span=3)[b, batch.sim_start]
        r = self.ego_xy[:, self.K] - batch.ego_xy[b, batch.sim_start]  # recorded centre -> truck centre
        perp = torch.stack([-r[:, 1], r[:, 0]], -1)  # z x r
        return v0 + (w - w0)[:, None] * perp, w

    @property
    def tracks(self) -> AgentTracks:
        """The agents over each slot's buffer samples (:class:`~nutruck.agents.replay.AgentTracks`).  With a
        ``track_source`` the simulation holds none: they are gathered from the pool's table (a copy, for the
        record; the steps read one sample per slot)."""
        if not self._pool_tracks:
            return self._tracks
        J = self.K + self.N + 1
        rows = (self._tm_base[:, None] + torch.arange(J, device=self.device)).flatten()
        out = {name: self._tm[name].index_select(0, rows).view(self.B, J, *self._tm[name].shape[1:]).movedim(1, 2)
               for name in _TRACK_FIELDS}
        if self.challenge == "static":  # the replay's rule: no agent from sample K on
            out["valid"][:, :, self.K :] = False
        return AgentTracks(**out, type=self.batch.agent_type, history=self.K)

    # ----- records ---------------------------------------------------------------------------------------
    def _fail_one(self, i: int, reason: str) -> None:
        if not self.failed[i]:
            self.failed[i] = True
            self.failure[i] = reason

    def _fail(self, bad: torch.Tensor, reason: str) -> None:
        """Mark the running scenarios where ``bad`` ``(B,)`` as failed with ``reason``."""
        new = bad & self.active
        if bool(new.any()):
            for i in torch.nonzero(new).flatten().tolist():
                self._fail_one(i, reason)

    def _write_ego(self, sample: int | torch.Tensor, state: torch.Tensor, accel: torch.Tensor, valid: torch.Tensor) -> None:
        """The ego's pose at window sample ``sample`` (an int, or ``(B,)`` per slot) from the vehicle ``state``."""
        p = self.veh.pose(state)
        j = (self._rows, self.K + sample) if isinstance(sample, torch.Tensor) else (slice(None), self.K + sample)
        self.ego_xy[j] = p["xy"]
        self.ego_heading[j] = p["heading"]
        self.ego_vel[j] = p["vel"]
        self.ego_yaw_rate[j] = p["yaw_rate"]
        self.ego_accel[j] = accel
        self.ego_valid[j] = valid

    def _at(self, offset: int = 0, limit: int | None = None):
        """The index of each slot's step ``t + offset`` into a per-step buffer: ``k + offset`` in lockstep (an int,
        so that the buffer is sliced), else ``(rows, t + offset)`` clamped to ``limit - 1`` (a slot past its window
        writes its frozen values there; :meth:`reset_rows` restarts it before they are read)."""
        if self._lockstep:
            return (slice(None), self.k + offset)
        i = self.t + offset
        return (self._rows, i.clamp_max(limit - 1) if limit is not None else i)

    @property
    def active(self) -> torch.Tensor:
        """``(B,)`` bool: inside its window and not failed, at the current step."""
        if not self._lockstep:
            return (self.t < self.steps) & ~self.failed
        if self._window_k != self.k:
            self._window_k, self._window = self.k, self.k < self.steps
        return self._window & ~self.failed

    @property
    def done(self) -> bool:
        if not self._lockstep:
            return False  # slots are restarted by reset_rows; the caller decides when to stop
        return self.k >= self.N or not bool(self.active.any())

    # ----- per-slot episodes ---------------------------------------------------------------------------------
    _ROW_STATE = ("steps", "buf_index", "buf_inside", "ego_xy", "ego_heading", "ego_vel", "ego_yaw_rate", "ego_accel",
                  "ego_valid", "failed", "state", "u_prev", "vehicle_state", "control", "ltr", "wheel_load", "substep_valid",
                  "sample_valid", "t")
    """The per-slot tensors (first dimension B) that :meth:`reset_rows` replaces; with ``expert``, ``tracks``,
    ``plan``, ``failure`` and the batch's rows."""

    def reset_rows(self, rows: torch.Tensor, windows: ScenarioBatch, track_base: torch.Tensor | None = None) -> None:
        """Start new windows in the slots ``rows`` (``(R,)`` long, distinct), the others running on: slot
        ``rows[i]`` takes scenario ``i`` of ``windows`` (a batch padded like this one, e.g. rows of the same
        pool: :func:`nutruck.scenario.batch.take_rows`) at its ``sim_start``, step 0.

        The new state is what the constructor builds for ``windows`` alone (the same placement, initial
        state and log replay; the IDM agents, their paths and pairs), copied into the slots.  Needs
        ``resettable=True``.  ``track_base`` ``(R,)`` long: with the constructor's ``track_source``, each window's
        first row in the source's tables (the slots then read their samples there; nothing is copied)."""
        if not self.resettable:
            raise RuntimeError("reset_rows needs a Simulation built with resettable=True")
        rows = rows.to(self.device)
        if rows.numel() == 0:
            return
        if windows.batch_size != rows.numel():
            raise ValueError(f"{rows.numel()} rows to reset but {windows.batch_size} windows")
        if self._pool_tracks and track_base is None:
            raise ValueError("a simulation over a track_source needs each new window's track_base")
        source = (self._track_tables, track_base) if self._pool_tracks else None
        fresh = Simulation(windows, self.planner, None, self.challenge, self.vehicle_name, fast=self.veh.model.fast
                           if isinstance(self.veh, DETVehicle) else True, horizon=self.N, resettable=True,
                           _reset_components=False, _for_rows=True, track_source=source,
                           det_params=getattr(self.veh, "params", None) if self.vehicle_name == "det" else None)
        for name in self._ROW_STATE:
            put_rows(getattr(self, name), rows, getattr(fresh, name))
        for key, value in self.expert.items():
            put_rows(value, rows, fresh.expert[key])
        if self._pool_tracks:  # the slots read their new windows' samples in the pool's table
            put_rows(self._tm_base, rows, track_base)
        else:
            for name in (*_TRACK_FIELDS, "type"):
                if name not in self._track_views:  # (the views of the batch's fields get their rows from assign_rows below)
                    put_rows(getattr(self._tracks, name), rows, getattr(fresh._tracks, name))
            for name, value in self._tracks_tm.items():
                put_rows(value, rows, getattr(fresh.tracks, name).movedim(2, 1))  # (R, A, J, ...) -> the slots' (R, J, A, ...)
        if self.idm is not None:  # the new windows' IDM agents (placed, with their paths and pairs) replace those rows'
            self.idm.replace_rows(rows, fresh.idm)
        if self.plan is not None:
            self.plan[rows] = 0.0
        for i, r in enumerate(rows.tolist()):
            self.failure[r] = fresh.failure[i]
        assign_rows(self.batch, rows, windows)
        self._tl_rows = self.batch.lane_traffic_light.reshape(self.B * self.batch.lane_traffic_light.shape[1], -1)
        self._lockstep = False

    # ----- one step ----------------------------------------------------------------------------------------
    def observe(self, agent_history: bool = True) -> Observation:
        """The observation of the current step.  ``agent_history=False`` (per-slot episodes only) leaves the agents'
        history out: ``agent_history_*`` then hold the current sample alone (``K' = 1``), which saves copying
        every track's last 2 s each step where the caller does not use them (the training environment)."""
        self._slot_obs = None
        if not self._lockstep or self._pool_tracks:  # (the pool's samples are read per slot, in lockstep too)
            obs = self._observe_slots(agent_history)
            self._slot_obs = obs if not agent_history and not self._lockstep else None  # what refresh_observation may update
            return obs
        k, K, j, tr = self.k, self.K, self.K + self.k, self.tracks
        batch = self.batch
        log_index = batch.sim_start + k
        T = batch.lane_traffic_light.shape[1]
        tl = self._tl_rows.index_select(0, log_index.clamp_max(T - 1) + self._tl_base)
        return Observation(
            step=k,
            time_s=torch.full((self.B,), k * DT, dtype=self.dtype, device=self.device),
            log_index=log_index,
            active=self.active,
            ego_xy=self.ego_xy[:, j], ego_heading=self.ego_heading[:, j], ego_vel=self.ego_vel[:, j],
            ego_accel=self.ego_accel[:, j], ego_yaw_rate=self.ego_yaw_rate[:, j],
            ego_size=self.ego_size, rear_axle_to_center=self.rear_axle_to_center,
            ego_history_xy=self.ego_xy[:, j - K : j + 1], ego_history_heading=self.ego_heading[:, j - K : j + 1],
            ego_history_vel=self.ego_vel[:, j - K : j + 1], ego_history_valid=self.ego_valid[:, j - K : j + 1],
            vehicle=self.vehicle_name, vehicle_params=self.veh.params,
            vehicle_state=self.state, control_prev=self.u_prev,
            agent_xy=tr.xy[:, :, j], agent_heading=tr.heading[:, :, j], agent_vel=tr.vel[:, :, j],
            agent_size=tr.size[:, :, j], agent_type=tr.type, agent_valid=tr.valid[:, :, j],
            agent_history_xy=tr.xy[:, :, j - K : j + 1], agent_history_heading=tr.heading[:, :, j - K : j + 1],
            agent_history_vel=tr.vel[:, :, j - K : j + 1], agent_history_valid=tr.valid[:, :, j - K : j + 1],
            traffic_light=tl, batch=batch,
            expert_xy=self.expert["xy"], expert_heading=self.expert["heading"], expert_vel=self.expert["vel"],
            expert_valid=self.expert["valid"],
            ego_ltr=self.ltr[:, k * self.S - 1] if k > 0 else self.ltr.new_zeros(self.B),
            ego_wheel_load=self.wheel_load[:, k * self.S - 1] if k > 0 else self.wheel_load.new_zeros(self.B, 6),
        )

    def refresh_observation(self, obs: Observation, rows: torch.Tensor) -> Observation:
        """The observation of the current step after :meth:`reset_rows` restarted the slots ``rows`` ``(R,)``, given
        ``obs``, the last :meth:`observe` ``(agent_history=False)`` before the restart: where ``obs`` was gathered per
        slot (not in lockstep, whose fields are views of the buffers), it is brought up to date in place, each field
        that the observation gathers per slot getting those rows anew (the fields that are the simulation's own
        buffers, the batch and the expert, already hold them), without gathering the other slots again; else a new
        :meth:`observe`.  The same values either way."""
        if obs is not self._slot_obs or self._lockstep:
            return self.observe(agent_history=False)
        sub = self._observe_slots(False, rows.to(self.device))
        for f in fields(obs):
            old, new = getattr(obs, f.name), getattr(sub, f.name)
            if isinstance(old, torch.Tensor) and new is not old:
                put_rows(old, rows, new)
        return obs

    def _observe_slots(self, agent_history: bool = True, rows: torch.Tensor | None = None) -> Observation:
        """:meth:`observe` with each slot at its own step ``t[b]`` (gathers instead of slices); ``rows``: only those
        slots' gathered fields (``(R, ...)``; the simulation's buffers whole), for :meth:`refresh_observation`."""
        K, batch = self.K, self.batch
        b, t = (self._rows, self.t) if rows is None else (rows, self.t[rows])
        j = self.K + t  # (B,)
        h = j[:, None] + torch.arange(-K, 1, device=self.device)  # (B, K + 1) the history's buffer samples
        base = self._tm_base[b]
        static_pool = self._pool_tracks and self.challenge == "static"  # the replay's rule: no agent from sample K on

        def now(name):  # (B, A, ...) at each slot's sample j: row base + j of the (rows, A, ...) table (one index_select)
            x = self._tm[name].index_select(0, base + j)
            return x & (j < K)[:, None] if name == "valid" and static_pool else x

        current = {name: now(name) for name in _TRACK_FIELDS}

        def hist(name):  # (B, A, K + 1, ...), or (B, A, 1, ...) (the current sample) without history
            if not agent_history:
                return current[name].unsqueeze(2)
            x = self._tm[name].index_select(0, (base[:, None] + h).flatten()).view(*h.shape, *self._tm[name].shape[1:])
            if name == "valid" and static_pool:
                x = x & (h < K)[..., None]
            return x.movedim(1, 2)

        log_index = (batch.sim_start if rows is None else batch.sim_start[rows]) + t
        T = batch.lane_traffic_light.shape[1]
        tl = self._tl_rows.index_select(0, log_index.clamp_max(T - 1) + self._tl_base[b])
        last = (t * self.S - 1).clamp(0, max(self.N * self.S - 1, 0))  # the previous interval's last substep
        return Observation(
            step=self.k,
            time_s=torch.full(t.shape, self.k * DT, dtype=self.dtype, device=self.device) if self._lockstep else t.to(self.dtype) * DT,
            log_index=log_index,
            active=self.active if rows is None else self.active[rows],
            ego_xy=self.ego_xy[b, j], ego_heading=self.ego_heading[b, j], ego_vel=self.ego_vel[b, j],
            ego_accel=self.ego_accel[b, j], ego_yaw_rate=self.ego_yaw_rate[b, j],
            ego_size=self.ego_size, rear_axle_to_center=self.rear_axle_to_center,
            ego_history_xy=self.ego_xy[b[:, None], h], ego_history_heading=self.ego_heading[b[:, None], h],
            ego_history_vel=self.ego_vel[b[:, None], h], ego_history_valid=self.ego_valid[b[:, None], h],
            vehicle=self.vehicle_name, vehicle_params=self.veh.params,
            vehicle_state=self.state, control_prev=self.u_prev,
            agent_xy=current["xy"], agent_heading=current["heading"], agent_vel=current["vel"],
            agent_size=current["size"], agent_type=batch.agent_type if self._pool_tracks else self._tracks.type,
            agent_valid=current["valid"],
            agent_history_xy=hist("xy"), agent_history_heading=hist("heading"),
            agent_history_vel=hist("vel"), agent_history_valid=hist("valid"),
            traffic_light=tl, batch=batch,
            expert_xy=self.expert["xy"], expert_heading=self.expert["heading"], expert_vel=self.expert["vel"],
            expert_valid=self.expert["valid"],
            ego_ltr=torch.where(t > 0, self.ltr[b, last], 0.0),
            ego_wheel_load=torch.where((t > 0)[:, None], self.wheel_load[b, last], 0.0),
        )

    @property
    def ego_size(self) -> torch.Tensor:
        return self._ego_size

    @property
    def rear_axle_to_center(self) -> torch.Tensor:
        return self._rear_axle_to_center

    def step(self, action: torch.Tensor | None = None) -> None:
        """Advance every running scenario by one planner step (0.1 s).  ``action`` ``(B, k)``: the action planner's
        action for this step, given by the caller (the training environment) instead of asked for (no
        observation is built)."""
        if self.done:
            return
        k, S, N = self.k, self.S, self.N
        active = self.active
        if action is not None:
            if not isinstance(self.planner, ActionPlanner):
                raise TypeError("an action can be given only to a simulation of an action planner")
            u = self._expand(action, k)
        else:
            u = self._decide(self.observe())
        first = self.t == 0  # (B,) slots at their window's first step (all of them at k = 0 in lockstep)
        any_first = k == 0 if self._lockstep else bool(first.any())
        if any_first and isinstance(self.veh, DETVehicle):
            # the truck starts in the steady state of its first command (no ramp up from zero torque and
            # straight wheels, no steering-rate limit on the first command)
            start = self.veh.model.clip_controls(u, u)
            self.u_prev = start if self._lockstep else torch.where(first[:, None], start, self.u_prev)
        if self.playback:
            nxt, applied, ltr, fz, acc = self._playback(k)
        else:
            r = self.veh.advance(self.state, self.u_prev, u, start_accel=any_first)
            nxt, applied, ltr, fz, acc = r.state, r.control, r.ltr, r.fz, r.accel
        if not _all_finite(nxt, acc):
            self._fail(~torch.isfinite(nxt).all(-1) | ~torch.isfinite(acc).all(-1), f"vehicle state became non-finite at step {k}")
        ok = active & ~self.failed
        self.state = torch.where(ok[:, None], nxt, self.state)
        self.u_prev = torch.where(ok[:, None], applied, self.u_prev)
        B = self.B
        self.vehicle_state[self._at(1, N + 1)] = self.state
        self.control[self._at(0, N)] = torch.where(ok[:, None], applied, 0.0)
        # non-finite loads (a failed scenario's) are recorded as 0
        self.ltr.view(B, N, S)[self._at(0, N)] = torch.where(ok[:, None], ltr.nan_to_num(0.0, 0.0, 0.0), 0.0)
        self.wheel_load.view(B, N, S, 6)[self._at(0, N)] = torch.where(ok[:, None, None], fz.nan_to_num(0.0, 0.0, 0.0), 0.0)
        self.substep_valid.view(B, N, S)[self._at(0, N)] = ok[:, None]
        prev = self._at(self.K, self.K + N + 1)  # the buffer sample of this step
        if any_first and not self.playback and r.accel_start is not None:
            # the first sample's acceleration is the truck's own at the start, not 0: a zero there would put
            # a spurious jerk into the comfort metrics
            at_start = ok if self._lockstep else ok & first
            self.ego_accel[prev] = torch.where(at_start[:, None], r.accel_start, self.ego_accel[prev])
        acc = torch.where(ok[:, None], acc, self.ego_accel[prev])
        if self.playback:  # the buffers already hold the placed log: keep its exact poses and velocities
            j = self.K + k + 1
            p = self.K + k
            for buf in (self.ego_xy, self.ego_heading, self.ego_vel, self.ego_yaw_rate):
                buf[:, j] = torch.where(ok.reshape(-1, *[1] * (buf.dim() - 2)), buf[:, j], buf[:, p])
            self.ego_accel[:, j] = acc
            self.ego_valid[:, j] = ok
        else:
            self._write_ego(k + 1 if self._lockstep else (self.t + 1).clamp_max(N), self.state, acc, ok)
        self.sample_valid[self._at(1, N + 1)] = ok
        if self.idm is not None:
            if self.resettable:  # each slot's agents at its own step (the same values as the slices until a reset)
                j = (self._rows, self.K + self.t)
                self.idm.step(self.t, self.ego_xy[j], self.ego_heading[j], self.ego_vel[j], self.active)
            else:
                j = self.K + k
                self.idm.step(k, self.ego_xy[:, j], self.ego_heading[:, j], self.ego_vel[:, j], self.active)
        self.k += 1
        self.t += 1

    def _decide(self, obs: Observation) -> torch.Tensor:
        """The control ``(B, C)`` for this step; records the plan; fails scenarios with non-finite output."""
        k = self.k
        active = obs.active
        if isinstance(self.planner, ActionPlanner):
            u = self._expand(self.planner.act(obs), k)
        else:
            plan = self.planner.plan(obs)
            if plan.dim() != 3 or plan.shape[0] != self.B or plan.shape[2] != 3:
                raise ValueError(f"{type(self.planner).__name__}.plan returned shape {tuple(plan.shape)}, expected ({self.B}, H, 3)")
            if self.plan is None:
                if plan.shape[1] < MIN_HORIZON:
                    raise ValueError(f"{type(self.planner).__name__}.plan returned {plan.shape[1]} poses; at least "
                                     f"{MIN_HORIZON} ({MIN_HORIZON * DT:g} s) are required")
                self.plan = lazy_zeros((self.B, self.N, plan.shape[1], 3), self.ego_xy)
            plan = plan.to(self.dtype)
            if not _all_finite(plan):
                bad = ~torch.isfinite(plan).reshape(self.B, -1).all(-1)
                self._fail(bad, f"planner returned non-finite trajectory at step {k}")
                hold = torch.cat([obs.ego_xy, obs.ego_heading[:, None]], -1)[:, None].expand_as(plan)
                plan = torch.where(bad[:, None, None], hold, plan)
            self.plan[self._at(0, self.N)] = torch.where((active & ~self.failed)[:, None, None], plan, 0.0)
            anchor = self.planner.anchor(obs).to(self.dtype)
            u = self.controller.control(obs, plan, anchor)
        u = u.to(self.dtype)
        if _all_finite(u):
            return u
        bad = ~torch.isfinite(u).all(-1)
        self._fail(bad, f"controller returned a non-finite control at step {k}")
        return torch.where(bad[:, None], self.u_prev, u)

    def _expand(self, a: torch.Tensor, k: int) -> torch.Tensor:
        """The 12 controls of the action ``a`` ``(B, k)``; a non-finite row fails its scenario (and drives nothing)."""
        bad = ~torch.isfinite(a).reshape(self.B, -1).all(-1)
        self._fail(bad, f"action planner returned a non-finite action at step {k}")
        return expand_action(self.planner.pattern, torch.where(bad[:, None], torch.zeros_like(a), a))

    def _playback(self, k: int):
        """Log playback: the next state is the recorded ego (placed with the simulated footprint) at k + 1.

        The control is estimated from consecutive states (car: acceleration and steering rate; DET: zeros).
        LTR and wheel loads are not computed (zeros): nothing integrates the dynamics here.
        """
        j = self.K + k + 1
        nxt = self.veh.state_from_pose(self.ego_xy[:, j], self.ego_heading[:, j], self.ego_vel[:, j], self.ego_yaw_rate[:, j])
        valid = self.buf_inside[:, j] & self.expert["valid"][torch.arange(self.B, device=self.device), self.buf_index[:, j]]
        self._fail(~valid, f"log playback: the recorded ego is not valid at step {k + 1}")
        nxt = torch.where(valid[:, None], nxt, self.state)
        B = self.B
        if self.vehicle_name == "car":
            accel = (nxt[:, 3] - self.state[:, 3]) / DT
            steer_rate = (nxt[:, 4] - self.state[:, 4]) / DT
            nxt = torch.cat([nxt[:, :5], accel[:, None]], -1)
            applied = torch.stack([accel, steer_rate], -1)
            acc = self._log_accel(j)
        else:
            applied = torch.zeros(B, self.veh.control_dim, dtype=self.dtype, device=self.device)
            vb_now = torch.stack([self.state[:, 0], self.state[:, 1]], -1)
            vb_next = torch.stack([nxt[:, 0], nxt[:, 1]], -1)
            acc = (vb_next - vb_now) / DT + torch.stack([-nxt[:, 1] * nxt[:, 2], nxt[:, 0] * nxt[:, 2]], -1)
        z = torch.zeros(B, self.S, dtype=self.dtype, device=self.device)
        return nxt, applied, z, torch.zeros(B, self.S, 6, dtype=self.dtype, device=self.device), acc

    def _log_accel(self, j: int) -> torch.Tensor:
        """``(B, 2)`` the recorded acceleration at buffer sample ``j``, vehicle frame (longitudinal, lateral), of the
        car's rear axle (the truck: of its box centre, which lies on the recorded rear axle): central
        differences of that point's recorded velocity over the neighbouring log samples (one-sided at the ends
        of the log).  For the car what a nuPlan log's ``ego_pose`` holds (the nuPlan writer computes it the
        same way) and so what the devkit's log playback evaluates; docs/parity.md."""
        b = torch.arange(self.B, device=self.device)
        t = self.buf_index[:, j]
        ev = self.expert["valid"]
        T = ev.shape[1]
        lo = torch.where((t > 0) & ev[b, (t - 1).clamp_min(0)], t - 1, t)
        hi = torch.where((t < T - 1) & ev[b, (t + 1).clamp_max(T - 1)], t + 1, t)
        h = self.expert["heading"]
        d = self.veh.rear_axle_to_center if self.vehicle_name == "car" else 0.0

        def rear_vel(i):
            n = torch.stack([-torch.sin(h[b, i]), torch.cos(h[b, i])], -1)
            return self.expert["vel"][b, i] - (d * self.expert["yaw_rate"][b, i])[:, None] * n

        span = ((hi - lo).to(self.dtype) * DT).clamp_min(DT)
        a = torch.where((hi > lo)[:, None], (rear_vel(hi) - rear_vel(lo)) / span[:, None], torch.zeros(self.B, 2, dtype=self.dtype, device=self.device))
        c, s = torch.cos(h[b, t]), torch.sin(h[b, t])
        return torch.stack([c * a[:, 0] + s * a[:, 1], -s * a[:, 0] + c * a[:, 1]], -1)

    # ----- the record ----------------------------------------------------------------------------------------
    def history(self) -> SimHistory:
        K, tr = self.K, self.tracks
        if self.k < self.N:  # stopped early (nothing left running): freeze the remaining samples
            off = torch.zeros(self.B, dtype=torch.bool, device=self.device)
            for s in range(self.k + 1, self.N + 1):
                self._write_ego(s, self.state, self.ego_accel[:, K + s - 1], off)
                self.vehicle_state[:, s] = self.state
        plan = self.plan if self.plan is not None else torch.zeros(self.B, self.N, MIN_HORIZON, 3, dtype=self.dtype, device=self.device)
        return SimHistory(
            ids=list(self.batch.ids), origin=self.batch.origin, dt=DT, substeps=self.S, vehicle=self.vehicle_name,
            sample_valid=self.sample_valid,
            ego_xy=self.ego_xy[:, K:], ego_heading=self.ego_heading[:, K:], ego_vel=self.ego_vel[:, K:],
            ego_accel=self.ego_accel[:, K:], ego_yaw_rate=self.ego_yaw_rate[:, K:], ego_size=self.ego_size.clone(),
            rear_axle_to_center=self.rear_axle_to_center.clone(), vehicle_state=self.vehicle_state, control=self.control, plan=plan,
            agent_xy=tr.xy[:, :, K:], agent_heading=tr.heading[:, :, K:], agent_vel=tr.vel[:, :, K:],
            agent_size=tr.size[:, :, K:], agent_type=tr.type, agent_valid=tr.valid[:, :, K:],
            ltr=self.ltr, wheel_load=self.wheel_load, substep_valid=self.substep_valid,
            failed=self.failed.clone(), failure=list(self.failure),
        )


def _same_memory(a: torch.Tensor, b: torch.Tensor) -> bool:
    """``a`` is a view of ``b``'s memory (e.g. a slice of it)."""
    return a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()


def _all_finite(*tensors: torch.Tensor) -> bool:
    """Every element of ``tensors`` is finite.  One sum per tensor: a sum is finite only when all its terms
    are, so a finite sum settles it; a non-finite one (a NaN, an infinity, or an overflow of huge finite
    terms) goes to the exact elementwise test."""
    if all(math.isfinite(t.sum().item()) for t in tensors):
        return True
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def simulate(batch: ScenarioBatch, planner, controller=None, challenge: str = "nonreactive", vehicle: str = "det",
             det_params=None, car_params=None, fast: bool = True) -> SimHistory:
    """Run ``planner`` closed-loop on every scenario of ``batch``: a trajectory planner through ``controller``
    (one of :data:`nutruck.control.CONTROLLERS`), an action planner with ``controller=None``.

    ``challenge``: ``static`` (no agents), ``nonreactive`` (every object replayed from the log) or
    ``reactive`` (vehicles present at the first sample driven by IDM, pedestrians and static objects
    replayed, bicycles dropped).  ``vehicle``: ``det`` (the truck, :class:`~nutruck.vehicle.det.DETModel`
    at 100 Hz) or ``car`` (nuPlan's kinematic bicycle with the Pacifica at 10 Hz).  ``fast`` lets the
    DET model use its fused C fast path (``fast=False``: the eager torch reference).
    Returns the filled :class:`~nutruck.datatypes.history.SimHistory`.
    """
    sim = Simulation(batch, planner, controller, challenge, vehicle, det_params, car_params, fast=fast)
    while not sim.done:
        sim.step()
    return sim.history()


def expert_history(batch: ScenarioBatch, vehicle: str = "det", det_params=None, car_params=None) -> SimHistory:
    """The simulated ego's footprint placed on the expert's recorded path with perfect tracking (log
    playback), among log-replayed agents: what the DET feasibility filter checks for collisions.

    No dynamics are integrated, so ``ltr`` and ``wheel_load`` are zeros (unknown); ``control`` is zero for
    the DET and the recorded (acceleration, steering rate) for the car.
    """
    return simulate(batch, ExpertPlanner(), LogPlaybackController(), challenge="nonreactive", vehicle=vehicle,
                    det_params=det_params, car_params=car_params)
