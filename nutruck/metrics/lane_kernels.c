/* The sequential lane-graph rules of the metrics on CPU (wrappers: nutruck/metrics/_lane_kernels.py).
 *
 * nuPlan's route rules (nutruck.metrics.lanes.get_route, corners_route, the expert-route linked list and the
 * progress walk of nutruck.metrics.progress) carry a small set of lanes from one sample to the next.  Here each
 * rule is one C function that walks the samples of one scenario row after the other, on the same (B, ..., L) bool
 * sets and -1-padded edge lists as the torch code.  The set logic is exact; the floating-point kernels transcribe
 * the torch code operation by operation: lk_near the map view's box distances, lk_polyline_arc
 * nutruck.geometry.project_on_polylines, with its cumulative sums accumulated in double as torch's CPU cumsum
 * does for float32, and torch.linalg.norm of 2-vectors as torch computes it (`fused`).
 *
 * Exact IEEE flags (setup.py).  The rules on floating-point data are written once for REAL, after the set rules;
 * the end of the first part compiles them for float and double by including this file again with REAL defined. */
#ifndef REAL

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../kernels.h"

/* the first set byte of m[i:L] (L where none), skipping zero 8-byte words: the sets are sparse */
static inline int64_t next_set(const uint8_t* m, int64_t i, int64_t L) {
  for (; i + 8 <= L; i += 8) { uint64_t w; memcpy(&w, m + i, 8); if (w) break; }
  for (; i < L; i++) if (m[i]) return i;
  return L;
}
static inline int64_t first_of(const uint8_t* m, int64_t L) { int64_t i = next_set(m, 0, L); return i < L ? i : 0; }
static inline int any_of(const uint8_t* m, int64_t L) { return next_set(m, 0, L) < L; }

/* out |= the edges (lists, -1 padding) of every member of set */
static void add_edges(const uint8_t* set, const int64_t* lists, int64_t L, int64_t S, uint8_t* out) {
  for (int64_t l = next_set(set, 0, L); l < L; l = next_set(set, l + 1, L))
    for (int64_t s = 0; s < S; s++) { int64_t j = lists[l * S + s]; if (j >= 0) out[j] = 1; }
}

/* get_route_obj_with_candidates: out = ins & cand, else (one candidate) ins & its successors; nonempty? */
static int with_candidates(const uint8_t* ins, const uint8_t* cand, const int64_t* succ, int64_t L, int64_t S, uint8_t* out) {
  int found = 0; int64_t cnt = 0, one = 0;
  for (int64_t l = 0; l < L; l++) {
    out[l] = ins[l] & cand[l];
    found |= out[l];
    if (cand[l]) { cnt++; one = l; }
  }
  if (found || cnt != 1) return found;
  for (int64_t s = 0; s < S; s++) {
    int64_t j = succ[one * S + s];
    if (j >= 0 && ins[j]) { out[j] = 1; found = 1; }
  }
  return found;
}

/* get_current_route_objects: the first lane holding the point, else every connector holding it */
static int current_objects(const uint8_t* ins, const uint8_t* conn, int64_t L, uint8_t* out) {
  memset(out, 0, L);
  for (int64_t l = 0; l < L; l++) if (ins[l] && !conn[l]) { out[l] = 1; return 1; }
  int any = 0;
  for (int64_t l = 0; l < L; l++) if (ins[l] && conn[l]) { out[l] = 1; any = 1; }
  return any;
}

/* lanes.take_lanes / put_lanes / lanes_touched on bool sets along the last dim; x of take_lanes and
   lanes_touched is a strided (B, N1, N2, L) view (st: its strides, the last one 1), e.g. a slice of a
   frame's membership tensor */
void lk_take_lanes(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, int64_t Lt, const uint8_t* x, const int64_t* st, const int64_t* idx, uint8_t* out) {
  for (int64_t b = b0; b < b1; b++) {
    const int64_t* ix = idx + b * Lt;
    for (int64_t n1 = 0; n1 < N1; n1++)
      for (int64_t n2 = 0; n2 < N2; n2++) {
        const uint8_t* xr = x + b * st[0] + n1 * st[1] + n2 * st[2];
        uint8_t* o = out + ((b * N1 + n1) * N2 + n2) * Lt;
        for (int64_t j = 0; j < Lt; j++) o[j] = xr[ix[j]];
      }
  }
}

void lk_put_lanes(int64_t b0, int64_t b1, int64_t N, int64_t Lt, int64_t L, const uint8_t* x, const int64_t* idx, const uint8_t* kept, uint8_t* out) {
  for (int64_t b = b0; b < b1; b++) {
    const int64_t* ix = idx + b * Lt;
    const uint8_t* kp = kept + b * Lt;
    for (int64_t n = 0; n < N; n++) {
      const uint8_t* xr = x + (b * N + n) * Lt;
      uint8_t* o = out + (b * N + n) * L;
      for (int64_t j = next_set(xr, 0, Lt); j < Lt; j = next_set(xr, j + 1, Lt)) if (kp[j]) o[ix[j]] = 1;
    }
  }
}

void lk_any_rows(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, const uint8_t* x, const int64_t* st, uint8_t* restrict out) {
  for (int64_t b = b0; b < b1; b++) {
    uint8_t* restrict o = out + b * L;
    for (int64_t n1 = 0; n1 < N1; n1++)
      for (int64_t n2 = 0; n2 < N2; n2++) {
        const uint8_t* restrict xr = x + b * st[0] + n1 * st[1] + n2 * st[2];
        for (int64_t l = 0; l < L; l++) o[l] |= xr[l];
      }
  }
}

void lk_nonempty(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, const uint8_t* x, const int64_t* st, uint8_t* out) {
  for (int64_t b = b0; b < b1; b++)
    for (int64_t n1 = 0; n1 < N1; n1++)
      for (int64_t n2 = 0; n2 < N2; n2++)
        out[(b * N1 + n1) * N2 + n2] = (uint8_t)any_of(x + b * st[0] + n1 * st[1] + n2 * st[2], L);
}

/* get_route's forward pass for rows [b0, b1), resumable: a row whose connector-proximity rule needs the
   distances of sample k stops there (request = 1, next_k = k); called again with pending = 1 and near_lt
   (dist < proximity per lane) it applies them and goes on. */
void lk_get_route(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, const uint8_t* inside, const uint8_t* valid, const uint8_t* in_isec,
                  const uint8_t* conn, const int64_t* succ, const uint8_t* near_lt, uint8_t* pending, int64_t* next_k, uint8_t* request, uint8_t* route) {
  uint8_t zeros[L > 0 ? L : 1], near[L > 0 ? L : 1];
  memset(zeros, 0, sizeof zeros);
  for (int64_t b = b0; b < b1; b++) {
    request[b] = 0;
    int64_t k = next_k[b];
    const uint8_t* cf = conn + b * L;
    const int64_t* sg = succ + b * L * S;
    for (; k < K; k++) {
      const uint8_t* ins = inside + (b * K + k) * L;
      uint8_t* obj = route + (b * K + k) * L;
      const uint8_t* prev = k > 0 ? obj - L : zeros;
      int fresh_needed = !with_candidates(ins, prev, sg, L, S, obj);
      if (fresh_needed) current_objects(ins, cf, L, obj);
      if (fresh_needed && k >= 2) {
        int has_lane = 0, has_conn = 0;
        for (int64_t l = 0; l < L; l++) if (ins[l]) { if (cf[l]) has_conn = 1; else has_lane = 1; }
        if (!has_lane && (has_conn || in_isec[b * K + k]) && any_of(prev, L) && cf[first_of(prev, L)]) {
          if (!pending[b]) { request[b] = 1; next_k[b] = k; goto next_row; }
          pending[b] = 0;
          const uint8_t* lt = near_lt + b * L;
          int keep = 0;
          for (int64_t l = 0; l < L; l++) { near[l] = prev[l] && (lt[l] || ins[l]); keep |= near[l]; }
          if (keep) memcpy(obj, near, L);
        }
      }
      if (!valid[b * K + k]) memset(obj, 0, L);
    }
    next_k[b] = K;
  next_row:;
  }
}

/* remove_extra_lane_connectors: out holds a copy of route on entry */
void lk_remove_extra(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t P, const uint8_t* route, const uint8_t* valid, const uint8_t* conn,
                     const int64_t* pred, uint8_t* out) {
  uint8_t nw[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    const uint8_t* cf = conn + b * L;
    const int64_t* pg = pred + b * L * P;
    for (int64_t k = K - 2; k >= 0; k--) {
      const uint8_t* cur = route + (b * K + k) * L;
      const uint8_t* nxt = out + (b * K + k + 1) * L;
      int64_t n = 0, nn = 0;
      int subset = 1;
      for (int64_t l = 0; l < L; l++) { n += cur[l]; nn += nxt[l]; if (nxt[l] && !cur[l]) subset = 0; }
      if (!(valid[b * K + k] && valid[b * K + k + 1] && n > 1)) continue;
      memcpy(nw, (n > nn && subset) ? nxt : cur, L);
      if (nn > 0) {
        int64_t f = first_of(nxt, L);
        if (!cf[f]) {
          int keep = 0;
          uint8_t inc[L > 0 ? L : 1];
          memset(inc, 0, L);
          for (int64_t p = 0; p < P; p++) { int64_t j = pg[f * P + p]; if (j >= 0) inc[j] = 1; }
          for (int64_t l = 0; l < L; l++) { inc[l] &= cur[l]; keep |= inc[l]; }
          if (keep) memcpy(nw, inc, L);
        }
      }
      memcpy(out + (b * K + k) * L, nw, L);
    }
  }
}

/* extract_corners_route: inside / out (B, K, C, L) */
void lk_corners_route(int64_t b0, int64_t b1, int64_t K, int64_t C, int64_t L, int64_t S, const uint8_t* inside, const uint8_t* valid,
                      const uint8_t* conn, const int64_t* succ, uint8_t* out) {
  uint8_t cand[L > 0 ? L : 1], nxt[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    const uint8_t* cf = conn + b * L;
    const int64_t* sg = succ + b * L * S;
    memset(cand, 0, L);
    for (int64_t k = 0; k < K; k++) {
      memset(nxt, 0, L);
      for (int64_t c = 0; c < C; c++) {
        const uint8_t* ins = inside + ((b * K + k) * C + c) * L;
        uint8_t* obj = out + ((b * K + k) * C + c) * L;
        if (!with_candidates(ins, cand, sg, L, S, obj)) {
          current_objects(ins, cf, L, obj);
          /* sample 1: the devkit adds each corner's fresh objects to the next corners' candidates */
          if (k == 1) for (int64_t l = 0; l < L; l++) cand[l] |= obj[l];
        }
        if (!valid[b * K + k]) memset(obj, 0, L);
        for (int64_t l = 0; l < L; l++) nxt[l] |= obj[l];
      }
      memcpy(cand, nxt, L);
    }
  }
}

/* extract_common_or_connecting_route_objs per sample: sets (B, K, 4, L) FL RL RR FR -> out (B, K) */
void lk_in_common(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, int64_t P, const uint8_t* sets, const int64_t* succ, const int64_t* pred, uint8_t* out) {
  uint8_t rr_o[L > 0 ? L : 1], rl_o[L > 0 ? L : 1], fl_i[L > 0 ? L : 1], fr_i[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    const int64_t* sg = succ + b * L * S;
    const int64_t* pg = pred + b * L * P;
    for (int64_t k = 0; k < K; k++) {
      const uint8_t* fl = sets + (b * K + k) * 4 * L;
      const uint8_t *rl = fl + L, *rr = fl + 2 * L, *fr = fl + 3 * L;
      uint8_t r = 0;
      if (any_of(fl, L) && any_of(rl, L) && any_of(rr, L) && any_of(fr, L)) {
        for (int64_t l = next_set(fl, 0, L); l < L; l = next_set(fl, l + 1, L)) if (rl[l] && rr[l] && fr[l]) { r = 1; break; }
        if (!r) {
          memcpy(rr_o, rr, L); add_edges(rr, sg, L, S, rr_o);
          memcpy(rl_o, rl, L); add_edges(rl, sg, L, S, rl_o);
          int rear = 0;
          for (int64_t l = 0; l < L; l++) if ((rl[l] && rr_o[l]) || (rr[l] && rl_o[l])) { rear = 1; break; }
          if (rear) {
            memcpy(fl_i, fl, L); add_edges(fl, pg, L, P, fl_i);
            memcpy(fr_i, fr, L); add_edges(fr, pg, L, P, fr_i);
            for (int64_t l = 0; l < L; l++) if (fl_i[l] && rr_o[l] && fr_i[l] && rl_o[l]) { r = 1; break; }
          }
        }
      }
      out[b * K + k] = r;
    }
  }
}

/* get_route_simplified + the roadblock linked list: route (B, K, L) -> entries (roadblock, lane), count */
void lk_expert_route(int64_t b0, int64_t b1, int64_t K, int64_t L, const uint8_t* route, const int64_t* rb_of, int64_t* out_rb, int64_t* out_lane, int64_t* count) {
  uint8_t last[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    memset(last, 0, L);
    int started = 0;
    int64_t prev_rb = -1, cnt = 0;
    for (int64_t k = 0; k < K; k++) {
      const uint8_t* r = route + (b * K + k) * L;
      int nonempty = 0, meets = 0;
      for (int64_t l = 0; l < L; l++) { nonempty |= r[l]; meets |= r[l] & last[l]; }
      int append = nonempty && (!started || !meets);
      started |= nonempty;
      if (append) memcpy(last, r, L);
      int64_t lane = first_of(r, L), rb = rb_of[b * L + lane];
      if (append && rb != prev_rb) {
        prev_rb = rb;
        int64_t pos = cnt < K - 1 ? cnt : K - 1;
        out_rb[b * K + pos] = rb;
        out_lane[b * K + pos] = lane;
        cnt++;
      }
    }
    count[b] = cnt;
  }
}

/* the roadblock walk of route_progress: inside (B, K, L), member (B, R, L) -> per sample the entry left
   and entered and whether the walk moved, the last sample that updated the state and the final entry */
void lk_route_walk(int64_t b0, int64_t b1, int64_t K, int64_t R, int64_t L, const uint8_t* inside, const uint8_t* member, const uint8_t* valid,
                   const uint8_t* has_route, int64_t* from_e, int64_t* to_e, uint8_t* moved, int64_t* last_update, int64_t* cur_out) {
  uint8_t in_rb[R > 0 ? R : 1], lane_in_route[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    int64_t cur = 0, last = 0;
    const uint8_t* mb = member + b * R * L;
    memset(lane_in_route, 0, L);
    for (int64_t r = 0; r < R; r++) for (int64_t l = 0; l < L; l++) lane_in_route[l] |= mb[r * L + l];
    for (int64_t k = 1; k < K; k++) {
      const uint8_t* ins = inside + (b * K + k) * L;
      memset(in_rb, 0, R);
      for (int64_t l = next_set(ins, 0, L); l < L; l = next_set(ins, l + 1, L))
        if (lane_in_route[l])
          for (int64_t r = 0; r < R; r++) in_rb[r] |= mb[r * L + l];
      int ok = valid[b * K + k] && has_route[b];
      int in_cur = in_rb[cur];
      int64_t m = 0;
      int ahead = 0;
      for (int64_t r = cur + 1; r < R; r++) if (in_rb[r]) { m = r; ahead = 1; break; }
      int go = ok && !in_cur && ahead;
      from_e[b * K + k] = cur; to_e[b * K + k] = m; moved[b * K + k] = (uint8_t)go;
      if (ok && (in_cur || go)) last = k;
      if (go) cur = m;
    }
    last_update[b] = last;
    cur_out[b] = cur;
  }
}

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "lane_kernels.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "lane_kernels.c"

#else /* REAL */

/* speed_limits: route (B, K, L) -> limit (B, K), NaN where there is no check */
void KN(lk_speed_limits)(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, int64_t P, const uint8_t* route, const uint8_t* valid, const uint8_t* conn,
                          const uint8_t* usable, const REAL* limit, const int64_t* succ, const int64_t* pred, REAL* out) {
  uint8_t edges[L > 0 ? L : 1];
  for (int64_t b = b0; b < b1; b++) {
    const uint8_t* cf = conn + b * L; const uint8_t* us = usable + b * L; const REAL* lim = limit + b * L;
    for (int64_t k = 0; k < K; k++) {
      const uint8_t* r = route + (b * K + k) * L;
      REAL v = NAN;
      if (any_of(r, L) && valid[b * K + k]) {
        int64_t f = first_of(r, L);
        if (!cf[f]) {
          if (us[f]) v = lim[f];
        } else {
          memset(edges, 0, L);
          add_edges(r, succ + b * L * S, L, S, edges);
          add_edges(r, pred + b * L * P, L, P, edges);
          int any = 0, ok = 1;
          REAL mx = -INFINITY;
          for (int64_t l = 0; l < L; l++) {
            if (!edges[l]) continue;
            any = 1;
            if (!us[l]) ok = 0;
            REAL x = lim[l];
            if (x != x || mx != mx) mx = (x != x) ? x : mx; else if (x > mx) mx = x;
          }
          if (any && ok) v = mx;
        }
      }
      out[b * K + k] = v;
    }
  }
}

/* frame._near: box g of bounds (B, G, 4) comes within sqrt(m2) of a valid box of boxes (B, M, 4) */
void KN(lk_near)(int64_t b0, int64_t b1, int64_t G, int64_t M, const REAL* bounds, const REAL* boxes, const uint8_t* boxes_ok, REAL m2, uint8_t* out) {
  for (int64_t b = b0; b < b1; b++) {
    const REAL* bx = boxes + b * M * 4;
    for (int64_t g = 0; g < G; g++) {
      const REAL* q = bounds + (b * G + g) * 4;
      uint8_t hit = 0;
      for (int64_t m = 0; m < M && !hit; m++) {
        if (!boxes_ok[b * M + m]) continue;
        const REAL* p = bx + m * 4;
        /* torch.maximum and clamp propagate NaN, and a NaN distance is never within the margin */
        REAL ax = q[0] - p[2], bxx = p[0] - q[2], ay = q[1] - p[3], byy = p[1] - q[3];
        if (ax != ax || bxx != bxx || ay != ay || byy != byy) continue;
        REAL dx = ax > bxx ? ax : bxx, dy = ay > byy ? ay : byy;
        dx = dx < 0 ? 0 : dx;
        dy = dy < 0 ? 0 : dy;
        hit = dx * dx + dy * dy <= m2;
      }
      out[b * G + g] = hit;
    }
  }
}

/* torch.linalg.norm of a 2-vector: torch's reduction is sqrt(y * y + x * x) with the sum fused into an fma
   on CPUs whose kernels are built with FMA (fused = 1), plain otherwise (see nutruck._cbuild.norm2_mode) */
static inline REAL KN(lk_norm2)(REAL x, REAL y, int fused) { return MATH(sqrt)(fused ? MATH(fma)(y, y, x * x) : x * x + y * y); }

/* project_on_polylines' arc for one point per line: points (n, 2) on lines[rows[i]] (rows NULL: line i)
   of lines (., P, 2), pv (., P) */
void KN(lk_polyline_arc)(int64_t i0, int64_t i1, int64_t P, int fused, const REAL* points, const REAL* lines, const uint8_t* pv, const int64_t* rows, REAL* out) {
  const int64_t E = P > 1 ? P - 1 : 1;
  REAL seg[E], cum[E], tt[E], dist[E];
  for (int64_t i = i0; i < i1; i++) {
    int64_t li = rows ? rows[i] : i;
    const REAL* ln = lines + li * P * 2;
    const uint8_t* v = pv + li * P;
    const REAL px = points[2 * i], py = points[2 * i + 1];
    if (P < 2) { out[i] = 0; continue; }
    /* every segment at once (branch-free, so the compiler vectorises it; IEEE results are the same) */
    for (int64_t j = 0; j < P - 1; j++) {
      REAL ax = ln[2 * j], ay = ln[2 * j + 1];
      REAL dx = ln[2 * j + 2] - ax, dy = ln[2 * j + 3] - ay;
      int ok = v[j] & v[j + 1];
      seg[j] = KN(lk_norm2)(dx, dy, fused) * (REAL)ok;
      REAL dd = dx * dx + dy * dy;
      dd = (dd >= (REAL)1e-12 || dd != dd) ? dd : (REAL)1e-12;
      REAL t = ((px - ax) * dx + (py - ay) * dy) / dd;
      t = t < 0 ? 0 : t;
      t = t > 1 ? 1 : t; /* a NaN passes both */
      REAL ex = px - (ax + t * dx), ey = py - (ay + t * dy);
      REAL d = KN(lk_norm2)(ex, ey, fused);
      dist[j] = ok ? d : (REAL)INFINITY;
      tt[j] = t;
    }
    double acc = 0;
    cum[0] = 0;
    for (int64_t j = 0; j + 1 < P - 1; j++) { acc += seg[j]; cum[j + 1] = (REAL)acc; }
    /* argmin: the first minimum, a NaN counting as the minimum */
    int64_t best = 0;
    REAL bestd = dist[0];
    for (int64_t j = 1; j < P - 1 && bestd == bestd; j++)
      if (dist[j] < bestd || dist[j] != dist[j]) { best = j; bestd = dist[j]; }
    out[i] = cum[best] + tt[best] * seg[best];
  }
}

#endif /* REAL */
