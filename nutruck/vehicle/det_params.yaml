# Parameters of the distributed electric-drive truck (DET) of nuTruck.
# Every entry is {value, unit, note}.  `paper` marks the configuration table of the nuTruck paper
# (Sec. IV, "The configuration in the nuTruck simulation"); everything else is a choice documented in
# docs/vehicle_model.md.  Load with nutruck.vehicle.params.load_params(path).
#
# Frames and signs: vehicle frame x forward, y left, z up; yaw counter-clockwise positive.
# Wheels: 1 front-left, 2 front-right, 3 middle-left, 4 middle-right, 5 rear-left, 6 rear-right.

# --- paper, configuration table ---------------------------------------------------------------
mass:            {value: 10510.0,   unit: kg,       note: "paper m (total: sprung, unsprung, payload)"}
yaw_inertia:     {value: 66090.0,   unit: kg*m^2,   note: "paper I_z"}
pacejka_B:       {value: 6.876,     unit: 1/rad,    note: "paper B (stiffness factor)"}
pacejka_C:       {value: 1.600,     unit: "-",      note: "paper C (shape factor)"}
pacejka_D:       {value: 12712.300, unit: N,        note: "paper D (peak cornering force per tyre)"}
pacejka_E:       {value: -0.2998,   unit: "-",      note: "paper E (curvature factor)"}
pacejka_Sh:      {value: -0.00001,  unit: rad,      note: "paper S_h (horizontal shift)"}
pacejka_Sv:      {value: 1.400,     unit: N,        note: "paper S_v (vertical shift)"}
ltr_max:         {value: 0.900,     unit: "-",      note: "paper s_max: LTR above it is a rollover event"}
wheel_radius:    {value: 0.510,     unit: m,        note: "paper R"}
rolling_resistance: {value: 0.004,  unit: "-",      note: "paper C_r"}
air_density:     {value: 1.206,     unit: kg/m^3,   note: "paper rho"}
drag_coefficient: {value: 0.560,    unit: "-",      note: "paper C_d"}
frontal_area:    {value: 10.000,    unit: m^2,      note: "paper A"}
cog_height:      {value: 1.500,     unit: m,        note: "paper h"}
track_width:     {value: 2.030,     unit: m,        note: "paper w"}
gravity:         {value: 9.81,      unit: m/s^2,    note: "standard gravity"}

# --- geometry (paper: 8.0 m x 2.5 m, three axles; positions are our choice) ------------------
length:          {value: 8.0,       unit: m,        note: "paper, body length"}
width:           {value: 2.5,       unit: m,        note: "paper, body width"}
height:          {value: 3.4,       unit: m,        note: "choice: box van height (footprint only, not used by the dynamics)"}
axle_x:          {value: [2.25, -0.25, -2.75], unit: m, note: "choice: front, middle, rear axle ahead of the CoG; axles evenly spaced 2.5 m, 1.5 m overhangs"}
cog_to_center:   {value: -0.25,     unit: m,        note: "choice: box centre = CoG + cog_to_center * heading (centre 0.25 m behind the CoG)"}

# --- vertical loads ---------------------------------------------------------------------------
axle_stiffness:  {value: [1.0, 1.0, 1.0], unit: "-", note: "choice: relative vertical axle stiffness; static loads and pitch transfer of a rigid frame on these springs"}
roll_share:      {value: [0.333333333333, 0.333333333333, 0.333333333334], unit: "-", note: "choice: share of the lateral load transfer per axle (equal roll stiffness)"}

# --- actuators --------------------------------------------------------------------------------
torque_drive_max: {value: 2000.0,   unit: N*m,      note: "choice: peak drive torque per wheel (about 2.2 m/s^2 with six wheels)"}
torque_brake_max: {value: 5000.0,   unit: N*m,      note: "choice: peak braking torque per wheel, as a negative torque (about 5.6 m/s^2)"}
steer_max:       {value: 1.5707963267948966, unit: rad, note: "paper: delta in [-pi/2, pi/2]"}
steer_rate_max:  {value: 0.6,       unit: rad/s,    note: "choice: steer-by-wire wheel actuator slew rate, applied to the 10 Hz command"}

# --- integration ------------------------------------------------------------------------------
dt:              {value: 0.01,      unit: s,        note: "forward-Euler substep (100 Hz)"}
substeps:        {value: 10,        unit: "-",      note: "substeps per 10 Hz control interval"}
control_interp:  {value: linear,    unit: "-",      note: "linear: ramp u_prev -> u_next over the interval (first-order hold); zoh: hold u_next"}
allow_reverse:   {value: false,     unit: "-",      note: "false: no reverse gear, vx >= 0 after every step; true lifts only that projection (negative torque stays a brake: reverse driving is not modelled)"}
slip_speed_floor: {value: null,     unit: m/s,      note: "null: computed from the Euler stability bound (docs/vehicle_model.md); a number overrides"}
friction_speed:  {value: null,     unit: m/s,      note: "null: computed from the Euler stability bound; below it brakes and rolling resistance fade linearly (regularised Coulomb friction)"}
