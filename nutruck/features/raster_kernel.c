/* The static sampling of nutruck.features.raster.BEVRenderer (_sample_static): the same float32 sums, clamps and
   truncations as its torch code, so the two agree pixel for pixel (built with the exact flags of setup.py: no
   contraction of the sums into fused multiply-adds).  Per output pixel row, three loops: the world indices (the
   compiler vectorises it), the gather of the world words, and their unpacking into the four planes (vectorised);
   about 2.7x faster than one loop doing all three per pixel (BENCHMARKS.md, "Raster observation"). */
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
            uint8_t* sp = o + speed_plane * plane + r * S;
            for (int64_t c = 0; c < S; c++) {
                const uint16_t x = got[c];
                f0[c] = (uint8_t)(0u - (x & 1u)); /* bit set: 255 */
                f1[c] = (uint8_t)(0u - ((x >> 1) & 1u));
                f2[c] = (uint8_t)(0u - ((x >> 2) & 1u));
                sp[c] = (uint8_t)(x >> 8);
            }
        }
    }
    return 0;
}
