/* The static sampling (BEVRenderer._sample_static) and the box filling (_fill_boxes) of nutruck.features.raster:
   the same float32 sums, clamps and truncations as their torch code, so the two agree pixel for pixel (built with
   the exact flags of setup.py: no contraction into fused multiply-adds; the boxes take torch's cos and sin).  The
   sampling runs three loops per output pixel row: the world indices (the compiler vectorises it), the gather of
   the world words, and their unpacking into the five planes (vectorised); about 2.7x faster than one loop doing
   all three per pixel (BENCHMARKS.md, "Raster observation"). */
#include <math.h>

#include "kernels.h"

#define RK_MAX_S 1024

int64_t rk_sample(int64_t b0, int64_t b1, int64_t S, int64_t planes, const float* u_row, const float* u_col, const float* v_row,
                  const float* v_col, const float* u_max, const float* v_max, const int64_t* width, const int64_t* offset,
                  const int16_t* words, const int64_t* flag_planes, int64_t speed_plane, uint8_t* out) {
    if (S > RK_MAX_S) return 1;
    int32_t idx[RK_MAX_S];
    uint16_t got[RK_MAX_S];
    const int64_t plane = S * S;
    for (int64_t b = b0; b < b1; b++) {
        const float um = u_max[b], vm = v_max[b];
        const int32_t w = (int32_t)width[b];  /* a world raster holds fewer than 2^31 pixels (the caller checks) */
        const float* uc = u_col + b * S;
        const float* vc = v_col + b * S;
        const int16_t* world = words + offset[b];
        uint8_t* o = out + b * planes * plane;
        for (int64_t r = 0; r < S; r++) {
            const float ur = u_row[b * S + r], vr = v_row[b * S + r];
            for (int64_t c = 0; c < S; c++) {
                float u = ur + uc[c];
                float v = vr + vc[c];
                u = u < 0.0f ? 0.0f : u; /* torch: clamp_min(0), then minimum(u, u_max) */
                v = v < 0.0f ? 0.0f : v;
                u = u < um ? u : um;
                v = v < vm ? v : vm;
                idx[c] = (int32_t)v * w + (int32_t)u; /* truncation = floor (non-negative) */
            }
            for (int64_t c = 0; c < S; c++) got[c] = (uint16_t)world[idx[c]];
            uint8_t* f0 = o + flag_planes[0] * plane + r * S;
            uint8_t* f1 = o + flag_planes[1] * plane + r * S;
            uint8_t* f2 = o + flag_planes[2] * plane + r * S;
            uint8_t* f3 = o + flag_planes[3] * plane + r * S;
            uint8_t* sp = o + speed_plane * plane + r * S;
            for (int64_t c = 0; c < S; c++) {
                const uint16_t x = got[c];
                f0[c] = (uint8_t)(0u - (x & 1u)); /* bit set: 255 */
                f1[c] = (uint8_t)(0u - ((x >> 1) & 1u));
                f2[c] = (uint8_t)(0u - ((x >> 2) & 1u));
                f3[c] = (uint8_t)(0u - ((x >> 3) & 1u));
                sp[c] = (uint8_t)(x >> 8);
            }
        }
    }
    return 0;
}

/* the dx with |a dx + bb dy| <= half (a ~ 0: all or nothing, through a tiny divisor), as the torch code's span() */
static void rk_span(float a, float bb, float half, float dy, float* lo, float* hi) {
    if ((a < 0.0f ? -a : a) < 1e-6f) a = 1e-6f;
    const float x0 = (-half - bb * dy) / a, x1 = (half - bb * dy) / a;
    *lo = x0 < x1 ? x0 : x1;
    *hi = x0 < x1 ? x1 : x0;
}

static int64_t rk_clamp(int64_t x, int64_t lo, int64_t hi) { return x < lo ? lo : (x > hi ? hi : x); }

void rk_boxes(int64_t n0, int64_t n1, int64_t S, const int64_t* plane, const float* row_c, const float* col_c, const float* cos,
              const float* sin, const float* hl, const float* hw, const uint8_t* value, uint8_t* out) {
    const float lim = 4.0f * (float)S;
    for (int64_t n = n0; n < n1; n++) {
        uint8_t* o = out + plane[n] * S * S;
        const uint8_t val = value[n];
        const float rc = row_c[n], cc = col_c[n], c = cos[n], s = sin[n], l = hl[n], w = hw[n];
        const float extent = l * (c < 0.0f ? -c : c) + w * (s < 0.0f ? -s : s);
        const int64_t r0 = rk_clamp((int64_t)ceilf(rc - extent - 0.5f), 0, S);
        const int64_t r1 = rk_clamp((int64_t)floorf(rc + extent - 0.5f), -1, S - 1);
        for (int64_t r = r0; r <= r1; r++) {
            const float dy = (float)r + 0.5f - rc;
            float lo1, hi1, lo2, hi2;
            rk_span(-s, -c, l, dy, &lo1, &hi1);
            rk_span(-c, s, w, dy, &lo2, &hi2);
            float lo = lo1 > lo2 ? lo1 : lo2, hi = hi1 < hi2 ? hi1 : hi2;
            lo = lo < -lim ? -lim : (lo > lim ? lim : lo);
            hi = hi < -lim ? -lim : (hi > lim ? lim : hi);
            const int64_t c0 = rk_clamp((int64_t)ceilf(cc + lo - 0.5f), 0, S);
            const int64_t c1 = rk_clamp((int64_t)floorf(cc + hi - 0.5f), -1, S - 1);
            uint8_t* row = o + r * S;
            for (int64_t k = c0; k <= c1; k++) row[k] = row[k] > val ? row[k] : val;
        }
        const float fr = floorf(rc), fc = floorf(cc);
        if (fr >= 0.0f && fr < (float)S && fc >= 0.0f && fc < (float)S) {
            uint8_t* p = o + (int64_t)fr * S + (int64_t)fc;
            *p = *p > val ? *p : val;
        }
    }
}
