"""Plan-R1's network: the map encoder, the backbone of 6 x 3 graph-attention blocks, the 1024-way token head,
one :class:`PlanR1Network` of them (5,036,288 parameters at the original's configuration) and :class:`PlanR1`,
the pair ``pred`` (the pre-trained model that drives every agent) and ``plan`` (the ego's policy).

Batched over scenarios with padding (:class:`~.inputs.PlanR1Inputs`).  The backbone computes the valid agents
only (packed, :class:`AgentIndex`): each token attends to the same agent's token and up to 6 earlier intervals
(temporal; padded to the window of 7 with a mask), to the polygons within 30 m (map) and to the agents within
60 m at the same interval (agent-agent), exactly the original's edge sets, with the original's edge features in
the query token's frame.  The map and agent-agent blocks are edge lists of the pairs in range only (a few
percent of the padded pairs on the shipped scenes) with a scatter softmax; so is the map encoder's multi-hop
lane graph, which holds the same lane pair once per hop and relation.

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
        g2g_edge = standardise(self.g2g_emb_layer(torch.cat([length[:, None], theta[:, None], dpsi[:, None], rel], dim=-1)))
        layer = self.g2g_attn_layer
        x = layer.norm_src(g_embs.reshape(-1, d))
        k, v = layer.keys_values(x)
        g_embs = layer.finish(x, layer.attend_edges(x, k, v, g2g_edge, src, dst)).reshape(g_embs.shape)

        g_embs = g_embs + self._traffic_light_type_embs.weight[inputs.polygon_traffic_light]
        return g_embs + self._route_embs.weight[inputs.polygon_on_route.long()]


# ---------------------------------------------------------------------------------------------------------
# the backbone's agents and edges
# ---------------------------------------------------------------------------------------------------------
@dataclass
class AgentIndex:
    """The valid agents of a batch packed into one axis of ``A`` rows: ``flat`` ``(A,)`` their rows in the
    flattened ``(B * N)`` agents (scenario-major), ``scene`` ``(A,)`` their scenario, ``slot`` ``(B, N)`` the packed
    row of every padded one (-1 for a padded agent).  The backbone computes only these rows."""

    flat: torch.Tensor
    scene: torch.Tensor
    slot: torch.Tensor

    @classmethod
    def of(cls, agent_valid: torch.Tensor) -> "AgentIndex":
        b, n = agent_valid.shape
        flat = agent_valid.reshape(-1).nonzero().squeeze(1)
        slot = torch.full((b * n,), -1, dtype=torch.long, device=flat.device)
        slot.index_copy_(0, flat, torch.arange(flat.shape[0], device=flat.device))
        return cls(flat, torch.div(flat, n, rounding_mode="floor"), slot.view(b, n))

    def pack(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, ...)`` -> ``(A, ...)``."""
        return x.reshape(-1, *x.shape[2:]).index_select(0, self.flat)

    def unpack(self, x: torch.Tensor) -> torch.Tensor:
        """``(A, ...)`` -> ``(B, N, ...)``, zero in the padded rows."""
        b, n = self.slot.shape
        return x.new_zeros(b * n, *x.shape[1:]).index_copy(0, self.flat, x).view(b, n, *x.shape[1:])


def temporal_window(x: torch.Tensor, window: int) -> torch.Tensor:
    """``x`` ``(A, T, ...)`` -> ``(A, T, window, ...)``: entry ``[t, w]`` is ``x[t - window + 1 + w]``, zero
    (False) before the first interval."""
    pad = [0, 0] * (x.dim() - 2) + [window - 1, 0]
    xp = F.pad(x if x.dtype != torch.bool else x.to(torch.uint8), pad)
    out = xp.unfold(1, window, 1).movedim(-1, 2)                    # (A, T, window, ...)
    return out.bool() if x.dtype == torch.bool else out


@dataclass
class Edges:
    """The temporal block's padded keys: ``attr`` ``(..., W, F)`` edge features and ``mask`` ``(..., W)``."""

    attr: torch.Tensor
    mask: torch.Tensor


@dataclass
class EdgeList:
    """A sparse block's edges: ``attr`` ``(E, F)`` features, ``src`` ``(E,)`` the key of each (a row of the
    block's key nodes) and ``dst`` ``(E,)`` its query (a row of the flattened ``(A * T)`` tokens)."""

    attr: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor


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


def map_edges(pos: torch.Tensor, head: torch.Tensor, valid: torch.Tensor, scene: torch.Tensor, inputs: PlanR1Inputs,
              radius: float) -> EdgeList:
    """Edges from the polygons within ``radius`` (strictly) of each valid token, ``pos`` ``(A, T, 2)`` of the
    packed agents of scenarios ``scene`` ``(A,)``; ``src`` indexes the flattened ``(B * M)`` polygons.  Features:
    the polygon's position in the token's frame, the heading change polygon - token, and the polygon's
    heading-valid flag."""
    a, t = valid.shape
    m = inputs.num_polygons
    pg = inputs.polygon_position.index_select(0, scene).unsqueeze(1)              # (A, 1, M, 2)
    dist = torch.norm(pg - pos.unsqueeze(-2), p=2, dim=-1)                       # (A, T, M)
    near = (dist < radius) & inputs.polygon_valid.index_select(0, scene).unsqueeze(1) & valid.unsqueeze(-1)
    ai, ti, j = near.nonzero(as_tuple=True)
    dst, src = ai * t + ti, scene.index_select(0, ai) * m + j
    p_dst, h_dst = pos.reshape(-1, 2).index_select(0, dst), head.reshape(-1).index_select(0, dst)
    p_src = inputs.polygon_position.reshape(-1, 2).index_select(0, src)
    h_src = inputs.polygon_heading.reshape(-1).index_select(0, src)
    length, theta = length_angle(to_local(p_src, p_dst, h_dst))
    dpsi = wrap_angle(h_src - h_dst)
    hv = inputs.polygon_heading_valid.reshape(-1).index_select(0, src).float()
    attr = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin(), hv], dim=-1)
    return EdgeList(attr, src, dst)


def agent_edges(pos: torch.Tensor, head: torch.Tensor, valid: torch.Tensor, slot: torch.Tensor, radius: float
                ) -> EdgeList:
    """Edges between the agents of one interval, from the padded poses ``pos`` ``(B, N, T, 2)``, ``head``,
    ``valid`` ``(B, N, T)``: both valid and strictly within ``radius`` (self included); ``src`` and ``dst`` index
    the packed tokens ``(A * T)`` (``slot``: :attr:`AgentIndex.slot`).  Features: the source pose in the query's
    frame and the heading change."""
    t = pos.shape[2]
    p, h, v = pos.transpose(1, 2), head.transpose(1, 2), valid.transpose(1, 2)     # (B, T, N, ...)
    near = v.unsqueeze(-1) & v.unsqueeze(-2)                                      # [b, t, dst i, src j]
    near = near & (torch.norm(p.unsqueeze(-3) - p.unsqueeze(-2), p=2, dim=-1) < radius)
    bi, ti, i, j = near.nonzero(as_tuple=True)
    dst, src = slot[bi, i] * t + ti, slot[bi, j] * t + ti
    length, theta = length_angle(to_local(p[bi, ti, j], p[bi, ti, i], h[bi, ti, i]))
    dpsi = wrap_angle(h[bi, ti, j] - h[bi, ti, i])
    attr = torch.stack([length, theta.cos(), theta.sin(), dpsi.cos(), dpsi.sin()], dim=-1)
    return EdgeList(attr, src, dst)


# ---------------------------------------------------------------------------------------------------------
# the backbone
# ---------------------------------------------------------------------------------------------------------
@dataclass
class BackboneCache:
    """What a rollout keeps between steps, per network, for the packed agents (:class:`AgentIndex`, ``agents``):
    their embeddings ``a_embs`` ``(A, D)``, the map's per-layer keys and values ``(B * M, D)``, and for the
    temporal blocks the keys and values of the last ``TEMPORAL_WINDOW - 1`` intervals per layer ``(A, W, D)``
    with their poses and validity ``(A, W)``.

    :meth:`Backbone.step` replaces these tensors and never writes into them, so a copy with its own
    ``temporal_kv`` list (``dataclasses.replace(state, temporal_kv=list(state.temporal_kv))``) forks a rollout."""

    a_embs: torch.Tensor
    map_kv: list[tuple[torch.Tensor, torch.Tensor]]
    temporal_kv: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    position: torch.Tensor | None = None
    heading: torch.Tensor | None = None
    valid: torch.Tensor | None = None
    agents: AgentIndex | None = None


class Backbone(nn.Module):
    """Motion-token embeddings ``(B, N, T, D)`` for every agent and interval, attending causally over time, to
    the map and to the other agents.  Computed for the valid agents only (packed, :class:`AgentIndex`); the
    padded agents' rows are zero."""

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
    def agent_embeddings(self, inputs: PlanR1Inputs, agents: AgentIndex) -> torch.Tensor:
        """``(A, D)``: box MLP + type + identity of the packed agents."""
        return (self.agent_emb_layer(agents.pack(inputs.agent_box)) + self._agent_type_embs(agents.pack(inputs.agent_type))
                + self._identity_type_embs(agents.pack(inputs.agent_identity)))

    def token_embeddings(self, a_embs: torch.Tensor, token: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        """Fused agent and token embeddings ``(A, T, D)`` for tokens ``(A, T)`` of agents ``(A, D)`` of types
        ``(A,)`` (each agent's type picks its token table)."""
        kind = agent_type.unsqueeze(-1).unsqueeze(-1)
        tok = torch.where(kind == 0, self.token_emb_vehicle(token),
                          torch.where(kind == 1, self.token_emb_pedestrian(token), self.token_emb_bicycle(token)))
        return self.fusion_layer(torch.cat([a_embs.unsqueeze(-2).expand_as(tok), tok], dim=-1))

    def map_keys_values(self, g_embs: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, the map block's keys and values ``(B * M, D)`` (fixed for a rollout)."""
        g = g_embs.reshape(-1, g_embs.shape[-1])
        return [layer.keys_values(layer.norm_src(g)) for layer in self.g2k_attn_layers]

    # one layer ---------------------------------------------------------------------------------------------
    def _layer(self, i: int, x: torch.Tensor, xn: torch.Tensor, t_kv: tuple[torch.Tensor, torch.Tensor],
               t_edges: Edges, t_edge: torch.Tensor, map_kv: tuple[torch.Tensor, torch.Tensor], m_edges: EdgeList,
               m_edge: torch.Tensor, a_edges: EdgeList, a_edge: torch.Tensor) -> torch.Tensor:
        """Layer ``i`` for the queries ``x`` ``(A, T, D)`` (``xn`` their temporal pre-norm) given the temporal
        keys ``t_kv`` ``(A, T, W, D)``."""
        layer = self.k2k_t_attn_layers[i]
        x = layer.finish(xn, layer.attend(xn, t_kv[0], t_kv[1], t_edge, t_edges.mask))
        a, t, d = x.shape
        layer = self.g2k_attn_layers[i]
        xn = layer.norm_dst(x.reshape(a * t, d))
        x = layer.finish(xn, layer.attend_edges(xn, map_kv[0], map_kv[1], m_edge, m_edges.src, m_edges.dst))
        layer = self.k2k_a_attn_layers[i]
        xn = layer.norm_dst(x)
        k, v = layer.keys_values(xn)
        x = layer.finish(xn, layer.attend_edges(xn, k, v, a_edge, a_edges.src, a_edges.dst))
        return x.reshape(a, t, d)

    def _edge_embeddings(self, t_edges: Edges, m_edges: EdgeList, a_edges: EdgeList):
        d = self.cfg.hidden_dim
        return (standardise(masked_mlp(self.k2k_t_emb_layer, t_edges.attr, t_edges.mask, d)),
                standardise(self.g2k_emb_layer(m_edges.attr)), standardise(self.k2k_a_emb_layer(a_edges.attr)))

    # every interval at once --------------------------------------------------------------------------------
    def forward(self, inputs: PlanR1Inputs, g_embs: torch.Tensor, cache: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, BackboneCache]:
        """``(B, N, T, D)`` embeddings of every token (the original's training forward).  With ``cache``, also
        the :class:`BackboneCache` a rollout continues from after the last interval."""
        cfg = self.cfg
        agents = AgentIndex.of(inputs.agent_valid)
        valid_padded = inputs.pose_valid & inputs.agent_valid.unsqueeze(-1)
        pos, head, valid = agents.pack(inputs.position), agents.pack(inputs.heading), agents.pack(valid_padded)
        a_embs = self.agent_embeddings(inputs, agents)
        x = self.token_embeddings(a_embs, agents.pack(inputs.token), agents.pack(inputs.agent_type))  # (A, T, D)

        w = TEMPORAL_WINDOW
        t_edges = temporal_edges(temporal_window(pos, w), temporal_window(head, w), temporal_window(valid, w),
                                 pos, head, valid, cfg.interval)
        m_edges = map_edges(pos, head, valid, agents.scene, inputs, cfg.polygon_radius)
        a_edges = agent_edges(inputs.position, inputs.heading, valid_padded, agents.slot, cfg.agent_radius)
        t_edge, m_edge, a_edge = self._edge_embeddings(t_edges, m_edges, a_edges)
        map_kv = self.map_keys_values(g_embs)

        keep = w - 1
        state = BackboneCache(a_embs, map_kv, [], pos[:, -keep:], head[:, -keep:], valid[:, -keep:], agents)
        for i in range(cfg.num_attn_layers):
            layer = self.k2k_t_attn_layers[i]
            xn = layer.norm_src(x)
            k, v = layer.keys_values(xn)
            if cache:
                state.temporal_kv.append((k[:, -keep:], v[:, -keep:]))
            t_kv = (temporal_window(k, w), temporal_window(v, w))
            x = self._layer(i, x, xn, t_kv, t_edges, t_edge, map_kv[i], m_edges, m_edge, a_edges, a_edge)
        x = agents.unpack(x)
        return (x, state) if cache else x

    # one new interval --------------------------------------------------------------------------------------
    def step(self, state: BackboneCache, inputs: PlanR1Inputs, token: torch.Tensor, position: torch.Tensor,
             heading: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Embeddings ``(B, N, D)`` of one new interval (tokens ``(B, N)``, poses ``(B, N, 2)``, ``(B, N)``,
        validity ``(B, N)``), attending to the cached earlier intervals; updates ``state`` in place.  Equal to
        the last interval of :meth:`forward` on the whole sequence."""
        cfg = self.cfg
        agents = state.agents
        keep = TEMPORAL_WINDOW - 1
        valid_padded = valid & inputs.agent_valid
        pos1, head1 = agents.pack(position).unsqueeze(1), agents.pack(heading).unsqueeze(1)   # (A, 1, ...)
        valid1 = agents.pack(valid_padded).unsqueeze(1)
        x = self.token_embeddings(state.a_embs, agents.pack(token).unsqueeze(1), agents.pack(inputs.agent_type))
        pos_w = torch.cat([state.position, pos1], dim=1)                                       # (A, W, 2)
        head_w = torch.cat([state.heading, head1], dim=1)
        valid_w = torch.cat([state.valid, valid1], dim=1)
        t_edges = temporal_edges(pos_w.unsqueeze(1), head_w.unsqueeze(1), valid_w.unsqueeze(1), pos1, head1,
                                 valid1, cfg.interval)                                          # (A, 1, W)
        m_edges = map_edges(pos1, head1, valid1, agents.scene, inputs, cfg.polygon_radius)
        a_edges = agent_edges(position.unsqueeze(2), heading.unsqueeze(2), valid_padded.unsqueeze(2), agents.slot,
                              cfg.agent_radius)
        t_edge, m_edge, a_edge = self._edge_embeddings(t_edges, m_edges, a_edges)
        for i in range(cfg.num_attn_layers):
            layer = self.k2k_t_attn_layers[i]
            xn = layer.norm_src(x)
            k, v = layer.keys_values(xn)                                                       # (A, 1, D)
            k_w = torch.cat([state.temporal_kv[i][0], k], dim=1)
            v_w = torch.cat([state.temporal_kv[i][1], v], dim=1)
            state.temporal_kv[i] = (k_w[:, -keep:], v_w[:, -keep:])
            x = self._layer(i, x, xn, (k_w.unsqueeze(1), v_w.unsqueeze(1)), t_edges, t_edge, state.map_kv[i],
                            m_edges, m_edge, a_edges, a_edge)
        state.position, state.heading, state.valid = pos_w[:, -keep:], head_w[:, -keep:], valid_w[:, -keep:]
        return agents.unpack(x.squeeze(1))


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

    def features(self, inputs: PlanR1Inputs) -> torch.Tensor:
        """The backbone's embeddings ``(B, N, T, D)`` (what the head turns into logits; zero for padded agents)."""
        return self.backbone(inputs, self.map_encoder(inputs))

    def forward(self, inputs: PlanR1Inputs) -> torch.Tensor:
        """Logits ``(B, N, T, num_tokens)``: entry ``t`` scores the token of interval ``t + 1``."""
        return self.decoder_head(self.features(inputs))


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


def next_token_loss(net: PlanR1Network, inputs: PlanR1Inputs, label_smoothing: float = 0.1) -> torch.Tensor:
    """``token_loss(net(inputs), inputs)`` with the 1024-way head applied only to the (agent, interval) rows the
    loss counts (the head is most of a small network's cost, and padded or last intervals are most rows)."""
    target, mask = next_token_targets(inputs)
    logits = net.decoder_head(net.features(inputs)[mask])
    return F.cross_entropy(logits, target[mask], label_smoothing=label_smoothing)
