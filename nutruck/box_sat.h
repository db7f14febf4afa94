/* The oriented-box helpers of the C kernels' separating-axis tests, static inline, for one REAL: included by a
 * kernel file inside its REAL part (with REAL, KN and MATH defined), once per variant; no include guard, not part of
 * nutruck/kernels.h.  Faithful transcriptions, bit for bit, of nutruck.geometry.box_corners and boxes_overlap in
 * torch's order: torch.linalg.norm of (x, y) is sqrt(fma(y, y, x * x)) (the "fused" form, see
 * nutruck._kernels.norm2_mode), a 2-long einsum is a0 * b0 + a1 * b1.  Used by nutruck/metrics/box_kernels.c and
 * nutruck/planning/pdm/pdm_kernels.c. */

static inline REAL KN(bk_norm2)(REAL x, REAL y) { return MATH(sqrt)(MATH(fma)(y, y, x * x)); }

/* nutruck.geometry.box_corners: FL, RL, RR, FR */
static inline void KN(bk_corners)(REAL cx, REAL cy, REAL c, REAL s, REAL l, REAL w, REAL* o) {
  const REAL hl = (REAL)0.5 * l, hw = (REAL)0.5 * w;
  const REAL lx[4] = {hl, -hl, -hl, hl}, ly[4] = {hw, hw, -hw, -hw};
  for (int j = 0; j < 4; j++) {
    o[2 * j] = (c * lx[j] - s * ly[j]) + cx;
    o[2 * j + 1] = (s * lx[j] + c * ly[j]) + cy;
  }
}

/* the two edge directions (corner 1 - corner 0, corner 3 - corner 0), normalised */
static inline void KN(bk_axes)(const REAL* c, REAL* ax) {
  for (int m = 0; m < 2; m++) {
    const int j = m ? 3 : 1;
    REAL ex = c[2 * j] - c[0], ey = c[2 * j + 1] - c[1];
    REAL n = KN(bk_norm2)(ex, ey);
    n = n < (REAL)1e-12 ? (REAL)1e-12 : n;
    ax[2 * m] = ex / n;
    ax[2 * m + 1] = ey / n;
  }
}

static inline void KN(bk_project)(const REAL* ax, const REAL* c, REAL* lo, REAL* hi) {
  REAL mn = ax[0] * c[0] + ax[1] * c[1], mx = mn;
  for (int j = 1; j < 4; j++) {
    REAL p = ax[0] * c[2 * j] + ax[1] * c[2 * j + 1];
    mn = p < mn ? p : mn;
    mx = p > mx ? p : mx;
  }
  *lo = mn;
  *hi = mx;
}

/* nutruck.geometry.boxes_overlap: touching counts */
static inline int KN(bk_overlap)(const REAL* a, const REAL* b) {
  REAL ax[8];
  KN(bk_axes)(a, ax);
  KN(bk_axes)(b, ax + 4);
  for (int m = 0; m < 4; m++) {
    REAL alo, ahi, blo, bhi;
    KN(bk_project)(ax + 2 * m, a, &alo, &ahi);
    KN(bk_project)(ax + 2 * m, b, &blo, &bhi);
    if (ahi < blo || bhi < alo) return 0;
  }
  return 1;
}
