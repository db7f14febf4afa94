# The trajectory planners' parameters, one section per planner (and vehicle); every entry is {value, unit, note}.
# Each planner's section is its own: `idm` / `idm-truck` belong to nutruck/planning/idm.py.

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
