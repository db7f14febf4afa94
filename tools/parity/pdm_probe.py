"""One PDM-Closed call of tuplan_garage looked into (run with the devkit's venv, tools/parity/README.md): the closed
loop of ``devkit_side.py --planner pdm_closed --controller two_stage`` on one log, up to a step, and at the chosen
steps what its generator, observation and scorer held, recorded by wrapping their methods (their code unchanged).

``pdm_probe.py LOGS LOG_NAME OUT.json --steps 41 50 [--observation tracks|idm_agents] [--agents]``

Per chosen step: the ego's rear axle; every object of the observation (token, type, centre, heading, speed,
the velocity the forecast moves it by, box); the collided tokens; per path and leader search (even time
index) the tokens meeting its corridor with their centre's progress on the path; per proposal the leading
agent array (progress, speed, rear length) at every time index; every collision the scorer classified
(proposal, time index, token, nuPlan collision type) and the three multipliers.  ``--agents``: also, at every
step up to the last chosen one, the ego's rear axle and every tracked object of the planner's input (token, type,
centre x, y, heading, velocity x, y), e.g. the devkit's IDM agents of the reactive challenge.  The counterpart on nuTruck's
side is ``pdm_side.py --probe``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from devkit_side import build_scenarios, make_planner, make_simulation  # noqa: E402


def _object(obj) -> dict:
    box = obj.box
    v = getattr(obj, "velocity", None)
    return {"type": obj.tracked_object_type.name, "center": [obj.center.x, obj.center.y, obj.center.heading],
            "length": box.length, "width": box.width,
            "velocity": None if v is None else [v.x, v.y]}


def instrument(planner, record: dict) -> None:
    """Wrap the generator's leader search and the scorer's collision classification; ``record['on']`` switches
    the recording on for one call."""
    import tuplan_garage.planning.simulation.planner.pdm_planner.scoring.pdm_scorer as scorer_mod

    gen, scorer = planner._generator, planner._scorer
    inner_inter = gen._get_intersecting_objects
    inner_ctype = scorer_mod.get_collision_type

    def intersecting(lateral_batch_idcs, time_idx):
        out = inner_inter(lateral_batch_idcs, time_idx)
        if record.get("on"):
            path = gen._proposal_manager[lateral_batch_idcs[0]]
            occ = gen._observation[time_idx]
            record["cur"]["corridor"].append({
                "path": int(path.lateral_idx), "t": int(time_idx),
                "objects": {tok: float(path.linestring.project(occ[tok].centroid)) for tok in out}})
        return out

    def ctype(state, ego_polygon, tracked_object, tracked_polygon):
        out = inner_ctype(state, ego_polygon, tracked_object, tracked_polygon)
        if record.get("on"):
            st = scorer._states
            hit = np.flatnonzero((np.abs(st - np.asarray(state)[None, None]).max(-1) == 0).reshape(-1))
            n, t = divmod(int(hit[0]), st.shape[1]) if len(hit) else (-1, -1)
            record["cur"]["collisions"].append({"proposal": n, "t": t, "token": tracked_object.track_token,
                                                "type": out.name,
                                                "polygon": np.asarray(tracked_polygon.exterior.coords).tolist()})
        return out

    gen._get_intersecting_objects = intersecting
    scorer_mod.get_collision_type = ctype


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs")
    p.add_argument("log_name")
    p.add_argument("out")
    p.add_argument("--steps", type=int, nargs="+", required=True, help="planner calls to record (0 = the first)")
    p.add_argument("--observation", choices=("tracks", "idm_agents"), default="tracks")
    p.add_argument("--agents", action="store_true", help="also every step's tracked objects and ego")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    (scenario,) = build_scenarios(Path(args.logs), [args.log_name])
    sim = make_simulation(scenario, args.observation, "two_stage")
    planner = make_planner("pdm_closed", scenario)
    record: dict = {}
    instrument(planner, record)
    planner.initialize(sim.initialize())
    out, step, want = {}, 0, set(args.steps)
    agents = []
    while sim.is_simulation_running() and step <= max(want):
        record["on"] = step in want
        record["cur"] = {"corridor": [], "collisions": []}
        inp = sim.get_planner_input()
        trajectory = planner.compute_trajectory(inp)
        if args.agents:
            ego, seen = inp.history.current_state
            agents.append({"ego_rear_axle": [ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading],
                           "objects": {o.track_token: [o.tracked_object_type.name, o.center.x, o.center.y, o.center.heading,
                                                       *((o.velocity.x, o.velocity.y) if hasattr(o, "velocity") else (0.0, 0.0))]
                                       for o in seen.tracked_objects}})
        if step in want:
            ego = inp.history.current_state[0]
            obs = planner._observation
            man = obs._object_manager
            rec = record["cur"]
            rec["ego_rear_axle"] = [ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading]
            rec["objects"] = {tok: _object(o) for tok, o in obs.unique_objects.items()}
            dxy = {}
            for typ, toks in man._dynamic_object_tokens.items():
                for tok, d in zip(toks, man._dynamic_object_dxy[typ]):
                    dxy[tok] = np.asarray(d, dtype=float).reshape(-1).tolist()
            for tok, d in dxy.items():
                rec["objects"][tok]["dxy"] = d
            rec["occupancy_tokens"] = list(obs[0].tokens)
            rec["collided"] = list(obs.collided_track_ids)
            rec["leading"] = planner._generator._leading_agent_array.tolist()
            rec["idm_progress"] = planner._generator._state_idm_array[..., 0].tolist()
            rec["multi"] = planner._scorer._multi_metrics.tolist()
            rec["weighted"] = planner._scorer._weighted_metrics.tolist()
            out[step] = rec
            print(f"step {step}: {len(rec['objects'])} objects, {len(rec['collisions'])} collisions classified", flush=True)
        sim.propagate(trajectory)
        step += 1
    if args.agents:
        out["agents"] = agents
    Path(args.out).write_text(json.dumps(out))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
