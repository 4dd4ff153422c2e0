"""The interface accelerators on a linear fixed point x = G x + b (closed-form answer)."""

import numpy as np
import pytest

from memwing import acceleration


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


def test_iqn_ils_trust_radius_keeps_the_direction_and_still_converges():
    """max_step caps |x_next - x| along the quasi-Newton direction, reports the scale as
    its factor, and the limited iteration still finds the fixed point (here with
    eigenvalues up to 3, where plain or relaxed iteration diverges)."""
    G, b, exact = problem(spread=(-0.5, 3.0), seed=3)
    radius = 0.02 * np.linalg.norm(exact)
    free, limited = acceleration.IQNILS(0.3), acceleration.make("iqn-ils", 0.3, max_step=radius)
    x, limited_steps = np.zeros(len(b)), 0
    for _ in range(6):
        candidate = G @ x + b
        step_free = free(x, candidate) - x
        step = limited(x, candidate) - x
        assert np.linalg.norm(step) <= radius * (1 + 1e-12) or limited.factor == 0.3
        assert step @ step_free == pytest.approx(np.linalg.norm(step) * np.linalg.norm(step_free), rel=1e-12)
        if limited.factor not in (None, 0.3):
            limited_steps += 1
            assert limited.factor == pytest.approx(np.linalg.norm(step) / np.linalg.norm(step_free), rel=1e-12)
        x = x + step
    assert limited_steps > 0
    x, k = iterate(acceleration.make("iqn-ils", 0.3, max_step=radius), G, b)
    assert k is not None and np.allclose(x, exact, atol=1e-9)
    with pytest.raises(ValueError, match="max_step"):
        acceleration.IQNILS(0.3, max_step=0.0)
