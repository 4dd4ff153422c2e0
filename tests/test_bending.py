"""The film's bending stiffness (memwing.bending): plate solutions, patch tests, the tangent
of a membrane that has it, and the option through case files and the FMU."""

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import orchestrator
from memwing import cases, mesh
from memwing import membrane as mb
from memwing.newton import NewtonSolver
from memwing.bending import bending_matrix, film_stiffness
from memwing.richardson import richardson

# Simply supported square plate of side a under uniform q, nu = 0.3: w_max = alpha q a^4 / D,
# alpha = 0.00406235 (Navier's double series; Timoshenko & Woinowsky-Krieger, Table 8)
NAVIER_ALPHA = 0.00406235


def square(n):
    return mesh.rectangle(1.0, 1.0, n, n, y0=0.0)


def plate_deflection(m, D=1.0, nu=0.3, q=1.0):
    """Centre deflection of the plate on ``m`` simply supported on its perimeter."""
    K, _ = bending_matrix(m.nodes, m.quads, D, nu)
    area = 0.5 * np.linalg.norm(mesh.panel_normals(m.grid()), axis=-1).ravel()
    f = np.bincount(m.quads.ravel(), weights=np.repeat(q * area / 4, 4), minlength=m.n_nodes)
    free = np.setdiff1d(np.arange(m.n_nodes), m.node_sets["perimeter"])
    w = np.zeros(m.n_nodes)
    w[free] = spla.spsolve(K[free][:, free].tocsc(), f[free])
    return w[m.node(m.nc // 2, m.ns // 2)]


def test_simply_supported_plate_converges_to_navier():
    """Measured: 7.7 %, 3.3 %, 1.5 % high at 16, 32, 64 (the one-sided gradient recovery
    along the edges makes it first order, observed 1.27); extrapolated within 0.2 %."""
    n = (16, 32, 64)
    w = [plate_deflection(square(k)) / NAVIER_ALPHA for k in n]
    assert w[0] > w[1] > w[2] > 1.0
    assert w[2] - 1.0 < 0.025
    ex = richardson([1 / k for k in n], w)
    assert 1.0 < ex.order < 1.6
    assert not ex.oscillatory and ex.extrapolated == pytest.approx(1.0, abs=5e-3)


@pytest.mark.parametrize("lattice", ["skewed", "sail"])
def test_linear_deflection_has_no_bending_energy(lattice):
    """Patch test: a plane w = a + b x + c y is unbent on any lattice, a degenerate head and
    uneven spacing included."""
    m = mesh.triangle(1.0, 2.0, 8, 8, chordwise="cosine") if lattice == "sail" else square(5)
    if lattice == "skewed":
        rng = np.random.default_rng(3)
        inner = np.setdiff1d(np.arange(m.n_nodes), m.node_sets["perimeter"])
        m.nodes[inner, :2] += 0.03 * rng.uniform(-1, 1, (inner.size, 2))
    K, normal = bending_matrix(m.nodes, m.quads, 2.5, 0.4)
    np.testing.assert_allclose(normal, [0, 0, 1])
    w = 0.3 + 0.7 * m.nodes[:, 0] - 0.2 * m.nodes[:, 1]
    assert np.abs(K @ w).max() < 1e-12 * abs(K).max()
    assert abs(K - K.T).max() < 1e-12 * abs(K).max()


@pytest.mark.parametrize("lattice", ["square", "sail", "strip", "tall"])
def test_only_plane_deflections_are_free(lattice):
    """The energy's kernel is the three plane deflections and nothing else: the panel-scale
    checkerboard and sawtooth, which the recovered gradients do not see, get their energy
    from the stabilization."""
    m = {"square": square(8), "sail": mesh.triangle(1.0, 2.0, 8, 8, chordwise="cosine"),
         "strip": mesh.rectangle(1.0, 2.0, 1, 8), "tall": mesh.rectangle(1.0, 1.0, 5, 17)}[lattice]
    K, _ = bending_matrix(m.nodes, m.quads, 1.0, 0.3)
    rep = m.representative
    keep = np.unique(rep)                      # coincident nodes move as one
    S = np.zeros((m.n_nodes, len(keep)))
    S[np.arange(m.n_nodes), np.searchsorted(keep, rep)] = 1.0
    values = np.linalg.eigvalsh(S.T @ K.toarray() @ S)
    assert np.count_nonzero(np.abs(values) < 1e-9 * values.max()) == 3


def test_panel_scale_deflections_get_their_second_differences():
    """Inside a uniform 16 x 16 lattice (h = 1/16): the sawtooth (-1)^i has the energy of
    its second differences, D/2 (4/h^2)^2 a unit area (measured 518k against 524k); the
    checkerboard (-1)^(i+j) that of its twist and curvatures, D/2 (64 - 32 (1 - nu)) / h^4
    (1.47M against 1.36M)."""
    n, nu = 16, 0.3
    m = square(n)
    K, _ = bending_matrix(m.nodes, m.quads, 1.0, nu)
    g = m.grid()
    i, j = np.rint(g[..., 0] * n).astype(int), np.rint(g[..., 1] * n).astype(int)
    inner = ((i > 1) & (i < n - 1) & (j > 1) & (j < n - 1)).ravel()
    for w, expected in ((-1.0) ** i, 0.5 * 16 * n**4), ((-1.0) ** (i + j), 0.5 * (64 - 32 * (1 - nu)) * n**4):
        w = w.ravel()
        density = 0.5 * (w * (K @ w))[inner].sum() / (inner.sum() / n**2)
        assert density == pytest.approx(expected, rel=0.1)


def test_constant_curvature_is_exact_inside_a_uniform_lattice():
    """w = x^2 / 2 + x y: constant curvatures (1, 0, 2); the energy density D/2 kappa^T C kappa
    is exact on elements three rows from the edges (the stabilization's stencil reaches one
    row further than the recovery's), and the moments are uniform, so interior nodes carry
    no force."""
    m = square(16)
    D, nu = 1.0, 0.3
    K, _ = bending_matrix(m.nodes, m.quads, D, nu)
    x, y = m.nodes[:, 0], m.nodes[:, 1]
    w = 0.5 * x**2 + x * y
    g = m.grid()
    deep = (g[..., 0] > 0.25) & (g[..., 0] < 0.75) & (g[..., 1] > 0.25) & (g[..., 1] < 0.75)
    assert np.abs((K @ w)[deep.ravel()]).max() < 1e-10
    kappa = np.array([1.0, 0.0, 2.0])
    C = D * np.array([[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu) / 2]])
    exact = 0.5 * kappa @ C @ kappa            # per unit area
    assert 0.5 * w @ K @ w == pytest.approx(exact, rel=0.2)   # the edge rows are first order


def test_a_curved_reference_is_refused():
    m = mesh.rectangle(1.0, 1.0, 4, 4, camber=lambda t, y: 0.05 * np.sin(np.pi * t))
    with pytest.raises(ValueError, match="flat initial membrane"):
        bending_matrix(m.nodes, m.quads, 1.0, 0.3)


def test_membrane_tangent_with_bending_matches_finite_differences():
    m = square(3)
    M = mb.Membrane(m, 1.0e6, 0.3, 1e-3, {"perimeter": "xyz"}, bending=0.7)
    rng = np.random.default_rng(0)
    u = np.zeros((m.n_nodes, 3))
    u[:, 0], u[:, 1] = 0.04 * m.nodes[:, 0], 0.03 * m.nodes[:, 1]      # taut
    u[:, 2] = 0.02 * np.sin(np.pi * m.nodes[:, 0]) * np.sin(np.pi * m.nodes[:, 1])
    u += 1e-4 * rng.standard_normal(u.shape)
    M.start_from(u)
    K = M.system(0.0)[0].toarray()
    h, Kfd = 1e-6, np.zeros_like(K)
    for q in range(M.n_eq):
        du = M.expand(np.eye(M.n_eq)[q]) * h
        Kfd[:, q] = (M.internal_force(M.u + du) - M.internal_force(M.u - du)) / (2 * h)
    assert np.linalg.norm(K - Kfd) / np.linalg.norm(K) < 1e-6
    plain = mb.Membrane(m, 1.0e6, 0.3, 1e-3, {"perimeter": "xyz"})
    plain.start_from(u)
    K_b = K - plain.system(0.0)[0].toarray()             # the bending part alone: constant, z only
    z = M.dof_eq[:, 2][M.dof_eq[:, 2] >= 0]
    assert np.abs(np.delete(np.delete(K_b, z, 0), z, 1)).max() == 0.0
    assert np.abs(K_b).max() > 0.0


def test_bending_membrane_equilibrium_under_pressure():
    """A clamped plate-membrane under a small pressure: with bending it deflects less, and
    the Newton iteration converges to the same state from the modified start."""
    m = square(8)
    out = {}
    for D_b in (0.0, 5.0):
        M = mb.Membrane(m, 1.0e6, 0.3, 1e-3, {"perimeter": "xyz"}, bending=D_b)
        result = NewtonSolver(M).load_stepping(10.0, n_steps=4)    # raises if it does not converge
        assert result.residual[-1] < 1e-10
        out[D_b] = M.u[m.node(4, 4), 2]
    assert 0 < out[5.0] < out[0.0]


@pytest.mark.skipif(np.finfo(np.longdouble).eps >= np.finfo(float).eps,
                    reason="this platform's long double is a double")
def test_newton_with_bending_converges_below_the_double_precision_plate_rounding():
    """The 32x32 sail with bending under a fixed uniform pressure, exact Newton: R_U falls
    to the rounding of the solves (1e-15). Summed in double precision, the plate force's
    fourth differences held it near 1e-13 (1e-11 at 50x50, 1e-9 at 100x100)."""
    case = cases.get("sail", nc=32, ns=32, bending=True)
    S = NewtonSolver(case.membrane())
    dp = np.full(case.mesh.n_panels, 0.3 * case.q)
    residuals = []
    for k in range(70):
        residuals.append(S.iterate(dp, prestrain=S.first_prestrain(dp), relaxation=0.5 if k < 4 else 1.0))
        if residuals[-1] < 1e-14:
            break
    assert min(residuals) < 1e-14, residuals[-6:]


def test_case_option_and_fmu_parameter(tmp_path):
    case = cases.get("sail", nc=4, ns=4, bending=True)
    assert case.bending_stiffness == pytest.approx(film_stiffness(case.E, case.nu, case.thickness))
    assert case.bending_stiffness == pytest.approx(1e9 * 2e-4**3 / (12 * 0.75))
    assert cases.get("sail", nc=4, ns=4).bending_stiffness == 0.0
    assert case.membrane().bending == case.bending_stiffness
    assert cases.fmu_parameters(case, "MembraneStructure")["bending_stiffness"] == case.bending_stiffness
    with pytest.raises(ValueError, match="'bending' in \\[material\\] must be a bool"):
        cases.get("sail", nc=4, ns=4, bending=1)


@pytest.mark.slow
def test_sail_with_bending_through_the_fmus(tmp_path):
    """The 12 x 12 sail with the film's bending stiffness converges through the FMUs in fewer
    implicit iterations than the pure membrane (measured 11 against 17; CL 1.0311 against 1.0426)."""
    plain = orchestrator.run("sail", mesh=(12, 12), fmu_dir=tmp_path)
    bent = orchestrator.run("sail", mesh=(12, 12), fmu_dir=tmp_path, overrides={"material.bending": True})
    assert plain.converged and bent.converged
    assert bent.n_implicit_iterations < plain.n_implicit_iterations
    assert bent.summary()["bending_stiffness"] > 0 and plain.summary()["bending_stiffness"] == 0
    assert abs(bent.CL - plain.CL) < 0.03


def test_a_slow_membrane_coupling_points_to_bending(tmp_path, monkeypatch):
    """Above SLOW_COUPLING implicit iterations a pure-membrane run says that bending would keep
    them low (here with the threshold lowered so that the 8x8 sail, 12 iterations, is slow)."""
    from orchestrator import api

    monkeypatch.setattr(api, "SLOW_COUPLING", 5)
    plain = orchestrator.run("sail", mesh=(8, 8), fmu_dir=tmp_path)
    assert any("--bending" in note for note in plain.notes)
    bent = orchestrator.run("sail", mesh=(8, 8), fmu_dir=tmp_path, overrides={"material.bending": True})
    assert not any("--bending" in note for note in bent.notes)


def test_bending_takes_a_stiffness_or_is_refused():
    m = square(3)
    for bad in (True, "1e-3", None, -1.0, float("nan")):
        with pytest.raises(ValueError, match="bending stiffness must be a finite number >= 0 in N m"):
            mb.Membrane(m, 1.0e6, 0.3, 1e-3, {"perimeter": "xyz"}, bending=bad)
    with pytest.raises(ValueError, match="a rigid analysis has no membrane"):
        cases.get("elliptic", bending=True)
