/* PDM-Closed's costly stages on CPU (wrappers: nutruck/planning/pdm/_pdm_kernels.py), walking the dense tensors
 * directly.  Faithful transcriptions, bit for bit, of the torch code they replace: the candidate filter and
 * route.project_polyline of proposals.Unroll._box_corridor_all (the transcendental rest of its test stays in torch),
 * the leading-object search of proposals.Unroll.leaders, route.Paths.project (its square root in torch),
 * scorer._pairs with the first overlapping slot per (b, n, o) (circle pre-check, then the separating-axis test of
 * nutruck/box_sat.h) and the reduction of scorer.ego_areas.  Only exact IEEE operations, in torch's order.  Far
 * entries are dropped early by conservative bounds with margins far above rounding, so they only drop what the exact
 * tests reject.  pdm_simulate (the proposals' LQR fit and steps) is equal to its torch code to rounding only: libm's
 * cos / sin / tan, the curvature fit by Cholesky.
 *
 * Exact IEEE flags (setup.py).  Written once for REAL; the end of the first part compiles it for float and double by
 * including this file again with REAL defined. */
#ifndef REAL

#include <math.h>
#include <stdlib.h>

#include "../../kernels.h"

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "pdm_kernels.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "pdm_kernels.c"

#else /* REAL */

#include "../../box_sat.h"

/* segments per box of the corridor test's coarse filter */
#ifndef PDM_CHUNK
#define PDM_CHUNK 8
#endif

static inline REAL KN(pdm_margin)(REAL g) { return g * (REAL)(1 + 1e-6) + (REAL)1e-4; }

/* route.project_polyline's per-segment term: the squared distance from q to segment a-b and its clamped parameter t
   (t = (q - a).d / max(d.d, 1e-18), d = b - a; the remainder q - a - t d), in the torch code's order */
static inline REAL KN(pdm_segment_d2)(REAL qx, REAL qy, REAL ax, REAL ay, REAL bx, REAL by, REAL *t_out) {
  const REAL dx = bx - ax, dy = by - ay;
  REAL dd = dx * dx + dy * dy;
  dd = dd < (REAL)1e-18 ? (REAL)1e-18 : dd;
  const REAL rx = qx - ax, ry = qy - ay;
  REAL t = (rx * dx + ry * dy) / dd;
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  const REAL ex = rx - t * dx, ey = ry - t * dy;
  *t_out = t;
  return ex * ex + ey * ey;
}


/* geometry.point_segment_distance: |p - (a + t d)|, d = b - a, t = clamp((p - a).d / max(d.d, 1e-18), 0, 1) */
static inline REAL KN(pdm_point_segment)(REAL px, REAL py, REAL ax, REAL ay, REAL bx, REAL by) {
  const REAL dx = bx - ax, dy = by - ay;
  REAL dd = dx * dx + dy * dy;
  dd = dd < (REAL)1e-18 ? (REAL)1e-18 : dd;
  REAL t = ((px - ax) * dx + (py - ay) * dy) / dd;
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  return KN(bk_norm2)(px - (ax + t * dx), py - (ay + t * dy));
}

/* geometry.box_segment_distance of one box (centre cx, cy, cos / sin of its heading c, s: torch's, half length and
   width hl, hw) and one segment a-b: 0 where they meet, else the least of the six distances, by libm's hypot (torch's
   differs in the last bit now and then: callers compare it with a margin) */
static inline REAL KN(pdm_box_segment)(REAL cx, REAL cy, REAL c, REAL s, REAL hl, REAL hw, REAL ax, REAL ay, REAL bx,
                                       REAL by) {
  const REAL rax = ax - cx, ray = ay - cy, rbx = bx - cx, rby = by - cy;
  const REAL px = rax * c + ray * s, py = -rax * s + ray * c;
  const REAL qx = rbx * c + rby * s, qy = -rbx * s + rby * c;
  const REAL dx = qx - px, dy = qy - py;
  const REAL mnx = px < qx ? px : qx, mxx = px > qx ? px : qx, mny = py < qy ? py : qy, mxy = py > qy ? py : qy;
  const REAL ady = dy < 0 ? -dy : dy, adx = dx < 0 ? -dx : dx;
  REAL cr = px * -dy + py * dx;
  cr = cr < 0 ? -cr : cr;
  if (mnx <= hl && mxx >= -hl && mny <= hw && mxy >= -hw && cr <= hl * ady + hw * adx) return 0;
  REAL ex = (px < 0 ? -px : px) - hl, ey = (py < 0 ? -py : py) - hw;
  REAL d = MATH(hypot)(ex > 0 ? ex : 0, ey > 0 ? ey : 0);
  ex = (qx < 0 ? -qx : qx) - hl;
  ey = (qy < 0 ? -qy : qy) - hw;
  const REAL dq = MATH(hypot)(ex > 0 ? ex : 0, ey > 0 ? ey : 0);
  d = dq < d ? dq : d;
  REAL dd = dx * dx + dy * dy;
  dd = dd < (REAL)1e-18 ? (REAL)1e-18 : dd;
  for (int i = 0; i < 4; i++) {
    const REAL kx = (i < 2 ? 1 : -1) * hl, ky = (i & 1 ? -1 : 1) * hw;
    REAL t = ((kx - px) * dx + (ky - py) * dy) / dd;
    t = t < 0 ? 0 : (t > 1 ? 1 : t);
    const REAL e = MATH(hypot)(px + t * dx - kx, py + t * dy - ky);
    d = e < d ? e : d;
  }
  return d;
}

/* Unroll._corridor_meets for one listed entry: 1 meets, 0 does not, 2 a segment's distance lies within 1e-12 of the
   half width (libm's hypot may decide it otherwise than torch's) and nothing else meets; lb the squared distances
   of the centre to the chunks' boxes, d2 to the window's path, gm grow with a margin: beyond it neither a segment
   of the sub-linestring (on the path, reach <= grow) nor a cap (within sqrt(2) x the half width of the path) can
   meet the box */
static inline uint8_t KN(pdm_meets)(const KN(pdm_corridor_args) *a, long b, long bk, long o, long s, REAL cx, REAL cy,
                                    const REAL *lb, long nch, REAL d2, REAL gm) {
  if (d2 > gm * gm) return 0;
  const long W = a->W, O = a->O, S = a->S;
  const REAL half = a->half[b], r = a->obj_r[b * O + o];
  const REAL reach = (half + r) * (REAL)(1 + 1e-9) + (REAL)1e-9, skip = KN(pdm_margin)(reach);
  const REAL hl = (REAL)0.5 * a->obj_len[b * O + o], hw = (REAL)0.5 * a->obj_wid[b * O + o];
  const REAL c = a->obj_cos[b * O + o], sn = a->obj_sin[b * O + o];
  const REAL lo = half * (REAL)(1 - 1e-12), hi = half * (REAL)(1 + 1e-12);
  const REAL *pa = a->pa + bk * (W - 1) * 2, *pb = a->pb + bk * (W - 1) * 2;
  const uint8_t *ok = a->seg_ok + bk * (W - 1);
  int unsure = 0;
  for (long ch = 0; ch < nch; ch++) {
    if (lb[ch] > skip * skip) continue; /* every segment of the chunk is farther than reach from the centre */
    const long p1 = (ch + 1) * PDM_CHUNK < W - 1 ? (ch + 1) * PDM_CHUNK : W - 1;
    for (long j = ch * PDM_CHUNK; j < p1; j++) {
      if (!ok[j]) continue;
      const REAL ax = pa[2 * j], ay = pa[2 * j + 1], bx = pb[2 * j], by = pb[2 * j + 1];
      if (!(KN(pdm_point_segment)(cx, cy, ax, ay, bx, by) <= reach)) continue;
      const REAL d = KN(pdm_box_segment)(cx, cy, c, sn, hl, hw, ax, ay, bx, by);
      if (d < lo) return 1;
      unsure |= d <= hi;
    }
  }
  if (a->caps_ok[bk]) {
    const REAL *oc = a->obj_c + ((b * O + o) * S + s) * 8, *cp = a->caps + bk * 16;
    if (KN(bk_overlap)(oc, cp) || KN(bk_overlap)(oc, cp + 8)) return 1;
  }
  return unsure ? 2 : 0;
}

int64_t KN(pdm_corridor)(const KN(pdm_corridor_args) *a, int64_t b0, int64_t b1, int64_t cap, int64_t *idx,
                         REAL *arc, uint8_t *meets) {
  const long K = a->K, W = a->W, O = a->O, S = a->S;
  const long nch = W > 1 ? (W - 2) / PDM_CHUNK + 1 : 0;
  REAL *box = (REAL *)malloc(sizeof(REAL) * 5 * (size_t)(nch + 1)), *lb = box + 4 * (nch + 1);
  long n = 0;
  for (long b = b0; b < b1; b++)
    for (long k = 0; k < K; k++) {
      const long bk = b * K + k;
      const REAL *xy = a->wxy + bk * W * 2, *cum = a->wcum + bk * W;
      const uint8_t *v = a->wvalid + bk * W;
      /* the bounding box of each chunk's valid vertices (segments c * CHUNK .. + CHUNK - 1) */
      for (long c = 0; c < nch; c++) {
        REAL *q = box + 4 * c;
        q[0] = q[1] = INFINITY;
        q[2] = q[3] = -INFINITY;
        const long p1 = (c + 1) * PDM_CHUNK < W - 1 ? (c + 1) * PDM_CHUNK : W - 1;
        for (long p = c * PDM_CHUNK; p <= p1; p++) {
          if (!v[p]) continue;
          const REAL x = xy[2 * p], y = xy[2 * p + 1];
          q[0] = x < q[0] ? x : q[0];
          q[1] = y < q[1] ? y : q[1];
          q[2] = x > q[2] ? x : q[2];
          q[3] = y > q[3] ? y : q[3];
        }
      }
      const REAL *lo = a->lo + 2 * bk, *hi = a->hi + 2 * bk;
      for (long o = 0; o < O; o++) {
        if (!a->valid[b * O + o]) continue;
        const REAL g = a->grow[bk * O + o];
        const REAL lx = lo[0] - g, ly = lo[1] - g, hx = hi[0] + g, hy = hi[1] + g;
        const REAL gm = KN(pdm_margin)(g);
        const int still = a->still[b * O + o];
        for (long s = 0; s < S; s++) {
          if (s > 0 && still) break;
          const REAL *pt = a->center + ((b * O + o) * S + s) * 2;
          const REAL cx = pt[0], cy = pt[1];
          if (!(cx >= lx && cx <= hx && cy >= ly && cy <= hy)) continue;
          /* beyond gm of every chunk's box, the centre is farther than grow from the path: the corridor test fails */
          int near = 0;
          long seed = 0;
          REAL seed_lb = INFINITY;
          for (long c = 0; c < nch; c++) {
            const REAL *q = box + 4 * c;
            near |= cx >= q[0] - gm && cx <= q[2] + gm && cy >= q[1] - gm && cy <= q[3] + gm;
            const REAL ex = cx < q[0] ? q[0] - cx : (cx > q[2] ? cx - q[2] : 0);
            const REAL ey = cy < q[1] ? q[1] - cy : (cy > q[3] ? cy - q[3] : 0);
            lb[c] = ex * ex + ey * ey; /* the squared distance to the chunk's box: at most any of its segments' */
            if (lb[c] < seed_lb) { seed_lb = lb[c]; seed = c; }
          }
          if (!near) continue;
          /* route.project_polyline: the first nearest valid segment, i.e. the least (squared distance, index); the
             chunk nearest the centre first, then the others unless their box is surely farther than the best */
          REAL best = INFINITY, bt = 0;
          long kk = -1;
          for (long i = -1; i < nch; i++) {
            const long c = i < 0 ? seed : i;
            if (i == seed) continue;
            if (i >= 0 && lb[c] > best * (REAL)(1 + 1e-6) + (REAL)1e-9) continue;
            const long p1 = (c + 1) * PDM_CHUNK < W - 1 ? (c + 1) * PDM_CHUNK : W - 1;
            for (long p = c * PDM_CHUNK; p < p1; p++) {
              REAL t;
              REAL d2 = KN(pdm_segment_d2)(cx, cy, xy[2 * p], xy[2 * p + 1], xy[2 * p + 2], xy[2 * p + 3], &t);
              if (!(v[p] && v[p + 1])) d2 = INFINITY;
              if (kk < 0 || d2 < best || (d2 == best && p < kk)) { best = d2; bt = t; kk = p; }
            }
          }
          if (n < cap) {
            idx[n] = (bk * O + o) * S + s;
            arc[n] = cum[kk] + bt * (cum[kk + 1] - cum[kk]);
            meets[n] = KN(pdm_meets)(a, b, bk, o, s, cx, cy, lb, nch, best, gm);
          }
          n++;
        }
      }
    }
  free(box);
  return n;
}

void KN(pdm_pairs)(const KN(pdm_pairs_args) *a, int64_t b0, int64_t b1) {
  const long N = a->N, T = a->T, J = a->J, O = a->O, S = a->S;
  REAL *obox = (REAL *)malloc(sizeof(REAL) * 4 * (size_t)(O + 1));
  for (long b = b0; b < b1; b++) {
    /* each object's centres' bounding box over its samples */
    for (long o = 0; o < O; o++) {
      REAL *q = obox + 4 * o;
      q[0] = q[1] = INFINITY;
      q[2] = q[3] = -INFINITY;
      for (long s = 0; s < S; s++) {
        const REAL *p = a->obj_xy + ((b * O + o) * S + s) * 2;
        q[0] = p[0] < q[0] ? p[0] : q[0];
        q[1] = p[1] < q[1] ? p[1] : q[1];
        q[2] = p[0] > q[2] ? p[0] : q[2];
        q[3] = p[1] > q[3] ? p[1] : q[3];
      }
    }
    for (long n = 0; n < N; n++) {
      const long bn = b * N + n;
      /* the ego's slot centres' bounding box */
      REAL e0 = INFINITY, e1 = INFINITY, e2 = -INFINITY, e3 = -INFINITY;
      for (long j = 0; j < J; j++) {
        const long t = a->slot_t[j];
        const REAL *c = a->ego_xy + (bn * T + t) * 2;
        REAL x = c[0], y = c[1];
        if (a->ud) {
          const REAL *u = a->ud + (bn * T + t) * 2;
          x = x + u[0] * a->shift[j];
          y = y + u[1] * a->shift[j];
        }
        e0 = x < e0 ? x : e0;
        e1 = y < e1 ? y : e1;
        e2 = x > e2 ? x : e2;
        e3 = y > e3 ? y : e3;
      }
      for (long o = 0; o < O; o++) {
        int64_t *f = a->first + bn * O + o;
        *f = J;
        if (!a->obj_valid[b * O + o]) continue;
        const REAL r = a->ego_r[b] + a->obj_r[b * O + o], reach = r * r;
        const REAL m = KN(pdm_margin)(r);
        const REAL *q = obox + 4 * o;
        if (e0 - m > q[2] || q[0] - m > e2 || e1 - m > q[3] || q[1] - m > e3) continue;
        for (long j = 0; j < J; j++) {
          const long t = a->slot_t[j], s = a->slot_s[j];
          if (a->ego_ok && !a->ego_ok[bn * T + t]) continue;
          const REAL *c = a->ego_xy + (bn * T + t) * 2;
          const REAL *oc = a->obj_xy + ((b * O + o) * S + s) * 2;
          REAL sx = 0, sy = 0, x = c[0], y = c[1];
          if (a->ud) {
            const REAL *u = a->ud + (bn * T + t) * 2;
            sx = u[0] * a->shift[j];
            sy = u[1] * a->shift[j];
            x = x + sx;
            y = y + sy;
          }
          const REAL dx = x - oc[0], dy = y - oc[1];
          if (!(dx * dx + dy * dy <= reach)) continue;
          const REAL *ec = a->ego_c + (bn * T + t) * 8;
          REAL eb[8];
          for (int i = 0; i < 4; i++) {
            eb[2 * i] = a->ud ? ec[2 * i] + sx : ec[2 * i];
            eb[2 * i + 1] = a->ud ? ec[2 * i + 1] + sy : ec[2 * i + 1];
          }
          if (KN(bk_overlap)(eb, a->obj_c + ((b * O + o) * S + s) * 8)) {
            *f = j;
            break;
          }
        }
      }
    }
  }
  free(obox);
}

/* geometry.polygons_distance of two boxes (every corner of each against every edge of the other, the ring closed
   by torch.roll), 0 where they overlap */
static inline REAL KN(pdm_box_distance)(const REAL *a, const REAL *b) {
  if (KN(bk_overlap)(a, b)) return 0;
  REAL m = INFINITY;
  for (int i = 0; i < 4; i++)
    for (int j = 0; j < 4; j++) {
      const int k = (j + 1) & 3;
      const REAL dab = KN(pdm_point_segment)(a[2 * i], a[2 * i + 1], b[2 * j], b[2 * j + 1], b[2 * k], b[2 * k + 1]);
      const REAL dba = KN(pdm_point_segment)(b[2 * i], b[2 * i + 1], a[2 * j], a[2 * j + 1], a[2 * k], a[2 * k + 1]);
      m = dab < m ? dab : m;
      m = dba < m ? dba : m;
    }
  return m;
}

void KN(pdm_leaders)(const KN(pdm_leaders_args) *a, int64_t b0, int64_t b1) {
  const long K = a->K, n = a->n, O = a->O, S = a->S, s0 = a->sample;
  REAL *dc = (REAL *)malloc(sizeof(REAL) * (size_t)(O + 1));
  uint8_t *cand = (uint8_t *)malloc((size_t)(O + 1));
  for (long b = b0; b < b1; b++)
    for (long r = 0; r < n; r++) {
      const long br = b * n + r, k = a->path[br];
      const REAL prog = a->prog[br], cx = a->center[2 * br], cy = a->center[2 * br + 1];
      /* the candidates: in the corridor at this sample, the centre's progress ahead; the least centre distance */
      REAL upper = INFINITY;
      for (long o = 0; o < O; o++) {
        const long e = ((b * K + k) * O + o) * S + s0;
        cand[o] = a->inside[e] && a->s[e] > prog;
        if (!cand[o]) continue;
        const REAL *oc = a->obj_xy + ((b * O + o) * S + s0) * 2;
        dc[o] = KN(bk_norm2)(cx - oc[0], cy - oc[1]);
        upper = dc[o] < upper ? dc[o] : upper;
      }
      /* the box distance of those that can beat the nearest centre (a lower bound: centre distance less both half
         diagonals); the first least one */
      const REAL bound = upper * (REAL)(1 + 1e-9) + (REAL)1e-6;
      REAL best = INFINITY;
      long arg = 0;
      for (long o = 0; o < O; o++) {
        if (!cand[o] || !(dc[o] - (a->ego_r[b] + a->obj_r[b * O + o]) <= bound)) continue;
        const REAL d = KN(pdm_box_distance)(a->ego_c + br * 8, a->obj_c + ((b * O + o) * S + s0) * 8);
        if (d < best) { best = d; arg = o; }
      }
      a->dmin[br] = best;
      a->arg[br] = arg;
    }
  free(dc);
  free(cand);
}

/* geometry.wrap_angle: torch.remainder(a + pi, 2 pi) - pi (fmod, moved to the divisor's sign) */
static inline REAL KN(pdm_wrap)(REAL a) {
  const REAL two_pi = (REAL)(2 * M_PI);
  REAL m = MATH(fmod)(a + (REAL)M_PI, two_pi);
  if (m != 0 && (m < 0)) m += two_pi;
  return m - (REAL)M_PI;
}

/* control.lqr.fit_profiles for one proposal: poses (M + 1, 3) -> v (M), kappa (M).  The speed fit through the
   shared inverse minv (M, M); the curvature fit's normal equations in closed form (A = diag(v) times a fixed
   lower-triangular pattern, so A'A and A'y are suffix sums) solved by Cholesky; w: 3 M + M * M scratch */
static void KN(pdm_fit)(const REAL *pose, long M, REAL dt, const REAL *minv, REAL cr_pen, REAL init_pen, REAL *v,
                        REAL *kappa, REAL *w) {
  REAL *proj = w, *dpsi = w + M, *x = w + 2 * M, *G = w + 3 * M;
  for (long i = 0; i < M; i++) {
    const REAL *p0 = pose + 3 * i, *p1 = p0 + 3;
    proj[i] = MATH(cos)(p0[2]) * (p1[0] - p0[0]) + MATH(sin)(p0[2]) * (p1[1] - p0[1]);
    dpsi[i] = KN(pdm_wrap)(p1[2] - p0[2]);
  }
  /* A'y of the speed fit: column 0 every displacement (dt), column j >= 1 those k >= j (dt^2) */
  REAL tail = 0;
  for (long j = M - 1; j >= 0; j--) {
    tail += proj[j];
    x[j] = j ? tail * dt * dt : tail * dt;
  }
  for (long i = 0; i < M; i++) {
    REAL acc = 0;
    for (long j = 0; j < M; j++) acc += minv[i * M + j] * x[j];
    proj[i] = acc; /* the solution: v0, then the accelerations */
  }
  v[0] = proj[0];
  REAL cum = 0;
  for (long k = 1; k < M; k++) {
    cum += proj[k] * dt;
    v[k] = proj[0] + cum;
  }
  /* the curvature fit: rows i, column 0 = v_i dt, columns 1..i = v_i dt^2 (i >= 1) */
  REAL s00 = 0, r0 = 0, s0k = 0, skk = 0, rk = 0;
  for (long i = M - 1; i >= 0; i--) {
    const REAL c0 = v[i] * dt, c1 = i ? v[i] * dt * dt : 0;
    s00 += c0 * c0;
    r0 += c0 * dpsi[i];
    if (i == 0) break;
    s0k += c0 * c1;
    skk += c1 * c1;
    rk += c1 * dpsi[i];
    G[i] = s0k;          /* G[0][i] */
    G[i * M + i] = skk;  /* G[i][i] before the penalty; G[j][k] = G[max][max] */
    x[i] = rk;
  }
  G[0] = s00 + init_pen;
  x[0] = r0;
  for (long j = 1; j < M; j++) {
    G[j * M] = G[j];
    for (long k = 1; k < j; k++) G[j * M + k] = G[k * M + j] = G[j * M + j];
  }
  for (long j = 1; j < M; j++) G[j * M + j] += cr_pen;
  /* Cholesky, lower triangle in place, then the two triangular solves */
  for (long j = 0; j < M; j++) {
    REAL d = G[j * M + j];
    for (long k = 0; k < j; k++) d -= G[j * M + k] * G[j * M + k];
    d = MATH(sqrt)(d);
    G[j * M + j] = d;
    for (long i = j + 1; i < M; i++) {
      REAL e = G[i * M + j];
      for (long k = 0; k < j; k++) e -= G[i * M + k] * G[j * M + k];
      G[i * M + j] = e / d;
    }
  }
  for (long i = 0; i < M; i++) {
    REAL e = x[i];
    for (long k = 0; k < i; k++) e -= G[i * M + k] * x[k];
    x[i] = e / G[i * M + i];
  }
  for (long i = M - 1; i >= 0; i--) {
    REAL e = x[i];
    for (long k = i + 1; k < M; k++) e -= G[k * M + i] * x[k];
    x[i] = e / G[i * M + i];
  }
  kappa[0] = x[0];
  cum = 0;
  for (long k = 1; k < M; k++) {
    cum += x[k] * dt;
    kappa[k] = x[0] + cum;
  }
}

void KN(pdm_simulate)(const KN(pdm_simulate_args) *a, int64_t r0, int64_t r1) {
  const long M = a->M, H = a->H, M1 = M + 1;
  const REAL dt = a->dt, Bl = (REAL)H * dt;
  const REAL lon = -(Bl * a->q_lon / (Bl * a->q_lon * Bl + a->r_lon));
  const REAL c_acc = a->bdt / (a->bdt + a->tau_accel), c_steer = a->bdt / (a->bdt + a->tau_steer);
  const REAL q0 = a->q_lat[0], q1 = a->q_lat[1], q2 = a->q_lat[2];
  const REAL b_delta = (REAL)H * dt;
  REAL *w = (REAL *)malloc(sizeof(REAL) * 8 * (size_t)(H + 1));
  REAL *vs = w, *ak = w + (H + 1), *bk = w + 2 * (H + 1), *ck = w + 3 * (H + 1), *kap = w + 4 * (H + 1);
  REAL *fit = a->minv ? (REAL *)malloc(sizeof(REAL) * (size_t)(5 * M + M * M)) : NULL;
  for (long r = r0; r < r1; r++) {
    const REAL *pose = a->poses + r * M1 * 3, *vp = a->v_prof + r * M, *kp = a->k_prof + r * M;
    if (fit) {
      KN(pdm_fit)(pose, M, dt, a->minv, a->cr_pen, a->init_pen, fit, fit + M, fit + 2 * M);
      vp = fit;
      kp = fit + M;
    }
    REAL *out = a->states + r * M1 * 6;
    REAL st[6];
    for (int j = 0; j < 6; j++) st[j] = out[j] = a->state0[r * 6 + j];
    for (long i = 0; i < M; i++) {
      /* control.lqr.lqr_feedback */
      const long ref_idx = i + H < M - 1 ? i + H : M - 1;
      const REAL v_ref = vp[ref_idx];
      for (long k = 0; k < H; k++) kap[k] = kp[i + k < ref_idx ? i + k : ref_idx];
      const REAL *ref = pose + i * 3;
      const REAL dx = st[0] - ref[0], dy = st[1] - ref[1];
      const REAL e_lat = -dx * MATH(sin)(ref[2]) + dy * MATH(cos)(ref[2]);
      const REAL e_psi = KN(pdm_wrap)(st[2] - ref[2]);
      const REAL v0 = st[3], delta = st[4];
      const int stop = v_ref <= a->stop_v && v0 <= a->stop_v;
      REAL accel = lon * (v0 - v_ref);
      REAL sa = 0, sab = 0, sac = 0, sb = 0, sc = 0, sap = 0, sbk = 0, cb = 0, cc = 0, cp = 0;
      for (long k = 0; k < H; k++) {
        vs[k] = v0 + accel * dt * (REAL)k;
        ak[k] = vs[k] * dt;
        bk[k] = vs[k] * dt / a->wheelbase;
        ck[k] = -vs[k] * kap[k] * dt;
        const REAL kdt = dt * (REAL)k;
        /* exclusive cumulative sums (cumsum - x, as torch) */
        cb += bk[k];
        cc += ck[k];
        const REAL bkdt = bk[k] * kdt;
        cp += bkdt;
        const REAL Bk = cb - bk[k], Ck = cc - ck[k], Pk = cp - bkdt;
        sa += ak[k];
        sab += ak[k] * Bk;
        sac += ak[k] * Ck;
        sb += bk[k];
        sc += ck[k];
        sap += ak[k] * Pk;
        sbk += bkdt;
      }
      const REAL err_lat = e_lat + e_psi * sa + delta * sab + sac;
      const REAL err_psi = KN(pdm_wrap)(e_psi + delta * sb + sc);
      const REAL err_delta = KN(pdm_wrap)(delta);
      const REAL b_lat = sap, b_psi = sbk;
      const REAL gain = q0 * b_lat * b_lat + q1 * b_psi * b_psi + q2 * b_delta * b_delta + a->r_lat;
      REAL rate = -(q0 * b_lat * err_lat + q1 * b_psi * err_psi + q2 * b_delta * err_delta) / gain;
      if (stop) {
        accel = -a->stop_gain * (v0 - v_ref);
        rate = 0;
      }
      /* vehicle.bicycle.KinematicBicycle.step */
      const REAL bdt = a->bdt;
      const REAL x = st[0], y = st[1], psi = st[2], v = st[3], d = st[4], acc = st[5];
      const REAL a_new = acc + c_acc * (accel - acc);
      const REAL d_ideal = d + bdt * rate;
      const REAL d_lag = d + c_steer * (d_ideal - d);
      const REAL rt = (d_lag - d) / bdt;
      st[0] = x + v * MATH(cos)(psi) * bdt;
      st[1] = y + v * MATH(sin)(psi) * bdt;
      st[2] = psi + v * MATH(tan)(d) / a->bike_wheelbase * bdt;
      if (a->wrap) st[2] = KN(pdm_wrap)(st[2]);
      st[3] = v + a_new * bdt;
      REAL dn = d + rt * bdt;
      st[4] = dn < -a->max_steer ? -a->max_steer : (dn > a->max_steer ? a->max_steer : dn);
      st[5] = a_new;
      for (int j = 0; j < 6; j++) out[(i + 1) * 6 + j] = st[j];
    }
  }
  free(w);
  free(fit);
}

void KN(pdm_areas)(const KN(pdm_areas_args) *a, int64_t r0, int64_t r1) {
  const long T = a->T, L = a->L;
  for (long r = r0; r < r1; r++) {
    const long b = r / T;
    const uint8_t *in = a->inside + r * 5 * L, *ok = a->ok + b * L, *route = a->route + b * L;
    int lanes = 0, all4 = 0, onroute = 0, held[4] = {0, 0, 0, 0};
    for (long l = 0; l < L; l++) {
      if (!ok[l]) continue;
      const int c0 = in[l] != 0, c1 = in[L + l] != 0, c2 = in[2 * L + l] != 0, c3 = in[3 * L + l] != 0;
      lanes += c0 | c1 | c2 | c3;
      all4 |= c0 & c1 & c2 & c3;
      held[0] |= c0;
      held[1] |= c1;
      held[2] |= c2;
      held[3] |= c3;
      onroute |= in[4 * L + l] && route[l];
    }
    a->multiple[r] = lanes > 1 && !all4;
    a->nondrivable[r] = !(held[0] && held[1] && held[2] && held[3]);
    a->oncoming[r] = !onroute;
  }
}

void KN(pdm_project)(const KN(pdm_project_args) *a, int64_t b0, int64_t b1) {
  const long K = a->K, Kp = a->Kp, P = a->P, M = a->M;
  for (long b = b0; b < b1; b++)
    for (long kp = 0; kp < Kp; kp++) {
      const long bk = b * K + a->k0 + kp, bq = b * Kp + kp;
      const REAL *xyh = a->xyh + bk * P * 3, *cum = a->cum + bk * P;
      const uint8_t *v = a->valid + bk * P;
      for (long m = 0; m < M; m++) {
        const REAL qx = a->points[(bq * M + m) * 2], qy = a->points[(bq * M + m) * 2 + 1];
        /* route.project_polyline: the first nearest valid segment (torch's argmin), all-invalid -> segment 0 */
        REAL best = INFINITY, bt = 0;
        long kk = -1;
        const int skip = a->mask && !a->mask[bq * M + m];
        for (long p = 0; p < P - 1 && !skip; p++) {
          REAL t;
          REAL d2 = KN(pdm_segment_d2)(qx, qy, xyh[3 * p], xyh[3 * p + 1], xyh[3 * p + 3], xyh[3 * p + 4], &t);
          if (!(v[p] && v[p + 1])) d2 = INFINITY;
          if (kk < 0 || d2 < best) { best = d2; bt = t; kk = p; }
        }
        const long o = bq * M + m;
        if (kk < 0) { /* a single vertex: no segment; or not in the mask */
          a->arc[o] = a->dist2[o] = a->side[o] = NAN;
          a->sdx[o] = a->sdy[o] = NAN;
          continue;
        }
        const REAL ax = xyh[3 * kk], ay = xyh[3 * kk + 1];
        const REAL dx = xyh[3 * kk + 3] - ax, dy = xyh[3 * kk + 4] - ay;
        const REAL rx = qx - ax, ry = qy - ay;
        a->arc[o] = cum[kk] + bt * (cum[kk + 1] - cum[kk]);
        a->dist2[o] = best;
        a->side[o] = dx * ry - dy * rx;
        a->sdx[o] = dx;
        a->sdy[o] = dy;
      }
    }
}

/* route.Paths.interpolate at one arc length s on one path (cum, xyh of P vertices, its length): the pose into o */
static inline void KN(pdm_interp1)(const REAL *cum, const REAL *xyh, long P, REAL len, REAL s, REAL *o) {
  s = s < (REAL)1e-5 ? (REAL)1e-5 : s;
  s = len < s ? len : s;
  long lo = 0, hi = P; /* torch.searchsorted(right=True): the elements <= s */
  while (lo < hi) {
    const long mid = lo + (hi - lo) / 2;
    if (cum[mid] <= s) lo = mid + 1; else hi = mid;
  }
  const long i = lo < 1 ? 1 : (lo > P - 1 ? P - 1 : lo);
  const REAL c0 = cum[i - 1], c1 = cum[i];
  REAL span = c1 - c0;
  span = span < (REAL)1e-12 ? (REAL)1e-12 : span;
  REAL w = (s - c0) / span;
  w = w < 0 ? 0 : (w > 1 ? 1 : w);
  const REAL *p0 = xyh + (i - 1) * 3, *p1 = xyh + i * 3;
  o[0] = p0[0] + w * (p1[0] - p0[0]);
  o[1] = p0[1] + w * (p1[1] - p0[1]);
  o[2] = KN(pdm_wrap)(p0[2] + w * (p1[2] - p0[2]));
}

void KN(pdm_interpolate)(const KN(pdm_interpolate_args) *a, int64_t b0, int64_t b1) {
  const long K = a->K, P = a->P, M = a->M;
  for (long b = b0; b < b1; b++)
    for (long k = 0; k < K; k++) {
      const long bk = b * K + k;
      for (long m = 0; m < M; m++)
        KN(pdm_interp1)(a->cum + bk * P, a->xyh + bk * P * 3, P, a->length[bk], a->s[bk * M + m], a->out + (bk * M + m) * 3);
    }
}

void KN(pdm_idm)(const KN(pdm_idm_args) *a, int64_t b0, int64_t b1) {
  const long K = a->K, P = a->P, N = a->N, T1 = a->T1, t = a->t, Np = a->Np, R = a->rows ? a->n : N;
  for (long b = b0; b < b1; b++)
    for (long r = 0; r < R; r++) {
      const long n = a->rows ? a->rows[b * R + r] : r, pr = b * R + r;
      const long bn = b * N + n, k = b * K + n / Np;
      const long e0 = bn * T1 + t - 1, e1 = e0 + 1;
      const REAL x = a->progress[e0], v = a->speed[e0];
      const REAL *ld = a->lead + e1 * 3;
      const REAL s_star = (a->g0 + v * a->headway) + v * (v - ld[1]) / a->denom;
      REAL s_alpha = (ld[0] - x) - ld[2];
      s_alpha = s_alpha < a->g0 ? a->g0 : s_alpha;
      const REAL q = s_star / s_alpha;
      REAL acc = a->a_max * ((1 - a->pw[pr]) - q * q);
      acc = acc < -a->b_max ? -a->b_max : acc;
      acc = acc > a->a_max ? a->a_max : acc;
      const REAL x1 = x + (REAL)0.1 * v;
      a->progress[e1] = x1;
      a->speed[e1] = v + (REAL)0.1 * acc;
      KN(pdm_interp1)(a->cum + k * P, a->xyh + k * P * 3, P, a->length[k], x1, a->poses + e1 * 3);
    }
}

#endif /* REAL */
