"""C kernels for the ego/track box tests of the collision and time-to-collision metrics on CPU.

They walk the dense ``(B, A, K)`` agent tensors directly (strided views of the history, no nonzero and no
gathers) and are faithful transcriptions of the torch code they replace, bit for bit:
:func:`nutruck.metrics.collisions.overlaps` (circle pre-check, then the separating-axis test of
:func:`nutruck.geometry.boxes_overlap` on :func:`nutruck.geometry.box_corners`) and the candidate rules,
elongated-box pre-check and :func:`nutruck.metrics.ttc.first_overlap_step` of
:func:`nutruck.metrics.ttc.time_to_collision`.

Only exact IEEE operations run in C (``+ - * /``, ``sqrt``, ``fma``, ``hypot``), in torch's order:
``torch.linalg.norm`` of a 2-vector ``(x, y)`` is ``sqrt(fma(y, y, x * x))``, a 2-long ``einsum`` / ``sum``
is ``a0 * b0 + a1 * b1``; float32 ``torch.hypot`` is libm's ``hypot``, float64 ``torch.hypot`` differs from
it by an ulp for about 0.5 % of inputs (its vectorised variant).  The kernels' ``hypot`` only enters the
circumscribed-circle pre-checks (collisions, TTC's elongated boxes), where an ulp changes the outcome only
when two boxes' circumscribed circles touch within an ulp, i.e. corners meeting exactly on the centre line.  The transcendental parts stay in
torch, whose vectorised ``cos`` / ``sin`` / ``arccos`` need not match libm's: each kernel runs in two
passes, the first lists the entries that need the cosine and sine of the track heading (and their
headings), torch computes those on the short list, the second pass uses them.  The angle rules compare
``arccos(dot)`` with a threshold; since ``arccos`` is monotone, that is a comparison of ``dot`` with the
boundary value found once per dtype and angle with torch's own ``arccos`` (:func:`dot_threshold`).
Far tracks are dropped early by conservative bounds (``hypot(l, w) <= |l| + |w|``, a track box moves
at most ``|v| * step`` per step) with margins far above rounding, so they only drop what the exact tests
reject.  Everything is built by :mod:`nutruck._cbuild`; :func:`library` is ``None`` where it cannot be, and the
callers then run their torch code.
"""

from __future__ import annotations

import ctypes

import torch

from .. import _cbuild

_TEMPLATE = r"""
/* agent tensors (B, A, K, ...) are strided: element strides st[0..2] (xy), st[3..5] (heading),
   st[6..8] (velocity), st[9..11] (size); their last dimension is contiguous */
#define AT(t, o, b, a, k) ((t) + (b) * st[o] + (a) * st[o + 1] + (k) * st[o + 2])

static inline REAL norm2_REAL(REAL x, REAL y) { return sqrt@(fma@(y, y, x * x)); }

/* nutruck.geometry.box_corners: FL, RL, RR, FR */
static inline void corners_REAL(REAL cx, REAL cy, REAL c, REAL s, REAL l, REAL w, REAL* o) {
  const REAL hl = (REAL)0.5 * l, hw = (REAL)0.5 * w;
  const REAL lx[4] = {hl, -hl, -hl, hl}, ly[4] = {hw, hw, -hw, -hw};
  for (int j = 0; j < 4; j++) {
    o[2 * j] = (c * lx[j] - s * ly[j]) + cx;
    o[2 * j + 1] = (s * lx[j] + c * ly[j]) + cy;
  }
}

/* the two edge directions (corner 1 - corner 0, corner 3 - corner 0), normalised */
static inline void axes_REAL(const REAL* c, REAL* ax) {
  for (int m = 0; m < 2; m++) {
    const int j = m ? 3 : 1;
    REAL ex = c[2 * j] - c[0], ey = c[2 * j + 1] - c[1];
    REAL n = norm2_REAL(ex, ey);
    n = n < (REAL)1e-12 ? (REAL)1e-12 : n;
    ax[2 * m] = ex / n;
    ax[2 * m + 1] = ey / n;
  }
}

static inline void project_REAL(const REAL* ax, const REAL* c, REAL* lo, REAL* hi) {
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
static inline int overlap_REAL(const REAL* a, const REAL* b) {
  REAL ax[8];
  axes_REAL(a, ax);
  axes_REAL(b, ax + 4);
  for (int m = 0; m < 4; m++) {
    REAL alo, ahi, blo, bhi;
    project_REAL(ax + 2 * m, a, &alo, &ahi);
    project_REAL(ax + 2 * m, b, &blo, &bhi);
    if (ahi < blo || bhi < alo) return 0;
  }
  return 1;
}

/* overlaps, pass 1: valid (b, a, k) of rows [b0, b1) whose circles meet; writes up to cap flat indices
   and track headings, returns how many there are */
long NAME_near(long b0, long b1, long A, long K, const unsigned char* valid, const REAL* xy, const REAL* hd,
               const REAL* size, const long* st, const REAL* center, const REAL* ego_r, long cap, long* idx, REAL* head) {
  long n = 0;
  for (long b = b0; b < b1; b++)
    for (long a = 0; a < A; a++) {
      const unsigned char* v = valid + (b * A + a) * K;
      for (long k = 0; k < K; k++) {
        if (!v[k]) continue;
        const REAL* p = AT(xy, 0, b, a, k);
        const REAL* s = AT(size, 9, b, a, k);
        const REAL* c = center + (b * K + k) * 2;
        const REAL dx = p[0] - c[0], dy = p[1] - c[1];
        /* hypot(l, w) <= |l| + |w|: far tracks are out without the exact (costlier) radii */
        const REAL r = ego_r[b] + (REAL)0.5 * (fabs@(s[0]) + fabs@(s[1]));
        if (dx * dx + dy * dy > r * r * (REAL)1.0001) continue;
        REAL ag_r = (REAL)0.5 * hypot@(s[0], s[1]);
        if (norm2_REAL(dx, dy) < ego_r[b] + ag_r) {
          if (n < cap) { idx[n] = (b * A + a) * K + k; head[n] = *AT(hd, 3, b, a, k); }
          n++;
        }
      }
    }
  return n;
}

/* overlaps, pass 2: the exact test on the listed entries (ascending), given the cosines and sines of
   their headings; sets hit[f] and, per (b, a), the first overlapping k at a valid sample (first must hold -1) */
void NAME_boxes(long n, const long* idx, const REAL* cs, const REAL* sn, long A, long K, const REAL* xy,
                const REAL* size, const long* st, const REAL* ego_corners, const unsigned char* sample_valid,
                unsigned char* hit, long* first) {
  for (long i = 0; i < n; i++) {
    long f = idx[i], k = f % K, ba = f / K, a = ba % A, b = ba / A;
    const REAL* p = AT(xy, 0, b, a, k);
    const REAL* s = AT(size, 9, b, a, k);
    REAL tc[8];
    corners_REAL(p[0], p[1], cs[i], sn[i], s[0], s[1], tc);
    if (overlap_REAL(ego_corners + (b * K + k) * 8, tc)) {
      if (hit) hit[f] = 1;
      if (first && first[ba] < 0 && sample_valid[b * K + k]) first[ba] = k;
    }
  }
}

/* the ego's displacement per step and its box elongated over the horizon (centre, length), as pass 2 */
static inline void ego_step_REAL(long bk, long b, const REAL* center, const REAL* ecos, const REAL* esin, const REAL* speed,
                                 const REAL* length, REAL step, REAL half, REAL full, REAL* o) {
  const REAL v = speed[bk], edx = (ecos[bk] * v) * step, edy = (esin[bk] * v) * step;
  o[0] = edx; o[1] = edy;
  o[2] = center[2 * bk] + half * edx; o[3] = center[2 * bk + 1] + half * edy;
  o[4] = length[b] + norm2_REAL(edx * full, edy * full);
}

/* time to collision, pass 1: the tracks of rows [b0, b1) that are projected: valid, not collided with
   up to k, at a usable sample, ahead (dot >= d_ahead) or not behind (dot > d_behind) where lateral_ok;
   tracks that surely fail pass 2's elongated-box circle test are left out */
long NAME_ttc_tracks(long b0, long b1, long A, long K, const unsigned char* valid, const REAL* xy, const REAL* hd,
                     const REAL* vel, const REAL* size, const long* st, const long* first, const unsigned char* sample_ok,
                     const unsigned char* lateral_ok, const unsigned char* moving, const REAL* rear, const REAL* center,
                     const REAL* ecos, const REAL* esin, const REAL* speed, const REAL* length, const REAL* width,
                     REAL step, REAL half, REAL full, REAL d_ahead, REAL d_behind, long cap, long* idx, REAL* head) {
  long n = 0;
  REAL* ego = (REAL*)malloc(sizeof(REAL) * 3 * (size_t)((b1 - b0) * K + 1));
  for (long b = b0; b < b1; b++)
    for (long k = 0; k < K; k++) {
      REAL o[5];
      ego_step_REAL(b * K + k, b, center, ecos, esin, speed, length, step, half, full, o);
      REAL* e = ego + 3 * ((b - b0) * K + k);
      e[0] = o[2]; e[1] = o[3]; e[2] = (REAL)0.5 * hypot@(o[4], width[b]);
    }
  const REAL reach = fabs@(half) + (REAL)0.5 * fabs@(full);
  for (long b = b0; b < b1; b++)
    for (long a = 0; a < A; a++) {
      const unsigned char* v = valid + (b * A + a) * K;
      const long fs = first[b * A + a];
      const REAL mv = (REAL)moving[b * A + a];
      for (long k = 0; k < K; k++) {
        const long bk = b * K + k;
        if (!v[k] || !sample_ok[bk] || (fs >= 0 && fs <= k)) continue;
        const REAL* p = AT(xy, 0, b, a, k);
        /* pass 2 needs |e_mid - t_mid| <= (hypot(e_len, e_w) + hypot(t_len, t_w)) / 2, where t_mid is at most
           half * |t_d| from the track centre and t_len at most t_l + full * |t_d|, |t_d| = |v| * step.
           The margins cover rounding many times over. */
        const REAL* e = ego + 3 * ((b - b0) * K + k);
        const REAL* pv = AT(vel, 6, b, a, k);
        const REAL* sz = AT(size, 9, b, a, k);
        const REAL gx = e[0] - p[0], gy = e[1] - p[1];
        REAL bound = e[2] + (REAL)0.5 * (fabs@(sz[0]) + fabs@(sz[1])) + reach * (norm2_REAL(pv[0], pv[1]) * mv * fabs@(step));
        bound += (REAL)1e-4 * (bound + fabs@(e[0]) + fabs@(e[1]) + fabs@(p[0]) + fabs@(p[1]));
        if (gx * gx + gy * gy > bound * bound) continue;
        REAL vx = p[0] - rear[2 * bk], vy = p[1] - rear[2 * bk + 1];
        REAL nv = norm2_REAL(vx, vy);
        nv = nv < (REAL)1e-12 ? (REAL)1e-12 : nv;
        REAL dot = (ecos[bk] * vx + esin[bk] * vy) / nv;
        if (dot >= d_ahead || (lateral_ok[bk] && !(dot <= d_behind))) {
          if (n < cap) { idx[n] = (b * A + a) * K + k; head[n] = *AT(hd, 3, b, a, k); }
          n++;
        }
      }
    }
  free(ego);
  return n;
}

/* time to collision, pass 2: per listed track the elongated-box pre-check, then the first of `steps`
   projected steps at which the boxes overlap; ttc[b, k] (inf on entry) becomes the minimum of times[step] */
void NAME_ttc_steps(long n, const long* idx, const REAL* cs, const REAL* sn, long A, long K, const REAL* xy,
                    const REAL* vel, const REAL* size, const long* st, const unsigned char* moving, const REAL* center,
                    const REAL* ecos, const REAL* esin, const REAL* speed, const REAL* length, const REAL* width,
                    REAL step, REAL half, REAL full, long steps, const REAL* times, REAL* ttc) {
  for (long i = 0; i < n; i++) {
    long f = idx[i], k = f % K, ba = f / K, a = ba % A, b = ba / A, bk = b * K + k;
    const REAL ec = ecos[bk], es = esin[bk], tcs = cs[i], tsn = sn[i];
    REAL eg[5];
    ego_step_REAL(bk, b, center, ecos, esin, speed, length, step, half, full, eg);
    const REAL edx = eg[0], edy = eg[1];
    const REAL* pv = AT(vel, 6, b, a, k);
    const REAL tv = norm2_REAL(pv[0], pv[1]) * (REAL)moving[ba];
    const REAL tdx = (tcs * tv) * step, tdy = (tsn * tv) * step;
    const REAL* p = AT(xy, 0, b, a, k);
    const REAL* sz = AT(size, 9, b, a, k);
    const REAL ecx = center[2 * bk], ecy = center[2 * bk + 1], tcx = p[0], tcy = p[1];
    const REAL el = length[b], ew = width[b], tl = sz[0], tw = sz[1];
    /* elongated boxes over the horizon: circles, then the exact test */
    const REAL emx = eg[2], emy = eg[3], tmx = tcx + half * tdx, tmy = tcy + half * tdy;
    const REAL elen = eg[4], tlen = tl + norm2_REAL(tdx * full, tdy * full);
    if (!(norm2_REAL(emx - tmx, emy - tmy) <= (REAL)0.5 * (hypot@(elen, ew) + hypot@(tlen, tw)))) continue;
    REAL eb[8], tb[8];
    corners_REAL(emx, emy, ec, es, elen, ew, eb);
    corners_REAL(tmx, tmy, tcs, tsn, tlen, tw, tb);
    if (!overlap_REAL(eb, tb)) continue;
    /* the track box moves by (i + 1) * (t_d - e_d) against the ego box: projections move linearly */
    corners_REAL(ecx, ecy, ec, es, el, ew, eb);
    corners_REAL(tcx, tcy, tcs, tsn, tl, tw, tb);
    REAL ax[8], elo[4], ehi[4], tlo[4], thi[4], ds[4];
    axes_REAL(eb, ax);
    axes_REAL(tb, ax + 4);
    const REAL shx = tdx - edx, shy = tdy - edy;
    for (int m = 0; m < 4; m++) {
      project_REAL(ax + 2 * m, eb, elo + m, ehi + m);
      project_REAL(ax + 2 * m, tb, tlo + m, thi + m);
      ds[m] = ax[2 * m] * shx + ax[2 * m + 1] * shy;
    }
    long hit = steps;
    for (long j = 0; j < steps && hit == steps; j++) {
      const REAL nj = (REAL)(j + 1);
      int sep = 0;
      for (int m = 0; m < 4 && !sep; m++) {
        REAL d = nj * ds[m];
        sep = (ehi[m] < tlo[m] + d) || (thi[m] + d < elo[m]);
      }
      if (!sep) hit = j;
    }
    if (times[hit] < ttc[bk]) ttc[bk] = times[hit];
  }
}
"""

_SOURCE = "#include <math.h>\n#include <stdlib.h>\n" + "".join(
    _TEMPLATE.replace("NAME", name).replace("REAL", real).replace("@", suffix)
    for name, real, suffix in (("bk_f32", "float", "f"), ("bk_f64", "double", ""))
)

_FLAGS = _cbuild.EXACT_FLAGS  # keeps GCC's SLP vectoriser off: it fuses the corner rotations otherwise
_THRESHOLDS: dict[tuple[torch.dtype, float, str], float | None] = {}
_MIN_ROWS_PER_THREAD = 16
_MAX_LISTED = 1 << 24


def _declare(lib: ctypes.CDLL) -> None:
    p, L = ctypes.c_void_p, ctypes.c_long
    for name, real in (("bk_f32", ctypes.c_float), ("bk_f64", ctypes.c_double)):
        fn = getattr(lib, name + "_near")
        fn.argtypes, fn.restype = [L, L, L, L, p, p, p, p, p, p, p, L, p, p], L
        fn = getattr(lib, name + "_boxes")
        fn.argtypes, fn.restype = [L, p, p, p, L, L, p, p, p, p, p, p, p], None
        fn = getattr(lib, name + "_ttc_tracks")
        fn.argtypes, fn.restype = [L, L, L, L, p, p, p, p, p, p, p, p, p, p, p, p, p, p, p, p, p, real, real, real, real, real, L, p, p], L
        fn = getattr(lib, name + "_ttc_steps")
        fn.argtypes, fn.restype = [L, p, p, p, L, L, p, p, p, p, p, p, p, p, p, p, p, real, real, real, L, p, p], None


def library() -> ctypes.CDLL | None:
    """The compiled kernels (built on first call), or ``None`` where they cannot be built or
    ``NUTRUCK_NO_FASTPATH=1``."""
    return _cbuild.load("box_kernels", _SOURCE, _FLAGS, declare=_declare)


def _fn(dtype: torch.dtype, name: str):
    return getattr(library(), ("bk_f32_" if dtype == torch.float32 else "bk_f64_") + name)


def supports(*tensors: torch.Tensor) -> bool:
    """The kernels run on CPU tensors without autograd whose floating ones share one dtype, float32 or float64."""
    if library() is None or not _cbuild.takes(*tensors):
        return False
    # the kernels compute torch.linalg.norm as sqrt(fma(y, y, x * x)): only where torch does the same
    return _cbuild.norm2_mode(next(t.dtype for t in tensors if t.is_floating_point())) == 1


def _agent(t: torch.Tensor) -> torch.Tensor:
    """An agent tensor as the kernels read it: any strides on ``(B, A, K)``, the rest contiguous."""
    if t.dim() > 3 and not t[0, 0, 0].is_contiguous():
        return t.contiguous()
    return t


def dot_threshold(dtype: torch.dtype, angle: float, side: str) -> float | None:
    """The boundary ``d`` of ``arccos(clamp(dot, -1, 1))`` against ``angle`` (rad) as torch computes it in
    ``dtype``: ``side="lt"``: ``arccos(dot) < angle`` iff ``dot >= d``; ``side="gt"``: ``arccos(dot) >
    angle`` iff ``dot <= d``.  Found by bisection over the floats of ``dtype`` and checked on the 2 * 4096
    floats around it (farther off, ``arccos``'s 1-ulp accuracy settles the side); ``None`` where torch's
    ``arccos`` is not monotone there (the callers then run their torch code)."""
    key = (dtype, float(angle), side)
    if key in _THRESHOLDS:
        return _THRESHOLDS[key]

    def rule(d: torch.Tensor) -> torch.Tensor:
        ang = torch.arccos(d.clamp(-1.0, 1.0))
        return ang < angle if side == "lt" else ~(ang > angle)  # "gt": True on the not-behind side

    one = lambda x: torch.tensor([x], dtype=dtype)  # noqa: E731
    lo, hi = one(-1.0), one(1.0)  # rule(lo) False, rule(hi) True
    result = None
    if not bool(rule(lo)) and bool(rule(hi)):
        while True:
            mid = (lo + hi) * 0.5
            if bool(mid == lo) or bool(mid == hi):
                break
            if bool(rule(mid)):
                hi = mid
            else:
                lo = mid
        # lo and hi are adjacent floats: lo the last False, hi the first True
        ints = torch.int32 if dtype == torch.float32 else torch.int64
        window = (hi.view(ints) + torch.arange(-4096, 4096, dtype=ints)).view(dtype) if bool(hi > 0) else None
        if window is None:  # negative floats order reversed as integers: step through the magnitude
            window = -((-hi).view(ints) + torch.arange(-4096, 4096, dtype=ints).flip(0)).view(dtype)
        if bool((rule(window) == (window >= hi)).all()):
            result = float(hi) if side == "lt" else float(lo)
    _THRESHOLDS[key] = result
    return result


def _strides(*tensors: torch.Tensor) -> torch.Tensor:
    return torch.tensor([s for t in tensors for s in t.stride()[:3]], dtype=torch.long)


def _chunks(B: int, work) -> list:
    """``work(lo, hi)`` over row chunks of ``[0, B)``, in parallel threads (:func:`nutruck._cbuild.parallel`)."""
    out: dict[int, object] = {}

    def run(lo: int, hi: int) -> None:
        out[lo] = work(lo, hi)

    _cbuild.parallel(run, B, _MIN_ROWS_PER_THREAD)
    return [out[k] for k in sorted(out)]


def _listed(list_fn, b0: int, b1: int, cap: int, dtype: torch.dtype, *args) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a listing pass over rows ``[b0, b1)``: ``(flat indices, headings)``.  ``cap`` is the most entries
    there can be (the buffers are only touched as far as they are filled), bounded by ``_MAX_LISTED``; the
    pass runs again with the count it returned where that is short."""
    cap = max(1, min(cap, _MAX_LISTED))
    while True:
        idx = torch.empty(cap, dtype=torch.long)
        head = torch.empty(cap, dtype=dtype)
        n = list_fn(b0, b1, *args, cap, idx.data_ptr(), head.data_ptr())
        if n <= cap:
            return idx[:n], head[:n]
        cap = n


def overlaps(frame, want_hit: bool):
    """:func:`nutruck.metrics.collisions.overlaps` for frames whose tensors pass :func:`supports`:
    ``(hit (B, A, K) bool or None, first (B, A) long)``, ``first`` the first valid sample of each track's
    overlap (-1 without)."""
    B, A, K = frame.agent_valid.shape
    agent_xy, agent_heading, agent_size = _agent(frame.agent_xy), frame.agent_heading, _agent(frame.agent_size)
    dtype = agent_xy.dtype
    valid, sample_valid = frame.agent_valid.contiguous(), frame.valid.contiguous()
    ctr, crn = frame.center.contiguous(), frame.corners.contiguous()
    ego_r = (0.5 * torch.hypot(frame.length, frame.width)).contiguous()
    st = _strides(agent_xy, agent_heading, agent_xy, agent_size)
    hit = torch.zeros(B, A, K, dtype=torch.bool) if want_hit else None
    first = torch.full((B, A), -1, dtype=torch.long)
    near, boxes = _fn(dtype, "near"), _fn(dtype, "boxes")

    def work(lo: int, hi: int) -> None:
        idx, head = _listed(near, lo, hi, (hi - lo) * A * K, dtype, A, K, valid.data_ptr(), agent_xy.data_ptr(),
                            agent_heading.data_ptr(), agent_size.data_ptr(), st.data_ptr(), ctr.data_ptr(), ego_r.data_ptr())
        if idx.numel():
            cs, sn = head.cos(), head.sin()
            boxes(idx.numel(), idx.data_ptr(), cs.data_ptr(), sn.data_ptr(), A, K, agent_xy.data_ptr(), agent_size.data_ptr(),
                  st.data_ptr(), crn.data_ptr(), sample_valid.data_ptr(), hit.data_ptr() if hit is not None else None, first.data_ptr())

    _chunks(B, work)
    return hit, first


def time_to_collision(frame, first: torch.Tensor, sample_ok: torch.Tensor, lateral_ok: torch.Tensor, moving: torch.Tensor,
                      d_ahead: float, d_behind: float, step: float, half: float, full: float, times: torch.Tensor) -> torch.Tensor:
    """The ``(B, K)`` time to collision of :func:`nutruck.metrics.ttc.time_to_collision` before the at-fault
    samples are set to 0 (inf where none), for frames whose tensors pass :func:`supports`; ``first``
    ``(B, A)`` the collision samples, ``sample_ok`` / ``lateral_ok`` ``(B, K)``, ``moving`` ``(B, A)``,
    ``d_ahead`` / ``d_behind`` from :func:`dot_threshold`, ``times`` ``(steps + 1,)`` ending in inf."""
    B, A, K = frame.agent_valid.shape
    dtype = frame.center.dtype
    valid = frame.agent_valid.contiguous()
    xy, hd, vel, size = _agent(frame.agent_xy), frame.agent_heading, _agent(frame.agent_vel), _agent(frame.agent_size)
    st = _strides(xy, hd, vel, size)
    ecos, esin = frame.heading.cos().contiguous(), frame.heading.sin().contiguous()
    rear, ctr, speed = frame.rear_axle.contiguous(), frame.center.contiguous(), frame.speed.contiguous()
    length, width = frame.length.contiguous(), frame.width.contiguous()
    first, moving = first.contiguous(), moving.to(torch.uint8).contiguous()
    sample_ok, lateral_ok = sample_ok.contiguous(), lateral_ok.contiguous()
    times = times.contiguous()
    ttc = torch.full((B, K), float("inf"), dtype=dtype)
    tracks, steps_fn = _fn(dtype, "ttc_tracks"), _fn(dtype, "ttc_steps")

    def work(lo: int, hi: int) -> None:
        idx, head = _listed(tracks, lo, hi, (hi - lo) * A * K, dtype, A, K, valid.data_ptr(), xy.data_ptr(),
                            hd.data_ptr(), vel.data_ptr(), size.data_ptr(), st.data_ptr(), first.data_ptr(), sample_ok.data_ptr(),
                            lateral_ok.data_ptr(), moving.data_ptr(), rear.data_ptr(), ctr.data_ptr(), ecos.data_ptr(),
                            esin.data_ptr(), speed.data_ptr(), length.data_ptr(), width.data_ptr(), step, half, full,
                            d_ahead, d_behind)
        if idx.numel():
            cs, sn = head.cos(), head.sin()
            steps_fn(idx.numel(), idx.data_ptr(), cs.data_ptr(), sn.data_ptr(), A, K, xy.data_ptr(), vel.data_ptr(),
                     size.data_ptr(), st.data_ptr(), moving.data_ptr(), ctr.data_ptr(), ecos.data_ptr(), esin.data_ptr(),
                     speed.data_ptr(), length.data_ptr(), width.data_ptr(), step, half, full, times.numel() - 1,
                     times.data_ptr(), ttc.data_ptr())

    _chunks(B, work)
    return ttc
