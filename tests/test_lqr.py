"""nuPlan's LQR tracker for the car (nutruck.control.lqr): the devkit's least-squares fits written out
directly, profiles of known paths, closed-loop tracking."""

from __future__ import annotations

import math

import numpy as np
import torch
from engine_scenarios import straight_scenario, turn_scenario

from nutruck.control import LQRController, LQRParams, controller_params
from nutruck.control.lqr import fit_profiles, velocity_system
from nutruck.metrics.tracking import tracking_errors
from nutruck.planning import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.sim.engine import simulate

F64 = torch.float64
P = controller_params("lqr", LQRParams)


def devkit_style_fits(poses: np.ndarray, dt: float = 0.1):
    """The two fits as the devkit builds them (explicit matrices, pinv), for one trajectory (M + 1, 3)."""
    d = np.diff(poses, axis=0)
    dxy, dpsi = d[:, :2], (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    M = len(dxy)
    A = np.zeros((2 * M, M))
    for k, h in enumerate(poses[:-1, 2]):
        A[2 * k : 2 * k + 2, 0] = [np.cos(h) * dt, np.sin(h) * dt]
        if k > 0:
            A[2 * k : 2 * k + 2, 1 : 1 + k] = np.array([[np.cos(h) * dt**2], [np.sin(h) * dt**2]])
    band = -np.eye(M - 1)[:-1]
    for i in range(len(band)):
        band[i, i + 1] = 1.0
    R = np.block([np.zeros((len(band), 1)), band])
    x = np.linalg.pinv(A.T @ A + P.jerk_penalty * R.T @ R) @ A.T @ dxy.flatten()
    v = x[0] + np.insert(np.cumsum(x[1:] * dt), 0, 0.0)
    A2 = np.tri(M)
    A2[:, 0] = v * dt
    for i in range(1, M):
        A2[i, 1:] *= v[i] * dt**2
    Q = P.curvature_rate_penalty * np.eye(M)
    Q[0, 0] = P.initial_curvature_penalty
    x2 = np.linalg.pinv(A2.T @ A2 + Q) @ A2.T @ dpsi
    kappa = x2[0] + np.insert(np.cumsum(x2[1:] * dt), 0, 0.0)
    return v, kappa


def test_fits_equal_the_devkits_explicit_least_squares():
    g = np.random.default_rng(0)
    for _ in range(3):
        t = np.arange(81) * 0.1
        v = 8 + 2 * np.sin(0.3 * t) + 0.05 * g.standard_normal(81)
        h = 0.4 + 0.2 * np.sin(0.2 * t) + 0.002 * g.standard_normal(81)
        xy = np.cumsum(np.stack([v * np.cos(h), v * np.sin(h)], 1) * 0.1, 0)
        poses = np.concatenate([xy, h[:, None]], 1)
        v_ref, k_ref = devkit_style_fits(poses)
        v_got, k_got = fit_profiles(torch.tensor(poses[None], dtype=F64), P)
        np.testing.assert_allclose(v_got[0].numpy(), v_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(k_got[0].numpy(), k_ref, rtol=0, atol=1e-9)


def test_the_speed_fits_normal_matrix_in_closed_form():
    M, dt = 12, 0.1
    A = np.zeros((2 * M, M))
    h = np.linspace(-2, 2, M)
    for k in range(M):
        A[2 * k : 2 * k + 2, 0] = [np.cos(h[k]) * dt, np.sin(h[k]) * dt]
        A[2 * k : 2 * k + 2, 1 : 1 + k] = np.array([[np.cos(h[k]) * dt**2], [np.sin(h[k]) * dt**2]])
    band = -np.eye(M - 1)[:-1]
    for i in range(len(band)):
        band[i, i + 1] = 1.0
    R = np.block([np.zeros((len(band), 1)), band])
    want = np.linalg.inv(A.T @ A + 1e-4 * R.T @ R)
    np.testing.assert_allclose(velocity_system(M, dt, 1e-4, "cpu").numpy(), want, rtol=1e-9)


def test_profiles_of_a_circle_at_constant_speed():
    R, v = 50.0, 9.0
    t = np.arange(81) * 0.1
    th = v * t / R
    poses = torch.tensor(np.stack([R * np.sin(th), R * (1 - np.cos(th)), th], 1)[None], dtype=F64)
    vp, kp = fit_profiles(poses, P)
    chord = 2 * R * math.sin(v * 0.1 / (2 * R)) / 0.1  # the fit sees chords
    np.testing.assert_allclose(vp[0, :70].numpy(), chord, rtol=1e-4)
    np.testing.assert_allclose(kp[0, 2:70].numpy(), 1 / R * (v / chord), rtol=2e-3)


def test_lqr_tracks_the_expert_with_the_car():
    for scenario in (straight_scenario(speed=10.0), turn_scenario(speed=8.0, radius=40.0)):
        batch = collate([scenario], dtype=F64)
        h = simulate(batch, ExpertPlanner(), LQRController(), challenge="static", vehicle="car")
        e = tracking_errors(h, batch)
        assert not h.failed.any()
        assert e["lateral_max"].item() < 0.5 and e["speed_max"].item() < 0.3  # nuPlan's tracker cuts a turn by decimetres
