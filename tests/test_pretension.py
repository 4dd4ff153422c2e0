"""A real, persistent isotropic pretension eps0 (Pi2 = eps0 E d / (q b) > 0, Eq. 11).

``Membrane(..., pretension=eps0)`` feeds the material law the Green strain + eps0 (1, 1, 0)
for the whole solve, so the undeformed membrane carries the isotropic prestress
sigma0 = E eps0 / (1 - nu), i.e. the tension T = E d eps0 / (1 - nu) per unit length.
"""

import orchestrator
import sys
from pathlib import Path

import numpy as np
import pytest

from memwing import cases, mesh, nondim
from memwing import membrane as mb
from memwing.newton import NewtonSolver
from test_membrane import check_tangent, irregular_patch

E, D, NU = 1.0e6, 1.0e-3, 0.3
EPS0 = 1.0e-3                        # T = E d eps0 / (1 - nu) = 1.43 N/m
TENSION = E * D * EPS0 / (1 - NU)


def clamped_square(n, pretension=EPS0, a=1.0, **options):
    m = mesh.rectangle(a, a, n, n, "uniform", "uniform", y0=0.0)
    return mb.Membrane(m, E, NU, D, {"perimeter": "xyz"}, span=a, pretension=pretension, **options)


def centre_w(M):
    return float(M.u[M.mesh.node(M.mesh.nc // 2, M.mesh.ns // 2), 2])


# -- the prestressed, undeformed membrane -------------------------------------------------

def test_undeformed_membrane_carries_the_isotropic_prestress():
    M = clamped_square(4)
    g = M.gauss_state()
    sigma0 = E * EPS0 / (1 - NU)
    assert np.all(g.strain == 0.0)                        # GaussState.strain is the Green strain
    np.testing.assert_allclose(g.stress, np.broadcast_to([sigma0, sigma0, 0.0], g.stress.shape),
                               rtol=1e-14, atol=1e-14 * sigma0)
    np.testing.assert_allclose(g.principal_stress, sigma0, rtol=1e-14)
    assert M.counts() == (M.mesh.n_panels * 9, 0, 0)
    # a uniform stress is self-equilibrated: no out-of-balance force at the free nodes
    assert np.abs(M.internal_force()).max() < 1e-14 * sigma0 * D


def test_pretension_needs_no_artificial_prestrain():
    M = clamped_square(6)
    S = NewtonSolver(M, tol=1e-12)
    assert S.first_prestrain(1.0) == 0.0
    assert S.first_prestrain(1.0, prestrain=1e-3) == 0.0   # ignored: documented
    # the very first tangent is the prestressed one: no singular system, no prestrain
    S.load_stepping(1e-3, n_steps=1)
    assert centre_w(M) > 0
    unstressed = NewtonSolver(clamped_square(6, pretension=0.0))
    assert unstressed.first_prestrain(1.0) == unstressed.scaled_prestrain(1.0) > 0
    with pytest.raises(ValueError, match="singular system.*prestrain, or a pretension"):
        unstressed.iterate(1e-3)


@pytest.mark.parametrize("bad", [-1e-3, np.nan, np.inf, -np.inf, None, "0.001"])
def test_bad_pretension_is_rejected(bad):
    with pytest.raises(ValueError, match="pretension.*finite and >= 0"):
        clamped_square(2, pretension=bad)


def test_pi2_and_pretension_are_inverse():
    q = nondim.dynamic_pressure(10.0, E, D, 1.0)
    eps0 = nondim.pretension(2.5, E, D, q, 1.0)
    assert eps0 == pytest.approx(2.5 / 10.0**3, rel=1e-12)    # Pi2 / Pi1^3
    assert nondim.pi2(eps0, E, D, q, 1.0) == pytest.approx(2.5, rel=1e-14)
    with pytest.raises(ValueError, match="Pi2"):
        nondim.pretension(-1.0, E, D, q, 1.0)


# -- consistent tangent with pretension ---------------------------------------------------

def prestressed_state(regime, seed, eps0=2e-3):
    """As tests/test_membrane.py's state_with, on a membrane with pretension eps0; the
    stretches put the material strain (Green + eps0) well inside one regime."""
    m = irregular_patch(seed=seed)
    M = mb.Membrane(m, E, NU, D, {"le_root": "xyz"}, pretension=eps0,
                    extra_constraints=((m.node(3, 0), "z"), (m.node(0, 3), "z")))
    rng = np.random.default_rng(seed)
    X = m.nodes
    stretch = {"prestressed": (0.0, 0.0), "taut": (0.04, 0.03), "wrinkled": (0.05, -0.04),
               "slack": (-0.04, -0.05)}[regime]
    u = np.zeros_like(X)
    u[:, 0], u[:, 1] = stretch[0] * X[:, 0], stretch[1] * X[:, 1]
    u += (5e-5 if regime == "prestressed" else 5e-4) * rng.standard_normal(X.shape)
    u[:, 2] += 0.02 * np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1])
    M.u = u
    return M


@pytest.mark.parametrize("regime", ["prestressed", "taut", "wrinkled", "slack"])
@pytest.mark.parametrize("seed", [1, 2])
def test_tangent_with_pretension_matches_finite_difference_of_internal_force(regime, seed):
    check_tangent(prestressed_state(regime, seed), regime)


def test_follower_pressure_tangent_with_pretension_converges_quadratically():
    M = clamped_square(12)
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)           # Pi2 = eps0 Pi1^3 = 1
    h = NewtonSolver(M, tol=1e-13).load_stepping(p, n_steps=4)
    last = np.array([r for s, r in zip(h.step, h.residual) if s == 4])
    tail = last[last > 1e-13][-3:]
    order = np.log(tail[2] / tail[1]) / np.log(tail[1] / tail[0])
    assert order > 1.8, (last, order)


# -- 1. the clamped square under small pressure: the linear (Poisson) membrane -----------

def poisson_centre_coefficient(terms=400):
    """w_centre T / (p a^2) for -T lap(w) = p on the clamped square of side a, from the
    double sine series w = 16 p a^2 / (pi^4 T) sum_{m,n odd} sin sin / (m n (m^2 + n^2)),
    and (as a check of the truncation) from the faster single series
    w_c = p a^2 / (8 T) - 4 p a^2 / (pi^3 T) sum_{m odd} (-1)^((m-1)/2) / (m^3 cosh(m pi / 2))."""
    m = np.arange(1, 2 * terms, 2)
    M, N = np.meshgrid(m, m, indexing="ij")
    signs = (-1.0) ** ((M - 1) // 2 + (N - 1) // 2)
    double = 16 / np.pi**4 * np.sum(signs / (M * N * (M**2 + N**2)))
    k = m[:30]                                           # cosh(59 pi / 2) ~ 1e40: converged
    single = 1 / 8 - 4 / np.pi**3 * np.sum((-1.0) ** ((k - 1) // 2) / (k**3 * np.cosh(k * np.pi / 2)))
    assert double == pytest.approx(single, rel=1e-6)     # measured 3e-8 with 400 terms
    return single


def w_over_linear(n, w_lin_over_a, a=1.0, n_steps=1):
    """memwing's centre deflection over the linear membrane's, at the pressure for which
    the linear membrane deflects w_lin = w_lin_over_a * a."""
    c = poisson_centre_coefficient()
    p = w_lin_over_a * TENSION / (c * a)
    M = clamped_square(n, a=a)
    S = NewtonSolver(M, tol=1e-12)
    h = S.load_stepping(p, n_steps=n_steps)
    assert S.held == 0 and h.residual[-1] < 1e-12
    return centre_w(M) / (c * p * a * a / TENSION), M


def test_poisson_coefficient_is_0_07367():
    assert poisson_centre_coefficient() == pytest.approx(0.07367, abs=5e-6)


def test_small_pressure_reproduces_the_linear_membrane_and_converges_with_the_mesh():
    """w_lin / a = 1e-5: the geometric nonlinearity is a 2e-5 relative effect there (see the
    next test). Measured errors: 8x8 +1.26 %, 16x16 +0.309 %, 24x24 +0.137 %, 32x32 +0.077 %
    (48x48 +0.034 %): second order, and the 16/32 Richardson extrapolation matches the
    series to 5e-6."""
    errors = {}
    for n in (8, 16, 24, 32):
        ratio, M = w_over_linear(n, 1e-5)
        assert M.counts() == (M.mesh.n_panels * 9, 0, 0)      # all taut
        errors[n] = ratio - 1
    assert abs(errors[24]) < 0.002 and abs(errors[32]) < 0.001      # within 1 %, with margin
    assert all(errors[a] > errors[b] > 0 for a, b in ((8, 16), (16, 24), (24, 32)))
    order = np.log2(errors[16] / errors[32])
    assert 1.9 < order < 2.1, errors                           # measured 2.00
    richardson = 1 + (4 * errors[32] - errors[16]) / 3
    assert abs(richardson - 1) < 5e-5, richardson              # measured 5e-6


def test_larger_pressure_stiffens_the_membrane():
    """As p grows, the stretching adds tension ~ E d (w/a)^2 to T: w / w_lin falls, first
    quadratically in p. Measured (16x16, eps0 = 1e-3): w/w_lin = 1.003094 (w_lin/a = 1e-5),
    1.003073 (1e-4), 1.000985 (1e-3), 0.8659 (1e-2), 0.5963 (3e-2), 0.3173 (1e-1)."""
    levels = [1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 1e-1]
    ratios = [w_over_linear(16, level, n_steps=1 if level < 1e-2 else 5)[0] for level in levels]
    assert all(a > b for a, b in zip(ratios, ratios[1:])), ratios
    linear = ratios[0]                                   # the mesh's own linear value
    departure = [linear - r for r in ratios[1:3]]
    assert departure[1] / departure[0] == pytest.approx(100.0, rel=0.02)   # ~ p^2: measured 100.4
    assert departure[1] / linear == pytest.approx(2.1e-3, rel=0.1)
    assert ratios[3] < 0.9 and ratios[5] < 0.35


def test_pretension_stiffens_and_vanishes_as_pi2_goes_to_zero():
    """At Pi1 = 10 the centre deflection falls monotonically with Pi2 and tends to the
    unprestressed membrane's (w Pi1 = 0.287 c) as Pi2 -> 0; at large Pi2 it tends to the
    linear membrane's of tension T. Measured (16x16): w / w(Pi2 = 0) = 0.179 (Pi2 = 10),
    0.820 (1), 0.982 (0.1), 0.9982 (0.01), 0.99982 (0.001); w / w_lin = 0.9977 at Pi2 = 10."""
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)

    def w(Pi2):
        M = clamped_square(16, pretension=nondim.pretension(Pi2, E, D, p, 1.0))
        NewtonSolver(M, tol=1e-12).load_stepping(p, n_steps=10)
        return centre_w(M)

    w0 = w(0.0)
    ws = {Pi2: w(Pi2) for Pi2 in (10.0, 1.0, 0.1, 0.01, 0.001)}
    values = [w0] + [ws[k] for k in (0.001, 0.01, 0.1, 1.0, 10.0)]
    assert all(a > b for a, b in zip(values, values[1:])), values
    assert ws[0.001] / w0 == pytest.approx(1.0, abs=5e-4)
    # 1 - w/w0 ~ Pi2 for small Pi2: the prestress is a perturbation of the membrane's tension
    assert (1 - ws[0.01] / w0) / (1 - ws[0.001] / w0) == pytest.approx(10.0, rel=0.05)
    T = E * D * nondim.pretension(10.0, E, D, p, 1.0) / (1 - NU)
    assert ws[10.0] / (poisson_centre_coefficient() * p / T) == pytest.approx(1.0, abs=0.005)


# -- 2. the wrinkle law with pretension: simple shear through the element ----------------

def onset_shear(eps0, nu):
    """The simple shear gamma at which a sheet prestrained by eps0 starts to wrinkle.

    u1 = gamma X2 gives the Green strain (0, gamma^2/2, gamma), so the material sees
    e = (eps0, eps0 + g, gamma), g = gamma^2 / 2, and (taut) S = C_T e:
    S11 = k (A + nu g), S22 = k (A + g), S12 = k (1 - nu) gamma / 2, A = (1 + nu) eps0,
    k = E / (1 - nu^2). The minor principal stress is 0 where S11 S22 = S12^2:
    nu g^2 + ((1 + nu) A - (1 - nu)^2 / 2) g + A^2 = 0, whose smallest root is the onset.
    To first order this is tau = G gamma = sigma0: gamma = 2 (1 + nu) eps0 / (1 - nu).
    """
    A = (1 + nu) * eps0
    b = (1 + nu) * A - (1 - nu) ** 2 / 2
    g = 2 * A**2 / (-b + np.sqrt(b * b - 4 * nu * A**2))     # the small root, also for nu = 0
    return np.sqrt(2 * g)


def sheared(patch, gamma, eps0, nu):
    M = mb.Membrane(patch, E, nu, D, {"perimeter": "xyz"}, pretension=eps0)
    u = np.zeros_like(patch.nodes)
    u[:, 0] = gamma * patch.nodes[:, 1]
    M.u = u
    return M


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.5])
@pytest.mark.parametrize("eps0", [1e-3, 1e-2])
def test_simple_shear_wrinkles_where_the_minor_principal_stress_reaches_zero(eps0, nu):
    gamma_c = onset_shear(eps0, nu)
    sigma0 = E * eps0 / (1 - nu)
    linear = 2 * (1 + nu) * eps0 / (1 - nu)
    # the Green strain's gamma^2/2 delays the onset by ((1 + nu)/(1 - nu))^2 eps0 to first
    # order: measured +0.100 %, +0.347 %, +0.916 % at eps0 = 1e-3 (nu = 0, 0.3, 0.5) and
    # +1.02 %, +3.69 %, +11.0 % at eps0 = 1e-2
    delay = gamma_c / linear - 1
    assert delay == pytest.approx(((1 + nu) / (1 - nu)) ** 2 * eps0, rel=0.25)
    for patch in (mesh.rectangle(1.0, 1.0, 2, 2, y0=0.0), irregular_patch(3, seed=7)):
        n_points = patch.n_panels * 9
        below, above = (sheared(patch, f * gamma_c, eps0, nu) for f in (1 - 1e-4, 1 + 1e-4))
        assert below.counts() == (n_points, 0, 0)
        assert above.counts() == (0, n_points, 0)
        assert below.gauss_state().counts() == below.counts()
        s_below = below.gauss_state().principal_stress
        assert np.all(s_below[..., 1] > 0) and np.all(s_below[..., 1] < 1e-3 * sigma0)
        s_above = above.gauss_state().principal_stress
        # uniaxial: sigma2 = 0 up to the rounding of principal() on the Voigt stress
        assert np.all(s_above[..., 0] > 0)
        assert np.abs(s_above[..., 1]).max() < 1e-14 * s_above[..., 0].min()
        # a homogeneous state: the free nodes are in equilibrium on either side
        for M in (below, above):
            assert np.abs(M.internal_force()).max() < 1e-9 * sigma0 * D
        # the first-order onset tau = sigma0 is still taut (the Green strain's share)
        assert sheared(patch, (1 + 0.5 * delay) * linear, eps0, nu).counts()[1] == 0
    # at the onset (regular patch: local axes = x, y) the minor principal stress is 0 and
    # the shear stress is the geometric mean of the normal ones, sigma0 to first order
    at = sheared(mesh.rectangle(1.0, 1.0, 2, 2, y0=0.0), gamma_c, eps0, nu).gauss_state()
    assert np.abs(at.principal_stress[..., 1]).max() < 1e-9 * sigma0
    S11, S22, S12 = at.stress[..., 0], at.stress[..., 1], at.stress[..., 2]
    np.testing.assert_allclose(S12**2, S11 * S22, rtol=1e-8)
    np.testing.assert_allclose(S12 / sigma0, gamma_c / linear, rtol=1e-12)   # tau = G gamma_c


def test_without_pretension_any_simple_shear_wrinkles():
    patch = mesh.rectangle(1.0, 1.0, 2, 2, y0=0.0)
    assert onset_shear(0.0, NU) == 0.0
    assert sheared(patch, 1e-6, 0.0, NU).counts() == (0, 36, 0)


# -- 3. zero pretension is today's membrane ------------------------------------------------

def test_zero_pretension_reproduces_the_unstressed_membrane_bit_for_bit():
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)
    runs = []
    for kwargs in ({}, {"pretension": 0.0}):
        M = mb.Membrane(mesh.rectangle(1.0, 1.0, 8, 8, y0=0.0), E, 0.3, D, {"perimeter": "xyz"}, **kwargs)
        h = NewtonSolver(M).load_stepping(p, n_steps=10)
        runs.append((M, h))
    (a, ha), (b, hb) = runs
    np.testing.assert_array_equal(a.u, b.u)
    assert ha.residual == hb.residual and a.counts() == b.counts()
    # the numbers memwing gave before the pretension existed (commit d5b09c2, the same
    # run); bit-identical on the machine that recorded them, to 1e-12 since the strain is
    # computed from the displacement gradient. Of the Gauss points at the corners whose
    # larger principal strain is zero exactly (pure compression along the diagonal: wrinkled
    # and slack tie, with the same zero stress), rounding now calls one more slack (20, 4 then).
    assert centre_w(a) == pytest.approx(0.02910389904068673, rel=1e-12)
    assert np.abs(a.u).sum() == pytest.approx(0.8987523174233132, rel=1e-12)
    assert len(ha.residual) == 13 and a.counts() == (552, 19, 5)
    # and the material sees the Green strain itself, the same array
    e = np.zeros((2, 3))
    assert a.material_strain(e) is e


def test_state_round_trip_with_pretension():
    S = NewtonSolver(clamped_square(8), tangent_reuse=1e-3)
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)
    for _ in range(3):
        S.iterate(p)
    state = S.get_state()
    first = [S.iterate(p) for _ in range(3)], S.membrane.u.copy()
    fresh = NewtonSolver(clamped_square(8), tangent_reuse=1e-3)     # the pretension is configuration, like E
    fresh.set_state(state)
    again = [fresh.iterate(p) for _ in range(3)], fresh.membrane.u.copy()
    assert again[0] == first[0]
    np.testing.assert_array_equal(again[1], first[1])


# -- 4. the MembraneStructure FMU ----------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def structure_fmu(tmp_path_factory):
    import inspect

    sys.path.insert(0, str(ROOT))
    import build_fmus

    out, models = tmp_path_factory.mktemp("pretension"), ("MembraneStructure",)
    if "nc" in inspect.signature(build_fmus.build).parameters:     # build(name, nc, ns, out)
        built = build_fmus.build("square", 8, 8, out, models=models)
    else:                                                          # build(case, out)
        built = build_fmus.build(cases.get("square", nc=8, ns=8), out, models=models)
    return built["MembraneStructure"]


def test_fmu_pretension_parameter_is_described(structure_fmu):
    from fmpy import read_model_description
    from fmpy import validation

    assert validation.validate_fmu(str(structure_fmu)) == []
    v = {x.name: x for x in read_model_description(str(structure_fmu)).modelVariables}["pretension"]
    case = cases.get("square", nc=8, ns=8)
    assert (v.causality, v.variability, v.unit) == ("parameter", "fixed", "1")
    assert float(v.start) == getattr(case, "pretension", 0.0)
    assert "eps0" in v.description and "Pi2" in v.description


def test_fmu_with_pretension_matches_the_library(structure_fmu):
    from orchestrator import fmu as driver

    case = cases.get("square", nc=8, ns=8)
    eps0 = nondim.pretension(1.0, case.E, case.thickness, case.q, case.span)    # Pi2 = 1
    S = driver.load(structure_fmu, {"pretension": eps0})
    try:
        assert S.get("pretension") == eps0
        reuse = S.get("tangent_reuse")
        M = case.membrane(pretension=eps0)
        solver = NewtonSolver(M, tangent_reuse=reuse)
        t = 0.0
        for step in range(1, 6):                    # 5 load steps, the last one converged
            dp = case.q * step / 5
            S.set("dp", dp)
            for _ in range(30 if step == 5 else 1):
                S.step(t, 1.0)
                t += 1.0
                r = solver.iterate(dp, solver.first_prestrain(dp, case.prestrain))
                assert np.abs(S.positions() - M.positions).max() <= 1e-10
                assert S.get("residual") == pytest.approx(r, rel=1e-10, abs=1e-300)
                if step == 5 and r < 1e-12:
                    break
        assert r < 1e-12 and M.u[:, 2].max() > 0.01
        assert S.get_integer("iteration") == solver.iteration
        assert (S.get_integer("n_taut"), S.get_integer("n_wrinkled"), S.get_integer("n_slack")) == M.counts()
        assert S.get_integer("factorizations") == solver.factorizations
        assert not [text for status, text in S.messages if status >= 2]
        # and it is not the unstressed membrane's equilibrium
        unstressed = case.membrane()
        NewtonSolver(unstressed).load_stepping(case.q, n_steps=10)
        assert M.u[:, 2].max() < 0.9 * unstressed.u[:, 2].max()
    finally:
        S.close()


def test_fmu_bad_pretension_fails_initialization(structure_fmu):
    from orchestrator import fmu as driver
    from orchestrator.fmu import FMUStepError

    S = driver.load(structure_fmu, {"pretension": -1e-3})
    try:
        assert any("pretension" in text and ">= 0" in text for status, text in S.messages if status >= 2)
        S.set("dp", 0.1)
        with pytest.raises(FMUStepError, match="discard"):
            S.step(0.0, 1.0)
    finally:
        S.close()


@pytest.mark.slow
def test_wing_lift_tends_to_the_flat_plates_as_pi2_grows(tmp_path):
    """The rectangular wing with its perimeter held (so the supports carry the prestress),
    through the FMUs at fixed Pi1: the membrane's camber, and with it the excess of CL over
    the rigid flat plate's, falls monotonically as Pi2 grows, as 1/Pi2 once the pretension
    dominates (the camber of a tensioned membrane is w ~ p / T). Measured on 6 x 6:
    CL - CL_flat = 0.0557, 0.0396, 0.00602, 0.000591 at Pi2 = 0, 1, 10, 100."""
    from dataclasses import replace

    import memwing
    from orchestrator import cli

    held = {"supports.perimeter": "xyz"}
    flat = orchestrator.run(replace(cases.get("rectangular", nc=6, ns=6), analysis="rigid"), fmu_dir=tmp_path).CL
    excess = []
    for Pi2 in (0.0, 1.0, 10.0, 100.0):
        r = orchestrator.run("rectangular", mesh=(6, 6), overrides={**held, "material.Pi2": Pi2}, fmu_dir=tmp_path)
        assert r.converged and r.case.Pi2 == pytest.approx(Pi2, rel=1e-12, abs=1e-15)
        excess.append(r.CL - flat)
    assert all(a > b > 0 for a, b in zip(excess, excess[1:])), excess
    assert excess[2] * 10 == pytest.approx(excess[3] * 100, rel=0.05)
    assert excess[3] < 1e-3 * flat
    # the command's --Pi2 is the same parameter
    out = tmp_path / "cli"
    assert cli.main(["run", "rectangular", "--mesh", "6x6", "--Pi2", "10", "--set", "supports.perimeter=xyz",
                     "--out", str(out), "--fmu-dir", str(tmp_path)]) == 0
    import json

    data = json.loads((out / "results.json").read_text())
    assert data["Pi2"] == pytest.approx(10.0, rel=1e-12)
    assert data["CL"] - flat == pytest.approx(excess[2], rel=1e-10)
