"""What a build of the C kernels (``nutruck._clib``) is made from: its sources' hash and, for a ``-march=native``
build, the build CPU's features.  ``setup.py`` records both in the module; :mod:`nutruck._kernels` compares them
with the sources beside the package (an editable install whose C changed since its build) and with this CPU.
No imports beyond the standard library: ``setup.py`` loads this file before the package's dependencies exist."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

# the CPU flags that name instruction sets a compiler may use (x86 and ARM), not the kernel's or hypervisor's
# bookkeeping ("constant_tsc", "hypervisor", ...), which differs between machines with the same instructions
_ISA = re.compile(r"^(mmx|sse|ssse|avx|fma|f16c|bmi|popcnt|abm|lzcnt|movbe|aes|vaes|pclmul|vpclmul|sha|adx|rdrand|rdseed|"
                  r"xsave|clflushopt|clwb|gfni|amx|3dnow|prefetchw|cx16|lm$|asimd|sve|fphp|atomics|crc32|dcpop|fcma|"
                  r"jscvt|lrcpc|i8mm|bf16|dotprod)")


def kernel_files(package: Path) -> list[Path]:
    """Every C source and header of the kernels under ``package``."""
    return sorted(p for p in package.rglob("*") if p.suffix in (".c", ".h"))


def source_hash(package: Path) -> str | None:
    """A hash of the kernel files under ``package`` (paths and contents), ``None`` where there are none (an
    installed wheel without the sources)."""
    files = kernel_files(package)
    if not files:
        return None
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(package).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def cpu_flags() -> set[str]:
    """This CPU's feature flags as Linux lists them (empty where unknown)."""
    try:
        with open("/proc/cpuinfo") as f:
            line = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        return set()
    return set(line.partition(":")[2].split())


def missing_isa(built_on: set[str], here: set[str]) -> set[str]:
    """The instruction-set flags of the build CPU that this CPU lacks (none where either list is unknown)."""
    if not built_on or not here:
        return set()
    return {f for f in built_on - here if _ISA.match(f)}
