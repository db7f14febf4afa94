"""Physics tests of the DET model, the kinematic bicycle and the action patterns."""

from __future__ import annotations

import math

import kernel_checks
import pytest
import torch
from scipy.integrate import solve_ivp

from nutruck.vehicle import ACTION_DIMS, BicycleParams, DETModel, DETParams, KinematicBicycle, ParamsError, expand_action, load_params, reduce_control
from nutruck.vehicle.params import DEFAULT_PARAMS_PATH
from nutruck.vehicle.poses import car_pose_from_state, car_state_from_pose, det_pose_from_state, det_state_from_pose

F64 = torch.float64


@pytest.fixture(scope="module")
def model() -> DETModel:
    """The model as the simulator runs it (fast path where it builds; the eager reference otherwise)."""
    return DETModel()


def const_controls(u: torch.Tensor, n: int) -> torch.Tensor:
    return u[:, None].expand(u.shape[0], n, 12).contiguous()


def controls(torque, steer, b: int = 1, dtype=F64) -> torch.Tensor:
    u = torch.zeros(b, 12, dtype=dtype)
    u[:, :6] = torch.as_tensor(torque, dtype=dtype).reshape(-1, 1) if torch.is_tensor(torque) else torque
    u[:, 6:] = torch.as_tensor(steer, dtype=dtype)
    return u


# ----- parameters ------------------------------------------------------------------------------------


def test_parameter_file_holds_the_paper_table():
    p = load_params()
    table = dict(mass=1.051e4, pacejka_B=6.876, pacejka_C=1.6, pacejka_D=12712.3, pacejka_E=-0.2998, pacejka_Sh=-0.00001,
                 pacejka_Sv=1.4, ltr_max=0.9, wheel_radius=0.51, rolling_resistance=0.004, yaw_inertia=6.609e4,
                 air_density=1.206, drag_coefficient=0.56, frontal_area=10.0, cog_height=1.5, track_width=2.03)
    for name, value in table.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-12), name
    assert (p.length, p.width, p.dt, p.substeps) == (8.0, 2.5, 0.01, 10)
    assert p.steer_max == pytest.approx(math.pi / 2)


def test_parameter_file_errors_name_the_problem(tmp_path):
    text = DEFAULT_PARAMS_PATH.read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text + "\nmystery: {value: 1, unit: m}\n")
    with pytest.raises(ParamsError, match="bad.yaml.*mystery"):
        load_params(bad)
    bad.write_text(text.replace("mass:", "# mass:"))
    with pytest.raises(ParamsError, match="missing.*mass"):
        load_params(bad)
    bad.write_text(text.replace("value: 10510.0", "value: -3"))
    with pytest.raises(ParamsError, match="mass must be positive"):
        load_params(bad)


def test_static_loads_balance_weight_and_moment():
    p = load_params()
    fs = p.static_wheel_loads
    assert fs.sum() == pytest.approx(p.mass * p.gravity, rel=1e-12)
    assert (fs * p.wheel_x).sum() == pytest.approx(0.0, abs=1e-6)  # no pitch moment about the CoG
    # transfer: no net vertical force; moments m ax h (pitch) and m ay h (roll)
    assert p.lon_transfer.sum() == pytest.approx(0, abs=1e-9) and p.lat_transfer.sum() == pytest.approx(0, abs=1e-9)
    assert (p.lon_transfer * p.wheel_x).sum() == pytest.approx(-p.mass * p.cog_height, rel=1e-12)
    assert (p.lat_transfer * p.wheel_y).sum() == pytest.approx(-p.mass * p.cog_height, rel=1e-12)


# ----- longitudinal ---------------------------------------------------------------------------------


def test_straight_line_acceleration_from_rest(model):
    p = model.params
    torque = 1000.0
    r = model.rollout(torch.zeros(1, 6, dtype=F64), const_controls(controls(torque, 0.0), 30))
    vx = r.states[0, :, 0]
    for k in (50, 150, 299):  # measured acceleration from the states
        a = (vx[k + 1] - vx[k]) / p.dt
        drag = 0.5 * p.air_density * p.drag_coefficient * p.frontal_area * vx[k] ** 2
        expected = (6 * torque / p.wheel_radius - p.rolling_resistance * p.mass * p.gravity - drag) / p.mass
        assert a == pytest.approx(expected.item(), rel=0.01)
        assert r.accel[0, k, 0] == pytest.approx(expected.item(), rel=0.01)
    assert r.states[0, -1, 1:3].abs().max() < 1e-6 and r.states[0, -1, 4].abs() < 1e-5  # straight


def test_coasting_decelerates_by_rolling_resistance_and_drag(model):
    p = model.params
    s0 = torch.tensor([[20.0, 0, 0, 0, 0, 0]], dtype=F64)
    r = model.rollout(s0, const_controls(controls(0.0, 0.0), 50))
    vx = r.states[0, :, 0]
    for k in (0, 200, 499):
        a = (vx[k + 1] - vx[k]) / p.dt
        expected = -(p.rolling_resistance * p.gravity + 0.5 * p.air_density * p.drag_coefficient * p.frontal_area
                     * vx[k] ** 2 / p.mass)
        assert a.item() == pytest.approx(expected.item(), rel=0.01)
    assert 19.0 < vx[-1] < 20.0


# ----- lateral ----------------------------------------------------------------------------------------


def _steady_turn(model, speeds, steer, pattern="A2-RWL", seconds=20.0):
    """Drive a batch at constant steering with a speed-holding P controller; final states and aux."""
    p = model.params
    b = len(speeds)
    s = torch.zeros(b, 6, dtype=F64)
    s[:, 0] = torch.tensor(speeds, dtype=F64)
    target = s[:, 0].clone()
    act = torch.zeros(b, ACTION_DIMS[pattern], dtype=F64)
    act[:, 1] = torch.as_tensor(steer, dtype=F64)
    u_prev = expand_action(pattern, act)
    r = None
    for _ in range(int(seconds / p.interval)):
        act = act.clone()
        drag = 0.5 * p.air_density * p.drag_coefficient * p.frontal_area * s[:, 0] ** 2
        ff = (p.rolling_resistance * p.mass * p.gravity + drag) * p.wheel_radius / 6
        act[:, 0] = ff + 3000.0 * (target - s[:, 0])
        r = model.advance(s, u_prev, expand_action(pattern, act), limits=False)
        s, u_prev = r.state, r.control
    return s, r


def test_steady_cornering_ltr_matches_lateral_acceleration(model):
    p = model.params
    speeds = [5.0, 10.0, 15.0]
    s, r = _steady_turn(model, speeds, [0.25, 0.06, 0.03])
    ay = s[:, 0] * s[:, 2]  # measured: steady state, vy' = 0
    assert torch.all(ay.abs() > 0.5)
    expected = 2 * p.cog_height * ay.abs() / (p.gravity * p.track_width)
    torch.testing.assert_close(r.ltr[:, -1], expected, rtol=0.03, atol=0)
    assert torch.all(s[:, 2] > 0)  # positive steering turns left (counter-clockwise)
    # the right wheels carry the extra load in a left turn
    fz = r.fz[:, -1]
    assert torch.all(fz[:, 1::2].sum(-1) > fz[:, 0::2].sum(-1))


def test_sharp_fast_turn_is_a_rollover_event(model):
    p = model.params
    s0 = torch.tensor([[20.0, 0, 0, 0, 0, 0]], dtype=F64)
    gentle = model.rollout(s0, const_controls(expand_action("A2-RWL", torch.tensor([[300.0, 0.01]], dtype=F64)), 20))
    sharp = model.rollout(s0, const_controls(expand_action("A2-RWL", torch.tensor([[300.0, 0.2]], dtype=F64)), 20))
    assert not model.rollover(gentle.ltr).any() and gentle.ltr.max() < 0.3
    assert model.rollover(sharp.ltr).any() and sharp.ltr.max() > p.ltr_max
    # a rollover needs lateral acceleration near 0.9 g w / (2 h) = 5.9 m/s^2
    assert sharp.accel[0, :, 1].abs().max() > p.ltr_max * p.gravity * p.track_width / (2 * p.cog_height)


def test_left_and_right_turns_mirror(model):
    sl, rl = _steady_turn(model, [8.0], [0.08], seconds=6.0)
    sr, rr = _steady_turn(model, [8.0], [-0.08], seconds=6.0)
    mirror = torch.tensor([1, -1, -1, 1, -1, -1], dtype=F64)
    # only the tyre's residual offsets Sh, Sv (about 1e-3 N at zero slip) break the symmetry
    torch.testing.assert_close(sr, sl * mirror, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(rr.ltr, rl.ltr, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(rr.fz[..., [1, 0, 3, 2, 5, 4]], rl.fz, rtol=1e-5, atol=1e-2)


def test_fro_turns_tighter_than_rwl(model):
    p = model.params
    radii = {}
    for pattern in ("A2-FRO", "A2-RWL"):
        s, _ = _steady_turn(model, [2.0], [0.2], pattern=pattern, seconds=10.0)
        radii[pattern] = (s[0, 0] / s[0, 2]).item()
    spacing = p.axle_x[0] - p.axle_x[1]
    # kinematic values: FRO turns about the middle axle line, RWL about the rear axle line
    assert radii["A2-FRO"] == pytest.approx(spacing / math.tan(0.2), rel=0.05)
    assert radii["A2-RWL"] == pytest.approx(2 * spacing / math.tan(0.2), rel=0.05)
    assert radii["A2-FRO"] < 0.6 * radii["A2-RWL"]


# ----- robustness -------------------------------------------------------------------------------------


@pytest.mark.parametrize("fast", [False, True])
def test_no_nan_for_random_states_and_controls(fast):
    m = DETModel(fast=fast)
    p = m.params
    g = torch.Generator().manual_seed(0)
    b = 2048 if fast else 256
    s = torch.zeros(b, 6, dtype=F64)
    s[:, 0] = torch.rand(b, generator=g, dtype=F64) * 30
    s[: b // 4, 0] = 0.0  # standstill
    s[:, 1] = torch.randn(b, generator=g, dtype=F64) * 2
    s[:, 2] = torch.randn(b, generator=g, dtype=F64)
    s[:, 5] = torch.rand(b, generator=g, dtype=F64) * 20 - 10
    u_prev = None
    for n in range(20):
        u = torch.empty(b, 12, dtype=F64)
        u[:, :6] = torch.rand(b, 6, generator=g, dtype=F64) * (p.torque_drive_max + p.torque_brake_max) - p.torque_brake_max
        u[:, 6:] = (torch.rand(b, 6, generator=g, dtype=F64) * 2 - 1) * p.steer_max
        u[::3, 6:] = p.steer_max * torch.sign(u[::3, 6:])  # |d| = pi/2
        ds, aux = m.derivative(s, u)
        assert torch.isfinite(ds).all() and all(torch.isfinite(v).all() for v in aux.values())
        r = m.advance(s, u if u_prev is None else u_prev, u, limits=False)
        assert torch.isfinite(r.states).all() and torch.isfinite(r.ltr).all() and torch.isfinite(r.fz).all()
        assert (r.states[..., 0] >= 0).all()
        s, u_prev = r.state, u
    assert s[:, :3].abs().max() < 200  # bounded velocities even under random full-range inputs


def test_euler_100hz_close_to_adaptive_reference(model):
    """Smooth inputs over 15 s: the 100 Hz Euler trajectory stays close to an adaptive high-order solver."""
    p = model.params
    s0 = torch.tensor([[12.0, 0, 0, 0, 0, 0]], dtype=F64)

    def u_of(t: float) -> torch.Tensor:
        d = 0.06 * math.sin(2 * math.pi * t / 6.0)
        torque = 600.0 + 400.0 * math.sin(2 * math.pi * t / 10.0)
        return expand_action("A2-RWL", torch.tensor([[torque, d]], dtype=F64))

    def f(s, t):
        return model.derivative(s, u_of(t))[0]

    s = s0.clone()
    euler = [s]
    for k in range(1500):
        s = model.step(s, u_of(k * p.dt))[0]
        euler.append(s)
    # high-accuracy reference: scipy's adaptive 8th-order Runge-Kutta
    sol = solve_ivp(lambda t, y: f(torch.from_numpy(y)[None], t)[0].numpy(), (0.0, 15.0), s0[0].numpy(),
                    method="DOP853", rtol=1e-9, atol=1e-9, t_eval=[k * p.dt for k in range(1501)])
    assert sol.success
    ref = [torch.from_numpy(sol.y.T)]
    e, r = torch.cat(euler), torch.cat(ref)
    err = (e - r).abs().max(0).values
    assert err[3:5].max() < 0.15  # position, m, over about 250 m driven (measured: 0.06)
    assert err[5] < math.radians(0.2)  # measured: 0.055 deg
    assert err[0] < 0.01 and err[1] < 0.01 and err[2] < math.radians(0.2)
    assert r[-1, 3] > 200  # it did drive


# ----- low speed and standstill ------------------------------------------------------------------------


def test_stand_still_with_zero_torque_does_not_move(model):
    s0 = torch.tensor([[0, 0, 0, 10.0, -5.0, 0.7]], dtype=F64)
    for steer in (0.0, 0.4, math.pi / 2):
        r = model.rollout(s0, const_controls(controls(0.0, steer), 150))
        assert torch.isfinite(r.states).all()
        assert (r.states[0, :, 3:] - s0[0, 3:]).abs().max() < 1e-6
        assert r.states[0, :, :3].abs().max() < 1e-7


def test_braking_at_standstill_holds_and_never_reverses(model):
    s0 = torch.zeros(1, 6, dtype=F64)
    r = model.rollout(s0, const_controls(controls(-3000.0, 0.0), 100))
    assert (r.states[0, :, 0] >= 0).all() and r.states[0, :, 0].max() < 1e-12
    # the tyre's residual force at zero slip (Sh, Sv: 1.4e-3 N) moves it by well under a micrometre
    assert r.states[0, :, 3:].abs().max() < 1e-6
    # with steering: the brake force must not push the standing truck sideways either
    r = model.rollout(s0, const_controls(controls(-3000.0, 0.5), 100))
    assert r.states[0].abs().max() < 1e-6
    # torque below the rolling resistance: regularised Coulomb friction lets it roll no faster than v_c
    p = model.params
    breakaway = p.rolling_resistance * p.mass * p.gravity * p.wheel_radius / 6
    r = model.rollout(s0, const_controls(controls(0.9 * breakaway, 0.0), 50))
    assert 0 < r.states[0, -1, 0] <= p.friction_reg_speed


def test_start_accelerate_stop_and_stand(model):
    """Drive off, brake to a stop (with steering), keep braking, then release: no reverse, no creep,
    no oscillation of the lateral states."""
    s = torch.zeros(1, 6, dtype=F64)
    seq = ([controls(1500.0, 0.3 * math.sin(n / 8)) for n in range(50)]
           + [controls(-2500.0, 0.3) for _ in range(60)] + [controls(0.0, 0.3) for _ in range(50)])
    r = model.rollout(s, torch.stack(seq, 1))
    st = r.states[0]
    assert torch.isfinite(st).all() and (st[:, 0] >= 0).all()
    assert st[:, 0].max() > 5
    stop = int(torch.nonzero(st[500:, 0] < 1e-6)[0]) + 500
    assert stop < 1000
    after = st[stop:]
    assert (after[:, 0] < 1e-6).all()  # stays stopped under the brake and after release
    assert (after[:, 3:5] - after[0, 3:5]).abs().max() < 0.05  # settles within centimetres ...
    assert (after[-300:, 3:] - after[-300, 3:]).abs().max() < 1e-6  # ... and then does not creep
    assert after[-1, 1:3].abs().max() < 1e-6
    # no oscillation: the lateral velocity and yaw rate decay without changing sign after the stop
    for q in (1, 2):
        x = after[:, q]
        x = x[x.abs() > 1e-9]
        assert ((x[1:] * x[:-1]) < 0).sum() <= 1


def test_low_speed_floor_is_what_keeps_euler_stable():
    """The same manoeuvre with a tiny slip floor oscillates: the floor is needed, not decorative."""
    p = load_params()
    s0 = torch.tensor([[0.3, 0.05, 0.05, 0, 0, 0]], dtype=F64)
    u = const_controls(controls(150.0, 0.3), 30)
    good = DETModel(p, fast=False).rollout(s0, u).states[0]
    bad = DETModel(p.replace(slip_speed_floor=0.01), fast=False).rollout(s0, u).states[0]
    flips = lambda x: int(((x[1:] * x[:-1]) < 0).sum())  # noqa: E731
    assert flips(good[:, 2]) <= 2 and torch.isfinite(good).all()
    assert torch.isfinite(bad).all() and flips(bad[:, 2]) > 20  # the yaw rate flips sign at nearly every step
    assert p.slip_floor == pytest.approx(p.slip_floor_bound) and 0.5 < p.slip_floor < 3.0


# ----- fast path, dtypes, jacobians ----------------------------------------------------------------------


def _random_batch(b, dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    s = torch.zeros(b, 6, dtype=dtype)
    s[:, 0] = torch.rand(b, generator=g).to(dtype) * 25
    s[:, 1] = torch.randn(b, generator=g).to(dtype) * 0.3
    s[:, 2] = torch.randn(b, generator=g).to(dtype) * 0.2
    s[:, 3:5] = torch.randn(b, 2, generator=g).to(dtype) * 50
    s[:, 5] = torch.randn(b, generator=g).to(dtype)
    u0 = torch.zeros(b, 12, dtype=dtype)
    u0[:, :6] = torch.randn(b, 6, generator=g).to(dtype) * 800
    u0[:, 6:] = torch.randn(b, 6, generator=g).to(dtype) * 0.2
    u1 = u0 + torch.cat((torch.randn(b, 6, generator=g) * 300, torch.randn(b, 6, generator=g) * 0.05), 1).to(dtype)
    return s, u0, u1


@pytest.mark.usefixtures("kernels")
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("b", [1, 7, 1500])
@pytest.mark.parametrize("interp", ["linear", "zoh"])
def test_fast_path_matches_reference(dtype, b, interp):
    p = load_params().replace(control_interp=interp)
    s, u0, u1 = _random_batch(b, dtype)
    fast = kernel_checks.fast(DETModel(p, fast=True).advance, s, u0, u1, kernels=("det",))
    ref = DETModel(p, fast=False).advance(s, u0, u1)
    tol = dict(rtol=2e-5, atol=2e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-8)
    for name in ("state", "states", "ltr", "accel", "control"):
        torch.testing.assert_close(getattr(fast, name), getattr(ref, name), **tol, msg=name)
    torch.testing.assert_close(fast.fz, ref.fz, rtol=tol["rtol"], atol=1e3 * tol["atol"])


def test_nan_propagates_and_autograd_flows(model):
    s, u0, u1 = _random_batch(4, torch.float32)
    s[1, 0] = float("nan")
    r = model.advance(s, u0, u1)
    assert torch.isnan(r.state[1]).all() and torch.isfinite(r.state[[0, 2, 3]]).all()  # never silently repaired
    s, u0, u1 = _random_batch(2, F64)
    u1.requires_grad_(True)
    out = model.rollout(s, torch.stack([u1, u1], 1)).states[:, -1, 0].sum()
    (grad,) = torch.autograd.grad(out, u1)
    assert torch.isfinite(grad).all() and (grad[:, :6] > 0).all()  # more torque, faster


def test_float32_tracks_float64():
    s, u0, u1 = _random_batch(64, F64)
    m = DETModel(fast=False)
    r64 = m.rollout(s, torch.stack([u0, u1, u0, u1], 1))
    r32 = m.rollout(s.float(), torch.stack([u0, u1, u0, u1], 1).float())
    assert r32.states.dtype == torch.float32
    torch.testing.assert_close(r32.states.double(), r64.states, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(r32.ltr.double(), r64.ltr, rtol=1e-4, atol=1e-4)


def test_actuator_limits():
    m = DETModel(fast=False)
    p = m.params
    u_prev = controls(0.0, 0.0)
    u_next = controls(1e5, 1.0)
    u_next[0, :3] = -1e5
    c = m.clip_controls(u_prev, u_next)
    assert c[0, :3].tolist() == [-p.torque_brake_max] * 3 and c[0, 3:6].tolist() == [p.torque_drive_max] * 3
    assert c[0, 6:] == pytest.approx([p.steer_rate_max * p.interval] * 6)
    for model in (m, DETModel()):  # eager and (where it builds) the C fast path
        r = model.advance(torch.zeros(1, 6, dtype=F64), u_prev, u_next)
        torch.testing.assert_close(r.control, c)
        s, u0, u1 = _random_batch(300, torch.float32)
        u1 = u1 * 8  # torque and steering-rate limits bind
        torch.testing.assert_close(model.advance(s, u0, u1).control, m.clip_controls(u0, u1))


def test_jacobians_match_finite_differences():
    m = DETModel(fast=False)
    s, u0, _ = _random_batch(3, F64, seed=4)
    s[:, 0] += 3.0
    A, Bu = m.jacobians(s, u0, 0.01)
    assert A.shape == (3, 6, 6) and Bu.shape == (3, 6, 12)
    eps = 1e-6
    for j in range(6):
        e = torch.zeros(6, dtype=F64)
        e[j] = eps
        fd = (m.step(s + e, u0)[0] - m.step(s - e, u0)[0]) / (2 * eps)
        torch.testing.assert_close(A[:, :, j], fd, rtol=1e-5, atol=1e-7)
    for j in range(12):
        e = torch.zeros(12, dtype=F64)
        e[j] = eps * (1e3 if j < 6 else 1.0)
        fd = (m.step(s, u0 + e)[0] - m.step(s, u0 - e)[0]) / (2 * e[j])
        torch.testing.assert_close(Bu[:, :, j], fd, rtol=1e-5, atol=1e-9)
    # the interval map
    u1 = u0.clone()
    As, B0, B1 = m.interval_jacobians(s, u0, u1)
    assert As.shape == (3, 6, 6) and B0.shape == B1.shape == (3, 6, 12)

    def advance(s_, a, b):
        return m.advance(s_, a, b, limits=False).state

    for j in range(6):
        e = torch.zeros(6, dtype=F64)
        e[j] = eps
        fd = (advance(s + e, u0, u1) - advance(s - e, u0, u1)) / (2 * eps)
        torch.testing.assert_close(As[:, :, j], fd, rtol=1e-5, atol=1e-7)
    for j in (0, 7):  # a torque and a steering angle, of the previous and of the next command
        e = torch.zeros(12, dtype=F64)
        e[j] = eps * (1e3 if j < 6 else 1.0)
        fd = (advance(s, u0 + e, u1) - advance(s, u0 - e, u1)) / (2 * e[j])
        torch.testing.assert_close(B0[:, :, j], fd, rtol=1e-5, atol=1e-8)
        fd = (advance(s, u0, u1 + e) - advance(s, u0, u1 - e)) / (2 * e[j])
        torch.testing.assert_close(B1[:, :, j], fd, rtol=1e-5, atol=1e-8)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    s, u0, u1 = _random_batch(256, torch.float32)
    m = DETModel()
    cpu = m.advance(s, u0, u1)
    gpu = m.advance(s.cuda(), u0.cuda(), u1.cuda())
    torch.testing.assert_close(gpu.states.cpu(), cpu.states, rtol=1e-4, atol=1e-3)


def test_pose_state_round_trip():
    """DET: box-centre pose and velocity -> CoG state -> the same pose and velocity (rigid body)."""
    p = DETParams()
    xy = torch.tensor([[3.0, 4.0]], dtype=F64)
    hd = torch.tensor([0.8], dtype=F64)
    vel = torch.tensor([[4.0, 3.5]], dtype=F64)
    wz = torch.tensor([0.3], dtype=F64)
    st = det_state_from_pose(xy, hd, vel, wz, p.cog_to_center)
    back = det_pose_from_state(st, p.cog_to_center)
    torch.testing.assert_close(back["xy"], xy)
    torch.testing.assert_close(back["vel"], vel)
    torch.testing.assert_close(back["yaw_rate"], wz)
    # the CoG lies ahead of the box centre by -cog_to_center
    assert torch.dot(st[0, 3:5] - xy[0], torch.tensor([math.cos(0.8), math.sin(0.8)], dtype=F64)) == pytest.approx(
        -p.cog_to_center)


# ----- kinematic bicycle -----------------------------------------------------------------------------------


def test_bicycle_step_by_hand():
    car = KinematicBicycle()
    s = torch.tensor([[1.0, 2.0, 0.3, 10.0, 0.1, 0.5]], dtype=F64)
    out = car.step(s, torch.tensor([[1.5, 0.2]], dtype=F64), 0.1)[0]
    a = 0.5 + 0.1 / 0.3 * (1.5 - 0.5)
    d_ideal = 0.1 + 0.1 * 0.2
    d = 0.1 + 0.1 / 0.15 * (d_ideal - 0.1)
    expected = [1.0 + 10 * math.cos(0.3) * 0.1, 2.0 + 10 * math.sin(0.3) * 0.1,
                0.3 + 10 * math.tan(0.1) / 3.089 * 0.1, 10.0 + a * 0.1, d, a]
    assert out.tolist() == pytest.approx(expected, rel=1e-12)
    # steering clip, heading wrap, and negative speed allowed (nuPlan does not clip v)
    s = torch.tensor([[0, 0, math.pi - 0.01, 0.5, 1.04, 0.0]], dtype=F64)
    out = car.step(s, torch.tensor([[-20.0, 5.0]], dtype=F64), 0.1)[0]
    assert out[4] == pytest.approx(math.pi / 3) and -math.pi <= out[2] < -math.pi + 0.5 and out[3] < 0


def test_bicycle_circle_and_centre_conversion():
    car = KinematicBicycle(wrap_heading=False)
    d = 0.2
    s = torch.tensor([[0, 0, 0, 5.0, d, 0]], dtype=F64)
    states = car.rollout(s, torch.zeros(1, 400, 2, dtype=F64), 0.01)
    radius = 3.089 / math.tan(d)
    centre = torch.tensor([0.0, radius], dtype=F64)
    torch.testing.assert_close((states[0, :, :2] - centre).norm(dim=-1), torch.full((401,), radius, dtype=F64),
                               rtol=2e-3, atol=0)
    end = states[:, -1]
    pose = car_pose_from_state(end, 3.089, BicycleParams().rear_axle_to_center)
    back = car_state_from_pose(pose["xy"], pose["heading"], pose["vel"], BicycleParams().rear_axle_to_center)
    torch.testing.assert_close(back[:, :4], end[:, :4])
    assert BicycleParams().rear_axle_to_center == pytest.approx(5.176 / 2 - 1.127)
    assert BicycleParams.for_det(DETParams()).wheelbase == pytest.approx(5.0)


# ----- action patterns --------------------------------------------------------------------------------------


def test_action_patterns():
    a12 = torch.arange(12.0).reshape(1, 12)
    assert torch.equal(expand_action("A12", a12), a12)
    assert expand_action("A4", torch.tensor([100.0, 0.1, 0.2, -0.3])).tolist() == pytest.approx(
        [100.0] * 6 + [0.1, 0.1, 0.2, 0.2, -0.3, -0.3])
    assert expand_action("A2-FRO", torch.tensor([50.0, 0.4])).tolist() == pytest.approx([50.0] * 6 + [0.4, 0.4, 0, 0, -0.4, -0.4])
    assert expand_action("A2-RWL", torch.tensor([50.0, 0.4])).tolist() == pytest.approx(
        [50.0] * 6 + [0.4, 0.4, math.atan(0.2), math.atan(0.2), 0, 0])
    batch = torch.randn(5, 3, 4)
    assert expand_action("A4", batch).shape == (5, 3, 12)
    torch.testing.assert_close(reduce_control("A4", expand_action("A4", batch)), batch)
    with pytest.raises(ValueError, match="unknown action pattern"):
        expand_action("A3", torch.zeros(3))
    with pytest.raises(ValueError, match="A2-FRO takes"):
        expand_action("A2-FRO", torch.zeros(4))
    # RWL is the small-angle Ackermann of evenly spaced axles: the middle wheels follow the turn
    p = load_params()
    assert p.axle_x[0] - p.axle_x[1] == pytest.approx(p.axle_x[1] - p.axle_x[2])


def test_bad_inputs_are_rejected():
    m = DETModel(fast=False)
    with pytest.raises(ValueError, match="last dimension of 6"):
        m.derivative(torch.zeros(2, 5), torch.zeros(2, 12))
    with pytest.raises(ValueError, match="last dimension of 12"):
        m.derivative(torch.zeros(2, 6), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="dtype/device"):
        m.derivative(torch.zeros(2, 6), torch.zeros(2, 12, dtype=F64))
