"""The C kernels as a whole (:mod:`nutruck._kernels`): loading them leaves the process's floating-point state
alone, the binding checks every call against the header, the one dispatch rule, and what happens where the
module is missing, stale or built for another CPU."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch
from kernel_checks import kernel_calls, without_library

from nutruck import _buildinfo, _kernels

needs_c = pytest.mark.usefixtures("kernels")


@needs_c
def test_loading_and_running_the_kernels_keeps_denormals():
    """No kernel may turn on flush-to-zero / denormals-are-zero for the process (GCC links crtfastmath.o into a
    library linked with -ffast-math, which does that when it loads).  In a fresh interpreter, so that no earlier
    import can hide it: denormals survive in torch and numpy after every kernel has been loaded and run."""
    script = textwrap.dedent("""
        import numpy as np, torch
        from nutruck import _kernels
        from nutruck.geometry import points_in_polygons_sparse, points_polygon_boundary_distance
        from nutruck.vehicle import DETModel
        assert _kernels.library() is not None
        poly = torch.rand(2, 3, 6, 2, dtype=torch.float64)
        valid = torch.ones(2, 3, 6, dtype=torch.bool)
        points_in_polygons_sparse(torch.rand(2, 9, 2, dtype=torch.float64), poly, valid)
        points_polygon_boundary_distance(torch.rand(2, 9, 2, dtype=torch.float64), poly, valid)
        for dtype in (torch.float32, torch.float64):
            DETModel().advance(torch.ones(3, 6, dtype=dtype), torch.ones(3, 12, dtype=dtype), torch.ones(3, 12, dtype=dtype))
        assert _kernels.taken()["det"] == 2 and _kernels.taken()["pip"] == 1, _kernels.taken()
        d64, d32 = 1e-310, 1e-40  # denormal in float64 / float32
        assert float((torch.tensor([d64], dtype=torch.float64) * 1.0)[0]) == d64
        assert float((torch.tensor([d32], dtype=torch.float32) * 1.0)[0]) != 0.0
        assert (np.array([d64]) * 1.0)[0] == d64 and (np.array([d32], dtype=np.float32) * np.float32(1))[0] != 0.0
        assert (np.array([2.2250738585072014e-308]) / 2)[0] != 0.0  # an underflow to a denormal, not to zero
        print("denormals kept")
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "denormals kept" in r.stdout, r.stdout + r.stderr


@needs_c
def test_the_binding_rejects_wrong_arguments():
    """Each function's argument list comes from nutruck/kernels.h: a wrong count, a pointer of another type or a
    plain address raises instead of corrupting memory; so does an unknown struct field."""
    x = torch.zeros(4, dtype=torch.float64)
    finite = _kernels.variant("all_finite", torch.float32)
    assert finite(_kernels.ptr(x.float()), 4) == 1
    with pytest.raises(TypeError, match="expected 2 arguments"):
        finite(_kernels.ptr(x.float()))
    with pytest.raises(TypeError, match="double"):
        finite(_kernels.ptr(x), 4)  # a float64 tensor where the C takes float *
    with pytest.raises(TypeError):
        finite(x.data_ptr(), 4)  # an address is not a pointer
    with pytest.raises(TypeError):
        _kernels.struct(_kernels.ctype("pip_args", torch.float32), points=_kernels.ptr(x))
    with pytest.raises(KeyError):
        _kernels.struct(_kernels.ctype("pip_args", torch.float32), no_such_field=1)


@needs_c
def test_the_dispatch_rule(monkeypatch):
    monkeypatch.delenv("NUTRUCK_NO_FASTPATH", raising=False)
    f32, f64 = torch.zeros(3), torch.zeros(3, dtype=torch.float64)
    mask, idx = torch.zeros(3, dtype=torch.bool), torch.zeros(3, dtype=torch.long)
    with kernel_calls() as calls:
        assert _kernels.takes("t", f32, mask, idx, None)
        assert _kernels.takes("t", f64, f64)
        assert _kernels.takes("t", mask, idx, floats=False)
        assert not _kernels.takes("t", mask, idx)  # a kernel on float data needs a float tensor
        assert not _kernels.takes("t", f32, f64)  # one dtype
        assert not _kernels.takes("t", f32.half())
        assert not _kernels.takes("t", f32.requires_grad_())
        with torch.no_grad():
            assert _kernels.takes("t", f32)  # no autograd to serve
        assert not _kernels.takes("t", torch.zeros(3), when=False)
        assert not _kernels.takes("t", torch.tensor([1.0, float("nan")]), finite=True)
        assert not _kernels.takes("t", torch.zeros(3, 2)[:, 0], finite=True)  # not contiguous
        assert _kernels.takes("t", torch.tensor([1.0, 2.0]), finite=True)
        assert not _kernels.takes("t", torch.zeros(3, device="meta"))  # not on the CPU
    assert calls["t"] == 5
    mode = _kernels.norm2_mode(torch.float32)
    assert mode in (0, 1)
    assert _kernels.takes("t", torch.zeros(3), norm2="any")
    assert _kernels.takes("t", torch.zeros(3), norm2="fused") == (mode == 1)
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    assert not _kernels.takes("t", torch.zeros(3))
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "0")
    assert _kernels.takes("t", torch.zeros(3))


def test_missing_kernels_warn_once_or_are_an_error_where_required(monkeypatch):
    without_library(monkeypatch)
    monkeypatch.setitem(_kernels._STATE, "warned", False)
    with pytest.warns(RuntimeWarning, match="torch code runs: test: not built"):
        assert not _kernels.takes("t", torch.zeros(3))
    with kernel_calls() as calls:
        assert not _kernels.takes("t", torch.zeros(3))  # no second warning (pytest's filters make one an error)
    assert not calls
    assert "NOT USABLE" in _kernels.status()
    monkeypatch.setenv("NUTRUCK_REQUIRE_FASTPATH", "1")
    with pytest.raises(RuntimeError, match="NUTRUCK_REQUIRE_FASTPATH"):
        _kernels.takes("t", torch.zeros(3))
    monkeypatch.setenv("NUTRUCK_NO_FASTPATH", "1")
    assert not _kernels.takes("t", torch.zeros(3))  # switched off on purpose: nothing to require


@needs_c
def test_a_stale_or_foreign_build_is_not_used(monkeypatch):
    """A module built from other kernel sources than those beside the package, or with -march=native for a CPU
    with features this one lacks, is not loaded."""
    lib, _, reason = _kernels._load()
    assert lib is not None and reason == ""
    monkeypatch.setattr(_buildinfo, "source_hash", lambda package: "0123456789abcdef")
    lib, _, reason = _kernels._load()
    assert lib is None and "stale build" in reason
    monkeypatch.undo()
    if _kernels._state()["ffi"].string(_kernels.library().kernels_native_cpu()):
        monkeypatch.setattr(_buildinfo, "cpu_flags", lambda: {"fpu", "sse2"})
        lib, _, reason = _kernels._load()
        assert lib is None and "-march=native" in reason and "NUTRUCK_PORTABLE" in reason
