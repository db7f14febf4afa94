"""Tune the iLQR weights: the expert's plans tracked by the truck with candidate Q and R, on the shipped
scenes the feasibility filter keeps and on ego-reassigned scenarios, non-reactive.

    .venv/bin/python tools/tune_ilqr.py [--reassign 2] [--out tuning.md]
    .venv/bin/python tools/tune_ilqr.py --turns [--out turns.md]     # iLQR against iLQR-S on hand-made sharp turns

Prints (and writes) one row per candidate: the tracking errors against the recorded ego (lateral, heading,
speed; mean over all samples and max over the scenarios, tracking_errors), the share of scenarios where the
truck is comfortable wherever the expert was (per comfort check), CLS and the mean iterations.  The table in
docs/control.md ("Tuning") is this script's output; the candidates are the ones listed below.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from nutruck.benchmark.kept_list import feasible_scenarios
from nutruck.control import ILQRController, build_controller, controller_params
from nutruck.control.ilqr import ILQRParams
from nutruck.metrics import COMFORT_CHECKS, compute_metrics
from nutruck.metrics.tracking import tracking_errors
from nutruck.planning import ExpertPlanner
from nutruck.scenario.batch import collate
from nutruck.scenario.io import load_scenarios
from nutruck.sim.engine import expert_history, simulate

CANDIDATES = {
    # name: overrides of controllers.yaml's ilqr section
    "chosen": {},
    "steering +-pi/2": {"steer_limit": 1.5708},
    "Q x4": {"q": (1.0, 1.0, 1.0, 20.0, 20.0, 200.0)},
    "Q /2": {"q": (1.0, 1.0, 1.0, 2.5, 2.5, 25.0)},
    "q_v x4": {"q": (4.0, 1.0, 1.0, 5.0, 5.0, 50.0)},
    "q_v /4": {"q": (0.25, 1.0, 1.0, 5.0, 5.0, 50.0)},
    "R_T x10": {"r": (2e-6, 20.0, 20.0, 20.0)},
    "R_T /10": {"r": (2e-8, 20.0, 20.0, 20.0)},
    "R_d x10": {"r": (2e-7, 200.0, 200.0, 200.0)},
    "R_d /10": {"r": (2e-7, 2.0, 2.0, 2.0)},
}


def scenes(reassign: int) -> list:
    kept, reassigned = feasible_scenarios(load_scenarios(), reassign)
    return kept + reassigned


TURNS = ((12.0, 30.0), (13.0, 30.0), (14.0, 30.0), (12.0, 25.0), (15.0, 40.0))
"""(speed m/s, radius m) of the hand-made turns: 90 degrees left after 30 m straight (tests/engine_scenarios.py)."""


def turns(out: str | None) -> int:
    """iLQR against iLQR-S (and iLQR-S variants) on hand-made turns taken at speed, static challenge."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
    from engine_scenarios import turn_scenario

    batch = collate([turn_scenario(f"v{v:g}-r{r:g}", speed=v, radius=r) for v, r in TURNS])
    rows = {"ilqr": controller_params("ilqr", ILQRParams), "ilqr-s": controller_params("ilqr-s", ILQRParams)}
    rows["ilqr-s, s_v = s_max (paper)"] = rows["ilqr-s"].replace(ltr_threshold=None)
    rows["ilqr-s, Q_l = 30"] = rows["ilqr-s"].replace(q_ltr=30.0)
    head = "| controller | " + " | ".join(f"{v:g} m/s, R {r:g} m: max LTR / NRS / lateral max (m)" for v, r in TURNS) + " |"
    lines = ["Hand-made 90-degree left turns taken at speed, static challenge, the expert's plan.", "", head,
             "|:--|" + "--:|" * len(TURNS)]
    print("\n".join(lines), flush=True)
    for name, params in rows.items():
        h = simulate(batch, ExpertPlanner(), ILQRController(params), challenge="static")
        m, e = compute_metrics(h, batch), tracking_errors(h, batch)
        cells = [f"{m['max_ltr'][i]:.3f} / {m['nrs'][i]:.2f} / {e['lateral_max'][i]:.2f}" for i in range(len(TURNS))]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    if out:
        with open(out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reassign", type=int, default=2, help="ego-reassigned scenarios per scene (0: shipped only)")
    ap.add_argument("--turns", action="store_true", help="iLQR against iLQR-S on hand-made sharp turns instead")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.turns:
        return turns(args.out)
    sc = scenes(args.reassign)
    batch = collate(sc)
    expert = compute_metrics(expert_history(batch, vehicle="det"), batch)
    base = controller_params("ilqr", ILQRParams)
    head = ("| candidate | lateral mean / max (m) | heading mean / max (rad) | speed mean / max (m/s) | comfortable where the expert is | CLS | iterations |\n"
            "|:--|--:|--:|--:|--:|--:|--:|")
    lines = [f"{len(sc)} scenarios ({args.reassign} re-assigned per scene), expert plans, non-reactive, DET.", "", head]
    print("\n".join(lines), flush=True)
    for name, kw in [("pure pursuit (for reference)", None)] + list(CANDIDATES.items()):
        ctl = build_controller("pure-pursuit") if kw is None else ILQRController(base.replace(**kw))
        t = time.perf_counter()
        h = simulate(batch, ExpertPlanner(), ctl, challenge="nonreactive")
        wall = time.perf_counter() - t
        m, e = compute_metrics(h, batch), tracking_errors(h, batch)
        ok = torch.ones(len(sc), dtype=torch.bool)
        for c in COMFORT_CHECKS:
            ok &= ~((expert[c] == 1) & (m[c] != 1))
        its = torch.stack(ctl.iterations).double().mean().item() if kw is not None else float("nan")
        row = (f"| {name} {kw or ''} | {e['lateral_mean'].nanmean():.3f} / {e['lateral_max'].nan_to_num(0).max():.3f} "
               f"| {e['heading_mean'].nanmean():.4f} / {e['heading_max'].nan_to_num(0).max():.3f} "
               f"| {e['speed_mean'].nanmean():.3f} / {e['speed_max'].nan_to_num(0).max():.2f} "
               f"| {ok.double().mean():.2f} | {100 * m['score'].mean():.2f} | {its:.2f} |")
        lines.append(row)
        print(row, f"({wall:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
