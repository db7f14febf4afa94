"""C kernels for the CPU point/polygon tests of :mod:`nutruck.geometry`: the even-odd point-in-polygon test of
:func:`~nutruck.geometry.points_in_polygons_sparse` and :func:`~nutruck.geometry.points_polygon_boundary_distance`.

Each kernel is a transcription of the torch code's rule, float operation for float operation, so that the results
are bit-identical: the ring closed at its last valid vertex (the next vertex of ``q`` is ``q + 1`` while that is
below the ring's number of valid vertices, else ``0``), the crossing test
``((y0 > py) != (y1 > py)) & (px < slope * (py - y0) + x0)`` with ``slope = (x1 - x0) / dy``, and the same
candidate filters (the runs of ``piece`` points, the closed bounding boxes, the groups of ``group`` edges with
their y-range and x-reach, padding vertices included as the torch code builds them), which also decide the
result in the last bit where a point lies on an edge.  Minima and maxima keep a NaN once met, as torch's do.
The distance kernel takes the vector norm the way torch computes ``torch.linalg.norm`` of a contiguous ``(..., 2)``
tensor on this machine (probed once against torch; the kernel is not used where neither variant matches).

Sources are built by :mod:`nutruck._cbuild` (cached, loaded with ctypes, which releases the GIL: rows are split over
``torch.get_num_threads()`` threads).  The wrappers return ``None`` where the caller must run its torch code: no
library (no compiler, ``NUTRUCK_NO_FASTPATH=1``), tensors not on the CPU, dtypes other than one shared
float32 / float64, or a distance that autograd must differentiate.
"""

from __future__ import annotations

import ctypes
import math

import torch

from . import _cbuild

_TEMPLATE = r"""
/* a minimum / maximum that keeps a NaN once met (torch's amin, amax, minimum, maximum) */
static inline REAL lo_R(REAL a, REAL b) { return (a < b || a != a) ? a : b; }
static inline REAL hi_R(REAL a, REAL b) { return (a > b || a != a) ? a : b; }

/* rows [b0, b1) of the (B, M, G) result; bounds (B, G, 4) or NULL (computed over the valid vertices), mask (B, M)
   or NULL.  Per row: polygon bounds first, a polygon's edge groups when it is first a candidate; per run of
   `piece` points the polygons whose box meets the run's box, then each point of the run.  Returns 1 when out
   of memory (nothing written), else 0. */
int pip_R(const REAL* pts, const unsigned char* mask, const REAL* poly, const unsigned char* valid, const REAL* bounds,
          long B, long M, long G, long Q, long piece, long E, long b0, long b1, unsigned char* out) {
  const REAL inf = (REAL)INFINITY;
  long C = (Q + E - 1) / E;
  /* per polygon: bounds (4), then per kept group its box (y-min, y-max, x-reach) and its E edges (x0, y0, y1,
     slope; padding gives degenerate edges, never crossed) */
  long W = 3 + 4 * E;
  REAL* bnd = (REAL*)malloc(sizeof(REAL) * (size_t)(G * 4 + G * C * W + 1));
  REAL* grp = bnd + G * 4;
  long* ng = (long*)malloc(sizeof(long) * (size_t)(G * 2 + 1));  /* kept groups, -1 until built */
  long* cand = ng + G;
  if (!bnd || !ng) {
    free(bnd);
    free(ng);
    return 1;
  }
  for (long b = b0; b < b1; b++) {
    const REAL* P = pts + b * M * 2;
    const unsigned char* pm = mask ? mask + b * M : 0;
    int any = 0;
    for (long m = 0; m < M && !any; m++) any = pm ? pm[m] : 1;
    if (!any) {
      memset(out + b * M * G, 0, (size_t)(M * G));
      continue;
    }
    for (long g = 0; g < G; g++) {
      REAL* bb = bnd + g * 4;
      ng[g] = -1;
      if (bounds) {
        const REAL* s = bounds + (b * G + g) * 4;
        bb[0] = s[0]; bb[1] = s[1]; bb[2] = s[2]; bb[3] = s[3];
        continue;
      }
      const REAL* v = poly + (b * G + g) * Q * 2;
      const unsigned char* ok = valid + (b * G + g) * Q;
      REAL xl = inf, yl = inf, xh = -inf, yh = -inf;
      for (long q = 0; q < Q; q++) {
        if (!ok[q]) {
          unsigned long long w8;  /* skip padding eight flags at a time */
          while (q + 9 <= Q && (memcpy(&w8, ok + q + 1, 8), w8 == 0)) q += 8;
          continue;
        }
        xl = lo_R(xl, v[2 * q]); yl = lo_R(yl, v[2 * q + 1]);
        xh = hi_R(xh, v[2 * q]); yh = hi_R(yh, v[2 * q + 1]);
      }
      bb[0] = xl; bb[1] = yl; bb[2] = xh; bb[3] = yh;
    }
    for (long i0 = 0; i0 < M; i0 += piece) {
      long i1 = i0 + piece < M ? i0 + piece : M;
      REAL rxl = inf, ryl = inf, rxh = -inf, ryh = -inf;
      for (long i = i0; i < i1; i++) {
        if (pm && !pm[i]) continue;
        rxl = lo_R(rxl, P[2 * i]); ryl = lo_R(ryl, P[2 * i + 1]);
        rxh = hi_R(rxh, P[2 * i]); ryh = hi_R(ryh, P[2 * i + 1]);
      }
      long nc = 0;
      for (long g = 0; g < G; g++) {
        const REAL* bb = bnd + g * 4;
        if (rxl <= bb[2] && rxh >= bb[0] && ryl <= bb[3] && ryh >= bb[1]) cand[nc++] = g;
      }
      for (long j = 0; j < nc; j++) {
        long g = cand[j];
        if (ng[g] >= 0) continue;
        /* the groups of E edges holding a valid vertex, built as the torch code builds them: a padding
           vertex gives a degenerate edge at its own place, a column past Q one at the origin, and the
           group's box spans them too */
        const REAL* v = poly + (b * G + g) * Q * 2;
        const unsigned char* ok = valid + (b * G + g) * Q;
        long n = 0, k = 0;
        for (long q = 0; q < Q; q++) n += ok[q];
        if (n < 1) n = 1;
        for (long c = 0; c < C; c++) {
          int has = 0;
          for (long e = c * E; e < c * E + E && e < Q; e++) has |= ok[e];
          if (!has) continue;
          REAL* gr = grp + (g * C + k) * W;
          REAL *ex0 = gr + 3, *ey0 = ex0 + E, *ey1 = ey0 + E, *esl = ey1 + E;
          REAL yl = inf, yh = -inf, xh = -inf;
          for (long j = 0; j < E; j++) {
            long e = c * E + j;
            REAL x0 = 0, y0 = 0, x1, y1;
            if (e < Q) { x0 = v[2 * e]; y0 = v[2 * e + 1]; }
            x1 = x0; y1 = y0;
            if (e < Q && ok[e]) {
              long nx = e + 1 < n ? e + 1 : 0;
              if (nx > Q - 1) nx = Q - 1;
              x1 = v[2 * nx]; y1 = v[2 * nx + 1];
            }
            yl = lo_R(yl, lo_R(y0, y1)); yh = hi_R(yh, hi_R(y0, y1)); xh = hi_R(xh, hi_R(x0, x1));
            REAL dy = y1 - y0;
            REAL ady = dy < 0 ? -dy : dy;
            if (ady < (REAL)1e-12) dy = (REAL)1e-12;
            ex0[j] = x0; ey0[j] = y0; ey1[j] = y1; esl[j] = (x1 - x0) / dy;
          }
          gr[0] = yl; gr[1] = yh; gr[2] = xh;
          k++;
        }
        ng[g] = k;
      }
      for (long i = i0; i < i1; i++) {
        unsigned char* o = out + (b * M + i) * G;
        memset(o, 0, (size_t)G);  /* the whole result is written in order, cheaper than scattered stores */
        if (pm && !pm[i]) continue;
        REAL px = P[2 * i], py = P[2 * i + 1];
        for (long j = 0; j < nc; j++) {
          long g = cand[j];
          const REAL* bb = bnd + g * 4;
          if (!(px >= bb[0] && px <= bb[2] && py >= bb[1] && py <= bb[3])) continue;
          int cnt = 0;
          for (long k = 0; k < ng[g]; k++) {
            const REAL* gr = grp + (g * C + k) * W;
            if (!(gr[0] <= py && gr[1] > py && gr[2] > px)) continue;
            const REAL *ex0 = gr + 3, *ey0 = ex0 + E, *ey1 = ey0 + E, *esl = ey1 + E;
            for (long e = 0; e < E; e++)
              cnt += ((ey0[e] > py) != (ey1[e] > py)) & (px < esl[e] * (py - ey0[e]) + ex0[e]);
          }
          o[g] = (unsigned char)(cnt & 1);
        }
      }
    }
  }
  free(bnd);
  free(ng);
  return 0;
}

static inline REAL norm_R(REAL x, REAL y, int fused) { return fused ? SQRT(FMA(y, y, x * x)) : SQRT(x * x + y * y); }

/* rows [n0, n1) of the (N, M, G) distances from points (N, M, 2) to the boundaries of rings (N, G, Q, 2) */
void dist_R(const REAL* pts, const REAL* poly, const unsigned char* valid, long N, long M, long G, long Q, int fused,
            long n0, long n1, REAL* out) {
  for (long r = n0; r < n1; r++) {
    for (long g = 0; g < G; g++) {
      const REAL* v = poly + (r * G + g) * Q * 2;
      const unsigned char* ok = valid + (r * G + g) * Q;
      long n = 0;
      for (long q = 0; q < Q; q++) n += ok[q];
      if (n < 1) n = 1;
      for (long m = 0; m < M; m++) {
        REAL px = pts[(r * M + m) * 2], py = pts[(r * M + m) * 2 + 1];
        REAL best = (REAL)INFINITY;
        for (long q = 0; q < Q; q++) {
          if (!ok[q]) continue;
          long nx = q + 1 < n ? q + 1 : 0;
          if (nx > Q - 1) nx = Q - 1;
          REAL ax = v[2 * q], ay = v[2 * q + 1];
          REAL dx = v[2 * nx] - ax, dy = v[2 * nx + 1] - ay;
          REAL rx = px - ax, ry = py - ay;
          REAL den = dx * dx + dy * dy;
          if (den < (REAL)1e-12) den = (REAL)1e-12;
          REAL t = (rx * dx + ry * dy) / den;
          if (t < 0) t = 0;
          if (t > 1) t = 1;
          best = lo_R(best, norm_R(rx - t * dx, ry - t * dy, fused));
        }
        out[(r * M + m) * G + g] = best;
      }
    }
  }
}
"""

_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def _source() -> str:
    head = "#include <math.h>\n#include <stdlib.h>\n#include <string.h>\n"
    f32 = _TEMPLATE.replace("_R", "_f32").replace("REAL", "float").replace("SQRT", "sqrtf").replace("FMA", "fmaf")
    f64 = _TEMPLATE.replace("_R", "_f64").replace("REAL", "double").replace("SQRT", "sqrt").replace("FMA", "fma")
    return head + f32 + f64


_SOURCE = _source()


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, i32 = ctypes.c_void_p, ctypes.c_long, ctypes.c_int
    for s in _SUFFIX.values():
        getattr(lib, f"pip_{s}").argtypes = [p, p, p, p, p] + [i64] * 8 + [p]
        getattr(lib, f"pip_{s}").restype = ctypes.c_int
        getattr(lib, f"dist_{s}").argtypes = [p, p, p, i64, i64, i64, i64, i32, i64, i64, p]
        getattr(lib, f"dist_{s}").restype = None


def library() -> ctypes.CDLL | None:
    """The kernels' library (built on first use), or ``None``."""
    return _cbuild.load("pip_kernel", _SOURCE, _cbuild.EXACT_FLAGS, declare=_declare)


def _dtype_of(*tensors: torch.Tensor) -> torch.dtype | None:
    """The one float dtype of CPU tensors the kernels take, else ``None``."""
    dt = tensors[0].dtype
    if dt not in _SUFFIX or any(t.device.type != "cpu" or t.dtype != dt for t in tensors):
        return None
    return dt


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def points_in_polygons_sparse(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor, bounds: torch.Tensor | None,
                              point_mask: torch.Tensor | None, piece: int, group: int) -> torch.Tensor | None:
    """The ``(B, M, G)`` result of :func:`nutruck.geometry.points_in_polygons_sparse` (runs of ``piece`` points, edge
    groups of ``group``), or ``None`` where the caller must run the torch code (see the module doc)."""
    lib = library()
    dt = _dtype_of(points, polygons)
    if lib is None or dt is None or any(t is not None and t.device.type != "cpu" for t in (point_valid, bounds, point_mask)):
        return None
    B, M, _ = points.shape
    G, Q = polygons.shape[1], polygons.shape[2]
    if polygons.shape[0] != B or Q == 0:  # left to the torch code (and its errors)
        return None
    pts = points.detach().contiguous()
    poly = polygons.detach().contiguous()
    ok = point_valid.to(torch.bool).expand(B, G, Q).contiguous()
    mask = None if point_mask is None else point_mask.to(torch.bool).expand(B, M).contiguous()
    bnd = None if bounds is None else bounds.detach().to(dt).expand(B, G, 4).contiguous()
    if B * M * G == 0:
        return torch.zeros(B, M, G, dtype=torch.bool)
    out = torch.empty(B, M, G, dtype=torch.bool)  # every entry is written
    fn = getattr(lib, f"pip_{_SUFFIX[dt]}")
    args = (_ptr(pts), _ptr(mask), _ptr(poly), _ptr(ok), _ptr(bnd), B, M, G, Q, piece, group)
    failed = []

    def run(lo: int, hi: int) -> None:
        if fn(*args, lo, hi, out.data_ptr()):
            failed.append((lo, hi))

    _cbuild.parallel(run, B, min_rows=16)
    return None if failed else out


def points_polygon_boundary_distance(points: torch.Tensor, polygons: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor | None:
    """The ``(..., M, G)`` result of :func:`nutruck.geometry.points_polygon_boundary_distance`, or ``None`` where the
    caller must run the torch code (see the module doc)."""
    lib = library()
    dt = _dtype_of(points, polygons)
    if lib is None or dt is None or point_valid.device.type != "cpu":
        return None
    if torch.is_grad_enabled() and (points.requires_grad or polygons.requires_grad):
        return None
    fused = _cbuild.norm2_mode(dt)
    if fused is None:
        return None
    lead = torch.broadcast_shapes(points.shape[:-2], polygons.shape[:-3], point_valid.shape[:-2])
    M, (G, Q) = points.shape[-2], polygons.shape[-3:-1]
    if Q == 0:  # left to the torch code (and its errors)
        return None
    N = math.prod(lead)
    pts = points.expand(*lead, M, 2).reshape(N, M, 2).contiguous()
    poly = polygons.expand(*lead, G, Q, 2).reshape(N, G, Q, 2).contiguous()
    ok = point_valid.to(torch.bool).expand(*lead, G, Q).reshape(N, G, Q).contiguous()
    out = torch.empty(N, M, G, dtype=dt)
    if N * M * G == 0:
        return out.view(*lead, M, G)
    fn = getattr(lib, f"dist_{_SUFFIX[dt]}")

    def run(lo: int, hi: int) -> None:
        fn(pts.data_ptr(), poly.data_ptr(), ok.data_ptr(), N, M, G, Q, fused, lo, hi, out.data_ptr())

    _cbuild.parallel(run, N, min_rows=16)
    return out.view(*lead, M, G)
