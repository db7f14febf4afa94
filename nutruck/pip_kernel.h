/* nutruck/pip_kernel.c: the point/polygon tests of nutruck.geometry, for one REAL (see nutruck/kernels.h). */

/* points_in_polygons_sparse: points (B, M, 2), mask (B, M) or NULL, polygons (B, G, Q, 2) with valid (B, G, Q),
   bounds (B, G, 4) or NULL, runs of `piece` points, edge groups of `group` edges -> out (B, M, G) */
typedef struct {
  const REAL *points;
  const uint8_t *mask;
  const REAL *polygons;
  const uint8_t *valid;
  const REAL *bounds;
  int64_t B, M, G, Q, piece, group;
  uint8_t *out;
} KN(pip_args);

/* rows [b0, b1); returns 1 when out of memory (nothing written), else 0 */
int KN(pip)(const KN(pip_args) *a, int64_t b0, int64_t b1);

/* points_polygon_boundary_distance: points (N, M, 2), rings (N, G, Q, 2) with valid (N, G, Q) -> out (N, M, G);
   fused: how torch computes the 2-vector norm (nutruck._kernels.norm2_mode) */
typedef struct {
  const REAL *points, *polygons;
  const uint8_t *valid;
  int64_t N, M, G, Q;
  int fused;
  REAL *out;
} KN(pip_dist_args);

/* rows [n0, n1) */
void KN(pip_dist)(const KN(pip_dist_args) *a, int64_t n0, int64_t n1);
