# The trajectory planners' parameters, one section per planner (and vehicle); every entry is {value, unit, note}.
# Each planner's section is its own: `idm` / `idm-truck` belong to nutruck/planning/idm.py, `pdm-closed` to
# nutruck/planning/pdm/.

# nuPlan's IDM planner with the devkit's idm_planner.yaml (the car, --vehicle car)
idm:
  target_velocity:        {value: 10.0, unit: m/s,   note: "nuPlan: free-road speed where the first route lane has no speed limit; the planner then takes max(limit, ego speed)"}
  min_gap_to_lead_agent:  {value: 1.0,  unit: m,     note: "nuPlan: IDM s0"}
  headway_time:           {value: 1.5,  unit: s,     note: "nuPlan: IDM T"}
  accel_max:              {value: 1.0,  unit: m/s^2, note: "nuPlan: IDM a"}
  decel_max:              {value: 3.0,  unit: m/s^2, note: "nuPlan: IDM b"}
  planned_trajectory_samples: {value: 16, unit: "-", note: "nuPlan: IDM steps"}
  planned_trajectory_sample_interval: {value: 0.5, unit: s, note: "nuPlan: one IDM step (16 x 0.5 = 8 s)"}
  occupancy_map_radius:   {value: 40.0, unit: m,     note: "nuPlan: objects farther from the ego centre are ignored"}
  exponent:               {value: 4.0,  unit: "-",   note: "nuPlan's IDMPolicy: acceleration exponent delta (hard-coded there)"}

# the same planner for the truck (--vehicle det): the truck's footprint comes from the simulation; the IDM values
# are the ones tools/tune_idm.py chose (docs/planning.md, "## IDM")
idm-truck:
  target_velocity:        {value: 10.0, unit: m/s,   note: "tuned (tools/tune_idm.py; as nuPlan: 8 scored lower)"}
  min_gap_to_lead_agent:  {value: 2.0,  unit: m,     note: "tuned (nuPlan 1.0): the truck stops 2 m behind"}
  headway_time:           {value: 2.0,  unit: s,     note: "tuned (nuPlan 1.5)"}
  accel_max:              {value: 1.0,  unit: m/s^2, note: "tuned (as nuPlan: 0.7 scored lower)"}
  decel_max:              {value: 3.0,  unit: m/s^2, note: "tuned (as nuPlan: 2.0 scored lower)"}
  planned_trajectory_samples: {value: 16, unit: "-", note: "as nuPlan"}
  planned_trajectory_sample_interval: {value: 0.5, unit: s, note: "as nuPlan"}
  occupancy_map_radius:   {value: 40.0, unit: m,     note: "as nuPlan"}
  exponent:               {value: 4.0,  unit: "-",   note: "as nuPlan"}

pdm-closed:
  # tuplan_garage pdm_closed_planner.yaml and its modules' defaults (reference nuplan-evaluation.md section 5)
  trajectory_poses: {value: 80, unit: "", note: "output poses at 0.1 s (8 s)"}
  proposal_poses: {value: 40, unit: "", note: "simulated and scored poses at 0.1 s (4 s)"}
  speed_limit_fraction: {value: [0.2, 0.4, 0.6, 0.8, 1.0], unit: "", note: "one IDM policy per fraction of the start lane's speed limit"}
  fallback_target_velocity: {value: 15.0, unit: m/s, note: "speed limit where the lane has none"}
  min_gap_to_lead_agent: {value: 1.0, unit: m, note: IDM}
  headway_time: {value: 1.5, unit: s, note: IDM}
  accel_max: {value: 1.5, unit: m/s^2, note: IDM}
  decel_max: {value: 3.0, unit: m/s^2, note: IDM}
  acceleration_exponent: {value: 10, unit: "", note: "hard-coded in batch_idm_policy.py"}
  lateral_offsets: {value: [-1.0, 1.0], unit: m, note: "paths beside the centreline (left positive)"}
  map_radius: {value: 50.0, unit: m, note: "objects within this of the ego centre"}
  leading_agent_update_rate: {value: 2, unit: steps, note: "leading agent searched every 2nd step, copied otherwise"}
  observation_sample_res: {value: 2, unit: steps, note: "forecast occupancy every 0.2 s"}
  max_vehicles: {value: 50, unit: "", note: "nearest vehicles kept"}
  max_pedestrians: {value: 25, unit: "", note: ""}
  max_bicycles: {value: 10, unit: "", note: ""}
  max_static: {value: 50, unit: "", note: "nearest static objects kept"}
  search_depth: {value: 30, unit: roadblocks, note: "Dijkstra target: the last route roadblock of this window"}
  route_search_depth_backward: {value: 15, unit: roadblocks, note: "route correction"}
  route_search_depth_forward: {value: 30, unit: roadblocks, note: "route correction"}
  brake_time_to_collision: {value: 2.0, unit: s, note: "emergency brake when the best proposal collides (at fault) this soon"}
  brake_max_ego_speed: {value: 5.0, unit: m/s, note: "... and the ego is at most this fast"}
  brake_max_long_accel: {value: 2.40, unit: m/s^2, note: ""}
  brake_min_long_accel: {value: -4.05, unit: m/s^2, note: ""}
  simulate: {value: bicycle, unit: "", note: "proposals simulated with nuPlan's LQR + kinematic bicycle (bicycle, the paper's) or with the DET and det_controller (det, the truck only)"}
  det_controller: {value: ilqr, unit: "", note: "the tracking controller of simulate: det (ilqr or ilqr-s)"}
