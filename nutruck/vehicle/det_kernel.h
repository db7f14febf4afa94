/* nutruck/vehicle/det_kernel.c: the fused control interval of DETModel.advance, for one REAL (see nutruck/kernels.h). */

/* n trucks through `substeps` Euler substeps: state (n, 6), commands u_prev / u_next (n, 12), the model's 49
   constants (DETModel._flat_consts) -> states (n, S, 6), ltr (n, S), fz (n, S, 6), accel (n, S, 2) */
typedef struct {
  int64_t n;
  int substeps, ramp, allow_reverse;
  REAL dt;
  const REAL *state, *u_prev, *u_next;
  const double *consts;
  REAL *states, *ltr, *fz, *accel;
} KN(det_interval);

void KN(det_advance)(const KN(det_interval) *a);

/* the actuator limits of DETModel.clip_controls on n commands (n, 12): torque clamp, steering rate and range */
void KN(det_clip)(int64_t n, const REAL *u_prev, const REAL *u_next, REAL *out, REAL torque_min, REAL torque_max,
                  REAL steer_step, REAL steer_max);
