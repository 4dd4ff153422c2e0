"""Observed order of convergence, Richardson extrapolation and Roache's grid convergence
index from a quantity computed on three meshes (Celik et al., "Procedure for estimation
and reporting of uncertainty due to discretization in CFD applications", J. Fluids Eng.
130, 2008), for refinement ratios that need not be equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Extrapolation:
    order: float          # observed order p
    extrapolated: float   # Richardson-extrapolated value from the two finest meshes
    gci_fine: float       # grid convergence index of the finest mesh, relative (safety factor 1.25)
    oscillatory: bool     # the differences change sign: p and the extrapolation are unreliable


def richardson(h, f, safety: float = 1.25, iterations: int = 100) -> Extrapolation:
    """From mesh sizes ``h`` (any order, three distinct) and values ``f``: the observed order
    p of |f2 - f1| ~ h^p, solved by fixed-point iteration of
    p = |ln|e32/e21| + ln((r21^p - s)/(r32^p - s))| / ln r21, the extrapolated value
    (r21^p f1 - f2)/(r21^p - 1) and GCI_fine = safety |(f1 - f2)/f1| / (r21^p - 1), with
    1 the finest mesh, e_ij = f_i - f_j, r_ij = h_i / h_j, s = sign(e32 / e21)."""
    if len(h) != 3 or len(f) != 3:
        raise ValueError("richardson needs three meshes")
    (h1, f1), (h2, f2), (h3, f3) = sorted(zip(map(float, h), map(float, f)))
    if not 0 < h1 < h2 < h3:
        raise ValueError(f"mesh sizes must be positive and distinct, got {sorted(h)}")
    r21, r32 = h2 / h1, h3 / h2
    e21, e32 = f2 - f1, f3 - f2
    if e21 == 0 or e32 == 0:
        raise ValueError("two meshes give the same value: no order can be observed")
    s = math.copysign(1.0, e32 / e21)
    p = 1.0
    for _ in range(iterations):
        q = math.log(abs((r21**p - s) / (r32**p - s)))
        p_new = abs(math.log(abs(e32 / e21)) + q) / math.log(r21)
        if abs(p_new - p) < 1e-12:
            break
        p = p_new
    p = p_new
    extrapolated = (r21**p * f1 - f2) / (r21**p - 1.0)
    gci = safety * abs(e21 / f1) / (r21**p - 1.0) if f1 else math.inf
    return Extrapolation(p, extrapolated, gci, s < 0)
