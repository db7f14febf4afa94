"""Plan-R1's network: the map encoder, the backbone of 6 x 3 graph-attention blocks, the 1024-way token head,
one :class:`PlanR1Network` of them (5,036,288 parameters at the original's configuration) and :class:`PlanR1`,
the pair ``pred`` (the pre-trained model that drives every agent) and ``plan`` (the ego's policy).

Batched over scenarios with padding (:class:`~.inputs.PlanR1Inputs`).  The backbone's attention is dense and
padded: each token attends to the same agent's token and up to 6 earlier intervals (temporal), to the polygons
within 30 m (map; padded to the largest count in the batch), and to the agents within 60 m at the same interval
(agent-agent), exactly the original's edge sets, with the original's edge features in the query token's frame.
The map encoder runs once per scenario and uses an edge list with a scatter softmax, since the original's
multi-hop lane graph holds the same lane pair once per hop and relation.

Every module keeps the original's parameter names, so a checkpoint of the original maps onto it by a prefix
(:mod:`.convert`).  Dropout acts in train mode only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from .inputs import AGENT_TYPES, POLYGON_TYPES, TRAFFIC_LIGHT_TYPES, PlanR1Inputs
from .layers import GraphAttention, TwoLayerMLP, init_weights, length_angle, masked_mlp, standardise, to_local, wrap_angle

TEMPORAL_WINDOW = 7  # a token and its 6 predecessors (the original's `j - i <= 6`)
G2G_RELATIONS = ("LEFT", "RIGHT", "INCOMING", "OUTGOING")


@dataclass(frozen=True)
class PlanR1Config:
    """The original's hyper-parameters (config/train/pred.yaml and the class defaults)."""

    num_tokens: int = 1024
    interval: int = 5                # 0.1 s steps per token
    hidden_dim: int = 128
    num_historical_steps: int = 20   # 2 s at 10 Hz
    num_future_steps: int = 80       # 8 s
    agent_radius: float = 60.0       # m, agent-agent attention
    polygon_radius: float = 30.0     # m, map-token attention
    num_attn_layers: int = 6
    num_hops: int = 4
    num_heads: int = 8
    dropout: float = 0.1

    @property
    def num_historical_intervals(self) -> int:
        return self.num_historical_steps // self.interval

    @property
    def num_future_intervals(self) -> int:
        return self.num_future_steps // self.interval


# ---------------------------------------------------------------------------------------------------------
# the map encoder
# ---------------------------------------------------------------------------------------------------------
def lane_graph_edges(inputs: PlanR1Inputs, num_hops: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The original's polygon-to-polygon edge multiset, flat over the batch.

    Left and right neighbours once each (hop 1); predecessors and successors reachable in exactly k hops,
    k = 1..num_hops, once per k (a pair reachable in 1 and in 2 hops is two edges).  Returns ``src``, ``dst``
    (int64 ``(E,)``, indices into the flattened ``(B * M)`` polygons) and ``attr`` ``(E, 5)``: the relation's
    one-hot (left, right, incoming, outgoing) and the hop count."""
    m = inputs.num_polygons
    valid = inputs.polygon_valid.unsqueeze(-1) & inputs.polygon_valid.unsqueeze(-2)
    blocks = [(inputs.polygon_left & valid, 0, 1), (inputs.polygon_right & valid, 1, 1)]
    for rel, adjacency in ((2, inputs.polygon_incoming & valid), (3, inputs.polygon_outgoing & valid)):
        step, reach = adjacency.float(), adjacency.float()
        for hop in range(1, num_hops + 1):
            blocks.append((reach > 0, rel, hop))
            reach = (torch.bmm(reach, step) > 0).float()
    src, dst, attr = [], [], []
    for adjacency, rel, hop in blocks:
        bi, i, j = adjacency.nonzero(as_tuple=True)
        src.append(bi * m + i)
        dst.append(bi * m + j)
        one = torch.zeros(bi.shape[0], 5, device=bi.device)
        one[:, rel] = 1.0
        one[:, 4] = float(hop)
        attr.append(one)
    return torch.cat(src), torch.cat(dst), torch.cat(attr)


class MapEncoder(nn.Module):
    """Polygon embeddings ``(B, M, D)`` from the polygons' segments, attributes and lane graph."""

    def __init__(self, hidden_dim: int, num_hops: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.num_hops = num_hops
        self._polygon_embs = nn.Embedding(len(POLYGON_TYPES), hidden_dim)
        self._traffic_light_type_embs = nn.Embedding(len(TRAFFIC_LIGHT_TYPES), hidden_dim)
        self._route_embs = nn.Embedding(2, hidden_dim)
        self.l_emb_layer = TwoLayerMLP(1, hidden_dim, hidden_dim)
        self.g_emb_layer = TwoLayerMLP(2, hidden_dim, hidden_dim)
        self.l2g_emb_layer = TwoLayerMLP(5, hidden_dim, hidden_dim)
        self.g2g_emb_layer = TwoLayerMLP(8, hidden_dim, hidden_dim)
        self.l2g_attn_layer = GraphAttention(hidden_dim, num_heads, dropout, True, if_self_attention=False)
        self.g2g_attn_layer = GraphAttention(hidden_dim, num_heads, dropout, True, if_self_attention=True)
        self.apply(init_weights)

    def forward(self, inputs: PlanR1Inputs) -> torch.Tensor:
        """``(B, M, D)`` polygon embeddings (padded polygons hold values that nothing reads)."""
        d = self.hidden_dim
        seg_valid = inputs.segment_valid & inputs.polygon_valid.unsqueeze(-1)
        l_embs = masked_mlp(self.l_emb_layer, inputs.segment_length.unsqueeze(-1), seg_valid, d)  # (B, M, S, D)
        g_in = torch.stack([inputs.polygon_speed_limit, inputs.polygon_speed_limit_valid.float()], dim=-1)
        g_embs = self.g_emb_layer(g_in) + self._polygon_embs.weight[inputs.polygon_type]           # (B, M, D)

        # segment -> polygon: each polygon over its own segments, in the polygon's frame
        pos_g, head_g = inputs.polygon_position.unsqueeze(-2), inputs.polygon_heading.unsqueeze(-1)
        length, theta = length_angle(to_local(inputs.segment_position, pos_g, head_g))
        dpsi = wrap_angle(inputs.segment_heading - head_g)
        l2g_in = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin()], dim=-1)
        l2g_edge = standardise(masked_mlp(self.l2g_emb_layer, l2g_in, seg_valid, d))
        layer = self.l2g_attn_layer
        k, v = layer.keys_values(layer.norm_src(l_embs))
        g_n = layer.norm_dst(g_embs)
        g_embs = layer.finish(g_n, layer.attend(g_n, k, v, l2g_edge, seg_valid))

        # polygon -> polygon over the multi-hop lane graph (an edge list: the same pair may recur)
        src, dst, rel = lane_graph_edges(inputs, self.num_hops)
        pos = inputs.polygon_position.reshape(-1, 2)
        head = inputs.polygon_heading.reshape(-1)
        length, theta = length_angle(to_local(pos[src], pos[dst], head[dst]))
        dpsi = wrap_angle(head[src] - head[dst])
        g2g_edge = self.g2g_emb_layer(torch.cat([length[:, None], theta[:, None], dpsi[:, None], rel], dim=-1))
        layer = self.g2g_attn_layer
        x = layer.norm_src(g_embs.reshape(-1, d))
        k, v = layer.keys_values(x)
        g_embs = layer.finish(x, layer.attend_edges(x, k, v, g2g_edge, src, dst)).reshape(g_embs.shape)

        g_embs = g_embs + self._traffic_light_type_embs.weight[inputs.polygon_traffic_light]
        return g_embs + self._route_embs.weight[inputs.polygon_on_route.long()]


# ---------------------------------------------------------------------------------------------------------
# the backbone's edges
# ---------------------------------------------------------------------------------------------------------
def temporal_window(x: torch.Tensor, window: int) -> torch.Tensor:
    """``x`` ``(B, N, T, ...)`` -> ``(B, N, T, window, ...)``: entry ``[t, w]`` is ``x[t - window + 1 + w]``, zero
    (False) before the first interval."""
    pad = [0, 0] * (x.dim() - 3) + [window - 1, 0]
    xp = F.pad(x if x.dtype != torch.bool else x.to(torch.uint8), pad)
    out = xp.unfold(2, window, 1)                                   # (B, N, T, ..., window)
    out = out.movedim(-1, 3)
    return out.bool() if x.dtype == torch.bool else out


@dataclass
class Edges:
    """One block's padded keys: ``attr`` ``(..., K, F)`` edge features, ``mask`` ``(..., K)``, and for the
    map block ``index`` ``(..., K)``, the polygon of each key."""

    attr: torch.Tensor
    mask: torch.Tensor
    index: torch.Tensor | None = None


def temporal_edges(pos_src: torch.Tensor, head_src: torch.Tensor, valid_src: torch.Tensor, pos_dst: torch.Tensor,
                   head_dst: torch.Tensor, valid_dst: torch.Tensor, interval: int) -> Edges:
    """Edges from the last ``W`` intervals (``*_src`` ``(..., W)``, oldest first, the query's own last) to the
    query (``*_dst`` ``(...)``): the source pose in the query's frame, the heading change, and
    ``(t_src - t_dst) * interval`` (<= 0)."""
    w = valid_src.shape[-1]
    length, theta = length_angle(to_local(pos_src, pos_dst.unsqueeze(-2), head_dst.unsqueeze(-1)))
    dpsi = wrap_angle(head_src - head_dst.unsqueeze(-1))
    gap = torch.arange(-(w - 1), 1, device=pos_src.device, dtype=pos_src.dtype) * interval
    attr = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin(), gap.expand_as(length)], dim=-1)
    return Edges(attr, valid_src & valid_dst.unsqueeze(-1))


def map_edges(pos: torch.Tensor, head: torch.Tensor, valid: torch.Tensor, inputs: PlanR1Inputs,
              radius: float) -> Edges:
    """Edges from the polygons within ``radius`` (strictly) to each token, ``pos`` ``(B, N, T, 2)``: padded to
    the largest count K in the batch.  Features: the polygon's position in the token's frame, the heading
    change polygon - token, and the polygon's heading-valid flag."""
    b = pos.shape[0]
    pg = inputs.polygon_position[:, None, None]                               # (B, 1, 1, M, 2)
    dist = torch.norm(pg - pos.unsqueeze(-2), p=2, dim=-1)                    # (B, N, T, M)
    near = (dist < radius) & inputs.polygon_valid[:, None, None] & valid.unsqueeze(-1)
    k = max(int(near.sum(-1).max()) if near.numel() else 0, 1)
    index = torch.sort(near.to(torch.uint8), dim=-1, descending=True, stable=True).indices[..., :k]
    mask = torch.gather(near, -1, index)
    bi = torch.arange(b, device=pos.device).view(b, 1, 1, 1)
    p_src, h_src = inputs.polygon_position[bi, index], inputs.polygon_heading[bi, index]
    length, theta = length_angle(to_local(p_src, pos.unsqueeze(-2), head.unsqueeze(-1)))
    dpsi = wrap_angle(h_src - head.unsqueeze(-1))
    hv = inputs.polygon_heading_valid[bi, index].float()
    attr = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin(), hv], dim=-1)
    return Edges(attr, mask, index)


def agent_edges(pos: torch.Tensor, head: torch.Tensor, valid: torch.Tensor, radius: float) -> Edges:
    """Edges between the agents of one interval, ``pos`` ``(B, T, N, 2)`` -> ``(B, T, N_dst, N_src)``: both
    valid and strictly within ``radius`` (self included); the source pose in the query's frame and the
    heading change."""
    ps, pd = pos.unsqueeze(-3), pos.unsqueeze(-2)                             # src (.., 1, N, 2), dst (.., N, 1, 2)
    mask = valid.unsqueeze(-1) & valid.unsqueeze(-2)
    mask = mask & (torch.norm(ps - pd, p=2, dim=-1) < radius)
    length, theta = length_angle(to_local(ps, pd, head.unsqueeze(-1)))
    dpsi = wrap_angle(head.unsqueeze(-2) - head.unsqueeze(-1))
    attr = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin()], dim=-1)
    return Edges(attr, mask)


# ---------------------------------------------------------------------------------------------------------
# the backbone
# ---------------------------------------------------------------------------------------------------------
@dataclass
class BackboneCache:
    """What a rollout keeps between steps, per network: the agents' embeddings ``a_embs`` ``(B, N, D)``, the
    map's per-layer keys and values ``(B, M, D)``, and for the temporal blocks the keys and values of the last
    ``TEMPORAL_WINDOW - 1`` intervals per layer ``(B, N, W, D)`` with their poses and validity ``(B, N, W)``.

    :meth:`Backbone.step` replaces these tensors and never writes into them, so a copy with its own
    ``temporal_kv`` list (``dataclasses.replace(state, temporal_kv=list(state.temporal_kv))``) forks a rollout."""

    a_embs: torch.Tensor
    map_kv: list[tuple[torch.Tensor, torch.Tensor]]
    temporal_kv: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    position: torch.Tensor | None = None
    heading: torch.Tensor | None = None
    valid: torch.Tensor | None = None


class Backbone(nn.Module):
    """Motion-token embeddings ``(B, N, T, D)`` for every agent and interval, attending causally over time, to
    the map and to the other agents."""

    def __init__(self, cfg: PlanR1Config) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.cfg = cfg
        self._agent_type_embs = nn.Embedding(len(AGENT_TYPES), d)
        self._identity_type_embs = nn.Embedding(2, d)
        self.agent_emb_layer = TwoLayerMLP(4, d, d)
        self.token_emb_vehicle = nn.Embedding(cfg.num_tokens, d)
        self.token_emb_pedestrian = nn.Embedding(cfg.num_tokens, d)
        self.token_emb_bicycle = nn.Embedding(cfg.num_tokens, d)
        self.fusion_layer = TwoLayerMLP(2 * d, d, d)
        self.k2k_t_emb_layer = TwoLayerMLP(6, d, d)
        self.g2k_emb_layer = TwoLayerMLP(6, d, d)
        self.k2k_a_emb_layer = TwoLayerMLP(5, d, d)

        def blocks(cross: bool) -> nn.ModuleList:
            return nn.ModuleList(GraphAttention(d, cfg.num_heads, cfg.dropout, True, if_self_attention=not cross)
                                 for _ in range(cfg.num_attn_layers))

        self.k2k_t_attn_layers = blocks(False)
        self.g2k_attn_layers = blocks(True)
        self.k2k_a_attn_layers = blocks(False)
        self.apply(init_weights)

    # embeddings --------------------------------------------------------------------------------------------
    def agent_embeddings(self, inputs: PlanR1Inputs) -> torch.Tensor:
        """``(B, N, D)``: box MLP + type + identity."""
        return (self.agent_emb_layer(inputs.agent_box) + self._agent_type_embs(inputs.agent_type)
                + self._identity_type_embs(inputs.agent_identity))

    def token_embeddings(self, a_embs: torch.Tensor, token: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        """Fused agent and token embeddings ``(B, N, T, D)`` for tokens ``(B, N, T)`` (each agent's type picks
        its token table)."""
        kind = agent_type.unsqueeze(-1).unsqueeze(-1)
        tok = torch.where(kind == 0, self.token_emb_vehicle(token),
                          torch.where(kind == 1, self.token_emb_pedestrian(token), self.token_emb_bicycle(token)))
        return self.fusion_layer(torch.cat([a_embs.unsqueeze(2).expand_as(tok), tok], dim=-1))

    def map_keys_values(self, g_embs: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, the map block's keys and values ``(B, M, D)`` (fixed for a rollout)."""
        return [layer.keys_values(layer.norm_src(g_embs)) for layer in self.g2k_attn_layers]

    # one layer ---------------------------------------------------------------------------------------------
    def _layer(self, i: int, x: torch.Tensor, t_kv: tuple[torch.Tensor, torch.Tensor], t_edge: torch.Tensor,
               t_mask: torch.Tensor, map_kv: tuple[torch.Tensor, torch.Tensor], m_edges: Edges,
               m_edge: torch.Tensor, a_edge: torch.Tensor, a_mask: torch.Tensor, xn: torch.Tensor) -> torch.Tensor:
        """Layer ``i`` for the queries ``x`` ``(B, N, T, D)`` (``xn`` their temporal pre-norm) given the temporal
        keys ``t_kv`` ``(B, N, T, W, D)``."""
        layer = self.k2k_t_attn_layers[i]
        x = layer.finish(xn, layer.attend(xn, t_kv[0], t_kv[1], t_edge, t_mask))
        layer = self.g2k_attn_layers[i]
        b, n, t, d = x.shape
        xn = layer.norm_dst(x).reshape(b, n * t, d)
        k_idx = m_edges.index.reshape(b, n * t, -1)
        attn = layer.attend_shared(xn, map_kv[0], map_kv[1], m_edge.reshape(b, n * t, -1, d),
                                   m_edges.mask.reshape(b, n * t, -1), k_idx)
        x = layer.finish(xn, attn).reshape(b, n, t, d)
        layer = self.k2k_a_attn_layers[i]
        xn = layer.norm_dst(x.transpose(1, 2)).reshape(b * t, n, d)                 # (B T, N, D)
        k, v = layer.keys_values(xn)
        attn = layer.attend_shared(xn, k, v, a_edge.reshape(b * t, n, n, d), a_mask.reshape(b * t, n, n))
        x = layer.finish(xn, attn).reshape(b, t, n, d)
        return x.transpose(1, 2)

    def _edge_embeddings(self, t_edges: Edges, m_edges: Edges, a_edges: Edges):
        d = self.cfg.hidden_dim
        return (standardise(masked_mlp(self.k2k_t_emb_layer, t_edges.attr, t_edges.mask, d)),
                standardise(masked_mlp(self.g2k_emb_layer, m_edges.attr, m_edges.mask, d)),
                standardise(masked_mlp(self.k2k_a_emb_layer, a_edges.attr, a_edges.mask, d)))

    # every interval at once --------------------------------------------------------------------------------
    def forward(self, inputs: PlanR1Inputs, g_embs: torch.Tensor, cache: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, BackboneCache]:
        """``(B, N, T, D)`` embeddings of every token (the original's training forward).  With ``cache``, also
        the :class:`BackboneCache` a rollout continues from after the last interval."""
        cfg = self.cfg
        valid = inputs.pose_valid & inputs.agent_valid.unsqueeze(-1)
        pos, head = inputs.position, inputs.heading
        a_embs = self.agent_embeddings(inputs)
        x = self.token_embeddings(a_embs, inputs.token, inputs.agent_type)

        w = TEMPORAL_WINDOW
        t_edges = temporal_edges(temporal_window(pos, w), temporal_window(head, w), temporal_window(valid, w),
                                 pos, head, valid, cfg.interval)
        m_edges = map_edges(pos, head, valid, inputs, cfg.polygon_radius)
        a_edges = agent_edges(pos.transpose(1, 2), head.transpose(1, 2), valid.transpose(1, 2), cfg.agent_radius)
        t_edge, m_edge, a_edge = self._edge_embeddings(t_edges, m_edges, a_edges)
        map_kv = self.map_keys_values(g_embs)

        keep = w - 1
        state = BackboneCache(a_embs, map_kv, [], pos[:, :, -keep:], head[:, :, -keep:], valid[:, :, -keep:])
        for i in range(cfg.num_attn_layers):
            layer = self.k2k_t_attn_layers[i]
            xn = layer.norm_src(x)
            k, v = layer.keys_values(xn)
            if cache:
                state.temporal_kv.append((k[:, :, -keep:], v[:, :, -keep:]))
            t_kv = (temporal_window(k, w), temporal_window(v, w))
            x = self._layer(i, x, t_kv, t_edge, t_edges.mask, map_kv[i], m_edges, m_edge, a_edge, a_edges.mask, xn)
        return (x, state) if cache else x

    # one new interval --------------------------------------------------------------------------------------
    def step(self, state: BackboneCache, inputs: PlanR1Inputs, token: torch.Tensor, position: torch.Tensor,
             heading: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Embeddings ``(B, N, D)`` of one new interval (tokens ``(B, N)``, poses ``(B, N, 2)``, ``(B, N)``,
        validity ``(B, N)``), attending to the cached earlier intervals; updates ``state`` in place.  Equal to
        the last interval of :meth:`forward` on the whole sequence."""
        cfg = self.cfg
        keep = TEMPORAL_WINDOW - 1
        valid = valid & inputs.agent_valid
        x = self.token_embeddings(state.a_embs, token.unsqueeze(-1), inputs.agent_type)        # (B, N, 1, D)
        pos_w = torch.cat([state.position, position.unsqueeze(2)], dim=2)                      # (B, N, W, 2)
        head_w = torch.cat([state.heading, heading.unsqueeze(2)], dim=2)
        valid_w = torch.cat([state.valid, valid.unsqueeze(2)], dim=2)
        pos1, head1, valid1 = position.unsqueeze(2), heading.unsqueeze(2), valid.unsqueeze(2)
        t_edges = temporal_edges(pos_w.unsqueeze(2), head_w.unsqueeze(2), valid_w.unsqueeze(2), pos1, head1,
                                 valid1, cfg.interval)                                          # (B, N, 1, W)
        m_edges = map_edges(pos1, head1, valid1, inputs, cfg.polygon_radius)
        a_edges = agent_edges(pos1.transpose(1, 2), head1.transpose(1, 2), valid1.transpose(1, 2), cfg.agent_radius)
        t_edge, m_edge, a_edge = self._edge_embeddings(t_edges, m_edges, a_edges)
        for i in range(cfg.num_attn_layers):
            layer = self.k2k_t_attn_layers[i]
            xn = layer.norm_src(x)
            k, v = layer.keys_values(xn)                                                       # (B, N, 1, D)
            k_w = torch.cat([state.temporal_kv[i][0], k], dim=2)
            v_w = torch.cat([state.temporal_kv[i][1], v], dim=2)
            state.temporal_kv[i] = (k_w[:, :, -keep:], v_w[:, :, -keep:])
            t_kv = (k_w.unsqueeze(2), v_w.unsqueeze(2))
            x = self._layer(i, x, t_kv, t_edge, t_edges.mask, state.map_kv[i], m_edges, m_edge, a_edge,
                            a_edges.mask, xn)
        state.position, state.heading, state.valid = pos_w[:, :, -keep:], head_w[:, :, -keep:], valid_w[:, :, -keep:]
        return x.squeeze(2)


# ---------------------------------------------------------------------------------------------------------
# one network, and the pair
# ---------------------------------------------------------------------------------------------------------
class PlanR1Network(nn.Module):
    """Map encoder + backbone + token head: logits ``(B, N, T, num_tokens)`` for the next token of every agent
    and interval."""

    def __init__(self, cfg: PlanR1Config = PlanR1Config()) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.map_encoder = MapEncoder(cfg.hidden_dim, cfg.num_hops, cfg.num_heads, cfg.dropout)
        self.decoder_head = TwoLayerMLP(cfg.hidden_dim, cfg.hidden_dim, cfg.num_tokens)

    def forward(self, inputs: PlanR1Inputs) -> torch.Tensor:
        """Logits ``(B, N, T, num_tokens)``: entry ``t`` scores the token of interval ``t + 1``."""
        return self.decoder_head(self.backbone(inputs, self.map_encoder(inputs)))


class PlanR1(nn.Module):
    """The original's pair: ``pred`` (pre-trained, drives every agent; frozen in RL) and ``plan`` (the ego's
    policy, initialised from ``pred``): 10,072,576 parameters at the original's configuration."""

    def __init__(self, cfg: PlanR1Config = PlanR1Config()) -> None:
        super().__init__()
        self.cfg = cfg
        self.pred = PlanR1Network(cfg)
        self.plan = PlanR1Network(cfg)

    def init_plan_from_pred(self) -> None:
        """Copy ``pred``'s weights into ``plan`` (the original's ``on_train_start`` in RL)."""
        self.plan.load_state_dict(self.pred.state_dict())


def next_token_targets(inputs: PlanR1Inputs) -> tuple[torch.Tensor, torch.Tensor]:
    """The original's training targets: ``token`` shifted one interval earlier ``(B, N, T)`` and their mask
    (the last interval and padded agents never count)."""
    target = inputs.token.roll(-1, 2)
    mask = (inputs.token_valid & inputs.agent_valid.unsqueeze(-1)).roll(-1, 2)
    mask[:, :, -1] = False
    return target, mask


def token_loss(logits: torch.Tensor, inputs: PlanR1Inputs, label_smoothing: float = 0.1) -> torch.Tensor:
    """Next-token cross-entropy with label smoothing over every valid (agent, interval), as the original."""
    target, mask = next_token_targets(inputs)
    return F.cross_entropy(logits[mask], target[mask], label_smoothing=label_smoothing)
