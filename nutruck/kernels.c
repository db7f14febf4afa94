/* What nutruck._kernels needs besides the kernel families: the build's identity, the probe of torch's 2-vector
 * norm and the finiteness test of the DET fast path's inputs.  Exact IEEE flags (setup.py). */
#ifndef REAL

#include <math.h>
#include <string.h>

#include "kernels.h"

/* set by setup.py */
#ifndef NUTRUCK_SOURCE_HASH
#define NUTRUCK_SOURCE_HASH ""
#endif
#ifndef NUTRUCK_NATIVE_CPU
#define NUTRUCK_NATIVE_CPU ""
#endif

const char *kernels_source_hash(void) { return NUTRUCK_SOURCE_HASH; }
const char *kernels_native_cpu(void) { return NUTRUCK_NATIVE_CPU; }

void copy_runs(int64_t n, const int64_t *dst_at, const int64_t *src_at, uint8_t *dst, const uint8_t *src, int64_t bytes) {
  for (int64_t i = 0; i < n; i++) memcpy(dst + dst_at[i], src + src_at[i], (size_t)bytes);
}

/* the float (_f32) and double (_f64) variants: this file again with REAL defined */
#define REAL float
#define KN(name) name##_f32
#define MATH(fn) fn##f
#define UINT uint32_t
#define EXPMASK 0x7f800000u
#include "kernels.c"
#undef REAL
#undef KN
#undef MATH
#undef UINT
#undef EXPMASK

#define REAL double
#define KN(name) name##_f64
#define MATH(fn) fn
#define UINT uint64_t
#define EXPMASK 0x7ff0000000000000ull
#include "kernels.c"

#else /* REAL */

void KN(norm2)(int64_t n, const REAL *xy, int fused, REAL *out) {
  for (int64_t i = 0; i < n; i++) {
    REAL x = xy[2 * i], y = xy[2 * i + 1];
    out[i] = MATH(sqrt)(fused ? MATH(fma)(y, y, x * x) : x * x + y * y);
  }
}

/* on the exponent bits: all ones is Inf or NaN */
int KN(all_finite)(const REAL *p, int64_t n) {
  for (int64_t i = 0; i < n; i++) {
    UINT v;
    memcpy(&v, p + i, sizeof v);
    if ((v & EXPMASK) == EXPMASK) return 0;
  }
  return 1;
}

#endif /* REAL */
