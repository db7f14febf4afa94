"""Bit-identity check of a speed change: every engine history tensor and every ``compute_metrics`` output on
fixed inputs, saved from one tree and compared on another (NaN and inf compare equal to themselves).

    git worktree add /tmp/before <commit>
    PYTHONPATH=/tmp/before .venv/bin/python benchmarks/check_identity.py --save /tmp/ref.pt   # the old code
    .venv/bin/python benchmarks/check_identity.py /tmp/ref.pt                                 # this tree

The second call prints IDENTICAL or the differing tensors per case and exits 1 on any difference.
Cases: shipped scenes on the expert path (DET and car parity), closed loop expert+pure-pursuit nonreactive and
reactive (DET), closed loop constant-velocity (collisions, off-road), the 118 ego re-assigned scenarios closed loop.
"""
from __future__ import annotations

import sys
from dataclasses import fields

import torch

from nutruck.control import CONTROLLERS
from nutruck.metrics import compute_metrics
from nutruck.planning import PLANNERS
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.scenario.reassign import reassigned_scenarios
from nutruck.sim.engine import expert_history, simulate


def _build(registry: dict, name: str):
    entry = registry[name]
    return entry() if callable(entry) else entry


def cases():
    """(name, batch, history) of every case, in a fixed order."""
    scenes = load_scenarios()
    b = collate(scenes)
    yield "expert_det", b, expert_history(b, vehicle="det")
    yield "expert_car", b, expert_history(b, vehicle="car")
    for ch in ("nonreactive", "reactive", "static"):
        yield f"cl_pp_{ch}", b, simulate(b, _build(PLANNERS, "expert"), _build(CONTROLLERS, "pure-pursuit"), challenge=ch, vehicle="det")
    yield "cl_cv_nonreactive", b, simulate(b, _build(PLANNERS, "constant-velocity"), _build(CONTROLLERS, "pure-pursuit"),
                                           challenge="nonreactive", vehicle="det")
    b2 = collate([r for s in scenes for r in reassigned_scenarios(s)])
    yield "reassigned_cl_pp", b2, simulate(b2, _build(PLANNERS, "expert"), _build(CONTROLLERS, "pure-pursuit"), challenge="nonreactive", vehicle="det")
    yield "reassigned_cv_reactive", b2, simulate(b2, _build(PLANNERS, "constant-velocity"), _build(CONTROLLERS, "pure-pursuit"),
                                                 challenge="reactive", vehicle="det")


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.shape != b.shape:
        return False
    return torch.equal(torch.nan_to_num(a.double(), 12345.0), torch.nan_to_num(b.double(), 12345.0))


def main() -> int:
    torch.set_num_threads(1)
    save = "--save" in sys.argv
    path = next(a for a in sys.argv[1:] if a != "--save")
    ref = {} if save else torch.load(path)
    out, bad = {}, 0
    for name, batch, history in cases():
        out[name] = {"metrics": compute_metrics(history, batch),
                     "history": {f.name: getattr(history, f.name) for f in fields(history) if isinstance(getattr(history, f.name), torch.Tensor)}}
        if save:
            continue
        diffs = [f"{part}.{k}" for part in ("history", "metrics") for k, v in ref[name][part].items()
                 if k not in out[name][part] or not _same(out[name][part][k], v)]
        print(name, "IDENTICAL" if not diffs else f"DIFFERENT: {diffs}")
        bad += bool(diffs)
    if save:
        torch.save(out, path)
        print("saved", path)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
