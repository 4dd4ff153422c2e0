"""Stein–Hedgepeth / Miller–Hedgepeth wrinkle model (paper Sec. II.B, Eq. 9).

Strains and stresses are plane Voigt vectors in the order (11, 22, 12) with engineering
shear: ``e = (E11, E22, 2 E12)``, ``S = (S11, S22, S12)``. Every function is vectorized
over any leading shape (elements, Gauss points, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TAUT, WRINKLED, SLACK = 0, 1, 2
STATE_NAMES = ("taut", "wrinkled", "slack")

# Points on the taut/wrinkled surface e2 = -nu e1 (uniaxial stress) are taut; the relative
# margin only absorbs rounding in the principal strains. The stress is continuous there.
_EDGE = 1e-12


def check_material(E: float, nu: float) -> None:
    """Raise ValueError unless E > 0 and -1 < nu <= 0.5."""
    if not np.isfinite(E) or E <= 0:
        raise ValueError(f"Young's modulus E must be positive and finite, got {E!r}")
    if not np.isfinite(nu) or not -1.0 < nu <= 0.5:
        raise ValueError(f"Poisson's ratio nu must lie in (-1, 0.5], got {nu!r}")


def principal(v: np.ndarray, shear_factor: float = 0.5):
    """Principal values (v1 >= v2) and the angle theta of the first principal direction.

    ``shear_factor`` turns the third Voigt entry into the tensor shear: 0.5 for strains
    (engineering shear), 1 for stresses.
    """
    a, b, c = v[..., 0], v[..., 1], shear_factor * v[..., 2]
    mean, half = 0.5 * (a + b), 0.5 * (a - b)
    radius = np.hypot(half, c)
    return mean + radius, mean - radius, 0.5 * np.arctan2(c, half)


def taut_matrix(E: float, nu: float) -> np.ndarray:
    """C_T, isotropic plane stress (Eq. 9e)."""
    return E / (1.0 - nu * nu) * np.array([[1.0, nu, 0.0], [nu, 1.0, 0.0], [0.0, 0.0, 0.5 * (1.0 - nu)]])


def wrinkled_matrix(theta: np.ndarray, E: float) -> np.ndarray:
    """C_W of Eq. (9d) with P = cos 2 theta, Q = sin 2 theta (Eq. 9f); the secant S = C_W e."""
    P, Q = np.cos(2 * theta), np.sin(2 * theta)
    C = np.empty(theta.shape + (3, 3))
    C[..., 0, 0] = 0.5 * E * (1 + P)
    C[..., 1, 1] = 0.5 * E * (1 - P)
    C[..., 0, 1] = C[..., 1, 0] = 0.0
    C[..., 0, 2] = C[..., 2, 0] = C[..., 1, 2] = C[..., 2, 1] = 0.25 * E * Q
    C[..., 2, 2] = 0.25 * E
    return C


@dataclass
class Response:
    """Stress, material tangent and wrinkle state at a set of points."""

    stress: np.ndarray   # (..., 3) second Piola–Kirchhoff, Voigt
    tangent: np.ndarray  # (..., 3, 3) dS/de used by the Newton tangent
    state: np.ndarray    # (...) TAUT, WRINKLED or SLACK


def classify(e1: np.ndarray, e2: np.ndarray, nu: float) -> np.ndarray:
    """Eq. (9b): slack if e1 <= 0, wrinkled if e1 > 0 and e2 < -nu e1, else taut."""
    state = np.full(e1.shape, TAUT, dtype=np.int8)
    state[e2 < -nu * e1 - _EDGE * np.abs(e1)] = WRINKLED
    state[e1 <= 0.0] = SLACK
    return state


def respond(e: np.ndarray, E: float, nu: float, consistent: bool = True) -> Response:
    """Stress and tangent of the Stein–Hedgepeth law for Voigt strains ``e``.

    Taut: S = C_T e, tangent C_T. Slack: S = 0, tangent C_S = 0. Wrinkled: S = C_W e,
    the uniaxial tension E e1 along the first principal strain direction n (Eq. 9a).
    The tangent there is C_W itself if ``consistent`` is False (the paper's choice), else
    the exact derivative dS/de = E a a^T + 2 E e1/(e1 - e2) b b^T with
    a = (n1^2, n2^2, n1 n2) and b = (n1 m1, n2 m2, (n1 m2 + n2 m1)/2), m the direction
    across the wrinkles; the second term is the rotation of n with the strain.
    """
    e = np.asarray(e, dtype=float)
    e1, e2, theta = principal(e)
    state = classify(e1, e2, nu)
    CT = taut_matrix(E, nu)
    D = np.zeros(e.shape[:-1] + (3, 3))
    D[state == TAUT] = CT
    S = np.zeros_like(e)
    S[state == TAUT] = e[state == TAUT] @ CT.T
    w = state == WRINKLED
    if np.any(w):
        th, p1, p2 = theta[w], e1[w], e2[w]
        c, s = np.cos(th), np.sin(th)
        a = np.stack([c * c, s * s, c * s], axis=-1)       # n (x) n in Voigt form
        S[w] = E * p1[:, None] * a                         # Eq. 9a, equal to C_W e
        if consistent:
            b = np.stack([-c * s, s * c, 0.5 * (c * c - s * s)], axis=-1)
            ratio = (2.0 * E * p1 / (p1 - p2))[:, None, None]
            D[w] = E * a[:, :, None] * a[:, None, :] + ratio * b[:, :, None] * b[:, None, :]
        else:
            D[w] = wrinkled_matrix(th, E)
    return Response(S, D, state)
