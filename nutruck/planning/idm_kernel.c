/* One step of nuPlan's IDM planner (nutruck.planning.idm.IDMPlanner.plan) on CPU, scenario by scenario; wrapper:
 * nutruck/planning/_idm_kernel.py.
 *
 * A transcription of the torch code of IDMPlanner.plan (its reference and fallback), equal to it up to rounding
 * (libm's cos / hypot against torch's vectorised ones; exact distances where the coarse filter's cdist multiplies
 * matrices).  idmp_progress: the ego centre projected on the full polyline (project_on_paths, on the pieces' lengths
 * and start progress torch computed once per route).  idmp_plan: the boxes within the radius, then near the path
 * points from WINDOW_BACK behind the progress (or able to touch the footprint), in slot order; per box the path
 * pieces of the BOX_AHEAD m from the progress within half a width of it (the torch code's d_piece <= r; a piece
 * whose distance to the box centre exceeds half a width plus the box's half diagonal is not tested exactly); then
 * per IDM step the trimmed path [s, s + v0 * 8 s] (clamped to the path): a box is on it where one of its near pieces
 * lies strictly inside or the cut first or last piece is within half a width, it is hit where on the path or
 * overlapping the footprint (separating axes), the nearest hit by box-box distance (the first among equals), the red
 * connectors (their extent along the path, their polygon's distance to the footprint; only where strictly nearer),
 * the free road, the IDM law and the Euler step, the next footprint on the path; last the 17 knots on the path and
 * the rear axle interpolated at 0.1 s (IDMPlanner._interpolate).  Everything in double whatever REAL (the
 * observation's type, converted exactly); the poses are rounded to REAL at the end, as the torch code's .to().
 *
 * IEEE flags (setup.py).  Written once for REAL; compiled for float and double by including this file again. */
#ifndef REAL

#include <float.h>
#include <math.h>
#include <stdlib.h>

#include "../kernels.h"

#define REAL float
#define KN(name) name##_f32
#include "idm_kernel.c"
#undef REAL
#undef KN

#define REAL double
#define KN(name) name##_f64
#include "idm_kernel.c"

#else /* REAL */

/* min / max as the original torch.minimum / maximum on finite numbers (NaN in the first argument propagates) */
static inline double KN(idmp_min)(double a, double b) { return b < a ? b : a; }
static inline double KN(idmp_max)(double a, double b) { return b > a ? b : a; }

/* index of the path piece holding progress q: searchsorted(s, q, right) - 1, clamped to [0, M - 2] */
static long KN(idmp_piece)(const double *s, long M, double q) {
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
static void KN(idmp_pose)(const double *s, const double *xy, const double *h, long M, double end, double q, double *x, double *y, double *hd) {
  q = KN(idmp_min)(KN(idmp_max)(q, 0), end);
  long i = KN(idmp_piece)(s, M, q);
  double ds = s[i + 1] - s[i];
  double w = (q - s[i]) / (ds > 1e-12 ? ds : 1e-12);
  w = w < 0 ? 0 : (w > 1 ? 1 : w);
  *x = xy[2 * i] + w * (xy[2 * i + 2] - xy[2 * i]);
  *y = xy[2 * i + 1] + w * (xy[2 * i + 3] - xy[2 * i + 1]);
  *hd = h[i] + w * (h[i + 1] - h[i]);
}

/* distance of a box (centre, heading, half length / width) to segment a-b (box_segment_distance) */
static double KN(idmp_box_seg)(double ox, double oy, double c, double sn, double hl, double hw, double ax, double ay, double bx, double by) {
  double px = (ax - ox) * c + (ay - oy) * sn, py = -(ax - ox) * sn + (ay - oy) * c;
  double qx = (bx - ox) * c + (by - oy) * sn, qy = -(bx - ox) * sn + (by - oy) * c;
  double dx = qx - px, dy = qy - py;
  int meet = KN(idmp_min)(px, qx) <= hl && KN(idmp_max)(px, qx) >= -hl && KN(idmp_min)(py, qy) <= hw &&
             KN(idmp_max)(py, qy) >= -hw && fabs(px * -dy + py * dx) <= hl * fabs(dy) + hw * fabs(dx);
  if (meet) return 0;
  double d = hypot(KN(idmp_max)(fabs(px) - hl, 0), KN(idmp_max)(fabs(py) - hw, 0));
  d = KN(idmp_min)(d, hypot(KN(idmp_max)(fabs(qx) - hl, 0), KN(idmp_max)(fabs(qy) - hw, 0)));
  double dd = dx * dx + dy * dy;
  if (dd < 1e-18) dd = 1e-18;
  for (int k = 0; k < 4; k++) {
    double cx = (k & 1 ? -hl : hl), cy = (k & 2 ? -hw : hw);
    double t = ((cx - px) * dx + (cy - py) * dy) / dd;
    t = t < 0 ? 0 : (t > 1 ? 1 : t);
    d = KN(idmp_min)(d, hypot(px + t * dx - cx, py + t * dy - cy));
  }
  return d;
}

/* the four corners of a box, counter-clockwise from front left (box_corners' order does not matter here) */
static void KN(idmp_corners)(double x, double y, double c, double s, double hl, double hw, double *out) {
  const double lx[4] = {hl, -hl, -hl, hl}, ly[4] = {hw, hw, -hw, -hw};
  for (int k = 0; k < 4; k++) {
    out[2 * k] = x + lx[k] * c - ly[k] * s;
    out[2 * k + 1] = y + lx[k] * s + ly[k] * c;
  }
}

/* distance of box a to box o, 0 where they overlap (box_box_distance); with overlap_only, inf where they do not
   (the distance is then not computed) */
static double KN(idmp_box_box)(double ax, double ay, double ac, double as, double ahl, double ahw, double ox, double oy, double oc,
                               double os, double ohl, double ohw, int overlap_only) {
  double ca[8], co[8], la[8], lb[8];
  KN(idmp_corners)(ax, ay, ac, as, ahl, ahw, ca);
  KN(idmp_corners)(ox, oy, oc, os, ohl, ohw, co);
  double axmin = INFINITY, axmax = -INFINITY, aymin = INFINITY, aymax = -INFINITY;
  double bxmin = INFINITY, bxmax = -INFINITY, bymin = INFINITY, bymax = -INFINITY;
  for (int k = 0; k < 4; k++) {
    double rx = ca[2 * k] - ox, ry = ca[2 * k + 1] - oy;
    double lx = rx * oc + ry * os, ly = -rx * os + ry * oc;  /* a's corners in o's frame */
    la[2 * k] = lx; la[2 * k + 1] = ly;
    axmin = KN(idmp_min)(axmin, lx); axmax = KN(idmp_max)(axmax, lx);
    aymin = KN(idmp_min)(aymin, ly); aymax = KN(idmp_max)(aymax, ly);
    double qx = co[2 * k] - ax, qy = co[2 * k + 1] - ay;
    double mx = qx * ac + qy * as, my = -qx * as + qy * ac;  /* o's corners in a's frame */
    lb[2 * k] = mx; lb[2 * k + 1] = my;
    bxmin = KN(idmp_min)(bxmin, mx); bxmax = KN(idmp_max)(bxmax, mx);
    bymin = KN(idmp_min)(bymin, my); bymax = KN(idmp_max)(bymax, my);
  }
  int separated = axmin > ohl || axmax < -ohl || aymin > ohw || aymax < -ohw || bxmin > ahl || bxmax < -ahl || bymin > ahw || bymax < -ahw;
  if (!separated) return 0;
  if (overlap_only) return INFINITY;
  double d1 = INFINITY, d2 = INFINITY;
  for (int k = 0; k < 4; k++) {
    d1 = KN(idmp_min)(d1, hypot(KN(idmp_max)(fabs(la[2 * k]) - ohl, 0), KN(idmp_max)(fabs(la[2 * k + 1]) - ohw, 0)));
    d2 = KN(idmp_min)(d2, hypot(KN(idmp_max)(fabs(lb[2 * k]) - ahl, 0), KN(idmp_max)(fabs(lb[2 * k + 1]) - ahw, 0)));
  }
  return KN(idmp_min)(d1, d2);
}

static double KN(idmp_point_seg)(double px, double py, double ax, double ay, double bx, double by) {
  double dx = bx - ax, dy = by - ay, dd = dx * dx + dy * dy;
  if (dd < 1e-18) dd = 1e-18;
  double t = ((px - ax) * dx + (py - ay) * dy) / dd;
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  return hypot(px - ax - t * dx, py - ay - t * dy);
}

/* whether point p lies farther than d from segment a-b (squared distances: the prefilters' bound, no square root) */
static int KN(idmp_beyond)(double px, double py, double ax, double ay, double bx, double by, double d) {
  double dx = bx - ax, dy = by - ay, dd = dx * dx + dy * dy;
  if (dd < 1e-18) dd = 1e-18;
  double t = ((px - ax) * dx + (py - ay) * dy) / dd;
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  double ex = px - ax - t * dx, ey = py - ay - t * dy;
  return ex * ex + ey * ey > d * d;
}

static double KN(idmp_orient)(double px, double py, double qx, double qy, double rx, double ry) {
  return (qx - px) * (ry - py) - (qy - py) * (rx - px);
}

/* distance of a box to a polygon ring of n vertices, 0 where they overlap (box_polygon_distance) */
static double KN(idmp_box_poly)(double x, double y, double c, double s, double hl, double hw, const double *pg, long n) {
  if (n <= 0) return INFINITY;
  double bc[8];
  KN(idmp_corners)(x, y, c, s, hl, hw, bc);
  double d = INFINITY;
  int cross = 0, inside_box = 0;
  int inside_poly[4] = {0, 0, 0, 0};
  for (long q = 0; q < n; q++) {
    long q2 = q + 1 < n ? q + 1 : 0;
    double ax = pg[2 * q], ay = pg[2 * q + 1], bx = pg[2 * q2], by = pg[2 * q2 + 1];
    double rx = ax - x, ry = ay - y;
    double lon = rx * c + ry * s, lat = -rx * s + ry * c;
    if (fabs(lon) <= hl && fabs(lat) <= hw) inside_box = 1;
    for (int k = 0; k < 4; k++) {
      int k2 = (k + 1) & 3;
      double px = bc[2 * k], py = bc[2 * k + 1], p2x = bc[2 * k2], p2y = bc[2 * k2 + 1];
      d = KN(idmp_min)(d, KN(idmp_point_seg)(px, py, ax, ay, bx, by));
      d = KN(idmp_min)(d, KN(idmp_point_seg)(ax, ay, px, py, p2x, p2y));
      double o1 = KN(idmp_orient)(px, py, p2x, p2y, ax, ay), o2 = KN(idmp_orient)(px, py, p2x, p2y, bx, by);
      double o3 = KN(idmp_orient)(ax, ay, bx, by, px, py), o4 = KN(idmp_orient)(ax, ay, bx, by, p2x, p2y);
      if (o1 * o2 <= 0 && o3 * o4 <= 0 && (o1 != 0 || o2 != 0 || o3 != 0 || o4 != 0)) cross = 1;
      /* even-odd ray to +x from the corner */
      if (((ay > py) != (by > py)) && (px < (bx - ax) * (py - ay) / (by - ay) + ax)) inside_poly[k] ^= 1;
    }
  }
  if (cross || inside_box || inside_poly[0] || inside_poly[1] || inside_poly[2] || inside_poly[3]) return 0;
  return d;
}

/* torch.remainder(a + pi, 2 pi) - pi (wrap_angle) */
static double KN(idmp_wrap)(double a) {
  const double two_pi = 6.283185307179586;
  double r = fmod(a + 3.141592653589793, two_pi);
  if (r != 0 && r < 0) r += two_pi;
  return r - 3.141592653589793;
}

void KN(idmp_progress)(const KN(idmp_args) *a, int64_t b0, int64_t b1) {
  const long N = a->N;
  for (long b = b0; b < b1; b++) {
    const double *ln = a->line_xy + 2 * b * N, *seg = a->line_seg + b * (N - 1), *cum = a->line_cum + b * (N - 1);
    const double qx = a->ego_xy[b * a->st_exy], qy = a->ego_xy[b * a->st_exy + 1];
    double best = INFINITY, tb = 0;
    long ib = 0;
    for (long i = 0; i + 1 < N; i++) {
      if (!(seg[i] > 1e-6)) continue;  /* zero-length pieces (the padding) are skipped */
      double ax = ln[2 * i], ay = ln[2 * i + 1], dx = ln[2 * i + 2] - ax, dy = ln[2 * i + 3] - ay;
      double rx = qx - ax, ry = qy - ay, dd = dx * dx + dy * dy;
      double t = (rx * dx + ry * dy) / (dd > 1e-12 ? dd : 1e-12);
      t = t < 0 ? 0 : (t > 1 ? 1 : t);
      double ex = rx - t * dx, ey = ry - t * dy, d2 = ex * ex + ey * ey;
      if (d2 < best) { best = d2; ib = i; tb = t; }  /* the first nearest piece, as argmin */
    }
    a->s_now[b] = N > 1 ? cum[ib] + tb * seg[ib] : 0;
  }
}

/* one box kept by the filter: centre, heading's cos / sin, half length / width / diagonal, speed */
typedef struct { double x, y, h, c, s, hl, hw, hd, speed; } KN(idmp_box);

void KN(idmp_plan)(const KN(idmp_args) *a, int64_t b0, int64_t b1) {
  const long M = a->M, A = a->A, R = a->R, Q = a->Q, N = a->steps, H = a->horizon, W = a->window;
  const double sqrt_ab = 2.0 * sqrt(a->accel * a->decel);
  KN(idmp_box) *box = (KN(idmp_box) *)malloc(sizeof(KN(idmp_box)) * (size_t)(A > 0 ? A : 1));
  double *win = (double *)malloc(sizeof(double) * (size_t)(2 * (W > 0 ? W : 1)));
  long *near = NULL, near_cap = 0;
  for (long b = b0; b < b1; b++) {
    const double *rs = a->route_s + b * M, *rxy = a->route_xy + 2 * b * M, *rh = a->route_h + b * M;
    const double end = a->end[b], v0 = a->v0[b];
    const double L = a->ego_size[b * a->st_es], Wd = a->ego_size[b * a->st_es + 1], r = 0.5 * Wd;
    const double ex = a->ego_xy[b * a->st_exy], ey = a->ego_xy[b * a->st_exy + 1], eh = a->ego_h[b * a->st_eh];
    const double Hlen = v0 * (double)N * a->interval;
    double s = a->s_now[b];
    double *prog = a->prog + b * (N + 1);
    REAL *out = a->plan + 3 * b * H;
    if (!a->active[b]) {  /* ignored by the engine: the pose now, held */
      for (long i = 0; i <= N; i++) prog[i] = s;
      a->anchor[3 * b] = ex;
      a->anchor[3 * b + 1] = ey;
      a->anchor[3 * b + 2] = KN(idmp_wrap)(eh);
      for (long j = 0; j < H; j++) {
        out[3 * j] = (REAL)ex;
        out[3 * j + 1] = (REAL)ey;
        out[3 * j + 2] = (REAL)KN(idmp_wrap)(eh);
      }
      continue;
    }
    double v = a->ego_vel[b * a->st_ev] * cos(eh) + a->ego_vel[b * a->st_ev + 1] * sin(eh);  /* along the heading */
    /* path points every window_spacing from s - window_back: the boxes' coarse filter */
    const double wstart = KN(idmp_min)(KN(idmp_max)(s - a->window_back, 0.0), end);
    for (long k = 0; k < W; k++) {
      double hdum;
      KN(idmp_pose)(rs, rxy, rh, M, end, wstart + (double)k * a->window_spacing, win + 2 * k, win + 2 * k + 1, &hdum);
    }
    /* the boxes: within the radius, then within half a width (+ their radius, + the spacing) of those points or
       able to touch the footprint now; in slot order */
    const double ego_reach = 0.5 * hypot(L, Wd);
    long C = 0;
    for (long k = 0; k < A; k++) {
#define AT(f, st) (a->f + b * a->st[0] + k * a->st[1])
      const long type = *AT(a_type, st_at);
      if (!*AT(a_valid, st_aval) || type < 0) continue;
      const REAL *pxy = AT(a_xy, st_axy), *psz = AT(a_size, st_as), *pv = AT(a_vel, st_av);
      double ox = pxy[0], oy = pxy[1];
      double dx = ox - ex, dy = oy - ey, dc = sqrt(dx * dx + dy * dy);
      if (!(dc < a->radius)) continue;
      double ol = psz[0], ow = psz[1], rad = 0.5 * hypot(ol, ow);
      int close = dc <= ego_reach + rad;
      if (!close) {
        double reach2 = INFINITY;
        for (long w = 0; w < W; w++) {
          double px = ox - win[2 * w], py = oy - win[2 * w + 1];
          reach2 = KN(idmp_min)(reach2, px * px + py * py);
        }
        close = sqrt(reach2) <= r + rad + a->window_spacing;
      }
      if (!close) continue;
      KN(idmp_box) *bx = box + C++;
      bx->x = ox; bx->y = oy; bx->h = *AT(a_h, st_ah); bx->c = cos(bx->h); bx->s = sin(bx->h);
      bx->hl = ol / 2; bx->hw = ow / 2; bx->hd = rad;
      bx->speed = (type < 8 && a->moving[type]) ? sqrt(pv[0] * pv[0] + pv[1] * pv[1]) : 0.0;
#undef AT
    }
    /* the path pieces near the ego, j0 .. j0 + J - 1 (the BOX_AHEAD m from the progress): per box, those within
       half a width of it (exactly; a piece whose distance to the box centre exceeds that by the box's half diagonal
       is not tested) */
    const long j0 = KN(idmp_piece)(rs, M, KN(idmp_min)(KN(idmp_max)(s, 0.0), end));
    long j1 = KN(idmp_piece)(rs, M, s + a->box_ahead) + 1;  /* searchsorted(s + ahead, right), clamped to M - 1 */
    if (j1 > M - 1) j1 = M - 1;
    const long J = j1 - j0 > 1 ? j1 - j0 : 1;
    if (C * J > near_cap) {
      near_cap = C * J;
      free(near);
      near = (long *)malloc(sizeof(long) * (size_t)near_cap);
    }
    long nnear[C > 0 ? C : 1];
    for (long k = 0; k < C; k++) {
      const KN(idmp_box) *bx = box + k;
      nnear[k] = 0;
      long last = -1;
      for (long w = 0; w < J; w++) {
        long j = j0 + w < M - 2 ? j0 + w : M - 2;
        if (j == last) continue;
        last = j;
        const double *pa = rxy + 2 * j;
        if (KN(idmp_beyond)(bx->x, bx->y, pa[0], pa[1], pa[2], pa[3], r + bx->hd + 1e-6)) continue;
        if (KN(idmp_box_seg)(bx->x, bx->y, bx->c, bx->s, bx->hl, bx->hw, pa[0], pa[1], pa[2], pa[3]) <= r) near[k * J + nnear[k]++] = j;
      }
    }
    prog[0] = s;
    double cx = ex, cy = ey, ch = eh;  /* the first step's footprint: the ego's own; later ones on the path */
    for (long i = 0; i < N; i++) {
      double sa = KN(idmp_min)(KN(idmp_max)(s, 0.0), end), sb = KN(idmp_min)(KN(idmp_max)(s + Hlen, 0.0), end);
      double lo = sa - r, hi = sb + r;
      long ja = KN(idmp_piece)(rs, M, sa), jb = KN(idmp_piece)(rs, M, sb);
      double xa, ya, xb, yb, hdum;
      KN(idmp_pose)(rs, rxy, rh, M, end, sa, &xa, &ya, &hdum);
      KN(idmp_pose)(rs, rxy, rh, M, end, sb, &xb, &yb, &hdum);
      double cax, cay, cbx, cby;  /* the first piece's end, the last piece's start */
      if (ja == jb) { cax = xb; cay = yb; cbx = xa; cby = ya; }
      else { cax = rxy[2 * (ja + 1)]; cay = rxy[2 * (ja + 1) + 1]; cbx = rxy[2 * jb]; cby = rxy[2 * jb + 1]; }
      const double cc = cos(ch), cs = sin(ch);
      double gap = INFINITY, vl = 0;
      for (long k = 0; k < C; k++) {
        const KN(idmp_box) *bx = box + k;
        /* on the trimmed path: a piece strictly inside, or the cut first or last piece */
        int on_path = 0;
        for (long n = 0; n < nnear[k] && !on_path; n++) on_path = near[k * J + n] > ja && near[k * J + n] < jb;
        if (!on_path && !KN(idmp_beyond)(bx->x, bx->y, xa, ya, cax, cay, r + bx->hd + 1e-6))
          on_path = KN(idmp_box_seg)(bx->x, bx->y, bx->c, bx->s, bx->hl, bx->hw, xa, ya, cax, cay) <= r;
        if (!on_path && !KN(idmp_beyond)(bx->x, bx->y, cbx, cby, xb, yb, r + bx->hd + 1e-6))
          on_path = KN(idmp_box_seg)(bx->x, bx->y, bx->c, bx->s, bx->hl, bx->hw, cbx, cby, xb, yb) <= r;
        double dbox = KN(idmp_box_box)(cx, cy, cc, cs, L / 2, Wd / 2, bx->x, bx->y, bx->c, bx->s, bx->hl, bx->hw, !on_path);
        if ((on_path || dbox == 0) && dbox < gap) {
          gap = dbox;
          vl = bx->speed * cos(bx->h - ch);
        }
      }
      double dr = INFINITY;
      for (long k = 0; k < R; k++) {
        long o = b * R + k;
        if (!a->rok[o]) continue;
        long n = 0;
        while (n < Q && a->pvalid[o * Q + n]) n++;
        double dred = KN(idmp_box_poly)(cx, cy, cc, cs, L / 2, Wd / 2, a->poly + 2 * o * Q, n);
        int rhit = (a->r_lo[o] <= hi && a->r_hi[o] >= lo) || dred == 0;
        if (rhit) dr = KN(idmp_min)(dr, dred);
      }
      if (dr < gap) { gap = dr; vl = 0; }
      double l_rear = 0;
      if (!isfinite(gap)) { gap = end - s; vl = 0; l_rear = L / 2; }
      double s_star = a->s0 + v * a->headway + v * (v - vl) / sqrt_ab;
      double s_alpha = KN(idmp_max)(gap - l_rear, a->s0);
      double ratio = s_star / s_alpha;
      double acc = a->accel * (1.0 - pow(v / v0, a->exponent) - ratio * ratio);
      acc = KN(idmp_min)(KN(idmp_max)(acc, -a->decel), a->accel);
      s = s + a->interval * v;
      v = KN(idmp_max)(v + a->interval * acc, 0.0);
      prog[i + 1] = s;
      KN(idmp_pose)(rs, rxy, rh, M, end, s, &cx, &cy, &ch);
    }
    /* the knots on the path, the rear axle interpolated linearly at 0.1 s (IDMPlanner._interpolate) */
    double kx[N + 1], ky[N + 1], kh[N + 1], rx[N + 1], ry[N + 1];
    const double d = a->rear[b * a->st_rear];
    for (long i = 0; i <= N; i++) {
      KN(idmp_pose)(rs, rxy, rh, M, end, prog[i], kx + i, ky + i, kh + i);
      rx[i] = kx[i] - d * cos(kh[i]);
      ry[i] = ky[i] - d * sin(kh[i]);
    }
    a->anchor[3 * b] = kx[0];
    a->anchor[3 * b + 1] = ky[0];
    a->anchor[3 * b + 2] = KN(idmp_wrap)(kh[0]);
    for (long j = 0; j < H; j++) {
      double t = (double)(j + 1) * a->dt / a->interval;  /* in knot units */
      if (t > (double)N) t = (double)N;
      long i = (long)floor(t);
      if (i > N - 1) i = N - 1;
      double w = t - (double)i;
      double px = rx[i] + w * (rx[i + 1] - rx[i]), py = ry[i] + w * (ry[i + 1] - ry[i]);
      double hh = kh[i] + w * (kh[i + 1] - kh[i]);
      out[3 * j] = (REAL)(px + d * cos(hh));
      out[3 * j + 1] = (REAL)(py + d * sin(hh));
      out[3 * j + 2] = (REAL)KN(idmp_wrap)(hh);
    }
  }
  free(near);
  free(win);
  free(box);
}

#endif /* REAL */
