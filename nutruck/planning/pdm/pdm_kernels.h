/* nutruck/planning/pdm/pdm_kernels.c: PDM-Closed's costly stages on CPU, for one REAL (see
   nutruck/kernels.h); wrappers in nutruck/planning/pdm/_pdm_kernels.py. */

/* the corridor test of the leading-agent search (proposals.Unroll._box_corridor_all and _corridor_meets): every
   (b, k, o, s) of rows [b0, b1) whose object centre lies in its path window's bounding box grown by grow, valid, at
   s = 0 or not still, and near the path, projected on the window (route.project_polyline) and tested against the
   corridor (Unroll._corridor_meets: the box within the half width of a segment of the sub-linestring pa-pb, exact
   but for libm's hypot, or overlapping a cap); up to cap of them listed: the flat index into (B, K, O, S), the arc
   length and whether it meets the corridor (1), does not (0) or lies within 1e-12 of the half width by libm's hypot
   (2: the caller decides with torch's); returns how many */
typedef struct {
  int64_t K, W, O, S;
  const REAL *wxy, *wcum;        /* (B, K, W, 2), (B, K, W): the path windows */
  const uint8_t *wvalid;         /* (B, K, W) */
  const REAL *lo, *hi;           /* (B, K, 2): the windows' bounding boxes */
  const REAL *grow;              /* (B, K, O): sqrt(2) x half width + the object's half diagonal */
  const REAL *center;            /* (B, O, S, 2) forecast centres */
  const uint8_t *valid, *still;  /* (B, O) */
  const REAL *pa, *pb;           /* (B, K, W - 1, 2): the sub-linestring's segments (Unroll._sub_line) */
  const uint8_t *seg_ok;         /* (B, K, W - 1) */
  const REAL *caps;              /* (B, K, 2, 4, 2): the square caps' corners */
  const uint8_t *caps_ok;        /* (B, K) */
  const REAL *half;              /* (B,) the corridor's half width */
  const REAL *obj_cos, *obj_sin; /* (B, O) cos, sin of the box heading (torch's) */
  const REAL *obj_len, *obj_wid; /* (B, O) */
  const REAL *obj_r;             /* (B, O) half diagonals */
  const REAL *obj_c;             /* (B, O, S, 4, 2) the forecast boxes' corners */
} KN(pdm_corridor_args);

int64_t KN(pdm_corridor)(const KN(pdm_corridor_args) *args, int64_t b0, int64_t b1, int64_t cap, int64_t *idx,
                         REAL *arc, uint8_t *meets);

/* the scorer's box pairs (scorer._pairs and the first overlapping slot per (b, n, o)): slot j of proposal n is its
   state slot_t[j] moved by ud * shift[j] (ud NULL: not moved) against object o at forecast sample slot_s[j];
   circle pre-check, then the separating-axis test (nutruck.geometry.boxes_overlap); first (B, N, O) of rows
   [b0, b1) is the first overlapping slot with ego_ok (NULL: every state), J without */
typedef struct {
  int64_t N, T, J, O, S;
  const REAL *ego_c, *ego_xy;     /* (B, N, T, 4, 2), (B, N, T, 2) */
  const REAL *ud;                 /* (B, N, T, 2) speed * unit(heading), or NULL */
  const REAL *shift;              /* (J,) s */
  const int64_t *slot_t, *slot_s; /* (J,) */
  const uint8_t *ego_ok;          /* (B, N, T), or NULL */
  const REAL *obj_c, *obj_xy;     /* (B, O, S, 4, 2), (B, O, S, 2) */
  const REAL *ego_r, *obj_r;      /* (B,), (B, O) */
  const uint8_t *obj_valid;       /* (B, O) */
  int64_t *first;                 /* (B, N, O) out */
} KN(pdm_pairs_args);

void KN(pdm_pairs)(const KN(pdm_pairs_args) *args, int64_t b0, int64_t b1);

/* the leading-agent search of proposals.Unroll.leaders for its objects (not the red lights): for each row r of
   scenario b in [b0, b1), on path path[b, r] at progress prog[b, r], the objects in that path's corridor at the
   occupancy sample (inside, s of proposals.Unroll._box_corridor_all) whose centre lies ahead; of those within the
   bound of the nearest centre, the least ego-box to object-box distance (geometry.polygons_distance, 0 where
   boxes_overlap) and the first object with it (dmin inf and arg 0 without) */
typedef struct {
  int64_t K, n, O, S, sample;
  const int64_t *path;            /* (B, n) */
  const REAL *prog;               /* (B, n) */
  const REAL *center, *ego_c;     /* (B, n, 2), (B, n, 4, 2) the ego box of each row */
  const REAL *ego_r;              /* (B,) */
  const uint8_t *inside;          /* (B, K, O, S) */
  const REAL *s;                  /* (B, K, O, S) */
  const REAL *obj_xy, *obj_c;     /* (B, O, S, 2), (B, O, S, 4, 2) */
  const REAL *obj_r;              /* (B, O) */
  REAL *dmin;                     /* (B, n) out */
  int64_t *arg;                   /* (B, n) out */
} KN(pdm_leaders_args);

void KN(pdm_leaders)(const KN(pdm_leaders_args) *args, int64_t b0, int64_t b1);

/* the proposals' simulation (simulation.simulate after its profile fit): for rows [r0, r1) of the flat proposals,
   M steps of control.lqr.lqr_feedback (tracking horizon H, the profiles fitted once per proposal) and
   vehicle.bicycle.KinematicBicycle.step from state0; the transcendental functions are libm's (torch's own differ
   in the last bit now and then), the rest in torch's order */
typedef struct {
  int64_t M, H, wrap;
  const REAL *poses;              /* (R, M + 1, 3) rear-axle poses */
  const REAL *v_prof, *k_prof;    /* (R, M) the fitted profiles, or (minv set) fitted here */
  const REAL *minv;               /* (M, M) the speed fit's inverse (control.lqr.velocity_system), or NULL */
  REAL cr_pen, init_pen;          /* the curvature fit's penalties */
  const REAL *state0;             /* (R, 6) */
  REAL *states;                   /* (R, M + 1, 6) out */
  REAL dt, q_lon, r_lon, q_lat[3], r_lat, stop_v, stop_gain, wheelbase;  /* LQRParams */
  REAL bdt, tau_accel, tau_steer, bike_wheelbase, max_steer;             /* the bicycle, its step */
} KN(pdm_simulate_args);

void KN(pdm_simulate)(const KN(pdm_simulate_args) *args, int64_t r0, int64_t r1);

/* the scorer's ego areas from the point-in-lane tests (scorer.ego_areas): inside (R, 5, L) of the 4 corners and
   the centre of each state r = b T + t in the L lanes near scenario b, ok (B, L) the lanes that exist, route (B, L)
   the route lanes among them; rows [r0, r1) of MULTIPLE_LANES, NON_DRIVABLE, ONCOMING (R,) */
typedef struct {
  int64_t T, L;                   /* states per scenario (N x T1), lanes */
  const uint8_t *inside, *ok, *route;
  uint8_t *multiple, *nondrivable, *oncoming;
  const REAL *unused;             /* keeps the REAL variants apart */
} KN(pdm_areas_args);

void KN(pdm_areas)(const KN(pdm_areas_args) *args, int64_t r0, int64_t r1);

/* route.Paths.project (route.project_polyline) on paths k0 .. k0 + Kp - 1 of xyh (B, K, P, 3), cum, valid (B, K, P):
   points (B, Kp, M, 2) of rows [b0, b1) -> arc, the squared distance, the side (its sign: the lateral's) and the
   nearest segment's dx, dy (B, Kp, M); the square root is left to torch (torch.sqrt is not libm's); only the points
   of mask (B, Kp, M) (NULL: every point), NaN elsewhere */
typedef struct {
  int64_t K, k0, Kp, P, M;
  const REAL *xyh, *cum;
  const uint8_t *valid;
  const REAL *points;
  const uint8_t *mask;
  REAL *arc, *dist2, *side, *sdx, *sdy;
} KN(pdm_project_args);

void KN(pdm_project)(const KN(pdm_project_args) *args, int64_t b0, int64_t b1);

/* route.Paths.interpolate: the poses (B, K, M, 3) at arc lengths s (B, K, M) of rows [b0, b1) on the paths xyh
   (B, K, P, 3), cum (B, K, P), length (B, K): s clipped to [1e-5, length], the segment by torch.searchsorted (right),
   linear in x, y and heading, the heading wrapped (torch.remainder) */
typedef struct {
  int64_t K, P, M;
  const REAL *xyh, *cum, *length, *s;
  REAL *out;
} KN(pdm_interpolate_args);

void KN(pdm_interpolate)(const KN(pdm_interpolate_args) *args, int64_t b0, int64_t b1);

/* one IDM step of proposals.Unroll.idm for the proposals n = rows[b, r] (rows NULL: every n) of scenarios [b0, b1)
   (on path n / Np), to t: progress, speed (B, N, T1) and the pose (B, N, T1, 3) at t from t - 1 and the leader lead
   (B, N, T1, 3) at t, the target speed's term pw = (v / v0)^exponent (B, n) from torch (its pow is not libm's);
   the pose by route.Paths.interpolate on xyh (B, K, P, 3), cum (B, K, P), length (B, K) */
typedef struct {
  int64_t K, P, N, T1, t, Np, n;
  const int64_t *rows;            /* (B, n), or NULL */
  REAL *progress, *speed, *poses;
  const REAL *lead, *pw, *xyh, *cum, *length;
  REAL g0, headway, denom, a_max, b_max;  /* denom = 2 sqrt(a_max b_max), Python's */
} KN(pdm_idm_args);

void KN(pdm_idm)(const KN(pdm_idm_args) *args, int64_t b0, int64_t b1);
