"""PDM-Closed's option ``simulate: det``: the 15 proposals simulated with the DET and the truck's tracking controller
(iLQR) instead of nuPlan's LQR tracker and the kinematic bicycle, batched over scenarios and proposals."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from engine_scenarios import LANE_WIDTH, straight_scenario

from nutruck.control import build_controller
from nutruck.datatypes.interfaces import TrajectoryPlanner
from nutruck.geometry import unit
from nutruck.planning.pdm import PDMClosedPlanner, load_params
from nutruck.scenario.batch import collate
from nutruck.scenario.schema import Lane, MapData, Route
from nutruck.sim.engine import Simulation, simulate

F64 = torch.float64


def _curve_scenario(radius: float = 25.0, speed: float = 8.0):
    """A one-lane road: 40 m straight along +x from x = -20, a left arc of ``radius`` through 90 degrees, 150 m
    straight on; the recorded ego drives it at ``speed`` from x = 0."""
    s = straight_scenario("curve", speed=speed)
    arc = np.linspace(0, np.pi / 2, 40)
    pieces = [np.stack([np.linspace(-20, 20, 21), np.zeros(21)], 1),
              np.stack([20 + radius * np.sin(arc), radius * (1 - np.cos(arc))], 1),
              np.stack([np.full(31, 20 + radius), np.linspace(radius, radius + 150, 31)], 1)]
    lanes = {}
    for i, c in enumerate(pieces):
        d = np.gradient(c, axis=0)
        n = np.stack([-d[:, 1], d[:, 0]], 1) / np.linalg.norm(d, axis=1, keepdims=True)
        left, right = c + n * LANE_WIDTH / 2, c - n * LANE_WIDTH / 2
        lanes[f"c{i}"] = Lane(f"c{i}", c, left, right, np.concatenate([left, right[::-1]]), 15.0, False,
                              predecessors=(f"c{i - 1}",) if i else (), successors=(f"c{i + 1}",) if i < 2 else (),
                              roadblock_id=f"rb{i}")
    s.map = MapData(lanes, name="curve")
    s.route = Route(list(lanes), [f"rb{i}" for i in range(3)], derived=False)
    return s


class _Replay(TrajectoryPlanner):
    """Plans the box-centre poses ``poses`` ``(P, 3)`` (pose j at t = 0.1 j): at step k the poses from k + 1 on
    (the last one repeated to 80), anchored at pose k."""

    def __init__(self, poses: torch.Tensor):
        self.poses = poses

    def plan(self, obs):
        k = obs.step
        p = self.poses[k + 1:]
        p = torch.cat([p, p[-1:].expand(max(80 - len(p), 0), 3)], 0)
        return p[None].to(obs.ego_xy.dtype)

    def anchor(self, obs):
        return self.poses[obs.step][None].to(obs.ego_xy.dtype)


def _plan_once(scenario, **options):
    batch = collate([scenario], dtype=F64)
    pl = PDMClosedPlanner(**options)
    sim = Simulation(batch, pl, build_controller("ilqr"), "nonreactive", "det")
    pl.reset(batch)
    pl.plan(sim.observe())
    return batch, pl


def _rear_states(vehicle_state: torch.Tensor, det) -> torch.Tensor:
    """``(..., 4)`` rear axle x, y, heading, longitudinal speed of DET CoG states ``(..., 6)``."""
    h = vehicle_state[..., 5]
    rear = vehicle_state[..., 3:5] + det.axle_x[2] * unit(h)
    return torch.cat([rear, h[..., None], vehicle_state[..., :1]], -1)


def test_the_proposal_states_are_the_engine_driving_the_truck_along_each_proposal():
    batch, pl = _plan_once(_curve_scenario(), simulate="det")
    states, un = pl.last["states"], pl.last["unroll"]
    M = pl.params.proposal_poses
    for n in (4, 10, 12):  # the centreline at full speed, the offset paths
        sim = Simulation(batch, _Replay(torch.zeros(1)), build_controller("ilqr"), "nonreactive", "det")
        d = float(sim.rear_axle_to_center[0])
        p = un.poses[0, n]
        centre = torch.cat([p[:, :2] + d * unit(p[:, 2]), p[:, 2:]], -1)
        sim.planner = _Replay(centre)
        for _ in range(M):
            sim.step()
        want = _rear_states(sim.vehicle_state[0, : M + 1].double(), sim.veh.params)
        got = states[0, n, :, :4]
        assert torch.allclose(got[1:], want[1:], atol=1e-9, rtol=0), (n, (got - want).abs().max())


def test_the_det_states_differ_from_the_bicycle_on_a_turn():
    _, det = _plan_once(_curve_scenario(), simulate="det")
    _, bike = _plan_once(_curve_scenario())
    a, b = det.last["states"], bike.last["states"]
    assert torch.equal(det.last["proposals"], bike.last["proposals"])  # the same proposals, simulated otherwise
    assert torch.isfinite(a).all()
    # both follow the arc (the fastest proposals turn by more than 20 degrees in 4 s) ...
    assert (a[0, 4, -1, 2] > 0.35) and (b[0, 4, -1, 2] > 0.35)
    # ... and part: by more than 5 cm somewhere on every proposal, by decimetres on the fastest
    gap = torch.linalg.norm(a[..., :2] - b[..., :2], dim=-1).amax(-1)[0]
    assert (gap > 0.05).all() and gap[4] > 0.2
    assert bool((a[..., 4] != b[..., 4]).any())


def test_the_option_needs_the_truck_and_a_det_controller():
    assert load_params().simulate == "bicycle"  # the paper's PDM-Closed by default
    with pytest.raises(ValueError, match="det_controller"):
        PDMClosedPlanner(simulate="det", det_controller="lqr")
    with pytest.raises(ValueError, match="simulate must be"):
        PDMClosedPlanner(simulate="truck")
    batch = collate([_curve_scenario()], dtype=F64)
    pl = PDMClosedPlanner(simulate="det")
    sim = Simulation(batch, pl, build_controller("lqr"), "nonreactive", "car")
    pl.reset(batch)
    with pytest.raises(ValueError, match="--vehicle det"):
        pl.plan(sim.observe())


def test_a_closed_loop_with_the_option_completes_on_a_shipped_scene():
    from nutruck.scenario.io import DEFAULT_DATA, load_scenarios

    (s,) = load_scenarios([DEFAULT_DATA / "scenarionet_nuscenes" / "sd_nuscenes_v1.0-mini_scene-0103.pkl"])
    s = s.replace(sim_num_steps=12)  # 1.2 s: 12 plans of 15 proposals x 40 DET + iLQR steps
    batch = collate([s])
    pl = PDMClosedPlanner(simulate="det")
    h = simulate(batch, pl, build_controller("ilqr"), challenge="nonreactive", vehicle="det")
    assert not h.failed.any()
    assert torch.isfinite(h.ego_xy[0, : 13]).all() and pl.last["states"].shape == (1, 15, 41, 6)
    assert torch.isfinite(pl.last["states"]).all()


def test_the_option_is_reachable_from_the_benchmark_command(tmp_path):
    from typer.testing import CliRunner

    from nutruck.benchmark.runner import _build_planner, check_names, planner_options
    from nutruck.cli import app

    options = planner_options("pdm-closed", params={"simulate": "det"})
    check_names("pdm-closed", "ilqr", "det", options=options)
    assert _build_planner("pdm-closed", options).params.simulate == "det"
    with pytest.raises(ValueError, match="does not take"):
        check_names("idm", "ilqr", "det", options=planner_options("idm", params={"simulate": "det"}))
    run = CliRunner().invoke(app, ["benchmark", "--planner", "pdm-closed", "--controller", "ilqr", "--planner-param", "simulate=truck",
                                   "--out", str(tmp_path / "run")])
    assert run.exit_code != 0 and "simulate must be bicycle or det" in run.output
