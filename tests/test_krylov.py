"""GMRES with a right preconditioner (memwing.krylov) against direct solves."""

import numpy as np
import pytest
import scipy.linalg

from memwing.krylov import gmres


def system(n=60, seed=0):
    rng = np.random.default_rng(seed)
    a = np.eye(n) * n + rng.normal(size=(n, n)) * np.sqrt(n)
    return a, rng.normal(size=n)


def test_exact_preconditioner_takes_no_iteration():
    a, b = system()
    lu = scipy.linalg.lu_factor(a)
    x, iterations, converged = gmres(a.__matmul__, lambda v: scipy.linalg.lu_solve(lu, v), b, 1e-12, 10)
    assert converged and iterations == 0
    np.testing.assert_allclose(a @ x, b, rtol=0, atol=1e-12 * np.linalg.norm(b))


@pytest.mark.parametrize("perturbation", [1e-3, 1e-2, 1e-1])
def test_nearby_preconditioner_converges_to_the_tolerance(perturbation):
    """Preconditioned by the LU of a perturbed matrix, the iterations grow with the
    perturbation and the true residual meets the tolerance."""
    a, b = system(seed=1)
    m = a + perturbation * np.random.default_rng(2).normal(size=a.shape) * np.abs(a).max()
    lu = scipy.linalg.lu_factor(m)
    x, iterations, converged = gmres(a.__matmul__, lambda v: scipy.linalg.lu_solve(lu, v), b, 1e-13, 60)
    assert converged and 0 < iterations < 60
    assert np.linalg.norm(b - a @ x) <= 1e-13 * np.linalg.norm(b)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10)


def test_without_preconditioner_full_space_is_exact_and_a_short_limit_is_reported():
    a, b = system(n=20, seed=3)
    x, iterations, converged = gmres(a.__matmul__, lambda v: v.copy(), b, 1e-12, 20)
    assert converged and iterations <= 20
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9)
    _, iterations, converged = gmres(a.__matmul__, lambda v: v.copy(), b, 1e-12, 2)
    assert not converged and iterations == 2


def test_a_guess_saves_the_iterations_its_accuracy_is_worth():
    """Started from a guess with relative error e the iteration needs to reduce the residual
    only by rtol / e: fewer iterations, the same tolerance; the solution itself takes none."""
    a, b = system(seed=4)
    m = a + 0.05 * np.random.default_rng(5).normal(size=a.shape) * np.abs(a).max()
    lu = scipy.linalg.lu_factor(m)
    precondition = lambda v: scipy.linalg.lu_solve(lu, v)   # noqa: E731
    exact = np.linalg.solve(a, b)
    _, cold, converged = gmres(a.__matmul__, precondition, b, 1e-13, 60)
    assert converged
    noise = np.random.default_rng(6).normal(size=b.size) * np.linalg.norm(exact) / np.sqrt(b.size)
    counts = []
    for error in (1e-3, 1e-7):
        x, n, converged = gmres(a.__matmul__, precondition, b, 1e-13, 60, guess=exact + error * noise)
        assert converged and np.linalg.norm(b - a @ x) <= 1e-13 * np.linalg.norm(b)
        counts.append(n)
    assert cold > counts[0] > counts[1]
    _, n, converged = gmres(a.__matmul__, precondition, b, 1e-13, 60, guess=exact)
    assert converged and n == 0


def test_a_guess_worse_than_zero_is_not_taken():
    a, b = system(seed=7)
    m = a + 0.05 * np.random.default_rng(8).normal(size=a.shape) * np.abs(a).max()
    lu = scipy.linalg.lu_factor(m)
    precondition = lambda v: scipy.linalg.lu_solve(lu, v)   # noqa: E731
    cold = gmres(a.__matmul__, precondition, b, 1e-13, 60)
    wrong = gmres(a.__matmul__, precondition, b, 1e-13, 60, guess=-10 * np.linalg.solve(a, b))
    assert wrong[1] == cold[1] and np.array_equal(wrong[0], cold[0])
