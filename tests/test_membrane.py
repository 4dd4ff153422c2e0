"""Verification of the membrane element, assembly, the Newton iteration and load stepping
(paper Sec. II.A-B, III.A)."""

import numpy as np
import pytest

from memwing import element, mesh, nondim, wrinkle
from memwing import membrane as mb
from memwing import newton, tangent_lu
from memwing.newton import NewtonSolver

E, D = 1.0e6, 1.0e-3
K_REF = 0.287  # w/c * Pi1 at nu = 0.3: the reference value of the clamped square (docs/usage.md)


def clamped_square(n, nu=0.3, **options):
    return mb.Membrane(mesh.rectangle(1.0, 1.0, n, n, y0=0.0), E, nu, D, {"perimeter": "xyz"},
                       **options)


def centre_deflection(n, Pi1, nu=0.3):
    M = clamped_square(n, nu)
    p = nondim.dynamic_pressure(Pi1, E, D, 1.0)
    history = NewtonSolver(M).load_stepping(p, n_steps=10, prestrain=1e-3)
    return M, M.u[M.mesh.node(n // 2, n // 2), 2], history


# -- 1. Paper Fig. 4a -------------------------------------------------------------------

@pytest.mark.parametrize("Pi1", [5.0, 10.0, 20.0, 40.0])
def test_clamped_square_centre_deflection_16x16(Pi1):
    M, w, _ = centre_deflection(16, Pi1)
    assert abs(w * Pi1 / K_REF - 1) < 0.03
    # The solution is taut everywhere but in a small wrinkled zone at each clamped corner,
    # where the in-plane displacement runs toward the corner faster than the deflection
    # stretches it: a feature of the continuum solution (its radius, 0.065 c, stays put
    # from 16 x 16 to 48 x 48), not of the mesh. The paper reports no wrinkling here.
    g = M.gauss_state()
    x, y = g.position[..., 0], g.position[..., 1]
    corner_distance = np.min([np.hypot(x - a, y - b) for a in (0, 1) for b in (0, 1)], axis=0)
    assert np.all(g.state[corner_distance > 0.08] == wrinkle.TAUT)
    assert g.counts()[0] / g.state.size > 0.98
    assert M.counts() == g.counts()


def test_clamped_square_refined_32x32_within_one_percent():
    _, w, _ = centre_deflection(32, 10.0)
    assert abs(w * 10.0 / K_REF - 1) < 0.01


# -- 5. Quadratic convergence of Newton at the last load step ---------------------------

def test_newton_converges_quadratically_at_last_load_step():
    _, _, h = centre_deflection(16, 10.0)
    last = np.array([r for s, r in zip(h.step, h.residual) if s == 10])
    tail = last[last > 1e-13][-3:]
    assert len(tail) == 3
    order = np.log(tail[2] / tail[1]) / np.log(tail[1] / tail[0])
    assert order > 1.8, (last, order)
    assert tail[2] < 10 * tail[1] ** 2


# -- 2. Consistent tangent --------------------------------------------------------------

def irregular_patch(n=3, seed=0):
    m = mesh.rectangle(1.0, 1.0, n, n, y0=0.0)
    rng = np.random.default_rng(seed)
    nodes = m.nodes.copy()
    inner = np.setdiff1d(np.arange(m.n_nodes), m.node_sets["perimeter"])
    nodes[inner, :2] += 0.15 / n * rng.uniform(-1, 1, (inner.size, 2))
    return m.with_nodes(nodes)


REGIMES = {"prestressed": wrinkle.TAUT, "taut": wrinkle.TAUT, "wrinkled": wrinkle.WRINKLED, "slack": wrinkle.SLACK}


def check_tangent(M, regime):
    """K_L + K_NL of M against central differences of its internal force, at a state well
    inside one regime of the wrinkle law (measured 1e-9 .. 1e-8 relative: the differences'
    truncation and rounding)."""
    g = M.gauss_state()
    assert np.all(g.state == REGIMES[regime])
    e1, e2, _ = wrinkle.principal(M.material_strain(g.strain))
    margin = {"wrinkled": -(e2 + M.nu * e1), "slack": -e1}.get(regime, e2 + M.nu * e1)
    assert margin.min() > 1e-3                          # far from the switching surfaces
    K = M.system(0.0)[0].toarray()
    Kfd = finite_difference_tangent(M)
    if regime == "slack":
        assert np.abs(K).max() == 0.0 and np.abs(Kfd).max() < 1e-12 * M.E * M.thickness
    else:
        assert np.linalg.norm(K - Kfd) / np.linalg.norm(K) < 1e-6


def finite_difference_tangent(M, h=1e-6):
    """Central differences of the internal force over every free equation: (n_eq, n_eq)."""
    u0, Kfd = M.u.copy(), np.zeros((M.n_eq, M.n_eq))
    for q in range(M.n_eq):
        du = M.expand(np.eye(M.n_eq)[q]) * h
        Kfd[:, q] = (M.internal_force(u0 + du) - M.internal_force(u0 - du)) / (2 * h)
    return Kfd


def state_with(regime, seed, **options):
    """A membrane displaced so every Gauss point lies well inside one wrinkle regime."""
    m = irregular_patch(seed=seed)
    M = mb.Membrane(m, E, 0.3, D, {"le_root": "xyz"}, extra_constraints=((m.node(3, 0), "z"), (m.node(0, 3), "z")),
                    **options)
    rng = np.random.default_rng(seed)
    X = m.nodes
    stretch = {"taut": (0.04, 0.03), "wrinkled": (0.05, -0.04), "slack": (-0.04, -0.05)}[regime]
    u = np.zeros_like(X)
    u[:, 0], u[:, 1] = stretch[0] * X[:, 0], stretch[1] * X[:, 1]
    u += 5e-4 * rng.standard_normal(X.shape)
    u[:, 2] += 0.02 * np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1])
    M.u = u
    return M


COMPILED = [pytest.param(False, id="numpy"), pytest.param(True, id="compiled", marks=pytest.mark.skipif(
    mb.compiled_kernels() is None, reason="numba does not work here"))]


@pytest.mark.parametrize("compiled", COMPILED)
@pytest.mark.parametrize("regime", ["taut", "wrinkled", "slack"])
@pytest.mark.parametrize("seed", [1, 2])
def test_tangent_matches_finite_difference_of_internal_force(regime, seed, compiled):
    """K_L + K_NL = dF/du. In wrinkled regions the material tangent is the exact
    derivative of the C_W stress (wrinkle.respond, consistent=True), not C_W itself. The
    compiled kernels' tangent against differences of their own internal force."""
    check_tangent(state_with(regime, seed, compiled=compiled), regime)


def test_paper_wrinkled_tangent_is_the_secant():
    """With consistent=False the tangent is the paper's C_W, for which S = C_W e."""
    e = np.array([0.02, -0.015, 0.01])
    r = wrinkle.respond(e[None], E, 0.3, consistent=False)
    assert r.state[0] == wrinkle.WRINKLED
    np.testing.assert_allclose(r.tangent[0] @ e, r.stress[0], rtol=1e-14)


def test_pressure_stiffness_matches_finite_difference_of_load():
    M = state_with("taut", 3)
    dp = np.linspace(0.5, 2.0, M.mesh.n_panels)
    x = M._material_state()[0]          # element nodes (ne, 4, 3)
    Kp = element.pressure_stiffness(x, dp).transpose(0, 1, 3, 2, 4).reshape(-1, 12, 12)  # rows (k, i)
    h = 1e-6
    for e in (0, 4):
        fd = np.zeros((12, 12))
        for c in range(12):
            dx = np.zeros((len(x), 12))
            dx[e, c] = h
            fd[:, c] = (element.pressure_load(x + dx.reshape(x.shape), dp)[e]
                        - element.pressure_load(x - dx.reshape(x.shape), dp)[e]) / (2 * h)
        assert np.linalg.norm(Kp[e] - fd) / np.linalg.norm(fd) < 1e-8


def test_pressure_load_sums_to_pressure_times_current_area():
    M = state_with("taut", 4)
    x = M._material_state()[0]          # element nodes (ne, 4, 3)
    R = element.pressure_load(x, np.full(len(x), 3.0)).reshape(-1, 4, 3).sum(axis=1)
    # a bilinear patch's vector area is (d1 x d2)/2 for its diagonals d1, d2
    area_vec = 0.5 * np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1])
    np.testing.assert_allclose(R, 3.0 * area_vec, rtol=1e-12, atol=1e-15)


# -- 3. Rigid-body motion and patch test ------------------------------------------------

def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_rigid_translation_and_finite_rotation_give_no_strain():
    m = irregular_patch(4, seed=5)
    m = m.with_nodes(m.nodes + np.c_[0 * m.nodes[:, :2], 0.1 * m.nodes[:, 0] ** 2])  # cambered
    M = mb.Membrane(m, E, 0.3, D, {"le_root": "xyz"})
    X = m.nodes
    for Q, c in [(np.eye(3), [0.3, -2.0, 1.5]), (rotation([1, 2, 0.5], 1.1), [0.2, 0.1, -0.4])]:
        M.u = X @ Q.T + c - X
        g = M.gauss_state()
        assert np.abs(g.strain).max() < 1e-14
        assert np.abs(g.stress).max() < 1e-14 * E
        assert np.abs(M.internal_force()).max() < 1e-14 * E * D


def test_patch_uniform_stretch_gives_exact_uniform_stress():
    m = irregular_patch(4, seed=6)
    M = mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"})
    A = np.array([[0.02, 0.004], [0.006, -0.003]])  # u = A X in plane
    M.u = np.c_[m.nodes[:, :2] @ A.T, np.zeros(m.n_nodes)]
    Fdef = np.eye(2) + A
    Eg = 0.5 * (Fdef.T @ Fdef - np.eye(2))
    g = M.gauss_state()
    R = M.geometry.frame[:, :2, :2]          # element frames (e1, e2) in the plane
    local = np.einsum("eai,ij,ebj->eab", R, Eg, R)  # the exact strain in each element's frame
    e = np.stack([local[:, 0, 0], local[:, 1, 1], 2 * local[:, 0, 1]], axis=-1)[:, None, :]
    np.testing.assert_allclose(g.strain, np.broadcast_to(e, g.strain.shape), rtol=1e-12, atol=1e-15)
    S = e @ wrinkle.taut_matrix(E, 0.3).T
    np.testing.assert_allclose(g.stress, np.broadcast_to(S, g.stress.shape), rtol=1e-11, atol=1e-9)
    assert np.abs(M.internal_force()).max() < 1e-10 * E * D  # interior nodes in equilibrium


@pytest.mark.parametrize("size", [1e-3, 1e-6, 1e-9])
def test_small_strains_have_the_relative_accuracy_of_the_displacements(size):
    # The strain comes from the displacement gradient, so a strain of 1e-9 keeps its
    # relative accuracy; as (F^T F - F0^T F0)/2, the difference of two metrics near 1, it
    # would carry an absolute rounding of eps (2e-7 of a strain of 1e-9), and that noise in
    # the internal force would hold Newton's R_U above the rounding of its solves.
    m = irregular_patch(4, seed=7)
    M = mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"})
    A = size * np.array([[2.0, 0.4], [0.6, -0.3]])
    M.u = np.c_[m.nodes[:, :2] @ A.T, np.zeros(m.n_nodes)]
    Eg = 0.5 * (A + A.T + A.T @ A)
    R = M.geometry.frame[:, :2, :2]
    local = np.einsum("eai,ij,ebj->eab", R, Eg, R)
    e = np.stack([local[:, 0, 0], local[:, 1, 1], 2 * local[:, 0, 1]], axis=-1)[:, None, :]
    np.testing.assert_allclose(M.gauss_state().strain, np.broadcast_to(e, (m.n_panels, 9, 3)),
                               rtol=1e-12, atol=1e-12 * size)


def test_collapsed_head_elements_integrate_the_triangle_area():
    m = mesh.triangle(1.0, 2.0, 4, 4)
    M = mb.Membrane(m, E, 0.5, D, {"luff": "xz", "head": "xyz", "clew": "xyz"})
    assert M.geometry.dV.sum() == pytest.approx(1.0 * D, rel=1e-12)  # area foot*luff/2 = 1
    assert np.all(M.dof_eq[m.node_sets["head"]] < 0)


# -- 4. Wrinkle law closed forms --------------------------------------------------------

@pytest.mark.parametrize("nu", [0.0, 0.3, 0.5])
def test_simple_shear_wrinkles_at_45_degrees(nu):
    gamma = 1e-3
    r = wrinkle.respond(np.array([[0.0, 0.0, gamma]]), E, nu)
    assert r.state[0] == wrinkle.WRINKLED
    s1, s2, theta = wrinkle.principal(r.stress, shear_factor=1.0)
    assert s1[0] == pytest.approx(E * gamma / 2, rel=1e-12)
    assert abs(s2[0]) < 1e-12 * E * gamma
    assert np.degrees(theta[0]) == pytest.approx(45.0, abs=1e-10)
    assert r.stress[0, 2] / gamma == pytest.approx(E / 4, rel=1e-12)  # tau / gamma


def test_simple_shear_with_prestress_wrinkles_when_tau_reaches_sigma0():
    nu, e0 = 0.3, 1e-3
    sigma0 = E * e0 / (1 - nu)
    gamma_c = 2 * e0 * (1 + nu) / (1 - nu)
    below, above = wrinkle.respond(np.array([[e0, e0, 0.999 * gamma_c], [e0, e0, 1.001 * gamma_c]]), E, nu).state
    assert (below, above) == (wrinkle.TAUT, wrinkle.WRINKLED)
    tau_c = wrinkle.respond(np.array([[e0, e0, gamma_c]]), E, nu).stress[0, 2]
    assert tau_c == pytest.approx(sigma0, rel=1e-9)


@pytest.mark.parametrize("nu", [0.0, 0.25, 0.5])
@pytest.mark.parametrize("angle", [0.0, 0.4, 1.2])
def test_uniaxial_stretch_is_taut_with_uniaxial_stress(nu, angle):
    e1 = 2e-3
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    T = R @ np.diag([e1, -nu * e1]) @ R.T
    r = wrinkle.respond(np.array([[T[0, 0], T[1, 1], 2 * T[0, 1]]]), E, nu)
    assert r.state[0] == wrinkle.TAUT
    s1, s2, _ = wrinkle.principal(r.stress, shear_factor=1.0)
    assert s1[0] == pytest.approx(E * e1, rel=1e-9)
    assert abs(s2[0]) < 1e-9 * E * e1


def test_equal_biaxial_compression_is_slack():
    r = wrinkle.respond(np.array([[-1e-3, -1e-3, 0.0]]), E, 0.3)
    assert r.state[0] == wrinkle.SLACK
    assert np.all(r.stress == 0) and np.all(r.tangent == 0)


def test_wrinkled_consistent_tangent_matches_finite_difference_of_stress():
    e = np.array([0.02, -0.015, 0.013])
    r = wrinkle.respond(e[None], E, 0.3)
    h = 1e-8
    fd = np.array([(wrinkle.respond((e + h * d)[None], E, 0.3).stress[0]
                    - wrinkle.respond((e - h * d)[None], E, 0.3).stress[0]) / (2 * h) for d in np.eye(3)]).T
    np.testing.assert_allclose(r.tangent[0], fd, rtol=1e-6, atol=1e-6 * E)


# -- Bad input --------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(E=0.0), "Young"), (dict(E=-1.0), "Young"), (dict(thickness=0.0), "thickness"),
    (dict(nu=0.6), "Poisson"), (dict(nu=-1.0), "Poisson"), (dict(nu=float("nan")), "Poisson"),
])
def test_bad_material_is_rejected(kwargs, match):
    args = dict(mesh=mesh.rectangle(1, 1, 2, 2), E=E, nu=0.3, thickness=D, constraints={"perimeter": "xyz"})
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        mb.Membrane(**args)


def test_inverted_element_is_rejected():
    m = mesh.rectangle(1, 1, 2, 2)
    nodes = m.nodes.copy()
    nodes[m.node(1, 1), 0] += 0.9  # pushes the centre node through an element edge
    with pytest.raises(ValueError, match="inverted"):
        mb.Membrane(m.with_nodes(nodes), E, 0.3, D, {"perimeter": "xyz"})


def test_unconstrained_and_singular_systems_are_named():
    m = mesh.rectangle(1, 1, 3, 3)
    with pytest.raises(ValueError, match="unconstrained.*z"):
        mb.Membrane(m, E, 0.3, D, {"perimeter": "xy"})
    M = mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"})
    S = NewtonSolver(M)
    with pytest.raises(ValueError, match=r"singular system: no stiffness at node \d+ [xyz].*prestrain"):
        S.iterate(1.0)  # flat and unstressed, no prestrain
    assert np.all(M.u == 0)
    S.iteration = 1                # later on: shrunk in its plane, every point is slack
    M.u = -0.1 * (m.nodes - m.nodes.mean(axis=0)) * np.array([1.0, 1.0, 0.0])
    assert M.counts()[2] == 81
    with pytest.raises(ValueError, match=r"no stiffness anywhere.*slack.*steps"):
        S.iterate(1.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_pressure_is_rejected(bad):
    S = NewtonSolver(clamped_square(3))
    dp = np.ones(9)
    dp[4] = bad
    with pytest.raises(ValueError, match="finite"):
        S.iterate(dp, prestrain=1e-3)


def test_non_converging_newton_raises_with_history_and_no_nan():
    M = clamped_square(6)
    with pytest.raises(newton.ConvergenceError) as err:
        NewtonSolver(M, max_iterations=4).load_stepping(1e3 * E * D, n_steps=1, prestrain=1e-3)
    assert len(err.value.history) == 4
    assert np.all(np.isfinite(M.u))


def test_scaled_prestrain_gives_the_same_equilibrium():
    """The artificial prestrain only starts the iteration: sized to the load (default) or
    fixed, the converged deflection is the same."""
    _, w_fixed, _ = centre_deflection(12, 10.0)
    M = clamped_square(12)
    S = NewtonSolver(M)
    S.load_stepping(nondim.dynamic_pressure(10.0, E, D, 1.0), n_steps=10)
    assert M.u[M.mesh.node(6, 6), 2] == pytest.approx(w_fixed, rel=1e-9)
    assert S.scaled_prestrain(1.0) == pytest.approx(newton.PRESTRAIN_SCALE * (1.0 / (E * D)) ** (2 / 3))
    with pytest.raises(ValueError, match="zero"):
        S.scaled_prestrain(0.0)


# -- modified Newton: tangent reuse near a factorization -------------------------------

def converged_square(n=12, **options):
    """The clamped square converged at every load step: (its NewtonSolver with ``options``,
    the pressure, the history)."""
    S = NewtonSolver(clamped_square(n), tol=1e-12, **options)
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)
    history = S.load_stepping(p, n_steps=10, prestrain=1e-3, converge_every_step=True)
    return S, p, history


def test_tangent_reuse_reaches_the_same_equilibrium_with_fewer_factorizations():
    full, p, h_full = converged_square()
    assert full.factorizations == len(h_full.residual)
    for reuse in (1e-6, 1e-3):
        S, _, h = converged_square(tangent_reuse=reuse)
        np.testing.assert_allclose(S.membrane.u, full.membrane.u, rtol=0, atol=1e-10 * np.abs(full.membrane.u).max())
        # measured: 47 and 37 factorizations for 58 and 62 iterations (58 in full Newton)
        assert S.factorizations < 0.85 * len(h.residual)
        assert len(h.residual) <= len(h_full.residual) + 6


def test_tangent_reuse_refactorizes_when_the_pressure_or_shape_moves():
    S, p, _ = converged_square(tangent_reuse=1e-6)
    n = S.factorizations
    S.iterate(p)                                # at equilibrium: the stored tangent serves
    assert S.factorizations == n
    S.iterate(1.01 * p)                         # 1 % more pressure: beyond 1e-6
    assert S.factorizations == n + 1
    while S.iterate(1.01 * p) > 1e-13:
        pass
    n = S.factorizations
    S.membrane.u = 0.999 * S.membrane.u         # a shape set from outside, far from the tangent's
    S.iterate(1.01 * p)
    assert S.factorizations == n + 1
    while S.iterate(1.01 * p) > 1e-13:
        pass
    n = S.factorizations
    buffer = np.full(S.membrane.mesh.n_panels, 1.01 * p)  # one pressure buffer, refilled in place
    S.iterate(buffer)
    assert S.factorizations == n
    buffer *= 1.02
    S.iterate(buffer)
    assert S.factorizations == n + 1
    with pytest.raises(ValueError, match="tangent_reuse"):
        NewtonSolver(clamped_square(4), tangent_reuse=-1.0)


def test_state_round_trip_with_a_stored_tangent_is_bit_identical():
    S, p, _ = converged_square(tangent_reuse=1e-3)
    S.iterate(1.0001 * p)                       # a new tangent, then reuse it
    state = S.get_state()
    assert state["tangent"] is not None
    first = [S.iterate(1.0001 * p) for _ in range(3)], S.membrane.u.copy(), S.factorizations
    fresh = NewtonSolver(clamped_square(12), tangent_reuse=1e-3)
    for target in (S, fresh):                   # the same instance and a new one
        target.set_state(state)
        again = [target.iterate(1.0001 * p) for _ in range(3)], target.membrane.u.copy()
        assert again[0] == first[0]
        np.testing.assert_array_equal(again[1], first[1])


# -- nodes surrounded by slack material ------------------------------------------------

def test_node_surrounded_by_slack_material_is_held_and_newton_recovers():
    """A converged clamped square with the patch around its centre node shrunk in its
    plane: every Gauss point around that node is slack, so it has no stiffness. The
    iteration holds it (U = 0) instead of failing, and Newton returns to the equilibrium."""
    M = clamped_square(8)
    S = NewtonSolver(M, tol=1e-12)
    p = nondim.dynamic_pressure(10.0, E, D, 1.0)
    S.load_stepping(p, n_steps=10, prestrain=1e-3)
    u_eq = M.u.copy()
    X, c = M.mesh.nodes, M.mesh.node(4, 4)
    near = np.flatnonzero(np.max(np.abs(X[:, :2] - X[c, :2]), axis=1) < 0.13)   # 3 x 3 nodes
    M.u[near, :2] -= 0.08 * (X[near, :2] - X[c, :2])
    g = M.gauss_state()
    around = np.any(M.mesh.quads == c, axis=1)
    assert np.all(g.state[around] == wrinkle.SLACK)
    residuals = [S.iterate(p)]
    assert S.held == 1      # the centre node's z; its x and y carry no load (the slope is 0 there)
    while residuals[-1] > 1e-13 and len(residuals) < 20:
        residuals.append(S.iterate(p))
    assert S.held == 0 and len(residuals) < 12
    np.testing.assert_allclose(M.u, u_eq, rtol=0, atol=1e-12 * np.abs(u_eq).max())


def test_load_stepping_does_not_accept_an_iteration_that_held_equations():
    class Stuck(NewtonSolver):           # converges, but only by holding three equations
        def iterate(self, dp, prestrain=0.0, relaxation=1.0):
            self.iteration, self.held = self.iteration + 1, 3
            return 0.0

    with pytest.raises(newton.ConvergenceError, match="no equilibrium, 3 equations are held"):
        Stuck(mb.Membrane(mesh.rectangle(1.0, 1.0, 2, 2, y0=0.0), E, 0.3, D, {"perimeter": "xyz"})).load_stepping(
            1.0, n_steps=1)


def test_cached_material_state_follows_in_place_changes_of_u():
    M = converged_square(6)[0].membrane
    before = M.counts(), M.internal_force().copy()
    g = M.gauss_state()
    g.stress[:] = 0.0                      # the caller's copy, not the cache
    np.testing.assert_array_equal(M.internal_force(), before[1])
    M.u[:, :2] *= -1.0                     # in place: compressed in its plane, all slack
    assert M.counts() != before[0] and M.counts()[2] > 0
    assert not np.array_equal(M.internal_force(), before[1])


def test_bad_constraints_and_inputs_are_named():
    m = mesh.rectangle(1.0, 1.0, 4, 4, y0=0.0)
    with pytest.raises(ValueError, match="unknown node set 'lead'.*leading_edge"):
        mb.Membrane(m, E, 0.3, D, {"lead": "xyz"})
    for nodes in ([25], [-1], [1.5]):       # out of range, negative (never wrapped), not an index
        with pytest.raises(ValueError, match="node indices 0..24"):
            mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"}, extra_constraints=((nodes, "z"),))
    M = mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"})
    with pytest.raises(ValueError, match="5 values for a lattice of 16 panels"):
        NewtonSolver(M).iterate(np.ones(5))
    with pytest.raises(ValueError, match=r"shape \(25, 3\)"):
        M.u = np.zeros((24, 3))
    with pytest.raises(ValueError, match="lacks"):
        NewtonSolver(M).set_state({"u": np.zeros((25, 3))})
    with pytest.raises(ValueError, match="nothing to solve"):
        mb.Membrane(mesh.rectangle(1.0, 1.0, 1, 1, y0=0.0), E, 0.3, D, {"perimeter": "xyz"})


def test_a_mechanism_is_named_before_newton_wanders_along_it():
    """Held at one corner only, the membrane can rotate freely: named at the first iteration."""
    M = mb.Membrane(mesh.rectangle(1.0, 1.0, 4, 4, y0=0.0), E, 0.3, D, {"le_root": "xyz"})
    S = NewtonSolver(M)
    with pytest.raises(ValueError, match=r"3 rigid-body motions free .*rotation about the axis along . through \(0, 0, 0\) m"):
        S.iterate(100.0, prestrain=1e-3)
    assert S.iteration == 0 and not M.u.any()


@pytest.mark.parametrize("supports, motion", [
    ({"leading_edge": "xyz"}, r"a rigid-body motion free .*rotation about the axis along y through \(0, 1, 0\) m"),
    ({"root": "xyz"}, r"rotation about the axis along x through \(0.5, 0, 0\) m"),
    ({"le_root": "xyz", "te_root": "xyz"}, r"rotation about the axis along x through \(0.5, 0, 0\) m"),
    ({"leading_edge": "xz", "te_root": "y"}, r"rotation about the axis along y through \(0, 1, 0\) m"),
])
def test_the_free_rigid_motion_is_named_by_its_axis(supports, motion):
    """A hinge line is named as the axis it is, not as the centroid's largest component."""
    M = mb.Membrane(mesh.rectangle(1.0, 2.0, 4, 4, y0=0.0), E, 0.3, D, supports)
    with pytest.raises(ValueError, match=motion):
        M.check_supports()


def test_a_crushed_sliver_is_explained():
    """A stuck Newton iteration that would fold a wrinkled sliver says why (a spacing
    clustered at a free edge makes such slivers); a taut or a stocky panel gets no note."""
    m = mesh.rectangle(1.0, 1.0, 8, 3, chordwise="cosine", y0=0.0)     # edge panels 0.038 by 0.33
    M = mb.Membrane(m, E, 0.3, D, {"perimeter": "xyz"})
    u = np.zeros((m.n_nodes, 3))
    u[:, 1] = 0.05 * m.nodes[:, 1]             # stretched along y
    u[:, 0] = -0.05 * m.nodes[:, 0]            # and contracted across: wrinkled
    M.u = u
    assert (M.gauss_state().state == wrinkle.WRINKLED).all()
    assert "times longer than wide and 9 of its 9 Gauss points are wrinkled" in newton._sliver_note(M, 0, 1)
    assert newton._sliver_note(M, 4, 1) == ""          # the middle panel is not a sliver
    M.u = np.stack([0.05 * m.nodes[:, 0], 0.05 * m.nodes[:, 1], 0 * m.nodes[:, 0]], axis=1)
    assert newton._sliver_note(M, 0, 1) == ""          # taut


# -- compiled element kernels (memwing.element_compiled) --------------------------------

needs_kernels = pytest.mark.skipif(mb.compiled_kernels() is None, reason="numba does not work here")


def mixed_state(seed=7, **options):
    """A cambered, irregular 6 x 6 patch stretched so that its Gauss points are taut,
    wrinkled and slack (options go to the Membrane, e.g. a pretension)."""
    m = irregular_patch(6, seed=seed)
    M = mb.Membrane(m, E, 0.3, D, {"le_root": "xyz"}, **options)
    X = m.nodes
    u = np.zeros_like(X)
    u[:, 0] = 0.05 * X[:, 0] * (X[:, 1] - 0.4)
    u[:, 1] = 0.04 * X[:, 1] * (0.5 - X[:, 0])
    u[:, 2] = 0.05 * np.sin(np.pi * X[:, 0]) * np.sin(2 * np.pi * X[:, 1])
    M.u = u + 1e-3 * np.random.default_rng(seed).standard_normal(X.shape)
    return M


@needs_kernels
@pytest.mark.parametrize("consistent", [True, False])
def test_compiled_kernels_equal_the_numpy_routines(consistent):
    """Every compiled routine against its NumPy twin on a state with all three regimes:
    the same states bit for bit, the same arrays to rounding (measured 1e-16 .. 4e-16 of
    the largest entry)."""
    kernels = mb.compiled_kernels()
    M = mixed_state(consistent=consistent, compiled=False)
    geo = M.geometry
    ue = M.u[M.mesh.quads]
    x = M.mesh.nodes[M.mesh.quads] + ue
    F, e = element.strain(ue, geo)
    Fc, ec = kernels.strain(ue, geo)
    close = lambda a, b: np.abs(a - b).max() <= 1e-14 * np.abs(b).max()   # noqa: E731
    assert close(Fc, F) and close(ec, e)
    r, rc = wrinkle.respond(e, E, 0.3, consistent), kernels.respond(e, E, 0.3, consistent)
    assert np.array_equal(rc.state, r.state) and set(np.unique(r.state)) == {0, 1, 2}
    assert close(rc.stress, r.stress) and close(rc.tangent, r.tangent)
    assert close(kernels.internal_force(F, r.stress, geo), element.internal_force(F, r.stress, geo))
    assert close(kernels.tangent_stiffness(F, r.stress, r.tangent, geo),
                 element.tangent_stiffness(F, r.stress, r.tangent, geo))
    dp = np.linspace(-1.0, 2.0, M.mesh.n_panels)
    assert close(kernels.pressure_load(x, dp), element.pressure_load(x, dp))
    assert close(kernels.pressure_stiffness(x, dp), element.pressure_stiffness(x, dp))


@needs_kernels
def test_compiled_membrane_takes_the_same_newton_path():
    """A load-stepped clamped square and a pretensioned, prestrained system give the same
    numbers either way, to rounding."""
    states = []
    for compiled in (False, True):
        M = clamped_square(8, compiled=compiled)
        h = NewtonSolver(M).load_stepping(20.0, n_steps=4, prestrain=1e-3)
        P = mixed_state(pretension=1e-3, compiled=compiled)
        states.append((M.u, np.array(h.residual), P.system(0.7, prestrain=2e-3)[0].toarray(), P.out_of_balance(0.7)))
    for a, b in zip(*states):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max())


@needs_kernels
def test_compiled_wrappers_check_their_input():
    """numba checks no bounds: the wrappers broadcast dp as NumPy does and refuse arrays of
    another element count; a NaN strain stays NaN (no fast-math 'no NaN'), a compiled
    membrane pickles."""
    import pickle

    kernels = mb.compiled_kernels()
    M = mixed_state(compiled=True)
    x = M._material_state()[0]
    full = np.full(len(x), 0.8)
    for dp in (0.8, np.array([0.8])):
        np.testing.assert_array_equal(kernels.pressure_load(x, dp), kernels.pressure_load(x, full))
        np.testing.assert_array_equal(kernels.pressure_stiffness(x, dp), kernels.pressure_stiffness(x, full))
    with pytest.raises(ValueError):
        kernels.pressure_load(x, np.ones(len(x) + 1))
    with pytest.raises(ValueError, match="ue must have shape"):
        kernels.strain(np.ones((len(x) + 5, 4, 3)), M.geometry)
    F, e = kernels.strain(M.u[M.mesh.quads], M.geometry)
    r = kernels.respond(e, E, 0.3)
    with pytest.raises(ValueError, match="S must have shape"):
        kernels.internal_force(F, r.stress[:-1], M.geometry)
    with pytest.raises(ValueError, match="D must have shape"):
        kernels.tangent_stiffness(F, r.stress, r.tangent[:, :3], M.geometry)
    bad = np.array([[np.nan, 0.0, 0.0]])
    got, numpy = kernels.respond(bad, E, 0.3), wrinkle.respond(bad, E, 0.3)
    assert got.state[0] == numpy.state[0] == wrinkle.TAUT and np.isnan(got.stress[0, :2]).all()
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(M)).internal_force(), M.internal_force())


def test_compiled_option_and_default_size_rule():
    small = clamped_square(4)
    assert small.kernels is mb.NUMPY_KERNELS            # below memwing.compiled.COMPILED_FROM
    assert clamped_square(4, compiled=False).kernels is mb.NUMPY_KERNELS
    with pytest.raises(TypeError, match="compiled must be None, True or False"):
        clamped_square(4, compiled=1)
    big = clamped_square(24)                             # 576 elements
    assert big.kernels is (mb.compiled_kernels() or mb.NUMPY_KERNELS)


def test_compiled_element_kernels_run_where_numba_is_installed():
    """Where numba is installed the kernels must work (a fallback would skip their tests)."""
    import importlib.util

    from memwing.compiled import unavailable

    if importlib.util.find_spec("numba") is None:
        pytest.skip("numba is not installed")
    assert mb.compiled_kernels() is not None, unavailable("element_compiled")


def test_element_kernels_without_numba(monkeypatch):
    """Without numba the NumPy routines run, and asking for the compiled ones says why."""
    import sys

    import memwing.compiled

    monkeypatch.setattr(memwing.compiled, "UNAVAILABLE", {})
    monkeypatch.setitem(sys.modules, "numba", None)      # import numba: ModuleNotFoundError
    monkeypatch.delitem(sys.modules, "memwing.element_compiled", raising=False)
    monkeypatch.delattr(memwing, "element_compiled", raising=False)
    monkeypatch.setattr(mb, "compiled_kernels", mb.compiled_kernels.__wrapped__)
    assert clamped_square(32).kernels is mb.NUMPY_KERNELS
    with pytest.raises(ImportError, match="numba is not installed"):
        clamped_square(4, compiled=True)


def _tangent(n):
    """A clamped square's NewtonSolver after its first iteration, the pressure, the tangent."""
    M = clamped_square(n)
    S = NewtonSolver(M)
    dp = np.full(M.mesh.n_panels, nondim.dynamic_pressure(10.0, E, D, 1.0))
    S.iterate(dp, prestrain=1e-3)
    return S, dp, M.system(dp)[0]


def _lu_entries(K, order):
    lu = tangent_lu._splu(order.matrix(K), "NATURAL")
    return lu.L.nnz + lu.U.nnz


def test_a_symmetric_order_permutes_rows_and_columns_alike():
    _, _, K = _tangent(4)
    p = np.random.default_rng(0).permutation(K.shape[0])        # old -> new
    order = tangent_lu._SymmetricOrder(K, p)
    np.testing.assert_array_equal(order.new_to_old[p], np.arange(K.shape[0]))
    np.testing.assert_array_equal(order.matrix(K).toarray(), K.toarray()[order.new_to_old][:, order.new_to_old])


@pytest.mark.parametrize("n, kept", [(8, "minimum degree"), (16, "nested dissection")])
def test_the_tangent_is_factorized_in_the_order_with_the_smaller_lu(n, kept):
    """Minimum degree (SuperLU's) against METIS's nested dissection: the membrane keeps the
    order whose LU of its own tangent has fewer entries, both choices taken here."""
    S, _, K = _tangent(n)
    dissection = tangent_lu.nested_dissection(K)
    assert dissection is not None and tangent_lu.metis_version()     # pymetis is a dependency
    np.testing.assert_array_equal(np.sort(dissection), np.arange(K.shape[0]))
    orders = {"minimum degree": tangent_lu._splu(K, "MMD_AT_PLUS_A").perm_c, "nested dissection": dissection}
    fills = {name: _lu_entries(K, tangent_lu._SymmetricOrder(K, p)) for name, p in orders.items()}
    assert fills[kept] == min(fills.values()) < max(fills.values())
    np.testing.assert_array_equal(S.lu.order.old_to_new, orders[kept])
    assert _lu_entries(K, S.lu.order) == fills[kept]


def test_the_order_changes_the_newton_path_only_by_rounding(monkeypatch):
    """The same iterations in SuperLU's minimum-degree order (no pymetis) and in nested
    dissection (16x16): the displacements agree to rounding."""
    S, dp, _ = _tangent(16)
    monkeypatch.setattr(tangent_lu, "nested_dissection", lambda K: None)
    T, _, _ = _tangent(16)
    assert not np.array_equal(S.lu.order.old_to_new, T.lu.order.old_to_new)
    for _ in range(4):
        S.iterate(dp)
        T.iterate(dp)
    np.testing.assert_allclose(S.membrane.u, T.membrane.u, rtol=0, atol=1e-12 * np.abs(T.membrane.u).max())


def test_without_pymetis_the_order_is_minimum_degree(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pymetis", None)     # import pymetis: ImportError
    S, _, K = _tangent(16)
    assert tangent_lu.nested_dissection(K) is None and tangent_lu.metis_version() is None
    np.testing.assert_array_equal(S.lu.order.old_to_new, tangent_lu._splu(K, "MMD_AT_PLUS_A").perm_c)
