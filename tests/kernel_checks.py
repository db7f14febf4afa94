"""What the tests of the C kernels share: running a call on the C path (and checking that a kernel took it) and on
the torch path (and checking that none did), and a process without the kernels."""

from __future__ import annotations

from collections import Counter
from contextlib import contextmanager

import pytest

from nutruck import _kernels


@contextmanager
def kernel_calls():
    """The calls each C kernel took inside the block (:func:`nutruck._kernels.taken`; filled on exit)."""
    before = _kernels.taken()
    calls: Counter = Counter()
    try:
        yield calls
    finally:
        calls.update(_kernels.taken() - before)


def fast(fn, *args, kernels: tuple[str, ...] = (), **kwargs):
    """``fn(*args, **kwargs)`` with the kernels on; each of ``kernels`` (at least one kernel where none is named)
    must have taken a call: a differential test that compared the torch code with itself would pass vacuously."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("NUTRUCK_NO_FASTPATH", raising=False)
        with kernel_calls() as calls:
            out = fn(*args, **kwargs)
    missing = [k for k in kernels if not calls[k]] or ([] if calls else ["any kernel"])
    assert not missing, f"the C path did not run: no call taken by {missing} (taken: {dict(calls)})"
    return out


def torch_only(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with ``NUTRUCK_NO_FASTPATH=1``: the torch code, no kernel taking a call."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NUTRUCK_NO_FASTPATH", "1")
        with kernel_calls() as calls:
            out = fn(*args, **kwargs)
    assert not calls, f"a kernel ran with NUTRUCK_NO_FASTPATH=1: {dict(calls)}"
    return out


def without_library(monkeypatch) -> None:
    """From here on in the test, the process as if the kernels were not built (no compiler at install)."""
    monkeypatch.delenv("NUTRUCK_REQUIRE_FASTPATH", raising=False)
    monkeypatch.delenv("NUTRUCK_NO_FASTPATH", raising=False)
    monkeypatch.setattr(_kernels, "_STATE", {"lib": None, "ffi": None, "reason": "test: not built", "warned": True})
