"""The DET's interval Jacobians in closed form (nutruck.vehicle.linearize): the same interval as the model,
derivatives equal to autograd's and to finite differences, the C kernel equal to the torch reference."""

from __future__ import annotations

import pytest
import torch
from kernel_checks import fast, torch_only

from nutruck.vehicle.det import DETModel
from nutruck.vehicle.linearize import linearize_interval, linearize_interval_torch, pattern_basis

F64 = torch.float64


def problem(B: int = 32, seed: int = 0, pattern: str = "A4"):
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=F64)  # noqa: E731
    s = torch.zeros(B, 6, dtype=F64)
    s[:, 0] = rnd(B) * 25 + 0.5
    s[:, 1] = (rnd(B) - 0.5)
    s[:, 2] = (rnd(B) - 0.5) * 0.4
    s[:, 3:5] = (rnd(B, 2) - 0.5) * 40
    s[:, 5] = (rnd(B) - 0.5) * 6
    E = pattern_basis(pattern, s)
    k = E.shape[1]
    scale = torch.tensor([3000.0] + [0.4] * (k - 1), dtype=F64) if pattern != "A12" else torch.tensor([3000.0] * 6 + [0.4] * 6, dtype=F64)
    a0 = (rnd(B, k) - 0.55) * scale
    a1 = a0 + (rnd(B, k) - 0.5) * scale * 0.1
    return s, a0, a1, E


def args(m: DETModel, s):
    p = m.params
    return m.consts(s), int(p.substeps), float(p.dt)


@pytest.mark.parametrize("pattern", ["A4", "A12", "A2-FRO"])
def test_the_interval_is_the_models_and_its_jacobians_are_autograds(pattern):
    m = DETModel(fast=False)
    s, a0, a1, E = problem(pattern=pattern)
    k, S, dt = args(m, s)
    r = linearize_interval_torch(s, a0, a1, E, k, S, dt)
    adv = m.advance(s, a0 @ E.T, a1 @ E.T, limits=False)
    torch.testing.assert_close(r.state, adv.state, rtol=0, atol=1e-12)
    torch.testing.assert_close(r.ratio.abs(), adv.ltr, rtol=0, atol=1e-12)
    Js, Jp, Jn = m.interval_jacobians(s, a0 @ E.T, a1 @ E.T)  # autograd, in the 12 wheel controls
    torch.testing.assert_close(r.d_state, Js, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(r.d_prev, Jp @ E, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(r.d_next, Jn @ E, rtol=1e-10, atol=1e-10)


def test_jacobians_against_finite_differences():
    m = DETModel(fast=False)
    s, a0, a1, E = problem(B=8, seed=3)
    k, S, dt = args(m, s)
    r = linearize_interval_torch(s, a0, a1, E, k, S, dt)
    x = torch.cat([s, a0, a1], 1)
    nk = a0.shape[1]
    steps = torch.tensor([1e-6] * 6 + [1e-3] + [1e-7] * (nk - 1) + [1e-3] + [1e-7] * (nk - 1), dtype=F64)

    def f(z):
        out = linearize_interval_torch(z[:, :6], z[:, 6 : 6 + nk], z[:, 6 + nk :], E, k, S, dt)
        return out.state, out.ratio

    J = torch.cat([r.d_state, r.d_prev, r.d_next], -1)
    for i in range(x.shape[1]):
        e = torch.zeros_like(x)
        e[:, i] = steps[i]
        (sp, rp), (sm, rm) = f(x + e), f(x - e)
        fd = (sp - sm) / (2 * steps[i])
        torch.testing.assert_close(J[:, :, i], fd, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(r.d_ratio[:, :, i], (rp - rm) / (2 * steps[i]), rtol=1e-4, atol=1e-7)


def test_ratio_gradient_against_autograd():
    m = DETModel(fast=False)
    s, a0, a1, E = problem(B=6, seed=5)
    k, S, dt = args(m, s)
    r = linearize_interval_torch(s, a0, a1, E, k, S, dt)
    x = torch.cat([s, a0, a1], 1).requires_grad_()
    ratio = linearize_interval_torch(x[:, :6], x[:, 6:10], x[:, 10:], E, k, S, dt).ratio
    for j in range(S):
        (g,) = torch.autograd.grad(ratio[:, j].sum(), x, retain_graph=True)
        torch.testing.assert_close(r.d_ratio[:, j], g, rtol=1e-10, atol=1e-10)


def test_a_truck_braked_to_a_stop_has_no_speed_sensitivity():
    m = DETModel(fast=False)
    s = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    E = pattern_basis("A4", s)
    brake = torch.tensor([[-3000.0, 0.0, 0.0, 0.0]], dtype=F64)
    k, S, dt = args(m, s)
    r = linearize_interval_torch(s, brake, brake, E, k, S, dt)
    assert r.state[0, 0] == 0.0  # the projection vx >= 0 holds it
    assert torch.count_nonzero(r.d_state[0, 0]) == 0 and torch.count_nonzero(r.d_next[0, 0]) == 0


def test_c_kernel_equals_the_torch_reference(kernels):
    m = DETModel(fast=False)
    s, a0, a1, E = problem(B=40, seed=7)
    k, S, dt = args(m, s)
    ref = torch_only(linearize_interval, s, a0, a1, E, k, S, dt, flat_consts=m._flat_consts())
    got = fast(linearize_interval, s, a0, a1, E, k, S, dt, flat_consts=m._flat_consts(), kernels=("det_linearize",))
    for name in ref._fields:
        torch.testing.assert_close(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=1e-11)
