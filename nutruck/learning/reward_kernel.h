/* nutruck/learning/reward_kernel.c: the box tests of CaRL's reward (nutruck.learning.reward), for one REAL (see
   nutruck/kernels.h).  Per listed (row, object) pair i: the object's box from its centre xy[i], cos / sin cs[i],
   sn[i] (torch's, of the listed headings) and length / width size[i]; ego corners (B, 4, 2); steps = 0: whether the
   boxes overlap now (the collision test), steps > 0: whether they overlap with the object's box moved by
   (j + 1) * shift[i] for some j < steps (the TTC test).  hit[bi[i]] |= the answer. */
void KN(rw_boxes)(int64_t n, const int64_t *bi, const REAL *ego, const REAL *xy, const REAL *cs, const REAL *sn,
                  const REAL *size, const REAL *shift, int64_t steps, uint8_t *hit);
