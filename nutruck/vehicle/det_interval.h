/* One DET control interval for one sample, with optional forward-mode tangents: the C transcription of
 * nutruck/vehicle/linearize.py (linearize_interval_torch and _forces_tangent), which transcribe
 * nutruck/vehicle/det.py (_forces, _advance_kernel) line for line.  float64, IEEE (no fast-math): the results
 * agree with the torch code to rounding (libm's atan/sin/cos are not torch's vectorised ones).
 *
 * Shared by linearize_kernel.c (the Jacobians for any caller) and nutruck/control/ilqr_kernel.c (the iLQR
 * solver, which rolls out and linearises with it).
 */
#ifndef NUTRUCK_DET_INTERVAL_H
#define NUTRUCK_DET_INTERVAL_H

#include <math.h>
#include <string.h>

#define DET_MAXK 12
#define DET_MAXP (3 + DET_MAXK)
#define DET_MAXD (6 + 2 * DET_MAXK)

typedef struct {
  const double* k;     /* 49 model constants, the layout of DETModel._flat_consts */
  const double* basis; /* (12, nk): the wheel controls of a unit action */
  int nk, S, ramp, allow_rev;
  double dt;
} det_ctx;

/* The interval from state s (6) with actions ap -> an (nk each): the state after it into s_out, the signed
 * load-transfer ratio of each substep into ratio (S).  With phi != NULL also d s_out / d (s, ap, an) into
 * phi (6 rows of DET_MAXD, the first 6 + 2 nk used) and with dratio != NULL the ratio's gradient (S rows of
 * 6 + 2 nk, contiguous). */
static inline __attribute__((always_inline)) void det_interval_n(const det_ctx* c, const int nk, const double* s, const double* ap,
                                                                 const double* an, double* s_out, double* ratio_out,
                                                                 double (*phi)[DET_MAXD], double* dratio) {
  /* nk, the action size, is a parameter of its own so that a caller with a constant one (the iLQR's 4) gets the
     loops over the 3 + nk tangent directions unrolled for it */
  const double* k = c->k;
  const double *X = k, *Y = k + 6, *FS = k + 12, *KX = k + 18, *KY = k + 24, *SD = k + 30;
  const double m = k[36], iz = k[37], Bc = k[38], Cc = k[39], Dc = k[40], Ec = k[41], Sh = k[42], Sv = k[43];
  const double invr = k[44], cr = k[45], drag = k[46], vfl = k[47], vfr = k[48];
  const int S = c->S, P = 3 + nk, ND = 6 + 2 * nk;
  const double dt = c->dt, *basis = c->basis;
  double vx = s[0], vy = s[1], wz = s[2], px = s[3], py = s[4], psi = s[5];
  double u0[12], u1[12];
  for (int i = 0; i < 12; i++) {
    double s0 = 0, s1 = 0;
    for (int q = 0; q < nk; q++) {
      s0 += ap[q] * basis[i * nk + q];
      s1 += an[q] * basis[i * nk + q];
    }
    u0[i] = s0;
    u1[i] = s1;
  }
  if (phi) {
    for (int i = 0; i < 6; i++) {
      memset(phi[i], 0, sizeof(double) * ND);
      phi[i][i] = 1.0;
    }
  }
  /* the tangent directions' seeds per wheel (constant over the interval): d vwx, d vwy, d T, d delta over
     (vx, vy, wz, a_1..a_nk) */
  double seed_vwx[6][DET_MAXP], seed_vwy[6][DET_MAXP], seed_T[6][DET_MAXP], seed_d[6][DET_MAXP];
  if (phi) {
    for (int i = 0; i < 6; i++)
      for (int q = 0; q < P; q++) {
        seed_vwx[i][q] = (q == 0 ? 1.0 : 0.0) - Y[i] * (q == 2 ? 1.0 : 0.0);
        seed_vwy[i][q] = (q == 1 ? 1.0 : 0.0) + X[i] * (q == 2 ? 1.0 : 0.0);
        seed_T[i][q] = q >= 3 ? basis[i * nk + q - 3] : 0.0;
        seed_d[i][q] = q >= 3 ? basis[(6 + i) * nk + q - 3] : 0.0;
      }
  }
  /* the steering angles' cosines and sines along the ramp: one rotation by the increment per substep (the
     angle-addition rule, exact to rounding) instead of a cos and sin each */
  double cd[6], sd[6], cst[6], sst[6];
  for (int i = 0; i < 6; i++) {
    double d0 = c->ramp ? u0[6 + i] : u1[6 + i], dd = c->ramp ? (u1[6 + i] - u0[6 + i]) / S : 0.0;
    cd[i] = cos(d0);
    sd[i] = sin(d0);
    cst[i] = cos(dd);
    sst[i] = sin(dd);
  }
  for (int j = 0; j < S; j++) {
    const double w = c->ramp ? (double)j / S : 1.0;
    double T[6];
    for (int i = 0; i < 6; i++) T[i] = u0[i] + w * (u1[i] - u0[i]);
    /* values, as det._forces */
    double vlo[6], vla[6], den[6], ba[6], g[6], atg[6], fa[6], sat[6], fd[6], crs[6];
    double pxs = 0, pys = 0, a11 = m, a12 = 0, a21 = 0, a22 = m, r1 = 0, r2 = 0;
    for (int i = 0; i < 6; i++) {
      double vwx = vx - wz * Y[i], vwy = vy + wz * X[i];
      vlo[i] = cd[i] * vwx + sd[i] * vwy;
      vla[i] = cd[i] * vwy - sd[i] * vwx;
      double av = fabs(vlo[i]);
      den[i] = av > vfl ? av : vfl;
      double alpha = atan(-vla[i] / den[i]); /* atan2(-v_lat, den) with den > 0 */
      ba[i] = Bc * (alpha + Sh);
      g[i] = ba[i] - Ec * (ba[i] - atan(ba[i]));
      atg[i] = atan(g[i]);
      fa[i] = Dc * sin(Cc * atg[i]) + Sv;
      double sa = vlo[i] * (1.0 / vfr);
      sat[i] = sa > 1 ? 1 : (sa < -1 ? -1 : sa);
      fd[i] = (T[i] > 0 ? T[i] : 0) * invr + (T[i] < 0 ? T[i] : 0) * (invr * sat[i]);
      crs[i] = cr * sat[i];
      double rc = crs[i] * cd[i], rs = crs[i] * sd[i];
      pxs += fd[i] * cd[i] - fa[i] * sd[i];
      pys += fd[i] * sd[i] + fa[i] * cd[i];
      a11 += rc * KX[i];
      a12 += rc * KY[i];
      a21 += rs * KX[i];
      a22 += rs * KY[i];
      r1 += rc * FS[i];
      r2 += rs * FS[i];
    }
    pxs -= drag * vx * fabs(vx);
    double b1 = pxs - r1, b2 = pys - r2, inv_det = 1.0 / (a11 * a22 - a12 * a21);
    double ax = (a22 * b1 - a12 * b2) * inv_det, ay = (a11 * b2 - a21 * b1) * inv_det;
    double fz[6], fl[6], mz = 0, fzs = 0, sds = 0;
    for (int i = 0; i < 6; i++) {
      fz[i] = FS[i] + KX[i] * ax + KY[i] * ay;
      fl[i] = fd[i] - crs[i] * fz[i];
      double fx = fl[i] * cd[i] - fa[i] * sd[i], fy = fl[i] * sd[i] + fa[i] * cd[i];
      mz += X[i] * fy - Y[i] * fx;
      fzs += fz[i];
      sds += SD[i] * fz[i];
    }
    double wzd = mz * (1.0 / iz), ratio = sds / fzs;
    ratio_out[j] = ratio;
    double cp = cos(psi), sp = sin(psi);
    if (phi) {
      /* tangents over (vx, vy, wz, a_1..a_nk), as linearize._forces_tangent */
      double d_px[DET_MAXP], d_py[DET_MAXP], d_a11[DET_MAXP], d_a12[DET_MAXP], d_a21[DET_MAXP], d_a22[DET_MAXP];
      double d_b1[DET_MAXP], d_b2[DET_MAXP], d_fdw[6][DET_MAXP], d_crsw[6][DET_MAXP], d_fw[6][DET_MAXP], ddw[6][DET_MAXP];
      for (int q = 0; q < P; q++) d_px[q] = d_py[q] = d_a11[q] = d_a12[q] = d_a21[q] = d_a22[q] = d_b1[q] = d_b2[q] = 0;
      for (int i = 0; i < 6; i++) {
        double free_ = fabs(vlo[i]) > vfl ? 1.0 : 0.0, sg = vlo[i] > 0 ? 1.0 : (vlo[i] < 0 ? -1.0 : 0.0);
        double qd = vla[i] * vla[i] + den[i] * den[i];
        double kg = Bc * (1.0 - Ec + Ec / (1.0 + ba[i] * ba[i]));
        double kf = Dc * Cc * cos(Cc * atg[i]) / (1.0 + g[i] * g[i]);
        double unsat = fabs(vlo[i] * (1.0 / vfr)) < 1.0 ? 1.0 : 0.0;
        double kdrive = invr * ((T[i] > 0 ? 1.0 : 0.0) + (T[i] < 0 ? 1.0 : 0.0) * sat[i]);
        double ktneg = (T[i] < 0 ? T[i] : 0) * invr;
        double rc = crs[i] * cd[i], rs = crs[i] * sd[i];
        for (int q = 0; q < P; q++) {
          double dvwx = seed_vwx[i][q], dvwy = seed_vwy[i][q], dT = seed_T[i][q], dd = seed_d[i][q];
          double dvlo = cd[i] * dvwx + sd[i] * dvwy + vla[i] * dd;
          double dvla = cd[i] * dvwy - sd[i] * dvwx - vlo[i] * dd;
          double dden = sg * free_ * dvlo;
          double dal = (-den[i] * dvla + vla[i] * dden) / qd;
          double df = kf * (kg * dal);
          double dsat = unsat * (1.0 / vfr) * dvlo;
          double dfd = kdrive * dT + ktneg * dsat;
          double dcrs = cr * dsat;
          double drc = cd[i] * dcrs - rs * dd;
          double drs = sd[i] * dcrs + rc * dd;
          d_px[q] += cd[i] * dfd - fd[i] * sd[i] * dd - sd[i] * df - fa[i] * cd[i] * dd;
          d_py[q] += sd[i] * dfd + fd[i] * cd[i] * dd + cd[i] * df - fa[i] * sd[i] * dd;
          d_a11[q] += drc * KX[i];
          d_a12[q] += drc * KY[i];
          d_a21[q] += drs * KX[i];
          d_a22[q] += drs * KY[i];
          d_b1[q] -= drc * FS[i];
          d_b2[q] -= drs * FS[i];
          d_fdw[i][q] = dfd;
          d_crsw[i][q] = dcrs;
          d_fw[i][q] = df;
          ddw[i][q] = dd;
        }
      }
      double t_ax[DET_MAXP], t_ay[DET_MAXP], t_wz[DET_MAXP], t_r[DET_MAXP], dwz[DET_MAXP], dfzs[DET_MAXP], dside[DET_MAXP];
      d_px[0] -= 2.0 * drag * fabs(vx);
      for (int q = 0; q < P; q++) {
        double db1 = d_px[q] + d_b1[q], db2 = d_py[q] + d_b2[q];
        double ddet = d_a11[q] * a22 + a11 * d_a22[q] - d_a12[q] * a21 - a12 * d_a21[q];
        t_ax[q] = (d_a22[q] * b1 + a22 * db1 - d_a12[q] * b2 - a12 * db2 - ax * ddet) * inv_det;
        t_ay[q] = (d_a11[q] * b2 + a11 * db2 - d_a21[q] * b1 - a21 * db1 - ay * ddet) * inv_det;
        dwz[q] = dfzs[q] = dside[q] = 0.0;
      }
      for (int i = 0; i < 6; i++) {
        const double kxi = KX[i], kyi = KY[i], fzi = fz[i], crsi = crs[i], cdi = cd[i], sdi = sd[i];
        const double flsd = fl[i] * sdi, flcd = fl[i] * cdi, facd = fa[i] * cdi, fasd = fa[i] * sdi;
        for (int q = 0; q < P; q++) {
          double dfz = kxi * t_ax[q] + kyi * t_ay[q];
          double dfl = d_fdw[i][q] - fzi * d_crsw[i][q] - crsi * dfz;
          double dd = ddw[i][q];
          double dfx = cdi * dfl - flsd * dd - sdi * d_fw[i][q] - facd * dd;
          double dfy = sdi * dfl + flcd * dd + cdi * d_fw[i][q] - fasd * dd;
          dwz[q] += X[i] * dfy - Y[i] * dfx;
          dfzs[q] += dfz;
          dside[q] += SD[i] * dfz;
        }
      }
      for (int q = 0; q < P; q++) {
        t_wz[q] = dwz[q] * (1.0 / iz);
        t_r[q] = (dside[q] - ratio * dfzs[q]) / fzs;
      }
      /* lift the local tangents through phi and the ramp: d (.) / d (state0, ap, an) */
      double f_vx[DET_MAXP], f_vy[DET_MAXP];
      for (int q = 0; q < P; q++) {
        f_vx[q] = t_ax[q];
        f_vy[q] = t_ay[q];
      }
      f_vx[1] += wz;
      f_vx[2] += vy;
      f_vy[0] -= wz;
      f_vy[2] -= vx;
      double dyn[3][DET_MAXD], kin[3][DET_MAXD], lr[DET_MAXD];
      const double* loc[4] = {f_vx, f_vy, t_wz, t_r};
      for (int row = 0; row < 4; row++) {
        double* out = row < 3 ? dyn[row] : lr;
        const double* tg = loc[row];
        for (int e = 0; e < ND; e++) out[e] = tg[0] * phi[0][e] + tg[1] * phi[1][e] + tg[2] * phi[2][e];
        for (int q = 0; q < nk; q++) {
          out[6 + q] += tg[3 + q] * (1.0 - w);
          out[6 + nk + q] += tg[3 + q] * w;
        }
      }
      for (int e = 0; e < ND; e++) {
        kin[0][e] = cp * phi[0][e] - sp * phi[1][e] + (-vx * sp - vy * cp) * phi[5][e];
        kin[1][e] = sp * phi[0][e] + cp * phi[1][e] + (vx * cp - vy * sp) * phi[5][e];
        kin[2][e] = phi[2][e];
      }
      if (dratio) memcpy(dratio + (size_t)j * ND, lr, sizeof(double) * ND);
      for (int e = 0; e < ND; e++) {
        phi[0][e] += dt * dyn[0][e];
        phi[1][e] += dt * dyn[1][e];
        phi[2][e] += dt * dyn[2][e];
        phi[3][e] += dt * kin[0][e];
        phi[4][e] += dt * kin[1][e];
        phi[5][e] += dt * kin[2][e];
      }
    }
    for (int i = 0; i < 6; i++) {  /* the next substep's steering */
      double cn = cd[i] * cst[i] - sd[i] * sst[i], sn = sd[i] * cst[i] + cd[i] * sst[i];
      cd[i] = cn;
      sd[i] = sn;
    }
    /* the Euler step, as det._advance_kernel */
    double npx = px + dt * (vx * cp - vy * sp), npy = py + dt * (vx * sp + vy * cp), npsi = psi + dt * wz;
    double nvx = vx + dt * (ax + vy * wz), nvy = vy + dt * (ay - vx * wz), nwz = wz + dt * wzd;
    if (!c->allow_rev && nvx <= 0.0) {
      nvx = 0.0;
      if (phi)
        for (int e = 0; e < ND; e++) phi[0][e] = 0.0;
    }
    vx = nvx;
    vy = nvy;
    wz = nwz;
    px = npx;
    py = npy;
    psi = npsi;
  }
  s_out[0] = vx;
  s_out[1] = vy;
  s_out[2] = wz;
  s_out[3] = px;
  s_out[4] = py;
  s_out[5] = psi;
}

static void det_interval(const det_ctx* c, const double* s, const double* ap, const double* an, double* s_out,
                         double* ratio_out, double (*phi)[DET_MAXD], double* dratio) {
  det_interval_n(c, c->nk, s, ap, an, s_out, ratio_out, phi, dratio);
}

#endif
