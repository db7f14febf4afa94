/* The kernels on floating-point data, for one REAL (included twice by kernels.h: float, double). */

/* nutruck/kernels.c, for nutruck._kernels: torch.linalg.norm of 2-vectors in C, plain (fused = 0) or with the sum
   fused into an fma (fused = 1), for the probe of how torch computes it; 1 when no element of p[0:n] is Inf/NaN */
void KN(norm2)(int64_t n, const REAL *xy, int fused, REAL *out);
int KN(all_finite)(const REAL *p, int64_t n);

#include "pip_kernel.h"
#include "metrics/box_kernels.h"
#include "metrics/lane_kernels.h"
#include "agents/idm_kernels.h"
#include "planning/idm_kernel.h"
#include "planning/pdm/pdm_kernels.h"
#include "vehicle/det_kernel.h"
#include "learning/reward_kernel.h"
