/* nutruck/features/raster_kernel.c: the static sampling of nutruck.features.raster (see nutruck/kernels.h).
   Included by kernels.h once, without REAL (float32 data only). */

/* BEVRenderer._sample_static for output rasters [b0, b1): out (B, planes, S, S) uint8; the world raster coordinates
   of pixel (r, c) of raster b are u = u_row[b, r] + u_col[b, c], v = v_row[b, r] + v_col[b, c] ((B, S) float32),
   clamped to [0, u_max[b]] and [0, v_max[b]] and truncated; the world word words[offset[b] + v * width[b] + u]
   gives the planes flag_planes[k] (255 where bit k is set, k = 0..2) and speed_plane (bits 8-15).  Each world raster
   holds fewer than 2^31 pixels; S at most 1024.  Returns 0, or 1 (nothing written) where S is larger. */
int64_t rk_sample(int64_t b0, int64_t b1, int64_t S, int64_t planes, const float* u_row, const float* u_col, const float* v_row,
                  const float* v_col, const float* u_max, const float* v_max, const int64_t* width, const int64_t* offset,
                  const int16_t* words, const int64_t* flag_planes, int64_t speed_plane, uint8_t* out);

/* _fill_boxes for boxes [n0, n1): box n covers, in plane plane[n] of out ((planes_total, S, S) uint8, planes_total
   = B * 9), the pixels whose centre lies inside it and the pixel under its centre, keeping the larger value:
   centre row_c, col_c (continuous pixel coordinates), forward axis (-sin, -cos) and left axis (-cos, sin) in
   (column, row) pixel space, half length hl and half width hw in pixels ((N,) float32, cos and sin as torch
   computes them). */
void rk_boxes(int64_t n0, int64_t n1, int64_t S, const int64_t* plane, const float* row_c, const float* col_c, const float* cos,
              const float* sin, const float* hl, const float* hw, const uint8_t* value, uint8_t* out);
