/* The leader search of the IDM agents (nutruck.agents.idm.IDMAgents._leaders) on CPU, and the lanes' bounding
 * boxes of their placement (exact: only comparisons); wrappers: nutruck/agents/_idm_kernels.py.
 *
 * A faithful transcription of the torch code, bit for bit, agent by agent instead of over padded pair tables: the
 * route end, the red-light stop lines on the path, the coarse search of every (agent, object) pair against every
 * COARSE_STRIDE-th window point, the FINE_CANDIDATES nearest candidates along the path (ties in object order),
 * their projection on the full window and the choice of the nearest hit.  Only exact IEEE operations (+ - * /,
 * comparisons, floor, nearbyint for torch's half-to-even round, sqrt); torch's cumsum of float32 sums in double, so
 * do the kernels.  Torch computes the rest between the passes (see _idm_kernels.py).
 *
 * Exact IEEE flags (setup.py).  Written once for REAL; the end of the first part compiles it for float and double
 * by including this file again with REAL defined. */
#ifndef REAL

#include <float.h>
#include <math.h>

#include "../kernels.h"

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#define REAL_EPS FLT_EPSILON
#include "idm_kernels.c"
#undef REAL
#undef KN
#undef MATH
#undef REAL_EPS

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#define REAL_EPS DBL_EPSILON
#include "idm_kernels.c"

#else /* REAL */

static inline REAL KN(idm_clamp01)(REAL t) {  /* torch's clamp(0, 1): NaN stays NaN */
  t = t < (REAL)0 ? (REAL)0 : t;
  return t > (REAL)1 ? (REAL)1 : t;
}

/* pieces of the polyline pts[0 .. np-1] (x, y interleaved), as _segments / geometry.project_on_paths build them; their lengths
   len come from torch (its vectorised float64 hypot need not match libm's) */
static inline void KN(idm_pieces)(const REAL* pts, long np, long stride, const REAL* len, REAL* ax, REAL* ay,
                               REAL* dx, REAL* dy, REAL* dd, REAL* cum, uint8_t* ok) {
  double acc = 0.0;  /* torch's CPU cumsum accumulates in double */
  for (long m = 0; m + 1 < np; m++) {
    const REAL* a = pts + 2 * m * stride;
    const REAL* b = pts + 2 * (m + 1) * stride;
    ax[m] = a[0];
    ay[m] = a[1];
    dx[m] = b[0] - a[0];
    dy[m] = b[1] - a[1];
    REAL q = dx[m] * dx[m] + dy[m] * dy[m];
    dd[m] = q < (REAL)1e-12 ? (REAL)1e-12 : q;
    cum[m] = (REAL)acc;
    acc += (double)len[m];
    ok[m] = len[m] > (REAL)1e-6;
  }
}

/* agents [i0, i1): gap and leader speed from the route end and red lights, what is left to go (ahead), and
   the path window: W points every wspacing from back_len behind (clamped to the route end), win (n, W, 2),
   back its start relative to the agent */
void KN(idm_window)(const KN(idm_window_args) *args, int64_t i0, int64_t i1) {
  const long M = args->M, G = args->G, W = args->W, L = args->L, red_state = args->red_state;
  const REAL *s = args->s, *length = args->length, *v0 = args->v0, *size = args->size;
  const int64_t *seq = args->seq, *b = args->b;
  const REAL *seg_end = args->seg_end, *seg_start = args->seg_start, *path = args->path;
  const int8_t *tl = args->tl;
  const REAL min_len = args->min_len, headway = args->headway, back_len = args->back_len, spacing = args->spacing;
  const REAL wspacing = args->wspacing;
  REAL *gap = args->gap, *vlead = args->vlead, *ahead_out = args->ahead, *back_out = args->back, *win = args->win;
  const REAL inf = (REAL)INFINITY;
  for (long i = i0; i < i1; i++) {
    const REAL si = s[i], half_len = (REAL)0.5 * size[3 * i];
    /* route end: the end of the first lane finishing at least min_len + headway v0 ahead */
    const REAL reach = (si + min_len) + headway * v0[i];
    REAL route_end = inf;
    for (long g = 0; g < G; g++) {
      const REAL e = seq[i * G + g] >= 0 ? seg_end[i * G + g] : inf;
      const REAL c = e >= reach ? e : inf;
      if (c < route_end || isnan(c)) route_end = c;
    }
    if (length[i] < route_end || isnan(length[i])) route_end = length[i];
    const REAL ahead = route_end - si;
    REAL g_best = ahead - half_len;
    /* red lights: the start of a RED lane on the path between the centre and the route end */
    REAL red_gap = inf;
    for (long g = 0; g < G; g++) {
      const long lane = seq[i * G + g];
      const REAL rel = seg_start[i * G + g] - si;
      if (lane >= 0 && tl[b[i] * L + lane] == red_state && rel >= 0 && rel <= ahead) {
        const REAL c = rel - half_len;
        if (c < red_gap || isnan(c)) red_gap = c;
      }
    }
    red_gap = red_gap < (REAL)0 ? (REAL)0 : red_gap;
    if (red_gap < g_best) g_best = red_gap;
    gap[i] = g_best;
    vlead[i] = 0;
    ahead_out[i] = ahead;
    REAL start = si - back_len;
    start = start < (REAL)0 ? (REAL)0 : start;
    start = MATH(floor)(start / spacing) * spacing;
    const REAL* pi = path + i * M * 2;
    REAL* wi = win + i * W * 2;
    for (long w = 0; w < W; w++) {
      const REAL raw = start + (REAL)w * wspacing;
      const REAL warc = raw < route_end || isnan(raw) ? raw : route_end;
      long idx = (long)MATH(nearbyint)(warc / spacing);
      idx = idx < 0 ? 0 : (idx > M - 1 ? M - 1 : idx);
      wi[2 * w] = pi[2 * idx];
      wi[2 * w + 1] = pi[2 * idx + 1];
    }
    back_out[i] = start - si;
  }
}

/* agents [i0, i1): the coarse search over each agent's objects and the fine candidates (k per agent, in
   object order: obj, key, arc, lat, direction dx dy, object heading); clen (n, Wc - 1) and len (n, W - 1) the
   lengths of the coarse and fine pieces */
void KN(idm_candidates)(const KN(idm_candidates_args) *args, int64_t i0, int64_t i1) {
  const long W = args->W, stride = args->stride, J = args->J, k = args->k;
  const REAL *size = args->size, *ahead_in = args->ahead, *back_in = args->back, *win_all = args->win;
  const REAL *clen_all = args->coarse_len, *len_all = args->fine_len;
  const uint8_t *alive = args->alive, *o_valid = args->o_valid;
  const int64_t *count = args->count, *objs = args->objs;
  const REAL *o_xy = args->o_xy, *o_rad = args->o_rad, *o_h = args->o_h;
  const REAL margin = args->margin;
  int64_t *cnt = args->cnt, *fobj = args->fobj;
  REAL *fkey = args->fkey, *farc = args->farc, *flat = args->flat, *fdx = args->fdx, *fdy = args->fdy, *foh = args->foh;
  const REAL inf = (REAL)INFINITY;
  const long Wc = (W - 1) / stride + 1;
  REAL ax[W], ay[W], dx[W], dy[W], dd[W], cum[W];
  uint8_t ok[W];
  REAL cax[Wc], cay[Wc], cdx[Wc], cdy[Wc], cdd[Wc], ccum[Wc];
  uint8_t cok[Wc];
  const long Jn = J > 0 ? J : 1;
  REAL qx[Jn], qy[Jn], qr[Jn], bd[Jn], bt[Jn], bc[Jn], bl[Jn];
  long qc[Jn];
  REAL bex[Jn], bey[Jn], bdx[Jn], bdy[Jn];
  REAL selk[k > 0 ? k : 1];
  long selc[k > 0 ? k : 1];
  for (long i = i0; i < i1; i++) {
    const REAL half_w = (REAL)0.5 * size[3 * i + 1], ahead = ahead_in[i], back = back_in[i];
    const REAL* win = win_all + i * W * 2;
    const REAL* clen = clen_all + i * (Wc - 1);
    const REAL* len = len_all + i * (W - 1);
    long taken = 0;
    if (J > 0 && alive[i]) {  /* a removed agent's candidates all fail the "to go" test */
      KN(idm_pieces)(win, Wc, stride, clen, cax, cay, cdx, cdy, cdd, ccum, cok);
      const REAL lat_lim = half_w + margin, go_lim = ahead + margin;
      /* bounding box of the coarse window: a point farther from it than lat_lim + radius (plus a bound far
         above the rounding of the projection) cannot pass the distance test */
      REAL bx0 = win[0], bx1 = win[0], by0 = win[1], by1 = win[1];
      for (long w = 0; w < Wc; w++) {
        const REAL x = win[2 * w * stride], y = win[2 * w * stride + 1];
        bx0 = x < bx0 ? x : bx0; bx1 = x > bx1 ? x : bx1;
        by0 = y < by0 ? y : by0; by1 = y > by1 ? y : by1;
      }
      const REAL scale = MATH(fabs)(bx0) + MATH(fabs)(bx1) + MATH(fabs)(by0) + MATH(fabs)(by1);
      /* coarse: the surviving objects of the pre-check, then every piece over all of them at once (a loop the
         compiler vectorises: the first minimum of torch's argmin, NaN first), then the tests */
      const long nj = count[i];
      long nq = 0;
      for (long c = 0; c < nj; c++) {
        const long o = objs[i * J + c];
        const REAL x = o_xy[2 * o], y = o_xy[2 * o + 1];
        const REAL gx = x < bx0 ? bx0 - x : x - bx1, gy = y < by0 ? by0 - y : y - by1;
        const REAL lim = lat_lim + o_rad[o];
        const int far = (gx > gy ? gx : gy) > lim + (REAL)(64 * REAL_EPS) * (scale + MATH(fabs)(x) + MATH(fabs)(y) + MATH(fabs)(lim)) + (REAL)1e-6;
        qx[nq] = x; qy[nq] = y; qr[nq] = o_rad[o]; qc[nq] = c;
        nq += o_valid[o] && !far;
      }
      for (long m = 0; m < Wc - 1; m++) {
        const REAL pax = cax[m], pay = cay[m], pdx = cdx[m], pdy = cdy[m], pdd = cdd[m], pcum = ccum[m], plen = clen[m];
        const REAL skip = cok[m] ? (REAL)0 : (REAL)INFINITY;
        for (long c = 0; c < nq; c++) {
          const REAL rx = qx[c] - pax, ry = qy[c] - pay;
          const REAL t = KN(idm_clamp01)((rx * pdx + ry * pdy) / pdd);
          const REAL ex = rx - t * pdx, ey = ry - t * pdy;
          const REAL d2 = (ex * ex + ey * ey) + skip;
          const int take = m == 0 || (!(d2 >= bd[c]) && bd[c] == bd[c]);
          bd[c] = take ? d2 : bd[c];
          bt[c] = take ? t : bt[c];
          bc[c] = take ? pcum : bc[c];
          bl[c] = take ? plen : bl[c];
        }
      }
      for (long e = 0; e < nq; e++) {
        const long c = qc[e];
        const REAL arc = (bc[e] + bt[e] * bl[e]) + back, rad = qr[e];
        if (!(MATH(sqrt)(bd[e]) <= lat_lim + rad && arc + rad >= -margin && arc - rad <= go_lim)) continue;
        if (taken == k && !(arc < selk[k - 1])) continue;
        long p = taken < k ? taken++ : k - 1;
        while (p > 0 && selk[p - 1] > arc) {
          selk[p] = selk[p - 1];
          selc[p] = selc[p - 1];
          p--;
        }
        selk[p] = arc;
        selc[p] = c;
      }
      /* back to object order */
      for (long a = 1; a < taken; a++) {
        const long cc = selc[a];
        const REAL kk = selk[a];
        long p = a;
        while (p > 0 && selc[p - 1] > cc) {
          selc[p] = selc[p - 1];
          selk[p] = selk[p - 1];
          p--;
        }
        selc[p] = cc;
        selk[p] = kk;
      }
      /* fine: the candidates against every piece of the full window, all candidates at once */
      if (taken) KN(idm_pieces)(win, W, 1, len, ax, ay, dx, dy, dd, cum, ok);
      for (long a = 0; a < taken; a++) {
        const long o = objs[i * J + selc[a]];
        qx[a] = o_xy[2 * o];
        qy[a] = o_xy[2 * o + 1];
      }
      for (long m = 0; taken && m < W - 1; m++) {
        const REAL pax = ax[m], pay = ay[m], pdx = dx[m], pdy = dy[m], pdd = dd[m], pcum = cum[m], plen = len[m];
        const int pok = ok[m];
        for (long a = 0; a < taken; a++) {
          const REAL rx = qx[a] - pax, ry = qy[a] - pay;
          const REAL t = KN(idm_clamp01)((rx * pdx + ry * pdy) / pdd);
          const REAL ex = rx - t * pdx, ey = ry - t * pdy;
          const REAL d2 = pok ? ex * ex + ey * ey : (REAL)INFINITY;
          const int take = m == 0 || (!(d2 >= bd[a]) && bd[a] == bd[a]);
          bd[a] = take ? d2 : bd[a];
          bt[a] = take ? t : bt[a];
          bc[a] = take ? pcum : bc[a];
          bl[a] = take ? plen : bl[a];
          bex[a] = take ? ex : bex[a];
          bey[a] = take ? ey : bey[a];
          bdx[a] = take ? pdx : bdx[a];
          bdy[a] = take ? pdy : bdy[a];
        }
      }
      for (long a = 0; a < taken; a++) {
        const long o = objs[i * J + selc[a]];
        const REAL dist = MATH(sqrt)(bd[a]);
        const REAL cross = bdx[a] * bey[a] - bdy[a] * bex[a];
        const long q = i * k + a;
        fobj[q] = o;
        fkey[q] = selk[a];
        farc[q] = (bc[a] + bt[a] * bl[a]) + back;
        flat[q] = isfinite(dist) ? (cross < 0 ? -dist : dist) : inf;
        fdx[q] = bdx[a];
        fdy[q] = bdy[a];
        foh[q] = o_h[o];
      }
    }
    cnt[i] = taken;
    for (long a = taken; a < k; a++) {  /* unused places: harmless values for torch's atan2 / cos / sin */
      const long q = i * k + a;
      fobj[q] = 0; fkey[q] = inf; farc[q] = 0; flat[q] = inf; fdx[q] = 1; fdy[q] = 0; foh[q] = 0;
    }
  }
}

/* agents [i0, i1): the nearest hit among the fine candidates (equal gaps: the nearest along the path, then
   object order) replaces the gap when nearer */
void KN(idm_choose)(const KN(idm_choose_args) *args, int64_t i0, int64_t i1) {
  const long k = args->k;
  const REAL *size = args->size, *ahead = args->ahead, *fkey = args->fkey, *farc = args->farc, *flat = args->flat;
  const REAL *cs = args->cs, *sn = args->sn, *o_len = args->o_len, *o_wid = args->o_wid, *o_speed = args->o_speed;
  const int64_t *cnt = args->cnt, *fobj = args->fobj;
  REAL *gap = args->gap, *vlead = args->vlead;
  for (long i = i0; i < i1; i++) {
    const REAL half_len = (REAL)0.5 * size[3 * i], half_w = (REAL)0.5 * size[3 * i + 1];
    REAL bg = (REAL)INFINITY, bk = (REAL)INFINITY, bv = 0;
    int any = 0;
    for (long a = 0; a < cnt[i]; a++) {
      const long q = i * k + a, o = fobj[q];
      const REAL cd = MATH(fabs)(cs[q]), sd = MATH(fabs)(sn[q]);
      const REAL hl = ((REAL)0.5 * o_len[o]) * cd + ((REAL)0.5 * o_wid[o]) * sd;
      const REAL hw = ((REAL)0.5 * o_len[o]) * sd + ((REAL)0.5 * o_wid[o]) * cd;
      const REAL arc = farc[q];
      if (!(MATH(fabs)(flat[q]) <= half_w + hw && arc + hl >= 0 && arc - hl <= ahead[i])) continue;
      REAL og = (arc - hl) - half_len;
      og = og < (REAL)0 ? (REAL)0 : og;
      if (!any || og < bg || (og == bg && fkey[q] < bk)) {
        any = 1; bg = og; bk = fkey[q]; bv = o_speed[o] * cs[q];
      }
    }
    if (any && bg < gap[i]) {
      gap[i] = bg;
      vlead[i] = bv;
    }
  }
}

#endif /* REAL */
