/* The C kernel of nutruck/vehicle/linearize.py: linearize_interval for a batch, one sample at a time through
 * det_interval (det_interval.h, the transcription of the torch code).
 *
 * Arguments: nb samples; S substeps; nk action components; st (nb, 6); ap, an (nb, nk) the previous and next
 * actions; basis (12, nk); k (49) the model constants (DETModel._flat_consts); dt; ramp; allow_rev.
 * Outputs: o_state (nb, 6); o_phi (nb, 6, 6 + 2 nk) = d state' / d (state, ap, an); o_ratio (nb, S) the signed
 * load-transfer ratio at each substep; o_dratio (nb, S, 6 + 2 nk) its gradient.
 */
#include "kernels.h"
#include "vehicle/det_interval.h"

void det_linearize_f64(int64_t nb, int S, int nk, const double* st, const double* ap, const double* an, const double* basis,
                       const double* k, double dt, int ramp, int allow_rev, double* o_state, double* o_phi,
                       double* o_ratio, double* o_dratio) {
  const det_ctx c = {k, basis, nk, S, ramp, allow_rev, dt};
  const int ND = 6 + 2 * nk;
  double phi[6][DET_MAXD];
  for (int64_t b = 0; b < nb; b++) {
    det_interval(&c, st + b * 6, ap + b * nk, an + b * nk, o_state + b * 6, o_ratio + b * S, phi, o_dratio + (size_t)b * S * ND);
    for (int i = 0; i < 6; i++) memcpy(o_phi + ((size_t)b * 6 + i) * ND, phi[i], sizeof(double) * ND);
  }
}
