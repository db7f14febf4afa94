"""The fixture ``tests/data/planr1/dense_reference.pt``: the outputs of the dense, padded implementation of
Plan-R1's network (nuTruck commit 9375096, before the gathered edge lists) on shipped scenes, where most
token-polygon and agent-agent pairs are out of range or padding.  ``tests/test_planr1_model.py`` checks that
the current network reproduces them.

    git -C . worktree add /tmp/dense 9375096 && cd /tmp/dense && ../path/.venv/bin/python \\
        tools/parity/planr1/dense_reference.py --out tests/data/planr1/dense_reference.pt

Contents: ``inputs`` (a 20-interval training batch of 3 scenes, ``PlanR1Inputs.as_dict``), ``config``, the
``pred`` and ``plan`` state dicts (hidden 16, 2 layers, 2 heads, 64 tokens, norms and biases moved off 1 and 0),
``vocabulary`` (3, 64, 3), ``logits`` of ``pred`` on the whole batch, the greedy 10-token rollout of the pair
(``rollout_*``: tokens, poses, logits) from the first 4 intervals (these for the valid agents only, ``[agent_valid]``), and ``agent_pairs``/``map_pairs``: the
numbers of valid and of all (padded) pairs of the agent-agent and map blocks.
"""

from __future__ import annotations

import argparse

import torch

from nutruck.features import planr1 as features
from nutruck.planning.planr1.encode import build_inputs
from nutruck.planning.planr1.model import PlanR1, PlanR1Config, agent_edges, map_edges
from nutruck.planning.planr1.rollout import rollout
from nutruck.planning.planr1.tokens import MotionVocabulary
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios

SCENES = (0, 3, 4)
CONFIG = dict(num_tokens=64, hidden_dim=16, num_attn_layers=2, num_heads=2)


def vocabulary() -> MotionVocabulary:
    d, psi = torch.meshgrid(torch.linspace(-1.0, 13.0, 16), torch.linspace(-0.3, 0.3, 4), indexing="ij")
    t = torch.stack([d * torch.cos(psi / 2), d * torch.sin(psi / 2), psi], -1).reshape(-1, 3)
    return MotionVocabulary(torch.stack([t, t, t]))


def model() -> PlanR1:
    torch.manual_seed(0)
    m = PlanR1(PlanR1Config(**CONFIG))
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith("bias") or "norm" in name or ".mlp.1." in name:
                p.add_(0.1 * torch.randn_like(p))
    return m.eval()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenes = load_scenarios()
    batch = collate([scenes[i] for i in SCENES])
    vocab = vocabulary()
    inp, _ = build_inputs(batch, batch.sim_start.clone(), vocab, max_agents=features.MAX_AGENTS_SIM,
                          future=features.FUTURE_STEPS, simulation=True)
    m = model()
    cfg = m.cfg
    valid = inp.pose_valid & inp.agent_valid.unsqueeze(-1)
    me = map_edges(inp.position, inp.heading, valid, inp, cfg.polygon_radius)
    ae = agent_edges(inp.position.transpose(1, 2), inp.heading.transpose(1, 2), valid.transpose(1, 2), cfg.agent_radius)
    with torch.no_grad():
        logits = m.pred(inp)
        out = rollout(m.pred, inp.intervals(0, 4), vocab.table, num_steps=10, plan=m.plan, return_logits=True)
    av = inp.agent_valid
    torch.save({"inputs": inp.as_dict(), "config": CONFIG, "pred": m.pred.state_dict(), "plan": m.plan.state_dict(),
                "vocabulary": vocab.table, "logits": logits[av], "rollout_token": out.token[av],
                "rollout_position": out.position[av], "rollout_heading": out.heading[av],
                "rollout_logits": out.logits[av],
                "agent_pairs": (int(ae.mask.sum()), ae.mask.numel()),
                "map_pairs": (int(me.mask.sum()), valid.numel() * inp.num_polygons)}, args.out)
    print("agents", inp.agent_valid.sum(1).tolist(), "polygons", inp.polygon_valid.sum(1).tolist(),
          "agent pairs valid/all", int(ae.mask.sum()), ae.mask.numel(),
          "map pairs valid/all", int(me.mask.sum()), valid.numel() * inp.num_polygons)


if __name__ == "__main__":
    main()
