"""``ego_is_comfortable``: nuPlan's six strict bounds on savgol-filtered signals.

Filters are ``scipy.signal.savgol_filter`` in its default ``mode='interp'``, applied exactly: the filter is
linear, so it is the matrix obtained by filtering the identity, built once per (length, window, order,
derivative) on the host and applied to the whole batch as one matmul.  Values are rounded to 8 decimals
as the devkit does.

| check | signal | filter | bound |
|---|---|---|---|
| ego_lon_acceleration | centre longitudinal acceleration | savgol(min(8, n), 2) | -4.05 < a < 2.40 |
| ego_lat_acceleration | centre lateral acceleration | savgol(min(8, n), 2) | abs < 4.89 |
| ego_jerk | d/dt of filtered acceleration magnitude | savgol(min(15, n), 2, deriv 1) | abs < 8.37 |
| ego_lon_jerk | d/dt of filtered longitudinal acceleration | savgol(min(15, n), 2, deriv 1) | abs < 4.13 |
| ego_yaw_rate | d/dt of unwrapped heading | savgol(min(5, n), 2, deriv 1) | abs < 0.95 |
| ego_yaw_acceleration | d2/dt2 of unwrapped heading | savgol(min(5, n), 3, deriv 2) | abs < 1.93 |

Signals: the truck uses the simulated centre acceleration (``SimHistory.ego_accel``: longitudinal and the
physical lateral one) and its magnitude for the jerk.  In nuPlan mode (the car reference) the signals are
the devkit's: longitudinal = a_x + d w^2 + d dw/dt (``get_acceleration_shifted`` with d the rear-axle to
centre distance, ``a_x`` the recorded longitudinal acceleration read as the bicycle model's rear-axle
one), lateral = the recorded value at the first sample and 0 afterwards (the kinematic bicycle model
sets the rear-axle lateral acceleration to 0), jerk magnitude = ``|a_x|`` after the first sample.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from .config import MetricConfig
from .frame import MetricFrame

CHECKS = ("ego_lon_acceleration", "ego_lat_acceleration", "ego_jerk", "ego_lon_jerk", "ego_yaw_rate", "ego_yaw_acceleration")


@lru_cache(maxsize=256)
def savgol_matrix(n: int, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """``(n, n)`` matrix M with ``M @ y == scipy.signal.savgol_filter(y, window, polyorder, deriv, delta)``."""
    from scipy.signal import savgol_filter

    return savgol_filter(np.eye(n), window_length=window, polyorder=polyorder, deriv=deriv, delta=delta, axis=0)


MIN_SAMPLES = 4
"""The fewest valid samples the six filters can take (the yaw acceleration's polynomial of order 3 needs 4);
a scenario with fewer gets NaN comfort checks (the runner reports it as a failed row)."""


def savgol(y: torch.Tensor, n: torch.Tensor, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> torch.Tensor:
    """Savitzky-Golay filter (``mode='interp'``) of the first ``n[b]`` samples of each row of ``y`` ``(B, K)``;
    the window is ``min(window, n)`` as in the devkit.  Entries past ``n`` are 0, and so are rows too short
    for ``polyorder`` (which :func:`comfort` marks NaN)."""
    out = torch.zeros_like(y)
    for length in torch.unique(n).tolist():
        rows = (n == length).nonzero().flatten()
        w = min(window, length)
        if polyorder >= w:
            continue
        M = torch.as_tensor(savgol_matrix(int(length), int(w), polyorder, deriv, float(delta)), dtype=y.dtype, device=y.device)
        out[rows, :length] = y[rows, :length] @ M.T
    return out


@lru_cache(maxsize=64)
def _savgol_stack(K: int, window: int, polyorder: int, deriv: int, delta: float) -> np.ndarray:
    """``(K + 1, K, K)``: entry ``n`` is :func:`savgol_matrix` of length ``n`` in the top-left corner, zeros elsewhere
    (zeros for lengths too short for ``polyorder``)."""
    out = np.zeros((K + 1, K, K))
    for n in range(1, K + 1):
        w = min(window, n)
        if polyorder < w:
            out[n, :n, :n] = savgol_matrix(n, w, polyorder, deriv, delta)
    return out


def savgol_rows(y: torch.Tensor, n: torch.Tensor, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> torch.Tensor:
    """:func:`savgol` as one batched product, each row with the matrix of its own length (for short rows of many
    lengths at once: the training reward's recent samples).  The same filter; the sums may differ from
    :func:`savgol`'s in the last bits."""
    return torch.bmm(_row_matrices(y, n, window, polyorder, deriv, delta), y.unsqueeze(-1)).squeeze(-1)


def _row_matrices(y: torch.Tensor, n: torch.Tensor, window: int, polyorder: int, deriv: int, delta: float) -> torch.Tensor:
    """``(B, K, K)``: each row's :func:`savgol_matrix` of its length ``n`` (of :func:`savgol_rows` on ``y`` ``(B, K)``)."""
    K = y.shape[-1]
    M = torch.as_tensor(_savgol_stack(K, window, polyorder, deriv, float(delta)), dtype=y.dtype, device=y.device)
    return M.index_select(0, n.clamp(0, K))


def _round(x: torch.Tensor, decimals: int) -> torch.Tensor:
    return torch.round(x, decimals=decimals)


def phase_unwrap(h: torch.Tensor) -> torch.Tensor:
    """nuPlan ``phase_unwrap`` along the last dim."""
    two_pi = 2.0 * np.pi
    adj = torch.zeros_like(h)
    adj[..., 1:] = torch.cumsum(torch.round(torch.diff(h, dim=-1) / two_pi), -1)
    return h - two_pi * adj


def comfort_signals(frame: MetricFrame, nuplan_lateral: bool) -> dict[str, torch.Tensor]:
    """Raw signals ``(B, K)``: longitudinal, lateral acceleration and acceleration magnitude."""
    return _signals(frame.accel, frame.yaw_rate, frame.dt, frame.rear_to_center, nuplan_lateral)


def _signals(a: torch.Tensor, w: torch.Tensor, dt: float, rear_to_center: torch.Tensor, nuplan_lateral: bool) -> dict[str, torch.Tensor]:
    if not nuplan_lateral:
        return {"lon": a[..., 0], "lat": a[..., 1], "mag": torch.linalg.norm(a, dim=-1)}
    alpha = torch.zeros_like(w)
    alpha[:, 1:] = (w[:, 1:] - w[:, :-1]) / dt
    d = rear_to_center[:, None]
    lon = a[..., 0] + d * w**2 + d * alpha
    lat = torch.zeros_like(lon)
    lat[:, 0] = a[:, 0, 1]
    mag = a[..., 0].abs()
    mag[:, 0] = torch.linalg.norm(a[:, 0], dim=-1)
    return {"lon": lon, "lat": lat, "mag": mag}


def comfort(frame: MetricFrame, config: MetricConfig, nuplan_lateral: bool) -> dict[str, torch.Tensor]:
    """The six within-bound checks (``(B,)`` 0/1 each), their filtered series and ``ego_is_comfortable``."""
    return comfort_checks(frame.accel, frame.heading, frame.yaw_rate, frame.valid, frame.n_valid, frame.dt, frame.rear_to_center,
                          config, nuplan_lateral)


def comfort_checks(accel: torch.Tensor, heading: torch.Tensor, yaw_rate: torch.Tensor, valid: torch.Tensor, n: torch.Tensor, dt: float,
                   rear_to_center: torch.Tensor, config: MetricConfig, nuplan_lateral: bool = False,
                   per_row_filters: bool = False) -> dict[str, torch.Tensor]:
    """:func:`comfort` on explicit series: ``accel`` ``(B, K, 2)`` (vehicle frame), ``heading`` and ``yaw_rate``
    ``(B, K)``, ``valid`` ``(B, K)`` with the ``n`` ``(B,)`` valid samples first, ``dt`` s, ``rear_to_center``
    ``(B,)`` (nuPlan's lateral mode only).  The training reward (:mod:`nutruck.learning.reward`) runs it on the
    episode's recent samples, with ``per_row_filters`` (:func:`savgol_rows`: one product for rows of many lengths)."""
    filt = savgol
    if per_row_filters:  # one product per signal; the rows' matrices picked once per filter (the same values)
        picked = {}

        def filt(y, n, window, polyorder, deriv=0, delta=1.0):
            key = (window, polyorder, deriv, float(delta))
            if key not in picked:
                picked[key] = _row_matrices(y, n, *key)
            return torch.bmm(picked[key], y.unsqueeze(-1)).squeeze(-1)
    dec = config.comfort_decimals
    sig = _signals(accel, yaw_rate, dt, rear_to_center, nuplan_lateral)
    lon = _round(filt(sig["lon"], n, config.accel_window, 2), dec)
    lat = _round(filt(sig["lat"], n, config.accel_window, 2), dec)
    mag = _round(filt(sig["mag"], n, config.accel_window, 2), dec)
    jerk = _round(filt(mag, n, config.jerk_window, 2, 1, dt), dec)
    lon_jerk = _round(filt(lon, n, config.jerk_window, 2, 1, dt), dec)
    heading = phase_unwrap(heading)
    yaw_rate = _round(filt(heading, n, config.yaw_window, 2, 1, dt), dec)
    yaw_acc = _round(filt(heading, n, config.yaw_window, 3, 2, dt), dec)
    v = valid

    def within(x, lo, hi):
        return (((x > lo) & (x < hi)) | ~v).all(-1).to(x.dtype)

    out = {
        "ego_lon_acceleration": within(lon, config.min_lon_accel, config.max_lon_accel),
        "ego_lat_acceleration": within(lat, -config.max_abs_lat_accel, config.max_abs_lat_accel),
        "ego_jerk": within(jerk, -config.max_abs_jerk, config.max_abs_jerk),
        "ego_lon_jerk": within(lon_jerk, -config.max_abs_lon_jerk, config.max_abs_lon_jerk),
        "ego_yaw_rate": within(yaw_rate, -config.max_abs_yaw_rate, config.max_abs_yaw_rate),
        "ego_yaw_acceleration": within(yaw_acc, -config.max_abs_yaw_accel, config.max_abs_yaw_accel),
    }
    out["ego_is_comfortable"] = torch.stack([out[c] for c in CHECKS], -1).prod(-1)
    short = n < MIN_SAMPLES
    if bool(short.any()):
        out = {k: torch.where(short, torch.full_like(x, float("nan")), x) for k, x in out.items()}
    return out
