"""Test set-up shared by every test module: the C kernels (``nutruck._kernels``) must be usable wherever they can
be.  With ``NUTRUCK_REQUIRE_FASTPATH=1`` (``make test``, CI) a run without them stops before the first test; the
``kernels`` fixture of the kernel tests skips only where no C compiler exists at all."""

from __future__ import annotations

import os
import shlex
import shutil
import sysconfig

import pytest

from nutruck import _kernels


def compiler_exists() -> bool:
    """The C compiler that ``pip install`` builds the kernels with is on this machine."""
    cc = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
    return shutil.which(shlex.split(cc)[0]) is not None


def pytest_configure(config):
    if _kernels.required() and _kernels._state()["lib"] is None:
        raise pytest.UsageError(f"NUTRUCK_REQUIRE_FASTPATH is set but the C kernels are not usable: {_kernels._state()['reason']}")


@pytest.fixture
def kernels():
    """For the tests of the C kernels: they run where the kernels are usable; skip where no C compiler exists (and
    the kernels are not required); fail where a compiler exists but the kernels are not usable (a failed or stale
    build must not pass as "no compiler")."""
    state = _kernels._state()
    if state["lib"] is not None:
        return
    if _kernels.required() or compiler_exists():
        pytest.fail(f"a C compiler exists but the C kernels are not usable: {state['reason']}")
    pytest.skip(f"no C compiler, the torch code runs: {state['reason']}")
