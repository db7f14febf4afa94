/* The collision and time-to-collision box tests of nutruck.learning.reward (see reward_kernel.h), called by its
 * _moving_collision and _ttc_fails on the pairs their distance rules list.  Faithful transcriptions, bit for bit, of
 * nutruck.geometry.box_corners + boxes_overlap and of nutruck.metrics.ttc.first_overlap_step (the box helpers of
 * nutruck/box_sat.h), in torch's order; the cos / sin of the object headings come from torch, as box_corners
 * computes them.  Exact IEEE flags (setup.py).  Written once for REAL; compiled for float and double by including
 * this file again with REAL defined.  No state: reads its inputs, ORs into hit. */
#ifndef REAL

#include <math.h>

#include "../kernels.h"

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "reward_kernel.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "reward_kernel.c"

#else /* REAL */

#include "../box_sat.h"

void KN(rw_boxes)(int64_t n, const int64_t *bi, const REAL *ego, const REAL *xy, const REAL *cs, const REAL *sn,
                  const REAL *size, const REAL *shift, int64_t steps, uint8_t *hit) {
  for (int64_t i = 0; i < n; i++) {
    const int64_t b = bi[i];
    if (hit[b]) continue; /* the answer is an OR per row */
    const REAL *eb = ego + 8 * b;
    REAL tb[8];
    KN(bk_corners)(xy[2 * i], xy[2 * i + 1], cs[i], sn[i], size[2 * i], size[2 * i + 1], tb);
    if (steps <= 0) {
      if (KN(bk_overlap)(eb, tb)) hit[b] = 1;
      continue;
    }
    /* first_overlap_step: the object's box moves by (j + 1) * shift; projections move linearly in j */
    REAL ax[8], elo[4], ehi[4], tlo[4], thi[4], ds[4];
    KN(bk_axes)(eb, ax);
    KN(bk_axes)(tb, ax + 4);
    const REAL shx = shift[2 * i], shy = shift[2 * i + 1];
    for (int m = 0; m < 4; m++) {
      KN(bk_project)(ax + 2 * m, eb, elo + m, ehi + m);
      KN(bk_project)(ax + 2 * m, tb, tlo + m, thi + m);
      ds[m] = ax[2 * m] * shx + ax[2 * m + 1] * shy;
    }
    for (int64_t j = 0; j < steps; j++) {
      const REAL nj = (REAL)(j + 1);
      int sep = 0;
      for (int m = 0; m < 4 && !sep; m++) {
        const REAL d = nj * ds[m];
        sep = (ehi[m] < tlo[m] + d) || (thi[m] + d < elo[m]);
      }
      if (!sep) {
        hit[b] = 1;
        break;
      }
    }
  }
}

#endif /* REAL */
