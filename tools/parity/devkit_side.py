"""The nuplan-devkit side of the parity runs: nuPlan logs -> the devkit's closed loop and metrics -> JSON.

Runs in the devkit's own venv (tools/parity/README.md), never in nuTruck's: it imports the devkit and nothing
of nuTruck, and it patches nothing in the devkit.  Every object comes from the devkit's own classes, built
from its own YAML configs (``nuplan/planning/script/config``), exactly as its Hydra runner would build them:

* scenarios: ``NuPlanScenarioBuilder`` on ``LOGS/*.db`` and ``LOGS/maps`` (``nuplan-maps-v1.0``, the Pacifica
  of ``nuplan_vehicle_parameters.yaml``, the scenario mapping of ``nuplan_scenario_mapping.yaml``), the
  scenario types tagged in the logs, ``remove_invalid_goals``;
* the loop: ``Simulation(SimulationSetup(StepSimulationTimeController, observation, controller))`` with a 2 s
  history buffer, the planner called once per iteration;
* planner ``log_future`` (``LogFuturePlanner``, ``log_future_planner.yaml``) or ``idm`` (``IDMPlanner``,
  ``idm_planner.yaml``);
* controller ``log_playback`` (``LogPlaybackController``) or ``two_stage`` (``TwoStageController`` with
  ``lqr_tracker.yaml`` and ``kinematic_bicycle_model.yaml``);
* observation ``tracks`` (``TracksObservation``, the non-reactive challenge) or ``idm_agents`` (``IDMAgents``,
  ``idm_agents_observation.yaml``, the reactive one);
* metrics: every metric of ``simulation_closed_loop_{nonreactive,reactive}_agents.yaml`` through
  ``build_metrics_engines``, written with ``MetricsEngine.write_to_files`` and ``MetricFileCallback``, scored
  by ``MetricAggregatorCallback`` with ``closed_loop_{nonreactive,reactive}_agents_weighted_average.yaml``.

Variants applied to the history after the simulation, before the metrics (stress tests of the metrics):

* ``--offset M``: every ego state shifted sideways by M metres (left positive), heading, velocities and
  accelerations unchanged (rebuilt with ``EgoState.build_from_rear_axle``);
* ``--speed-factor K``: the ego drives the expert's rear-axle path K times as far: at each sample it stands
  at arc length K * s(t) of that path (straight on past its end along the last heading), with K times the
  expert's longitudinal velocity and acceleration and no lateral ones (as the two-stage controller's states
  have them; a log's lateral acceleration would meet a known difference of nuTruck's nuPlan-mode comfort
  signals, docs/parity.md).

Output (``OUT_JSON``): per scenario (keyed by log name) the aggregator's per-metric scores and ``score``,
every statistic of every metric (full precision), and the ego at every history sample (150 for a 15 s
scenario of 151 iterations: the devkit never steps to the last iteration, whose log state only the expert
has): time, rear-axle pose, centre pose, rear-axle velocity and acceleration (vehicle frame), angular
velocity and acceleration, tyre steering angle, rounded to 1e-6; ``--plans`` adds every planned trajectory;
``--trace DIR`` (``pdm_closed``) writes per log every call's proposals, simulated states and sub-scores.
Exits non-zero on any failure (a log without exactly one scenario, a scenario of the wrong length, an
exception anywhere).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import nuplan
import pandas as pd
from hydra.utils import instantiate
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D
from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
from nuplan.planning.script.builders.metric_builder import build_metrics_engines
from nuplan.planning.simulation.history.simulation_history import SimulationHistory, SimulationHistorySample
from nuplan.planning.simulation.main_callback.metric_aggregator_callback import MetricAggregatorCallback
from nuplan.planning.simulation.main_callback.metric_file_callback import MetricFileCallback
from nuplan.planning.simulation.simulation import Simulation
from nuplan.planning.simulation.simulation_setup import SimulationSetup
from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
    StepSimulationTimeController,
)
from nuplan.planning.utils.multithreading.worker_sequential import Sequential
from omegaconf import OmegaConf

CONF = Path(nuplan.__file__).resolve().parent / "planning" / "script" / "config"
PLANNERS = ("log_future", "idm", "pdm_closed")
CONTROLLERS = ("log_playback", "two_stage")
OBSERVATIONS = ("tracks", "idm_agents")
DIGITS = 6

log = logging.getLogger("devkit_side")


def yaml(rel: str) -> dict:
    """A devkit config file (relative to ``nuplan/planning/script/config``) as a plain dict, without Hydra's
    ``defaults`` list."""
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / rel))
    cfg.pop("defaults", None)
    return cfg


VEHICLE_YAML = "common/scenario_builder/vehicle_parameters/nuplan_vehicle_parameters.yaml"


def vehicle_parameters():
    return instantiate(OmegaConf.create(yaml(VEHICLE_YAML)))


# ------------------------------------------------------------------------------------------- scenarios


def overlapping_lanes(logs: Path, db: str) -> float:
    """The largest area (m^2) two lanes of the log's map share (plain sqlite3 and shapely).  The devkit's
    metrics take a pose in two lanes (``get_one_map_object``) for an error; nuPlan's maps never have such
    lanes (where lanes split or merge they have connectors), maps converted from other sources may."""
    import shapely

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        (location,) = con.execute("SELECT map_version FROM log").fetchone()
    finally:
        con.close()
    catalogue = json.loads((logs / "maps" / "nuplan-maps-v1.0.json").read_text())
    gpkg = logs / "maps" / location / catalogue[location]["version"] / "map.gpkg"
    con = sqlite3.connect(f"file:{gpkg}?mode=ro", uri=True)
    try:
        blobs = [r[0] for r in con.execute("SELECT geom FROM lanes_polygons")]
    finally:
        con.close()
    polys = [shapely.from_wkb(bytes(b)[40:]) for b in blobs]  # GeoPackage header (xy envelope) + WKB
    tree = shapely.STRtree(polys)
    a, b = tree.query(polys, predicate="overlaps")
    return max((polys[i].intersection(polys[j]).area for i, j in zip(a, b) if i < j), default=0.0)


def build_scenarios(logs: Path, names: list[str] | None, need_history: bool = False,
                    single_lanes: bool = False) -> list:
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder

    dbs = sorted(str(p) for p in logs.glob("*.db") if names is None or p.stem in names)
    if need_history:  # the devkit's history buffer is built from the samples before the window: none fails
        without = [d for d in dbs if nutruck_flags(d)["history_s"] <= 0]
        for d in without:
            log.warning("%s: no history before the window, which the devkit's simulation needs: skipped", Path(d).stem)
        dbs = [d for d in dbs if d not in without]
    if single_lanes:
        shared = {d: overlapping_lanes(logs, d) for d in dbs}
        for d, area in shared.items():
            if area > 1e-4:
                log.warning("%s: two lanes of its map overlap (%.1f m^2), which the devkit's metrics cannot take: skipped",
                            Path(d).stem, area)
        dbs = [d for d in dbs if shared[d] <= 1e-4]
    if not dbs:
        raise SystemExit(f"no logs in {logs}" + (f" named {names}" if names else ""))
    mapping = instantiate(OmegaConf.create(yaml("common/scenario_builder/scenario_mapping/nuplan_scenario_mapping.yaml")))
    builder = NuPlanScenarioBuilder(
        data_root=str(logs), map_root=str(logs / "maps"), sensor_root=str(logs / "sensor_blobs"), db_files=dbs,
        map_version="nuplan-maps-v1.0", vehicle_parameters=vehicle_parameters(), scenario_mapping=mapping,
        verbose=False)
    filt = ScenarioFilter(scenario_types=sorted({t for d in dbs for t in tag_types(d)}), scenario_tokens=None, log_names=None, map_names=None,
                          num_scenarios_per_type=None, limit_total_scenarios=None, timestamp_threshold_s=None,
                          ego_displacement_minimum_m=None, expand_scenarios=False, remove_invalid_goals=True,
                          shuffle=False)
    scenarios = sorted(builder.get_scenarios(filt, Sequential()), key=lambda s: s.log_name)
    by_log = {}
    for s in scenarios:
        by_log.setdefault(s.log_name, []).append(s)
    bad = [Path(d).stem for d in dbs if len(by_log.get(Path(d).stem, [])) != 1]
    if bad:
        raise SystemExit(f"expected exactly one scenario per log; not so for {bad} "
                         f"(found {[len(by_log.get(b, [])) for b in bad]})")
    return scenarios


def tag_types(db: str) -> set[str]:
    """The scenario types tagged in a log (plain sqlite3): the filter asks for exactly these (without a type
    filter the builder makes a scenario of every lidar_pc)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return {r[0] for r in con.execute("SELECT DISTINCT type FROM scenario_tag")}
    finally:
        con.close()


def nutruck_flags(db: str) -> dict:
    """What the writer says of the log's window (``nutruck_meta.nuplan``: history_s, window_s, complete), read
    with plain sqlite3."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        row = con.execute("SELECT value FROM nutruck_meta WHERE key = 'nuplan'").fetchone()
    finally:
        con.close()
    return json.loads(row[0])


def expected_iterations(db: str) -> int:
    """The window the writer wrote + 1 sample."""
    return int(round(nutruck_flags(db)["window_s"] * 10)) + 1


# ------------------------------------------------------------------------------------------ components


def make_planner(name: str, scenario, trace: bool = False):
    if name == "log_future":
        return instantiate(OmegaConf.create(yaml("simulation/planner/log_future_planner.yaml")["log_future_planner"]),
                           scenario=scenario)
    if name == "idm":
        return instantiate(OmegaConf.create(yaml("simulation/planner/idm_planner.yaml")["idm_planner"]))
    if name == "pdm_closed":  # tuplan_garage (pip install --no-deps -e into this venv, tools/parity/README.md)
        import tuplan_garage

        cfg = Path(tuplan_garage.__file__).resolve().parent / "planning/script/config/simulation/planner/pdm_closed_planner.yaml"
        planner = instantiate(OmegaConf.to_container(OmegaConf.load(cfg))["pdm_closed_planner"])
        _record_choices(planner)
        if trace:
            _record_trace(planner)
        return planner
    raise ValueError(name)


def _record_choices(planner) -> None:
    """Keep, per call, the index of PDM-Closed's best proposal and whether its emergency brake fired (the
    planner's own emergency-brake object is wrapped; the planner's code is not changed)."""
    brake = planner._emergency_brake
    planner.choices = []
    inner = brake.brake_if_emergency

    def recording(ego_state, scores, scorer):
        out = inner(ego_state, scores, scorer)
        planner.choices.append([int(np.argmax(scores)), out is not None, [round(float(x), DIGITS) for x in scores]])
        return out

    brake.brake_if_emergency = recording


def _record_trace(planner) -> None:
    """Keep, per call, PDM-Closed's inputs and outputs of its simulation and scoring: the 15 IDM unrolls
    (rear-axle x, y, heading, 41 poses), the simulated states (all 11 fields of its state array), the raw
    progress, the three multipliers and three weighted metrics (progress normalised), and at the first call its
    centreline (the discrete path's x, y, heading, progress); the planner's code is not changed."""
    planner.trace = []
    sim, scorer = planner._simulator, planner._scorer
    inner_sim, inner_score = sim.simulate_proposals, scorer.score_proposals

    def simulating(states, ego_state):
        out = inner_sim(states, ego_state)
        planner.trace.append({"proposals": np.round(states[:, :, :3], 7).tolist(), "states": np.round(out, 7).tolist()})
        return out

    def scoring(states, ego_state, observation, centerline, *rest):
        out = inner_score(states, ego_state, observation, centerline, *rest)
        rec = planner.trace[-1]
        rec["progress_raw"] = scorer._progress_raw.tolist()
        rec["multi"] = scorer._multi_metrics.tolist()
        rec["weighted"] = scorer._weighted_metrics.tolist()
        rec["scores"] = np.asarray(out).tolist()
        if len(planner.trace) == 1:
            rec["centreline"] = [[s.x, s.y, s.heading] for s in centerline._discrete_path]
            rec["centreline_progress"] = np.asarray(centerline._progress).tolist()
        return out

    sim.simulate_proposals, scorer.score_proposals = simulating, scoring


def make_controller(name: str, scenario):
    if name == "log_playback":
        return instantiate(OmegaConf.create(yaml("simulation/ego_controller/log_play_back_controller.yaml")), scenario=scenario)
    if name == "two_stage":
        tracker = instantiate(OmegaConf.create(yaml("simulation/ego_controller/tracker/lqr_tracker.yaml")))
        model_cfg = yaml("simulation/ego_controller/motion_model/kinematic_bicycle_model.yaml")
        model_cfg["vehicle"] = yaml(VEHICLE_YAML)  # what ${scenario_builder.vehicle_parameters} resolves to
        model = instantiate(OmegaConf.create(model_cfg))
        return instantiate(OmegaConf.create(yaml("simulation/ego_controller/two_stage_controller.yaml")),
                           scenario=scenario, tracker=tracker, motion_model=model)
    raise ValueError(name)


def make_observation(name: str, scenario):
    if name == "tracks":
        return instantiate(OmegaConf.create(yaml("simulation/observation/box_observation.yaml")), scenario=scenario)
    if name == "idm_agents":
        return instantiate(OmegaConf.create(yaml("simulation/observation/idm_agents_observation.yaml")), scenario=scenario)
    raise ValueError(name)


def make_simulation(scenario, observation: str, controller: str):
    """The devkit's closed loop of one scenario: its step time controller, the observation, the ego controller and
    a 2 s history buffer (what nuPlan's simulation builder makes)."""
    setup = SimulationSetup(StepSimulationTimeController(scenario), make_observation(observation, scenario),
                            make_controller(controller, scenario), scenario)
    return Simulation(setup, simulation_history_buffer_duration=2.0)


def challenge_of(observation: str) -> str:
    return "closed_loop_reactive_agents" if observation == "idm_agents" else "closed_loop_nonreactive_agents"


def metrics_config(out_dir: Path, challenge: str):
    """The metric section of the devkit's simulation config for ``challenge`` (the YAML files it lists)."""
    listing = OmegaConf.load(CONF / f"common/simulation_metric/simulation_{challenge}.yaml")["defaults"]
    sim_metric = {}
    for entry in listing:
        for level, names in entry.items():
            sim_metric[level] = {}
            for n in names:
                sim_metric[level].update(yaml(f"common/simulation_metric/{level}/{n}.yaml"))
    return OmegaConf.create({"output_dir": str(out_dir), "metric_dir": "metrics", "selected_simulation_metrics": None,
                             "simulation_metric": sim_metric})


# ------------------------------------------------------------------------------------------- variants


def rebuild(state: EgoState, pose: StateSE2, vel: StateVector2D, acc: StateVector2D) -> EgoState:
    return EgoState.build_from_rear_axle(
        rear_axle_pose=pose, rear_axle_velocity_2d=vel, rear_axle_acceleration_2d=acc,
        tire_steering_angle=state.tire_steering_angle, time_point=state.time_point,
        vehicle_parameters=state.car_footprint.vehicle_parameters, is_in_auto_mode=state.is_in_auto_mode,
        angular_vel=state.dynamic_car_state.angular_velocity, angular_accel=state.dynamic_car_state.angular_acceleration)


def shifted(state: EgoState, offset: float) -> EgoState:
    r = state.rear_axle
    pose = StateSE2(r.x - offset * math.sin(r.heading), r.y + offset * math.cos(r.heading), r.heading)
    d = state.dynamic_car_state
    return rebuild(state, pose, d.rear_axle_velocity_2d, d.rear_axle_acceleration_2d)


def faster(states: list[EgoState], expert: list[EgoState], factor: float) -> list[EgoState]:
    """The ego at arc length ``factor * s(t)`` of the expert's rear-axle path, ``factor`` times its motion."""
    xy = np.array([[e.rear_axle.x, e.rear_axle.y] for e in expert])
    heading = np.unwrap([e.rear_axle.heading for e in expert])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    out = []
    for i, st in enumerate(states):
        target = factor * s[min(i, len(s) - 1)]
        if target <= s[-1]:
            k = int(np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(s) - 2))
            w = 0.0 if s[k + 1] == s[k] else (target - s[k]) / (s[k + 1] - s[k])
            x, y = xy[k] + w * (xy[k + 1] - xy[k])
            h = heading[k] + w * (heading[k + 1] - heading[k])
        else:
            h = heading[-1]
            x, y = xy[-1] + (target - s[-1]) * np.array([math.cos(h), math.sin(h)])
        e = expert[min(i, len(expert) - 1)].dynamic_car_state
        v, a = e.rear_axle_velocity_2d.x, e.rear_axle_acceleration_2d.x
        out.append(rebuild(st, StateSE2(float(x), float(y), float(h)), StateVector2D(factor * v, 0.0),
                           StateVector2D(factor * a, 0.0)))
    return out


# ---------------------------------------------------------------------------------------------- output


def num(x) -> float | None:
    """A JSON number (None for None / NaN; infinities stay, written as Infinity)."""
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


def r(x) -> float | None:
    """A state value rounded to 1e-6 (metric scores and statistics keep every digit)."""
    x = num(x)
    return round(x, DIGITS) if x is not None and math.isfinite(x) else x


def ego_record(states: list[EgoState]) -> dict:
    def col(fn):
        return [fn(s) for s in states]

    return {
        "time_us": col(lambda s: int(s.time_us)),
        "rear_axle": col(lambda s: [r(s.rear_axle.x), r(s.rear_axle.y), r(s.rear_axle.heading)]),
        "center": col(lambda s: [r(s.center.x), r(s.center.y), r(s.center.heading)]),
        "rear_axle_velocity": col(lambda s: [r(s.dynamic_car_state.rear_axle_velocity_2d.x),
                                             r(s.dynamic_car_state.rear_axle_velocity_2d.y)]),
        "rear_axle_acceleration": col(lambda s: [r(s.dynamic_car_state.rear_axle_acceleration_2d.x),
                                                 r(s.dynamic_car_state.rear_axle_acceleration_2d.y)]),
        "angular_velocity": col(lambda s: r(s.dynamic_car_state.angular_velocity)),
        "angular_acceleration": col(lambda s: r(s.dynamic_car_state.angular_acceleration)),
        "tire_steering_angle": col(lambda s: r(s.tire_steering_angle)),
    }


def statistics_record(metric_files: dict) -> dict:
    out = {}
    for files in metric_files.values():
        for f in files:
            for ms in f.metric_statistics:
                out[ms.name] = {
                    "score": num(ms.metric_score),
                    "statistics": {st.name: (bool(st.value) if isinstance(st.value, (bool, np.bool_)) else num(st.value))
                                   for st in ms.statistics},
                }
    return out


def plan_record(trajectory) -> list:
    return [[int(s.time_us), r(s.rear_axle.x), r(s.rear_axle.y), r(s.rear_axle.heading),
             r(s.dynamic_car_state.rear_axle_velocity_2d.x)] for s in trajectory.get_sampled_trajectory()]


# -------------------------------------------------------------------------------------------------- run


def run(args) -> dict:
    logs = Path(args.logs)
    scenarios = build_scenarios(logs, args.logs_named, args.skip_without_history, args.skip_overlapping_lanes)
    challenge = challenge_of(args.observation)
    work = Path(args.work or tempfile.mkdtemp(prefix="devkit_side_"))
    engines = build_metrics_engines(metrics_config(work, challenge), scenarios)
    planner_name = f"{args.planner}+{args.controller}"
    results = {}
    for scenario in scenarios:
        t0 = time.perf_counter()
        want = expected_iterations(str(logs / f"{scenario.log_name}.db"))
        if scenario.get_number_of_iterations() != want:
            raise SystemExit(f"{scenario.log_name}: {scenario.get_number_of_iterations()} iterations, the log's"
                             f" window has {want} (scenario type {scenario.scenario_type!r})")
        sim = make_simulation(scenario, args.observation, args.controller)
        planner = make_planner(args.planner, scenario, trace=bool(args.trace))
        planner.initialize(sim.initialize())
        plans = []
        while sim.is_simulation_running():
            trajectory = planner.compute_trajectory(sim.get_planner_input())
            if args.plans:
                plans.append(plan_record(trajectory))
            sim.propagate(trajectory)
        samples = list(sim.history.data)
        states = [s.ego_state for s in samples]
        if args.offset:
            states = [shifted(s, args.offset) for s in states]
        if args.speed_factor is not None:
            states = faster(states, list(scenario.get_expert_ego_trajectory()), args.speed_factor)
        history = SimulationHistory(sim.history.map_api, sim.history.mission_goal)
        for sample, state in zip(samples, states):
            history.add_sample(SimulationHistorySample(sample.iteration, state, sample.trajectory, sample.observation,
                                                       sample.traffic_light_status))
        engine = engines[scenario.scenario_type]
        metric_files = engine.compute(history, scenario=scenario, planner_name=planner_name)
        engine.write_to_files(metric_files)
        results[scenario.log_name] = {
            "scenario_token": scenario.token, "scenario_type": scenario.scenario_type,
            "iterations": scenario.get_number_of_iterations(), "metrics": statistics_record(metric_files),
            "ego": ego_record(states)}
        if args.plans:
            results[scenario.log_name]["plans"] = plans
        if hasattr(planner, "choices"):
            results[scenario.log_name]["choices"] = planner.choices
        if args.trace and hasattr(planner, "trace"):
            Path(args.trace).mkdir(parents=True, exist_ok=True)
            (Path(args.trace) / f"{scenario.log_name}.json").write_text(json.dumps(planner.trace, separators=(",", ":")))
        log.info("%s: %d samples, %.1f s", scenario.log_name, len(samples), time.perf_counter() - t0)

    # the aggregator reads the metric files whose path names its challenge (the devkit's job name)
    metric_files = work / challenge / "metrics"
    agg_dir = work / "aggregator"
    MetricFileCallback(str(metric_files), [str(work / "metrics")]).on_run_simulation_end()
    agg_cfg = yaml(f"simulation/metric_aggregator/{challenge}_weighted_average.yaml")[f"{challenge}_weighted_average"]
    agg_cfg["file_name"] = f"{challenge}_weighted_average"
    aggregator = instantiate(OmegaConf.create(agg_cfg), aggregator_save_path=agg_dir)
    MetricAggregatorCallback(str(metric_files), [aggregator]).on_run_simulation_end()
    table = pd.read_parquet(agg_dir / f"{challenge}_weighted_average.parquet")
    table = table[table["scenario"] != "final_score"] if "scenario" in table else table
    for _, row in table.iterrows():
        name = row.get("log_name")
        if name not in results:
            continue
        results[name]["score"] = num(row["score"])
        results[name]["aggregator"] = {c: num(row[c]) for c in table.columns
                                       if c not in ("scenario", "log_name", "scenario_type", "planner_name",
                                                    "num_scenarios", "aggregator_type") and _number(row[c])}
    missing = [k for k, v in results.items() if "score" not in v]
    if missing:
        raise SystemExit(f"the aggregator scored no row for {missing}")
    return {"meta": {"devkit": "motional/nuplan-devkit e9241677997dd86bfc0bcd44817ab04fe631405b",
                     "planner": args.planner, "controller": args.controller, "observation": args.observation,
                     "challenge": challenge, "offset_m": args.offset, "speed_factor": args.speed_factor,
                     "command": " ".join(sys.argv)},
            "scenarios": results}


def _number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs", help="folder of nuPlan .db logs with maps/ (from write_logs.py or nutruck convert)")
    p.add_argument("out", help="output JSON")
    p.add_argument("--planner", choices=PLANNERS, default="log_future")
    p.add_argument("--controller", choices=CONTROLLERS, default="log_playback")
    p.add_argument("--observation", choices=OBSERVATIONS, default="tracks")
    p.add_argument("--offset", type=float, default=0.0, help="shift the ego sideways by this many metres (left +)")
    p.add_argument("--speed-factor", type=float, default=None, help="the ego drives the expert path this many times as far")
    p.add_argument("--logs-named", nargs="*", default=None, help="only these log names")
    p.add_argument("--plans", action="store_true", help="also store every planned trajectory (large)")
    p.add_argument("--skip-without-history", action="store_true",
                   help="leave out logs without history before the window (the devkit cannot simulate them)")
    p.add_argument("--skip-overlapping-lanes", action="store_true",
                   help="leave out logs whose map has overlapping lanes (the devkit's metrics cannot score them)")
    p.add_argument("--trace", default=None, help="pdm_closed: write per log DIR/LOG.json with every call's proposals, "
                   "simulated states and sub-scores (large)")
    p.add_argument("--work", default=None, help="folder for the devkit's metric files (default: a temporary one)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for noisy in ("nuplan", "numba", "matplotlib", "fiona", "pyogrio"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    out = run(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, separators=(",", ":")))
    log.info("wrote %s (%d scenarios)", args.out, len(out["scenarios"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
