/* Every C kernel of nuTruck, declared once.
 *
 * Each kernel family's .c file includes this header, so the C compiler checks every definition against the
 * declaration here; the Python binding (the cffi module nutruck._clib, built by setup.py) is generated from this
 * same header after the C preprocessor has run over it (with NUTRUCK_CDEF defined), so every call from Python is
 * checked against these argument lists: a wrong count or type of argument raises TypeError.
 *
 * Kernels on floating-point data are written once for a type REAL and declared (and compiled) twice: for float
 * with names ending in _f32, for double with _f64 (KN(name) is the name of the variant being declared).
 * Sizes and indices are int64_t, bool tensors uint8_t (one byte per element, as torch stores them). */
#ifndef NUTRUCK_KERNELS_H
#define NUTRUCK_KERNELS_H

#ifndef NUTRUCK_CDEF
#include <stdint.h>
#endif

/* nutruck/kernels.c: what the build was made from (a hash of the kernel sources; the CPU flags of the build
   machine where -march=native was used, else "") */
const char *kernels_source_hash(void);
const char *kernels_native_cpu(void);

/* the kernels without floating-point data */

/* nutruck/kernels.c, for nutruck.scenario.batch's row copies: n runs of `bytes` bytes, run i from src + src_at[i] to
   dst + dst_at[i] (byte offsets; the runs do not overlap) */
void copy_runs(int64_t n, const int64_t *dst_at, const int64_t *src_at, uint8_t *dst, const uint8_t *src, int64_t bytes);
#include "metrics/lane_kernels.h"

/* the raster observation's static sampling, float32 only */
#include "features/raster_kernel.h"

/* the model-based controllers' kernels, float64 only */
#include "vehicle/linearize_kernel.h"
#include "control/ilqr_kernel.h"

#define REAL float
#define KN(name) name##_f32
#include "kernels_real.h"
#undef REAL
#undef KN

#define REAL double
#define KN(name) name##_f64
#include "kernels_real.h"
#undef REAL
#undef KN

#endif
