"""PDM-Closed parity (run with nuTruck's venv): nuTruck's ``pdm-closed`` + ``lqr`` on the car beside tuplan_garage's
PDM-Closed in the devkit (``devkit_side.py LOGS DK.json --planner pdm_closed --controller two_stage``).

``pdm_side.py LOGS OUT.json [--challenge nonreactive|reactive] [--trace DIR] [--devkit DK.json [--ours OUT.json]
[--write-compact SMALL.json]]``

Every log is read with ``read_nuplan`` and the scenes are run together (``collate(float64)``,
``simulate(batch, PDMClosedPlanner(), LQRController(), challenge, 'car')``, metrics with
``MetricConfig(nuplan_parity=True)``).  Writes per log the rear-axle poses per sample (map frame), the chosen
proposal and whether the emergency brake fired per planner step, the metric scores; with ``--devkit``, also the
comparison: the largest rear-axle position difference per log, the first sample over 0.05 m, the steps whose
chosen proposal differs, the score differences.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from nutruck.control.lqr import LQRController
from nutruck.metrics import METRICS, compute_metrics
from nutruck.metrics.config import MetricConfig
from nutruck.planning.pdm import PDMClosedPlanner
from nutruck.scenario.batch import collate
from nutruck.sim.engine import simulate

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from nutruck_side import read_logs  # noqa: E402


class Recording(PDMClosedPlanner):
    """PDM-Closed that keeps its chosen proposal and brake flag per step; with ``trace``, also every step's
    proposals, simulated states and sub-scores (as ``devkit_side.py --trace`` keeps tuplan_garage's)."""

    def __init__(self, trace: bool = False, **kw):
        super().__init__(**kw)
        self.trace_on = trace

    def reset(self, batch):
        super().reset(batch)
        self.choices = []
        self.trace = []

    def plan(self, obs):
        out = super().plan(obs)
        self.choices.append((self.last["best"].tolist(), self.last["brake"].tolist(), self.last["scores"].score.tolist()))
        if self.trace_on:
            sc = self.last["scores"]
            rec = {"proposals": self.last["proposals"].double().numpy(), "states": self.last["states"].double().numpy(),
                   "progress_raw": sc.progress_raw.double().numpy(),
                   "multi": torch.stack([sc.no_collision, sc.drivable_area, sc.driving_direction], 1).double().numpy(),
                   "weighted": torch.stack([sc.progress, sc.ttc, sc.comfort], 1).double().numpy(),
                   "scores": sc.score.double().numpy()}
            if not self.trace:
                rec["centreline"] = [self.paths.xyh[b, 0][self.paths.valid[b, 0]].double().numpy() for b in range(obs.batch_size)]
            self.trace.append(rec)
        return out


def evaluate(logs: Path, trace: str | None = None, challenge: str = "nonreactive") -> dict:
    names, scenes = read_logs(logs)
    batch = collate(scenes, dtype=torch.float64)
    planner = Recording(trace=bool(trace))
    h = simulate(batch, planner, LQRController(), challenge=challenge, vehicle="car")
    m = compute_metrics(h, batch, MetricConfig(nuplan_parity=True))
    out = {}
    for b, name in enumerate(names):
        n = int(h.sample_valid[b].sum())
        d = float(h.rear_axle_to_center[b])
        xy = h.ego_xy[b, :n].double().numpy() + batch.origin[b]
        hd = h.ego_heading[b, :n].double().numpy()
        rear = np.stack([xy[:, 0] - d * np.cos(hd), xy[:, 1] - d * np.sin(hd), hd], 1)
        steps = int(batch.sim_steps[b])
        out[name] = {
            "rear_axle": rear.round(6).tolist(),
            "choices": [[c[0][b], bool(c[1][b]), [round(x, 6) for x in c[2][b]]] for c in planner.choices[:steps]],
            "metrics": {k: float(m[k][b]) for k in METRICS + ("score",)},
        }
        if trace:
            origin = np.asarray(batch.origin[b], dtype=np.float64)
            recs = []
            for i, t in enumerate(planner.trace[:steps]):
                prop, st = t["proposals"][b].copy(), t["states"][b].copy()
                prop[..., :2] += origin
                st[..., :2] += origin
                rec = {"proposals": prop.round(7).tolist(), "states": st.round(7).tolist(),
                       "progress_raw": t["progress_raw"][b].tolist(), "multi": t["multi"][b].tolist(),
                       "weighted": t["weighted"][b].tolist(), "scores": t["scores"][b].tolist()}
                if i == 0:
                    c = t["centreline"][b].copy()
                    c[:, :2] += origin
                    rec["centreline"] = c.tolist()
                recs.append(rec)
            Path(trace).mkdir(parents=True, exist_ok=True)
            (Path(trace) / f"{name}.json").write_text(json.dumps(recs, separators=(",", ":")))
    return out


def devkit_scores(sc: dict) -> dict:
    """Per-metric scores and ``score`` of a devkit scenario record, full (devkit_side.py) or compact (compact.py)."""
    if "scores" in sc:
        return dict(sc["scores"])
    from compare import devkit_row

    row = devkit_row(sc)
    return {k: row[k] for k in METRICS + ("score",)}


def compare(nt: dict, dk: dict) -> dict:
    """Per log: rear-axle position differences per sample, chosen-proposal differences per step, score differences."""
    rows = {}
    for name, mine in nt.items():
        if name not in dk["scenarios"]:
            continue
        theirs = dk["scenarios"][name]
        a = np.array(mine["rear_axle"])
        b = np.array(theirs["ego"]["rear_axle"])
        k = min(len(a), len(b))
        dist = np.linalg.norm(a[:k, :2] - b[:k, :2], axis=1)
        over = np.flatnonzero(dist > 0.05)
        ch_nt = [c[0] for c in mine["choices"]]
        ch_dk = [c[0] if isinstance(c, list) else c for c in theirs.get("choices", [])]
        kk = min(len(ch_nt), len(ch_dk))
        differ = [i for i in range(kk) if ch_nt[i] != ch_dk[i]]
        dks = devkit_scores(theirs)
        first_dk = theirs.get("first_scores") or (theirs["choices"][0][2] if theirs.get("choices") else None)
        rows[name] = {
            "argmax_sample": int(dist.argmax()) if k else None,
            "first_step_score_diff": float(np.abs(np.array(mine["choices"][0][2]) - np.array(first_dk)).max()) if first_dk else None,
            "first_choice_differs": (differ[0], ch_nt[differ[0]], ch_dk[differ[0]]) if differ else None,
            "samples": k, "max_position_diff_m": float(dist.max()) if k else None,
            "first_sample_over_0.05m": int(over[0]) if len(over) else None,
            "steps": kk, "choice_differs_at": differ[:20], "choice_differs": len(differ),
            "score_nutruck": mine["metrics"]["score"], "score_devkit": dks["score"],
            "max_metric_diff": max(abs(mine["metrics"][m] - dks[m]) for m in dks),
        }
    return rows


def markdown(rows: dict) -> str:
    """The comparison as the Markdown table of docs/parity.md ("PDM-Closed")."""
    out = ["| scene | samples within 0.05 m | max position difference (m) | step-0 max score difference | first step choosing "
           "differently (nuTruck / devkit) | steps choosing differently | score nuTruck / devkit |",
           "|:--|--:|--:|--:|:-:|--:|--:|"]
    for name, r in rows.items():
        within = "all" if r["first_sample_over_0.05m"] is None else f"{r['first_sample_over_0.05m']}"
        fc = "-" if r["first_choice_differs"] is None else "{} ({} / {})".format(*r["first_choice_differs"])
        out.append(f"| {name.removeprefix('scenarionet_')} | {within} of {r['samples']} | {r['max_position_diff_m']:.2e} "
                   f"(sample {r['argmax_sample']}) | {r['first_step_score_diff']:.1e} | {fc} | {r['choice_differs']} of "
                   f"{r['steps']} | {r['score_nutruck']:.4f} / {r['score_devkit']:.4f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs")
    p.add_argument("out")
    p.add_argument("--devkit", default=None, help="devkit_side.py --planner pdm_closed JSON to compare with")
    p.add_argument("--ours", default=None, help="a previous pdm_side.py OUT.json to compare instead of running again")
    p.add_argument("--challenge", choices=("nonreactive", "reactive"), default="nonreactive",
                   help="reactive: nuTruck's IDM agents, against a devkit_side.py --observation idm_agents run")
    p.add_argument("--trace", default=None, help="write per log DIR/LOG.json with every step's proposals, states and "
                   "sub-scores (map frame; as devkit_side.py --trace)")
    p.add_argument("--markdown", action="store_true", help="also print the comparison as docs/parity.md's table")
    p.add_argument("--write-compact", default=None, help="also write the devkit run's compact file (tests/data/parity/) here")
    args = p.parse_args(argv)
    if args.write_compact:
        from compact import compact

        run = json.loads(Path(args.devkit).read_text())
        small = compact(run)
        for name, sc in run["scenarios"].items():
            small["scenarios"][name]["choices"] = [[c[0], c[1]] for c in sc.get("choices", [])]
            small["scenarios"][name]["first_scores"] = sc["choices"][0][2] if sc.get("choices") else None
        Path(args.write_compact).write_text(json.dumps(small, separators=(",", ":")) + "\n")
        print(f"wrote {args.write_compact}")
    torch.set_num_threads(1)
    res = json.loads(Path(args.ours).read_text())["scenarios"] if args.ours else evaluate(Path(args.logs), args.trace, args.challenge)
    doc = {"scenarios": res}
    if args.devkit:
        doc["comparison"] = compare(res, json.loads(Path(args.devkit).read_text()))
        for name, row in doc["comparison"].items():
            print(f"{name}: max |dxy| {row['max_position_diff_m']:.4f} m (first > 0.05 m at sample {row['first_sample_over_0.05m']}), "
                  f"choice differs at {row['choice_differs']} of {row['steps']} steps, score {row['score_nutruck']:.4f} vs {row['score_devkit']}")
        if args.markdown:
            print(markdown(doc["comparison"]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out} ({len(res)} scenarios)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
