"""Coefficients derived from a run's and a polar's (docs/usage.md, "Derived coefficients").

Per run: the aspect ratio AR = b^2 / S_ref (b the case's span: the rectangle's span, the
sail's luff; memwing's lattice has no image, so this is the geometric one), the span
efficiency e = CL^2 / (pi AR CDi), the normal-force coefficient CN (along z, normal to the
root chord line, from the aero model's own pressures) and the centre of pressure
x_cp / c_ref = -CM_le / CN: the point on the root chord line, measured along x from the
moment point (the root leading edge), about which the moment vanishes.

Per polar over alpha: CL_alpha and CM_alpha (per rad) by central differences at each
interior point, and the neutral point x_np / c_ref = -CM_alpha / CL_alpha from the same
moment point.
"""

from __future__ import annotations

import math

import numpy as np

from memwing import loads

SMALL = 1e-9          # |CL|, CN or CDi below this: the ratio is left out (a flat plate at alpha 0)


def aspect_ratio(case) -> float:
    return case.span**2 / case.S_ref


def span_efficiency(CL, CDi, AR):
    """CL^2 / (pi AR CDi), or None without a lift and an induced drag."""
    if CL is None or CDi is None or abs(CL) < SMALL or CDi < SMALL:
        return None
    return float(CL**2 / (math.pi * AR * CDi))


def normal_force(case, positions, dp) -> float:
    """CN: the z component of the pressure force sum dp A n over q S_ref."""
    p = loads.panels(positions, case.mesh.nc, case.mesh.ns)
    return float(np.sum(np.asarray(dp) * p["area"] * p["normal"][:, 2]) / (case.q * case.S_ref))


def run_coefficients(case, positions, dp, coefficients: dict) -> dict:
    """aspect_ratio, span_efficiency, CN and x_cp_over_c_ref of one run (None where the aero
    model lacks the coefficient, or it is undefined)."""
    AR = aspect_ratio(case)
    CN = normal_force(case, positions, dp) if case.analysis != "uniform-pressure" else None
    CM = coefficients.get("CM_le")
    x_cp = float(-CM / CN) if CM is not None and CN is not None and abs(CN) >= SMALL else None
    return {"aspect_ratio": AR, "span_efficiency": span_efficiency(coefficients.get("CL"), coefficients.get("CDi"), AR),
            "CN": CN, "x_cp_over_c_ref": x_cp}


def slopes(alpha_deg, values) -> np.ndarray:
    """d values / d alpha per rad at every point of a curve (alpha ascending): central
    differences (second order on an uneven grid, exact for a quadratic) at the interior
    points, nan at the two ends."""
    a, v = np.radians(np.asarray(alpha_deg, dtype=float)), np.asarray(values, dtype=float)
    out = np.full(len(a), np.nan)
    if len(a) >= 3:
        out[1:-1] = np.gradient(v, a)[1:-1]
    return out


def polar_slopes(alpha_deg, CL, CM_le) -> dict:
    """CL_alpha, CM_alpha (per rad) and x_np_over_c_ref = -CM_alpha / CL_alpha of one curve."""
    CL_alpha, CM_alpha = slopes(alpha_deg, CL), slopes(alpha_deg, CM_le)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_np = np.where(np.abs(CL_alpha) >= SMALL, -CM_alpha / CL_alpha, np.nan)
    return {"CL_alpha": CL_alpha, "CM_alpha": CM_alpha, "x_np_over_c_ref": x_np}
