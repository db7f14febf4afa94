"""The fidelity experiment's report (:mod:`nutruck.vehicle.fidelity` measures it): ``fidelity.md`` (the
paper's table layout, one table per reference), ``fidelity.csv`` (one row per reference and metric) and
``s_curve.png`` (the S-shaped manoeuvre over time)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ..vehicle.fidelity import INITIAL_SPEEDS, QUANTITIES, FidelityResult, SCurveCase
from ..vehicle.params import DETParams

UNITS = {"px": "m", "py": "m", "psi": "deg", "vx": "m/s", "vy": "m/s", "wz": "deg/s", "ltr": ""}
CSV_COLUMNS = ("reference", "metric", "px_m", "py_m", "psi_deg", "vx_mps", "vy_mps", "wz_degps", "ltr")
PAPER_TRUCKSIM = {"MAE": (0.25, 0.26, 0.83, 0.04, 0.02, 0.16, 0.005),
                  "RMSE": (0.41, 0.37, 1.16, 0.05, 0.06, 0.22, 0.017)}
"""The paper's table (nuTruck against TruckSim), for comparison only."""
REFERENCE_LABELS = {
    "rk4-1kHz": "same equations, RK4 at 1 kHz (integration error of Euler at 100 Hz)",
    "hifi": "higher-fidelity variant, all effects (relaxation, load sensitivity, combined slip, roll), RK4 at 1 kHz",
    "hifi-relaxation": "higher-fidelity variant, tyre relaxation length only",
    "hifi-load": "higher-fidelity variant, load-dependent peak force only",
    "hifi-combined": "higher-fidelity variant, combined slip (friction ellipse) only",
    "hifi-roll": "higher-fidelity variant, roll dynamics only",
}


def write_fidelity(result: FidelityResult, out_dir: Path) -> dict[str, Path]:
    """Write ``fidelity.csv``, ``s_curve.png`` and ``fidelity.md`` into ``out_dir``; the paths by kind
    (``csv``, ``png``, ``md``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"md": out_dir / "fidelity.md", "csv": out_dir / "fidelity.csv", "png": out_dir / "s_curve.png"}
    write_csv(result, files["csv"])
    plot_s_curve(result.params, result.s_curve, files["png"])
    write_markdown(result, files["md"])
    return files


def write_csv(result: FidelityResult, path: Path) -> None:
    """One row per reference and metric; columns :data:`CSV_COLUMNS` (units in the names)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for ref, metrics in result.table.items():
            for metric in ("MAE", "RMSE"):
                w.writerow([ref, metric] + [f"{metrics[metric][q]:.6g}" for q in QUANTITIES])


def _fmt(q: str, v: float) -> str:
    digits = 3 if q == "ltr" else 2
    if 0 < abs(v) < 10 ** -digits:
        return f"{v:.1e}" + (f" {UNITS[q]}" if UNITS[q] else "")
    return f"{v:.{digits}f}" + (f" {UNITS[q]}" if UNITS[q] else "")


def markdown_table(metrics: dict[str, dict[str, float]]) -> str:
    """The paper's layout: one row per metric, one column per state and LTR."""
    lines = ["| State | p_x | p_y | psi_z | v_x | v_y | omega_z | LTR |", "|---|---|---|---|---|---|---|---|"]
    for metric in ("MAE", "RMSE"):
        lines.append(f"| {metric} | " + " | ".join(_fmt(q, metrics[metric][q]) for q in QUANTITIES) + " |")
    return "\n".join(lines)


def write_markdown(result: FidelityResult, path: Path) -> None:
    """The report: the clips, one table per reference, the MAE by peak LTR, the paper's table, the S-shaped
    case and the hi-fi parameters."""
    s, params, h = result.clip_stats, result.params, result.hifi
    paper = {m: dict(zip(QUANTITIES, v)) for m, v in PAPER_TRUCKSIM.items()}
    parts = [
        "# DET model fidelity: 15-second prediction accuracy",
        "",
        f"{result.num_clips} clips of {result.duration_s:g} s (sum-of-sines torque and steering, seed-deterministic; "
        f"initial speeds {', '.join(f'{v:g}' for v in INITIAL_SPEEDS)} m/s).  Model under test: nuTruck DET, forward "
        "Euler at 100 Hz, 10 Hz commands ramped linearly.  Errors pooled over all clips and all 100 Hz samples.",
        "",
        f"Clips: peak LTR {s['ltr_peak_min']:.3f} to {s['ltr_peak_max']:.3f} (median {s['ltr_peak_median']:.3f}), "
        f"vx {s['vx_min']:.1f} to {s['vx_max']:.1f} m/s, peak steering {s['steer_max_min_rad']:.3f} to "
        f"{s['steer_max_max_rad']:.3f} rad, rollover events (LTR > {params.ltr_max:g}): {s['rollovers']}.",
        "",
    ]
    for ref, metrics in result.table.items():
        parts += [f"## Against `{ref}`: {REFERENCE_LABELS.get(ref, ref)}", "", markdown_table(metrics), ""]
    if result.by_peak_ltr:
        parts += ["## MAE by the clips' peak LTR", "",
                  "| Reference | peak LTR | clips | " + " | ".join(f"{q} ({UNITS[q]})" if UNITS[q] else q for q in QUANTITIES) + " |",
                  "|---|---|---|" + "---|" * len(QUANTITIES)]
        for ref, classes in result.by_peak_ltr.items():
            for label, (n, metrics) in classes.items():
                parts.append(f"| `{ref}` | {label} | {n} | " + " | ".join(_fmt(q, metrics["MAE"][q]).split(" ")[0]
                                                                     for q in QUANTITIES) + " |")
        parts.append("")
    parts += ["## For comparison: the paper (nuTruck against TruckSim 2019.0)", "", markdown_table(paper), "",
              "## S-shaped case (`s_curve.png`)", ""]
    for ref, metrics in result.s_curve.errors.items():
        parts += [f"Against `{ref}`:", "", markdown_table(metrics), ""]
    parts += ["## Hi-fi parameters", "",
              f"relaxation length {h.relaxation_length:g} m (speed floor {h.relaxation_speed_floor:g} m/s); load sensitivity "
              f"{h.load_sensitivity:g}, degression p_D2 {h.load_degression:g}, nominal loads = static wheel loads "
              f"{', '.join(f'{v:.0f}' for v in params.static_wheel_loads)} N; combined slip {h.combined_slip} "
              f"(mu_x/mu_y {h.friction_x_scale:g}); roll {h.roll}: {h.roll_frequency:g} Hz, zeta {h.roll_damping_ratio:g}, "
              f"I_x {h.roll_inertia(params):.0f} kg m^2, k_phi {h.roll_stiffness(params):.3e} N m/rad, c_phi "
              f"{h.roll_damping(params):.3e} N m s/rad, roll gradient {math.degrees(h.roll_gradient(params)) * params.gravity:.2f} deg/g, "
              f"gravity term {h.roll_gravity:g}.  Largest load change in the last fixed-point pass (N): "
              + ", ".join(f"{ref} {v:.2g}" for ref, v in result.fixed_point_residual.items()) + ".",
              "", f"Run time: {result.seconds:.0f} s.", ""]
    path.write_text("\n".join(parts))


def plot_s_curve(params: DETParams, case: SCurveCase, path: Path) -> None:
    """States, steering and LTR of the S-shaped case over time, model against both references."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    euler, rk4, hifi = case.euler, case.rk4, case.hifi
    dt = float(params.dt)
    k = euler.ltr.shape[1]
    t = np.arange(k + 1) * dt
    deg = 180.0 / math.pi
    series = [("nuTruck (Euler 100 Hz)", euler, dict(color="tab:blue", lw=2.0)),
              ("same model, RK4 1 kHz", rk4, dict(color="black", lw=1.0, ls="--")),
              ("hi-fi variant, RK4 1 kHz", hifi, dict(color="tab:red", lw=1.3, ls="-."))]
    fig, axes = plt.subplots(4, 2, figsize=(12, 12), constrained_layout=True)
    ax = axes[0, 0]
    for name, tr, st in series:
        xy = tr.states[0, :, 3:5].cpu().numpy()
        ax.plot(xy[:, 0], xy[:, 1], label=name, **st)
    ax.set_xlabel("p_x (m)")
    ax.set_ylabel("p_y (m)")
    ax.set_title("CoG path")
    ax.legend(loc="best", fontsize=9)
    ax = axes[0, 1]
    u = case.u_sub[0].cpu().numpy()
    for i, (lab, c) in enumerate((("front", "tab:green"), ("middle", "tab:orange"), ("rear", "tab:purple"))):
        ax.plot(t[:-1], u[:, 6 + 2 * i] * deg, color=c, label=f"{lab} axle")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("steering angle (deg)")
    ax.set_title("input: wheel steering angles")
    ax.legend(loc="best", fontsize=9)
    panels = [(axes[1, 0], 0, 1.0, "v_x (m/s)"), (axes[1, 1], 1, 1.0, "v_y (m/s)"),
              (axes[2, 0], 5, deg, "psi_z (deg)"), (axes[2, 1], 2, deg, "omega_z (deg/s)")]
    for ax, i, scale, label in panels:
        for name, tr, st in series:
            ax.plot(t, tr.states[0, :, i].cpu().numpy() * scale, label=name, **st)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax = axes[3, 0]
    for name, tr, st in series:
        ax.plot(t[:-1], tr.ltr[0].cpu().numpy(), label=name, **st)
    ax.axhline(params.ltr_max, color="gray", lw=1, ls=":", label=f"s_max = {params.ltr_max:g}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("LTR (-)")
    ax.set_title("load transfer ratio")
    ax.legend(loc="best", fontsize=9)
    ax = axes[3, 1]
    for name, tr, st in series[::2]:
        fz = tr.fz[0].cpu().numpy() / 1000.0
        ax.plot(t[:-1], fz[:, 0::2].sum(1), label=f"left, {name}", **st)
        ax.plot(t[:-1], fz[:, 1::2].sum(1), label=f"right, {name}", **{**st, "alpha": 0.6})
    ax.set_xlabel("t (s)")
    ax.set_ylabel("side load (kN)")
    ax.set_title("vertical load, left and right wheels")
    ax.legend(loc="best", fontsize=8)
    for a in axes.flat:
        a.grid(alpha=0.3)
    fig.suptitle("S-shaped steering manoeuvre: nuTruck DET model against its references")
    fig.savefig(path, dpi=110)
    plt.close(fig)
