/* nutruck/vehicle/linearize_kernel.c: the DET linearised over one control interval (nutruck/vehicle/linearize.py),
   float64, for nb samples: st (nb, 6), ap / an (nb, nk) the previous and next actions, basis (12, nk), k (49) the
   model's constants (DETModel._flat_consts) -> o_state (nb, 6), o_phi (nb, 6, 6 + 2 nk) = d state' / d (state, ap,
   an), o_ratio (nb, S) the signed load-transfer ratio at each substep, o_dratio (nb, S, 6 + 2 nk) its gradient */
void det_linearize_f64(int64_t nb, int S, int nk, const double *st, const double *ap, const double *an, const double *basis,
                       const double *k, double dt, int ramp, int allow_rev, double *o_state, double *o_phi,
                       double *o_ratio, double *o_dratio);
