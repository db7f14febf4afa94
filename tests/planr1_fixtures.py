"""Shared by the Plan-R1 planner and RL tests: two shipped scenes, a small vocabulary, a small random model."""

from __future__ import annotations

import pytest
import torch

from nutruck.planning.planr1.model import PlanR1, PlanR1Config
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.io import DEFAULT_DATA, read_source

SCENES = ("USA_Lanker-1_1_T-1", "DEU_A9-3_1_T-1")


def shipped_scenes():
    return [read_source("commonroad", DEFAULT_DATA / "commonroad" / f"{n}.xml")[0] for n in SCENES]


def grid_vocabulary(n_speed: int = 16, n_turn: int = 4) -> MotionVocabulary:
    """A small vocabulary of arcs: 0.5 s at -2..26 m/s, yaw changes -0.3..0.3 rad (every agent type alike)."""
    d = torch.linspace(-1.0, 13.0, n_speed)
    psi = torch.linspace(-0.3, 0.3, n_turn)
    dd, pp = torch.meshgrid(d, psi, indexing="ij")
    t = torch.stack([dd * torch.cos(pp / 2), dd * torch.sin(pp / 2), pp], -1).reshape(-1, 3)
    return MotionVocabulary(torch.stack([t, t, t]))


def small_model(vocab: MotionVocabulary, seed: int = 0) -> PlanR1:
    torch.manual_seed(seed)
    cfg = PlanR1Config(num_tokens=vocab.num_tokens, hidden_dim=32, num_attn_layers=2, num_heads=2)
    model = PlanR1(cfg)
    model.init_plan_from_pred()
    return model.eval()


@pytest.fixture
def one_thread():
    """One intra-op thread: the network's many small operations only contend for the cores otherwise."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
