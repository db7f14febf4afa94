"""The building blocks of Plan-R1's network: a two-layer MLP, the graph-attention block, and the plane geometry
its edge features use.

:class:`GraphAttention` keeps the original's parameters under the original's names (``q``, ``k``, ``v``,
``edge_k``, ``edge_v``, ``ffn``, the four pre-norms), so that a checkpoint maps onto it name for name, and it
computes the original's update:

    x = LN_dst(x_dst) + sum_j softmax_j(q_i . (k_j + e_k,ij) / sqrt(d_head)) (v_j + e_v,ij)
    out = x + FFN(LN_ffn(x))

with ``k_j = W_k LN_src(x_src,j)``, ``e_k,ij = W_ek LN_edge(e_ij)`` (the same for values), eight heads and no
output projection.  The residual adds to the *normalised* query (the original's quirk, kept).  A query with no
valid key gets a zero attention term, as a node without incoming edges does in the original's message passing.

Two ways to supply the keys: :meth:`GraphAttention.attend` takes them padded, ``(..., K, D)`` with a mask
``(..., K)``, for small dense neighbourhoods (the backbone's temporal window of 7 intervals, a polygon's
segments), and :meth:`GraphAttention.attend_edges` takes a flat edge list and normalises with a scatter softmax,
for sparse ones (the backbone's nearby polygons and nearby agents, whose radius graphs keep a few percent of
the padded pairs, and the map encoder's multi-hop lane graph, a multiset of edges).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

SOFTMAX_EPS = 1e-16  # the original's softmax adds this to the denominator


def init_weights(module: nn.Module) -> None:
    """The original's initialisation: Xavier-uniform linear weights and zero biases, orthogonal embeddings,
    unit layer norms."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.orthogonal_(module.weight)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class TwoLayerMLP(nn.Module):
    """Linear -> LayerNorm -> ReLU -> Linear, as ``self.mlp`` (indices 0, 1, 3 hold the parameters)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(input_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(),
                                 nn.Linear(hidden_dim, output_dim))
        self.apply(init_weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., input_dim)`` -> ``(..., output_dim)``."""
        return self.mlp(x)


def masked_mlp(mlp: nn.Module, x: torch.Tensor, mask: torch.Tensor, out_dim: int) -> torch.Tensor:
    """``mlp`` applied to the entries of ``x`` ``(..., F)`` where ``mask`` ``(...)`` is True, zero elsewhere:
    ``(..., out_dim)``.  Padded edges cost nothing."""
    out = x.new_zeros(*mask.shape, out_dim)
    if bool(mask.any()):
        out[mask] = mlp(x[mask]).to(out.dtype)
    return out


class GraphAttention(nn.Module):
    """One pre-norm graph-attention block with edge features (see the module docstring for the update).

    ``if_self_attention``: queries and keys come from the same node set (one pre-norm, ``mha_prenorm_src``);
    otherwise keys are normalised by ``mha_prenorm_src`` and queries by ``mha_prenorm_dst``."""

    def __init__(self, hidden_dim: int, num_heads: int, dropout: float, has_edge_attr: bool = True,
                 if_self_attention: bool = True) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = hidden_dim // num_heads
        self.has_edge_attr = has_edge_attr
        self.if_self_attention = if_self_attention
        self.q = nn.Linear(hidden_dim, hidden_dim)
        self.k = nn.Linear(hidden_dim, hidden_dim)
        self.v = nn.Linear(hidden_dim, hidden_dim)
        if has_edge_attr:
            self.edge_k = nn.Linear(hidden_dim, hidden_dim)
            self.edge_v = nn.Linear(hidden_dim, hidden_dim)
        self.ffn = nn.Sequential(nn.Linear(hidden_dim, hidden_dim * 4), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden_dim * 4, hidden_dim))
        self.attn_drop = nn.Dropout(dropout)
        self.mha_prenorm_src = nn.LayerNorm(hidden_dim)
        if not if_self_attention:
            self.mha_prenorm_dst = nn.LayerNorm(hidden_dim)
        if has_edge_attr:
            self.mha_prenorm_edge = nn.LayerNorm(hidden_dim)
        self.ffn_prenorm = nn.LayerNorm(hidden_dim)
        self.apply(init_weights)

    # the pieces --------------------------------------------------------------------------------------------
    def norm_src(self, x: torch.Tensor) -> torch.Tensor:
        """The keys' pre-norm."""
        return self.mha_prenorm_src(x)

    def norm_dst(self, x: torch.Tensor) -> torch.Tensor:
        """The queries' pre-norm (the keys' one in self-attention)."""
        return self.mha_prenorm_src(x) if self.if_self_attention else self.mha_prenorm_dst(x)

    def keys_values(self, x_src_normed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Key and value projections ``(..., D)`` of normalised source nodes (what a cache keeps)."""
        return self.k(x_src_normed), self.v(x_src_normed)

    def _edge_projection(self, linear: nn.Linear, edge_hat: torch.Tensor) -> torch.Tensor:
        """``linear(LN_edge(e))`` ``(E, D)`` from the standardised edges ``edge_hat`` ``(E, D)``: the norm's scale
        folded into the weight, its shift into the bias."""
        gamma, beta = self.mha_prenorm_edge.weight, self.mha_prenorm_edge.bias
        return F.linear(edge_hat, linear.weight * gamma, linear.weight @ beta + linear.bias)

    def finish(self, x_dst_normed: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
        """Residual on the normalised query, then the feed-forward block."""
        x = x_dst_normed + attn
        return x + self.ffn(self.ffn_prenorm(x))

    # padded keys -------------------------------------------------------------------------------------------
    def attend(self, x_dst_normed: torch.Tensor, k: torch.Tensor, v: torch.Tensor, edge_hat: torch.Tensor | None,
               mask: torch.Tensor) -> torch.Tensor:
        """Attention of each query over its own K padded keys.

        x_dst_normed: ``(..., D)``; k, v: ``(..., K, D)``; edge_hat: ``(..., K, D)`` the edge embeddings
        standardised (:func:`standardise`: the edge pre-norm without its scale and shift, shared by every
        layer) or None; mask: bool ``(..., K)``, the valid keys.  Returns the attention term ``(..., D)`` (zero
        for a query without valid keys).

        The edge terms are computed in factored form, the same sums in another order: the query is carried
        through the edge key projection once, ``q . W_ek (g * e + b) = (g * W_ek^T q) . e + ...``, and the
        attention-weighted mean of the edges through the edge value projection once per query, so that an
        edge costs two dot products of length D per head instead of two D x D projections."""
        h, d = self.num_heads, self.head_dim
        q = self.q(x_dst_normed).unflatten(-1, (h, d))                              # (..., H, d)
        score = (q.unsqueeze(-3) * k.unflatten(-1, (h, d))).sum(-1)                 # (..., K, H)
        if self.has_edge_attr:
            score = score + self._edge_score(q, edge_hat)
        weight = self.attn_drop(masked_softmax(score / math.sqrt(d), mask.unsqueeze(-1), dim=-2))
        out = (weight.unsqueeze(-1) * v.unflatten(-1, (h, d))).sum(-3)
        if self.has_edge_attr:
            out = out + self._edge_value(weight, edge_hat)
        return out.flatten(-2)

    def _edge_score(self, q: torch.Tensor, edge_hat: torch.Tensor) -> torch.Tensor:
        """``q . (W_ek LN_edge(e) + b_ek)`` per head: q ``(..., H, d)``, edge_hat ``(..., K, D)`` ->
        ``(..., K, H)``.  The norm's scale is folded into ``W_ek``, its shift into the bias."""
        h, d = self.num_heads, self.head_dim
        gamma, beta = self.mha_prenorm_edge.weight, self.mha_prenorm_edge.bias
        w_k = self.edge_k.weight * gamma                                                # W_ek diag(g)
        bias = (self.edge_k.weight @ beta + self.edge_k.bias).view(h, d)                # W_ek b + b_ek
        q_e = torch.einsum("...hd,hdc->...hc", q, w_k.view(h, d, -1))                   # (..., H, D)
        const = (q * bias).sum(-1)                                                      # (..., H)
        return torch.matmul(q_e, edge_hat.transpose(-1, -2)).transpose(-1, -2) + const.unsqueeze(-2)

    def _edge_value(self, weight: torch.Tensor, edge_hat: torch.Tensor) -> torch.Tensor:
        """``sum_k w_k (W_ev LN_edge(e_k) + b_ev)`` per head: weight ``(..., K, H)``, edge_hat ``(..., K, D)``
        -> ``(..., H, d)``."""
        h, d = self.num_heads, self.head_dim
        gamma, beta = self.mha_prenorm_edge.weight, self.mha_prenorm_edge.bias
        w_v = (self.edge_v.weight * gamma).view(h, d, -1)
        shift = (self.edge_v.weight @ beta + self.edge_v.bias).view(h, d)
        mean_e = torch.matmul(weight.transpose(-1, -2), edge_hat)                       # (..., H, D)
        return torch.einsum("...hc,hdc->...hd", mean_e, w_v) + weight.sum(-2).unsqueeze(-1) * shift

    # an edge list ------------------------------------------------------------------------------------------
    def attend_edges(self, x_dst_normed: torch.Tensor, k: torch.Tensor, v: torch.Tensor, edge_hat: torch.Tensor | None,
                     src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
        """Attention over an edge list, each query over exactly its own edges (duplicated edges count twice, as
        in the original's message passing).

        x_dst_normed: ``(Q, D)``; k, v: ``(S, D)`` the keys and values of the source nodes; edge_hat: ``(E, D)``
        the edge embeddings standardised (:func:`standardise`) or None; src, dst: int64 ``(E,)``, indices into
        the sources and the queries.  Returns the attention term ``(Q, D)`` (zero for a query without edges).

        The edge terms are the original's, ``W_ek LN_edge(e) + b_ek`` added to the source's key (the same for
        the value), one ``(E, D) x (D, D)`` product per term; the softmax is a scatter softmax over each query's
        edges (:func:`scatter_softmax`).  Cost and memory are linear in the number of edges: no pair outside the
        radius or in the padding is computed."""
        h, d = self.num_heads, self.head_dim
        num_dst = x_dst_normed.shape[0]
        q = self.q(x_dst_normed).index_select(0, dst)
        kj, vj = k.index_select(0, src), v.index_select(0, src)
        if self.has_edge_attr:
            kj = kj + self._edge_projection(self.edge_k, edge_hat)
            vj = vj + self._edge_projection(self.edge_v, edge_hat)
        score = (q * kj).unflatten(-1, (h, d)).sum(-1) / math.sqrt(d)               # (E, H)
        weight = self.attn_drop(scatter_softmax(score, dst, num_dst))
        msg = (vj.unflatten(-1, (h, d)) * weight.unsqueeze(-1)).flatten(-2)
        return msg.new_zeros(num_dst, msg.shape[-1]).index_add_(0, dst, msg)


def standardise(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Layer norm without scale and shift over the last axis (what :meth:`GraphAttention.attend` takes)."""
    return F.layer_norm(x, x.shape[-1:], eps=eps)


def masked_softmax(score: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax of ``score`` over ``dim`` restricted to ``mask`` (broadcastable); all-masked slices give zeros
    (and an empty ``dim``, e.g. a batch without polygons, an empty result)."""
    if score.shape[dim] == 0:
        return score
    top = score.masked_fill(~mask, -math.inf).amax(dim=dim, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    e = torch.exp(score - top) * mask
    return e / (e.sum(dim=dim, keepdim=True) + SOFTMAX_EPS)


def scatter_softmax(score: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Softmax of ``score`` ``(E, H)`` over the entries sharing ``index`` ``(E,)`` (the original's
    ``torch_geometric.utils.softmax``)."""
    idx = index.unsqueeze(-1).expand_as(score)
    top = score.new_full((num_groups, score.shape[1]), -math.inf).scatter_reduce(0, idx, score.detach(), "amax")
    e = torch.exp(score - top.index_select(0, index))  # the shift cancels: no gradient through the maximum
    total = score.new_zeros(num_groups, score.shape[1]).index_add_(0, index, e)
    return e / (total.index_select(0, index) + SOFTMAX_EPS)


# geometry ----------------------------------------------------------------------------------------------------
def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angle wrapped into [-pi, pi) by the original's formula."""
    return -math.pi + (angle + math.pi) % (2 * math.pi)


def to_local(point: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """``point`` ``(..., 2)`` in the frame at ``origin`` ``(..., 2)`` rotated by ``heading`` ``(...)``.

    A zero result is +0 (the ``+ 0.0``), as the original's matmul gives it: the direction of a zero vector,
    ``atan2(0, 0)``, is then 0 and not +-pi (self-edges and a polygon's own first segment have one)."""
    dx, dy = (point - origin).unbind(-1)
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([c * dx + s * dy + 0.0, -s * dx + c * dy + 0.0], dim=-1)


def to_global(point: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_local`, computed as the original does (a 2 x 2 rotation matmul)."""
    c, s = torch.cos(heading), torch.sin(heading)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (..., 2, 2)
    return torch.matmul(rot, point.unsqueeze(-1)).squeeze(-1) + origin


def length_angle(vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Length and direction (rad) of ``vector`` ``(..., 2)``."""
    return torch.norm(vector, dim=-1), torch.atan2(vector[..., 1], vector[..., 0])
