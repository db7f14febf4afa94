/* The batched iLQR of nutruck/control/ilqr.py (ILQRSolver.solve), one scenario at a time, in C: the same
 * algorithm step for step (augmented state [s, a_prev], decision w with a_t = P a_{t-1} + w_t, exact interval
 * Jacobians from det_interval.h, Gauss-Newton LTR terms, Levenberg-Marquardt, projected-Newton box QP, the
 * line search over the step lengths in decreasing order keeping the first (longest) accepted, per-scenario
 * early stop).  float64.  The torch solver is the reference (and runs where this cannot: CUDA, no compiler);
 * tests/test_ilqr.py compares the two.
 */
#include <math.h>
#include <string.h>

#include "kernels.h"
#include "vehicle/det_interval.h"

#define NX 10
#define NA 4
#define NMAX 16
#define SMAX 64

static double wrap(double a) {
  /* torch.remainder(a + pi, 2 pi) - pi */
  const double two_pi = 6.283185307179586;
  double r = fmod(a + M_PI, two_pi);
  if (r < 0) r += two_pi;
  return r - M_PI;
}

static void error6(const double* s, const double* ref, double* e) {
  for (int i = 0; i < 5; i++) e[i] = s[i] - ref[i];
  e[5] = wrap(s[5] - ref[5]);
}

/* Solve the n x n SPD system H x = b (Cholesky, in place copies); returns 0 when not positive definite. */
static int chol_solve(int n, const double* H, const double* b, int nrhs, double* x) {
  double L[NA * NA];
  for (int i = 0; i < n; i++) {
    for (int j = 0; j <= i; j++) {
      double s = H[i * n + j];
      for (int q = 0; q < j; q++) s -= L[i * n + q] * L[j * n + q];
      if (i == j) {
        if (!(s > 0)) return 0;
        L[i * n + i] = sqrt(s);
      } else {
        L[i * n + j] = s / L[j * n + j];
      }
    }
  }
  for (int r = 0; r < nrhs; r++) {
    double y[NA];
    for (int i = 0; i < n; i++) {
      double s = b[i * nrhs + r];
      for (int q = 0; q < i; q++) s -= L[i * n + q] * y[q];
      y[i] = s / L[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) {
      double s = y[i];
      for (int q = i + 1; q < n; q++) s -= L[q * n + i] * x[q * nrhs + r];
      x[i * nrhs + r] = s / L[i * n + i];
    }
  }
  return 1;
}

/* H restricted to the free components (identity elsewhere) solved against rhs (zero on the clamped). */
static int masked_solve(const double H[NA][NA], const int* freem, const double* rhs, int nrhs, double* x) {
  double Hm[NA * NA], bm[NA * NX];
  for (int i = 0; i < NA; i++) {
    for (int j = 0; j < NA; j++) Hm[i * NA + j] = (freem[i] && freem[j]) ? H[i][j] : (i == j ? 1.0 : 0.0);
    for (int r = 0; r < nrhs; r++) bm[i * nrhs + r] = freem[i] ? rhs[i * nrhs + r] : 0.0;
  }
  int ok = chol_solve(NA, Hm, bm, nrhs, x);
  for (int i = 0; i < NA; i++)
    if (!freem[i])
      for (int r = 0; r < nrhs; r++) x[i * nrhs + r] = 0.0;
  return ok;
}

static double qp_value(const double H[NA][NA], const double* g, const double* x) {
  double v = 0;
  for (int i = 0; i < NA; i++) {
    double hx = 0;
    for (int j = 0; j < NA; j++) hx += H[i][j] * x[j];
    v += 0.5 * x[i] * hx + g[i] * x[i];
  }
  return v;
}

/* argmin 1/2 x'Hx + g'x, lo <= x <= hi: the unconstrained minimum when feasible, else projected Newton. */
static int box_qp(const double H[NA][NA], const double* g, const double* lo, const double* hi, double* x, int* freem) {
  int all[NA] = {1, 1, 1, 1};
  double mg[NA];
  for (int i = 0; i < NA; i++) mg[i] = -g[i];
  if (!masked_solve(H, all, mg, 1, x)) return 0;
  int feasible = 1;
  for (int i = 0; i < NA; i++) {
    freem[i] = 1;
    if (!(x[i] >= lo[i] && x[i] <= hi[i])) feasible = 0;
  }
  if (feasible) return 1;
  for (int i = 0; i < NA; i++) x[i] = fmin(fmax(0.0, lo[i]), hi[i]);
  for (int it = 0; it < 12; it++) {
    double grad[NA], d[NA];
    for (int i = 0; i < NA; i++) {
      grad[i] = g[i];
      for (int j = 0; j < NA; j++) grad[i] += H[i][j] * x[j];
      int clamped = (x[i] <= lo[i] && grad[i] > 0) || (x[i] >= hi[i] && grad[i] < 0);
      freem[i] = !clamped;
      mg[i] = -grad[i];
    }
    if (!masked_solve(H, freem, mg, 1, d)) return 0;
    int small = 1;
    for (int i = 0; i < NA; i++)
      if (!(fabs(d[i]) <= 1e-12 * (1.0 + fabs(x[i])))) small = 0;
    if (small) break;
    double f0 = qp_value(H, g, x), step = 1.0;
    for (int q = 0; q < 10; q++, step *= 0.5) {
      double cand[NA];
      for (int i = 0; i < NA; i++) cand[i] = fmin(fmax(x[i] + step * d[i], lo[i]), hi[i]);
      if (qp_value(H, g, cand) <= f0 + 1e-12 * fabs(f0)) {
        memcpy(x, cand, sizeof cand);
        break;
      }
    }
  }
  double grad[NA];
  for (int i = 0; i < NA; i++) {
    grad[i] = g[i];
    for (int j = 0; j < NA; j++) grad[i] += H[i][j] * x[j];
    freem[i] = !((x[i] <= lo[i] && grad[i] > 0) || (x[i] >= hi[i] && grad[i] < 0));
  }
  return 1;
}

/* the solver's view of one scenario */
typedef struct {
  const ilqr_config* cfg;
  det_ctx det;
  const double *s0, *a_cur, *ref;
  int first, N, S;
} problem;

static void bounds(const ilqr_config* cfg, int free_rate, double* lo, double* hi) {
  lo[0] = -cfg->torque_brake_max;
  hi[0] = cfg->torque_drive_max;
  for (int i = 1; i < NA; i++) {
    lo[i] = free_rate ? -cfg->steer_max : -cfg->steer_step;
    hi[i] = free_rate ? cfg->steer_max : cfg->steer_step;
  }
}

static double carry(int free_rate, int i) { return (free_rate || i == 0) ? 0.0 : 1.0; }

/* the feasible action from the previous one and the decision w */
static void apply_action(const ilqr_config* cfg, const double* prev, const double* w, int free_rate, double* a) {
  double lo[NA], hi[NA];
  bounds(cfg, free_rate, lo, hi);
  for (int i = 0; i < NA; i++) a[i] = carry(free_rate, i) * prev[i] + fmin(fmax(w[i], lo[i]), hi[i]);
  for (int i = 1; i < NA; i++) a[i] = fmin(fmax(a[i], -cfg->steer_max), cfg->steer_max);
}

/* the objective of actions a (N, 4) with the states (N + 1, 6) and substep ratios (N, S) they give */
static double cost(const problem* pb, const double* a, const double* states, const double* ratio) {
  const ilqr_config* cfg = pb->cfg;
  int N = pb->N, S = pb->S;
  double J = 0;
  for (int t = 0; t < N; t++) {
    for (int i = 0; i < NA; i++) {
      double du = a[t * NA + i] - pb->a_cur[i];
      J += 0.5 * du * du * cfg->r[i];
    }
    double e[6], wt = t == N - 1 ? cfg->terminal_factor : 1.0;
    error6(states + (t + 1) * 6, pb->ref + t * 6, e);
    double q = 0;
    for (int i = 0; i < 6; i++) q += e[i] * e[i] * cfg->q[i];
    J += 0.5 * q * wt;
    if (cfg->q_ltr > 0 || cfg->q_violation > 0) {
      double acc = 0;
      for (int j = 0; j < S; j++) {
        double l = fabs(ratio[t * S + j]), over = fmax(l - cfg->ltr_max, 0.0);
        acc += 0.5 * cfg->q_ltr * l * l + 0.5 * cfg->q_violation * over * over;
      }
      J += acc / S;
    }
  }
  return J;
}

/* roll out actions a from s0: states (N + 1, 6), ratios (N, S) */
static void rollout(const problem* pb, const double* a, double* states, double* ratio) {
  memcpy(states, pb->s0, sizeof(double) * 6);
  for (int t = 0; t < pb->N; t++) {
    const double* prev = t == 0 ? (pb->first ? a : pb->a_cur) : a + (t - 1) * NA;
    det_interval_n(&pb->det, NA, states + t * 6, prev, a + t * NA, states + (t + 1) * 6, ratio + t * pb->S, NULL, NULL);
  }
}

/* the backward pass along nominal actions a: k (N, 4), K (N, 4, 10), dv1, dv2; 0 if a solve failed */
static int backward(const problem* pb, const double* a, double mu, double* kff, double* Kfb, double* dv1, double* dv2) {
  const ilqr_config* cfg = pb->cfg;
  const int N = pb->N, S = pb->S, ND = 14;
  static __thread double phi[NMAX][6][DET_MAXD], dr[NMAX][SMAX * 14], rt[NMAX][SMAX], st[NMAX + 1][6];
  memcpy(st[0], pb->s0, sizeof(double) * 6);
  for (int t = 0; t < N; t++) {
    const double* prev = t == 0 ? (pb->first ? a : pb->a_cur) : a + (t - 1) * NA;
    det_interval_n(&pb->det, NA, st[t], prev, a + t * NA, st[t + 1], rt[t], phi[t], dr[t]);
  }
  double Vx[NX] = {0}, Vxx[NX][NX];
  memset(Vxx, 0, sizeof Vxx);
  {
    double e[6];
    error6(st[N], pb->ref + (N - 1) * 6, e);
    for (int i = 0; i < 6; i++) {
      Vx[i] = cfg->terminal_factor * cfg->q[i] * e[i];
      Vxx[i][i] = cfg->terminal_factor * cfg->q[i];
    }
  }
  *dv1 = *dv2 = 0;
  const int uses_ltr = cfg->q_ltr > 0 || cfg->q_violation > 0;
  for (int t = N - 1; t >= 0; t--) {
    const int fr = pb->first && t == 0;
    double P[NA];
    for (int i = 0; i < NA; i++) P[i] = carry(fr, i);
    /* A (10 x 10), B (10 x 4) of (x, w) -> x' */
    double A[NX][NX], B[NX][NA];
    memset(A, 0, sizeof A);
    memset(B, 0, sizeof B);
    for (int r = 0; r < 6; r++) {
      for (int c = 0; c < 6; c++) A[r][c] = phi[t][r][c];
      for (int i = 0; i < NA; i++) {
        double dp = phi[t][r][6 + i], dn = phi[t][r][6 + NA + i];
        A[r][6 + i] = fr ? 0.0 : dp + dn * P[i];
        B[r][i] = fr ? dp + dn : dn;
      }
    }
    for (int i = 0; i < NA; i++) {
      A[6 + i][6 + i] = P[i];
      B[6 + i][i] = 1.0;
    }
    /* stage cost over (x, w): g (14), H (14 x 14) */
    double g[NX + NA] = {0}, H[NX + NA][NX + NA];
    memset(H, 0, sizeof H);
    for (int i = 0; i < NA; i++) {
      double du = a[t * NA + i] - pb->a_cur[i];
      g[NX + i] += cfg->r[i] * du;
      g[6 + i] += P[i] * cfg->r[i] * du;
      H[NX + i][NX + i] += cfg->r[i];
      H[6 + i][6 + i] += P[i] * cfg->r[i] * P[i];
      H[NX + i][6 + i] += cfg->r[i] * P[i];
      H[6 + i][NX + i] += cfg->r[i] * P[i];
    }
    if (t >= 1) {
      double e[6];
      error6(st[t], pb->ref + (t - 1) * 6, e);
      for (int i = 0; i < 6; i++) {
        g[i] += cfg->q[i] * e[i];
        H[i][i] += cfg->q[i];
      }
    }
    if (uses_ltr) {
      for (int j = 0; j < S; j++) {
        const double* d = dr[t] + j * ND;
        double r = rt[t][j], over = fmax(fabs(r) - cfg->ltr_max, 0.0), sg = r > 0 ? 1.0 : (r < 0 ? -1.0 : 0.0);
        double gw = (cfg->q_ltr * r + cfg->q_violation * over * sg) / S;
        double hw = (cfg->q_ltr + cfg->q_violation * (over > 0 ? 1.0 : 0.0)) / S;
        double m[NX + NA];  /* L' d: (s, a_prev, a_t) -> (x, w) */
        for (int i = 0; i < 6; i++) m[i] = d[i];
        for (int i = 0; i < NA; i++) {
          m[6 + i] = fr ? 0.0 : d[6 + i] + P[i] * d[6 + NA + i];
          m[NX + i] = fr ? d[6 + i] + d[6 + NA + i] : d[6 + NA + i];
        }
        for (int p = 0; p < NX + NA; p++) {
          g[p] += gw * m[p];
          for (int q = 0; q < NX + NA; q++) H[p][q] += hw * m[p] * m[q];
        }
      }
    }
    /* Q terms */
    double Qx[NX], Qu[NA], Qxx[NX][NX], Quu[NA][NA], Qux[NA][NX], VA[NX][NX], VB[NX][NA];
    for (int i = 0; i < NX; i++)
      for (int j = 0; j < NX; j++) {
        double s = 0;
        for (int q = 0; q < NX; q++) s += Vxx[i][q] * A[q][j];
        VA[i][j] = s;
      }
    for (int i = 0; i < NX; i++)
      for (int j = 0; j < NA; j++) {
        double s = 0;
        for (int q = 0; q < NX; q++) s += Vxx[i][q] * B[q][j];
        VB[i][j] = s;
      }
    for (int i = 0; i < NX; i++) {
      double s = g[i];
      for (int q = 0; q < NX; q++) s += A[q][i] * Vx[q];
      Qx[i] = s;
      for (int j = 0; j < NX; j++) {
        double z = H[i][j];
        for (int q = 0; q < NX; q++) z += A[q][i] * VA[q][j];
        Qxx[i][j] = z;
      }
    }
    for (int i = 0; i < NA; i++) {
      double s = g[NX + i];
      for (int q = 0; q < NX; q++) s += B[q][i] * Vx[q];
      Qu[i] = s;
      for (int j = 0; j < NA; j++) {
        double z = H[NX + i][NX + j];
        for (int q = 0; q < NX; q++) z += B[q][i] * VB[q][j];
        Quu[i][j] = z;
      }
      for (int j = 0; j < NX; j++) {
        double z = H[NX + i][j];
        for (int q = 0; q < NX; q++) z += VB[q][i] * A[q][j];
        Qux[i][j] = z;
      }
    }
    double Qr[NA][NA];
    for (int i = 0; i < NA; i++)
      for (int j = 0; j < NA; j++) Qr[i][j] = Quu[i][j] + (i == j ? mu * cfg->reg[i] : 0.0);
    /* the box QP on the step of w */
    double wbar[NA], lo[NA], hi[NA], kt[NA], Kt[NA * NX];
    int freem[NA];
    bounds(cfg, fr, lo, hi);
    for (int i = 0; i < NA; i++) {
      double before = t > 0 ? a[(t - 1) * NA + i] : pb->a_cur[i];
      wbar[i] = a[t * NA + i] - P[i] * before;
      lo[i] -= wbar[i];
      hi[i] -= wbar[i];
    }
    if (!box_qp(Qr, Qu, lo, hi, kt, freem)) return 0;
    double mq[NA * NX];
    for (int i = 0; i < NA; i++)
      for (int j = 0; j < NX; j++) mq[i * NX + j] = -Qux[i][j];
    if (!masked_solve(Qr, freem, mq, NX, Kt)) return 0;
    memcpy(kff + t * NA, kt, sizeof kt);
    memcpy(Kfb + t * NA * NX, Kt, sizeof Kt);
    double quuk[NA];
    for (int i = 0; i < NA; i++) {
      quuk[i] = 0;
      for (int j = 0; j < NA; j++) quuk[i] += Quu[i][j] * kt[j];
      *dv1 += kt[i] * Qu[i];
      *dv2 += 0.5 * kt[i] * quuk[i];
    }
    /* the value function */
    for (int i = 0; i < NX; i++) {
      double s = Qx[i];
      for (int q = 0; q < NA; q++) s += Kt[q * NX + i] * (quuk[q] + Qu[q]) + Qux[q][i] * kt[q];
      Vx[i] = s;
    }
    double KQ[NA][NX];  /* Quu K + Qux */
    for (int q = 0; q < NA; q++)
      for (int j = 0; j < NX; j++) {
        double s = Qux[q][j];
        for (int r = 0; r < NA; r++) s += Quu[q][r] * Kt[r * NX + j];
        KQ[q][j] = s;
      }
    for (int i = 0; i < NX; i++)
      for (int j = 0; j < NX; j++) {
        double s = Qxx[i][j];
        for (int q = 0; q < NA; q++) s += Kt[q * NX + i] * KQ[q][j] + Qux[q][i] * Kt[q * NX + j];
        Vxx[i][j] = s;
      }
    for (int i = 0; i < NX; i++)
      for (int j = 0; j < i; j++) {
        double m = 0.5 * (Vxx[i][j] + Vxx[j][i]);
        Vxx[i][j] = Vxx[j][i] = m;
      }
  }
  return 1;
}

/* the initial guess g (N, 4) made feasible into a, with its rollout and cost */
static double start_from(const problem* pb, const double* g, double* a, double* X, double* R) {
  const double* prev = pb->a_cur;
  for (int t = 0; t < pb->N; t++) {
    int fr = pb->first && t == 0;
    double w[NA];
    for (int i = 0; i < NA; i++) w[i] = g[t * NA + i] - carry(fr, i) * prev[i];
    apply_action(pb->cfg, prev, w, fr, a + t * NA);
    prev = a + t * NA;
  }
  rollout(pb, a, X, R);
  return cost(pb, a, X, R);
}

void ilqr_solve_f64(int64_t nb, const ilqr_config *cfg, const double *s0, const double *a_cur, const double *ref,
                    const double *init, const double *init2, const uint8_t *first, double *o_actions, double *o_cost,
                    int64_t *o_iters, double *o_states, double *o_ratio) {
  const int N = cfg->horizon, S = cfg->substeps;
  for (int64_t b = 0; b < nb; b++) {
    problem pb = {cfg, {cfg->consts, cfg->basis, NA, S, cfg->ramp, cfg->allow_rev, cfg->dt}, s0 + b * 6, a_cur + b * NA,
                  ref + b * N * 6, first[b], N, S};
    double a[NMAX * NA], na[NMAX * NA], X[(NMAX + 1) * 6], nX[(NMAX + 1) * 6], R[NMAX * SMAX], nR[NMAX * SMAX];
    double kff[NMAX * NA], Kfb[NMAX * NA * NX];
    /* the initial guess made feasible; of two guesses the cheaper (the first on a tie) */
    double J = start_from(&pb, init + b * N * NA, a, X, R), mu = cfg->mu_init;
    if (init2 && pb.s0[0] < cfg->alt_below) {
      double J2 = start_from(&pb, init2 + b * N * NA, na, nX, nR);
      if (J2 < J || (!isfinite(J) && isfinite(J2))) {
        J = J2;
        memcpy(a, na, sizeof(double) * N * NA);
        memcpy(X, nX, sizeof(double) * (N + 1) * 6);
        memcpy(R, nR, sizeof(double) * N * S);
      }
    }
    int done = !isfinite(J);
    int64_t count = 0;
    for (int it = 0; it < cfg->max_iterations && !done; it++) {
      double dv1, dv2;
      int accepted = 0;
      double Jn = J;
      int solved = backward(&pb, a, mu, kff, Kfb, &dv1, &dv2);
      if (solved && -(dv1 + dv2) <= cfg->tolerance * fabs(J)) {  /* the full step would gain less than the tolerance */
        done = 1;
        break;
      }
      if (solved) {
        for (int q = 0; q < cfg->n_alpha && !accepted; q++) {
          double alpha = cfg->alpha[q];
          /* the forward pass */
          memcpy(nX, pb.s0, sizeof(double) * 6);
          for (int t = 0; t < N; t++) {
            int fr = pb.first && t == 0;
            const double* before = t > 0 ? a + (t - 1) * NA : pb.a_cur;
            const double* pnew = t > 0 ? na + (t - 1) * NA : pb.a_cur;
            double dx[NX], w[NA];
            for (int i = 0; i < 6; i++) dx[i] = t == 0 ? 0.0 : nX[t * 6 + i] - X[t * 6 + i];
            for (int i = 0; i < NA; i++) dx[6 + i] = t == 0 ? 0.0 : pnew[i] - before[i];
            for (int i = 0; i < NA; i++) {
              double s = a[t * NA + i] - carry(fr, i) * before[i] + alpha * kff[t * NA + i];
              for (int j = 0; j < NX; j++) s += Kfb[(t * NA + i) * NX + j] * dx[j];
              w[i] = s;
            }
            apply_action(cfg, pnew, w, fr, na + t * NA);
            const double* from = fr ? na : pnew;
            det_interval_n(&pb.det, NA, nX + t * 6, from, na + t * NA, nX + (t + 1) * 6, nR + t * S, NULL, NULL);
          }
          double Jc = cost(&pb, na, nX, nR);
          double expected = alpha * dv1 + alpha * alpha * dv2;
          if (isfinite(Jc) && Jc - J <= cfg->armijo * fmin(expected, 0.0) && Jc < J) {
            accepted = 1;
            Jn = Jc;
          }
        }
      }
      if (accepted) {
        double rel = (J - Jn) / fmax(fabs(J), 1e-12);
        memcpy(a, na, sizeof(double) * N * NA);
        memcpy(X, nX, sizeof(double) * (N + 1) * 6);
        memcpy(R, nR, sizeof(double) * N * S);
        count++;
        J = Jn;
        if (rel < cfg->tolerance) done = 1;
      }
      if (mu >= cfg->mu_max) done = 1;
      mu = accepted ? fmax(mu * cfg->mu_down, cfg->mu_min) : fmin(mu * cfg->mu_up, cfg->mu_max);
    }
    memcpy(o_actions + b * N * NA, a, sizeof(double) * N * NA);
    memcpy(o_states + b * (N + 1) * 6, X, sizeof(double) * (N + 1) * 6);
    memcpy(o_ratio + b * N * S, R, sizeof(double) * N * S);
    o_cost[b] = J;
    o_iters[b] = count;
  }
}
