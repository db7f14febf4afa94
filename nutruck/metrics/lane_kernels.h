/* nutruck/metrics/lane_kernels.c: the sequential lane-graph rules of the metrics (see nutruck/kernels.h).
   Included by kernels.h once without REAL (the set rules) and once per REAL (the rules on floating-point data).
   Every kernel works on rows [b0, b1) (or [i0, i1)) of its batch. */
#ifndef REAL

/* lanes.take_lanes / put_lanes / lanes_touched on bool sets along the last dim; x of take_lanes and
   lanes_touched is a strided (B, N1, N2, L) view (st: its strides, the last one 1), e.g. a slice of a
   frame's membership tensor */
void lk_take_lanes(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, int64_t Lt, const uint8_t* x, const int64_t* st, const int64_t* idx, uint8_t* out);

void lk_put_lanes(int64_t b0, int64_t b1, int64_t N, int64_t Lt, int64_t L, const uint8_t* x, const int64_t* idx, const uint8_t* kept, uint8_t* out);

void lk_any_rows(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, const uint8_t* x, const int64_t* st, uint8_t* out);

void lk_nonempty(int64_t b0, int64_t b1, int64_t N1, int64_t N2, int64_t L, const uint8_t* x, const int64_t* st, uint8_t* out);

/* get_route's forward pass for rows [b0, b1), resumable: a row whose connector-proximity rule needs the
   distances of sample k stops there (request = 1, next_k = k); called again with pending = 1 and near_lt
   (dist < proximity per lane) it applies them and goes on. */
void lk_get_route(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, const uint8_t* inside, const uint8_t* valid, const uint8_t* in_isec, const uint8_t* conn, const int64_t* succ, const uint8_t* near_lt, uint8_t* pending, int64_t* next_k, uint8_t* request, uint8_t* route);

/* remove_extra_lane_connectors: out holds a copy of route on entry */
void lk_remove_extra(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t P, const uint8_t* route, const uint8_t* valid, const uint8_t* conn, const int64_t* pred, uint8_t* out);

/* extract_corners_route: inside / out (B, K, C, L) */
void lk_corners_route(int64_t b0, int64_t b1, int64_t K, int64_t C, int64_t L, int64_t S, const uint8_t* inside, const uint8_t* valid, const uint8_t* conn, const int64_t* succ, uint8_t* out);

/* extract_common_or_connecting_route_objs per sample: sets (B, K, 4, L) FL RL RR FR -> out (B, K) */
void lk_in_common(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, int64_t P, const uint8_t* sets, const int64_t* succ, const int64_t* pred, uint8_t* out);

/* get_route_simplified + the roadblock linked list: route (B, K, L) -> entries (roadblock, lane), count */
void lk_expert_route(int64_t b0, int64_t b1, int64_t K, int64_t L, const uint8_t* route, const int64_t* rb_of, int64_t* out_rb, int64_t* out_lane, int64_t* count);

/* the roadblock walk of route_progress: inside (B, K, L), member (B, R, L) -> per sample the entry left
   and entered and whether the walk moved, the last sample that updated the state and the final entry */
void lk_route_walk(int64_t b0, int64_t b1, int64_t K, int64_t R, int64_t L, const uint8_t* inside, const uint8_t* member, const uint8_t* valid, const uint8_t* has_route, int64_t* from_e, int64_t* to_e, uint8_t* moved, int64_t* last_update, int64_t* cur_out);

#else /* REAL */

/* speed_limits: route (B, K, L) -> limit (B, K), NaN where there is no check */
void KN(lk_speed_limits)(int64_t b0, int64_t b1, int64_t K, int64_t L, int64_t S, int64_t P, const uint8_t* route, const uint8_t* valid, const uint8_t* conn, const uint8_t* usable, const REAL* limit, const int64_t* succ, const int64_t* pred, REAL* out);

/* frame._near: box g of bounds (B, G, 4) comes within sqrt(m2) of a valid box of boxes (B, M, 4) */
void KN(lk_near)(int64_t b0, int64_t b1, int64_t G, int64_t M, const REAL* bounds, const REAL* boxes, const uint8_t* boxes_ok, REAL m2, uint8_t* out);

/* project_on_polylines' arc for one point per line: points (n, 2) on lines[rows[i]] (rows NULL: line i)
   of lines (., P, 2), pv (., P) */
void KN(lk_polyline_arc)(int64_t i0, int64_t i1, int64_t P, int fused, const REAL* points, const REAL* lines, const uint8_t* pv, const int64_t* rows, REAL* out);

#endif /* REAL */
