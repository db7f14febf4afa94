"""CaRL's actor-critic network ("roach_ln2", after Roach) and its checkpoint format.

One :class:`CarlNetwork` is built from an environment's per-env observation shapes and its action dimension:

- ``"raster"`` (uint8, ``(9, 256, 256)``, divided by 255): the Roach CNN, convolutions k5s2 x 4 (8, 16, 24, 32
  channels), k3s2 (64), k3s1 (128), k3s1 (256), each followed by a LayerNorm over (C, H, W) and a ReLU; on
  256 x 256 the maps are 126, 61, 29, 13, 6, 4, 2 pixels wide, so the flattened output is 256 x 2 x 2 = 1024.
- ``"measurements"`` (float, ``(M,)``): an MLP M -> 256 -> 256.
- ``"vector"`` (float, ``(D,)``): an MLP D -> 512 -> 256. CaRL has no vectorised observation; this branch is
  nuTruck's, used in place of the CNN (a raster and a vector observation are never given together).
- fusion: concat(image or vector features, measurement features) -> 512 -> 256 (the 256 "features").
- policy head: 256 -> 256 -> 256 -> 2 x action_dim, giving a Beta(alpha, beta) per action dimension with
  alpha, beta = softplus(.) + 1 (both > 1, so the density is unimodal and its mode is interior).
- value head: concat(features, ``"value"`` (4,): CaRL's critic-only inputs, remaining time, remaining route,
  comfort, TTC) -> 256 -> 256 -> 1. The ``"value"`` input reaches the value head only, never the policy.

``hidden`` (default 256, CaRL's) sets every MLP width: the measurement MLP M -> h -> h, the vector MLP
D -> 2h -> h, the fusion -> 2h -> h, both heads h -> h. A narrower network is nuTruck's option for fast CPU
training with the vectorised observation (an update's cost is its matrix products, ~1/16 at h = 64).

Every hidden layer of the MLPs is Linear -> LayerNorm -> ReLU (CaRL's ``use_layer_norm`` and
``use_layer_norm_policy_head``, both on). The initialisation is CleanRL's (orthogonal, gain sqrt(2) for hidden
layers, 0.01 for the policy output so that the first policy is close to Beta(1.69, 1.69) in every dimension,
1 for the value output); CaRL's own is not part of the reference.

The Beta lives on x in [0, 1]; the environment's action is a = 2x - 1 in [-1, 1]. Log-probabilities and
entropies are those of x (the constant log 2 per dimension of the change of variables is left out: it cancels
in PPO's ratio).

:func:`save_policy` / :func:`load_policy` write and read a self-contained checkpoint (the shapes, the action
pattern, the observation kind, a free config dict and the weights), so that a planner can rebuild the network
at evaluation time without importing the trainer.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.distributions import Beta

CHECKPOINT_FORMAT = "nutruck-carl-policy-v1"
"""The ``format`` entry of a :func:`save_policy` file."""
X_EPS = 1e-6
"""Beta samples are clamped to [X_EPS, 1 - X_EPS] so that their log-density stays finite (float32 sampling can
return exactly 0 or 1 for sharp distributions)."""
RASTER_CONVS = ((8, 5, 2), (16, 5, 2), (24, 5, 2), (32, 5, 2), (64, 3, 2), (128, 3, 1), (256, 3, 1))
"""Roach CNN layers as (out channels, kernel, stride), no padding."""


def _layer(fan_in: int, fan_out: int, gain: float = math.sqrt(2.0)) -> nn.Linear:
    """A linear layer with orthogonal weights (``gain``) and zero bias."""
    layer = nn.Linear(fan_in, fan_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(sizes: tuple[int, ...], out_gain: float | None = None) -> nn.Sequential:
    """Linear -> LayerNorm -> ReLU for each step of ``sizes``; with ``out_gain`` the last step is a plain linear
    output layer with that orthogonal gain instead."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        if out_gain is not None and i == len(sizes) - 2:
            layers.append(_layer(a, b, out_gain))
        else:
            layers += [_layer(a, b), nn.LayerNorm(b), nn.ReLU()]
    return nn.Sequential(*layers)


def roach_cnn(in_channels: int, height: int, width: int) -> tuple[nn.Sequential, int]:
    """The Roach CNN with a LayerNorm over (C, H, W) after each convolution; returns it and its flattened output
    size (1024 for a 256 x 256 input)."""
    layers: list[nn.Module] = []
    c, h, w = in_channels, height, width
    for out, k, s in RASTER_CONVS:
        h, w = (h - k) // s + 1, (w - k) // s + 1
        if h < 1 or w < 1:
            raise ValueError(f"raster {height}x{width} is too small for the Roach CNN")
        layers += [nn.Conv2d(c, out, kernel_size=k, stride=s), nn.LayerNorm((out, h, w)), nn.ReLU()]
        c = out
    layers.append(nn.Flatten())
    return nn.Sequential(*layers), c * h * w


def log_beta_function(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """log B(alpha, beta) = lgamma(alpha) + lgamma(beta) - lgamma(alpha + beta), elementwise."""
    return torch.lgamma(alpha) + torch.lgamma(beta) - torch.lgamma(alpha + beta)


def beta_log_prob(x: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, lbeta: torch.Tensor | None = None) -> torch.Tensor:
    """log Beta(x; alpha, beta) elementwise: (alpha-1) log x + (beta-1) log(1-x) - log B(alpha, beta) (the density of
    ``torch.distributions.Beta``, without its Dirichlet detour and argument checks); ``lbeta`` may be given."""
    lbeta = log_beta_function(alpha, beta) if lbeta is None else lbeta
    return (alpha - 1.0) * torch.log(x) + (beta - 1.0) * torch.log1p(-x) - lbeta


def beta_entropy(alpha: torch.Tensor, beta: torch.Tensor, lbeta: torch.Tensor | None = None) -> torch.Tensor:
    """The Beta's differential entropy elementwise: log B(a, b) - (a-1) psi(a) - (b-1) psi(b) + (a+b-2) psi(a+b)."""
    lbeta = log_beta_function(alpha, beta) if lbeta is None else lbeta
    return (lbeta - (alpha - 1.0) * torch.digamma(alpha) - (beta - 1.0) * torch.digamma(beta)
            + (alpha + beta - 2.0) * torch.digamma(alpha + beta))


def beta_mode(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """The Beta's mode (alpha - 1) / (alpha + beta - 2) in [0, 1] (alpha, beta > 1)."""
    return (alpha - 1.0) / (alpha + beta - 2.0)


class CarlNetwork(nn.Module):
    """CaRL's actor-critic over a dict observation (see the module docstring).

    Args:
        obs_shapes: per-env shapes; ``"measurements"`` (M,) and ``"value"`` (4,), plus either ``"raster"``
            (C, H, W) or ``"vector"`` (D,).
        action_dim: number of action dimensions (12, 4 or 2 for nuTruck's patterns).
        hidden: the MLP width h (256: CaRL's network).
    """

    def __init__(self, obs_shapes: dict[str, tuple[int, ...]], action_dim: int, hidden: int = 256):
        super().__init__()
        self.obs_shapes = {k: tuple(int(s) for s in v) for k, v in obs_shapes.items()}
        self.action_dim = int(action_dim)
        self.hidden = h = int(hidden)
        if ("raster" in self.obs_shapes) == ("vector" in self.obs_shapes):
            raise ValueError(f"obs_shapes needs exactly one of 'raster' and 'vector', got {sorted(self.obs_shapes)}")
        self.obs_kind = "raster" if "raster" in self.obs_shapes else "vector"
        if self.obs_kind == "raster":
            self.encoder, enc_dim = roach_cnn(*self.obs_shapes["raster"])
        else:
            (d,) = self.obs_shapes["vector"]
            self.encoder, enc_dim = mlp((d, 2 * h, h)), h
        (m,) = self.obs_shapes["measurements"]
        (v,) = self.obs_shapes["value"]
        self.measurements = mlp((m, h, h))
        self.fusion = mlp((enc_dim + h, 2 * h, h))
        self.policy_head = mlp((h, h, h, 2 * self.action_dim), out_gain=0.01)
        self.value_head = mlp((h + v, h, h, 1), out_gain=1.0)

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The fused features (N, hidden) of a batch of observations (each (N, *shape)); never sees ``"value"``."""
        if self.obs_kind == "raster":
            enc = self.encoder(obs["raster"].float().mul_(1.0 / 255.0))  # in place: one full-size copy, not two
        else:
            enc = self.encoder(obs["vector"].float())
        return self.fusion(torch.cat([enc, self.measurements(obs["measurements"].float())], dim=-1))

    def _value(self, feats: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.value_head(torch.cat([feats, obs["value"].float()], dim=-1)).squeeze(-1)

    def beta_parameters(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """alpha, beta = softplus(head) + 1, each (N, action_dim)."""
        ab = nn.functional.softplus(self.policy_head(feats)) + 1.0
        return ab[..., : self.action_dim], ab[..., self.action_dim :]

    def distribution(self, feats: torch.Tensor) -> Beta:
        """The policy as a ``torch.distributions.Beta`` over x in [0, 1]^action_dim, batch shape (N, action_dim)."""
        return Beta(*self.beta_parameters(feats), validate_args=False)

    def get_value(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The critic's value (N,) of a batch of observations."""
        return self._value(self.features(obs), obs)

    def get_action_and_value(self, obs: dict[str, torch.Tensor], action: torch.Tensor | None = None):
        """Sample (or, with ``action``, evaluate) the policy.

        Args:
            obs: a batch of observations, each (N, *shape).
            action: (N, action_dim) actions in [-1, 1] to evaluate; None samples new ones.
        Returns:
            action (N, action_dim) in [-1, 1] (= 2x - 1), log-prob of x (N,) summed over dimensions, entropy of
            the Beta (N,) summed over dimensions, value (N,).
        """
        feats = self.features(obs)
        alpha, beta = self.beta_parameters(feats)
        if action is None:
            x = Beta(alpha.detach(), beta.detach(), validate_args=False).sample().clamp(X_EPS, 1.0 - X_EPS)
            action = 2.0 * x - 1.0
        else:
            x = ((action + 1.0) * 0.5).clamp(X_EPS, 1.0 - X_EPS)
        lbeta = log_beta_function(alpha, beta)
        logprob = beta_log_prob(x, alpha, beta, lbeta).sum(-1)
        return action, logprob, beta_entropy(alpha, beta, lbeta).sum(-1), self._value(feats, obs)

    @torch.no_grad()
    def act_deterministic(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The Beta mode (alpha - 1) / (alpha + beta - 2) mapped to [-1, 1]: (N, action_dim)."""
        return 2.0 * beta_mode(*self.beta_parameters(self.features(obs))) - 1.0


def policy_dict(model: CarlNetwork, pattern: str, config: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """The self-contained checkpoint of ``model`` (weights copied to CPU).

    Args:
        model: the network.
        pattern: the action pattern it drives ("A12", "A4", "A2-FRO" or "A2-RWL").
        config: free metadata (e.g. the training config as a dict).
        extra: more entries (e.g. ``global_step``).
    """
    return {
        "format": CHECKPOINT_FORMAT,
        "obs_shapes": {k: list(v) for k, v in model.obs_shapes.items()},
        "action_dim": model.action_dim,
        "hidden": model.hidden,
        "pattern": pattern,
        "obs_kind": model.obs_kind,
        "config": dict(config or {}),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        **extra,
    }


def save_policy(path: str | Path, model: CarlNetwork, pattern: str, config: dict[str, Any] | None = None, **extra: Any) -> Path:
    """Write :func:`policy_dict` of ``model`` to ``path`` (its folder is created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(policy_dict(model, pattern, config, **extra), path)
    return path


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[CarlNetwork, dict[str, Any]]:
    """Read a :func:`save_policy` file (or a trainer checkpoint, which holds one under ``"policy"``).

    Returns:
        the network on ``device`` in eval mode, and the checkpoint's metadata (everything but the weights:
        ``obs_shapes``, ``action_dim``, ``pattern``, ``obs_kind``, ``config``, ...).
    """
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    if ckpt.get("format") != CHECKPOINT_FORMAT and isinstance(ckpt.get("policy"), dict):
        ckpt = ckpt["policy"]
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a CaRL policy checkpoint (format {ckpt.get('format')!r})")
    model = CarlNetwork({k: tuple(v) for k, v in ckpt["obs_shapes"].items()}, ckpt["action_dim"], ckpt.get("hidden", 256))
    model.load_state_dict(ckpt["state_dict"])
    meta = {k: v for k, v in ckpt.items() if k != "state_dict"}
    return model.to(device).eval(), meta
