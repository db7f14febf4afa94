"""Random Plan-R1 scenes for tests, benchmarks and the parity check against the original: agents that move
along noisy straight paths (some appearing late, vanishing, or absent at the current time), lanes in parallel
chains with left/right neighbours and predecessors/successors (one chain closes into a loop, so that the
multi-hop lane graph holds repeated pairs), crosswalks, drivable-area segments and static objects."""

from __future__ import annotations

import math

import torch

from .inputs import PlanR1Inputs, cat, empty


def random_scene(generator: torch.Generator, num_agents: int = 12, num_lanes: int = 18, num_other_polygons: int = 12,
                 num_intervals: int = 20, num_tokens: int = 1024, max_segments: int = 10) -> PlanR1Inputs:
    """One scene (batch of 1).  Agent 0 is the ego, at the origin heading along +x at the current interval
    (index 3); positions in m within about 60 m of it."""
    g = generator

    def rand(*shape):
        return torch.rand(*shape, generator=g)

    def randint(high, *shape):
        return torch.randint(0, high, shape, generator=g)

    n, t = num_agents, num_intervals
    m = num_lanes + num_other_polygons
    x = empty(1, n, t, m, max_segments)
    x.agent_valid[0] = True
    x.agent_type[0] = torch.where(rand(n) < 0.7, 0, randint(3, n))
    x.agent_type[0, 0] = 0
    x.agent_identity[0] = 1
    x.agent_identity[0, 0] = 0
    x.agent_box[0] = torch.stack([1.0 + 2.0 * rand(n), 1.0 + 2.0 * rand(n), 0.4 + 0.8 * rand(n),
                                  0.4 + 0.8 * rand(n)], -1)
    start = (rand(n, 2) - 0.5) * 100.0
    start[0] = 0.0
    psi = (rand(n) - 0.5) * 2 * math.pi
    psi[0] = 0.0
    speed = 12.0 * rand(n)
    dt = (torch.arange(t, dtype=torch.float32) - 3) * 0.5
    yaw_rate = (rand(n) - 0.5) * 0.2
    heading = psi[:, None] + yaw_rate[:, None] * dt
    along = speed[:, None] * dt
    pos = start[:, None] + along[..., None] * torch.stack([heading.cos(), heading.sin()], -1)
    x.position[0] = pos + 0.05 * torch.randn(n, t, 2, generator=g)
    x.heading[0] = heading
    valid = torch.ones(n, t, dtype=torch.bool)
    first = randint(3, n) * (rand(n) < 0.3)
    last = torch.where(rand(n) < 0.2, randint(t - 4, n) + 4, torch.full((n,), t))
    idx = torch.arange(t)
    valid &= (idx >= first[:, None]) & (idx < last[:, None])
    valid[0] = True
    if n > 2:
        valid[n - 1, 3] = False                       # absent now: it must not enter the attention
    x.pose_valid[0] = valid
    x.token_valid[0] = valid & torch.cat([torch.zeros(n, 1, dtype=torch.bool), valid[:, :-1]], 1)
    x.token[0] = randint(num_tokens, n, t)

    # lanes: three parallel chains of lanes 15 m long along +x, the middle one closing into a loop
    lanes_per_chain = max(num_lanes // 3, 1)
    centre = torch.zeros(m, 2)
    head = torch.zeros(m)
    for i in range(num_lanes):
        chain, k = divmod(i, lanes_per_chain)
        centre[i] = torch.tensor([-30.0 + 15.0 * k, 3.5 * (chain - 1)])
        head[i] = 0.02 * (rand(()) - 0.5)
    for i in range(num_lanes, m):
        centre[i] = (rand(2) - 0.5) * 80.0
        head[i] = (rand(()) - 0.5) * 2 * math.pi
    for i in range(m):
        s = int(randint(max_segments - 1, 1)) + 2
        seg_len = 1.5 + rand(s)
        seg_head = head[i] + 0.05 * (rand(s) - 0.5)
        steps = seg_len[:, None] * torch.stack([seg_head.cos(), seg_head.sin()], -1)
        points = centre[i] - steps.sum(0) / 2 + torch.cumsum(steps, 0) - steps
        x.segment_valid[0, i, :s] = True
        x.segment_position[0, i, :s] = points
        x.segment_heading[0, i, :s] = seg_head
        x.segment_length[0, i, :s] = seg_len
        x.polygon_position[0, i] = points[s // 2]
    x.polygon_valid[0] = True
    kind = torch.zeros(m, dtype=torch.long)
    kind[num_lanes:] = 1 + randint(3, num_other_polygons)
    x.polygon_type[0] = kind
    has_heading = (kind == 0) | (kind == 2)
    x.polygon_heading[0] = torch.where(has_heading, head, torch.zeros(m))
    x.polygon_heading_valid[0] = has_heading
    lane = kind == 0
    x.polygon_speed_limit_valid[0] = lane & (rand(m) < 0.7)
    x.polygon_speed_limit[0] = torch.where(x.polygon_speed_limit_valid[0], 5.0 + 15.0 * rand(m), torch.zeros(m))
    x.polygon_traffic_light[0] = torch.where(lane, randint(5, m), torch.full((m,), 4))
    x.polygon_on_route[0] = lane & (rand(m) < 0.4)
    for i in range(num_lanes):
        chain, k = divmod(i, lanes_per_chain)
        nxt = i + 1 if k + 1 < lanes_per_chain and i + 1 < num_lanes else (chain * lanes_per_chain if chain == 1
                                                                            else None)
        if nxt is not None and nxt != i:
            x.polygon_outgoing[0, nxt, i] = True      # nxt is a successor of i
            x.polygon_incoming[0, i, nxt] = True      # i is a predecessor of nxt
        if chain > 0 and i - lanes_per_chain >= 0:
            x.polygon_right[0, i - lanes_per_chain, i] = True
            x.polygon_left[0, i, i - lanes_per_chain] = True
    return x.validate()


def random_batch(generator: torch.Generator, batch_size: int, **kwargs) -> PlanR1Inputs:
    """``batch_size`` random scenes of varying sizes around the given ones, padded into one batch."""
    scenes = []
    for _ in range(batch_size):
        sizes = dict(kwargs)
        sizes["num_agents"] = max(2, sizes.get("num_agents", 12) + int(torch.randint(-3, 4, (1,), generator=generator)))
        sizes["num_lanes"] = max(3, sizes.get("num_lanes", 18) + int(torch.randint(-3, 4, (1,), generator=generator)))
        scenes.append(random_scene(generator, **sizes))
    return cat(scenes)
