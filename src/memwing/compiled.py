"""Compiled (numba) twins of memwing's hot loops, and where they come from.

A kernel module (``memwing.biot_savart_compiled``, ``memwing.element_compiled``) is loaded
once per process by :func:`load`: imported, then run once on a small problem, which
compiles it or loads it from numba's on-disk cache. Where numba is not installed the NumPy
path runs silently; where it is installed but cannot import, compile or cache (a NumPy it
does not support, no writable cache folder) the NumPy path runs with a warning naming why,
and :data:`UNAVAILABLE` keeps the reason for a caller that asks for the compiled path
explicitly. A fault of memwing's own in a kernel is raised, not hidden by the fallback.
"""

from __future__ import annotations

import importlib
import warnings

UNAVAILABLE: dict[str, str] = {}   # kernel module -> why it does not run here


def load(name: str, warm_up, what: str):
    """The module ``memwing.<name>`` after ``warm_up(module)``, or None (the reason in
    UNAVAILABLE[name]); ``what`` names the kernels in the warning."""
    try:
        module = importlib.import_module(f"memwing.{name}")
        warm_up(module)
    except Exception as exc:
        if isinstance(exc, ModuleNotFoundError) and exc.name == "numba":
            UNAVAILABLE[name] = "numba is not installed"
            return None
        if not (isinstance(exc, (ImportError, OSError, RuntimeError))
                or type(exc).__module__.startswith(("numba", "llvmlite"))):
            raise   # a fault of memwing's own, not of numba: not hidden behind the fallback
        UNAVAILABLE[name] = f"{type(exc).__name__}: {exc}"
        warnings.warn(f"compiled {what} unavailable ({UNAVAILABLE[name]}); using the NumPy path",
                      RuntimeWarning, stacklevel=3)
        return None
    UNAVAILABLE.pop(name, None)
    return module


def unavailable(name: str) -> str:
    """Why ``memwing.<name>`` does not run here ('' while it does, or before it was tried)."""
    return UNAVAILABLE.get(name, "")
