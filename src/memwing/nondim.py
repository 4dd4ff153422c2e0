"""Nondimensional parameters of the aeroelastostatic membrane problem (paper Eq. 11).

Pi1 = (E d / (q b))^(1/3) and Pi2 = eps0 E d / (q b), with q = rho V^2 / 2 the dynamic
pressure (or the applied uniform pressure p for the pressure-loaded membrane), d the
thickness and b the span (the sail's luff).
"""

from __future__ import annotations

import math


def _positive(**values):
    for name, v in values.items():
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be positive and finite, got {v!r}")


def pi1(E: float, thickness: float, q: float, span: float) -> float:
    """Aeroelastic parameter Pi1 = (E d / (q b))^(1/3) (Eq. 11)."""
    _positive(E=E, thickness=thickness, q=q, span=span)
    return (E * thickness / (q * span)) ** (1.0 / 3.0)


def pi2(prestrain: float, E: float, thickness: float, q: float, span: float) -> float:
    """Prestrain parameter Pi2 = eps0 E d / (q b) (Eq. 11)."""
    _positive(E=E, thickness=thickness, q=q, span=span)
    return prestrain * E * thickness / (q * span)


def pretension(Pi2: float, E: float, thickness: float, q: float, span: float) -> float:
    """The isotropic prestrain eps0 = Pi2 q b / (E d) that gives Pi2 (the inverse of
    :func:`pi2`), for ``Membrane(..., pretension=eps0)``."""
    _positive(E=E, thickness=thickness, q=q, span=span)
    if not math.isfinite(Pi2) or Pi2 < 0:
        raise ValueError(f"Pi2 must be finite and >= 0, got {Pi2!r}")
    return Pi2 * q * span / (E * thickness)


def dynamic_pressure(Pi1: float, E: float, thickness: float, span: float) -> float:
    """q = E d / (b Pi1^3): the dynamic (or applied) pressure that gives Pi1."""
    _positive(Pi1=Pi1, E=E, thickness=thickness, span=span)
    try:
        q = E * thickness / (span * Pi1 ** 3)
    except (OverflowError, ZeroDivisionError):
        q = math.nan
    if not (math.isfinite(q) and q > 0):
        raise ValueError(f"Pi1 = {Pi1!r} gives no finite, positive dynamic pressure "
                         f"(E d / (b Pi1^3) = {q!r} Pa): choose Pi1 of order 1 to 1000")
    return q


def speed(Pi1: float, E: float, thickness: float, span: float, rho: float) -> float:
    """Free-stream speed V = sqrt(2 q / rho) that gives Pi1."""
    _positive(rho=rho)
    return math.sqrt(2.0 * dynamic_pressure(Pi1, E, thickness, span) / rho)
