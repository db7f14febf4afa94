"""C kernels for the sequential lane-graph rules of the metrics (CPU fast path).

nuPlan's route rules (:func:`nutruck.metrics.lanes.get_route`, ``corners_route``, the expert-route linked
list and the progress walk of :mod:`nutruck.metrics.progress`) carry a small set of lanes from one sample
to the next.  In torch that is a Python loop over the K samples with a dozen tiny batched ops per step;
here each rule is one C function that walks the samples of one scenario row after the other, on the same
``(B, ..., L)`` bool sets and ``-1``-padded edge lists as the torch code.  The set logic is exact; the
floating-point kernels transcribe the torch code operation by operation (built with
``_cbuild.EXACT_FLAGS``): :func:`near_boxes` the map view's box distances and :func:`polyline_arc`
:func:`nutruck.geometry.project_on_polylines`, with its cumulative sums accumulated in double as torch's
CPU ``cumsum`` does for float32, and ``torch.linalg.norm`` of 2-vectors as ``sqrt(fma(y, y, x * x))``
where torch's own kernels fuse it (checked against torch once per process, see :func:`nutruck._cbuild.norm2_mode`), so
every result is bit-identical to the torch code.

The torch code stays the reference and the fallback: every entry point here is only called when
:func:`usable` holds (library built, CPU tensors, no autograd); a distance that ``get_route``'s
connector-proximity rule needs is computed by the torch geometry between C calls.
"""

from __future__ import annotations

import ctypes
import math

import torch

from .. import _cbuild

_SOURCE_SETS = r"""
#include <stdint.h>
#include <string.h>
#include <math.h>
typedef unsigned char u8;
typedef int64_t i64;

/* the first set byte of m[i:L] (L where none), skipping zero 8-byte words: the sets are sparse */
static inline i64 next_set(const u8* m, i64 i, i64 L) {
  for (; i + 8 <= L; i += 8) { uint64_t w; memcpy(&w, m + i, 8); if (w) break; }
  for (; i < L; i++) if (m[i]) return i;
  return L;
}
static inline i64 first_of(const u8* m, i64 L) { i64 i = next_set(m, 0, L); return i < L ? i : 0; }
static inline int any_of(const u8* m, i64 L) { return next_set(m, 0, L) < L; }

/* out |= the edges (lists, -1 padding) of every member of set */
static void add_edges(const u8* set, const i64* lists, i64 L, i64 S, u8* out) {
  for (i64 l = next_set(set, 0, L); l < L; l = next_set(set, l + 1, L))
    for (i64 s = 0; s < S; s++) { i64 j = lists[l * S + s]; if (j >= 0) out[j] = 1; }
}

/* get_route_obj_with_candidates: out = ins & cand, else (one candidate) ins & its successors; nonempty? */
static int with_candidates(const u8* ins, const u8* cand, const i64* succ, i64 L, i64 S, u8* out) {
  int found = 0; i64 cnt = 0, one = 0;
  for (i64 l = 0; l < L; l++) {
    out[l] = ins[l] & cand[l];
    found |= out[l];
    if (cand[l]) { cnt++; one = l; }
  }
  if (found || cnt != 1) return found;
  for (i64 s = 0; s < S; s++) {
    i64 j = succ[one * S + s];
    if (j >= 0 && ins[j]) { out[j] = 1; found = 1; }
  }
  return found;
}

/* get_current_route_objects: the first lane holding the point, else every connector holding it */
static int current_objects(const u8* ins, const u8* conn, i64 L, u8* out) {
  memset(out, 0, L);
  for (i64 l = 0; l < L; l++) if (ins[l] && !conn[l]) { out[l] = 1; return 1; }
  int any = 0;
  for (i64 l = 0; l < L; l++) if (ins[l] && conn[l]) { out[l] = 1; any = 1; }
  return any;
}

/* lanes.take_lanes / put_lanes / lanes_touched on bool sets along the last dim; x of take_lanes and
   lanes_touched is a strided (B, N1, N2, L) view (st: its strides, the last one 1), e.g. a slice of a
   frame's membership tensor */
void lk_take_lanes(i64 b0, i64 b1, i64 N1, i64 N2, i64 L, i64 Lt, const u8* x, const i64* st, const i64* idx, u8* out) {
  for (i64 b = b0; b < b1; b++) {
    const i64* ix = idx + b * Lt;
    for (i64 n1 = 0; n1 < N1; n1++)
      for (i64 n2 = 0; n2 < N2; n2++) {
        const u8* xr = x + b * st[0] + n1 * st[1] + n2 * st[2];
        u8* o = out + ((b * N1 + n1) * N2 + n2) * Lt;
        for (i64 j = 0; j < Lt; j++) o[j] = xr[ix[j]];
      }
  }
}

void lk_put_lanes(i64 b0, i64 b1, i64 N, i64 Lt, i64 L, const u8* x, const i64* idx, const u8* kept, u8* out) {
  for (i64 b = b0; b < b1; b++) {
    const i64* ix = idx + b * Lt;
    const u8* kp = kept + b * Lt;
    for (i64 n = 0; n < N; n++) {
      const u8* xr = x + (b * N + n) * Lt;
      u8* o = out + (b * N + n) * L;
      for (i64 j = next_set(xr, 0, Lt); j < Lt; j = next_set(xr, j + 1, Lt)) if (kp[j]) o[ix[j]] = 1;
    }
  }
}

void lk_any_rows(i64 b0, i64 b1, i64 N1, i64 N2, i64 L, const u8* x, const i64* st, u8* restrict out) {
  for (i64 b = b0; b < b1; b++) {
    u8* restrict o = out + b * L;
    for (i64 n1 = 0; n1 < N1; n1++)
      for (i64 n2 = 0; n2 < N2; n2++) {
        const u8* restrict xr = x + b * st[0] + n1 * st[1] + n2 * st[2];
        for (i64 l = 0; l < L; l++) o[l] |= xr[l];
      }
  }
}

void lk_nonempty(i64 b0, i64 b1, i64 N1, i64 N2, i64 L, const u8* x, const i64* st, u8* out) {
  for (i64 b = b0; b < b1; b++)
    for (i64 n1 = 0; n1 < N1; n1++)
      for (i64 n2 = 0; n2 < N2; n2++)
        out[(b * N1 + n1) * N2 + n2] = (u8)any_of(x + b * st[0] + n1 * st[1] + n2 * st[2], L);
}

/* get_route's forward pass for rows [b0, b1), resumable: a row whose connector-proximity rule needs the
   distances of sample k stops there (request = 1, next_k = k); called again with pending = 1 and near_lt
   (dist < proximity per lane) it applies them and goes on. */
void lk_get_route(i64 b0, i64 b1, i64 K, i64 L, i64 S, const u8* inside, const u8* valid, const u8* in_isec,
                  const u8* conn, const i64* succ, const u8* near_lt, u8* pending, i64* next_k, u8* request, u8* route) {
  u8 zeros[L > 0 ? L : 1], near[L > 0 ? L : 1];
  memset(zeros, 0, sizeof zeros);
  for (i64 b = b0; b < b1; b++) {
    request[b] = 0;
    i64 k = next_k[b];
    const u8* cf = conn + b * L;
    const i64* sg = succ + b * L * S;
    for (; k < K; k++) {
      const u8* ins = inside + (b * K + k) * L;
      u8* obj = route + (b * K + k) * L;
      const u8* prev = k > 0 ? obj - L : zeros;
      int fresh_needed = !with_candidates(ins, prev, sg, L, S, obj);
      if (fresh_needed) current_objects(ins, cf, L, obj);
      if (fresh_needed && k >= 2) {
        int has_lane = 0, has_conn = 0;
        for (i64 l = 0; l < L; l++) if (ins[l]) { if (cf[l]) has_conn = 1; else has_lane = 1; }
        if (!has_lane && (has_conn || in_isec[b * K + k]) && any_of(prev, L) && cf[first_of(prev, L)]) {
          if (!pending[b]) { request[b] = 1; next_k[b] = k; goto next_row; }
          pending[b] = 0;
          const u8* lt = near_lt + b * L;
          int keep = 0;
          for (i64 l = 0; l < L; l++) { near[l] = prev[l] && (lt[l] || ins[l]); keep |= near[l]; }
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
void lk_remove_extra(i64 b0, i64 b1, i64 K, i64 L, i64 P, const u8* route, const u8* valid, const u8* conn,
                     const i64* pred, u8* out) {
  u8 nw[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    const u8* cf = conn + b * L;
    const i64* pg = pred + b * L * P;
    for (i64 k = K - 2; k >= 0; k--) {
      const u8* cur = route + (b * K + k) * L;
      const u8* nxt = out + (b * K + k + 1) * L;
      i64 n = 0, nn = 0;
      int subset = 1;
      for (i64 l = 0; l < L; l++) { n += cur[l]; nn += nxt[l]; if (nxt[l] && !cur[l]) subset = 0; }
      if (!(valid[b * K + k] && valid[b * K + k + 1] && n > 1)) continue;
      memcpy(nw, (n > nn && subset) ? nxt : cur, L);
      if (nn > 0) {
        i64 f = first_of(nxt, L);
        if (!cf[f]) {
          int keep = 0;
          u8 inc[L > 0 ? L : 1];
          memset(inc, 0, L);
          for (i64 p = 0; p < P; p++) { i64 j = pg[f * P + p]; if (j >= 0) inc[j] = 1; }
          for (i64 l = 0; l < L; l++) { inc[l] &= cur[l]; keep |= inc[l]; }
          if (keep) memcpy(nw, inc, L);
        }
      }
      memcpy(out + (b * K + k) * L, nw, L);
    }
  }
}

/* extract_corners_route: inside / out (B, K, C, L) */
void lk_corners_route(i64 b0, i64 b1, i64 K, i64 C, i64 L, i64 S, const u8* inside, const u8* valid,
                      const u8* conn, const i64* succ, u8* out) {
  u8 cand[L > 0 ? L : 1], nxt[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    const u8* cf = conn + b * L;
    const i64* sg = succ + b * L * S;
    memset(cand, 0, L);
    for (i64 k = 0; k < K; k++) {
      memset(nxt, 0, L);
      for (i64 c = 0; c < C; c++) {
        const u8* ins = inside + ((b * K + k) * C + c) * L;
        u8* obj = out + ((b * K + k) * C + c) * L;
        if (!with_candidates(ins, cand, sg, L, S, obj)) {
          current_objects(ins, cf, L, obj);
          /* sample 1: the devkit adds each corner's fresh objects to the next corners' candidates */
          if (k == 1) for (i64 l = 0; l < L; l++) cand[l] |= obj[l];
        }
        if (!valid[b * K + k]) memset(obj, 0, L);
        for (i64 l = 0; l < L; l++) nxt[l] |= obj[l];
      }
      memcpy(cand, nxt, L);
    }
  }
}

/* extract_common_or_connecting_route_objs per sample: sets (B, K, 4, L) FL RL RR FR -> out (B, K) */
void lk_in_common(i64 b0, i64 b1, i64 K, i64 L, i64 S, i64 P, const u8* sets, const i64* succ, const i64* pred, u8* out) {
  u8 rr_o[L > 0 ? L : 1], rl_o[L > 0 ? L : 1], fl_i[L > 0 ? L : 1], fr_i[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    const i64* sg = succ + b * L * S;
    const i64* pg = pred + b * L * P;
    for (i64 k = 0; k < K; k++) {
      const u8* fl = sets + (b * K + k) * 4 * L;
      const u8 *rl = fl + L, *rr = fl + 2 * L, *fr = fl + 3 * L;
      u8 r = 0;
      if (any_of(fl, L) && any_of(rl, L) && any_of(rr, L) && any_of(fr, L)) {
        for (i64 l = next_set(fl, 0, L); l < L; l = next_set(fl, l + 1, L)) if (rl[l] && rr[l] && fr[l]) { r = 1; break; }
        if (!r) {
          memcpy(rr_o, rr, L); add_edges(rr, sg, L, S, rr_o);
          memcpy(rl_o, rl, L); add_edges(rl, sg, L, S, rl_o);
          int rear = 0;
          for (i64 l = 0; l < L; l++) if ((rl[l] && rr_o[l]) || (rr[l] && rl_o[l])) { rear = 1; break; }
          if (rear) {
            memcpy(fl_i, fl, L); add_edges(fl, pg, L, P, fl_i);
            memcpy(fr_i, fr, L); add_edges(fr, pg, L, P, fr_i);
            for (i64 l = 0; l < L; l++) if (fl_i[l] && rr_o[l] && fr_i[l] && rl_o[l]) { r = 1; break; }
          }
        }
      }
      out[b * K + k] = r;
    }
  }
}

/* get_route_simplified + the roadblock linked list: route (B, K, L) -> entries (roadblock, lane), count */
void lk_expert_route(i64 b0, i64 b1, i64 K, i64 L, const u8* route, const i64* rb_of, i64* out_rb, i64* out_lane, i64* count) {
  u8 last[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    memset(last, 0, L);
    int started = 0;
    i64 prev_rb = -1, cnt = 0;
    for (i64 k = 0; k < K; k++) {
      const u8* r = route + (b * K + k) * L;
      int nonempty = 0, meets = 0;
      for (i64 l = 0; l < L; l++) { nonempty |= r[l]; meets |= r[l] & last[l]; }
      int append = nonempty && (!started || !meets);
      started |= nonempty;
      if (append) memcpy(last, r, L);
      i64 lane = first_of(r, L), rb = rb_of[b * L + lane];
      if (append && rb != prev_rb) {
        prev_rb = rb;
        i64 pos = cnt < K - 1 ? cnt : K - 1;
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
void lk_route_walk(i64 b0, i64 b1, i64 K, i64 R, i64 L, const u8* inside, const u8* member, const u8* valid,
                   const u8* has_route, i64* from_e, i64* to_e, u8* moved, i64* last_update, i64* cur_out) {
  u8 in_rb[R > 0 ? R : 1], lane_in_route[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    i64 cur = 0, last = 0;
    const u8* mb = member + b * R * L;
    memset(lane_in_route, 0, L);
    for (i64 r = 0; r < R; r++) for (i64 l = 0; l < L; l++) lane_in_route[l] |= mb[r * L + l];
    for (i64 k = 1; k < K; k++) {
      const u8* ins = inside + (b * K + k) * L;
      memset(in_rb, 0, R);
      for (i64 l = next_set(ins, 0, L); l < L; l = next_set(ins, l + 1, L))
        if (lane_in_route[l])
          for (i64 r = 0; r < R; r++) in_rb[r] |= mb[r * L + l];
      int ok = valid[b * K + k] && has_route[b];
      int in_cur = in_rb[cur];
      i64 m = 0;
      int ahead = 0;
      for (i64 r = cur + 1; r < R; r++) if (in_rb[r]) { m = r; ahead = 1; break; }
      int go = ok && !in_cur && ahead;
      from_e[b * K + k] = cur; to_e[b * K + k] = m; moved[b * K + k] = (u8)go;
      if (ok && (in_cur || go)) last = k;
      if (go) cur = m;
    }
    last_update[b] = last;
    cur_out[b] = cur;
  }
}
"""

_TEMPLATE_REAL = r"""
/* speed_limits: route (B, K, L) -> limit (B, K), NaN where there is no check */
void lk_speed_limits_REAL(i64 b0, i64 b1, i64 K, i64 L, i64 S, i64 P, const u8* route, const u8* valid, const u8* conn,
                          const u8* usable, const REAL* limit, const i64* succ, const i64* pred, REAL* out) {
  u8 edges[L > 0 ? L : 1];
  for (i64 b = b0; b < b1; b++) {
    const u8* cf = conn + b * L; const u8* us = usable + b * L; const REAL* lim = limit + b * L;
    for (i64 k = 0; k < K; k++) {
      const u8* r = route + (b * K + k) * L;
      REAL v = NAN;
      if (any_of(r, L) && valid[b * K + k]) {
        i64 f = first_of(r, L);
        if (!cf[f]) {
          if (us[f]) v = lim[f];
        } else {
          memset(edges, 0, L);
          add_edges(r, succ + b * L * S, L, S, edges);
          add_edges(r, pred + b * L * P, L, P, edges);
          int any = 0, ok = 1;
          REAL mx = -INFINITY;
          for (i64 l = 0; l < L; l++) {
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
void lk_near_REAL(i64 b0, i64 b1, i64 G, i64 M, const REAL* bounds, const REAL* boxes, const u8* boxes_ok, REAL m2, u8* out) {
  for (i64 b = b0; b < b1; b++) {
    const REAL* bx = boxes + b * M * 4;
    for (i64 g = 0; g < G; g++) {
      const REAL* q = bounds + (b * G + g) * 4;
      u8 hit = 0;
      for (i64 m = 0; m < M && !hit; m++) {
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
static inline REAL norm2_REAL(REAL x, REAL y, int fused) { return SQRT(fused ? FMA(y, y, x * x) : x * x + y * y); }

/* project_on_polylines' arc for one point per line: points (n, 2) on lines[rows[i]] (rows NULL: line i)
   of lines (., P, 2), pv (., P) */
void lk_polyline_arc_REAL(i64 i0, i64 i1, i64 P, int fused, const REAL* points, const REAL* lines, const u8* pv, const i64* rows, REAL* out) {
  const i64 E = P > 1 ? P - 1 : 1;
  REAL seg[E], cum[E], tt[E], dist[E];
  for (i64 i = i0; i < i1; i++) {
    i64 li = rows ? rows[i] : i;
    const REAL* ln = lines + li * P * 2;
    const u8* v = pv + li * P;
    const REAL px = points[2 * i], py = points[2 * i + 1];
    if (P < 2) { out[i] = 0; continue; }
    /* every segment at once (branch-free, so the compiler vectorises it; IEEE results are the same) */
    for (i64 j = 0; j < P - 1; j++) {
      REAL ax = ln[2 * j], ay = ln[2 * j + 1];
      REAL dx = ln[2 * j + 2] - ax, dy = ln[2 * j + 3] - ay;
      int ok = v[j] & v[j + 1];
      seg[j] = norm2_REAL(dx, dy, fused) * (REAL)ok;
      REAL dd = dx * dx + dy * dy;
      dd = (dd >= (REAL)1e-12 || dd != dd) ? dd : (REAL)1e-12;
      REAL t = ((px - ax) * dx + (py - ay) * dy) / dd;
      t = t < 0 ? 0 : t;
      t = t > 1 ? 1 : t; /* a NaN passes both */
      REAL ex = px - (ax + t * dx), ey = py - (ay + t * dy);
      REAL d = norm2_REAL(ex, ey, fused);
      dist[j] = ok ? d : (REAL)INFINITY;
      tt[j] = t;
    }
    ACC acc = 0;
    cum[0] = 0;
    for (i64 j = 0; j + 1 < P - 1; j++) { acc += seg[j]; cum[j + 1] = (REAL)acc; }
    /* argmin: the first minimum, a NaN counting as the minimum */
    i64 best = 0;
    REAL bestd = dist[0];
    for (i64 j = 1; j < P - 1 && bestd == bestd; j++)
      if (dist[j] < bestd || dist[j] != dist[j]) { best = j; bestd = dist[j]; }
    out[i] = cum[best] + tt[best] * seg[best];
  }
}
"""

_SOURCE = _SOURCE_SETS + "".join(
    _TEMPLATE_REAL.replace("REAL", real).replace("ACC", "double").replace("SQRT", sqrt).replace("FMA", fma)
    for real, sqrt, fma in (("float", "sqrtf", "fmaf"), ("double", "sqrt", "fma"))
)
# the float32 instance's ACC double matches torch's CPU cumsum, which accumulates float32 in double

_P = ctypes.c_void_p
_I = ctypes.c_int64
_SIGNATURES = {
    "lk_take_lanes": [_I] * 6 + [_P] * 4,
    "lk_put_lanes": [_I] * 5 + [_P] * 4,
    "lk_any_rows": [_I] * 5 + [_P] * 3,
    "lk_nonempty": [_I] * 5 + [_P] * 3,
    "lk_get_route": [_I] * 5 + [_P] * 10,
    "lk_remove_extra": [_I] * 5 + [_P] * 5,
    "lk_corners_route": [_I] * 6 + [_P] * 5,
    "lk_in_common": [_I] * 6 + [_P] * 4,
    "lk_expert_route": [_I] * 4 + [_P] * 5,
    "lk_route_walk": [_I] * 5 + [_P] * 9,
    "lk_speed_limits_float": [_I] * 6 + [_P] * 8,
    "lk_speed_limits_double": [_I] * 6 + [_P] * 8,
    "lk_polyline_arc_float": [_I] * 3 + [ctypes.c_int] + [_P] * 5,
    "lk_polyline_arc_double": [_I] * 3 + [ctypes.c_int] + [_P] * 5,
    "lk_near_float": [_I] * 4 + [_P] * 3 + [ctypes.c_float, _P],
    "lk_near_double": [_I] * 4 + [_P] * 3 + [ctypes.c_double, _P],
}


def library() -> ctypes.CDLL | None:
    """The built kernels, or ``None`` (no compiler, build failure, ``NUTRUCK_NO_FASTPATH=1``)."""
    return _cbuild.load("lane_kernels", _SOURCE, _cbuild.EXACT_FLAGS, declare=_declare)


def _declare(lib: ctypes.CDLL) -> None:
    for name, args in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None


def usable(*tensors: torch.Tensor) -> bool:
    """The C path applies: the library is there and every tensor is a CPU tensor outside autograd."""
    if any(t.device.type != "cpu" or t.requires_grad for t in tensors):
        return False
    return library() is not None


def _u8(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.uint8) if t.dtype == torch.bool else t.to(torch.uint8).contiguous()


def _i64(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.int64).contiguous()


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _rows(fn, n: int) -> None:
    _cbuild.parallel(fn, n)


def _strided(x: torch.Tensor) -> tuple[torch.Tensor, int, int, torch.Tensor]:
    """A bool ``(B, ..., L)`` set as a strided ``(B, N1, N2, L)`` byte view (copied only where the last dim
    is not contiguous or there are more than two middle dims): ``(bytes, N1, N2, strides)``."""
    if x.dim() > 4 or x.stride(-1) != 1:
        x = x.contiguous().reshape(x.shape[0], -1, 1, x.shape[-1])
    while x.dim() < 4:
        x = x.unsqueeze(1)
    return x.view(torch.uint8), x.shape[1], x.shape[2], torch.tensor(x.stride()[:3], dtype=torch.int64)


def take_lanes(x, idx):
    """:func:`nutruck.metrics.lanes.take_lanes` of a bool ``x``."""
    lib = library()
    B, L, Lt = x.shape[0], x.shape[-1], idx.shape[1]
    xs, N1, N2, st = _strided(x)
    ix = _i64(idx)
    out = torch.empty(*x.shape[:-1], Lt, dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_take_lanes(lo, hi, N1, N2, L, Lt, _ptr(xs), _ptr(st), _ptr(ix), _ptr(ot)), B)
    return out


def put_lanes(x, idx, kept, L):
    """:func:`nutruck.metrics.lanes.put_lanes` of a bool ``x``."""
    lib = library()
    B, Lt = x.shape[0], x.shape[-1]
    N = math.prod(x.shape[1:-1])
    xs, ix, kp = _u8(x), _i64(idx), _u8(kept)
    out = torch.zeros(*x.shape[:-1], L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_put_lanes(lo, hi, N, Lt, L, _ptr(xs), _ptr(ix), _ptr(kp), _ptr(ot)), B)
    return out


def lanes_touched(*sets):
    """:func:`nutruck.metrics.lanes.lanes_touched` of bool sets."""
    lib = library()
    B, L = sets[0].shape[0], sets[0].shape[-1]
    out = torch.zeros(B, L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    for x in sets:
        xs, N1, N2, st = _strided(x)
        _rows(lambda lo, hi: lib.lk_any_rows(lo, hi, N1, N2, L, _ptr(xs), _ptr(st), _ptr(ot)), B)
    return out


def nonempty(x):
    """:func:`nutruck.metrics.lanes.nonempty` of a bool set."""
    lib = library()
    B, L = x.shape[0], x.shape[-1]
    xs, N1, N2, st = _strided(x)
    out = torch.empty(x.shape[:-1], dtype=torch.bool)
    ot = out.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_nonempty(lo, hi, N1, N2, L, _ptr(xs), _ptr(st), _ptr(ot)), B)
    return out


def get_route(inside, valid, points, in_intersection, is_connector, successor, lane_polygon, lane_polygon_valid, proximity):
    """:func:`nutruck.metrics.lanes.get_route` (same arguments and result)."""
    from ..geometry import points_polygon_boundary_distance

    lib = library()
    B, K, L = inside.shape
    ins, val, isec, conn = _u8(inside), _u8(valid), _u8(in_intersection), _u8(is_connector)
    succ = _i64(successor[0])
    S = succ.shape[-1]
    route = torch.zeros(B, K, L, dtype=torch.bool)
    rt = route.view(torch.uint8)
    near = torch.zeros(B, L, dtype=torch.bool)
    pending = torch.zeros(B, dtype=torch.uint8)
    request = torch.zeros(B, dtype=torch.uint8)
    next_k = torch.zeros(B, dtype=torch.int64)
    while True:
        _rows(lambda lo, hi: lib.lk_get_route(lo, hi, K, L, S, _ptr(ins), _ptr(val), _ptr(isec), _ptr(conn), _ptr(succ),
                                              _ptr(near), _ptr(pending), _ptr(next_k), _ptr(request), _ptr(rt)), B)
        rows = request.nonzero().flatten()
        if rows.numel() == 0:
            break
        # the rows stopped at a connector-proximity rule: their distances, as the torch loop computes them
        ks = next_k[rows]
        dist = points_polygon_boundary_distance(points[rows, ks][:, None], lane_polygon[rows], lane_polygon_valid[rows])[:, 0]
        near[rows] = dist < proximity
        pending[rows] = 1
    return remove_extra_lane_connectors(route, valid, is_connector, successor)


def remove_extra_lane_connectors(route, valid, is_connector, successor):
    """:func:`nutruck.metrics.lanes.remove_extra_lane_connectors`."""
    lib = library()
    B, K, L = route.shape
    rt, val, conn, pred = _u8(route), _u8(valid), _u8(is_connector), _i64(successor[1])
    out = route.clone().contiguous()
    ot = out.view(torch.uint8)
    P = pred.shape[-1]
    _rows(lambda lo, hi: lib.lk_remove_extra(lo, hi, K, L, P, _ptr(rt), _ptr(val), _ptr(conn), _ptr(pred), _ptr(ot)), B)
    return out


def corners_route(inside, valid, is_connector, successor):
    """:func:`nutruck.metrics.lanes.corners_route`."""
    lib = library()
    B, K, C, L = inside.shape
    ins, val, conn, succ = _u8(inside), _u8(valid), _u8(is_connector), _i64(successor[0])
    out = torch.zeros(B, K, C, L, dtype=torch.bool)
    ot = out.view(torch.uint8)
    S = succ.shape[-1]
    _rows(lambda lo, hi: lib.lk_corners_route(lo, hi, K, C, L, S, _ptr(ins), _ptr(val), _ptr(conn), _ptr(succ), _ptr(ot)), B)
    return out


def in_common_or_connected_route(corner_sets, successor):
    """:func:`nutruck.metrics.lanes.in_common_or_connected_route`."""
    lib = library()
    B, K, C, L = corner_sets.shape
    sets, succ, pred = _u8(corner_sets), _i64(successor[0]), _i64(successor[1])
    out = torch.zeros(B, K, dtype=torch.bool)
    ot = out.view(torch.uint8)
    S, P = succ.shape[-1], pred.shape[-1]
    _rows(lambda lo, hi: lib.lk_in_common(lo, hi, K, L, S, P, _ptr(sets), _ptr(succ), _ptr(pred), _ptr(ot)), B)
    return out


def expert_route_entries(route, rb_of):
    """The loop of :func:`nutruck.metrics.progress.expert_route`: ``(roadblock (B, K), lane (B, K), count (B,))``."""
    lib = library()
    B, K, L = route.shape
    rt, rb = _u8(route), _i64(rb_of)
    out_rb = torch.full((B, K), -1, dtype=torch.int64)
    out_lane = torch.zeros(B, K, dtype=torch.int64)
    count = torch.zeros(B, dtype=torch.int64)
    _rows(lambda lo, hi: lib.lk_expert_route(lo, hi, K, L, _ptr(rt), _ptr(rb), _ptr(out_rb), _ptr(out_lane), _ptr(count)), B)
    return out_rb, out_lane, count


def route_walk(inside, member, valid, has_route):
    """The roadblock walk of :func:`nutruck.metrics.progress.route_progress`:
    ``(from_e (B, K), to_e (B, K), moved (B, K), last_update (B,), cur (B,))``."""
    lib = library()
    B, K, L = inside.shape
    R = member.shape[1]
    ins, mb, val, hr = _u8(inside), _u8(member), _u8(valid), _u8(has_route)
    from_e = torch.zeros(B, K, dtype=torch.int64)
    to_e = torch.zeros(B, K, dtype=torch.int64)
    moved = torch.zeros(B, K, dtype=torch.bool)
    last = torch.zeros(B, dtype=torch.int64)
    cur = torch.zeros(B, dtype=torch.int64)
    mv = moved.view(torch.uint8)
    _rows(lambda lo, hi: lib.lk_route_walk(lo, hi, K, R, L, _ptr(ins), _ptr(mb), _ptr(val), _ptr(hr), _ptr(from_e), _ptr(to_e),
                                           _ptr(mv), _ptr(last), _ptr(cur)), B)
    return from_e, to_e, moved, last, cur


def _real(dtype: torch.dtype) -> str | None:
    return {torch.float32: "float", torch.float64: "double"}.get(dtype)


def speed_limits(route, valid, is_connector, usable_limit, limit, successor):
    """The per-sample limit of :func:`nutruck.metrics.speed.speed_limits` (``None`` for an unsupported dtype)."""
    real = _real(limit.dtype)
    if real is None:
        return None
    fn = getattr(library(), f"lk_speed_limits_{real}")
    B, K, L = route.shape
    rt, val, conn, us, lim = _u8(route), _u8(valid), _u8(is_connector), _u8(usable_limit), limit.contiguous()
    succ, pred = _i64(successor[0]), _i64(successor[1])
    out = torch.empty(B, K, dtype=limit.dtype)
    S, P = succ.shape[-1], pred.shape[-1]
    _rows(lambda lo, hi: fn(lo, hi, K, L, S, P, _ptr(rt), _ptr(val), _ptr(conn), _ptr(us), _ptr(lim), _ptr(succ), _ptr(pred), _ptr(out)), B)
    return out


def near_boxes(bounds: torch.Tensor, boxes: torch.Tensor, boxes_ok: torch.Tensor, margin: float) -> torch.Tensor | None:
    """:func:`nutruck.metrics.frame._near` (``None`` for an unsupported dtype)."""
    real = _real(bounds.dtype)
    if real is None or boxes.dtype != bounds.dtype:
        return None
    fn = getattr(library(), f"lk_near_{real}")
    B, G, M = bounds.shape[0], bounds.shape[1], boxes.shape[1]
    bd, bx, ok = bounds.contiguous(), boxes.contiguous(), _u8(boxes_ok)
    out = torch.empty(B, G, dtype=torch.bool)
    ot = out.view(torch.uint8)
    m2 = margin * margin  # a Python float, cast to the tensors' dtype as torch's comparison does
    _rows(lambda lo, hi: fn(lo, hi, G, M, _ptr(bd), _ptr(bx), _ptr(ok), m2, _ptr(ot)), B)
    return out


def polyline_arc(points: torch.Tensor, lines: torch.Tensor, point_valid: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor | None:
    """``project_on_polylines(points[:, None], lines[:, None], point_valid[:, None])["arc"][:, 0, 0]``:
    ``points`` ``(n, 2)``, ``lines`` ``(n, P, 2)``, ``point_valid`` ``(n, P)`` -> ``(n,)`` (with ``rows``
    ``(n,)``: point i on line ``rows[i]``); ``None`` for an unsupported dtype."""
    real = _real(points.dtype)
    if real is None or lines.dtype != points.dtype:
        return None
    fused = _cbuild.norm2_mode(points.dtype)
    if fused is None:
        return None
    fn = getattr(library(), f"lk_polyline_arc_{real}")
    n, P = points.shape[0], lines.shape[1]
    pts, ln, pv = points.contiguous(), lines.contiguous(), _u8(point_valid)
    idx = None if rows is None else _i64(rows)
    out = torch.empty(n, dtype=points.dtype)
    _rows(lambda lo, hi: fn(lo, hi, P, fused, _ptr(pts), _ptr(ln), _ptr(pv), None if idx is None else _ptr(idx), _ptr(out)), n)
    return out
