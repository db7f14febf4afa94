"""Plan-R1's motion tokens: the vocabulary, the tokeniser and the decoder.

A motion token is one agent's motion over an interval of ``INTERVAL_STEPS`` samples (0.5 s at 10 Hz):
``(dx, dy, dpsi)``, the end pose in the frame of the pose at the interval's start (m, m, rad).  Each agent
type (vehicle, pedestrian, bicycle) has its own table of ``K`` tokens (1024 in Plan-R1).

Tokenisation follows the original's data transform: every track is subsampled to one pose per interval;
starting from its first subsampled pose, each interval's recorded end pose is expressed in the frame of the
**reconstructed** pose at the interval's start (the pose the tokens chosen so far lead to, so errors do not
accumulate), and the token nearest to it by the mean distance of the four corners of a 2 m x 2 m box
(:data:`TOKEN_BOX`) is chosen; its end pose becomes the next reconstructed pose.  An interval whose two
recorded end samples are not both valid has no token (``token_valid`` False); the reconstruction then
restarts at the recorded pose (zeros where that is invalid too) and is valid where the recorded sample is.
An agent seen at the current sample but not one interval before gets that earlier pose extrapolated back
from its current velocity, so that every agent present now has a token for the last history interval.

Everything is batched over any leading dimensions (scenarios, agents) with one Python loop over the
intervals (the anchoring is sequential); shapes: ``N...`` leading dims, ``T`` samples at 10 Hz, ``I`` intervals,
``K`` tokens.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from .layers import to_global, to_local, wrap_angle

AGENT_TYPE_NAMES = ("Vehicle", "Pedestrian", "Bicycle")
"""The vocabulary file's keys, in the order of :class:`~nutruck.scenario.schema.ObjectType` 0, 1, 2."""

INTERVAL_STEPS = 5
"""Samples per token interval (0.5 s at 10 Hz)."""

TOKEN_BOX = (1.0, 1.0, 1.0, 1.0)
"""m: front, rear, left and right extent of the box whose corners measure the distance between two motions
(the original's default of its corner distance: a 2 m x 2 m square about the reference point)."""

DT = 0.1
"""s between samples."""


def box_corners(pose: torch.Tensor, box: tuple[float, float, float, float] = TOKEN_BOX) -> torch.Tensor:
    """``(..., 4, 2)`` corners (front-left, front-right, rear-right, rear-left) of ``box`` (front, rear, left,
    right extents, m) at the poses ``pose`` ``(..., 3)`` (x, y, heading)."""
    f, r, left, right = box
    h = pose[..., 2]
    c, s = torch.cos(h), torch.sin(h)
    fwd = torch.stack([c, s], -1)
    lat = torch.stack([-s, c], -1)
    xy = pose[..., :2]
    return torch.stack([xy + f * fwd + left * lat, xy + f * fwd - right * lat, xy - r * fwd - right * lat, xy - r * fwd + left * lat], -2)


def corner_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean corner distance between the box corners ``a`` ``(..., M, 4, 2)`` and ``b`` ``(..., K, 4, 2)``:
    ``(..., M, K)``."""
    return torch.linalg.vector_norm(a[..., :, None, :, :] - b[..., None, :, :, :], dim=-1).mean(-1)


def pose_corner_distance(a: torch.Tensor, b: torch.Tensor, box: tuple[float, float, float, float] = TOKEN_BOX) -> torch.Tensor:
    """``(M, K)`` mean distance between the corners of ``box`` at the poses ``a`` ``(M, 3)`` and ``b`` ``(K, 3)``
    (the same value as :func:`corner_distance` of :func:`box_corners`, without the ``(M, K, 4, 2)`` temporary:
    corner ``o`` differs by ``dp + (R(a) - R(b)) o``)."""
    dpx = a[:, None, 0] - b[None, :, 0]
    dpy = a[:, None, 1] - b[None, :, 1]
    dc = torch.cos(a[:, 2])[:, None] - torch.cos(b[:, 2])[None]
    ds = torch.sin(a[:, 2])[:, None] - torch.sin(b[:, 2])[None]
    f, r, left, right = box
    total = torch.zeros_like(dpx)
    for ox, oy in ((f, left), (f, -right), (-r, -right), (-r, left)):
        total += torch.sqrt((dpx + dc * ox - ds * oy) ** 2 + (dpy + ds * ox + dc * oy) ** 2)
    return total / 4


@dataclass
class MotionVocabulary:
    """One token table per agent type: ``table`` ``(3, K, 3)`` float32 ``(dx, dy, dpsi)`` in the frame of the
    interval's start pose, types in :data:`AGENT_TYPE_NAMES` order."""

    table: torch.Tensor

    @property
    def num_tokens(self) -> int:
        return self.table.shape[1]

    def to(self, device: torch.device | str) -> "MotionVocabulary":
        return MotionVocabulary(self.table.to(device))

    def as_dict(self) -> dict[str, torch.Tensor]:
        """The original's file layout: ``{"Vehicle": (K, 3), "Pedestrian": (K, 3), "Bicycle": (K, 3)}``."""
        return {name: self.table[i].detach().cpu().float().contiguous() for i, name in enumerate(AGENT_TYPE_NAMES)}

    @classmethod
    def from_dict(cls, d: dict) -> "MotionVocabulary":
        tables = [torch.as_tensor(d[name], dtype=torch.float32) for name in AGENT_TYPE_NAMES]
        if len({t.shape for t in tables}) != 1 or tables[0].ndim != 2 or tables[0].shape[1] != 3:
            raise ValueError(f"vocabulary tables must all be (K, 3), got {[tuple(t.shape) for t in tables]}")
        return cls(torch.stack(tables))

    @classmethod
    def load(cls, path: str | Path) -> "MotionVocabulary":
        """A vocabulary file in the original's format (``tokens/tokens_1024.pt``)."""
        return cls.from_dict(torch.load(path, map_location="cpu", weights_only=True))

    def save(self, path: str | Path) -> None:
        """Write the original's format (readable by Plan-R1's own code)."""
        torch.save(self.as_dict(), path)

    def lookup(self, token: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` the motions of ``token`` ``(...)`` long for agents of ``agent_type`` (broadcastable;
        types outside 0..2, i.e. padding, read the vehicle table)."""
        t = agent_type.clamp(0, 2).expand_as(token)
        return self.table[t, token]

    def nearest(self, motion: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        """``(...)`` long: the nearest token of each agent's own type to ``motion`` ``(..., 3)`` by mean corner
        distance (the first of equals).  ``agent_type`` ``(...)`` (padding reads the vehicle table)."""
        flat = motion.reshape(-1, 3)
        types = agent_type.expand(motion.shape[:-1]).reshape(-1).clamp(0, 2)
        out = torch.zeros(flat.shape[0], dtype=torch.long, device=motion.device)
        table = self.table.to(device=motion.device, dtype=motion.dtype)
        for k in range(3):  # one pass per agent type, every agent of the type at once
            idx = (types == k).nonzero().squeeze(1)
            for chunk in idx.split(8192):  # bounds the (M, K) temporaries
                out[chunk] = pose_corner_distance(flat[chunk], table[k]).argmin(-1)
        return out.reshape(motion.shape[:-1])


@dataclass
class Tokenized:
    """The tokens of a batch of tracks and the poses they reconstruct, one entry per interval (the pose at its
    end).  Shapes ``(N..., I)`` (``position`` ``(N..., I, 2)``)."""

    token: torch.Tensor
    """long: the interval's token (also where ``token_valid`` is False: the nearest token to whatever pose the
    interval holds there, as the original; the model embeds it where the pose is valid)."""
    token_valid: torch.Tensor
    """bool: both ends of the interval were recorded."""
    position: torch.Tensor
    """m: reconstructed end positions (the recorded one where the interval has no token)."""
    heading: torch.Tensor
    """rad: reconstructed end headings."""
    valid: torch.Tensor
    """bool: the reconstructed end pose exists (a token, or a recorded sample)."""


def backfill_current(position: torch.Tensor, heading: torch.Tensor, velocity: torch.Tensor, valid: torch.Tensor,
                     current: int, interval: int = INTERVAL_STEPS) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The original's rule that every agent present at sample ``current`` has its previous interval's start
    pose: where ``valid[..., current]`` and not ``valid[..., current - interval]``, that earlier sample becomes
    the current position minus ``velocity * interval * DT``, with the current heading.  Returns new tensors
    ``position`` ``(N..., T, 2)``, ``heading`` ``(N..., T)``, ``valid`` ``(N..., T)``; ``velocity`` ``(N..., T, 2)``
    map frame."""
    j = current - interval
    if j < 0:
        return position, heading, valid
    fill = valid[..., current] & ~valid[..., j]
    position, heading, valid = position.clone(), heading.clone(), valid.clone()
    back = position[..., current, :] - velocity[..., current, :] * (DT * interval)
    position[..., j, :] = torch.where(fill[..., None], back, position[..., j, :])
    heading[..., j] = torch.where(fill, heading[..., current], heading[..., j])
    valid[..., j] = valid[..., j] | fill
    return position, heading, valid


def tokenize(vocab: MotionVocabulary, position: torch.Tensor, heading: torch.Tensor, valid: torch.Tensor,
             agent_type: torch.Tensor, interval: int = INTERVAL_STEPS) -> Tokenized:
    """Tokens of tracks sampled at 10 Hz: ``position`` ``(N..., T, 2)``, ``heading`` ``(N..., T)``, ``valid``
    ``(N..., T)`` bool (invalid samples may hold anything; they are read as zeros, as the original's features
    hold them), ``agent_type`` ``(N...)`` long.  ``T - 1`` must be a multiple of ``interval``; the result has
    ``I = (T - 1) / interval`` intervals.  Apply :func:`backfill_current` first to match the original's data
    transform exactly."""
    T = position.shape[-2]
    if (T - 1) % interval:
        raise ValueError(f"tokenize: {T} samples do not split into intervals of {interval} (T - 1 must be a multiple)")
    pos = torch.where(valid[..., None], position, 0.0)[..., ::interval, :]
    head = torch.where(valid, heading, 0.0)[..., ::interval]
    vis = valid[..., ::interval]
    n = pos.shape[-2] - 1
    cur_pos, cur_head, cur_valid = pos[..., 0, :], head[..., 0], vis[..., 0]
    tokens, tvalid, out_pos, out_head, out_valid = [], [], [], [], []
    table = vocab.table.to(position.device)
    for i in range(n):
        rel = to_local(pos[..., i + 1, :], cur_pos, cur_head)
        dpsi = wrap_angle(head[..., i + 1] - cur_head)
        ok = vis[..., i + 1] & vis[..., i]
        tok = vocab.nearest(torch.cat([rel, dpsi[..., None]], -1), agent_type)
        motion = table[agent_type.clamp(0, 2).expand_as(tok), tok]
        cur_pos = torch.where(ok[..., None], to_global(motion[..., :2], cur_pos, cur_head), pos[..., i + 1, :])
        cur_head = torch.where(ok, wrap_angle(motion[..., 2] + cur_head), head[..., i + 1])
        cur_valid = ok | vis[..., i + 1]
        tokens.append(tok)
        tvalid.append(ok)
        out_pos.append(cur_pos)
        out_head.append(cur_head)
        out_valid.append(cur_valid)
    return Tokenized(torch.stack(tokens, -1), torch.stack(tvalid, -1), torch.stack(out_pos, -2), torch.stack(out_head, -1),
                     torch.stack(out_valid, -1))


def transition(position: torch.Tensor, heading: torch.Tensor, token: torch.Tensor, agent_type: torch.Tensor,
               table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The pose after one token, as the original's ``transition``: the token's (dx, dy) placed in the frame of
    the current pose, its dpsi added to the heading (wrapped).

    position ``(..., 2)`` m, heading ``(...)`` rad, token int64 ``(...)``, agent_type int64 ``(...)``,
    table ``(3, V, 3)`` (:func:`vocabulary_table`).  Returns the next position and heading."""
    motion = table[agent_type, token]                                         # (..., 3)
    return to_global(motion[..., :2], position, heading), wrap_angle(motion[..., 2] + heading)


def decode(vocab: MotionVocabulary, token: torch.Tensor, agent_type: torch.Tensor, start_position: torch.Tensor,
           start_heading: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses a token sequence ``token`` ``(N..., I)`` leads to from ``start_position`` ``(N..., 2)`` and
    ``start_heading`` ``(N...)``: ``position`` ``(N..., I, 2)`` and ``heading`` ``(N..., I)`` at the end of every
    interval (the original's ``transition``, composed over the sequence)."""
    types = agent_type.clamp(0, 2)
    pos, head = start_position, start_heading
    out_pos, out_head = [], []
    for i in range(token.shape[-1]):
        pos, head = transition(pos, head, token[..., i], types, vocab.table)
        out_pos.append(pos)
        out_head.append(head)
    return torch.stack(out_pos, -2), torch.stack(out_head, -1)


def interval_motions(position: torch.Tensor, heading: torch.Tensor, valid: torch.Tensor,
                     interval: int = INTERVAL_STEPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Every recorded motion over ``interval`` samples, from each sample on: ``(N..., T - interval, 3)`` the
    pose at ``t + interval`` in the frame of the pose at ``t``, and ``(N..., T - interval)`` bool where every
    sample from ``t`` to ``t + interval`` is valid (the vocabulary builder's samples)."""
    a, b = slice(None, -interval), slice(interval, None)
    rel = to_local(position[..., b, :], position[..., a, :], heading[..., a])
    dpsi = wrap_angle(heading[..., b] - heading[..., a])
    ok = valid.unfold(-1, interval + 1, 1).all(-1)
    return torch.cat([rel, dpsi[..., None]], -1), ok
