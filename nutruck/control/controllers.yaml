# The tracking controllers' parameters, one section per controller of nutruck.control.CONTROLLERS.
# Every entry is {value, unit, note}.  `nutruck benchmark --controller NAME --controller-param key=value`
# overrides one for a run (run.json records the values in use); docs/control.md explains the choices.

ilqr:
  horizon:          {value: 5,       unit: "steps of 0.1 s", note: "paper N"}
  terminal_factor:  {value: 5.0,     unit: "-",      note: "paper lambda: weight of the last tracking error"}
  q:                {value: [1.0, 1.0, 1.0, 5.0, 5.0, 50.0], unit: "s^2/m^2, s^2/m^2, s^2/rad^2, 1/m^2, 1/m^2, 1/rad^2",
                     note: "Q over the CoG state vx, vy, wz, px, py, psi (tuned: docs/control.md)"}
  r:                {value: [2.0e-7, 20.0, 20.0, 20.0], unit: "1/(N m)^2, 1/rad^2 x 3",
                     note: "R over the action change (torque, front, middle, rear steering) against the action in force"}
  q_ltr:            {value: 0.0,     unit: "-",      note: "Q_l on LTR^2 (iLQR-S only)"}
  q_violation:      {value: 0.0,     unit: "-",      note: "Q_v on (LTR - s_v)^2 above s_v (iLQR-S only)"}
  ltr_threshold:    {value: null,    unit: "-",      note: "s_v; null: the DET's s_max"}
  max_iterations:   {value: 4,       unit: "-",      note: "iteration budget per 0.1 s step"}
  tolerance:        {value: 1.0e-4,  unit: "-",      note: "relative cost decrease below which a scenario stops"}
  mu_init:          {value: 1.0e-6,  unit: "-",      note: "initial Levenberg-Marquardt regularisation, in units of action_scale"}
  action_scale:     {value: [1000.0, 0.1, 0.1, 0.1], unit: "N m, rad x 3", note: "typical action sizes: the regularisation's units"}
  steer_limit:      {value: 0.6,     unit: rad,      note: "the controller's bound on each steering angle (the actuator allows pi/2: with it the solver brakes by turning the front wheels across)"}

ilqr-s:
  horizon:          {value: 5,       unit: "steps of 0.1 s", note: "paper N"}
  terminal_factor:  {value: 5.0,     unit: "-",      note: "paper lambda"}
  q:                {value: [1.0, 1.0, 1.0, 5.0, 5.0, 50.0], unit: "as ilqr", note: "as ilqr"}
  r:                {value: [2.0e-7, 20.0, 20.0, 20.0], unit: "as ilqr", note: "as ilqr"}
  q_ltr:            {value: 0.0,     unit: "-",      note: "Q_l on LTR^2: 0, it delays the steering into a turn and raises the peak (docs/control.md)"}
  q_violation:      {value: 1.0e+4,  unit: "-",      note: "Q_v: a stiff one-sided barrier"}
  ltr_threshold:    {value: 0.8,     unit: "-",      note: "s_v = s_max - 0.1: the 0.5 s horizon needs a margin to keep the realised LTR below s_max"}
  max_iterations:   {value: 4,       unit: "-",      note: "as ilqr"}
  tolerance:        {value: 1.0e-4,  unit: "-",      note: "as ilqr"}
  mu_init:          {value: 1.0e-6,  unit: "-",      note: "as ilqr"}
  action_scale:     {value: [1000.0, 0.1, 0.1, 0.1], unit: "N m, rad x 3", note: "as ilqr"}
  steer_limit:      {value: 0.6,     unit: rad,      note: "as ilqr"}

lqr:
  q_longitudinal:   {value: 10.0,    unit: "-",      note: "nuPlan lqr_tracker.yaml: velocity"}
  r_longitudinal:   {value: 1.0,     unit: "-",      note: "nuPlan: acceleration"}
  q_lateral:        {value: [1.0, 10.0, 0.0], unit: "-", note: "nuPlan: lateral error, heading error, steering angle"}
  r_lateral:        {value: 1.0,     unit: "-",      note: "nuPlan: steering rate"}
  discretization_time: {value: 0.1,  unit: s,        note: "nuPlan"}
  tracking_horizon: {value: 10,      unit: steps,    note: "nuPlan (1 s)"}
  jerk_penalty:     {value: 1.0e-4,  unit: "-",      note: "nuPlan: speed-profile fit"}
  curvature_rate_penalty: {value: 1.0e-2, unit: "-", note: "nuPlan: curvature-profile fit"}
  initial_curvature_penalty: {value: 1.0e-10, unit: "-", note: "nuPlan INITIAL_CURVATURE_PENALTY"}
  stopping_proportional_gain: {value: 0.5, unit: 1/s, note: "nuPlan"}
  stopping_velocity: {value: 0.2,    unit: m/s,      note: "nuPlan"}
  wheelbase:        {value: 3.089,   unit: m,        note: "nuPlan: the Pacifica's (the yaml does not pass the vehicle)"}

pure-pursuit:
  lookahead_gain:   {value: 0.8,     unit: s,        note: "lookahead distance per speed"}
  lookahead_min:    {value: 4.0,     unit: m,        note: ""}
  lookahead_base:   {value: 3.0,     unit: m,        note: ""}
  lookahead_max:    {value: 20.0,    unit: m,        note: ""}
  kp:               {value: 2.0,     unit: 1/s,      note: "speed loop, proportional"}
  ki:               {value: 0.1,     unit: 1/s^2,    note: "speed loop, integral"}
  k_station:        {value: 1.0,     unit: 1/s,      note: "along-track position error to speed"}
  k_cross:          {value: 0.3,     unit: 1/(m^2 s), note: "cross-track integral gain k v / l_d^3, slower than pure pursuit; removes the tyres' steady understeer offset"}
  cross_integral_max: {value: 2.0,   unit: m s,      note: ""}
  integral_max:     {value: 2.0,     unit: m/s,      note: ""}
  accel_min:        {value: -5.0,    unit: m/s^2,    note: ""}
  accel_max:        {value: 2.0,     unit: m/s^2,    note: ""}
  jerk_max:         {value: 2.5,     unit: m/s^3,    note: "rate limit on the commanded acceleration (nuPlan's bound on the longitudinal jerk is 4.13): recorded plans' speeds are noisy"}
  speed_preview:    {value: 5,       unit: poses,    note: "planned poses averaged for the reference speed (0.5 s)"}
  stop_speed:       {value: 0.2,     unit: m/s,      note: ""}
