"""Derived coefficients against independent values: the aspect ratio of the paper's planforms,
the central differences, the centre of pressure (the moment about it vanishes), the lift slope
and neutral point of the rigid AR-2 plate (its own linear lattice; AeroSandbox's
VortexLatticeMethod on the same lattice), the span efficiency of the AR-6 elliptic plate."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from memwing import cases, vortex_lattice
from orchestrator import cli, derived

ALPHAS = np.arange(1.0, 5.01, 1.0)           # deg: the small angles of a neutral point


def test_aspect_ratio_is_the_geometric_one_of_each_planform():
    assert derived.aspect_ratio(cases.get("sail")) == pytest.approx(4.0)          # luff^2 / S, no image
    assert derived.aspect_ratio(cases.get("rectangular")) == pytest.approx(2.0)
    assert derived.aspect_ratio(cases.get("elliptic", aspect_ratio=6.0)) == pytest.approx(6.0)


def test_central_differences_are_exact_for_a_quadratic_on_an_uneven_grid():
    alpha = np.array([0.0, 1.0, 2.5, 3.0, 7.0, 8.0])
    a = np.radians(alpha)
    found = derived.slopes(alpha, 0.3 + 2.0 * a - 5.0 * a**2)
    assert np.isnan(found[0]) and np.isnan(found[-1])
    assert np.allclose(found[1:-1], 2.0 - 10.0 * a[1:-1], rtol=0, atol=1e-13)
    linear = 2.7 * a[1:]
    assert np.allclose(derived.slopes(alpha[1:], linear)[1:-1], (linear / a[1:])[1:-1], rtol=1e-14)
    assert np.isnan(derived.slopes([2.0, 4.0], [0.1, 0.2])).all()


def plate(wake="freestream", nc=8, ns=8):
    c = cases.get("rectangular", nc=nc, ns=ns)
    lattice = vortex_lattice.VortexLattice(nc, ns, wake=wake)
    return c, lambda deg, **kw: lattice.solve(c.mesh.nodes, 10.0, math.radians(deg), S_ref=c.S_ref, c_ref=c.c_ref, **kw)


def test_the_lift_slope_of_the_rigid_plate_against_its_linear_lattice():
    """With its legs along +x the lattice is linear in sin(alpha): CL = K sin(alpha) to rounding,
    so the central differences over a step h are K cos(alpha) sin(h)/h, exactly."""
    _, solve = plate("x")
    CL = np.array([solve(a).CL for a in ALPHAS])
    K = CL / np.sin(np.radians(ALPHAS))
    assert np.ptp(K) / K[0] < 1e-13
    h = math.radians(1.0)
    expected = K[0] * np.cos(np.radians(ALPHAS)) * math.sin(h) / h
    assert np.allclose(derived.slopes(ALPHAS, CL)[1:-1], expected[1:-1], rtol=1e-12)


def test_the_moment_about_the_centre_of_pressure_vanishes():
    c, solve = plate()
    for alpha in (2.0, 8.0, 15.0):
        r = solve(alpha)
        case = cases.get("rectangular", nc=8, ns=8, alpha_deg=alpha)
        found = derived.run_coefficients(case, c.mesh.nodes, r.dp * case.q / r.q, {"CL": r.CL, "CDi": r.CDi, "CM_le": r.CM_le})
        assert found["CN"] == pytest.approx(r.forces[:, 2].sum() / (r.q * c.S_ref), rel=1e-12)
        point = r.moment_point + [found["x_cp_over_c_ref"] * c.c_ref, 0.0, 0.0]
        assert abs(solve(alpha, moment_point=point).CM_le) < 1e-14
        assert 0.2 < found["x_cp_over_c_ref"] < 0.25


# AeroSandbox 4.2.10's VortexLatticeMethod on these lattices (aerosandbox_plate), for a
# machine without it (it brings casadi and 400 MB): (nc, ns) -> alpha_deg -> (CL, Cm)
AEROSANDBOX_4_2_10 = {
    (8, 8): dict(zip((1.0, 2.0, 3.0, 4.0, 5.0), zip(
        (0.04747049823192165, 0.0948931403383662, 0.14222017630782757, 0.18940406807352111, 0.23639759477847302),
        (-0.010145381388724077, -0.020278402193002115, -0.03038671688785641, -0.040458010048897715,
         -0.050480011356773165)))),
    (6, 6): dict(zip((2.0, 4.0, 6.0, 8.0, 10.0), zip(
        (0.09758773861588603, 0.19478470203614678, 0.2912035699339848, 0.3864638948750089, 0.48019544705277906),
        (-0.021038516438006024, -0.04197453533871028, -0.06270605852250988, -0.08313208409237877,
         -0.1031530985049574)))),
}


def aerosandbox_plate(alpha_deg, nc=8, ns=8):
    """AeroSandbox's VortexLatticeMethod on memwing's rectangle lattice: chord 1, span 2 (y from
    -1 to 1), nc x ns equal panels, a flat plate, legs along +x (its default), moments about
    the leading edge: CL and Cm of each alpha (its values recorded above where it is not
    installed)."""
    try:
        import aerosandbox as asb
    except ImportError:
        recorded = AEROSANDBOX_4_2_10[nc, ns]
        return (np.array([recorded[float(a)][0] for a in alpha_deg]), np.array([recorded[float(a)][1] for a in alpha_deg]))
    wing = asb.Wing(symmetric=False, xsecs=[asb.WingXSec(xyz_le=[0.0, y, 0.0], chord=1.0, airfoil=asb.Airfoil("naca0012"))
                                            for y in (-1.0, 1.0)])
    plane = asb.Airplane(wings=[wing], s_ref=2.0, c_ref=1.0, b_ref=2.0, xyz_ref=[0.0, 0.0, 0.0])
    out = [asb.VortexLatticeMethod(plane, asb.OperatingPoint(velocity=10.0, alpha=float(a)), spanwise_resolution=ns,
                                   chordwise_resolution=nc, spanwise_spacing_function=np.linspace,
                                   chordwise_spacing_function=np.linspace).run() for a in alpha_deg]
    return np.array([float(d["CL"]) for d in out]), np.array([float(d["Cm"]) for d in out])


def test_neutral_point_of_the_rigid_plate_against_aerosandbox():
    """The same lattice, legs along +x in both: memwing's panel forces give AeroSandbox's CL and
    Cm to rounding; memwing's neutral point (its far-field CL, CM_le) is AeroSandbox's within 1 %."""
    CL_asb, Cm_asb = aerosandbox_plate(ALPHAS)
    c, solve = plate("x")
    r = [solve(a) for a in ALPHAS]
    assert np.allclose([x.CL_near for x in r], CL_asb, rtol=1e-9)
    assert np.allclose([x.CM_le for x in r], Cm_asb, rtol=1e-9)
    ours = derived.polar_slopes(ALPHAS, [x.CL for x in r], [x.CM_le for x in r])["x_np_over_c_ref"]
    theirs = derived.polar_slopes(ALPHAS, CL_asb, Cm_asb)["x_np_over_c_ref"]
    assert 0.2 < theirs[1] < 0.22
    assert np.all(np.abs(ours[1:-1] / theirs[1:-1] - 1) < 0.01), (ours, theirs)


def test_span_efficiency_of_the_elliptic_plate_is_one(tmp_path):
    """The rigid AR-6 elliptic plate through the VortexLattice FMU: e within 2 % of 1. The
    lattice's Trefftz drag converges at first order in the spanwise spacing (e 1.065, 1.032,
    1.016, 1.008 on 8x20 to 8x160), so the case's 8x40 is 3.2 % above; 8x80 is taken here."""
    out = tmp_path / "e"
    assert cli.main(["run", "elliptic", "--aspect-ratio", "6", "--mesh", "8x80", "--out", str(out),
                     "--fmu-dir", str(tmp_path / "fmus")]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["aspect_ratio"] == pytest.approx(6.0)
    assert data["span_efficiency"] == pytest.approx(data["CL"] ** 2 / (math.pi * 6.0 * data["CDi"]), rel=1e-12)
    assert abs(data["span_efficiency"] - 1) < 0.02, data["span_efficiency"]
