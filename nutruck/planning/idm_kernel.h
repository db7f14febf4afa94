/* nutruck/planning/idm_kernel.c: the 16 IDM steps of nuPlan's IDM planner (nutruck.planning.idm.IDMPlanner.plan) on
   CPU, for one REAL (see nutruck/kernels.h); scenarios [b0, b1). */
typedef struct {
  int64_t M, C, J, R, Q, steps;          /* path vertices, boxes, path pieces per box, red polygons, their vertices, IDM steps */
  const REAL *route_s, *route_xy, *route_h;  /* (B, M), (B, M, 2), (B, M): the path (progress, centre, unwrapped heading) */
  const REAL *end, *v0, *s_init, *v_init;    /* (B,) path end, target velocity, progress and speed now */
  const REAL *ego_xy, *ego_h, *length, *width;  /* (B, 2), (B,) x 3: the ego now */
  const REAL *o_xy, *o_h, *o_len, *o_wid, *o_speed;  /* (B, C, 2), (B, C) x 4: the boxes */
  const uint8_t *ok;                     /* (B, C) */
  const int64_t *jw;                     /* (B, J) the path pieces near the ego (indices) */
  const REAL *r_lo, *r_hi, *poly;        /* (B, R) x 2 extents along the path, (B, R, Q, 2) polygons */
  const uint8_t *rok, *pvalid;           /* (B, R), (B, R, Q) */
  REAL interval, s0, headway, accel, decel, exponent;
  REAL *prog;                            /* (B, steps + 1) out */
} KN(idmp_args);

void KN(idmp_plan)(const KN(idmp_args) *args, int64_t b0, int64_t b1);
