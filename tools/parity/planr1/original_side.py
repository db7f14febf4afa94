"""The original Plan-R1 on nuTruck's inputs: run in the original's venv (torch, torch_geometric 2.3.1,
pytorch_lightning, torchmetrics, shapely, matplotlib), never in nuTruck's; imports nothing of nuTruck.

    python original_side.py --repo ORIGINAL_TREE --inputs W/inputs.pt --vocab W/vocab.pt --out W/original \
        [--hidden-dim 128 --num-heads 8 --num-attn-layers 6 --seed 0]

Reads the padded inputs that ``nutruck_side.py inputs`` wrote (a dict of tensors), builds the original's
HeteroData batch from them (padding dropped, edge lists from the adjacencies), instantiates the original class
``PlanR1(mode='pred')`` with a fixed seed, saves its weights in the Lightning checkpoint layout (and loads them
back through ``PlanR1.load_from_checkpoint`` to prove the layout), then writes to ``--out/outputs.pt``: the
training-mode logits of the full sequence (computed in eval mode), and the original's 16-token inference from
the first 4 intervals (``pred_inference``: its tokens, poses, validity and the logits of every step).
"""

from __future__ import annotations

import argparse
import os
import sys
import types
from pathlib import Path

import torch


def stub_torch_scatter() -> None:
    """The original's reward modules import torch_scatter at import time; the network never calls it."""
    if "torch_scatter" in sys.modules:
        return
    mod = types.ModuleType("torch_scatter")

    def unused(*_args, **_kwargs):
        raise RuntimeError("torch_scatter is stubbed out: only the network runs here")

    mod.scatter_max = mod.scatter_min = mod.scatter_add = mod.scatter_mean = unused
    sys.modules["torch_scatter"] = mod


def to_heterodata(x: dict, b: int, history: int | None):
    """Scenario ``b`` of the padded inputs as the original's HeteroData (``history``: only the first
    intervals in the ``infer_*`` fields, as the original's token builder stores them)."""
    from torch_geometric.data import HeteroData

    agents = x["agent_valid"][b]
    polys = x["polygon_valid"][b]
    seg = x["segment_valid"][b][polys]
    d = HeteroData()
    n = int(agents.sum())
    d["agent"].num_nodes = n
    d["agent"].box = x["agent_box"][b][agents]
    d["agent"].type = x["agent_type"][b][agents].to(torch.uint8)
    d["agent"].identity = x["agent_identity"][b][agents].to(torch.uint8)
    d["agent"].recon_token = x["token"][b][agents]
    d["agent"].recon_token_mask = x["token_valid"][b][agents]
    d["agent"].recon_position = x["position"][b][agents]
    d["agent"].recon_heading = x["heading"][b][agents]
    d["agent"].recon_valid_mask = x["pose_valid"][b][agents]
    d["agent"].position = x["position"][b][agents]  # read only for its device
    h = history if history is not None else x["token"].shape[2]
    d["agent"].infer_token = x["token"][b][agents][:, :h]
    d["agent"].infer_token_mask = x["token_valid"][b][agents][:, :h]
    d["agent"].infer_position = x["position"][b][agents][:, :h]
    d["agent"].infer_heading = x["heading"][b][agents][:, :h]
    d["agent"].infer_valid_mask = x["pose_valid"][b][agents][:, :h]

    m = int(polys.sum())
    d["polygon"].num_nodes = m
    d["polygon"].position = x["polygon_position"][b][polys]
    d["polygon"].heading = x["polygon_heading"][b][polys]
    d["polygon"].heading_valid_mask = x["polygon_heading_valid"][b][polys]
    d["polygon"].type = x["polygon_type"][b][polys].to(torch.uint8)
    d["polygon"].speed_limit = x["polygon_speed_limit"][b][polys]
    d["polygon"].speed_limit_valid_mask = x["polygon_speed_limit_valid"][b][polys]
    d["polygon"].on_route_mask = x["polygon_on_route"][b][polys]
    d["polygon"].traffic_light = x["polygon_traffic_light"][b][polys].to(torch.uint8)

    d["polyline"].num_nodes = int(seg.sum())
    d["polyline"].position = x["segment_position"][b][polys][seg]
    d["polyline"].heading = x["segment_heading"][b][polys][seg]
    d["polyline"].length = x["segment_length"][b][polys][seg]
    owner = torch.arange(m).unsqueeze(1).expand_as(seg)[seg]
    d["polyline", "polygon"].polyline_to_polygon_edge_index = torch.stack([torch.arange(owner.numel()), owner])
    for name, key in (("polygon_left", "left_edge_index"), ("polygon_right", "right_edge_index"),
                      ("polygon_incoming", "incoming_edge_index"), ("polygon_outgoing", "outgoing_edge_index")):
        adjacency = x[name][b][polys][:, polys]
        d["polygon", "polygon"][key] = adjacency.nonzero().t().contiguous()
    return d


def unpad(flat: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """Flat per-agent rows (the original's batch order) back into the padded ``(B, N, ...)`` layout."""
    out = flat.new_zeros(*agent_valid.shape, *flat.shape[1:])
    out[agent_valid] = flat
    return out


def time_original(model, x: dict, bsz: int, args) -> None:
    """Wall and CPU seconds of ``pred_inference`` (16 tokens from the history) and of one training step's
    forward and backward (the original's ``training_step`` loss), as one JSON line."""
    import json
    import time

    from torch_geometric.data import Batch

    hist = Batch.from_data_list([to_heterodata(x, b, args.history) for b in range(bsz)])
    full = Batch.from_data_list([to_heterodata(x, b, None) for b in range(bsz)])
    out = {"batch": bsz}
    with torch.no_grad():
        w, c = time.perf_counter(), time.process_time()
        model.pred_inference(hist)
        out["rollout_wall_s"], out["rollout_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    model.train()
    w, c = time.perf_counter(), time.process_time()
    model.training_step(full).backward()
    out["train_wall_s"], out["train_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    model.eval()
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", required=True, help="the original's source tree (git archive of Plan-R1)")
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--vocab", required=True, help="token dict {Vehicle, Pedestrian, Bicycle} -> (V, 3)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--hidden-dim", type=int, default=128)
    ap.add_argument("--num-heads", type=int, default=8)
    ap.add_argument("--num-attn-layers", type=int, default=6)
    ap.add_argument("--num-hops", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--history", type=int, default=4, help="intervals of history the inference starts from")
    ap.add_argument("--time", action="store_true",
                    help="only time the 16-token inference and a training step (forward + backward); one JSON line")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()

    if args.time:
        torch.set_num_threads(args.threads)
    stub_torch_scatter()
    repo = str(Path(args.repo).resolve())
    sys.path.insert(0, repo)
    os.chdir(repo)
    from model.PlanR1 import PlanR1  # the original class
    from torch_geometric.data import Batch

    x = torch.load(args.inputs)
    vocab = torch.load(args.vocab)
    num_tokens = int(vocab["Vehicle"].shape[0])
    torch.manual_seed(args.seed)
    model = PlanR1(mode="pred", token_dict_path=str(Path(args.vocab).resolve()), num_tokens=num_tokens,
                   hidden_dim=args.hidden_dim, num_heads=args.num_heads, num_attn_layers=args.num_attn_layers,
                   num_hops=args.num_hops)
    # layer norms start at 1 and biases at 0: perturb them, so that a wrong mapping cannot hide behind them
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or ".mha_prenorm" in name or "ffn_prenorm" in name or ".mlp.1." in name:
                p.add_(0.1 * torch.randn_like(p))
    model.eval()
    bsz = x["agent_valid"].shape[0]
    if args.time:
        time_original(model, x, bsz, args)
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import pytorch_lightning as pl
    ckpt = {"epoch": 0, "global_step": 0, "pytorch-lightning_version": pl.__version__,
            "state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}
    torch.save(ckpt, out / "original.ckpt")
    reloaded = PlanR1.load_from_checkpoint(str(out / "original.ckpt"), map_location="cpu",
                                           token_dict_path=str(Path(args.vocab).resolve()))
    same = all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), reloaded.state_dict().values()))
    print(f"checkpoint: {len(ckpt['state_dict'])} tensors, "
          f"{sum(p.numel() for p in model.parameters()):,} parameters, reloads equal: {same}")

    with torch.no_grad():
        data = Batch.from_data_list([to_heterodata(x, b, None) for b in range(bsz)])
        g = model.pred_map_encoder(data=data)
        logits = model.pred_decoder_head(model.pred_backbone(data=data, g_embs=g))

        step_logits = []
        hook = model.pred_decoder_head.register_forward_hook(lambda _m, _i, o: step_logits.append(o.clone()))
        hist = Batch.from_data_list([to_heterodata(x, b, args.history) for b in range(bsz)])
        data_out, position, heading, valid = model.pred_inference(hist)
        hook.remove()
    av = x["agent_valid"]
    result = {
        "logits": unpad(logits, av),
        "rollout_logits": unpad(torch.stack(step_logits, 1), av),
        "rollout_token": unpad(data_out["agent"]["infer_token"][:, args.history:], av),
        "rollout_position": unpad(position, av),
        "rollout_heading": unpad(heading, av),
        "rollout_valid": unpad(valid, av),
        "map_embeddings": g,
    }
    torch.save(result, out / "outputs.pt")
    print(f"original: logits {tuple(result['logits'].shape)}, rollout {tuple(result['rollout_position'].shape)}")


if __name__ == "__main__":
    main()
