"""Static pictures of scenarios: the map, the tracks over time, the ego path and its route."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from ..scenario.schema import DT, MapData, ObjectType, Scenario  # noqa: E402

TYPE_COLORS = {
    ObjectType.VEHICLE: "#1f77b4",
    ObjectType.PEDESTRIAN: "#d62728",
    ObjectType.BICYCLE: "#9467bd",
}
STATIC_COLOR = "#7f7f7f"
EGO_COLOR = "#ff7f0e"
ROUTE_COLOR = "#2ca02c"


def draw_map(ax, map_data: MapData, bounds: tuple[float, float, float, float] | None = None, origin=(0.0, 0.0), route_lane_ids=()) -> None:
    """Drivable area, lane polygons, lane centrelines (connectors dashed), crosswalks, stop lines and the route.

    ``origin`` is subtracted from every coordinate (to draw in a batch's local frame).  ``bounds`` limits the
    drawn elements to a window ``(xmin, ymin, xmax, ymax)`` in the drawn frame.
    """
    o = np.asarray(origin, dtype=np.float64)

    def keep(poly: np.ndarray) -> bool:
        if bounds is None:
            return True
        xmin, ymin, xmax, ymax = bounds
        p = poly - o
        return not (p[:, 0].max() < xmin or p[:, 0].min() > xmax or p[:, 1].max() < ymin or p[:, 1].min() > ymax)

    areas = [a.polygon - o for a in map_data.drivable_areas if len(a.polygon) >= 3 and keep(a.polygon)]
    ax.add_collection(PolyCollection(areas, facecolors="#e8e8e8", edgecolors="none", zorder=0))
    lanes = [l for l in map_data.lanes.values() if keep(l.polygon)]
    lane_rings = [l.polygon - o for l in lanes if len(l.polygon) >= 3]
    ax.add_collection(PolyCollection(lane_rings, facecolors="#d4d9e0", edgecolors="#b0b6bf", linewidths=0.3, zorder=1))
    cross = [a.polygon - o for a in map_data.crosswalks if len(a.polygon) >= 3 and keep(a.polygon)]
    ax.add_collection(PolyCollection(cross, facecolors="none", edgecolors="#444444", hatch="////", linewidths=0.5, zorder=2))
    ax.add_collection(LineCollection([l.centerline - o for l in lanes if not l.is_connector], colors="#8a93a0", linewidths=0.5, zorder=2))
    ax.add_collection(LineCollection([l.centerline - o for l in lanes if l.is_connector], colors="#8a93a0", linewidths=0.4, linestyles="dashed", zorder=2))
    stops = [s.polygon - o for s in map_data.stop_lines if len(s.polygon) >= 2 and keep(s.polygon)]
    ax.add_collection(PolyCollection(stops, facecolors="#c0392b", edgecolors="#c0392b", alpha=0.6, zorder=2))
    route = [map_data.lanes[i].centerline - o for i in route_lane_ids if i in map_data.lanes]
    ax.add_collection(LineCollection(route, colors=ROUTE_COLOR, linewidths=3.0, alpha=0.45, zorder=3))


def _box(x, y, h, length, width) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2], [length / 2, -width / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def render_scenario(s: Scenario, out: Path, dpi: int = 150) -> None:
    """One PNG: map, every track's path over time (faded) and its box at the first simulated step,
    the expert ego path coloured by time, its route lanes, and the goal."""
    fig, ax = plt.subplots(figsize=(10, 10))
    t0 = s.sim_start_index
    t1 = s.sim_start_index + s.sim_num_steps
    e = s.ego
    ev = e.valid.copy()
    ex, ey = e.x[ev], e.y[ev]
    tr = s.tracks
    pts = [np.stack([ex, ey], 1)]
    for i in range(tr.num_tracks):
        if tr.valid[i].any():
            pts.append(np.stack([tr.x[i, tr.valid[i]], tr.y[i, tr.valid[i]]], 1))
    allp = np.concatenate(pts)
    # frame on the ego path plus a margin, clipped to where the traffic is
    cx, cy = np.median(allp, axis=0)
    span = max(np.ptp(ex) if len(ex) else 0, np.ptp(ey) if len(ey) else 0, 60.0) / 2 + 25.0
    centre = np.array([(ex.min() + ex.max()) / 2, (ey.min() + ey.max()) / 2]) if len(ex) else np.array([cx, cy])
    bounds = (centre[0] - span, centre[1] - span, centre[0] + span, centre[1] + span)
    draw_map(ax, s.map, bounds=bounds, route_lane_ids=s.route.lane_ids)

    for i in range(tr.num_tracks):
        v = tr.valid[i]
        if not v.any():
            continue
        typ = ObjectType(int(tr.types[i]))
        color = TYPE_COLORS.get(typ, STATIC_COLOR)
        ax.plot(tr.x[i, v], tr.y[i, v], color=color, linewidth=0.8, alpha=0.5, zorder=4)
        k = t0 if v[t0] else int(np.flatnonzero(v)[0])
        ax.fill(*_box(tr.x[i, k], tr.y[i, k], tr.heading[i, k], tr.length[i, k], tr.width[i, k]).T, color=color, alpha=0.8, zorder=5)

    sl = slice(t0, t1 + 1)
    ok = e.valid[sl]
    sc = ax.scatter(e.x[sl][ok], e.y[sl][ok], c=np.arange(t0, t1 + 1)[ok] * DT, cmap="plasma", s=6, zorder=6)
    ax.fill(*_box(e.x[t0], e.y[t0], e.heading[t0], e.length, e.width).T, color=EGO_COLOR, zorder=7, label="ego (recorded) at window start")
    if s.goal is not None:
        ax.plot(s.goal[0], s.goal[1], marker="*", markersize=16, color="gold", markeredgecolor="k", zorder=8, label="goal")
    ax.plot([], [], color=ROUTE_COLOR, linewidth=3, alpha=0.45, label="route lanes")
    for typ, color in TYPE_COLORS.items():
        ax.plot([], [], color=color, linewidth=4, label=typ.name.lower())
    ax.plot([], [], color=STATIC_COLOR, linewidth=4, label="static object")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="ego time (s)")
    ax.set_xlim(bounds[0], bounds[2])
    ax.set_ylim(bounds[1], bounds[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{s.id}\n{s.metadata.source}, {s.duration_s:.1f} s log, window {t0 * DT:.1f}-{t1 * DT:.1f} s, {tr.num_tracks} tracks")
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
