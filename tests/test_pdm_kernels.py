"""PDM-Closed's C kernels (nutruck/planning/pdm/pdm_kernels.c) against their torch code, on the shipped scenes: the
corridor test of the leading-agent search, equal bit for bit (the kernels are transcriptions; the torch code is the reference and the fallback)."""

from __future__ import annotations

import pytest
import torch

from nutruck import _kernels
from nutruck.control import build_controller
from nutruck.planning import PLANNERS
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import simulate

pytestmark = pytest.mark.skipif(_kernels.library() is None, reason="the C kernels are not built")


@pytest.fixture(scope="module")
def last():
    """PDM-Closed's last plan after 3 closed-loop steps on the shipped scenes (forecast, unroll, simulated states)."""
    scenes = load_scenarios()
    for s in scenes:
        s.sim_num_steps = min(s.sim_num_steps, 3)
    batch = collate(scenes)
    planner = PLANNERS["pdm-closed"]()
    simulate(batch, planner, build_controller("ilqr"), challenge="reactive", vehicle="det")
    return planner.last, batch


def _both(monkeypatch, fn, kernel):
    """``fn()`` with the kernel ``kernel`` off (torch) and on (C); checks that the C run really took it."""
    with monkeypatch.context() as m:
        m.setattr(_kernels, "takes", lambda name, *a, **k: False)
        ref = fn()
    before = _kernels.taken()[kernel]
    got = fn()
    assert _kernels.taken()[kernel] > before
    return ref, got


def test_corridor_kernel_equals_torch(last, monkeypatch):
    un = last[0]["unroll"]

    def corridor():
        un.__dict__.pop("_corr", None)
        return un._box_corridor_all()

    (ref_in, ref_s), (got_in, got_s) = _both(monkeypatch, corridor, "pdm_corridor")
    assert int(ref_in.sum()) > 100  # not vacuous: objects in the corridors
    assert torch.equal(ref_in, got_in)
    assert torch.equal(ref_s[ref_in], got_s[got_in])
