"""The C kernels of the CPU hot paths: the compiled module, the one rule that says when a kernel takes a call, the
split of rows over threads and the probe of how torch computes 2-vector norms.

Each kernel family is a C file next to the torch code it transcribes (``nutruck/pip_kernel.c`` by
:mod:`nutruck.geometry`, ``metrics/box_kernels.c``, ``metrics/lane_kernels.c``, ``agents/idm_kernels.c``,
``vehicle/det_kernel.c``, ``learning/reward_kernel.c``, ...), declared once in ``nutruck/kernels.h`` and built at install into the cffi module
``nutruck._clib`` (``setup.py`` says how and why); its Python wrapper (``_pip_kernel.py``, ``_box_kernels.py``, ...)
lays the tensors out and calls it.  Nothing is compiled at run time.

:func:`takes` is the dispatch rule of every kernel.  A call goes to C when

- the module is built and usable: imported, built from the kernel sources beside the package where they are
  present (an editable install whose C changed since its build is stale: rebuild with ``make venv`` or
  ``pip install -e .``), on a CPU with the features of the build CPU where it was built with ``-march=native``;
- ``NUTRUCK_NO_FASTPATH`` is not set (to anything but ``0``);
- every tensor is on the CPU and none needs a gradient (with grad mode on);
- the floating-point tensors share one dtype, float32 or float64 (the kernels' two variants);
- the kernel's own conditions hold: how torch computes 2-vector norms (``norm2``, see :func:`norm2_mode`),
  finite inputs (``finite``), and what the caller checks itself (``when``).

Otherwise the caller runs its torch code, the reference: every call site is one ``if _kernels.takes(...)`` in
front of its torch code, and a wrapper is only called after it.  Where the module is not usable a
``RuntimeWarning`` says why, once per process; with ``NUTRUCK_REQUIRE_FASTPATH=1`` (``make test``, CI) that is an
error instead.  :func:`taken` counts the calls each kernel took (the tests check that a fast path really ran).
"""

from __future__ import annotations

import os
import threading
import warnings
from collections import Counter
from pathlib import Path

import torch

from . import _buildinfo

_PACKAGE = Path(__file__).parent
BUILD_ERROR = _PACKAGE / "_clib_build_error.txt"  # written by setup.py where the build failed
_LOCK = threading.Lock()
_STATE: dict = {}  # "lib", "ffi", "reason" once loaded (_state)
_TAKEN: Counter = Counter()


def disabled() -> bool:
    """``NUTRUCK_NO_FASTPATH`` is set (to anything but ``0``): the torch code runs everywhere."""
    return os.environ.get("NUTRUCK_NO_FASTPATH", "") not in ("", "0")


def required() -> bool:
    """``NUTRUCK_REQUIRE_FASTPATH`` is set (to anything but ``0``): a kernel module that is not usable is an error."""
    return os.environ.get("NUTRUCK_REQUIRE_FASTPATH", "") not in ("", "0")


def _load() -> tuple[object | None, object | None, str]:
    """``(lib, ffi, "")`` of the built module, or ``(None, None, why not)``."""
    try:
        from . import _clib
    except ImportError as e:
        if BUILD_ERROR.exists():
            return None, None, f"the build of nutruck._clib failed at install: {BUILD_ERROR.read_text().strip()}"
        return None, None, f"nutruck._clib is not built ({e}; installed without a C compiler?)"
    ffi, lib = _clib.ffi, _clib.lib
    built_from, here = ffi.string(lib.kernels_source_hash()).decode(), _buildinfo.source_hash(_PACKAGE)
    if here is not None and built_from != here:
        failed = f"; its last build failed: {BUILD_ERROR.read_text().strip()}" if BUILD_ERROR.exists() else ""
        return None, None, ("nutruck._clib was built from other kernel sources than those in "
                            f"{_PACKAGE} (stale build: rerun `make venv` or `pip install -e .`){failed}")
    missing = _buildinfo.missing_isa(set(ffi.string(lib.kernels_native_cpu()).decode().split()) - {"unknown"},
                                     _buildinfo.cpu_flags())
    if missing:
        return None, None, (f"nutruck._clib was built with -march=native on a CPU with features this one lacks "
                            f"({', '.join(sorted(missing)[:8])}); reinstall here, or with NUTRUCK_PORTABLE=1")
    return lib, ffi, ""


def _state() -> dict:
    """The loaded module's ``lib`` and ``ffi`` (``None`` where not usable) and the reason, loaded once."""
    if not _STATE:
        with _LOCK:
            if not _STATE:
                lib, ffi, reason = _load()
                _STATE.update(lib=lib, ffi=ffi, reason=reason)
    return _STATE


def library():
    """The cffi ``lib`` of the kernels, or ``None`` (see the module doc; warns once, raises where required)."""
    state = _state()
    if state["lib"] is None:
        if required():
            raise RuntimeError(f"NUTRUCK_REQUIRE_FASTPATH is set but nuTruck's C kernels are not usable: {state['reason']}")
        if not state.get("warned"):
            state["warned"] = True
            warnings.warn(f"nuTruck's C kernels are not used, the (slower) torch code runs: {state['reason']}",
                          RuntimeWarning, stacklevel=2)
    return state["lib"]


def status() -> str:
    """One line: whether the kernels are usable (how they were built), or why not."""
    state = _state()
    lib, ffi = state["lib"], state["ffi"]
    if lib is None:
        return f"nuTruck C kernels: NOT USABLE, the torch code runs ({state['reason']})"
    native = "-march=native" if ffi.string(lib.kernels_native_cpu()) else "portable"
    off = "; disabled by NUTRUCK_NO_FASTPATH" if disabled() else ""
    return f"nuTruck C kernels: built ({native}, sources {ffi.string(lib.kernels_source_hash()).decode()}){off}"


# ----- the dispatch rule ------------------------------------------------------------------------------------------


def takes(kernel: str, *tensors: torch.Tensor | None, floats: bool = True, norm2: str | None = None,
          finite: bool = False, when: bool = True) -> bool:
    """Whether the C kernel ``kernel`` (a name for :func:`taken`) takes a call on ``tensors`` (``None`` entries
    are ignored); see the module doc.  ``floats``: a kernel on floating-point data (at least one float32 / float64
    tensor); ``norm2``: the kernel computes ``torch.linalg.norm`` of 2-vectors as torch does in either form
    (``"any"``) or needs the fused one (``"fused"``); ``finite``: no Inf / NaN in the floating tensors (contiguous);
    ``when``: the caller's own condition."""
    if not when or disabled() or library() is None:
        return False
    grad = torch.is_grad_enabled()
    dtype = None
    for t in tensors:
        if t is None:
            continue
        if t.device.type != "cpu" or (grad and t.requires_grad):
            return False
        if t.is_floating_point():
            if dtype is None:
                dtype = t.dtype
            elif t.dtype != dtype:
                return False
    if dtype is not None and dtype not in (torch.float32, torch.float64) or floats and dtype is None:
        return False
    if norm2 is not None:
        mode = norm2_mode(dtype)
        if mode is None or (norm2 == "fused" and mode != 1):
            return False
    if finite:
        for t in tensors:
            if t is not None and t.is_floating_point():
                if not t.is_contiguous() or not variant("all_finite", t.dtype)(ptr(t), t.numel()):
                    return False
    _TAKEN[kernel] += 1
    return True


def taken() -> Counter:
    """How many calls each kernel has taken in this process (a copy)."""
    return Counter(_TAKEN)


# ----- calling the kernels ----------------------------------------------------------------------------------------

_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}
_CTYPE = {torch.float32: "float *", torch.float64: "double *", torch.int64: "int64_t *", torch.bool: "uint8_t *",
          torch.uint8: "uint8_t *", torch.int8: "int8_t *", torch.int16: "int16_t *"}


def variant(name: str, dtype: torch.dtype):
    """The C function ``name`` for ``dtype``: ``variant("bk_near", torch.float32)`` is ``bk_near_f32``."""
    return getattr(library(), f"{name}_{_SUFFIX[dtype]}")


def ptr(t: torch.Tensor | None):
    """A pointer to ``t``'s data typed by its dtype (``float *`` for float32, ``uint8_t *`` for bool, ...), so that
    the binding rejects a tensor of another dtype than the C declares; ``NULL`` for ``None``.  The caller keeps
    ``t`` alive during the call."""
    ffi = _state()["ffi"]
    return ffi.NULL if t is None else ffi.cast(_CTYPE[t.dtype], t.data_ptr())


def byte_ptr(t: torch.Tensor):
    """A ``uint8_t *`` to ``t``'s first byte (any dtype; for kernels that copy bytes).  The caller keeps ``t``
    alive during the call."""
    return _state()["ffi"].cast("uint8_t *", t.data_ptr())


def struct(ctype: str, **fields):
    """A new C struct ``ctype`` (e.g. ``"bk_ttc_args_f32"``) with ``fields`` set (each checked against the header's
    field types; the rest zero), passed to a kernel as a pointer."""
    return _state()["ffi"].new(ctype + " *", fields)


def ctype(name: str, dtype: torch.dtype) -> str:
    """The name of a C type's ``dtype`` variant: ``ctype("bk_tracks", torch.float64)`` is ``"bk_tracks_f64"``."""
    return f"{name}_{_SUFFIX[dtype]}"


_POOL = None


def parallel(fn, n: int, min_rows: int = 256) -> None:
    """Run ``fn(lo, hi)`` over ``[0, n)`` split into ``torch.get_num_threads()`` contiguous chunks of at
    least ``min_rows`` rows, one Python thread each (a kernel call releases the GIL, so the chunks run in
    parallel); in the calling thread when one chunk is enough."""
    from concurrent.futures import ThreadPoolExecutor

    global _POOL
    workers = max(1, min(torch.get_num_threads(), n // max(min_rows, 1)))
    if workers <= 1:
        if n > 0:
            fn(0, n)
        return
    with _LOCK:
        if _POOL is None or _POOL._max_workers < workers:
            _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="nutruck-c")
    bounds = [n * i // workers for i in range(workers + 1)]
    list(_POOL.map(fn, bounds[:-1], bounds[1:]))


# ----- torch's 2-vector norm --------------------------------------------------------------------------------------

_NORM_MODE: dict = {}


def norm2_mode(dtype: torch.dtype | None) -> int | None:
    """How this torch build computes ``torch.linalg.norm`` of contiguous 2-vectors in ``dtype``:
    1 as ``sqrt(fma(y, y, x*x))`` (CPU kernels built with FMA), 0 as ``sqrt(x*x + y*y)``, ``None`` neither
    or no kernels (then kernels that need the norm decline).  Found once per process by comparing both
    C forms with torch on fixed random vectors of many magnitudes."""
    if dtype not in _SUFFIX or library() is None:
        return None
    if dtype not in _NORM_MODE:
        g = torch.Generator().manual_seed(0)
        xy = (torch.randn(4096, 2, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-4, 6, (4096, 1), generator=g)).to(dtype)
        want = torch.linalg.norm(xy, dim=-1)
        mode = None
        for fused in (1, 0):
            got = torch.empty_like(want)
            variant("norm2", dtype)(xy.shape[0], ptr(xy), fused, ptr(got))
            if torch.equal(got, want):
                mode = fused
                break
        _NORM_MODE[dtype] = mode
    return _NORM_MODE[dtype]


if __name__ == "__main__":  # `python -m nutruck._kernels`: the build's status (make venv prints it)
    print(status())
