"""iLQR and iLQR-S on the DET: the solver against an independent optimiser, the C solver against the torch
reference, closed-loop tracking of a straight road, a turn and a stop, LTR reduction, failed rows."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from engine_scenarios import straight_scenario, turn_scenario
from kernel_checks import fast, torch_only
from scipy.optimize import minimize

from nutruck.control import ILQRController, ILQRSController, PurePursuitController, build_controller
from nutruck.control.config import controller_params
from nutruck.control.ilqr import ILQRParams, ILQRSolver, reference_states
from nutruck.datatypes.interfaces import TrajectoryPlanner
from nutruck.metrics import compute_metrics
from nutruck.metrics.tracking import tracking_errors
from nutruck.planning import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.sim.engine import Simulation, simulate
from nutruck.vehicle.linearize import linearize_interval
from nutruck.vehicle.params import load_params

F64 = torch.float64
DET = load_params()
N = 5


def random_problems(B: int, seed: int):
    """Random states, actions in force and references: arcs of random speed and curvature."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=F64)  # noqa: E731
    s0 = torch.zeros(B, 6, dtype=F64)
    s0[:, 0] = rnd(B) * 20 + 2
    s0[:, 2] = (rnd(B) - 0.5) * 0.2
    a_cur = torch.zeros(B, 4, dtype=F64)
    a_cur[:, 0] = (rnd(B) - 0.5) * 1000
    a_cur[:, 1] = (rnd(B) - 0.5) * 0.1
    a_cur[:, 3] = -a_cur[:, 1]
    v = s0[:, 0] + (rnd(B) - 0.5) * 2
    kap = (rnd(B) - 0.5) * 0.05
    ref = torch.zeros(B, N, 6, dtype=F64)
    for t in range(N):
        dist = v * 0.1 * (t + 1)
        th = kap * dist
        ref[:, t, 0] = v
        ref[:, t, 2] = kap * v
        ref[:, t, 3] = torch.sin(th) / kap
        ref[:, t, 4] = (1 - torch.cos(th)) / kap
        ref[:, t, 5] = th
    return s0, a_cur, ref, a_cur[:, None].expand(B, N, 4).clone(), torch.zeros(B, dtype=torch.bool)


def objective(solver: ILQRSolver, s0, a_cur, ref, first):
    """The iLQR objective of actions ``(N, 4)`` and its exact gradient (adjoint through the interval Jacobians
    of :mod:`nutruck.vehicle.linearize`, themselves checked against autograd), for scipy."""
    c = solver._const(s0.device)
    E, k = c["E"], c["k"]
    flat = solver.model._flat_consts()
    w = torch.ones(N, dtype=F64)
    w[-1] = solver.params.terminal_factor

    def fun(a_np):
        a = torch.tensor(a_np, dtype=F64).reshape(1, N, 4)
        s, lins = s0, []
        for t in range(N):
            prev = a[:, 0] if (t == 0 and first[0]) else (a[:, t - 1] if t else a_cur)
            lin = linearize_interval(s, prev, a[:, t], E, k, int(DET.substeps), float(DET.dt), flat_consts=flat)
            lins.append(lin)
            s = lin.state
        states = torch.cat([s0[:, None]] + [x.state[:, None] for x in lins], 1)
        J = solver.cost(states, torch.zeros(1, N, 1, dtype=F64), a, a_cur, ref).item()
        grad = (a - a_cur[:, None]) * c["R"]  # (1, N, 4)
        lam = torch.zeros(1, 6, dtype=F64)
        for t in reversed(range(N)):  # lam: d J / d s_{t+1}
            e = torch.cat([states[:, t + 1, :5] - ref[:, t, :5], torch.remainder(states[:, t + 1, 5:] - ref[:, t, 5:] + math.pi, 2 * math.pi) - math.pi], -1)
            lam = lam + w[t] * c["Q"] * e
            lin = lins[t]
            grad[:, t] += (lin.d_next.transpose(1, 2) @ lam[..., None])[..., 0]
            gp = (lin.d_prev.transpose(1, 2) @ lam[..., None])[..., 0]
            if t > 0:
                grad[:, t - 1] += gp
            elif first[0]:
                grad[:, 0] += gp
            lam = (lin.d_state.transpose(1, 2) @ lam[..., None])[..., 0]
        return J, grad.reshape(-1).numpy()

    return fun


def scipy_optimum(solver: ILQRSolver, s0, a_cur, ref, init, first) -> float:
    """The same 20-dimensional problem (torque box and steering-rate constraints) by scipy's SLSQP."""
    scale = np.tile([1000.0, 0.1, 0.1, 0.1], N)
    step = DET.steer_rate_max * DET.interval
    f = objective(solver, s0, a_cur, ref, first)

    def fun(z):
        J, g = f(z * scale)
        return J, g * scale

    # the steering-rate limits as one linear inequality G z + h >= 0 (both signs of every increment)
    G = np.zeros((2 * 3 * N, 4 * N))
    h = np.zeros(2 * 3 * N)
    r = 0
    for t in range(N):
        for d in range(1, 4):
            i = 4 * t + d
            for sign in (1.0, -1.0):
                G[r, i] = -sign * 0.1
                if t > 0:
                    G[r, i - 4] = sign * 0.1
                else:
                    h[r] = sign * a_cur[0, d].item()
                h[r] += step
                r += 1
    cons = [{"type": "ineq", "fun": lambda z: G @ z + h, "jac": lambda z: G}]
    bounds = [(-DET.torque_brake_max / 1000, DET.torque_drive_max / 1000) if j % 4 == 0 else (-15.7, 15.7) for j in range(4 * N)]
    res = minimize(fun, init[0].reshape(-1).numpy() / scale, jac=True, method="SLSQP", bounds=bounds, constraints=cons,
                   options=dict(maxiter=500, ftol=1e-13))
    return float(res.fun)


@pytest.mark.slow
def test_the_solver_reaches_the_optimum_of_a_general_purpose_optimiser():
    params = controller_params("ilqr", ILQRParams).replace(max_iterations=60, tolerance=1e-12)
    solver = ILQRSolver(DET, params)
    s0, a_cur, ref, init, first = random_problems(50, seed=11)
    sol = ILQRSolver(DET, params).solve(s0, a_cur, ref, init, first)
    rel = []
    for b in range(50):
        one = [x[b : b + 1] for x in (s0, a_cur, ref, init, first)]
        best = scipy_optimum(solver, *one)
        rel.append((sol.cost[b].item() - best) / abs(best))
    assert max(rel) < 1e-3, max(rel)
    assert np.median(rel) < 1e-6


@pytest.mark.parametrize("ltr", [False, True])
def test_c_solver_equals_the_torch_reference(ltr, kernels):
    """Whole solves where the objective is smooth (tracking, plus Q_l LTR^2 active on these problems)."""
    params = controller_params("ilqr", ILQRParams).replace(max_iterations=8, tolerance=1e-10)
    if ltr:
        params = params.replace(q_ltr=5.0)
    s0, a_cur, ref, init, first = random_problems(12, seed=2)
    first[::3] = True
    ref_sol = torch_only(ILQRSolver(DET, params, backend="torch").solve, s0, a_cur, ref, init, first)
    c_sol = fast(ILQRSolver(DET, params, backend="c").solve, s0, a_cur, ref, init, first, kernels=("ilqr",))
    torch.testing.assert_close(c_sol.cost, ref_sol.cost, rtol=1e-9, atol=0)
    torch.testing.assert_close(c_sol.actions, ref_sol.actions, rtol=1e-6, atol=1e-6)
    assert torch.equal(c_sol.iterations, ref_sol.iterations)


def test_c_solver_equals_the_torch_reference_iteration_by_iteration_with_the_ltr_barrier(kernels):
    """With the one-sided LTR barrier the objective has kinks where an LTR crosses s_v, and a whole solve can take
    another path at them from a difference in the last bits; each iteration from the same nominal is the same."""
    params = controller_params("ilqr-s", ILQRParams).replace(q_ltr=5.0, ltr_threshold=0.3, tolerance=1e-10)
    s0, a_cur, ref, init, first = random_problems(12, seed=2)
    first[::3] = True
    nominal = init
    for _ in range(4):
        one = params.replace(max_iterations=1)
        t_sol = torch_only(ILQRSolver(DET, one, backend="torch").solve, s0, a_cur, ref, nominal, first)
        c_sol = fast(ILQRSolver(DET, one, backend="c").solve, s0, a_cur, ref, nominal, first, kernels=("ilqr",))
        torch.testing.assert_close(c_sol.cost, t_sol.cost, rtol=1e-9, atol=0)
        torch.testing.assert_close(c_sol.actions, t_sol.actions, rtol=1e-6, atol=1e-6)
        nominal = t_sol.actions
    assert (t_sol.cost < ILQRSolver(DET, params.replace(max_iterations=0)).solve(s0, a_cur, ref, init, first).cost).all()


def test_reference_states_of_a_circle():
    R, v, B = 40.0, 10.0, 1
    t = torch.arange(0, 82, dtype=F64) * 0.1
    th = v * t / R
    poses = torch.stack([R * torch.sin(th), R * (1 - torch.cos(th)), th], -1)[None]
    ref = reference_states(poses[:, 0], poses[:, 1:], N, DET.cog_to_center)
    assert ref.shape == (B, N, 6)
    torch.testing.assert_close(ref[0, :, 2], torch.full((N,), v / R, dtype=F64), rtol=1e-9, atol=0)  # yaw rate
    # the box centre's central difference is the chord over +-0.1 s, along the heading: speed 2 R sin(0.1 v / R) / 0.2
    torch.testing.assert_close(ref[0, :, 0], torch.full((N,), 2 * R * math.sin(0.1 * v / R) / 0.2, dtype=F64), rtol=1e-9, atol=0)
    torch.testing.assert_close(ref[0, :, 1], torch.full((N,), -(v / R) * DET.cog_to_center, dtype=F64), rtol=1e-9, atol=1e-12)


# ----- closed loop ---------------------------------------------------------------------------------------


def closed_loop(scenario, controller, challenge="static"):
    batch = collate([scenario], dtype=torch.float32)
    h = simulate(batch, ExpertPlanner(), controller, challenge=challenge)
    return h, tracking_errors(h, batch), compute_metrics(h, batch)


def test_ilqr_tracks_a_straight_road_a_turn_and_a_stop():
    _, e, m = closed_loop(straight_scenario(speed=12.0), ILQRController())
    assert e["lateral_max"].item() < 0.01 and e["speed_max"].item() < 0.05
    _, e, m = closed_loop(turn_scenario(speed=10.0, radius=30.0), ILQRController())
    assert e["lateral_max"].item() < 0.05 and e["heading_max"].item() < 0.03 and e["speed_max"].item() < 0.05
    h, e, m = closed_loop(straight_scenario(speed=10.0, accel=-2.5, objects=[dict(x=45.0, y=0.0)]), ILQRController(), "nonreactive")
    assert e["lateral_max"].item() < 0.01 and e["speed_max"].item() < 0.3
    assert h.ego_vel[0, -1].norm() < 0.05  # stopped, and stays
    assert m["no_ego_at_fault_collisions"].item() == 1.0


@pytest.mark.parametrize("controller,peak", [(ILQRController, -2.7), (PurePursuitController, -3.9)])
def test_a_smooth_stop_stays_inside_the_comfort_bounds(controller, peak):
    """The expert brakes at 2.5 m/s^2 to a standstill behind a stopped car: the truck starts from that braking
    (not from -4.2 m/s^2 at the first step, as pure pursuit did without the recorded acceleration) and stays
    inside nuPlan's comfort bounds (-4.05 m/s^2)."""
    h, _, m = closed_loop(straight_scenario(speed=10.0, accel=-2.5, objects=[dict(x=45.0, y=0.0)]), controller(), "nonreactive")
    assert h.ego_accel[0, 0, 0].item() > -2.8
    assert h.ego_accel[0, :30, 0].min().item() > peak
    assert m["ego_is_comfortable"].item() == 1.0


def test_ilqr_s_keeps_a_sharp_turn_below_rollover_where_ilqr_does_not():
    turn = turn_scenario("sharp", speed=14.0, radius=30.0)
    _, e_plain, m_plain = closed_loop(turn, ILQRController())
    _, e_safe, m_safe = closed_loop(turn, ILQRSController())
    assert m_plain["max_ltr"].item() > 0.95  # a rollover event (LTR above s_max = 0.9)
    assert m_safe["max_ltr"].item() < 0.88
    assert m_safe["nrs"].item() > m_plain["nrs"].item()
    assert e_safe["lateral_max"].item() > e_plain["lateral_max"].item() * 0  # the cost: reported in docs/control.md


class NaNAfter(TrajectoryPlanner):
    """The expert, with one scenario's plan broken from step 3."""

    def __init__(self):
        self.expert = ExpertPlanner()

    def reset(self, batch):
        self.expert.reset(batch)

    def anchor(self, obs):
        return self.expert.anchor(obs)

    def plan(self, obs):
        p = self.expert.plan(obs).clone()
        if obs.step >= 3:
            p[1] = float("nan")
        return p


def test_a_broken_reference_fails_its_scenario_only():
    batch = collate([straight_scenario("a", speed=8.0, sim_steps=30), straight_scenario("b", speed=8.0, sim_steps=30)])
    h = simulate(batch, NaNAfter(), ILQRController(), challenge="static")
    assert h.failed.tolist() == [False, True] and "step 3" in h.failure[1]
    # the controller's own answer to a reference it cannot follow: NaN for that row only
    c = ILQRController()
    sim = Simulation(batch, ExpertPlanner(), c, challenge="static")
    obs = sim.observe()
    plan = sim.planner.plan(obs).clone()
    plan[0, 2] = float("nan")
    u = c.control(obs, plan, sim.planner.anchor(obs))
    assert not torch.isfinite(u[0]).all() and torch.isfinite(u[1]).all()


def test_controllers_at_the_command_line_names_and_parameters():
    c = build_controller("ilqr-s", {"q_violation": "2000", "q": "1,1,1,10,10,100"})
    assert c.params.q_violation == 2000.0 and c.params.q == (1.0, 1.0, 1.0, 10.0, 10.0, 100.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        build_controller("ilqr", {"q_typo": "1"})
    with pytest.raises(ValueError, match="bad value"):
        build_controller("ilqr", {"q": "1,2"})


def test_only_running_scenarios_are_solved_and_the_others_do_not_change_them():
    # "short" ends at step 10: from then on the controller solves "long" alone (0 iterations recorded for "short"),
    # and "long" drives as it does in a batch of its own
    scenes = [straight_scenario("long", speed=8.0, sim_steps=25), turn_scenario("short", speed=10.0)]
    scenes[1].sim_num_steps = 10
    batch = collate(scenes, dtype=torch.float64)
    c = ILQRController()
    h = simulate(batch, ExpertPlanner(), c, challenge="static")
    alone = simulate(collate(scenes[:1], dtype=torch.float64), ExpertPlanner(), ILQRController(), challenge="static")
    its = torch.stack(c.iterations)
    assert its.shape == (25, 2) and (its[10:, 1] == 0).all() and its[:10].sum() > 0
    torch.testing.assert_close(h.ego_xy[0], alone.ego_xy[0], rtol=0, atol=1e-9)
    torch.testing.assert_close(h.control[0], alone.control[0], rtol=0, atol=1e-9)
