"""The C kernels of :mod:`nutruck.features.raster` (``nutruck/features/raster_kernel.c``): the static sampling, one pass
per output pixel instead of about a dozen torch passes, and the box filling, pixel for pixel equal to the torch code
(the C file says how).

:meth:`~nutruck.features.raster.BEVRenderer._sample_static` and :func:`~nutruck.features.raster._fill_boxes` call them
where :func:`nutruck._kernels.takes` lets a kernel take the call (CPU tensors, the C module usable); the sampling
splits its rows over ``torch.get_num_threads()`` threads.
"""

from __future__ import annotations

import torch

from .._kernels import library, parallel, ptr


def sample_static(u_row: torch.Tensor, u_col: torch.Tensor, v_row: torch.Tensor, v_col: torch.Tensor, u_max: torch.Tensor,
                  v_max: torch.Tensor, width: torch.Tensor, offset: torch.Tensor, words: torch.Tensor, flag_planes: tuple[int, int, int, int],
                  speed_plane: int, out: torch.Tensor) -> None:
    """Write the planes ``flag_planes`` and ``speed_plane`` of ``out`` ``(B, planes, S, S)`` uint8 (contiguous) from the
    world words ``words`` ``(N,)`` int16: ``u_row, u_col, v_row, v_col`` ``(B, S)`` float32, ``u_max, v_max`` ``(B,)``
    float32, ``width, offset`` ``(B,)`` long (``rk_sample`` in ``nutruck/features/raster_kernel.h``)."""
    B, planes, S = out.shape[0], out.shape[1], out.shape[-1]
    f32 = [t.detach().to(torch.float32).contiguous() for t in (u_row, u_col, v_row, v_col, u_max.reshape(B), v_max.reshape(B))]
    i64 = [t.reshape(B).to(torch.int64).contiguous() for t in (width, offset)]
    fp = torch.tensor(flag_planes, dtype=torch.int64)
    w = words.contiguous()
    lib = library()
    args = [ptr(t) for t in f32] + [ptr(t) for t in i64]

    failed = []

    def run(lo: int, hi: int) -> None:
        if lib.rk_sample(lo, hi, S, planes, *args, ptr(w), ptr(fp), speed_plane, ptr(out)):
            failed.append((lo, hi))

    parallel(run, B, min_rows=16)
    if failed:
        raise ValueError(f"sample_static: the C kernel takes rasters of at most 1024 pixels a side, not {S}")


def fill_boxes(plane: torch.Tensor, row_c: torch.Tensor, col_c: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, hl: torch.Tensor,
               hw: torch.Tensor, value: torch.Tensor, flat: torch.Tensor, S: int) -> None:
    """Max ``value`` ``(N,)`` uint8 into the boxes' pixels of the flat ``(planes * S * S,)`` rasters ``flat``: box n in
    plane ``plane[n]``, centre ``row_c, col_c``, ``cos, sin`` of its heading relative to the ego's, half length ``hl``
    and half width ``hw`` in pixels ((N,) float32; ``rk_boxes`` in ``nutruck/features/raster_kernel.h``).  One thread:
    boxes of one raster may overlap."""
    N = plane.shape[0]
    f32 = [t.detach().to(torch.float32).contiguous() for t in (row_c, col_c, cos, sin, hl, hw)]
    p = plane.to(torch.int64).contiguous()
    v = value.to(torch.uint8).contiguous()
    library().rk_boxes(0, N, S, ptr(p), *[ptr(t) for t in f32], ptr(v), ptr(flat))
