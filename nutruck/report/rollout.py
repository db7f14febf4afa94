"""Animations of saved closed-loop rollouts: what ``nutruck render-rollout`` draws.

A rollout is the dict that :func:`nutruck.benchmark.runner.load_rollout` returns (positions local to its
``origin``, ``n`` samples, ``n - 1`` plans, ``S`` substeps of LTR).  Each frame shows, left, the map (drawn by
:func:`nutruck.report.scene.draw_map`), the agents as boxes, the truck with its trail and its planned
trajectory, in a window that follows the truck; right, an LTR gauge with the NRS thresholds and the 100 Hz
LTR over time up to the frame's instant.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from ..metrics.config import MetricConfig  # noqa: E402
from ..scenario.schema import ObjectType, Scenario  # noqa: E402
from .scene import EGO_COLOR, STATIC_COLOR, TYPE_COLORS, _box, draw_map  # noqa: E402

S_SAFE, S_MAX = MetricConfig.s_safe, MetricConfig.s_max
"""The NRS thresholds drawn on the gauge (the metrics' defaults)."""

VIEW_HALF_WIDTH = 40.0
"""Half the side of the square view around the truck, metres."""

PLAN_COLOR = "#00acc1"


def _boxes(xy: np.ndarray, heading: np.ndarray, size: np.ndarray) -> np.ndarray:
    """``(K, 4, 2)`` corners of K boxes."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    hl, hw = size[:, 0:1] / 2, size[:, 1:2] / 2
    lx = np.concatenate([hl, -hl, -hl, hl], 1)
    ly = np.concatenate([hw, hw, -hw, -hw], 1)
    return np.stack([xy[:, 0:1] + c * lx - s * ly, xy[:, 1:2] + s * lx + c * ly], -1)


def _setup(rollout: dict, scenario: Scenario | None, title: str = ""):
    """The figure and ``update(k)`` that draws planner step ``k``."""
    ego_xy, ego_h = rollout["ego_xy"].astype(np.float64), rollout["ego_heading"].astype(np.float64)
    n = len(ego_xy)
    size = rollout["ego_size"]
    plan = rollout["plan"]
    ltr = rollout["ltr"].astype(np.float64)
    sub = int(rollout["substeps"])
    dt = float(rollout["dt"])
    t_sub = (np.arange(len(ltr)) + 1) * dt / sub
    speed = np.hypot(rollout["ego_vel"][:, 0], rollout["ego_vel"][:, 1])
    sid = str(rollout["scenario_id"])
    challenge = str(rollout["challenge"])

    fig = plt.figure(figsize=(12, 7.2))
    grid = fig.add_gridspec(3, 2, width_ratios=[1.75, 1], height_ratios=[0.55, 1.2, 1.2], wspace=0.18, hspace=0.55)
    ax = fig.add_subplot(grid[:, 0])
    ax_g = fig.add_subplot(grid[0, 1])
    ax_t = fig.add_subplot(grid[1, 1])
    ax_v = fig.add_subplot(grid[2, 1], sharex=ax_t)

    # the scene: the map once over the whole path, then a window that follows the truck
    if scenario is not None:
        lo = ego_xy.min(0) - 2 * VIEW_HALF_WIDTH
        hi = ego_xy.max(0) + 2 * VIEW_HALF_WIDTH
        draw_map(ax, scenario.map, bounds=(lo[0], lo[1], hi[0], hi[1]), origin=rollout["origin"], route_lane_ids=scenario.route.lane_ids)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, local)")
    ax.set_ylabel("y (m, local)")
    types = rollout["agent_type"]
    colors = [TYPE_COLORS.get(ObjectType(int(t)), STATIC_COLOR) if t >= 0 else STATIC_COLOR for t in types]
    agents = PolyCollection([], facecolors=[], edgecolors="k", linewidths=0.4, zorder=5)
    ax.add_collection(agents)
    (trail,) = ax.plot([], [], color=EGO_COLOR, linewidth=1.5, alpha=0.7, zorder=6)
    (planned,) = ax.plot([], [], color=PLAN_COLOR, linewidth=2.0, marker=".", markersize=3, zorder=7, label="planned trajectory")
    truck = Polygon(np.zeros((4, 2)), closed=True, facecolor=EGO_COLOR, edgecolor="k", linewidth=0.8, zorder=8, label="truck")
    ax.add_patch(truck)
    (nose,) = ax.plot([], [], color="k", linewidth=1.5, zorder=9)
    for typ, color in TYPE_COLORS.items():
        ax.fill([], [], color=color, label=typ.name.lower())
    ax.fill([], [], color=STATIC_COLOR, label="static object")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_title(f"{sid}\n{challenge} challenge, {title}", fontsize=10)
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10, bbox=dict(facecolor="white", alpha=0.85, edgecolor="none"), zorder=10)

    # the LTR gauge
    for x0, x1, c in ((0, S_SAFE, "#c8e6c9"), (S_SAFE, S_MAX, "#ffe0b2"), (S_MAX, 1.0, "#ffcdd2")):
        ax_g.add_patch(Rectangle((x0, 0), x1 - x0, 1, color=c, zorder=0))
    bar = Rectangle((0, 0.25), 0, 0.5, color="#333333", zorder=2)
    ax_g.add_patch(bar)
    peak = ax_g.axvline(0, color="#c62828", linewidth=2, zorder=3)
    ax_g.set_xlim(0, 1)
    ax_g.set_ylim(0, 1)
    ax_g.set_yticks([])
    ax_g.set_xticks([0, S_SAFE, S_MAX, 1.0])
    ax_g.set_title("|LTR| now (bar) and max so far (red)", fontsize=9)

    # LTR and speed over time
    ax_t.plot(t_sub, ltr, color="#bbbbbb", linewidth=0.8)
    (ltr_line,) = ax_t.plot([], [], color="#1565c0", linewidth=1.2)
    for v in (S_SAFE, S_MAX):
        for sgn in (1, -1):
            ax_t.axhline(sgn * v, color="#e65100" if v == S_SAFE else "#c62828", linewidth=0.8, linestyle="--")
    lim = max(1.0, float(np.abs(ltr).max()) * 1.05) if len(ltr) else 1.0
    ax_t.set_ylim(-lim, lim)
    ax_t.set_ylabel("LTR (100 Hz)")
    ax_t.grid(alpha=0.3)
    t_s = np.arange(n) * dt
    ax_v.plot(t_s, speed, color="#bbbbbb", linewidth=0.8)
    (v_line,) = ax_v.plot([], [], color="#2e7d32", linewidth=1.2)
    ax_v.set_ylabel("speed (m/s)")
    ax_v.set_xlabel("time (s)")
    ax_v.set_xlim(0, max(t_s[-1], dt))
    ax_v.set_ylim(0, max(1.0, float(speed.max()) * 1.1))
    ax_v.grid(alpha=0.3)
    cursors = [ax_t.axvline(0, color="k", linewidth=0.8), ax_v.axvline(0, color="k", linewidth=0.8)]

    def update(k: int):
        k = int(min(max(k, 0), n - 1))
        valid = rollout["agent_valid"][:, k]
        verts = _boxes(rollout["agent_xy"][valid, k].astype(np.float64), rollout["agent_heading"][valid, k].astype(np.float64), rollout["agent_size"][valid, k])
        agents.set_verts(list(verts))
        agents.set_facecolors([c for c, v in zip(colors, valid) if v])
        body = _box(ego_xy[k, 0], ego_xy[k, 1], ego_h[k], float(size[0]), float(size[1]))
        truck.set_xy(body)
        nose.set_data(body[[0, 3], 0], body[[0, 3], 1])
        trail.set_data(ego_xy[: k + 1, 0], ego_xy[: k + 1, 1])
        if len(plan):
            p = plan[min(k, len(plan) - 1)]
            nz = np.any(p != 0, axis=1)
            planned.set_data(p[nz, 0], p[nz, 1])
        cx, cy = ego_xy[k] + 0.35 * VIEW_HALF_WIDTH * np.array([np.cos(ego_h[k]), np.sin(ego_h[k])])  # more room ahead
        ax.set_xlim(cx - VIEW_HALF_WIDTH, cx + VIEW_HALF_WIDTH)
        ax.set_ylim(cy - VIEW_HALF_WIDTH, cy + VIEW_HALF_WIDTH)
        m = min(k * sub, len(ltr))
        now = float(abs(ltr[m - 1])) if m else 0.0
        worst = float(np.abs(ltr[:m]).max()) if m else 0.0
        bar.set_width(min(now, 1.0))
        peak.set_xdata([min(worst, 1.0)] * 2)
        ltr_line.set_data(t_sub[:m], ltr[:m])
        v_line.set_data(t_s[: k + 1], speed[: k + 1])
        for c in cursors:
            c.set_xdata([k * dt] * 2)
        clock.set_text(f"t = {k * dt:4.1f} s   v = {speed[k]:4.1f} m/s   |LTR| = {now:.2f} (max {worst:.2f})")
        return []

    fig.subplots_adjust(left=0.06, right=0.98, top=0.9, bottom=0.08)
    return fig, update, n


def render_rollout(rollout: dict, scenario: Scenario | None, out: Path, every: int = 2, fps: int | None = None, dpi: int = 80, title: str = "") -> None:
    """Write an animation (GIF through pillow, MP4 through ffmpeg) of every ``every``-th planner step.

    ``fps`` defaults to real time (10 / every frames per second).  ``scenario`` gives the map (None: no map).
    """
    fig, update, n = _setup(rollout, scenario, title)
    frames = list(range(0, n, max(1, every)))
    if frames[-1] != n - 1:
        frames.append(n - 1)
    fps = fps or max(1, round(1.0 / (float(rollout["dt"]) * max(1, every))))
    out = Path(out)
    writer = FFMpegWriter(fps=fps) if out.suffix == ".mp4" else PillowWriter(fps=fps)
    anim = FuncAnimation(fig, update, frames=frames, blit=False)
    try:
        anim.save(out, writer=writer, dpi=dpi)
    finally:
        plt.close(fig)


def render_rollout_frame(rollout: dict, scenario: Scenario | None, step: int, out: Path, dpi: int = 100, title: str = "") -> None:
    """One frame (planner step ``step``) as a PNG."""
    fig, update, _ = _setup(rollout, scenario, title)
    update(step)
    try:
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
