/* The fused CPU fast path of nutruck.vehicle.det.DETModel.advance (wrapper: nutruck/vehicle/_fastpath.py): all
 * substeps of a control interval for blocks of BLK trucks, vectorised over the trucks of a block.
 *
 * The same equations as nutruck.vehicle.det._forces and _advance_kernel, written once per sample lane.  Arithmetic
 * shortcuts, all exact to rounding: the steering cosines / sines along the control ramp come from one angle-addition
 * rotation per substep; the yaw cosine / sine from a rotation by dt * wz; atan2(y, x) with x >= v_floor > 0 is
 * atan(y / x).
 *
 * The only kernel built with -ffast-math (setup.py, this file only, and not at the link, where GCC would add
 * crtfastmath.o, which sets flush-to-zero for the whole process): it makes glibc declare its vector atan / sin
 * (libmvec), so the lanes run in SIMD registers.  It is therefore within a tolerance of the eager model, not
 * bit-identical (tests/test_vehicle.py); non-finite inputs never reach it (nutruck._kernels.takes, finite=True).
 * Written once for REAL; the end of the first part compiles it for float and double by including this file again
 * with REAL defined. */
#ifndef REAL

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "../kernels.h"

#define BLK 64

#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#include "det_kernel.c"
#undef REAL
#undef KN
#undef MATH

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#include "det_kernel.c"

#else /* REAL */

/* k: x[6] y[6] fs[6] kx[6] ky[6] side[6] m iz B C D E Sh Sv inv_r cr drag v_floor v_fric  (49 doubles) */
typedef struct { REAL X[6], Y[6], FS[6], KX[6], KY[6], SD[6], m, iz_inv, B, C, D, E, Sh, Sv, invr, cr, drag, vfl, vfr_inv; } KN(det_consts);

/* one block of up to BLK samples through S substeps; lanes past n repeat the last sample */
static void KN(det_block)(const KN(det_consts)* K, long b0, int n, int S, const REAL* st, const REAL* up, const REAL* un,
                       REAL dt, int ramp, int allow_rev, REAL* buf,
                       REAL* o_s, REAL* o_ltr, REAL* o_fz, REAL* o_acc) {
  REAL vx[BLK], vy[BLK], wz[BLK], px[BLK], py[BLK], ps[BLK], cps[BLK], sps[BLK];
  REAL t0[6][BLK], tq[6][BLK], c[6][BLK], s[6][BLK], cst[6][BLK], sst[6][BLK];
  for (int l = 0; l < BLK; l++) {
    long r = b0 + (l < n ? l : n - 1);
    const REAL* q = st + r * 6;
    vx[l] = q[0]; vy[l] = q[1]; wz[l] = q[2]; px[l] = q[3]; py[l] = q[4]; ps[l] = q[5];
    cps[l] = MATH(cos)(q[5]); sps[l] = MATH(sin)(q[5]);
    const REAL* a = up + r * 12;
    const REAL* b = un + r * 12;
    for (int i = 0; i < 6; i++) {
      if (ramp) {
        REAL dd = (b[6 + i] - a[6 + i]) / S;
        t0[i][l] = a[i]; tq[i][l] = (b[i] - a[i]) / S;
        c[i][l] = MATH(cos)(a[6 + i]); s[i][l] = MATH(sin)(a[6 + i]); cst[i][l] = MATH(cos)(dd); sst[i][l] = MATH(sin)(dd);
      } else {
        t0[i][l] = b[i]; tq[i][l] = 0; c[i][l] = MATH(cos)(b[6 + i]); s[i][l] = MATH(sin)(b[6 + i]);
        cst[i][l] = 1; sst[i][l] = 0;
      }
    }
  }
  const REAL m = K->m, iz_inv = K->iz_inv, Bc = K->B, Cc = K->C, Dc = K->D, Ec = K->E, Sh = K->Sh, Sv = K->Sv;
  const REAL invr = K->invr, cr = K->cr, drag = K->drag, vfl = K->vfl, vfr_inv = K->vfr_inv;
  for (int j = 0; j < S; j++) {
    REAL* bs = buf + (size_t)j * 15 * BLK;
    const REAL jj = (REAL)j;
    #pragma omp simd
    for (int l = 0; l < BLK; l++) {
      REAL Vx = vx[l], Vy = vy[l], Wz = wz[l];
      REAL fa[6], fd[6], fc[6];
      REAL Px = 0, Py = 0, A11 = m, A12 = 0, A21 = 0, A22 = m, R1 = 0, R2 = 0;
      #pragma GCC unroll 6
      for (int i = 0; i < 6; i++) {
        REAL cc = c[i][l], ss = s[i][l];
        REAL vwx = Vx - Wz * K->Y[i], vwy = Vy + Wz * K->X[i];
        REAL vlo = cc * vwx + ss * vwy, vla = cc * vwy - ss * vwx;
        REAL avlo = MATH(fabs)(vlo);
        REAL alpha = MATH(atan)(-vla / (avlo > vfl ? avlo : vfl));
        REAL ba = Bc * (alpha + Sh);
        REAL f = Dc * MATH(sin)(Cc * MATH(atan)(ba - Ec * (ba - MATH(atan)(ba)))) + Sv;
        REAL sat = vlo * vfr_inv;
        sat = sat > 1 ? 1 : (sat < -1 ? -1 : sat);
        REAL tqi = t0[i][l] + tq[i][l] * jj;
        REAL d = tqi > 0 ? tqi * invr : tqi * invr * sat;
        Px += d * cc - f * ss; Py += d * ss + f * cc;
        REAL crs = cr * sat;
        REAL rc = crs * cc, rs = crs * ss;
        A11 += rc * K->KX[i]; A12 += rc * K->KY[i]; A21 += rs * K->KX[i]; A22 += rs * K->KY[i];
        R1 += rc * K->FS[i]; R2 += rs * K->FS[i];
        fa[i] = f; fd[i] = d; fc[i] = crs;
      }
      Px -= drag * Vx * MATH(fabs)(Vx);
      REAL b1 = Px - R1, b2 = Py - R2, inv = 1 / (A11 * A22 - A12 * A21);
      REAL ax = (A22 * b1 - A12 * b2) * inv, ay = (A11 * b2 - A21 * b1) * inv;
      REAL Mz = 0, sd = 0, fzs = 0;
      #pragma GCC unroll 6
      for (int i = 0; i < 6; i++) {
        REAL cc = c[i][l], ss = s[i][l];
        REAL fz = K->FS[i] + K->KX[i] * ax + K->KY[i] * ay;
        REAL fl = fd[i] - fc[i] * fz;
        REAL fx = fl * cc - fa[i] * ss, fy = fl * ss + fa[i] * cc;
        Mz += K->X[i] * fy - K->Y[i] * fx; sd += K->SD[i] * fz; fzs += fz;
        bs[(7 + i) * BLK + l] = fz;
        c[i][l] = cc * cst[i][l] - ss * sst[i][l];
        s[i][l] = ss * cst[i][l] + cc * sst[i][l];
      }
      REAL cp = cps[l], sp = sps[l];
      /* cos/sin of the next yaw: rotate through h = dt*wz (Taylor to h^8, exact to rounding) */
      REAL h = dt * Wz, h2 = h * h;
      REAL ch = 1 - h2 / 2 * (1 - h2 / 12 * (1 - h2 / 30)), sh = h * (1 - h2 / 6 * (1 - h2 / 20 * (1 - h2 / 42)));
      cps[l] = cp * ch - sp * sh; sps[l] = sp * ch + cp * sh;
      REAL nvx = Vx + dt * (ax + Vy * Wz);
      nvx = (allow_rev || nvx > 0) ? nvx : (REAL)0;
      REAL nvy = Vy + dt * (ay - Vx * Wz), nwz = Wz + dt * Mz * iz_inv;
      REAL npx = px[l] + dt * (Vx * cp - Vy * sp), npy = py[l] + dt * (Vx * sp + Vy * cp);
      REAL nps = ps[l] + dt * Wz;
      vx[l] = nvx; vy[l] = nvy; wz[l] = nwz; px[l] = npx; py[l] = npy; ps[l] = nps;
      bs[0 * BLK + l] = nvx; bs[1 * BLK + l] = nvy; bs[2 * BLK + l] = nwz;
      bs[3 * BLK + l] = npx; bs[4 * BLK + l] = npy; bs[5 * BLK + l] = nps;
      bs[6 * BLK + l] = MATH(fabs)(sd) / fzs; bs[13 * BLK + l] = ax; bs[14 * BLK + l] = ay;
    }
  }
  for (int l = 0; l < n; l++) {
    long b = b0 + l;
    for (int j = 0; j < S; j++) {
      const REAL* bs = buf + (size_t)j * 15 * BLK;
      for (int q = 0; q < 6; q++) o_s[(b * S + j) * 6 + q] = bs[q * BLK + l];
      o_ltr[b * S + j] = bs[6 * BLK + l];
      for (int q = 0; q < 6; q++) o_fz[(b * S + j) * 6 + q] = bs[(7 + q) * BLK + l];
      o_acc[(b * S + j) * 2] = bs[13 * BLK + l];
      o_acc[(b * S + j) * 2 + 1] = bs[14 * BLK + l];
    }
  }
}

/* the actuator limits of DETModel.clip_controls: torque clamp, steering rate and range */
void KN(det_clip)(int64_t nb, const REAL *up, const REAL *un, REAL *out, REAL tmin, REAL tmax, REAL step, REAL smax) {
  for (long b = 0; b < nb; b++) {
    const REAL* a = up + b * 12;
    const REAL* u = un + b * 12;
    REAL* o = out + b * 12;
    for (int i = 0; i < 6; i++) o[i] = u[i] < tmin ? tmin : (u[i] > tmax ? tmax : u[i]);
    for (int i = 6; i < 12; i++) {
      REAL lo = a[i] - step, hi = a[i] + step, d = u[i];
      d = d < lo ? lo : (d > hi ? hi : d);
      o[i] = d < -smax ? -smax : (d > smax ? smax : d);
    }
  }
}

void KN(det_advance)(const KN(det_interval) *a) {
  const long nb = a->n;
  const int S = a->substeps, ramp = a->ramp, allow_rev = a->allow_reverse;
  const REAL dt = a->dt;
  const REAL *st = a->state, *up = a->u_prev, *un = a->u_next;
  const double *k = a->consts;
  REAL *o_s = a->states, *o_ltr = a->ltr, *o_fz = a->fz, *o_acc = a->accel;
  KN(det_consts) K;
  for (int i = 0; i < 6; i++) {
    K.X[i] = k[i]; K.Y[i] = k[6 + i]; K.FS[i] = k[12 + i]; K.KX[i] = k[18 + i]; K.KY[i] = k[24 + i];
    K.SD[i] = k[30 + i];
  }
  K.m = k[36]; K.iz_inv = 1 / k[37]; K.B = k[38]; K.C = k[39]; K.D = k[40]; K.E = k[41]; K.Sh = k[42];
  K.Sv = k[43]; K.invr = k[44]; K.cr = k[45]; K.drag = k[46]; K.vfl = k[47]; K.vfr_inv = 1 / k[48];
  long nblk = (nb + BLK - 1) / BLK;
  REAL* buf = (REAL*)malloc(sizeof(REAL) * (size_t)S * 15 * BLK);
  for (long blk = 0; blk < nblk; blk++) {
    long b0 = blk * BLK;
    int n = (int)((nb - b0) < BLK ? (nb - b0) : BLK);
    KN(det_block)(&K, b0, n, S, st, up, un, dt, ramp, allow_rev, buf, o_s, o_ltr, o_fz, o_acc);
  }
  free(buf);
}

#endif /* REAL */
