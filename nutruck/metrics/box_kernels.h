/* nutruck/metrics/box_kernels.c: the ego/track box tests of the collision and TTC metrics, for one REAL
   (see nutruck/kernels.h). */

/* the track tensors of a metric frame as the kernels read them: (B, A, K, ...) with any element strides on
   (B, A, K) and the last dimension contiguous */
typedef struct {
  int64_t A, K;
  const uint8_t *valid;                   /* (B, A, K), contiguous */
  const REAL *xy, *heading, *vel, *size;  /* (B, A, K, 2), (B, A, K), (B, A, K, 2), (B, A, K, >= 2) */
  const int64_t *st;                      /* their strides on (B, A, K): st[0..2] xy, [3..5] heading, [6..8] vel,
                                             [9..11] size */
} KN(bk_tracks);

/* overlaps, pass 1: the valid (b, a, k) of rows [b0, b1) whose circumscribed circles meet the ego's (centre
   (B, K, 2), radius (B,)); up to cap flat indices and track headings; returns how many there are */
int64_t KN(bk_near)(const KN(bk_tracks) *tr, const REAL *center, const REAL *ego_r, int64_t b0, int64_t b1, int64_t cap,
                    int64_t *idx, REAL *head);

/* overlaps, pass 2: the exact test of the n listed entries given the cosines / sines of their headings, against
   the ego's corners (B, K, 4, 2); sets hit[f] (hit may be NULL) and first[b, a], the first overlapping sample
   where sample_valid (B, K) (first holds -1 on entry; may be NULL) */
void KN(bk_boxes)(const KN(bk_tracks) *tr, int64_t n, const int64_t *idx, const REAL *cs, const REAL *sn,
                  const REAL *ego_corners, const uint8_t *sample_valid, uint8_t *hit, int64_t *first);

/* the time-to-collision rules' inputs besides the tracks */
typedef struct {
  const int64_t *first;                  /* (B, A) the first collision sample, -1 without */
  const uint8_t *sample_ok, *lateral_ok; /* (B, K) */
  const uint8_t *moving;                 /* (B, A) agents (1) or static objects (0) */
  const REAL *rear, *center;             /* (B, K, 2) the ego's rear axle and box centre */
  const REAL *ecos, *esin, *speed;       /* (B, K) the ego's heading cosine / sine and speed */
  const REAL *length, *width;            /* (B,) the ego's box */
  REAL step, half, full;                 /* the projection step (s), half and all of the horizon in steps */
  REAL d_ahead, d_behind;                /* the angle rules as bounds on the cosine (_box_kernels.dot_threshold) */
  int64_t steps;
  const REAL *times;                     /* (steps + 1,) the step times, the last inf */
} KN(bk_ttc_args);

/* time to collision, pass 1: the tracks of rows [b0, b1) to project (up to cap flat indices and headings);
   returns how many there are */
int64_t KN(bk_ttc_tracks)(const KN(bk_tracks) *tr, const KN(bk_ttc_args) *rules, int64_t b0, int64_t b1, int64_t cap,
                          int64_t *idx, REAL *head);

/* time to collision, pass 2: the n listed tracks projected; ttc (B, K) (inf on entry) takes the minimum of the
   first overlapping step's time */
void KN(bk_ttc_steps)(const KN(bk_tracks) *tr, const KN(bk_ttc_args) *rules, int64_t n, const int64_t *idx, const REAL *cs,
                      const REAL *sn, REAL *ttc);
