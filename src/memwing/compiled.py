"""Compiled (numba) twins of memwing's hot loops, and where they come from.

A kernel module (``memwing.biot_savart_compiled``, ``memwing.element_compiled``) is loaded
once per process by :func:`load`: imported, then run once on a small problem, which
compiles it or loads it from numba's on-disk cache. Where numba is not installed the NumPy
path runs silently; where it is installed but cannot import, compile or cache (a NumPy it
does not support, no writable cache folder) the NumPy path runs with a warning naming why,
and :data:`UNAVAILABLE` keeps the reason for a caller that asks for the compiled path
explicitly. A Python exception of memwing's own code is raised, not hidden by the fallback
(a kernel that numba cannot compile falls back like any numba fault; the tests that ask for
the kernels where numba is installed catch that).
"""

from __future__ import annotations

import importlib
import warnings

UNAVAILABLE: dict[str, str] = {}   # kernel module -> why it does not run here
# The default size from which the lattice (panels) and the membrane (elements) take their
# compiled kernels: numba's import and first load cost about 0.5 s a process and 90 MB,
# paid once for both. Whole runs of the sail with both compiled from this size on, against
# NumPy's (paired, medians of 5): 16 x 16 0.99, 20 x 20 1.00, 24 x 24 0.93; 12 x 12 alone
# 1.06. The coarse levels of a sequence whose finest lattice is compiled take the compiled
# kernels too (the FMUs' compiled_kernels parameter): numba is loaded for that run anyway.
COMPILED_FROM = 500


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


def check_option(compiled) -> None:
    """TypeError unless a ``compiled=`` option is None (by size), True or False."""
    if not (compiled is None or compiled is True or compiled is False):
        raise TypeError(f"compiled must be None, True or False, got {compiled!r}")


def pick(compiled, by_default: bool, kernels, name: str, what: str):
    """The kernels a ``compiled=`` option asks for: ``kernels()`` (None where they do not run)
    if compiled is True, or None and ``by_default``; else None. ImportError with the reason if
    True was asked for and they do not run here."""
    check_option(compiled)
    chosen = kernels() if (by_default if compiled is None else compiled) else None
    if compiled and chosen is None:
        raise ImportError(f"compiled {what} unavailable: {unavailable(name)}")
    return chosen


def unavailable(name: str) -> str:
    """Why ``memwing.<name>`` does not run here ('' while it does, or before it was tried)."""
    return UNAVAILABLE.get(name, "")
