"""The C kernels of the leader search of the IDM agents (:meth:`nutruck.agents.idm.IDMAgents._leaders`) on CPU, in
``nutruck/agents/idm_kernels.c``.

A faithful transcription of the torch code, bit for bit, agent by agent instead of over padded pair
tables: the route end, the red-light stop lines on the path, the coarse search of every (agent, object)
pair against every ``COARSE_STRIDE``-th window point, the ``FINE_CANDIDATES`` nearest candidates along
the path (ties in object order), their projection on the full window and the choice of the nearest hit.

Only exact IEEE operations run in C (``+ - * /``, comparisons, ``floor``, ``nearbyint`` for torch's
half-to-even ``round``, ``sqrt``); torch's ``cumsum`` of float32 sums in double, so do the kernels.  The
rest stays in torch, whose vectorised ``hypot`` (float64) and ``atan2`` / ``cos`` / ``sin`` need not match
libm's, and whose vector and scalar lanes see entries by their place in a tensor, so torch computes them on
tensors laid out as the torch code's: :func:`window` builds each agent's path window (after the route end
and the red lights), torch the lengths of its pieces, :func:`candidates` runs the coarse search and the
projection of the nearest candidates into ``(n, k)`` tables, torch the heading differences and their cosines
and sines, and :func:`choose` picks the leader.  The coarse search skips objects farther from the bounding box
of an agent's coarse window than the distance test allows (with a margin far above rounding), which only
drops what the exact test rejects.  The caller uses these wrappers where :func:`nutruck._kernels.takes` lets
the kernels take the call, and runs the torch code otherwise.
"""

from __future__ import annotations

import torch

from .._kernels import ctype, parallel, ptr, struct, variant

_MIN_ROWS_PER_THREAD = 64


def _ptr(t: torch.Tensor):
    assert t.is_contiguous()
    return ptr(t)


def window(*, s, length, v0, size, seq, seg_end, seg_start, b, tl, red_state, path, min_len, headway, back_len,
           spacing, wspacing, points):
    """The first pass over the ``n`` agents: ``gap`` and ``v_lead`` ``(n,)`` from the route end and the red
    lights, the path to go ``ahead``, the window's start relative to the agent ``back`` ``(n,)`` and the window
    ``(n, points, 2)``.  All inputs contiguous, as :meth:`nutruck.agents.idm.IDMAgents._leaders` names them;
    ``tl`` the ``(B, L)`` light states at the step."""
    n, dt_ = s.shape[0], s.dtype
    gap, vlead, ahead, back = (torch.empty(n, dtype=dt_) for _ in range(4))
    win = torch.empty(n, points, 2, dtype=dt_)
    args = struct(ctype("idm_window_args", dt_), M=path.shape[1], G=seq.shape[1], W=points, L=tl.shape[1], red_state=red_state,
                  s=_ptr(s), length=_ptr(length), v0=_ptr(v0), size=_ptr(size), seq=_ptr(seq), seg_end=_ptr(seg_end),
                  seg_start=_ptr(seg_start), b=_ptr(b), tl=_ptr(tl), path=_ptr(path), min_len=min_len, headway=headway,
                  back_len=back_len, spacing=spacing, wspacing=wspacing, gap=_ptr(gap), vlead=_ptr(vlead), ahead=_ptr(ahead),
                  back=_ptr(back), win=_ptr(win))
    fn = variant("idm_window", dt_)
    parallel(lambda lo, hi: fn(args, lo, hi), n, _MIN_ROWS_PER_THREAD)
    return gap, vlead, ahead, back, win


def candidates(*, size, alive, ahead, back, win, coarse_len, fine_len, stride, count, objs, o_xy, o_rad, o_valid, o_h,
               margin, k):
    """The second pass: the coarse search of every agent's objects (``objs`` ``(n, J)``, the first ``count``
    of each row) against every ``stride``-th window point, then the ``k`` nearest candidates along the path
    against the full window.  ``coarse_len`` ``(n, W // stride)`` and ``fine_len`` ``(n, W - 1)``: the pieces'
    lengths as torch computes them.  Returns the number of candidates ``cnt`` ``(n,)`` and their tables
    ``(n, k)``: object, key (arc of the coarse search), arc and lateral offset on the window, direction of
    the nearest piece ``dx``, ``dy`` and the object's heading (unused places hold harmless values)."""
    n, dt_ = size.shape[0], size.dtype
    cnt, fobj = torch.empty(n, dtype=torch.long), torch.empty(n, k, dtype=torch.long)
    fkey, farc, flat, fdx, fdy, foh = (torch.empty(n, k, dtype=dt_) for _ in range(6))
    args = struct(ctype("idm_candidates_args", dt_), W=win.shape[1], stride=stride, J=objs.shape[1], k=k, size=_ptr(size),
                  alive=_ptr(alive), ahead=_ptr(ahead), back=_ptr(back), win=_ptr(win), coarse_len=_ptr(coarse_len),
                  fine_len=_ptr(fine_len), count=_ptr(count), objs=_ptr(objs), o_xy=_ptr(o_xy), o_rad=_ptr(o_rad),
                  o_valid=_ptr(o_valid), o_h=_ptr(o_h), margin=margin, cnt=_ptr(cnt), fobj=_ptr(fobj), fkey=_ptr(fkey),
                  farc=_ptr(farc), flat=_ptr(flat), fdx=_ptr(fdx), fdy=_ptr(fdy), foh=_ptr(foh))
    fn = variant("idm_candidates", dt_)
    parallel(lambda lo, hi: fn(args, lo, hi), n, _MIN_ROWS_PER_THREAD)
    return cnt, (fobj, fkey, farc, flat, fdx, fdy, foh)


def choose(*, size, ahead, cnt, fine, cos, sin, o_len, o_wid, o_speed, gap, vlead) -> None:
    """The last pass: the nearest hit among the fine candidates (``fine`` from :func:`candidates`, ``cos``
    and ``sin`` ``(n, k)`` of the heading differences) replaces ``gap`` and ``vlead`` in place where nearer."""
    n, k = cos.shape
    fobj, fkey, farc, flat = fine[:4]
    args = struct(ctype("idm_choose_args", gap.dtype), k=k, size=_ptr(size), ahead=_ptr(ahead), cnt=_ptr(cnt), fobj=_ptr(fobj),
                  fkey=_ptr(fkey), farc=_ptr(farc), flat=_ptr(flat), cs=_ptr(cos), sn=_ptr(sin), o_len=_ptr(o_len),
                  o_wid=_ptr(o_wid), o_speed=_ptr(o_speed), gap=_ptr(gap), vlead=_ptr(vlead))
    fn = variant("idm_choose", gap.dtype)
    parallel(lambda lo, hi: fn(args, lo, hi), n, _MIN_ROWS_PER_THREAD)
