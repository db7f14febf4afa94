"""The tokeniser against the original's ``TokenBuilder`` on the shipped scenes (run in nuTruck's venv; the
original tree is only read, never imported by nuTruck itself):

    python tools/parity/planr1/tokens_side.py --repo ORIGINAL_TREE [--vocab FILE] [--stride 10]

For every shipped scene and every window (one every ``--stride`` samples with 2 s of history), nuTruck's
features (:func:`nutruck.planning.planr1.encode`'s agent part) go through both tokenisers: the original's
transform (``transforms/token_builder.py``, fed the same ``agent`` dict it reads in its HeteroData) and
:func:`nutruck.planning.planr1.encode.tokenize_agents`.  Prints how many (agent, interval) tokens agree, the
largest difference of the reconstructed poses, and the reconstruction error against the recorded poses.
``torch_geometric`` is stubbed (the transform only subclasses its ``BaseTransform``).
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import torch

from nutruck.features import planr1 as features
from nutruck.planning.planr1.encode import TRUCK_BOX, tokenize_agents
from nutruck.planning.planr1.tokens import MotionVocabulary, wrap_angle
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios


def original_token_builder(repo: Path, vocab_path: Path):
    tg = types.ModuleType("torch_geometric")
    tgt = types.ModuleType("torch_geometric.transforms")
    tgt.BaseTransform = object
    tg.transforms = tgt
    sys.modules.setdefault("torch_geometric", tg)
    sys.modules.setdefault("torch_geometric.transforms", tgt)
    sys.path.insert(0, str(repo))
    from transforms.token_builder import TokenBuilder  # noqa: PLC0415  (the original's, read-only)

    return TokenBuilder(str(vocab_path), 5, 20)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", type=Path, required=True)
    ap.add_argument("--vocab", type=Path, default=None, help="default: the original's tokens/tokens_1024.pt")
    ap.add_argument("--stride", type=int, default=10)
    a = ap.parse_args()
    vocab_path = a.vocab or a.repo / "tokens" / "tokens_1024.pt"
    builder = original_token_builder(a.repo, vocab_path)
    vocab = MotionVocabulary.load(vocab_path)
    b = collate(load_scenarios())
    agree = total = 0
    dpos = dhead = 0.0
    errs, herrs = [], []
    k = 0
    while True:
        index = torch.full((b.batch_size,), features.HISTORY_STEPS) + k * a.stride
        ok = index <= b.num_steps - 1 - features.FUTURE_STEPS
        if not ok.any():
            break
        k += 1
        ag = features.agents_at(b, index.clamp(max=b.ego_xy.shape[1] - 1), *TRUCK_BOX)
        ours = tokenize_agents(vocab, ag)
        for row in ok.nonzero().squeeze(1).tolist():
            n = int(ag.valid[row].sum())
            data = {"agent": {"position": ag.position[row, :n].clone(), "heading": ag.heading[row, :n].clone(),
                              "velocity": ag.velocity[row, :n].clone(), "visible_mask": ag.visible[row, :n].clone(),
                              "type": ag.type[row, :n].to(torch.uint8)}}
            theirs = builder(data)["agent"]
            m = theirs["recon_token_mask"]
            agree += int((theirs["recon_token"] == ours.token[row, :n])[m].sum())
            total += int(m.sum())
            v = theirs["recon_valid_mask"]
            dpos = max(dpos, float((theirs["recon_position"] - ours.position[row, :n]).abs()[v].amax())) if v.any() else dpos
            dhead = max(dhead, float(wrap_angle(theirs["recon_heading"] - ours.heading[row, :n]).abs()[v].amax())) if v.any() else dhead
            rec = ag.position[row, :n, 5::5]
            errs.append(torch.linalg.vector_norm(ours.position[row, :n] - rec, dim=-1)[ours.token_valid[row, :n]])
            herrs.append(wrap_angle(ours.heading[row, :n] - ag.heading[row, :n, 5::5]).abs()[ours.token_valid[row, :n]])
    e, h = torch.cat(errs), torch.cat(herrs)
    print(f"tokens agreeing with the original: {agree}/{total} ({100 * agree / max(total, 1):.4f} %)")
    print(f"largest reconstructed-pose difference: position {dpos:.3g} m, heading {dhead:.3g} rad")
    print(f"reconstruction error against the recorded poses ({len(e)} tokens): position mean {e.mean():.4f} m, "
          f"max {e.max():.4f} m; heading mean {h.mean():.5f} rad, max {h.max():.4f} rad")
    return 0 if agree == total else 1


if __name__ == "__main__":
    sys.exit(main())
