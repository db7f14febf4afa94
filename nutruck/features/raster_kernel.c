/* The static sampling of nutruck.features.raster.BEVRenderer (_sample_static), one pass per output pixel: the
   same float32 sums, clamps and truncations as its torch code, so the two agree pixel for pixel (built with the
   exact flags of setup.py: no contraction of the sums into fused multiply-adds). */
#include "kernels.h"

void rk_sample(int64_t b0, int64_t b1, int64_t S, int64_t planes, const float* u_row, const float* u_col, const float* v_row,
               const float* v_col, const float* u_max, const float* v_max, const int64_t* width, const int64_t* offset,
               const int16_t* words, const int64_t* flag_planes, int64_t speed_plane, uint8_t* out) {
    const int64_t plane = S * S;
    for (int64_t b = b0; b < b1; b++) {
        const float um = u_max[b], vm = v_max[b];
        const int64_t w = width[b], off = offset[b];
        const float* uc = u_col + b * S;
        const float* vc = v_col + b * S;
        uint8_t* o = out + b * planes * plane;
        uint8_t* f0 = o + flag_planes[0] * plane;
        uint8_t* f1 = o + flag_planes[1] * plane;
        uint8_t* f2 = o + flag_planes[2] * plane;
        uint8_t* sp = o + speed_plane * plane;
        for (int64_t r = 0; r < S; r++) {
            const float ur = u_row[b * S + r], vr = v_row[b * S + r];
            const int64_t row = r * S;
            for (int64_t c = 0; c < S; c++) {
                float u = ur + uc[c];
                float v = vr + vc[c];
                u = u < 0.0f ? 0.0f : u;  /* torch: clamp_min(0), then minimum(u, u_max) */
                v = v < 0.0f ? 0.0f : v;
                u = u < um ? u : um;
                v = v < vm ? v : vm;
                const uint16_t word = (uint16_t)words[off + (int64_t)v * w + (int64_t)u];
                f0[row + c] = (word & 1u) ? 255 : 0;
                f1[row + c] = (word & 2u) ? 255 : 0;
                f2[row + c] = (word & 4u) ? 255 : 0;
                sp[row + c] = (uint8_t)(word >> 8);
            }
        }
    }
}
