/* The ego/track box tests of the collision and time-to-collision metrics on CPU (wrappers:
 * nutruck/metrics/_box_kernels.py), walking the dense (B, A, K) track tensors directly (strided views of the
 * history, no nonzero and no gathers).  Faithful transcriptions, bit for bit, of nutruck.metrics.collisions.overlaps
 * (circle pre-check, then the separating-axis test of nutruck.geometry.boxes_overlap on box_corners) and of the
 * candidate rules, elongated-box pre-check and first_overlap_step of nutruck.metrics.ttc.time_to_collision.
 *
 * Only exact IEEE operations (+ - * /, sqrt, fma, hypot), in torch's order: torch.linalg.norm of (x, y) is
 * sqrt(fma(y, y, x * x)), a 2-long einsum / sum is a0 * b0 + a1 * b1.  hypot only enters the circumscribed-circle
 * pre-checks (see _box_kernels.py).  The transcendental values (cos / sin of the track headings) come from torch
 * between the two passes of each rule.
 *
 * Exact IEEE flags (setup.py): GCC's straight-line (SLP) vectoriser fuses the corner rotations into vfmaddsub even
 * with -ffp-contract=off, so it is off.  Written once for REAL; the end of the first part compiles it for float and
 * double by including this file again with REAL defined. */
#ifndef REAL

#include <math.h>
#include <stdlib.h>

#include "../kernels.h"

/* element (b, a, k) of a track tensor: offset o of the strides st (bk_tracks) */
#define AT(t, o, b, a, k) ((t) + (b) * st[o] + (a) * st[o + 1] + (k) * st[o + 2])

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "box_kernels.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "box_kernels.c"

#else /* REAL */

#include "../box_sat.h"

/* overlaps, pass 1: valid (b, a, k) of rows [b0, b1) whose circles meet; writes up to cap flat indices
   and track headings, returns how many there are */
int64_t KN(bk_near)(const KN(bk_tracks) *tr, const REAL *center, const REAL *ego_r, int64_t b0, int64_t b1, int64_t cap,
                    int64_t *idx, REAL *head) {
  const long A = tr->A, K = tr->K;
  const int64_t *st = tr->st;
  const uint8_t *valid = tr->valid;
  const REAL *xy = tr->xy, *hd = tr->heading, *size = tr->size;
  long n = 0;
  for (long b = b0; b < b1; b++)
    for (long a = 0; a < A; a++) {
      const uint8_t* v = valid + (b * A + a) * K;
      for (long k = 0; k < K; k++) {
        if (!v[k]) continue;
        const REAL* p = AT(xy, 0, b, a, k);
        const REAL* s = AT(size, 9, b, a, k);
        const REAL* c = center + (b * K + k) * 2;
        const REAL dx = p[0] - c[0], dy = p[1] - c[1];
        /* hypot(l, w) <= |l| + |w|: far tracks are out without the exact (costlier) radii */
        const REAL r = ego_r[b] + (REAL)0.5 * (MATH(fabs)(s[0]) + MATH(fabs)(s[1]));
        if (dx * dx + dy * dy > r * r * (REAL)1.0001) continue;
        REAL ag_r = (REAL)0.5 * MATH(hypot)(s[0], s[1]);
        if (KN(bk_norm2)(dx, dy) < ego_r[b] + ag_r) {
          if (n < cap) { idx[n] = (b * A + a) * K + k; head[n] = *AT(hd, 3, b, a, k); }
          n++;
        }
      }
    }
  return n;
}

/* overlaps, pass 2: the exact test on the listed entries (ascending), given the cosines and sines of
   their headings; sets hit[f] and, per (b, a), the first overlapping k at a valid sample (first must hold -1) */
void KN(bk_boxes)(const KN(bk_tracks) *tr, int64_t n, const int64_t *idx, const REAL *cs, const REAL *sn,
                  const REAL *ego_corners, const uint8_t *sample_valid, uint8_t *hit, int64_t *first) {
  const long A = tr->A, K = tr->K;
  const int64_t *st = tr->st;
  const REAL *xy = tr->xy, *size = tr->size;
  for (long i = 0; i < n; i++) {
    long f = idx[i], k = f % K, ba = f / K, a = ba % A, b = ba / A;
    const REAL* p = AT(xy, 0, b, a, k);
    const REAL* s = AT(size, 9, b, a, k);
    REAL tc[8];
    KN(bk_corners)(p[0], p[1], cs[i], sn[i], s[0], s[1], tc);
    if (KN(bk_overlap)(ego_corners + (b * K + k) * 8, tc)) {
      if (hit) hit[f] = 1;
      if (first && first[ba] < 0 && sample_valid[b * K + k]) first[ba] = k;
    }
  }
}

/* the ego's displacement per step and its box elongated over the horizon (centre, length), as pass 2 */
static inline void KN(bk_ego_step)(long bk, long b, const REAL* center, const REAL* ecos, const REAL* esin, const REAL* speed,
                                 const REAL* length, REAL step, REAL half, REAL full, REAL* o) {
  const REAL v = speed[bk], edx = (ecos[bk] * v) * step, edy = (esin[bk] * v) * step;
  o[0] = edx; o[1] = edy;
  o[2] = center[2 * bk] + half * edx; o[3] = center[2 * bk + 1] + half * edy;
  o[4] = length[b] + KN(bk_norm2)(edx * full, edy * full);
}

/* time to collision, pass 1: the tracks of rows [b0, b1) that are projected: valid, not collided with
   up to k, at a usable sample, ahead (dot >= d_ahead) or not behind (dot > d_behind) where lateral_ok;
   tracks that surely fail pass 2's elongated-box circle test are left out */
int64_t KN(bk_ttc_tracks)(const KN(bk_tracks) *tr, const KN(bk_ttc_args) *rules, int64_t b0, int64_t b1, int64_t cap,
                          int64_t *idx, REAL *head) {
  const long A = tr->A, K = tr->K;
  const int64_t *st = tr->st;
  const uint8_t *valid = tr->valid;
  const REAL *xy = tr->xy, *hd = tr->heading, *vel = tr->vel, *size = tr->size;
  const int64_t *first = rules->first;
  const uint8_t *sample_ok = rules->sample_ok, *lateral_ok = rules->lateral_ok;
  const REAL *rear = rules->rear;
  const REAL d_ahead = rules->d_ahead, d_behind = rules->d_behind;
  const uint8_t *moving = rules->moving;
  const REAL *center = rules->center, *ecos = rules->ecos, *esin = rules->esin, *speed = rules->speed, *length = rules->length, *width = rules->width;
  const REAL step = rules->step, half = rules->half, full = rules->full;
  long n = 0;
  REAL* ego = (REAL*)malloc(sizeof(REAL) * 3 * (size_t)((b1 - b0) * K + 1));
  for (long b = b0; b < b1; b++)
    for (long k = 0; k < K; k++) {
      REAL o[5];
      KN(bk_ego_step)(b * K + k, b, center, ecos, esin, speed, length, step, half, full, o);
      REAL* e = ego + 3 * ((b - b0) * K + k);
      e[0] = o[2]; e[1] = o[3]; e[2] = (REAL)0.5 * MATH(hypot)(o[4], width[b]);
    }
  const REAL reach = MATH(fabs)(half) + (REAL)0.5 * MATH(fabs)(full);
  for (long b = b0; b < b1; b++)
    for (long a = 0; a < A; a++) {
      const uint8_t* v = valid + (b * A + a) * K;
      const long fs = first[b * A + a];
      const REAL mv = (REAL)moving[b * A + a];
      for (long k = 0; k < K; k++) {
        const long bk = b * K + k;
        if (!v[k] || !sample_ok[bk] || (fs >= 0 && fs <= k)) continue;
        const REAL* p = AT(xy, 0, b, a, k);
        /* pass 2 needs |e_mid - t_mid| <= (hypot(e_len, e_w) + hypot(t_len, t_w)) / 2, where t_mid is at most
           half * |t_d| from the track centre and t_len at most t_l + full * |t_d|, |t_d| = |v| * step.
           The margins cover rounding many times over. */
        const REAL* e = ego + 3 * ((b - b0) * K + k);
        const REAL* pv = AT(vel, 6, b, a, k);
        const REAL* sz = AT(size, 9, b, a, k);
        const REAL gx = e[0] - p[0], gy = e[1] - p[1];
        REAL bound = e[2] + (REAL)0.5 * (MATH(fabs)(sz[0]) + MATH(fabs)(sz[1])) + reach * (KN(bk_norm2)(pv[0], pv[1]) * mv * MATH(fabs)(step));
        bound += (REAL)1e-4 * (bound + MATH(fabs)(e[0]) + MATH(fabs)(e[1]) + MATH(fabs)(p[0]) + MATH(fabs)(p[1]));
        if (gx * gx + gy * gy > bound * bound) continue;
        REAL vx = p[0] - rear[2 * bk], vy = p[1] - rear[2 * bk + 1];
        REAL nv = KN(bk_norm2)(vx, vy);
        nv = nv < (REAL)1e-12 ? (REAL)1e-12 : nv;
        REAL dot = (ecos[bk] * vx + esin[bk] * vy) / nv;
        if (dot >= d_ahead || (lateral_ok[bk] && !(dot <= d_behind))) {
          if (n < cap) { idx[n] = (b * A + a) * K + k; head[n] = *AT(hd, 3, b, a, k); }
          n++;
        }
      }
    }
  free(ego);
  return n;
}

/* time to collision, pass 2: per listed track the elongated-box pre-check, then the first of `steps`
   projected steps at which the boxes overlap; ttc[b, k] (inf on entry) becomes the minimum of times[step] */
void KN(bk_ttc_steps)(const KN(bk_tracks) *tr, const KN(bk_ttc_args) *rules, int64_t n, const int64_t *idx, const REAL *cs,
                      const REAL *sn, REAL *ttc) {
  const long A = tr->A, K = tr->K;
  const int64_t *st = tr->st;
  const REAL *xy = tr->xy, *vel = tr->vel, *size = tr->size;
  const uint8_t *moving = rules->moving;
  const REAL *center = rules->center, *ecos = rules->ecos, *esin = rules->esin, *speed = rules->speed, *length = rules->length, *width = rules->width;
  const REAL step = rules->step, half = rules->half, full = rules->full;
  const long steps = rules->steps;
  const REAL *times = rules->times;
  for (long i = 0; i < n; i++) {
    long f = idx[i], k = f % K, ba = f / K, a = ba % A, b = ba / A, bk = b * K + k;
    const REAL ec = ecos[bk], es = esin[bk], tcs = cs[i], tsn = sn[i];
    REAL eg[5];
    KN(bk_ego_step)(bk, b, center, ecos, esin, speed, length, step, half, full, eg);
    const REAL edx = eg[0], edy = eg[1];
    const REAL* pv = AT(vel, 6, b, a, k);
    const REAL tv = KN(bk_norm2)(pv[0], pv[1]) * (REAL)moving[ba];
    const REAL tdx = (tcs * tv) * step, tdy = (tsn * tv) * step;
    const REAL* p = AT(xy, 0, b, a, k);
    const REAL* sz = AT(size, 9, b, a, k);
    const REAL ecx = center[2 * bk], ecy = center[2 * bk + 1], tcx = p[0], tcy = p[1];
    const REAL el = length[b], ew = width[b], tl = sz[0], tw = sz[1];
    /* elongated boxes over the horizon: circles, then the exact test */
    const REAL emx = eg[2], emy = eg[3], tmx = tcx + half * tdx, tmy = tcy + half * tdy;
    const REAL elen = eg[4], tlen = tl + KN(bk_norm2)(tdx * full, tdy * full);
    if (!(KN(bk_norm2)(emx - tmx, emy - tmy) <= (REAL)0.5 * (MATH(hypot)(elen, ew) + MATH(hypot)(tlen, tw)))) continue;
    REAL eb[8], tb[8];
    KN(bk_corners)(emx, emy, ec, es, elen, ew, eb);
    KN(bk_corners)(tmx, tmy, tcs, tsn, tlen, tw, tb);
    if (!KN(bk_overlap)(eb, tb)) continue;
    /* the track box moves by (i + 1) * (t_d - e_d) against the ego box: projections move linearly */
    KN(bk_corners)(ecx, ecy, ec, es, el, ew, eb);
    KN(bk_corners)(tcx, tcy, tcs, tsn, tl, tw, tb);
    REAL ax[8], elo[4], ehi[4], tlo[4], thi[4], ds[4];
    KN(bk_axes)(eb, ax);
    KN(bk_axes)(tb, ax + 4);
    const REAL shx = tdx - edx, shy = tdy - edy;
    for (int m = 0; m < 4; m++) {
      KN(bk_project)(ax + 2 * m, eb, elo + m, ehi + m);
      KN(bk_project)(ax + 2 * m, tb, tlo + m, thi + m);
      ds[m] = ax[2 * m] * shx + ax[2 * m + 1] * shy;
    }
    long hit = steps;
    for (long j = 0; j < steps && hit == steps; j++) {
      const REAL nj = (REAL)(j + 1);
      int sep = 0;
      for (int m = 0; m < 4 && !sep; m++) {
        REAL d = nj * ds[m];
        sep = (ehi[m] < tlo[m] + d) || (thi[m] + d < elo[m]);
      }
      if (!sep) hit = j;
    }
    if (times[hit] < ttc[bk]) ttc[bk] = times[hit];
  }
}

#endif /* REAL */
