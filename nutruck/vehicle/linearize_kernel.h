/* The C kernel of nutruck/vehicle/linearize.py (see linearize_kernel.c). */
#ifndef NUTRUCK_LINEARIZE_KERNEL_H
#define NUTRUCK_LINEARIZE_KERNEL_H

void det_linearize_f64(long nb, int S, int nk, const double* st, const double* ap, const double* an, const double* basis,
                       const double* k, double dt, int ramp, int allow_rev, double* o_state, double* o_phi,
                       double* o_ratio, double* o_dratio);

#endif
