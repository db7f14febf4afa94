"""Training curves (the paper's scaling figure): EPAR, NRS and CLS-Safe against training steps, one line per run.

Reads each run folder's ``evals.csv`` as the PPO trainer writes it (columns ``global_step``, ``wall_s`` and the
evaluation's keys, e.g. ``epar``, ``nrs``, ``cls_safe``, ``score``); it never imports the trainer.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

CURVE_METRICS = (("epar", "EPAR"), ("nrs", "NRS"), ("cls_safe", "CLS-Safe"))
"""The ``evals.csv`` columns plotted (in this order, those that exist in at least one run) and their titles."""


def read_evals(run_dir: str | Path) -> dict[str, list[float]]:
    """One run's ``evals.csv`` as columns of floats (empty cells as NaN), sorted by ``global_step``."""
    with open(Path(run_dir) / "evals.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    rows.sort(key=lambda r: float(r["global_step"]))

    def num(v: str | None) -> float:
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    return {k: [num(r.get(k)) for r in rows] for k in (rows[0].keys() if rows else ())}


def plot_training_curves(run_dirs: list[str | Path], out_png: str | Path) -> Path:
    """Plot :data:`CURVE_METRICS` against environment steps for every run, one panel per metric and one line per
    run labelled by its folder name; returns the PNG's path.

    Args:
        run_dirs: training output folders, each with an ``evals.csv``.
        out_png: the file to write (its folder is created).
    Raises:
        ValueError: if no run has any of the metrics.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(Path(d).resolve().name, read_evals(d)) for d in run_dirs]
    metrics = [(k, title) for k, title in CURVE_METRICS if any(k in cols for _, cols in runs)]
    if not metrics:
        raise ValueError(f"none of {[k for k, _ in CURVE_METRICS]} in the evals.csv of {[str(d) for d in run_dirs]}")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for ax, (key, title) in zip(axes[0], metrics):
        for name, cols in runs:
            if key in cols:
                ax.plot(cols["global_step"], cols[key], marker="o", markersize=3, label=name)
        ax.set_title(title)
        ax.set_xlabel("training steps")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png
