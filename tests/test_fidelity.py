"""The fidelity protocol: the high-accuracy reference, the hi-fi variant and the report files."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from nutruck.report.fidelity import CSV_COLUMNS, write_fidelity
from nutruck.vehicle.det import DETModel
from nutruck.vehicle.fidelity import QUANTITIES, Trajectory, errors, run_fidelity, sine_clips
from nutruck.vehicle.hifi import HiFiDETModel, HiFiParams, rk4_rollout, substep_controls

F64 = torch.float64


@pytest.fixture(scope="module")
def model():
    return DETModel(fast=False)


@pytest.fixture(scope="module")
def clips(model):
    return sine_clips(6, 2.0, seed=3, model=model)


@pytest.fixture(scope="module")
def inputs(model, clips):
    r = model.rollout(clips.state0, clips.controls, clips.u0)
    return r, substep_controls(model, clips.u0, r.controls)


def _rk4(model, clips, u_sub, refine):
    return rk4_rollout(model.derivative, clips.state0, u_sub, float(model.params.dt), refine)[0]


def test_clips_are_deterministic_and_within_the_actuator_limits(model, clips):
    again = sine_clips(6, 2.0, seed=3, model=model)
    assert torch.equal(again.controls, clips.controls) and torch.equal(again.u0, clips.u0)
    other = sine_clips(6, 2.0, seed=4, model=model)
    assert not torch.equal(other.controls, clips.controls)
    p = model.params
    # the commands pass the actuator limits unchanged, so Euler and the references see the same input
    assert torch.equal(model.clip_controls(clips.u0, clips.controls[:, 0]), clips.controls[:, 0])
    u = torch.cat((clips.u0[:, None], clips.controls), 1)
    assert (u[..., 6:].diff(dim=1).abs() <= p.steer_rate_max * p.interval + 1e-12).all()
    assert (u[..., :6] <= p.torque_drive_max).all() and (u[..., :6] >= -p.torque_brake_max).all()
    assert torch.allclose(clips.state0[:, 0], clips.v0) and (clips.state0[:, 1:] == 0).all()


def test_substep_controls_reproduce_the_model_ramp(model, clips, inputs):
    r, u_sub = inputs
    assert u_sub.shape == (6, r.controls.shape[1] * model.params.substeps, 12)
    # Euler with these held inputs, step by step, is exactly the model's rollout
    s = clips.state0
    for k in range(u_sub.shape[1]):
        s = model.step(s, u_sub[:, k])[0]
    assert torch.allclose(s, r.states[:, -1], atol=1e-9, rtol=0)


def test_rk4_reference_converges_at_fourth_order(model, clips, inputs):
    _, u_sub = inputs
    u_sub = u_sub[:, :50]  # 0.5 s
    fine = _rk4(model, clips, u_sub, 16)
    err = [float((_rk4(model, clips, u_sub, r) - fine)[..., :3].abs().max()) for r in (1, 2, 4)]
    assert err[0] > err[1] > err[2]
    assert err[0] / err[1] > 8 and err[1] / err[2] > 8  # ideal 16 per halving
    assert err[2] < 1e-7


def test_euler_is_close_to_rk4_and_first_order(model, clips, inputs):
    r, u_sub = inputs
    ref = _rk4(model, clips, u_sub, 10)
    e = errors(Trajectory(r.states, r.ltr, r.fz), Trajectory(ref, r.ltr, r.fz))["MAE"]
    assert e["px"] < 0.05 and e["py"] < 0.05 and e["psi"] < 0.2 and e["vx"] < 0.01 and e["wz"] < 0.5
    # halving the Euler step (same continuous input) halves the error: forward Euler is first order
    err = []
    for n in (1, 2):
        s = clips.state0
        for k in range(u_sub.shape[1]):
            for _ in range(n):
                s = model.step(s, u_sub[:, k], dt=model.params.dt / n)[0]
        err.append(float((s - ref[:, -1])[..., 3:5].abs().max()))
    assert 1.6 < err[0] / err[1] < 2.4


def test_hifi_with_every_effect_off_is_the_base_model(model):
    g = torch.Generator().manual_seed(0)
    b = 64
    s = torch.zeros(b, 6, dtype=F64)
    s[:, 0] = torch.rand(b, generator=g, dtype=F64) * 25
    s[:, 1] = torch.randn(b, generator=g, dtype=F64) * 0.5
    s[:, 2] = torch.randn(b, generator=g, dtype=F64) * 0.3
    s[:, 5] = torch.randn(b, generator=g, dtype=F64)
    u = torch.cat((torch.randn(b, 6, generator=g, dtype=F64) * 1500, torch.randn(b, 6, generator=g, dtype=F64) * 0.3), -1)
    hm = HiFiDETModel(model.params, HiFiParams.base())
    dx, aux = hm.derivative(hm.initial_state(s, u), u)
    ds, a0 = model.derivative(s, u)
    assert torch.allclose(dx[:, :6], ds, atol=1e-12, rtol=1e-12)
    assert torch.allclose(aux["ltr"], a0["ltr"], atol=1e-14) and torch.allclose(aux["fz"], a0["fz"], atol=1e-9)
    assert (dx[:, 6:] == 0).all()
    # the lagged-slip path reads the same kinematic slip angle as the base model
    from nutruck.vehicle.hifi import _kinematic_slip

    d = u[:, 6:]
    alpha, _ = _kinematic_slip(s[:, :1], s[:, 1:2], s[:, 2:3], torch.cos(d), torch.sin(d), model.consts(s))
    assert torch.allclose(alpha, a0["alpha"], atol=1e-15)
    relax = HiFiDETModel(model.params, HiFiParams.base().replace(relaxation_length=0.7))
    dx, aux = relax.derivative(relax.initial_state(s, u), u)
    assert torch.allclose(dx[:, :6], ds, atol=1e-9, rtol=1e-9) and dx[:, 6:12].abs().max() < 1e-12


def _hifi_run(model, clips, u_sub, hp, refine=5):
    hm = HiFiDETModel(model.params, hp)
    xs, aux = rk4_rollout(hm.derivative, hm.initial_state(clips.state0, u_sub[:, 0]), u_sub, float(model.params.dt), refine)
    return xs[..., :6], aux


def test_hifi_tends_to_the_base_model_as_its_effects_vanish(model, clips, inputs):
    _, u_sub = inputs
    u_sub = u_sub[:, :40]
    ref = _rk4(model, clips, u_sub, 5)
    _, ref_aux = rk4_rollout(model.derivative, clips.state0, u_sub, float(model.params.dt), 1)
    off = HiFiParams.base()
    xs, _ = _hifi_run(model, clips, u_sub, off)
    assert torch.allclose(xs, ref, atol=1e-9, rtol=0)
    # relaxation length -> 0: the lag error shrinks with sigma
    dev = [float((_hifi_run(model, clips, u_sub, off.replace(relaxation_length=sig))[0] - ref)[..., 2].abs().max())
           for sig in (0.4, 0.1, 0.025)]
    assert dev[0] > dev[1] > dev[2] and dev[2] < 0.25 * dev[0]
    # load sensitivity -> 0
    dev = [float((_hifi_run(model, clips, u_sub, off.replace(load_sensitivity=lam))[0] - ref)[..., 2].abs().max())
           for lam in (1.0, 0.1)]
    assert dev[1] < 0.2 * dev[0]
    # a stiff, well-damped roll without the gravity term transfers load like the base model
    stiff = off.replace(roll=True, roll_frequency=8.0, roll_damping_ratio=1.0, roll_gravity=0.0)
    _, aux = _hifi_run(model, clips, u_sub, stiff)
    assert float((aux["ltr"] - ref_aux["ltr"])[:, 25:].abs().max()) < 0.02


def test_hifi_physics(model):
    p = model.params
    hp = HiFiParams()
    # steady roll: the load transfer is the base model's times k / (k - m g h)
    s = torch.tensor([[15.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    u = torch.zeros(1, 12, dtype=F64)
    hm = HiFiDETModel(p, hp.only("roll"))
    x = hm.initial_state(s, u)
    x[:, 12] = hp.roll_gradient(p) * 2.0  # the steady roll angle at a_y = 2 m/s^2 ...
    m_roll = hp.roll_stiffness(p) * x[0, 12]
    assert math.isclose(float(m_roll), p.mass * p.cog_height * 2.0 * hp.roll_stiffness(p) /
                        (hp.roll_stiffness(p) - p.mass * p.gravity * p.cog_height), rel_tol=1e-12)
    _, aux = hm.derivative(x, u)
    expected = 2 * float(m_roll) / (p.track_width * p.mass * p.gravity)
    # (the loads also carry the small longitudinal transfer of the rolling resistance; LTR sees only left-right)
    assert math.isclose(float(aux["ltr"]), expected, rel_tol=1e-6)
    # roll frequency as documented
    net = hp.roll_stiffness(p) - p.mass * p.gravity * p.cog_height
    assert math.isclose(math.sqrt(net / hp.roll_inertia(p)) / (2 * math.pi), hp.roll_frequency, rel_tol=1e-12)
    # combined slip: a drive force of 60 % of the peak derates the cornering force to 80 %
    s = torch.tensor([[15.0, 0.3, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    t = 0.6 * p.pacejka_D * p.wheel_radius
    u = torch.tensor([[t] * 6 + [0.0] * 6], dtype=F64)
    plain = HiFiDETModel(p, HiFiParams.base())
    comb = HiFiDETModel(p, hp.only("combined"))
    fa0 = plain.derivative(plain.initial_state(s, u), u)[1]["f_alpha"] - p.pacejka_Sv
    fa1 = comb.derivative(comb.initial_state(s, u), u)[1]["f_alpha"] - p.pacejka_Sv
    assert torch.allclose(fa1, 0.8 * fa0, rtol=1e-9)
    # load sensitivity: the static load gives D and B; above it the peak grows degressively and the
    # cornering stiffness B C D saturates as sin(2 atan(Fz / (p_K Fz0)))
    load = HiFiDETModel(p, hp.only("load"))
    k = load.consts(s)
    peak, b = load._peak(torch.stack((k.fs, 1.5 * k.fs, torch.zeros_like(k.fs))), k)
    assert torch.allclose(peak[0], torch.full_like(k.fs, p.pacejka_D)) and torch.allclose(b[0], torch.full_like(k.fs, p.pacejka_B))
    assert torch.allclose(peak[1], torch.full_like(k.fs, p.pacejka_D * 1.5 * (1 + hp.load_degression * 0.5)))
    pk = hp.stiffness_load_shape
    k_rel = math.sin(2 * math.atan(1.5 / pk)) / math.sin(2 * math.atan(1 / pk))
    assert 1.0 < k_rel < 1.5
    assert torch.allclose(b[1] * peak[1], torch.full_like(k.fs, p.pacejka_B * p.pacejka_D * k_rel))
    assert (peak[2] == 0).all()


def test_hifi_fixed_point_converges_on_clip_states(model, clips, inputs):
    r, u_sub = inputs
    hm = HiFiDETModel(model.params, HiFiParams(roll=False))  # the algebraic lateral loop: 6 passes
    x = hm.initial_state(r.states[:, :-1].reshape(-1, 6), u_sub.reshape(-1, 12))
    _, aux = hm.derivative(x, u_sub.reshape(-1, 12))
    assert float(aux["fp_residual"].max()) < 10.0  # N, against wheel loads of ~17 kN (gain ~0.2 per pass)
    assert torch.isfinite(aux["ltr"]).all()


def test_run_fidelity_writes_the_table_and_figure(tmp_path):
    res = run_fidelity(num_clips=3, duration_s=0.5, ablation=False, refine=2)
    assert set(res.table) == {"rk4-1kHz", "hifi"} and not any(tmp_path.iterdir())  # measuring writes nothing
    files = write_fidelity(res, tmp_path)
    assert files == {"md": tmp_path / "fidelity.md", "csv": tmp_path / "fidelity.csv", "png": tmp_path / "s_curve.png"}
    for f in files.values():
        assert f.is_file()
    with open(tmp_path / "fidelity.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert [(r[0], r[1]) for r in rows[1:]] == [("rk4-1kHz", "MAE"), ("rk4-1kHz", "RMSE"), ("hifi", "MAE"), ("hifi", "RMSE")]
    vals = np.array([[float(v) for v in r[2:]] for r in rows[1:]])
    assert np.isfinite(vals).all() and (vals >= 0).all()
    assert (vals[1] >= vals[0] - 1e-12).all()  # RMSE >= MAE
    measured = [[res.table[ref][m][q] for q in QUANTITIES] for ref in ("rk4-1kHz", "hifi") for m in ("MAE", "RMSE")]
    np.testing.assert_allclose(vals, measured, rtol=1e-5)  # the measured numbers, to the CSV's 6 digits
    md = (tmp_path / "fidelity.md").read_text()
    assert "| State | p_x | p_y | psi_z | v_x | v_y | omega_z | LTR |" in md and "| RMSE |" in md
    assert (tmp_path / "s_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_fidelity_command(tmp_path):
    from typer.testing import CliRunner

    from nutruck.cli import app

    res = CliRunner().invoke(app, ["fidelity", "--out", str(tmp_path), "--clips", "1", "--duration", "0.2",
                                   "--no-ablation"])
    assert res.exit_code == 0, res.output
    assert "against rk4-1kHz" in res.output and (tmp_path / "fidelity.csv").is_file()
    bad = CliRunner().invoke(app, ["fidelity", "--out", str(tmp_path), "--duration", "0.25"])
    assert bad.exit_code == 1 and "multiple of the control interval" in bad.output
