"""Building a motion-token vocabulary from recorded tracks (the original's tokens come from SMART, whose
vocabulary is clustered with k-disks on box-corner contours; no script that built Plan-R1's file is released).

Method (:func:`build_vocabulary`), per agent type:

1. samples: every recorded 0.5 s motion of every track (:func:`~.tokens.interval_motions`: from each 10 Hz
   sample on, all six samples valid), the recorded ego included, each (scene, track) once however many
   ego-reassigned copies of a scene are given; with ``mirror`` also its mirror image ``(dx, -dy, -dpsi)``
   (driving is left-right symmetric; it doubles the few sharp turns of a small data set);
2. each sample is the four corners of the 2 m x 2 m token box at its end pose (:data:`~.tokens.TOKEN_BOX`), the
   representation the tokeniser measures with;
3. k-disks: visit the samples in a seeded random order; a sample not yet within ``eps`` (mean corner distance) of
   a chosen centre becomes a centre.  This covers the whole support of the data to within ``eps`` (rare fast or
   sharply turning motions get tokens: k-means would spend them on the dense cluster of stopped agents), while
   the random order, which reaches dense regions first, still places centres where motions are common;
4. ``eps`` is bisected to the smallest value whose cover needs at most ``size`` centres; the slots left are filled
   by farthest-point steps (the sample farthest from every token so far), which lowers the worst case further.

Deterministic for a given seed and input.  A type with fewer distinct samples than ``size`` gets them all, its
remaining slots repeat them (the tokeniser picks the first of equal tokens); :class:`VocabularyReport` says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ...scenario.schema import Scenario
from .tokens import AGENT_TYPE_NAMES, INTERVAL_STEPS, MotionVocabulary, box_corners, interval_motions


@dataclass
class VocabularyReport:
    """What :func:`build_vocabulary` saw and made, per type (lists in :data:`AGENT_TYPE_NAMES` order)."""

    samples: list[int] = field(default_factory=list)
    """Motions clustered (mirrored copies included)."""
    distinct: list[int] = field(default_factory=list)
    """Distinct tokens in the table."""
    eps: list[float] = field(default_factory=list)
    """m: the k-disk radius (mean corner distance)."""
    max_error: list[float] = field(default_factory=list)
    """m: the largest mean corner distance of a sample to its nearest token."""
    mean_error: list[float] = field(default_factory=list)
    """m: the mean of that distance over the samples."""


def track_motions(scenarios: list[Scenario], interval: int = INTERVAL_STEPS) -> list[torch.Tensor]:
    """Every recorded motion over ``interval`` samples of every vehicle, pedestrian and bicycle track (the ego
    as a vehicle) of ``scenarios``, each (scene, track id) once: one ``(M_k, 3)`` float64 tensor per type."""
    seen: set[tuple[str, str]] = set()
    out: list[list[torch.Tensor]] = [[], [], []]
    for s in scenarios:
        scene = s.metadata.scene_id or s.id
        tr = s.tracks
        rows = [(s.metadata.ego_track_id, 0, s.ego.x, s.ego.y, s.ego.heading, s.ego.valid)]
        rows += [(tr.ids[i], int(tr.types[i]), tr.x[i], tr.y[i], tr.heading[i], tr.valid[i]) for i in range(tr.num_tracks) if tr.types[i] <= 2]
        keep = [r for r in rows if (scene, r[0]) not in seen]
        seen.update((scene, r[0]) for r in keep)
        if not keep:
            continue
        xy = torch.as_tensor(np.stack([np.stack([r[2], r[3]], -1) for r in keep]), dtype=torch.float64)
        head = torch.as_tensor(np.stack([r[4] for r in keep]), dtype=torch.float64)
        valid = torch.as_tensor(np.stack([r[5] for r in keep]), dtype=torch.bool)
        types = torch.tensor([r[1] for r in keep])
        motion, ok = interval_motions(xy, head, valid, interval)
        for k in range(3):
            m = motion[types == k][ok[types == k]]
            if len(m):
                out[k].append(m)
    return [torch.cat(m) if m else torch.zeros(0, 3, dtype=torch.float64) for m in out]


def _cover(contour: torch.Tensor, eps: float, order: torch.Tensor, limit: int) -> list[int]:
    """Indices of the k-disk centres that cover ``contour`` ``(M, 4, 2)`` to within ``eps`` visiting the samples in
    ``order``; stops once more than ``limit`` are needed."""
    todo = order
    centres: list[int] = []
    while len(todo) and len(centres) <= limit:
        c = int(todo[0])
        centres.append(c)
        d = torch.linalg.vector_norm(contour[todo] - contour[c], dim=-1).mean(-1)
        todo = todo[1:][d[1:] >= eps]
    return centres


def _nearest_distance(contour: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """``(M,)`` mean corner distance of every sample to its nearest centre ``(C, 4, 2)``."""
    out = torch.full((len(contour),), float("inf"), dtype=contour.dtype)
    for chunk in centres.split(256):
        d = torch.linalg.vector_norm(contour[:, None] - chunk[None], dim=-1).mean(-1)
        out = torch.minimum(out, d.min(1).values)
    return out


def k_disks(motion: torch.Tensor, size: int, seed: int = 0, iterations: int = 14) -> tuple[torch.Tensor, float]:
    """``size`` token motions ``(size, 3)`` float32 chosen from ``motion`` ``(M, 3)`` (module doc, steps 2-4) and
    the k-disk radius used (m)."""
    first = np.unique(motion.to(torch.float32).numpy(), axis=0, return_index=True)[1]
    if len(first) == 0:
        return torch.zeros(size, 3), 0.0
    contour = box_corners(motion)
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(motion), generator=g)
    if len(first) <= size:
        eps, centres = 0.0, sorted(int(i) for i in first)
    else:
        lo, hi = 0.0, float(torch.linalg.vector_norm(contour - contour.mean(0), dim=-1).mean(-1).max()) * 2 + 1e-3
        centres = _cover(contour, hi, order, size)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            c = _cover(contour, mid, order, size)
            if len(c) <= size:
                hi, centres = mid, c
            else:
                lo = mid
        eps = hi
    chosen = list(centres)
    dist = _nearest_distance(contour, contour[torch.tensor(chosen)])
    while len(chosen) < size:
        far = int(dist.argmax())
        if dist[far] <= 0:  # fewer distinct samples than tokens: repeat the first ones
            chosen += chosen[: size - len(chosen)]
            break
        chosen.append(far)
        dist = torch.minimum(dist, torch.linalg.vector_norm(contour - contour[far], dim=-1).mean(-1))
    return motion[torch.tensor(chosen[:size])].to(torch.float32), eps


def build_vocabulary(scenarios: list[Scenario], size: int = 1024, seed: int = 0, mirror: bool = True,
                     interval: int = INTERVAL_STEPS) -> tuple[MotionVocabulary, VocabularyReport]:
    """A vocabulary of ``size`` tokens per agent type from the recorded tracks of ``scenarios`` (pass the
    shipped scenes and their ego-reassigned scenarios; each (scene, track) counts once), by k-disks (module
    doc), and the report of what it covered."""
    report = VocabularyReport()
    tables = []
    for k, motion in enumerate(track_motions(scenarios, interval)):
        if mirror and len(motion):
            motion = torch.cat([motion, motion * torch.tensor([1.0, -1.0, -1.0], dtype=motion.dtype)])
        table, eps = k_disks(motion, size, seed=seed + k)
        tables.append(table)
        report.samples.append(len(motion))
        report.distinct.append(len(torch.unique(table, dim=0)))
        report.eps.append(eps)
        if len(motion):
            d = _nearest_distance(box_corners(motion), box_corners(table.to(motion.dtype)))
            report.max_error.append(float(d.max()))
            report.mean_error.append(float(d.mean()))
        else:
            report.max_error.append(float("nan"))
            report.mean_error.append(float("nan"))
    return MotionVocabulary(torch.stack(tables)), report


__all__ = ["AGENT_TYPE_NAMES", "VocabularyReport", "build_vocabulary", "k_disks", "track_motions"]
