/* The 16 IDM steps of nuPlan's IDM planner (nutruck.planning.idm.IDMPlanner.plan) on CPU, scenario by scenario;
 * wrapper: nutruck/planning/_idm_kernel.py.
 *
 * A transcription of the torch loop of IDMPlanner.plan (its reference and fallback), equal to it up to rounding
 * (libm's cos / hypot against torch's vectorised ones): each box's distance to each path piece near the ego once
 * (the torch code's d_piece), then per step the trimmed path [s, s + v0 * 8 s] (clamped to
 * the path), each box's distance to it (the pieces strictly inside from the precomputed table, the cut first and
 * last pieces here), its distance to the footprint (separating axes, then the nearest corner of either), the red
 * connectors (their extent along the path, their polygon's distance to the footprint), the nearest hit (the first
 * box among equals, a red light only where strictly nearer), the free road, the IDM law and the Euler step; the
 * next footprint on the path.
 *
 * IEEE flags (setup.py).  Written once for REAL; compiled for float and double by including this file again. */
#ifndef REAL

#include <float.h>
#include <math.h>
#include <stdlib.h>

#include "../kernels.h"

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "idm_kernel.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "idm_kernel.c"

#else /* REAL */

static inline REAL KN(idmp_min)(REAL a, REAL b) { return b < a ? b : a; }
static inline REAL KN(idmp_max)(REAL a, REAL b) { return b > a ? b : a; }

/* index of the path piece holding progress q: searchsorted(s, q, right) - 1, clamped to [0, M - 2] */
static long KN(idmp_piece)(const REAL *s, long M, REAL q) {
  long lo = 0, hi = M;  /* first index with s[i] > q */
  while (lo < hi) {
    long mid = (lo + hi) / 2;
    if (s[mid] > q) hi = mid; else lo = mid + 1;
  }
  long j = lo - 1;
  if (j < 0) j = 0;
  if (j > M - 2) j = M - 2;
  return j;
}

/* the path's centre and heading at progress q, clamped to [0, end] (path_pose) */
static void KN(idmp_pose)(const REAL *s, const REAL *xy, const REAL *h, long M, REAL end, REAL q, REAL *x, REAL *y, REAL *hd) {
  q = KN(idmp_min)(KN(idmp_max)(q, (REAL)0), end);
  long i = KN(idmp_piece)(s, M, q);
  REAL ds = s[i + 1] - s[i];
  REAL w = (q - s[i]) / (ds > (REAL)1e-12 ? ds : (REAL)1e-12);
  w = w < (REAL)0 ? (REAL)0 : (w > (REAL)1 ? (REAL)1 : w);
  *x = xy[2 * i] + w * (xy[2 * i + 2] - xy[2 * i]);
  *y = xy[2 * i + 1] + w * (xy[2 * i + 3] - xy[2 * i + 1]);
  *hd = h[i] + w * (h[i + 1] - h[i]);
}

/* distance of a box (centre, heading, half length / width) to segment a-b (box_segment_distance) */
static REAL KN(idmp_box_seg)(REAL ox, REAL oy, REAL c, REAL sn, REAL hl, REAL hw, REAL ax, REAL ay, REAL bx, REAL by) {
  REAL px = (ax - ox) * c + (ay - oy) * sn, py = -(ax - ox) * sn + (ay - oy) * c;
  REAL qx = (bx - ox) * c + (by - oy) * sn, qy = -(bx - ox) * sn + (by - oy) * c;
  REAL dx = qx - px, dy = qy - py;
  int meet = KN(idmp_min)(px, qx) <= hl && KN(idmp_max)(px, qx) >= -hl && KN(idmp_min)(py, qy) <= hw &&
             KN(idmp_max)(py, qy) >= -hw && MATH(fabs)(px * -dy + py * dx) <= hl * MATH(fabs)(dy) + hw * MATH(fabs)(dx);
  if (meet) return (REAL)0;
  REAL d = MATH(hypot)(KN(idmp_max)(MATH(fabs)(px) - hl, (REAL)0), KN(idmp_max)(MATH(fabs)(py) - hw, (REAL)0));
  d = KN(idmp_min)(d, MATH(hypot)(KN(idmp_max)(MATH(fabs)(qx) - hl, (REAL)0), KN(idmp_max)(MATH(fabs)(qy) - hw, (REAL)0)));
  REAL dd = dx * dx + dy * dy;
  if (dd < (REAL)1e-18) dd = (REAL)1e-18;
  for (int k = 0; k < 4; k++) {
    REAL cx = (k & 1 ? -hl : hl), cy = (k & 2 ? -hw : hw);
    REAL t = ((cx - px) * dx + (cy - py) * dy) / dd;
    t = t < (REAL)0 ? (REAL)0 : (t > (REAL)1 ? (REAL)1 : t);
    d = KN(idmp_min)(d, MATH(hypot)(px + t * dx - cx, py + t * dy - cy));
  }
  return d;
}

/* the four corners of a box, counter-clockwise from front left (box_corners' order does not matter here) */
static void KN(idmp_corners)(REAL x, REAL y, REAL c, REAL s, REAL hl, REAL hw, REAL *out) {
  const REAL lx[4] = {hl, -hl, -hl, hl}, ly[4] = {hw, hw, -hw, -hw};
  for (int k = 0; k < 4; k++) {
    out[2 * k] = x + lx[k] * c - ly[k] * s;
    out[2 * k + 1] = y + lx[k] * s + ly[k] * c;
  }
}

/* distance of box a to box o, 0 where they overlap (box_box_distance) */
static REAL KN(idmp_box_box)(REAL ax, REAL ay, REAL ac, REAL as, REAL ahl, REAL ahw, REAL ox, REAL oy, REAL oc, REAL os, REAL ohl, REAL ohw) {
  REAL ca[8], co[8];
  KN(idmp_corners)(ax, ay, ac, as, ahl, ahw, ca);
  KN(idmp_corners)(ox, oy, oc, os, ohl, ohw, co);
  REAL axmin = INFINITY, axmax = -INFINITY, aymin = INFINITY, aymax = -INFINITY, d1 = INFINITY;
  REAL bxmin = INFINITY, bxmax = -INFINITY, bymin = INFINITY, bymax = -INFINITY, d2 = INFINITY;
  for (int k = 0; k < 4; k++) {
    REAL rx = ca[2 * k] - ox, ry = ca[2 * k + 1] - oy;
    REAL lx = rx * oc + ry * os, ly = -rx * os + ry * oc;
    axmin = KN(idmp_min)(axmin, lx); axmax = KN(idmp_max)(axmax, lx);
    aymin = KN(idmp_min)(aymin, ly); aymax = KN(idmp_max)(aymax, ly);
    d1 = KN(idmp_min)(d1, MATH(hypot)(KN(idmp_max)(MATH(fabs)(lx) - ohl, (REAL)0), KN(idmp_max)(MATH(fabs)(ly) - ohw, (REAL)0)));
    REAL qx = co[2 * k] - ax, qy = co[2 * k + 1] - ay;
    REAL mx = qx * ac + qy * as, my = -qx * as + qy * ac;
    bxmin = KN(idmp_min)(bxmin, mx); bxmax = KN(idmp_max)(bxmax, mx);
    bymin = KN(idmp_min)(bymin, my); bymax = KN(idmp_max)(bymax, my);
    d2 = KN(idmp_min)(d2, MATH(hypot)(KN(idmp_max)(MATH(fabs)(mx) - ahl, (REAL)0), KN(idmp_max)(MATH(fabs)(my) - ahw, (REAL)0)));
  }
  int separated = axmin > ohl || axmax < -ohl || aymin > ohw || aymax < -ohw || bxmin > ahl || bxmax < -ahl || bymin > ahw || bymax < -ahw;
  return separated ? KN(idmp_min)(d1, d2) : (REAL)0;
}

static REAL KN(idmp_point_seg)(REAL px, REAL py, REAL ax, REAL ay, REAL bx, REAL by) {
  REAL dx = bx - ax, dy = by - ay, dd = dx * dx + dy * dy;
  if (dd < (REAL)1e-18) dd = (REAL)1e-18;
  REAL t = ((px - ax) * dx + (py - ay) * dy) / dd;
  t = t < (REAL)0 ? (REAL)0 : (t > (REAL)1 ? (REAL)1 : t);
  return MATH(hypot)(px - ax - t * dx, py - ay - t * dy);
}

static REAL KN(idmp_orient)(REAL px, REAL py, REAL qx, REAL qy, REAL rx, REAL ry) {
  return (qx - px) * (ry - py) - (qy - py) * (rx - px);
}

/* distance of a box to a polygon ring of n vertices, 0 where they overlap (box_polygon_distance) */
static REAL KN(idmp_box_poly)(REAL x, REAL y, REAL c, REAL s, REAL hl, REAL hw, const REAL *pg, long n) {
  if (n <= 0) return INFINITY;
  REAL bc[8];
  KN(idmp_corners)(x, y, c, s, hl, hw, bc);
  REAL d = INFINITY;
  int cross = 0, inside_box = 0;
  int inside_poly[4] = {0, 0, 0, 0};
  for (long q = 0; q < n; q++) {
    long q2 = q + 1 < n ? q + 1 : 0;
    REAL ax = pg[2 * q], ay = pg[2 * q + 1], bx = pg[2 * q2], by = pg[2 * q2 + 1];
    REAL rx = ax - x, ry = ay - y;
    REAL lon = rx * c + ry * s, lat = -rx * s + ry * c;
    if (MATH(fabs)(lon) <= hl && MATH(fabs)(lat) <= hw) inside_box = 1;
    for (int k = 0; k < 4; k++) {
      int k2 = (k + 1) & 3;
      REAL px = bc[2 * k], py = bc[2 * k + 1], p2x = bc[2 * k2], p2y = bc[2 * k2 + 1];
      d = KN(idmp_min)(d, KN(idmp_point_seg)(px, py, ax, ay, bx, by));
      d = KN(idmp_min)(d, KN(idmp_point_seg)(ax, ay, px, py, p2x, p2y));
      REAL o1 = KN(idmp_orient)(px, py, p2x, p2y, ax, ay), o2 = KN(idmp_orient)(px, py, p2x, p2y, bx, by);
      REAL o3 = KN(idmp_orient)(ax, ay, bx, by, px, py), o4 = KN(idmp_orient)(ax, ay, bx, by, p2x, p2y);
      if (o1 * o2 <= 0 && o3 * o4 <= 0 && (o1 != 0 || o2 != 0 || o3 != 0 || o4 != 0)) cross = 1;
      /* even-odd ray to +x from the corner */
      if (((ay > py) != (by > py)) && (px < (bx - ax) * (py - ay) / (by - ay) + ax)) inside_poly[k] ^= 1;
    }
  }
  if (cross || inside_box || inside_poly[0] || inside_poly[1] || inside_poly[2] || inside_poly[3]) return (REAL)0;
  return d;
}

void KN(idmp_plan)(const KN(idmp_args) *a, int64_t b0, int64_t b1) {
  const long M = a->M, C = a->C, J = a->J, R = a->R, Q = a->Q, N = a->steps;
  const REAL sqrt_ab = (REAL)2 * MATH(sqrt)(a->accel * a->decel);
  for (long b = b0; b < b1; b++) {
    const REAL *rs = a->route_s + b * M, *rxy = a->route_xy + 2 * b * M, *rh = a->route_h + b * M;
    const REAL end = a->end[b], v0 = a->v0[b], L = a->length[b], W = a->width[b], r = W / (REAL)2;
    const REAL H = v0 * (REAL)N * a->interval;
    REAL s = a->s_init[b], v = a->v_init[b];
    REAL cx = a->ego_xy[2 * b], cy = a->ego_xy[2 * b + 1], ch = a->ego_h[b];
    REAL *prog = a->prog + b * (N + 1);
    prog[0] = s;
    /* every box against every path piece jw, once (box_segment_distance) */
    const int64_t *jj = a->jw + b * J;
    REAL *dpb = (REAL *)malloc(sizeof(REAL) * (size_t)(C * J > 0 ? C * J : 1));
    for (long k = 0; k < C; k++) {
      long o = b * C + k;
      REAL oc = MATH(cos)(a->o_h[o]), os = MATH(sin)(a->o_h[o]);
      for (long w = 0; w < J; w++) {
        long j = jj[w];
        dpb[k * J + w] = a->ok[o] ? KN(idmp_box_seg)(a->o_xy[2 * o], a->o_xy[2 * o + 1], oc, os, a->o_len[o] / (REAL)2, a->o_wid[o] / (REAL)2,
                                                     rxy[2 * j], rxy[2 * j + 1], rxy[2 * j + 2], rxy[2 * j + 3]) : INFINITY;
      }
    }
    for (long i = 0; i < N; i++) {
      REAL sa = KN(idmp_min)(KN(idmp_max)(s, (REAL)0), end), sb = KN(idmp_min)(KN(idmp_max)(s + H, (REAL)0), end);
      REAL lo = sa - r, hi = sb + r;
      long ja = KN(idmp_piece)(rs, M, sa), jb = KN(idmp_piece)(rs, M, sb);
      REAL xa, ya, xb, yb, hdum;
      KN(idmp_pose)(rs, rxy, rh, M, end, sa, &xa, &ya, &hdum);
      KN(idmp_pose)(rs, rxy, rh, M, end, sb, &xb, &yb, &hdum);
      REAL cax, cay, cbx, cby;  /* the first piece's end, the last piece's start */
      if (ja == jb) { cax = xb; cay = yb; cbx = xa; cby = ya; }
      else { cax = rxy[2 * (ja + 1)]; cay = rxy[2 * (ja + 1) + 1]; cbx = rxy[2 * jb]; cby = rxy[2 * jb + 1]; }
      const REAL cc = MATH(cos)(ch), cs = MATH(sin)(ch);
      REAL gap = INFINITY, vl = 0;
      for (long k = 0; k < C; k++) {
        long o = b * C + k;
        if (!a->ok[o]) continue;
        REAL ox = a->o_xy[2 * o], oy = a->o_xy[2 * o + 1], oc = MATH(cos)(a->o_h[o]), os = MATH(sin)(a->o_h[o]);
        REAL ohl = a->o_len[o] / (REAL)2, ohw = a->o_wid[o] / (REAL)2;
        REAL dbox = KN(idmp_box_box)(cx, cy, cc, cs, L / (REAL)2, W / (REAL)2, ox, oy, oc, os, ohl, ohw);
        REAL dpath = INFINITY;
        const REAL *dp = dpb + k * J;
        for (long w = 0; w < J; w++)
          if (jj[w] > ja && jj[w] < jb) dpath = KN(idmp_min)(dpath, dp[w]);
        dpath = KN(idmp_min)(dpath, KN(idmp_box_seg)(ox, oy, oc, os, ohl, ohw, xa, ya, cax, cay));
        dpath = KN(idmp_min)(dpath, KN(idmp_box_seg)(ox, oy, oc, os, ohl, ohw, cbx, cby, xb, yb));
        int hit = dpath <= r || dbox == (REAL)0;
        if (hit && dbox < gap) {
          gap = dbox;
          vl = a->o_speed[o] * MATH(cos)(a->o_h[o] - ch);
        }
      }
      REAL dr = INFINITY;
      for (long k = 0; k < R; k++) {
        long o = b * R + k;
        if (!a->rok[o]) continue;
        long n = 0;
        while (n < Q && a->pvalid[o * Q + n]) n++;
        REAL dred = KN(idmp_box_poly)(cx, cy, cc, cs, L / (REAL)2, W / (REAL)2, a->poly + 2 * o * Q, n);
        int rhit = (a->r_lo[o] <= hi && a->r_hi[o] >= lo) || dred == (REAL)0;
        if (rhit) dr = KN(idmp_min)(dr, dred);
      }
      if (dr < gap) { gap = dr; vl = 0; }
      REAL l_rear = 0;
      if (!isfinite(gap)) { gap = end - s; vl = 0; l_rear = L / (REAL)2; }
      REAL s_star = a->s0 + v * a->headway + v * (v - vl) / sqrt_ab;
      REAL s_alpha = KN(idmp_max)(gap - l_rear, a->s0);
      REAL ratio = s_star / s_alpha;
      REAL acc = a->accel * ((REAL)1 - MATH(pow)(v / v0, a->exponent) - ratio * ratio);
      acc = KN(idmp_min)(KN(idmp_max)(acc, -a->decel), a->accel);
      s = s + a->interval * v;
      v = KN(idmp_max)(v + a->interval * acc, (REAL)0);
      prog[i + 1] = s;
      KN(idmp_pose)(rs, rxy, rh, M, end, s, &cx, &cy, &ch);
    }
    free(dpb);
  }
}

#endif /* REAL */
