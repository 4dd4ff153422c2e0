"""What a lattice needs of the machine's memory, checked before anything is computed."""

from __future__ import annotations

import os


def memory_estimate(nc: int, ns: int) -> float:
    """Bytes a run on an nc x ns lattice needs at its peak, roughly: the dense influence
    matrix, its LU and a temporary (3 Np^2 doubles), the force-velocity matrix of the reuse
    solves (3 Np^2, stored up to 1 GiB) and 200 MB for the interpreter, libraries and the
    structure."""
    n = nc * ns
    return 8.0 * 3 * n * n + min(24.0 * n * n, 2.0**30) + 2e8


def available_memory() -> float:
    """Bytes of memory available now (MemAvailable), or the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def check_memory(nc: int, ns: int) -> None:
    """ValueError if an nc x ns lattice needs more than 80 % of the memory available now."""
    need, have = memory_estimate(nc, ns), available_memory()
    if need > 0.8 * have:
        raise ValueError(f"a {nc}x{ns} lattice needs about {need / 2**30:.3g} GiB of memory; "
                         f"{have / 2**30:.3g} GiB are available")
