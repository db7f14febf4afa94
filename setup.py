"""The optional C kernels of nuTruck, built at install (the rest of the package is described in pyproject.toml).

Every kernel family is a C file next to the torch code it transcribes (``nutruck/pip_kernel.c``,
``nutruck/metrics/box_kernels.c``, ``nutruck/metrics/lane_kernels.c``, ``nutruck/agents/idm_kernels.c``,
``nutruck/vehicle/det_kernel.c``, the controllers' ``nutruck/vehicle/linearize_kernel.c`` and
``nutruck/control/ilqr_kernel.c``, the raster observation's ``nutruck/features/raster_kernel.c``, and ``nutruck/kernels.c`` for
``nutruck/_kernels.py``), each declared once in
``nutruck/kernels.h``.  They are linked into one extension module, ``nutruck._clib``, a cffi module in API mode:

- cffi generates the module's C wrapper from ``kernels.h`` itself (run through the C preprocessor, which expands the
  float / double variants), and the C compiler compiles that wrapper against the same header, so the argument list
  Python calls with is the one the compiler checked the kernels against; a call with a wrong number or type of
  arguments raises ``TypeError`` (instead of corrupting memory, as a ctypes ``argtypes`` list that disagrees with
  the C does);
- no Python C API code to write and the GIL is released during each call (the wrappers split rows over threads);
- one small build and run-time dependency (cffi; on PyPI), nothing compiled at run time.

The extension is optional (``Extension(optional=True)``): without a working C compiler the install still succeeds
and every kernel's torch code runs.  A failed build leaves its error in ``nutruck/_clib_build_error.txt`` beside the
module, which ``nutruck._kernels`` reports (and which makes the tests fail where a compiler exists, see
``tests/conftest.py``).

Flags, per file (numbers in BENCHMARKS.md, "C kernels: build flags"): the exact kernels are built with IEEE
arithmetic (no fast-math, no fused multiply-add contraction, no straight-line vectoriser, which fuses rotation pairs
into ``vfmaddsub`` even with ``-ffp-contract=off``) so that they equal their torch code bit for bit (with or without
``-march=native``: instruction selection only); the DET kernel
alone with ``-ffast-math`` for glibc's vector ``atan`` / ``sin``, at compile time only: linking with it would add
GCC's ``crtfastmath.o``, which turns on flush-to-zero for the whole process.  ``-march=native`` is used where it was
measured to matter (``NATIVE`` below); such a build only runs on CPUs with the build CPU's features, which
``nutruck._kernels`` checks at load.  ``NUTRUCK_PORTABLE=1`` at install builds without it (a wheel for other
machines, a cluster image).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CompileError

PACKAGE = "nutruck"
HEADER = f"{PACKAGE}/kernels.h"
BUILD_ERROR = "_clib_build_error.txt"  # beside the module, read by nutruck/_kernels.py

_spec = importlib.util.spec_from_file_location("_buildinfo", f"{PACKAGE}/_buildinfo.py")
buildinfo = importlib.util.module_from_spec(_spec)  # the sources' hash and the CPU flags, as nutruck._kernels checks them
_spec.loader.exec_module(buildinfo)

EXACT = ["-O3", "-ffp-contract=off", "-fno-tree-slp-vectorize", "-fno-math-errno"]
FAST_MATH = ["-O3", "-ffast-math", "-fopenmp-simd"]
IEEE = ["-O3", "-fno-math-errno"]  # IEEE arithmetic, equal to their torch code to rounding (not bit for bit)
SOURCES = {  # each kernel family: its compile flags
    f"{PACKAGE}/kernels.c": EXACT,
    f"{PACKAGE}/pip_kernel.c": EXACT,
    f"{PACKAGE}/metrics/box_kernels.c": EXACT,
    f"{PACKAGE}/metrics/lane_kernels.c": EXACT,
    f"{PACKAGE}/agents/idm_kernels.c": EXACT,
    f"{PACKAGE}/vehicle/det_kernel.c": FAST_MATH,
    f"{PACKAGE}/vehicle/linearize_kernel.c": IEEE,
    f"{PACKAGE}/control/ilqr_kernel.c": IEEE,
    f"{PACKAGE}/planning/idm_kernel.c": IEEE,
    f"{PACKAGE}/features/raster_kernel.c": EXACT,
    f"{PACKAGE}/planning/pdm/pdm_kernels.c": EXACT,
    f"{PACKAGE}/learning/reward_kernel.c": EXACT,
}
# built with -march=native unless NUTRUCK_PORTABLE=1: where it was measured to help (BENCHMARKS.md, "C kernels: build
# flags"; the metrics kernels stay exact with it: -ffp-contract=off); not the IDM kernels (no measurable gain)
NATIVE = {f"{PACKAGE}/pip_kernel.c", f"{PACKAGE}/features/raster_kernel.c", f"{PACKAGE}/metrics/box_kernels.c", f"{PACKAGE}/metrics/lane_kernels.c",
          f"{PACKAGE}/vehicle/det_kernel.c", f"{PACKAGE}/vehicle/linearize_kernel.c", f"{PACKAGE}/control/ilqr_kernel.c"}


class BuildKernels(build_ext):
    """``build_ext`` that builds ``nutruck._clib``: the cffi wrapper generated from the preprocessed header, each
    kernel file compiled with its own flags; any failure of that is a (reported) failed optional build."""

    def build_extension(self, ext: Extension) -> None:
        marker = Path(self.get_ext_fullpath(ext.name)).with_name(BUILD_ERROR)
        try:
            self._build_kernels(ext)
        except Exception as e:  # optional: setuptools warns and goes on; the marker says why
            Path(self.get_ext_fullpath(ext.name)).unlink(missing_ok=True)  # no module of an earlier build
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(f"{type(e).__name__}: {e}\n")
            raise CompileError(f"nuTruck's C kernels were not built ({e}); the torch code will run") from e
        marker.unlink(missing_ok=True)

    def copy_extensions_to_source(self) -> None:
        """Editable installs: the module (where built) and the build's outcome into the source tree."""
        super().copy_extensions_to_source()
        built, here = Path(self.build_lib) / PACKAGE / BUILD_ERROR, Path(PACKAGE) / BUILD_ERROR
        if built.exists():
            here.write_text(built.read_text())
        else:
            here.unlink(missing_ok=True)

    def _build_kernels(self, ext: Extension) -> None:
        import cffi

        tmp = Path(self.build_temp)
        tmp.mkdir(parents=True, exist_ok=True)
        cdef = tmp / "kernels_cdef.h"
        self.compiler.preprocess(HEADER, str(cdef), macros=[("NUTRUCK_CDEF", "1")], extra_postargs=["-P"])
        ffi = cffi.FFI()
        ffi.cdef(cdef.read_text())
        ffi.set_source(ext.name, '#include "kernels.h"')
        wrapper = tmp / "_clib.c"
        ffi.emit_c_code(str(wrapper))

        native = os.environ.get("NUTRUCK_PORTABLE", "") in ("", "0")
        cpu = " ".join(sorted(buildinfo.cpu_flags())) or "unknown"
        macros = [("NUTRUCK_SOURCE_HASH", f'"{buildinfo.source_hash(Path(PACKAGE))}"'),
                  ("NUTRUCK_NATIVE_CPU", f'"{cpu if native and NATIVE else ""}"')]
        objects = []
        for src, flags in SOURCES.items():
            flags = flags + (["-march=native"] if native and src in NATIVE else [])
            objects += self.compiler.compile([src], output_dir=self.build_temp, macros=macros, include_dirs=[PACKAGE],
                                             extra_postargs=flags, depends=ext.depends)
        ext.sources, ext.extra_objects, ext.include_dirs = [str(wrapper)], objects, [PACKAGE]
        super().build_extension(ext)


setup(
    ext_modules=[Extension(f"{PACKAGE}._clib", sources=list(SOURCES), depends=[str(p) for p in buildinfo.kernel_files(Path(PACKAGE))],
                           libraries=["m"], optional=True)],
    cmdclass={"build_ext": BuildKernels},
)
