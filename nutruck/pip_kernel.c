/* The point/polygon tests of nutruck.geometry on CPU: the even-odd point-in-polygon test of
 * points_in_polygons_sparse and points_polygon_boundary_distance (wrappers: nutruck/_pip_kernel.py).
 *
 * Each is a transcription of the torch code's rule, float operation for float operation, so that the results are
 * bit-identical: the ring closed at its last valid vertex (the next vertex of q is q + 1 while that is below the
 * ring's number of valid vertices, else 0), the crossing test
 * ((y0 > py) != (y1 > py)) & (px < slope * (py - y0) + x0) with slope = (x1 - x0) / dy, and the same candidate
 * filters (runs of `piece` points, closed bounding boxes, groups of `group` edges with their y-range and x-reach,
 * padding vertices included as the torch code builds them), which also decide the result in the last bit where a
 * point lies on an edge.  Minima and maxima keep a NaN once met, as torch's do.  The distance takes the vector
 * norm the way torch computes torch.linalg.norm of a contiguous (..., 2) tensor on this machine (`fused`).
 *
 * Exact IEEE flags (setup.py).  Written once for REAL; the end of the first part compiles it for float and double
 * by including this file again with REAL defined. */
#ifndef REAL

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "kernels.h"

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "pip_kernel.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "pip_kernel.c"

#else /* REAL */

/* a minimum / maximum that keeps a NaN once met (torch's amin, amax, minimum, maximum) */
static inline REAL KN(pip_lo)(REAL a, REAL b) { return (a < b || a != a) ? a : b; }
static inline REAL KN(pip_hi)(REAL a, REAL b) { return (a > b || a != a) ? a : b; }

/* rows [b0, b1) of the (B, M, G) result (nutruck/pip_kernel.h); bounds (B, G, 4) or NULL (computed over the valid vertices), mask (B, M)
   or NULL.  Per row: polygon bounds first, a polygon's edge groups when it is first a candidate; per run of
   `piece` points the polygons whose box meets the run's box, then each point of the run.  Returns 1 when out
   of memory (nothing written), else 0. */
int KN(pip)(const KN(pip_args) *a, int64_t b0, int64_t b1) {
  const REAL *pts = a->points, *poly = a->polygons, *bounds = a->bounds;
  const uint8_t *mask = a->mask, *valid = a->valid;
  const long B = a->B, M = a->M, G = a->G, Q = a->Q, piece = a->piece, E = a->group;
  uint8_t *out = a->out;
  (void)B;
  const REAL inf = (REAL)INFINITY;
  long C = (Q + E - 1) / E;
  /* per polygon: bounds (4), then per kept group its box (y-min, y-max, x-reach) and its E edges (x0, y0, y1,
     slope; padding gives degenerate edges, never crossed) */
  long W = 3 + 4 * E;
  REAL* bnd = (REAL*)malloc(sizeof(REAL) * (size_t)(G * 4 + G * C * W + 1));
  REAL* grp = bnd + G * 4;
  long* ng = (long*)malloc(sizeof(long) * (size_t)(G * 2 + 1));  /* kept groups, -1 until built */
  long* cand = ng + G;
  if (!bnd || !ng) {
    free(bnd);
    free(ng);
    return 1;
  }
  for (long b = b0; b < b1; b++) {
    const REAL* P = pts + b * M * 2;
    const uint8_t* pm = mask ? mask + b * M : 0;
    int any = 0;
    for (long m = 0; m < M && !any; m++) any = pm ? pm[m] : 1;
    if (!any) {
      memset(out + b * M * G, 0, (size_t)(M * G));
      continue;
    }
    for (long g = 0; g < G; g++) {
      REAL* bb = bnd + g * 4;
      ng[g] = -1;
      if (bounds) {
        const REAL* s = bounds + (b * G + g) * 4;
        bb[0] = s[0]; bb[1] = s[1]; bb[2] = s[2]; bb[3] = s[3];
        continue;
      }
      const REAL* v = poly + (b * G + g) * Q * 2;
      const uint8_t* ok = valid + (b * G + g) * Q;
      REAL xl = inf, yl = inf, xh = -inf, yh = -inf;
      for (long q = 0; q < Q; q++) {
        if (!ok[q]) {
          unsigned long long w8;  /* skip padding eight flags at a time */
          while (q + 9 <= Q && (memcpy(&w8, ok + q + 1, 8), w8 == 0)) q += 8;
          continue;
        }
        xl = KN(pip_lo)(xl, v[2 * q]); yl = KN(pip_lo)(yl, v[2 * q + 1]);
        xh = KN(pip_hi)(xh, v[2 * q]); yh = KN(pip_hi)(yh, v[2 * q + 1]);
      }
      bb[0] = xl; bb[1] = yl; bb[2] = xh; bb[3] = yh;
    }
    for (long i0 = 0; i0 < M; i0 += piece) {
      long i1 = i0 + piece < M ? i0 + piece : M;
      REAL rxl = inf, ryl = inf, rxh = -inf, ryh = -inf;
      for (long i = i0; i < i1; i++) {
        if (pm && !pm[i]) continue;
        rxl = KN(pip_lo)(rxl, P[2 * i]); ryl = KN(pip_lo)(ryl, P[2 * i + 1]);
        rxh = KN(pip_hi)(rxh, P[2 * i]); ryh = KN(pip_hi)(ryh, P[2 * i + 1]);
      }
      long nc = 0;
      for (long g = 0; g < G; g++) {
        const REAL* bb = bnd + g * 4;
        if (rxl <= bb[2] && rxh >= bb[0] && ryl <= bb[3] && ryh >= bb[1]) cand[nc++] = g;
      }
      for (long j = 0; j < nc; j++) {
        long g = cand[j];
        if (ng[g] >= 0) continue;
        /* the groups of E edges holding a valid vertex, built as the torch code builds them: a padding
           vertex gives a degenerate edge at its own place, a column past Q one at the origin, and the
           group's box spans them too */
        const REAL* v = poly + (b * G + g) * Q * 2;
        const uint8_t* ok = valid + (b * G + g) * Q;
        long n = 0, k = 0;
        for (long q = 0; q < Q; q++) n += ok[q];
        if (n < 1) n = 1;
        for (long c = 0; c < C; c++) {
          int has = 0;
          for (long e = c * E; e < c * E + E && e < Q; e++) has |= ok[e];
          if (!has) continue;
          REAL* gr = grp + (g * C + k) * W;
          REAL *ex0 = gr + 3, *ey0 = ex0 + E, *ey1 = ey0 + E, *esl = ey1 + E;
          REAL yl = inf, yh = -inf, xh = -inf;
          for (long j = 0; j < E; j++) {
            long e = c * E + j;
            REAL x0 = 0, y0 = 0, x1, y1;
            if (e < Q) { x0 = v[2 * e]; y0 = v[2 * e + 1]; }
            x1 = x0; y1 = y0;
            if (e < Q && ok[e]) {
              long nx = e + 1 < n ? e + 1 : 0;
              if (nx > Q - 1) nx = Q - 1;
              x1 = v[2 * nx]; y1 = v[2 * nx + 1];
            }
            yl = KN(pip_lo)(yl, KN(pip_lo)(y0, y1)); yh = KN(pip_hi)(yh, KN(pip_hi)(y0, y1)); xh = KN(pip_hi)(xh, KN(pip_hi)(x0, x1));
            REAL dy = y1 - y0;
            REAL ady = dy < 0 ? -dy : dy;
            if (ady < (REAL)1e-12) dy = (REAL)1e-12;
            ex0[j] = x0; ey0[j] = y0; ey1[j] = y1; esl[j] = (x1 - x0) / dy;
          }
          gr[0] = yl; gr[1] = yh; gr[2] = xh;
          k++;
        }
        ng[g] = k;
      }
      for (long i = i0; i < i1; i++) {
        uint8_t* o = out + (b * M + i) * G;
        memset(o, 0, (size_t)G);  /* the whole result is written in order, cheaper than scattered stores */
        if (pm && !pm[i]) continue;
        REAL px = P[2 * i], py = P[2 * i + 1];
        for (long j = 0; j < nc; j++) {
          long g = cand[j];
          const REAL* bb = bnd + g * 4;
          if (!(px >= bb[0] && px <= bb[2] && py >= bb[1] && py <= bb[3])) continue;
          int cnt = 0;
          for (long k = 0; k < ng[g]; k++) {
            const REAL* gr = grp + (g * C + k) * W;
            if (!(gr[0] <= py && gr[1] > py && gr[2] > px)) continue;
            const REAL *ex0 = gr + 3, *ey0 = ex0 + E, *ey1 = ey0 + E, *esl = ey1 + E;
            for (long e = 0; e < E; e++)
              cnt += ((ey0[e] > py) != (ey1[e] > py)) & (px < esl[e] * (py - ey0[e]) + ex0[e]);
          }
          o[g] = (uint8_t)(cnt & 1);
        }
      }
    }
  }
  free(bnd);
  free(ng);
  return 0;
}

static inline REAL KN(pip_norm)(REAL x, REAL y, int fused) { return fused ? MATH(sqrt)(MATH(fma)(y, y, x * x)) : MATH(sqrt)(x * x + y * y); }

/* rows [n0, n1) of the (N, M, G) distances from points (N, M, 2) to the boundaries of rings (N, G, Q, 2) */
void KN(pip_dist)(const KN(pip_dist_args) *a, int64_t n0, int64_t n1) {
  const REAL *pts = a->points, *poly = a->polygons;
  const uint8_t *valid = a->valid;
  const long M = a->M, G = a->G, Q = a->Q;
  const int fused = a->fused;
  REAL *out = a->out;
  for (long r = n0; r < n1; r++) {
    for (long g = 0; g < G; g++) {
      const REAL* v = poly + (r * G + g) * Q * 2;
      const uint8_t* ok = valid + (r * G + g) * Q;
      long n = 0;
      for (long q = 0; q < Q; q++) n += ok[q];
      if (n < 1) n = 1;
      for (long m = 0; m < M; m++) {
        REAL px = pts[(r * M + m) * 2], py = pts[(r * M + m) * 2 + 1];
        REAL best = (REAL)INFINITY;
        for (long q = 0; q < Q; q++) {
          if (!ok[q]) continue;
          long nx = q + 1 < n ? q + 1 : 0;
          if (nx > Q - 1) nx = Q - 1;
          REAL ax = v[2 * q], ay = v[2 * q + 1];
          REAL dx = v[2 * nx] - ax, dy = v[2 * nx + 1] - ay;
          REAL rx = px - ax, ry = py - ay;
          REAL den = dx * dx + dy * dy;
          if (den < (REAL)1e-12) den = (REAL)1e-12;
          REAL t = (rx * dx + ry * dy) / den;
          if (t < 0) t = 0;
          if (t > 1) t = 1;
          best = KN(pip_lo)(best, KN(pip_norm)(rx - t * dx, ry - t * dy, fused));
        }
        out[(r * M + m) * G + g] = best;
      }
    }
  }
}

#endif /* REAL */
