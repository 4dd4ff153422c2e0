"""The interface accelerators on a linear fixed point x = G x + b (closed-form answer)."""

import numpy as np
import pytest

from orchestrator import acceleration


def problem(n=20, spread=(-1.5, 0.3), seed=0):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    G = Q @ np.diag(np.linspace(*spread, n)) @ Q.T
    b = rng.standard_normal(n)
    return G, b, np.linalg.solve(np.eye(n) - G, b)


def iterate(acc, G, b, max_iterations=400, tol=1e-10):
    x = np.zeros(len(b))
    for k in range(1, max_iterations + 1):
        candidate = G @ x + b
        if np.linalg.norm(candidate - x) < tol:
            return x, k
        x = acc(x, candidate)
        if not np.all(np.isfinite(x)) or np.linalg.norm(x) > 1e12:
            return x, None
    return x, None


def test_plain_iteration_diverges_where_relaxation_converges():
    G, b, exact = problem()  # an eigenvalue -1.5: plain iteration diverges
    assert iterate(acceleration.Constant(1.0), G, b)[1] is None
    x, k_const = iterate(acceleration.Constant(0.3), G, b)
    assert k_const is not None and np.allclose(x, exact, atol=1e-9)
    x, k_aitken = iterate(acceleration.Aitken(0.3), G, b)
    assert np.allclose(x, exact, atol=1e-9) and k_aitken < k_const
    x, k_iqn = iterate(acceleration.IQNILS(0.3), G, b)
    # on a linear map of dimension n, IQN-ILS is exact after at most n + 1 iterations
    assert np.allclose(x, exact, atol=1e-9) and k_iqn <= len(b) + 2


def test_reset_forgets_the_previous_sequence():
    G, b, exact = problem(seed=1)
    acc = acceleration.IQNILS(0.3)
    iterate(acc, G, b)
    acc.reset()
    G2, b2, exact2 = problem(seed=2)
    x, k = iterate(acc, G2, b2)
    assert k is not None and np.allclose(x, exact2, atol=1e-9)


@pytest.mark.parametrize("name, omega", [("constant", 0.0), ("aitken", 1.5), ("bogus", 0.5)])
def test_bad_relaxation_options(name, omega):
    with pytest.raises(ValueError):
        acceleration.make(name, omega)
