"""GMRES with a right preconditioner, for the lattice's system at a new geometry
preconditioned by the LU of an earlier one (Saad, *Iterative Methods for Sparse Linear
Systems*, 2nd ed., Alg. 9.5).

With M ~ A the iteration minimizes |b - A x| over x = x0 + M^-1 K_k, K_k the Krylov space of
A M^-1 and the residual r0 of x0 = g + M^-1 (b - A g), one preconditioned Richardson step
from a guess g (0 if none is given, or if g's residual is no smaller than 0's: x0 = M^-1 b).
Arnoldi by classical Gram–Schmidt applied twice (orthogonal to working precision, and two
matrix products per step instead of k vector operations), the least-squares problem by
Givens rotations; the answer is accepted on its true residual, not the recurrence's
estimate.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg


def gmres(matvec, precondition, b: np.ndarray, rtol: float, max_iterations: int, guess=None):
    """x with |b - A x| <= rtol |b|, A x = ``matvec(x)``, M^-1 v = ``precondition(v)``:
    (x, iterations, converged). ``guess``: an estimate of x (e.g. the solution of a nearby
    system), which saves the iterations its accuracy is worth. Not converged after
    ``max_iterations`` (no restart: a preconditioner that needs more is of too different a
    matrix) returns the best x found."""
    b = np.asarray(b, dtype=float)
    b_norm = np.linalg.norm(b)
    target = rtol * b_norm
    r_guess = None if guess is None else b - matvec(guess)
    if r_guess is not None and np.linalg.norm(r_guess) < b_norm:
        x0 = guess + precondition(r_guess)
    else:                  # no guess, or none better than 0
        x0 = precondition(b)
    r = b - matvec(x0)
    beta = np.linalg.norm(r)
    if beta <= target:
        return x0, 0, True
    m = int(max_iterations)
    basis, directions = np.zeros((m + 1, len(b))), np.zeros((m, len(b)))
    h = np.zeros((m + 1, m))
    cs, sn = np.zeros(m), np.zeros(m)
    g = np.zeros(m + 1)
    basis[0], g[0] = r / beta, beta
    n = 0
    for k in range(m):
        directions[k] = precondition(basis[k])
        w = matvec(directions[k])
        for _ in range(2):
            c = basis[: k + 1] @ w
            w -= c @ basis[: k + 1]
            h[: k + 1, k] += c
        h[k + 1, k] = np.linalg.norm(w)
        if h[k + 1, k] > 0:
            basis[k + 1] = w / h[k + 1, k]
        for i in range(k):       # the earlier rotations on the new column
            h[i, k], h[i + 1, k] = cs[i] * h[i, k] + sn[i] * h[i + 1, k], -sn[i] * h[i, k] + cs[i] * h[i + 1, k]
        rho = math.hypot(h[k, k], h[k + 1, k])
        if rho == 0.0:           # A M^-1 singular on the Krylov space: no further progress
            break
        n = k + 1
        cs[k], sn[k] = h[k, k] / rho, h[k + 1, k] / rho
        h[k, k], h[k + 1, k] = rho, 0.0
        g[k + 1], g[k] = -sn[k] * g[k], cs[k] * g[k]
        if abs(g[k + 1]) <= 0.5 * target:   # margin for the true residual below
            break
    if n == 0:
        return x0, 0, False
    y = scipy.linalg.solve_triangular(h[:n, :n], g[:n])
    x = x0 + y @ directions[:n]
    return x, n, bool(np.linalg.norm(b - matvec(x)) <= target)
