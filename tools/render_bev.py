"""Write a picture of CaRL's 9-channel raster (``nutruck.features.raster``) of one shipped scene: the nine channels side
by side as grey levels (0 black, 255 white), each titled, and a colour composite of them.

    .venv/bin/python tools/render_bev.py --out bev.png [--scenario scenarionet:scene-0061] [--step 40]

The ego is the truck tracking the expert with pure pursuit (non-reactive), ``--step`` planner steps into the window.
docs/raster_channels.png is this script's output with the defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from nutruck.control import build_controller  # noqa: E402
from nutruck.features.raster import CHANNELS, BEVRenderer  # noqa: E402
from nutruck.planning import PLANNERS  # noqa: E402
from nutruck.scenario.batch import collate  # noqa: E402
from nutruck.scenario.io import load_scenarios  # noqa: E402
from nutruck.sim.engine import Simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPOSITE = {  # channel: RGB colour it is painted with, later ones over earlier ones
    "drivable_area": (0.25, 0.25, 0.25), "route": (0.2, 0.35, 0.55), "lane_boundaries": (0.9, 0.9, 0.9),
    "speed_limit": (0.55, 0.45, 0.2), "traffic_lights": (1.0, 0.2, 0.2), "vehicles": (0.2, 0.8, 0.3),
    "pedestrians_static": (1.0, 0.6, 0.0), "ego": (1.0, 1.0, 0.2),
}


def composite(raster: np.ndarray) -> np.ndarray:
    """``(9, S, S)`` uint8 -> ``(S, S, 3)`` float RGB: each channel's colour, scaled by its value, over the earlier ones."""
    img = np.zeros(raster.shape[1:] + (3,))
    for name, colour in COMPOSITE.items():
        ch = raster[CHANNELS.index(name)].astype(float) / 255.0
        on = ch > 0
        img[on] = np.asarray(colour) * (0.4 + 0.6 * ch[on, None])
    return img


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenario", default="scenarionet:scene-0061")
    ap.add_argument("--step", type=int, default=40)
    ap.add_argument("--dpi", type=int, default=60)
    args = ap.parse_args()

    sc = [s for s in load_scenarios([ROOT / "data"]) if s.id == args.scenario]
    if not sc:
        raise SystemExit(f"no shipped scenario {args.scenario!r} (nutruck scenarios list)")
    batch = collate(sc)
    sim = Simulation(batch, PLANNERS["expert"](), build_controller("pure-pursuit"), challenge="nonreactive")
    for _ in range(args.step):
        sim.step()
    r = BEVRenderer()
    raster = r.render(sim.observe(), r.prepare(batch))[0].numpy()

    fig, axes = plt.subplots(2, 5, figsize=(15, 6.6))
    panels = [(f"{i + 1} {name}", raster[i]) for i, name in enumerate(CHANNELS)] + [("composite", composite(raster))]
    for ax, (title, img) in zip(axes.flat, panels):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{args.scenario}, step {args.step}: the ego looks up, 78 m ahead, 50 m behind, 64 m to either side", fontsize=11)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    with torch.inference_mode():
        main()
