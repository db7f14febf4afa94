"""A devkit run (devkit_side.py JSON) -> the compact file the project's tests read (tests/data/parity/).

``compact.py DEVKIT_JSON OUT_JSON [--no-ego]``

Per scenario (keyed by log name): the scenario token, the aggregator's per-metric scores and ``score``, the
statistics the parity comparison reads (min TTC, at-fault collisions, comfort sub-checks, progress totals)
and, unless ``--no-ego``, the ego at every sample as columns: ``t0_us`` and ``dt_us`` (the samples are
uniform; checked), ``rear_axle`` (x, y, heading), ``rear_axle_velocity`` and ``rear_axle_acceleration``
(vehicle frame), ``angular_velocity``, ``tire_steering_angle``, rounded to 1e-6.  The centre pose is
``rear_axle + 1.461 m (cos h, sin h)`` (the Pacifica) and is not stored.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compare import COMFORT, METRICS, devkit_row  # noqa: E402

EGO_FIELDS = ("rear_axle", "rear_axle_velocity", "rear_axle_acceleration", "angular_velocity", "tire_steering_angle")


def compact(run: dict, ego: bool = True) -> dict:
    out = {"meta": {k: run["meta"][k] for k in ("devkit", "planner", "controller", "observation", "challenge",
                                                  "offset_m", "speed_factor")}, "scenarios": {}}
    for name, sc in sorted(run["scenarios"].items()):
        row = devkit_row(sc)
        rec = {"scenario_token": sc["scenario_token"], "scores": {k: row[k] for k in METRICS + ("score",)},
               "statistics": {k: row[k] for k in COMFORT + ("min_time_to_collision", "at_fault_collisions",
                                                             "ego_progress", "expert_progress")}}
        if rec["statistics"]["min_time_to_collision"] == float("inf"):
            rec["statistics"]["min_time_to_collision"] = None
        if ego:
            e = sc["ego"]
            t = e["time_us"]
            steps = {b - a for a, b in zip(t, t[1:])}
            if len(steps) != 1:
                raise SystemExit(f"{name}: ego samples are not uniform in time ({sorted(steps)[:5]} us)")
            rec["ego"] = {"t0_us": t[0], "dt_us": steps.pop(),
                          **{k: e[k] for k in EGO_FIELDS}}
        out["scenarios"][name] = rec
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("devkit")
    p.add_argument("out")
    p.add_argument("--no-ego", action="store_true")
    args = p.parse_args(argv)
    res = compact(json.loads(Path(args.devkit).read_text()), ego=not args.no_ego)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, separators=(",", ":")) + "\n")
    print(f"wrote {args.out}: {Path(args.out).stat().st_size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
