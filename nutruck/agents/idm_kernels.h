/* nutruck/agents/idm_kernels.c: the leader search of the IDM agents and the lanes' boxes of their placement, for
   one REAL (see nutruck/kernels.h).  n agents; the kernels work on agents [i0, i1). */

/* the first pass: per agent the gap and leader speed from the route end and red lights, what is left to go, and
   the path window (W points every wspacing from back_len behind, clamped to the route end) */
typedef struct {
  int64_t M, G, W, L, red_state;       /* path points, path lanes, window points, lanes per scenario, RED */
  const REAL *s, *length, *v0, *size;  /* (n,) arc, path length, speed limit; (n, 3) box */
  const int64_t *seq;                  /* (n, G) the path's lanes, -1 padding */
  const REAL *seg_end, *seg_start;     /* (n, G) their arcs */
  const int64_t *b;                    /* (n,) the agent's scenario */
  const int8_t *tl;                    /* (B, L) light states at the step */
  const REAL *path;                    /* (n, M, 2) */
  REAL min_len, headway, back_len, spacing, wspacing;
  REAL *gap, *vlead, *ahead, *back;    /* (n,) out; back: the window's start relative to the agent */
  REAL *win;                           /* (n, W, 2) out */
} KN(idm_window_args);

void KN(idm_window)(const KN(idm_window_args) *args, int64_t i0, int64_t i1);

/* the second pass: the coarse search over each agent's objects and its k fine candidates (in object order) */
typedef struct {
  int64_t W, stride, J, k;             /* window points, coarse stride, objects per agent (padded), candidates */
  const REAL *size;                    /* (n, 3) */
  const uint8_t *alive;                /* (n,) */
  const REAL *ahead, *back, *win;      /* from the first pass */
  const REAL *coarse_len, *fine_len;   /* (n, (W - 1) / stride), (n, W - 1): the pieces' lengths, from torch */
  const int64_t *count, *objs;         /* (n,), (n, J): each agent's objects */
  const REAL *o_xy, *o_rad;            /* (O, 2), (O,) */
  const uint8_t *o_valid;              /* (O,) */
  const REAL *o_h;                     /* (O,) */
  REAL margin;
  int64_t *cnt, *fobj;                 /* out: (n,) candidates, (n, k) their objects */
  REAL *fkey, *farc, *flat, *fdx, *fdy, *foh;  /* out (n, k): coarse arc, arc, lateral offset, piece direction,
                                                  object heading (harmless values at unused places) */
} KN(idm_candidates_args);

void KN(idm_candidates)(const KN(idm_candidates_args) *args, int64_t i0, int64_t i1);

/* the last pass: the nearest hit among the fine candidates replaces gap / vlead where nearer */
typedef struct {
  int64_t k;
  const REAL *size, *ahead;            /* (n, 3), (n,) */
  const int64_t *cnt, *fobj;           /* from the second pass */
  const REAL *fkey, *farc, *flat;
  const REAL *cs, *sn;                 /* (n, k) cos / sin of the heading differences, from torch */
  const REAL *o_len, *o_wid, *o_speed; /* (O,) */
  REAL *gap, *vlead;                   /* (n,) in and out */
} KN(idm_choose_args);

void KN(idm_choose)(const KN(idm_choose_args) *args, int64_t i0, int64_t i1);

