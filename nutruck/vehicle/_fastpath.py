"""The fused CPU fast path of :meth:`nutruck.vehicle.det.DETModel.advance`: one C function that runs all
substeps of a control interval for a block of samples, vectorised over the batch (SIMD through glibc's
vector maths library), the batch split over ``torch.get_num_threads()`` Python threads (ctypes releases
the GIL; no second OpenMP runtime next to torch's).

The C source below is the same equations as :func:`nutruck.vehicle.det._forces` and
:func:`nutruck.vehicle.det._advance_kernel`, written once per sample lane; it is compiled with the system C
compiler on first use by :mod:`nutruck._cbuild` (cached, loaded with ctypes).
Arithmetic shortcuts, all exact to rounding: the steering cosines/sines along the control ramp come from
one angle-addition rotation per substep; ``atan2(y, x)`` with ``x >= v_floor > 0`` is ``atan(y / x)``.
Where no compiler is found or the build fails, :func:`available` is False and the caller uses eager torch.
"""

from __future__ import annotations

import ctypes

import torch

from .. import _cbuild

_TEMPLATE = r"""
/* k: x[6] y[6] fs[6] kx[6] ky[6] side[6] m iz B C D E Sh Sv inv_r cr drag v_floor v_fric  (49 doubles) */
typedef struct { REAL X[6], Y[6], FS[6], KX[6], KY[6], SD[6], m, iz_inv, B, C, D, E, Sh, Sv, invr, cr, drag, vfl, vfr_inv; } K_REAL;

/* one block of up to BLK samples through S substeps; lanes past n repeat the last sample */
static void block_REAL(const K_REAL* K, long b0, int n, int S, const REAL* st, const REAL* up, const REAL* un,
                       REAL dt, int ramp, int allow_rev, REAL* buf,
                       REAL* o_s, REAL* o_ltr, REAL* o_fz, REAL* o_acc) {
  REAL vx[BLK], vy[BLK], wz[BLK], px[BLK], py[BLK], ps[BLK], cps[BLK], sps[BLK];
  REAL t0[6][BLK], tq[6][BLK], c[6][BLK], s[6][BLK], cst[6][BLK], sst[6][BLK];
  for (int l = 0; l < BLK; l++) {
    long r = b0 + (l < n ? l : n - 1);
    const REAL* q = st + r * 6;
    vx[l] = q[0]; vy[l] = q[1]; wz[l] = q[2]; px[l] = q[3]; py[l] = q[4]; ps[l] = q[5];
    cps[l] = cos@(q[5]); sps[l] = sin@(q[5]);
    const REAL* a = up + r * 12;
    const REAL* b = un + r * 12;
    for (int i = 0; i < 6; i++) {
      if (ramp) {
        REAL dd = (b[6 + i] - a[6 + i]) / S;
        t0[i][l] = a[i]; tq[i][l] = (b[i] - a[i]) / S;
        c[i][l] = cos@(a[6 + i]); s[i][l] = sin@(a[6 + i]); cst[i][l] = cos@(dd); sst[i][l] = sin@(dd);
      } else {
        t0[i][l] = b[i]; tq[i][l] = 0; c[i][l] = cos@(b[6 + i]); s[i][l] = sin@(b[6 + i]);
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
        REAL avlo = fabs@(vlo);
        REAL alpha = atan@(-vla / (avlo > vfl ? avlo : vfl));
        REAL ba = Bc * (alpha + Sh);
        REAL f = Dc * sin@(Cc * atan@(ba - Ec * (ba - atan@(ba)))) + Sv;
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
      Px -= drag * Vx * fabs@(Vx);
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
      bs[6 * BLK + l] = fabs@(sd) / fzs; bs[13 * BLK + l] = ax; bs[14 * BLK + l] = ay;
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

/* 1 when no element is Inf/NaN (exponent bits, immune to -ffast-math) */
int NAME_finite(const REAL* p, long n) {
  for (long i = 0; i < n; i++) {
    UINT v;
    memcpy(&v, p + i, sizeof v);
    if ((v & EXPMASK) == EXPMASK) return 0;
  }
  return 1;
}

/* the actuator limits of DETModel.clip_controls: torque clamp, steering rate and range */
void NAME_clip(long nb, const REAL* up, const REAL* un, REAL* out, REAL tmin, REAL tmax, REAL step, REAL smax) {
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

void NAME(long nb, int S, const REAL* st, const REAL* up, const REAL* un, const double* k, REAL dt,
          int ramp, int allow_rev, REAL* o_s, REAL* o_ltr, REAL* o_fz, REAL* o_acc) {
  K_REAL K;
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
    block_REAL(&K, b0, n, S, st, up, un, dt, ramp, allow_rev, buf, o_s, o_ltr, o_fz, o_acc);
  }
  free(buf);
}
"""

_HEADER = "#include <math.h>\n#include <stdlib.h>\n#include <string.h>\n#define BLK 64\n"
_SOURCE = _HEADER + "".join(
    _TEMPLATE.replace("NAME", name).replace("REAL", real).replace("UINT", uint).replace("EXPMASK", mask)
    .replace("@", suffix)
    for name, real, uint, mask, suffix in (
        ("det_advance_f32", "float", "unsigned int", "0x7f800000u", "f"),
        ("det_advance_f64", "double", "unsigned long long", "0x7ff0000000000000ull", ""))
)

# -ffast-math (finite maths included) is what makes glibc declare its SIMD atan/sin variants
_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd", "-shared", "-fPIC"]
_MIN_ROWS_PER_THREAD = 512


def _declare(lib: ctypes.CDLL) -> None:
    for name, real in (("det_advance_f32", ctypes.c_float), ("det_advance_f64", ctypes.c_double)):
        fn = getattr(lib, name)
        p = ctypes.c_void_p
        fn.argtypes = [ctypes.c_long, ctypes.c_int, p, p, p, p, real, ctypes.c_int, ctypes.c_int, p, p, p, p]
        fn.restype = None
        fin = getattr(lib, name + "_finite")
        fin.argtypes, fin.restype = [p, ctypes.c_long], ctypes.c_int
        clip = getattr(lib, name + "_clip")
        clip.argtypes, clip.restype = [ctypes.c_long, p, p, p, real, real, real, real], None


def library() -> ctypes.CDLL | None:
    """The compiled library (built on first call), or ``None`` where it cannot be built or
    ``NUTRUCK_NO_FASTPATH=1``.  Without libmvec (non-glibc) the maths is scalar, still fused."""
    return _cbuild.load("det_fast", _SOURCE, _FLAGS, [["-lmvec", "-lm"], ["-lm"]], declare=_declare)


def available() -> bool:
    return library() is not None


def _name(t: torch.Tensor) -> str:
    return "det_advance_f32" if t.dtype == torch.float32 else "det_advance_f64"


def supports(*tensors: torch.Tensor) -> bool:
    """The fast path handles finite, contiguous CPU float32/float64 tensors of one dtype without autograd.
    Non-finite inputs go to the eager path, which propagates NaN faithfully (``-ffast-math`` code need not).
    The checks run in C: torch's own ops would fork its thread pool, which is slow on a busy machine."""
    lib = library()
    if lib is None:
        return False
    grad = torch.is_grad_enabled()
    dtype = tensors[0].dtype
    if not all(t.device.type == "cpu" and t.dtype == dtype and t.is_contiguous() and not (grad and t.requires_grad)
               for t in tensors) or dtype not in (torch.float32, torch.float64):
        return False
    fin = getattr(lib, _name(tensors[0]) + "_finite")
    return all(fin(t.data_ptr(), t.numel()) == 1 for t in tensors)


def clip_controls(u_prev: torch.Tensor, u_next: torch.Tensor, torque_min: float, torque_max: float, steer_step: float,
                  steer_max: float) -> torch.Tensor:
    """:meth:`nutruck.vehicle.det.DETModel.clip_controls` in C, for inputs that pass :func:`supports`."""
    out = torch.empty_like(u_next)
    b = u_next.numel() // 12
    getattr(library(), _name(u_next) + "_clip")(b, u_prev.data_ptr(), u_next.data_ptr(), out.data_ptr(), torque_min,
                                                torque_max, steer_step, steer_max)
    return out


def advance(state: torch.Tensor, u_prev: torch.Tensor, u_next: torch.Tensor, consts: torch.Tensor, substeps: int,
            dt: float, ramp: bool, allow_reverse: bool):
    """Fused interval; ``state`` ``(B, 6)``, ``u_prev``/``u_next`` ``(B, 12)``, ``consts`` ``(49,)`` float64.
    Returns ``states (B, S, 6), ltr (B, S), fz (B, S, 6), accel (B, S, 2)``."""
    lib = library()
    assert lib is not None
    lead = state.shape[:-1]
    st = state.reshape(-1, 6).contiguous()
    up = u_prev.reshape(-1, 12).to(state.dtype).contiguous()
    un = u_next.reshape(-1, 12).to(state.dtype).contiguous()
    b = st.shape[0]
    o_s = st.new_empty(b, substeps, 6)
    o_ltr = st.new_empty(b, substeps)
    o_fz = st.new_empty(b, substeps, 6)
    o_acc = st.new_empty(b, substeps, 2)
    fn = getattr(lib, _name(state))
    size = state.element_size()
    ptrs = [t.data_ptr() for t in (st, up, un, o_s, o_ltr, o_fz, o_acc)]
    per_row = (6, 12, 12, substeps * 6, substeps, substeps * 6, substeps * 2)

    def run(lo: int, hi: int) -> None:  # ctypes releases the GIL: chunks run in parallel threads
        p = [ptr + lo * w * size for ptr, w in zip(ptrs, per_row)]
        fn(hi - lo, substeps, p[0], p[1], p[2], consts.data_ptr(), dt, int(ramp), int(allow_reverse), p[3], p[4], p[5], p[6])

    _cbuild.parallel(run, b, _MIN_ROWS_PER_THREAD)
    return (o_s.reshape(*lead, substeps, 6), o_ltr.reshape(*lead, substeps), o_fz.reshape(*lead, substeps, 6),
            o_acc.reshape(*lead, substeps, 2))
