"""Small C kernels for the CPU hot paths, built with the system C compiler on first use.

A kernel is C source with plain pointer arguments (no torch headers, so a build takes about a second),
compiled into ``$NUTRUCK_CACHE`` (default ``~/.cache/nutruck``) under a hash of the source, the flags, the
compiler and the CPU's feature flags (``-march=native`` builds are only valid on this CPU), and loaded with
ctypes, which releases the GIL during a call.  :func:`load` returns ``None`` where no compiler is found,
the build fails (with a warning) or ``NUTRUCK_NO_FASTPATH=1``; every caller then runs its torch code.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Callable

_LOCK = threading.Lock()
_LOADED: dict[str, ctypes.CDLL | None] = {}


def disabled() -> bool:
    """``NUTRUCK_NO_FASTPATH`` is set (to anything but ``0``): use the torch code everywhere."""
    return os.environ.get("NUTRUCK_NO_FASTPATH", "") not in ("", "0")


def cache_dir() -> Path:
    return Path(os.environ.get("NUTRUCK_CACHE", Path.home() / ".cache" / "nutruck"))


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        import platform

        return platform.processor() + platform.machine()


def _compile(name: str, source: str, flags: list[str], libs: list[list[str]]) -> Path | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    tag = hashlib.sha256((source + " ".join(flags) + cc + _cpu_flags()).encode()).hexdigest()[:16]
    out = cache_dir() / f"{name}_{tag}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src, so = Path(tmp) / f"{name}.c", Path(tmp) / f"{name}.so"
        src.write_text(source)
        err = ""
        for extra in libs:  # the first set of libraries that links wins
            r = subprocess.run([cc, *flags, str(src), "-o", str(so), *extra], capture_output=True, text=True)
            if r.returncode == 0:
                os.replace(so, out)  # atomic for concurrent builders
                return out
            err = r.stderr
        warnings.warn(f"{name}: C build failed, using the torch code:\n{err[-2000:]}", RuntimeWarning)
        return None


def load(name: str, source: str, flags: list[str], libs: list[list[str]] | None = None,
         declare: Callable[[ctypes.CDLL], None] | None = None) -> ctypes.CDLL | None:
    """The library built from ``source`` (once per process and ``name``), or ``None`` (see the module doc).

    ``libs``: alternative link lines tried in order (default ``[["-lm"]]``).  ``declare(lib)`` runs once
    after loading, to set the functions' ``argtypes`` / ``restype``."""
    if disabled():
        return None
    if name in _LOADED:
        return _LOADED[name]
    with _LOCK:
        if name not in _LOADED:
            try:
                path = _compile(name, source, flags, libs or [["-lm"]])
                lib = ctypes.CDLL(str(path)) if path is not None else None
                if lib is not None and declare is not None:
                    declare(lib)
                _LOADED[name] = lib
            except Exception as e:  # pragma: no cover - environment dependent
                warnings.warn(f"{name}: C kernels unavailable ({type(e).__name__}: {e}); using the torch code", RuntimeWarning)
                _LOADED[name] = None
        return _LOADED[name]


EXACT_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-tree-slp-vectorize", "-fno-math-errno", "-shared", "-fPIC"]
"""Flags for kernels that must give the torch code's results bit for bit: IEEE arithmetic, no fast-math,
no fused multiply-add contraction (``-march=native`` would otherwise allow it).  GCC 12's straight-line
(SLP) vectoriser still fuses rotation pairs ``(c x - s y, s x + c y)`` into ``vfmaddsub`` despite
``-ffp-contract=off`` (1-ulp differences on touching boxes), hence ``-fno-tree-slp-vectorize``; loop
vectorisation stays on."""

_POOL = None


def parallel(fn, n: int, min_rows: int = 256) -> None:
    """Run ``fn(lo, hi)`` over ``[0, n)`` split into ``torch.get_num_threads()`` contiguous chunks of at
    least ``min_rows`` rows, one Python thread each (a ctypes call releases the GIL, so the chunks run in
    parallel); in the calling thread when one chunk is enough."""
    import torch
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


def takes(*tensors) -> bool:
    """Whether a kernel can take these tensors: all on the CPU, none needing a gradient, the floating ones
    of one dtype, float32 or float64 (the kernels come in those two variants)."""
    import torch

    floats = [t for t in tensors if t.is_floating_point()]
    if not floats or floats[0].dtype not in (torch.float32, torch.float64):
        return False
    grad = torch.is_grad_enabled()
    return all(t.device.type == "cpu" and not (grad and t.requires_grad) for t in tensors) and all(t.dtype == floats[0].dtype for t in floats)


_NORM_SOURCE = r"""
#include <math.h>
void norm2_f32(long n, const float* xy, int fused, float* out) {
  for (long i = 0; i < n; i++) { float x = xy[2 * i], y = xy[2 * i + 1]; out[i] = sqrtf(fused ? fmaf(y, y, x * x) : x * x + y * y); }
}
void norm2_f64(long n, const double* xy, int fused, double* out) {
  for (long i = 0; i < n; i++) { double x = xy[2 * i], y = xy[2 * i + 1]; out[i] = sqrt(fused ? fma(y, y, x * x) : x * x + y * y); }
}
"""
_NORM_MODE: dict = {}


def norm2_mode(dtype) -> int | None:
    """How this torch build computes ``torch.linalg.norm`` of contiguous 2-vectors in ``dtype``:
    1 as ``sqrt(fma(y, y, x*x))`` (CPU kernels built with FMA), 0 as ``sqrt(x*x + y*y)``, ``None`` neither
    or no compiler (then kernels that need the norm decline).  Found once per process by comparing both
    C forms with torch on fixed random vectors of many magnitudes."""
    import torch

    if dtype not in _NORM_MODE:
        lib = load("norm2_probe", _NORM_SOURCE, EXACT_FLAGS)
        if lib is None:  # not remembered: the kernels are off for now (NUTRUCK_NO_FASTPATH), maybe not later
            return None
        _NORM_MODE[dtype] = None
        if dtype in (torch.float32, torch.float64):
            fn = lib.norm2_f32 if dtype == torch.float32 else lib.norm2_f64
            fn.argtypes, fn.restype = [ctypes.c_long, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p], None
            g = torch.Generator().manual_seed(0)
            xy = (torch.randn(4096, 2, generator=g, dtype=torch.float64) * 10.0 ** torch.randint(-4, 6, (4096, 1), generator=g)).to(dtype)
            want = torch.linalg.norm(xy, dim=-1)
            for fused in (1, 0):
                got = torch.empty_like(want)
                fn(xy.shape[0], xy.data_ptr(), fused, got.data_ptr())
                if torch.equal(got, want):
                    _NORM_MODE[dtype] = fused
                    break
    return _NORM_MODE[dtype]
