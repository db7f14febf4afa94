/* nutruck/planning/idm_kernel.c: one step of nuPlan's IDM planner (nutruck.planning.idm.IDMPlanner.plan) on CPU, for
   one REAL (see nutruck/kernels.h), scenarios [b0, b1): the observation is REAL (the batch's dtype), the path and
   everything computed float64, as the torch code computes it; the plan comes out in REAL. */
typedef struct {
  int64_t M, N, A, R, Q, steps, horizon, window;  /* path vertices, polyline vertices, agent slots, red polygons and
                                                     their vertices, IDM steps, output poses, coarse-filter points */
  /* the path (Route, float64) */
  const double *route_s, *route_xy, *route_h;  /* (B, M), (B, M, 2), (B, M): progress, centre, unwrapped heading */
  const double *end, *v0;                      /* (B,) path end, target velocity */
  const double *line_xy, *line_seg, *line_cum; /* (B, N, 2) the full polyline, (B, N - 1) x 2 its pieces' lengths and
                                                  the progress at their starts (project_on_paths') */
  /* the observation (REAL), views of the engine's tensors: each with its strides (elements) over the scenarios and
     the agents, a point's or a size's components adjacent */
  const REAL *ego_xy, *ego_h, *ego_vel, *ego_size, *rear;  /* (B, 2), (B,), (B, 2), (B, 3), (B,) rear axle to centre */
  int64_t st_exy, st_eh, st_ev, st_es, st_rear;
  const REAL *a_xy, *a_h, *a_vel, *a_size;     /* (B, A, 2), (B, A), (B, A, 2), (B, A, 3) */
  const int64_t *a_type;                       /* (B, A) ObjectType, -1 padding */
  const uint8_t *a_valid;                      /* (B, A) */
  int64_t st_axy[2], st_ah[2], st_av[2], st_as[2], st_at[2], st_aval[2];
  const uint8_t *moving;                       /* (8,) whether ObjectType t is an agent (AGENT_TYPES) */
  const uint8_t *active;                       /* (B,) the scenarios still running (the others hold their pose) */
  /* the red connectors (float64, torch; R = 1 and rok 0 where none) */
  const double *r_lo, *r_hi, *poly;            /* (B, R) x 2 extents along the path, (B, R, Q, 2) polygons */
  const uint8_t *rok, *pvalid;                 /* (B, R), (B, R, Q) */
  double radius, window_back, window_spacing, box_ahead;  /* the obstacles' filter (m) */
  double interval, s0, headway, accel, decel, exponent, dt;
  double *s_now;     /* (B,) progress now: written by idmp_progress, read by idmp_plan */
  double *prog;      /* (B, steps + 1) out: progress of the planned states */
  double *anchor;    /* (B, 3) out: the state at the current progress (centre, wrapped heading) */
  REAL *plan;        /* (B, horizon, 3) out: the poses at t + 0.1 (j + 1) */
} KN(idmp_args);

/* the ego's progress now: its centre projected on the full polyline (project_on_paths) into s_now */
void KN(idmp_progress)(const KN(idmp_args) *args, int64_t b0, int64_t b1);
/* the obstacles' filter, the 16 IDM steps, the knots and their interpolation to 0.1 s */
void KN(idmp_plan)(const KN(idmp_args) *args, int64_t b0, int64_t b1);
