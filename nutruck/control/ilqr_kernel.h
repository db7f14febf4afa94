/* nutruck/control/ilqr_kernel.c: the iLQR of nutruck/control/ilqr.py (ILQRSolver.solve) per scenario, float64. */

typedef struct {
  int horizon, substeps, ramp, allow_rev, max_iterations, n_alpha;
  double dt, terminal_factor, q[6], r[4], reg[4], q_ltr, q_violation, ltr_max;
  double torque_brake_max, torque_drive_max, steer_step, steer_max;
  double tolerance, mu_init, mu_min, mu_max, mu_up, mu_down, armijo, alpha[8];
  double alt_below; /* m/s: the second guess (init2) is tried only where the truck is slower */
  const double *consts; /* 49: DETModel._flat_consts */
  const double *basis;  /* (12, 4): the A4 pattern */
} ilqr_config;

/* nb scenarios: s0 (nb, 6), a_cur (nb, 4), ref (nb, N, 6), init (nb, N, 4), init2 (nb, N, 4) or NULL (a second guess:
   the cheaper starts), first (nb) -> o_actions (nb, N, 4), o_cost (nb), o_iters (nb), o_states (nb, N + 1, 6),
   o_ratio (nb, N, S) */
void ilqr_solve_f64(int64_t nb, const ilqr_config *cfg, const double *s0, const double *a_cur, const double *ref,
                    const double *init, const double *init2, const uint8_t *first, double *o_actions, double *o_cost,
                    int64_t *o_iters, double *o_states, double *o_ratio);
