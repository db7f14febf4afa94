"""What Plan-R1's network reads: one dataclass of padded tensors, batched over scenarios.

The original feeds a ``torch_geometric`` ``HeteroData`` batch (agents, polygons, polyline segments and four
polygon-to-polygon edge lists, all flat over the batch).  :class:`PlanR1Inputs` holds the same fields padded to
the largest scenario of the batch, with a validity mask beside every padded axis, so that one batch is a few
dense tensors:

* ``B`` scenarios, ``N`` agents per scenario (row 0 is the ego: the original finds the ego as the first agent of
  every scenario), ``T`` token intervals of 0.5 s (20 in training: 4 of history, the 4th ending at the current
  time, then 16 of future; 4 at the start of a rollout),
* ``M`` map polygons per scenario, ``S`` polyline segments per polygon.

Frames and units: every position is in metres in one scene frame per scenario (the original's: centred on the
ego's rear axle at the current time, axes of the map); headings in radians in the same frame; speed limits in
m/s.  Interval ``t`` of an agent carries the motion token that ends at the end of that interval and the pose
reconstructed from the tokens up to it (the original's ``recon_*``, its ``position[:, 1:]`` on the 0.5 s grid).

Padding: padded agents, intervals, polygons and segments have their masks False; their values are ignored (zero
by :func:`cat`).  Index conventions are the original's: agent type 0 vehicle, 1 pedestrian, 2 bicycle; identity 0
ego, 1 other agent; polygon type 0 lane, 1 crosswalk, 2 drivable-area segment, 3 static object; traffic light
0 green, 1 yellow, 2 red, 3 unknown, 4 none (no light); ``polygon_on_route`` True for lanes of the route (the
original indexes its route embedding with this flag, so True picks row 1, which it names 'NO').

Polygon relations are dense boolean adjacencies ``(B, M, M)``, entry ``[b, i, j]`` True when the original's edge
list of that relation holds the edge ``(i, j)`` (source ``i``, target ``j``):

* ``polygon_left[b, i, j]``: lane ``i`` is the left neighbour of lane ``j`` (``left_edge_index``),
* ``polygon_right[b, i, j]``: lane ``i`` is the right neighbour of lane ``j`` (``right_edge_index``),
* ``polygon_incoming[b, i, j]``: lane ``i`` is a predecessor of lane ``j`` (``incoming_edge_index``),
* ``polygon_outgoing[b, i, j]``: lane ``i`` is a successor of lane ``j`` (``outgoing_edge_index``).

The original's lists hold each lane pair at most once per relation (a lane has one left and one right neighbour,
and its predecessor and successor lists name distinct lanes), so an adjacency loses nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Sequence

import torch

AGENT_TYPES = ("Vehicle", "Pedestrian", "Bicycle")
IDENTITY_TYPES = ("Ego", "Agent")
POLYGON_TYPES = ("LANE", "CROSSWALK", "DRIVABLE_AREA_SEGMENT", "STATIC_OBJECT")
TRAFFIC_LIGHT_TYPES = ("GREEN", "YELLOW", "RED", "UNKNOWN", "NONE")

# name -> (axes, dtype); axes name the padded dimensions, "4"/"2" are fixed trailing sizes
_SPEC: dict[str, tuple[tuple[str, ...], torch.dtype]] = {
    "agent_valid": (("B", "N"), torch.bool),
    "agent_box": (("B", "N", "4"), torch.float32),
    "agent_type": (("B", "N"), torch.long),
    "agent_identity": (("B", "N"), torch.long),
    "token": (("B", "N", "T"), torch.long),
    "token_valid": (("B", "N", "T"), torch.bool),
    "position": (("B", "N", "T", "2"), torch.float32),
    "heading": (("B", "N", "T"), torch.float32),
    "pose_valid": (("B", "N", "T"), torch.bool),
    "polygon_valid": (("B", "M"), torch.bool),
    "polygon_position": (("B", "M", "2"), torch.float32),
    "polygon_heading": (("B", "M"), torch.float32),
    "polygon_heading_valid": (("B", "M"), torch.bool),
    "polygon_type": (("B", "M"), torch.long),
    "polygon_speed_limit": (("B", "M"), torch.float32),
    "polygon_speed_limit_valid": (("B", "M"), torch.bool),
    "polygon_traffic_light": (("B", "M"), torch.long),
    "polygon_on_route": (("B", "M"), torch.bool),
    "segment_valid": (("B", "M", "S"), torch.bool),
    "segment_position": (("B", "M", "S", "2"), torch.float32),
    "segment_heading": (("B", "M", "S"), torch.float32),
    "segment_length": (("B", "M", "S"), torch.float32),
    "polygon_left": (("B", "M", "M"), torch.bool),
    "polygon_right": (("B", "M", "M"), torch.bool),
    "polygon_incoming": (("B", "M", "M"), torch.bool),
    "polygon_outgoing": (("B", "M", "M"), torch.bool),
}


@dataclass
class PlanR1Inputs:
    """One padded batch of Plan-R1 inputs (see the module docstring for frames, units and index conventions).

    Agents, ``(B, N)`` (row 0 of every scenario is the ego):
        agent_valid: bool, True for a real agent row.
        agent_box: float32 ``(B, N, 4)``, m: distance from the reference point to the box's front, rear, left,
            right side (the ego's reference is its rear axle, an agent's its box centre).
        agent_type: int64, 0 vehicle, 1 pedestrian, 2 bicycle (selects the token table and vocabulary).
        agent_identity: int64, 0 ego, 1 other agent.
    Per interval, ``(B, N, T)``:
        token: int64 in [0, num_tokens), the motion token of the interval (the original's ``recon_token``;
            the training target of interval t is ``token[..., t + 1]``).
        token_valid: bool, the token is real (``recon_token_mask``: the agent is seen at both ends).
        position: float32 ``(B, N, T, 2)``, m, the reconstructed pose at the end of the interval
            (``recon_position``).
        heading: float32, rad (``recon_heading``).
        pose_valid: bool, the pose is real (``recon_valid_mask``); only valid poses enter the attention.
    Polygons, ``(B, M)``:
        polygon_valid: bool, a real polygon.
        polygon_position: float32 ``(B, M, 2)``, m (a lane's middle segment start; a crosswalk's or static
            object's mean corner; a drivable-area segment's middle point).
        polygon_heading: float32, rad (0 where not defined).
        polygon_heading_valid: bool, the heading is defined (lanes and drivable-area segments).
        polygon_type: int64, 0 lane, 1 crosswalk, 2 drivable-area segment, 3 static object.
        polygon_speed_limit: float32, m/s (0 where unknown); polygon_speed_limit_valid: bool.
        polygon_traffic_light: int64, 0 green, 1 yellow, 2 red, 3 unknown, 4 none.
        polygon_on_route: bool, a lane of the route.
    Segments of each polygon's polyline, ``(B, M, S)``:
        segment_valid: bool; segment_position: float32 ``(B, M, S, 2)``, m, the segment's start point;
        segment_heading: float32, rad, its direction; segment_length: float32, m.
    Relations, bool ``(B, M, M)``, ``[b, i, j]`` = edge i -> j of the original's lists:
        polygon_left, polygon_right, polygon_incoming, polygon_outgoing.
    """

    agent_valid: torch.Tensor
    agent_box: torch.Tensor
    agent_type: torch.Tensor
    agent_identity: torch.Tensor
    token: torch.Tensor
    token_valid: torch.Tensor
    position: torch.Tensor
    heading: torch.Tensor
    pose_valid: torch.Tensor
    polygon_valid: torch.Tensor
    polygon_position: torch.Tensor
    polygon_heading: torch.Tensor
    polygon_heading_valid: torch.Tensor
    polygon_type: torch.Tensor
    polygon_speed_limit: torch.Tensor
    polygon_speed_limit_valid: torch.Tensor
    polygon_traffic_light: torch.Tensor
    polygon_on_route: torch.Tensor
    segment_valid: torch.Tensor
    segment_position: torch.Tensor
    segment_heading: torch.Tensor
    segment_length: torch.Tensor
    polygon_left: torch.Tensor
    polygon_right: torch.Tensor
    polygon_incoming: torch.Tensor
    polygon_outgoing: torch.Tensor

    # sizes -------------------------------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.agent_valid.shape[0]

    @property
    def num_agents(self) -> int:
        return self.agent_valid.shape[1]

    @property
    def num_intervals(self) -> int:
        return self.token.shape[2]

    @property
    def num_polygons(self) -> int:
        return self.polygon_valid.shape[1]

    @property
    def num_segments(self) -> int:
        return self.segment_valid.shape[2]

    @property
    def device(self) -> torch.device:
        return self.agent_valid.device

    # checks ------------------------------------------------------------------------------------------------
    def validate(self) -> "PlanR1Inputs":
        """Check every field's shape and dtype against the others; raise ValueError naming the field.

        Returns self, so that ``PlanR1Inputs(...).validate()`` reads as one expression."""
        sizes = {"B": self.batch_size, "N": self.num_agents, "T": self.num_intervals, "M": self.num_polygons,
                 "S": self.num_segments, "4": 4, "2": 2}
        for name, (axes, dtype) in _SPEC.items():
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"PlanR1Inputs.{name}: expected a tensor, got {type(value).__name__}")
            want = tuple(sizes[a] for a in axes)
            if tuple(value.shape) != want:
                named = ", ".join(f"{a}={sizes[a]}" for a in axes)
                raise ValueError(f"PlanR1Inputs.{name}: shape {tuple(value.shape)}, expected {want} ({named})")
            if value.dtype != dtype:
                raise ValueError(f"PlanR1Inputs.{name}: dtype {value.dtype}, expected {dtype}")
            if value.device != self.device:
                raise ValueError(f"PlanR1Inputs.{name}: on {value.device}, the batch is on {self.device}")
        if self.num_agents == 0:
            raise ValueError("PlanR1Inputs: no agent rows (row 0 must be the ego)")
        for name, high in (("agent_type", 3), ("agent_identity", 2), ("polygon_type", 4),
                           ("polygon_traffic_light", 5)):
            value = getattr(self, name)
            if value.numel() and (int(value.min()) < 0 or int(value.max()) >= high):
                raise ValueError(f"PlanR1Inputs.{name}: values must lie in [0, {high})")
        if self.token.numel() and int(self.token.min()) < 0:
            raise ValueError("PlanR1Inputs.token: negative token index")
        return self

    # saving ----------------------------------------------------------------------------------------------
    def as_dict(self) -> dict[str, torch.Tensor]:
        """The fields by name (what ``torch.save`` stores; :meth:`from_dict` reads it back)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, torch.Tensor]) -> "PlanR1Inputs":
        """The batch saved by :meth:`as_dict`, validated."""
        missing = [n for n in _SPEC if n not in d]
        if missing:
            raise ValueError(f"PlanR1Inputs.from_dict: missing {missing}")
        return cls(**{n: d[n] for n in _SPEC}).validate()

    # moving, picking, joining ------------------------------------------------------------------------------
    def to(self, device: torch.device | str) -> "PlanR1Inputs":
        """The same batch on ``device``."""
        return PlanR1Inputs(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def take(self, rows: torch.Tensor | Sequence[int] | slice) -> "PlanR1Inputs":
        """The scenarios ``rows`` (indices, a bool mask or a slice) of the batch, padding kept."""
        if not isinstance(rows, slice):
            rows = torch.as_tensor(rows, device=self.device)
        return PlanR1Inputs(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def intervals(self, start: int, stop: int) -> "PlanR1Inputs":
        """The batch with only the intervals ``[start, stop)`` (e.g. ``intervals(0, 4)``: the history a
        rollout starts from)."""
        per_interval = {"token", "token_valid", "position", "heading", "pose_valid"}
        return replace(self, **{n: getattr(self, n)[:, :, start:stop] for n in per_interval})


def cat(batches: Sequence[PlanR1Inputs]) -> PlanR1Inputs:
    """Concatenate batches along the scenario axis, padding agents, polygons and segments to the largest.

    The batches must have the same number of intervals T.  Padding is zero / False."""
    if not batches:
        raise ValueError("cat: no batches")
    t = {b.num_intervals for b in batches}
    if len(t) != 1:
        raise ValueError(f"cat: batches with different numbers of intervals {sorted(t)}")
    sizes = {"N": max(b.num_agents for b in batches), "M": max(b.num_polygons for b in batches),
             "S": max(b.num_segments for b in batches), "T": t.pop()}
    out = {}
    for name, (axes, _) in _SPEC.items():
        parts = []
        for b in batches:
            value = getattr(b, name)
            pad = []  # torch.nn.functional.pad order: last axis first
            for axis, size in zip(reversed(axes[1:]), reversed(value.shape[1:])):
                pad += [0, sizes[axis] - size if axis in sizes else 0]
            parts.append(torch.nn.functional.pad(value, pad) if any(pad) else value)
        out[name] = torch.cat(parts, dim=0)
    return PlanR1Inputs(**out)


def empty(batch_size: int, num_agents: int, num_intervals: int, num_polygons: int, num_segments: int,
          device: torch.device | str = "cpu") -> PlanR1Inputs:
    """An all-padding batch of the given sizes (every mask False, every value zero), to be filled in."""
    sizes = {"B": batch_size, "N": num_agents, "T": num_intervals, "M": num_polygons, "S": num_segments,
             "4": 4, "2": 2}
    return PlanR1Inputs(**{name: torch.zeros(tuple(sizes[a] for a in axes), dtype=dtype, device=device)
                           for name, (axes, dtype) in _SPEC.items()})


__all__ = ["AGENT_TYPES", "IDENTITY_TYPES", "POLYGON_TYPES", "PlanR1Inputs", "TRAFFIC_LIGHT_TYPES", "cat", "empty"]
