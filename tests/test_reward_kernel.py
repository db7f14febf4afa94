"""The reward's C box tests (``rw_boxes``, ``nutruck/learning/reward_kernel.c``) give what its torch code gives:
the collision and the TTC tests on crowded random scenes, float32 and float64, bit for bit."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from nutruck import _kernels
from nutruck.geometry import box_corners
from nutruck.learning.reward import RewardConfig, _moving_collision, _ttc_fails
from nutruck.scenario.schema import AGENT_TYPES


def _scene(B: int, A: int, dtype, seed: int) -> SimpleNamespace:
    """A stand-in observation: objects scattered within about 20 m of the ego, mixed types, speeds and sizes."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    ego_heading = (r(B) * 6.4 - 3.2)
    ego_speed = r(B) * 15.0 * (r(B) > 0.1)
    types = torch.tensor(list(AGENT_TYPES) + [max(AGENT_TYPES) + 1])
    obs = SimpleNamespace(
        batch_size=B,
        ego_xy=r(B, 2) * 100.0, ego_heading=ego_heading,
        ego_vel=ego_speed[:, None] * torch.stack([ego_heading.cos(), ego_heading.sin()], -1),
        ego_size=torch.tensor([12.0, 2.5, 3.8], dtype=torch.float64).expand(B, 3).clone(),
        agent_heading=r(B, A) * 6.4 - 3.2, agent_vel=(r(B, A, 2) - 0.5) * 20.0 * (r(B, A, 1) > 0.3),
        agent_size=torch.stack([r(B, A) * 5.0 + 0.5, r(B, A) * 2.0 + 0.5, r(B, A) + 1.0], -1),
        agent_valid=r(B, A) > 0.2, agent_type=types[torch.randint(len(types), (B, A), generator=g)])
    obs.agent_xy = obs.ego_xy[:, None] + (r(B, A, 2) - 0.5) * 40.0
    for k, v in vars(obs).items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            setattr(obs, k, v.to(dtype))
    return obs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reward_box_kernel_matches_torch(monkeypatch, dtype):
    if _kernels.library() is None or _kernels.disabled():
        pytest.skip("the C kernels are not usable here")
    c = RewardConfig()
    for seed in range(4):
        obs = _scene(64, 48, dtype, seed)
        corners = box_corners(obs.ego_xy, obs.ego_heading, obs.ego_size[:, 0], obs.ego_size[:, 1])
        before = _kernels.taken()
        fast = _moving_collision(obs, corners, c.moving_speed), _ttc_fails(obs, corners, c)
        after = _kernels.taken()
        assert after["reward_collision"] == before["reward_collision"] + 1
        assert after["reward_ttc"] == before["reward_ttc"] + 1
        monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
        ref = _moving_collision(obs, corners, c.moving_speed), _ttc_fails(obs, corners, c)
        monkeypatch.delenv("NUTRUCK_NO_FASTPATH")
        for f, r in zip(fast, ref):
            assert f.dtype == torch.bool and torch.equal(f, r)
        assert all(0 < int(r.sum()) < 64 for r in ref)  # both answers occur
