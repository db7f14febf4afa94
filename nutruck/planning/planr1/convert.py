"""Checkpoints: the original's Lightning checkpoint loaded into :class:`~.model.PlanR1`, and nuTruck's own format.

The original saves one LightningModule holding both networks: ``state_dict`` keys ``pred_backbone.*``,
``pred_map_encoder.*``, ``pred_decoder_head.*`` and the same with ``plan_`` (964 tensors at the original's
configuration), and ``hyper_parameters`` (``hidden_dim``, ``num_heads``, ``num_attn_layers``, ...).  nuTruck's
modules keep the original's names below those prefixes, so the conversion renames ``pred_backbone.`` to
``pred.backbone.`` and so on, and checks that every tensor finds its place with its shape.

nuTruck's format is a plain ``torch.save`` dict: ``{"format": "nutruck-planr1", "version": 1, "config": {...},
"state_dict": {...}}`` (optionally with the vocabulary under ``"vocabulary"``).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Mapping

import torch

from .model import PlanR1, PlanR1Config

FORMAT = "nutruck-planr1"
VERSION = 1
_PREFIXES = {f"{net}_{part}.": f"{net}.{part}." for net in ("pred", "plan")
             for part in ("backbone", "map_encoder", "decoder_head")}


def config_from_hparams(hparams: Mapping[str, Any]) -> PlanR1Config:
    """A :class:`PlanR1Config` from the original's ``hyper_parameters`` (unknown keys, e.g. the learning
    rate or the reward weights, are ignored; missing ones keep the original's defaults)."""
    names = {f.name for f in fields(PlanR1Config)}
    kwargs = {k: v for k, v in hparams.items() if k in names}
    for key in ("agent_radius", "polygon_radius", "dropout"):
        if key in kwargs:
            kwargs[key] = float(kwargs[key])
    return PlanR1Config(**kwargs)


def convert_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The original's keys renamed to nuTruck's (``pred_backbone.x`` -> ``pred.backbone.x``); a key under no
    known prefix raises KeyError."""
    out = {}
    for key, value in state_dict.items():
        prefix = next((p for p in _PREFIXES if key.startswith(p)), None)
        if prefix is None:
            raise KeyError(f"original checkpoint: unexpected key {key!r}")
        out[_PREFIXES[prefix] + key[len(prefix):]] = value
    return out


def load_original_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> PlanR1:
    """:class:`PlanR1` with the weights of an original Lightning checkpoint (``pre-training.ckpt``,
    ``fine-tuning.ckpt`` or one saved by the original class); strict: every tensor must match in name and
    shape.  The vocabulary is a separate file (the original's ``tokens_1024.pt``)."""
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a Lightning checkpoint (no 'state_dict')")
    model = PlanR1(config_from_hparams(ckpt.get("hyper_parameters", {})))
    _load_strict(model, convert_state_dict(ckpt["state_dict"]), str(path))
    return model.eval()


def save_checkpoint(model: PlanR1, path: str | Path, vocabulary: Mapping[str, torch.Tensor] | None = None,
                    extra: Mapping[str, Any] | None = None) -> None:
    """Write nuTruck's checkpoint format (see the module docstring)."""
    blob = {"format": FORMAT, "version": VERSION, "config": asdict(model.cfg),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}}
    if vocabulary is not None:
        blob["vocabulary"] = {k: torch.as_tensor(v).cpu() for k, v in vocabulary.items()}
    if extra:
        blob.update(extra)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[PlanR1, dict]:
    """A model saved by :func:`save_checkpoint` (or, recognised by its ``state_dict`` keys, an original
    Lightning checkpoint), and the whole saved dict (its ``"vocabulary"`` if one was saved)."""
    blob = torch.load(path, map_location=map_location, weights_only=False)
    if blob.get("format") != FORMAT:
        if "state_dict" in blob and any(k.startswith("pred_") for k in blob["state_dict"]):
            return load_original_checkpoint(path, map_location), blob
        raise ValueError(f"{path}: neither a {FORMAT} checkpoint nor an original Plan-R1 one")
    model = PlanR1(PlanR1Config(**blob["config"]))
    _load_strict(model, blob["state_dict"], str(path))
    return model.eval(), blob


def _load_strict(model: PlanR1, state_dict: Mapping[str, torch.Tensor], where: str) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    wrong = sorted(k for k in set(own) & set(state_dict) if tuple(own[k].shape) != tuple(state_dict[k].shape))
    if missing or unexpected or wrong:
        raise ValueError(f"{where}: {len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected "
                         f"(e.g. {unexpected[:3]}), {len(wrong)} of another shape (e.g. {wrong[:3]})")
    model.load_state_dict(state_dict, strict=True)
