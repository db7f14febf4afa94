"""nuTruck's side of the Plan-R1 parity check (run in nuTruck's venv).

    python tools/parity/planr1/nutruck_side.py inputs --out W [--batch 2 --agents 12 --tokens 1024 --seed 0]
    python tools/parity/planr1/nutruck_side.py compare --work W [--fixture tests/data/planr1]

``inputs`` writes ``W/inputs.pt`` (random scenes as padded :class:`PlanR1Inputs`, a dict of tensors) and
``W/vocab.pt`` (a random vocabulary of ``--tokens`` entries per agent type, or ``--vocab FILE``, e.g. the
original's ``tokens/tokens_1024.pt``, which then stays outside the repository).  ``compare`` loads the
checkpoint the original wrote (``W/original/original.ckpt``) through :mod:`nutruck.planning.planr1.convert`,
runs nuTruck's network on the same inputs and prints the largest differences to the original's outputs
(``W/original/outputs.pt``); it exits 1 when logits differ by more than 1e-5 or the decoded trajectory differs.
``--fixture DIR`` also copies inputs, vocabulary, checkpoint and the original's outputs there (what
``tests/test_planr1_model.py`` replays).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

from nutruck.planning.planr1.convert import load_original_checkpoint
from nutruck.planning.planr1.inputs import PlanR1Inputs
from nutruck.planning.planr1.rollout import rollout
from nutruck.planning.planr1.synthetic import random_batch

TOL = 1e-5


def random_vocabulary(generator: torch.Generator, num_tokens: int) -> dict[str, torch.Tensor]:
    """(dx, dy, dpsi) per 0.5 s: vehicles up to about 13 m, pedestrians and bicycles slower."""
    def one(reach: float) -> torch.Tensor:
        dx = reach * torch.rand(num_tokens, generator=generator) - 0.1 * reach
        dy = 0.15 * reach * (torch.rand(num_tokens, generator=generator) - 0.5)
        dpsi = 0.6 * (torch.rand(num_tokens, generator=generator) - 0.5)
        return torch.stack([dx, dy, dpsi], -1)
    return {"Vehicle": one(13.0), "Pedestrian": one(1.5), "Bicycle": one(5.0)}


def shipped_scenes(count: int, vocab: dict) -> PlanR1Inputs:
    """The first ``count`` shipped scenes at their simulation start, through nuTruck's Plan-R1 features and
    tokeniser (``nutruck.planning.planr1.encode``, the planr1-data branch), 4 intervals of history and 16 of
    future."""
    from nutruck.planning.planr1.encode import build_inputs
    from nutruck.planning.planr1.tokens import MotionVocabulary
    from nutruck.scenario.batch import collate
    from nutruck.scenario.io import load_scenarios

    batch = collate(load_scenarios()[:count])
    inputs, _ = build_inputs(batch, batch.sim_start.clone(), MotionVocabulary.from_dict(vocab))
    return inputs


def cmd_inputs(args) -> None:
    g = torch.Generator().manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    vocab = torch.load(args.vocab) if args.vocab else random_vocabulary(g, args.tokens)
    num_tokens = int(vocab["Vehicle"].shape[0])
    if args.scenes:
        x = shipped_scenes(args.scenes, vocab)
    else:
        x = random_batch(g, args.batch, num_agents=args.agents, num_lanes=args.lanes,
                         num_other_polygons=args.other_polygons, num_tokens=num_tokens)
    torch.save(x.as_dict(), out / "inputs.pt")
    torch.save({k: v.float() for k, v in vocab.items()}, out / "vocab.pt")
    print(f"inputs: B={x.batch_size} N={x.num_agents} T={x.num_intervals} M={x.num_polygons} S={x.num_segments}, "
          f"vocabulary of {num_tokens}")


def cmd_compare(args) -> int:
    work = Path(args.work)
    x = PlanR1Inputs.from_dict(torch.load(work / "inputs.pt"))
    vocab = torch.load(work / "vocab.pt")
    ref = torch.load(work / "original" / "outputs.pt")
    model = load_original_checkpoint(work / "original" / "original.ckpt")
    net = model.pred
    with torch.no_grad():
        logits = net(x)
        hist = x.intervals(0, args.history)
        cached = rollout(net, hist, vocab, return_logits=True)
        recomputed = rollout(net, hist, vocab, use_cache=False, return_logits=True)
    av = x.agent_valid
    d_logits = (logits - ref["logits"])[av].abs().max().item()
    d_step = (cached.logits - ref["rollout_logits"])[av].abs().max().item()
    token_diff = int((cached.token != ref["rollout_token"])[av].sum())
    d_pos = (cached.position - ref["rollout_position"])[av].abs().max().item()
    d_head = (cached.heading - ref["rollout_heading"])[av].abs().max().item()
    valid_same = bool(torch.equal(cached.valid[av], ref["rollout_valid"][av]))
    d_cache = (cached.logits - recomputed.logits)[av].abs().max().item()
    print(f"agents {int(av.sum())}, intervals {x.num_intervals}, logits {tuple(logits.shape)}")
    print(f"max |logit diff| forward: {d_logits:.3e}")
    print(f"max |logit diff| rollout steps: {d_step:.3e}")
    print(f"rollout tokens differing: {token_diff} of {int(av.sum()) * cached.token.shape[-1]}")
    print(f"max |position diff| {d_pos:.3e} m, max |heading diff| {d_head:.3e} rad, validity equal: {valid_same}")
    print(f"KV cache vs recompute: max |logit diff| {d_cache:.3e}, tokens equal: "
          f"{bool(torch.equal(cached.token, recomputed.token))}")
    ok = d_logits <= TOL and d_step <= TOL and token_diff == 0 and d_pos <= 1e-4 and valid_same
    if args.fixture:
        dst = Path(args.fixture)
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copy(work / "inputs.pt", dst / "inputs.pt")
        shutil.copy(work / "vocab.pt", dst / "vocab.pt")
        shutil.copy(work / "original" / "original.ckpt", dst / "original.ckpt")
        keep = {k: v for k, v in ref.items() if k != "map_embeddings"}
        torch.save(keep, dst / "original_outputs.pt")
        print(f"fixture written to {dst}")
    print("PARITY OK" if ok else "PARITY FAILED")
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("inputs")
    a.add_argument("--out", required=True)
    a.add_argument("--batch", type=int, default=2)
    a.add_argument("--agents", type=int, default=12)
    a.add_argument("--lanes", type=int, default=18)
    a.add_argument("--other-polygons", type=int, default=12)
    a.add_argument("--tokens", type=int, default=1024)
    a.add_argument("--vocab", default=None)
    a.add_argument("--scenes", type=int, default=0, help="the first N shipped scenes instead of random ones")
    a.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare")
    c.add_argument("--work", required=True)
    c.add_argument("--history", type=int, default=4)
    c.add_argument("--fixture", default=None)
    args = ap.parse_args()
    if args.cmd == "inputs":
        cmd_inputs(args)
        return 0
    return cmd_compare(args)


if __name__ == "__main__":
    sys.exit(main())
