"""Plan-R1 stage 1: windows, the split by scene, the original's schedule and parameter groups, the loop (losses
fall on a tiny scene set, resume is exact) and the validation metrics."""


import dataclasses

import numpy as np
import torch
from engine_scenarios import straight_scenario

from nutruck.learning.planr1_il import (
    ILConfig,
    evaluate,
    load_model,
    make_windows,
    optimizer_groups,
    split_scenes,
    train_planr1_il,
    warmup_cosine,
)
from nutruck.planning.planr1.model import PlanR1Config, PlanR1Network
from nutruck.planning.planr1.tokens import MotionVocabulary

TINY = PlanR1Config(hidden_dim=16, num_attn_layers=1, num_heads=2, num_tokens=6)


def vocab():
    t = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0], [6.0, 0.0, 0.0], [4.0, 0.3, 0.1], [4.0, -0.3, -0.1]])
    return MotionVocabulary(torch.stack([t, t, t]))


def scenes(n=3, T=121):
    return [straight_scenario(f"s{i}", speed=8.0, num_steps=T, objects=[dict(x=20.0 + 4.0 * i + 8.0 * (np.arange(T) - 20) * 0.1, vx=8.0)])
            for i in range(n)]


def test_split_by_scene_is_deterministic():
    sc = scenes(5)
    sc += [s.replace(id=s.id + "@x") for s in sc]  # an ego-reassigned copy of each scene stays with its scene
    train, held = split_scenes(sc, 0.2)
    assert len(held) == 2 and {s.metadata.scene_id for s in held} == {held[0].metadata.scene_id}
    assert not {s.metadata.scene_id for s in held} & {s.metadata.scene_id for s in train}
    assert [s.id for s in split_scenes(sc[::-1], 0.2)[1]] == [s.id for s in held][::-1]


def test_windows():
    w = make_windows(scenes(2), vocab(), stride=10)
    # 121 samples, first window at 20, last with one future token at <= 115: 20, 30, ..., 110 -> 10 per scenario
    assert len(w) == 20 and w.inputs.num_intervals == 20
    assert w.target.shape == (20, 2, 16, 2)
    # the window at 20 sees 8 s of future; the last (110) only the samples up to 120: two future intervals
    last = [i for i, name in enumerate(w.scenario) if name == "s0"][-1]
    assert w.target_valid[0].all() and w.target_valid[last, :, :2].all() and not w.target_valid[last, :, 2:].any()
    assert (w.inputs.token[0] == 2).all()  # 4 m per 0.5 s
    assert torch.allclose(w.now_velocity[0, :, 0], torch.tensor(8.0))


def test_schedule_and_groups():
    f = warmup_cosine(4, 32)
    assert [f(e) for e in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert abs(f(4) - 0.5 * (1 + np.cos(np.pi / 29))) < 1e-12 and f(32) < f(31)
    m = PlanR1Network(TINY)
    decay, no = optimizer_groups(m, 1e-4)
    assert decay["weight_decay"] == 1e-4 and no["weight_decay"] == 0.0
    assert len(decay["params"]) + len(no["params"]) == len(list(m.parameters()))
    assert all(p.dim() == 2 for p in decay["params"])


def test_training_learns_and_resumes_exactly(tmp_path):
    sc = scenes(3, T=71)  # windows at 20, 30, ..., 60
    cfg = ILConfig(epochs=3, batch_size=4, warmup_epochs=1, lr=3e-3, val_fraction=0.34, seed=3, eval_every=3)
    _, ev = train_planr1_il(sc, vocab(), tmp_path / "a", cfg, TINY, progress=False)
    rows = (tmp_path / "a" / "train.csv").read_text().splitlines()
    assert len(rows) == 4
    # the header is the first row's, and only the last epoch evaluates: the evaluation still has its columns
    ade = rows[0].split(",").index("ade")
    assert rows[1].split(",")[ade] == "nan" and abs(float(rows[3].split(",")[ade]) - ev["ade"]) < 1e-4
    loss = [float(r.split(",")[3]) for r in rows[1:]]
    assert loss[-1] < loss[0]
    assert 0.0 <= ev["val_token_acc"] <= 1.0 and ev["cv_ade"] < 1e-3  # constant velocity is exact on this scene
    # one epoch, stop, two more: the same weights as three at once
    train_planr1_il(sc, vocab(), tmp_path / "b", cfg, TINY, progress=False, stop_after_epochs=1)
    assert torch.load(tmp_path / "b" / "latest.pt", weights_only=False)["epoch"] == 1
    m_resumed, _ = train_planr1_il(sc, vocab(), tmp_path / "b", cfg, TINY, progress=False)
    assert len((tmp_path / "b" / "train.csv").read_text().splitlines()) == 4
    m_full, _, _ = load_model(tmp_path / "a" / "model.pt")
    for (k, p), q in zip(m_full.state_dict().items(), m_resumed.state_dict().values()):
        assert torch.equal(p, q), k
    # a warm start from a's model: its weights before the first step
    warm = dataclasses.replace(cfg, init_from=str(tmp_path / "a" / "model.pt"))
    m_warm, _ = train_planr1_il(sc, vocab(), tmp_path / "c", warm, TINY, progress=False, stop_after_epochs=0)
    for (k, p), q in zip(m_full.state_dict().items(), m_warm.state_dict().values()):
        assert torch.equal(p, q), k
    # stopped one epoch after the last evaluation: model.pt holds the evaluation of what it holds, not the stale one
    late = dataclasses.replace(warm, epochs=4, eval_every=2)
    m_late, ev_late = train_planr1_il(sc, vocab(), tmp_path / "d", late, TINY, progress=False, stop_after_epochs=3)
    _, _, info = load_model(tmp_path / "d" / "model.pt")
    again = evaluate(m_late, make_windows(split_scenes(sc, 0.34)[1], vocab()), vocab())
    assert info["epoch"] == 3 and str(info["eval"]) == str(ev_late) == str(again)  # str: NaN (no 8 s future) equal too


def test_evaluate_constant_velocity_scene():
    w = make_windows(scenes(1, T=71), vocab(), stride=20)
    ev = evaluate(PlanR1Network(TINY), w, vocab())
    assert ev["ego_cv_ade"] < 1e-3 and ev["ego_cvh_ade"] < 1e-3 and ev["cvh_fde"] != ev["cvh_fde"]  # exact; no 8 s future
    assert ev["ade"] > 0 and 0 <= ev["val_token_acc"] <= 1

