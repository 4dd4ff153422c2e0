"""Compiled (numba) kernels of the membrane element and its material: the same equations
as :mod:`memwing.element` and :mod:`memwing.wrinkle`, one element (or Gauss point) at a
time with its arrays in registers, instead of NumPy's batched products of small matrices
over (elements x Gauss points) temporaries.

* :func:`strain`: F and the Green strain from du/dX (Eq. 2a, 5), as :func:`memwing.element.strain`.
* :func:`respond`: the Stein–Hedgepeth law (Eq. 9a-f) at each point, stress, tangent dS/de
  and state, as :func:`memwing.wrinkle.respond`.
* :func:`internal_force`: int B_L^T S dV (Eq. A2c).
* :func:`tangent_stiffness`: K_L + K_NL (Eq. A2a-b, A3-A4) in node blocks: per Gauss point
  B_k^T D B_l + (dN_k S dN_l) I, B_k the 3 x 3 block of B_L for node k (rows E11, E22,
  2 E12; columns x, y, z), only the blocks l >= k computed and mirrored (the sum is symmetric
  for the symmetric material tangents of the wrinkle law).
* :func:`pressure_load`, :func:`pressure_stiffness`: the follower pressure (Eq. A2d, A4f)
  and its load stiffness.

``error_model="numpy"`` keeps numba's zero check out of the divisions (that branch kept
LLVM from vectorizing the Biot–Savart loops); the kernels release the GIL.

Each kernel has a wrapper with the signature of its NumPy twin; :class:`memwing.membrane.Membrane`
takes either module (``compiled=``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import element
from .wrinkle import SLACK, TAUT, WRINKLED, _EDGE, Response

_DH = np.ascontiguousarray(element.DH_GAUSS)                       # (g, 4, 2) dh_k/d(r, s)
_WH = np.ascontiguousarray(element._WH_ROWS)                       # (4, g) w_g h_k
_WH_DR, _WH_DS = (np.ascontiguousarray(w.reshape(-1, 4, 4)) for w in (element._WH_DR, element._WH_DS))


def _array(name: str, a, shape: tuple) -> np.ndarray:
    """``a`` as a C-ordered, writable float64 array of ``shape`` (the one type each kernel is
    compiled for: numba checks no bounds); ValueError naming ``name`` if it has another shape."""
    a = np.asarray(a)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return np.require(a, dtype=np.float64, requirements=["C", "W"])


def _pressures(dp, ne: int) -> np.ndarray:
    """Panel pressures (ne,) from dp or a scalar, broadcast as NumPy does."""
    return np.array(np.broadcast_to(np.asarray(dp, dtype=np.float64), (ne,)))


def strain(ue: np.ndarray, geo: element.Geometry):
    """F (ne, g, 3, 2) and the Green strain (ne, g, 3) from element displacements ue (ne, 4, 3),
    as :func:`memwing.element.strain`."""
    ne, ng = geo.dV.shape
    F, e = np.empty((ne, ng, 3, 2)), np.empty((ne, ng, 3))
    _strain(_array("ue", ue, (ne, 4, 3)), geo.dN, geo.F0, F, e)
    return F, e


def respond(e: np.ndarray, E: float, nu: float, consistent: bool = True) -> Response:
    """:func:`memwing.wrinkle.respond`."""
    shape = np.shape(e)[:-1]
    if np.shape(e)[-1:] != (3,):
        raise ValueError(f"strains e must be Voigt vectors (..., 3), got shape {np.shape(e)}")
    flat = _array("e", np.reshape(e, (-1, 3)), (int(np.prod(shape)), 3))
    S, D, state = np.empty_like(flat), np.empty((len(flat), 3, 3)), np.empty(len(flat), dtype=np.int8)
    _respond(flat, float(E), float(nu), bool(consistent), _EDGE, TAUT, WRINKLED, SLACK, S, D, state)
    return Response(S.reshape(shape + (3,)), D.reshape(shape + (3, 3)), state.reshape(shape))


def internal_force(F: np.ndarray, S: np.ndarray, geo: element.Geometry) -> np.ndarray:
    """:func:`memwing.element.internal_force`, (ne, 12)."""
    ne, ng = geo.dV.shape
    out = np.empty((ne, 4, 3))
    _internal_force(_array("F", F, (ne, ng, 3, 2)), _array("S", S, (ne, ng, 3)), geo.dN, geo.dV, out)
    return out.reshape(-1, 12)


def tangent_stiffness(F: np.ndarray, S: np.ndarray, D: np.ndarray, geo: element.Geometry) -> np.ndarray:
    """:func:`memwing.element.tangent_stiffness`, (ne, 4, 4, 3, 3), for a symmetric material
    tangent D (what the wrinkle law gives): the blocks l < k are mirrored, not computed."""
    ne, ng = geo.dV.shape
    K = np.empty((ne, 4, 4, 3, 3))
    _tangent_stiffness(_array("F", F, (ne, ng, 3, 2)), _array("S", S, (ne, ng, 3)), _array("D", D, (ne, ng, 3, 3)),
                       geo.dN, geo.dV, K)
    return K


def pressure_load(x: np.ndarray, dp) -> np.ndarray:
    """:func:`memwing.element.pressure_load`, (ne, 12)."""
    x = _array("x", x, (len(x), 4, 3))
    out = np.empty((len(x), 4, 3))
    _pressure_load(x, _pressures(dp, len(x)), _WH, _DH, out)
    return out.reshape(-1, 12)


def pressure_stiffness(x: np.ndarray, dp) -> np.ndarray:
    """:func:`memwing.element.pressure_stiffness`, (ne, 4, 4, 3, 3)."""
    x = _array("x", x, (len(x), 4, 3))
    K = np.empty((len(x), 4, 4, 3, 3))
    _pressure_stiffness(x, _pressures(dp, len(x)), _WH_DR, _WH_DS, _DH, K)
    return K


# fast-math without "no NaN / no infinity": a NaN strain stays NaN instead of reading as slack
_OPTIONS = dict(fastmath={"contract", "arcp", "nsz", "reassoc"}, error_model="numpy", cache=True, nogil=True)


@nb.njit(**_OPTIONS)
def _respond(e, E, nu, consistent, edge, taut, wrinkled, slack, S, D, state):
    # the wrinkle law's constants come as arguments: numba's cache does not see memwing.wrinkle change
    c_t = E / (1.0 - nu * nu)
    for p in range(e.shape[0]):
        a, b, c = e[p, 0], e[p, 1], 0.5 * e[p, 2]
        mean, half = 0.5 * (a + b), 0.5 * (a - b)
        radius = np.sqrt(half * half + c * c)
        e1, e2 = mean + radius, mean - radius
        for i in range(3):
            S[p, i] = 0.0
            for j in range(3):
                D[p, i, j] = 0.0
        if e1 <= 0.0:
            state[p] = slack
        elif e2 < -nu * e1 - edge * abs(e1):
            state[p] = wrinkled
            theta = 0.5 * np.arctan2(c, half)
            cs, sn = np.cos(theta), np.sin(theta)
            n0, n1, n2 = cs * cs, sn * sn, cs * sn
            S[p, 0], S[p, 1], S[p, 2] = E * e1 * n0, E * e1 * n1, E * e1 * n2
            if consistent:
                m0, m1, m2 = -cs * sn, sn * cs, 0.5 * (cs * cs - sn * sn)
                ratio = 2.0 * E * e1 / (e1 - e2)
                av = (n0, n1, n2)
                bv = (m0, m1, m2)
                for i in range(3):
                    for j in range(3):
                        D[p, i, j] = E * av[i] * av[j] + ratio * bv[i] * bv[j]
            else:
                P, Q = np.cos(2.0 * theta), np.sin(2.0 * theta)
                D[p, 0, 0] = 0.5 * E * (1.0 + P)
                D[p, 1, 1] = 0.5 * E * (1.0 - P)
                D[p, 0, 2] = D[p, 2, 0] = D[p, 1, 2] = D[p, 2, 1] = 0.25 * E * Q
                D[p, 2, 2] = 0.25 * E
        else:
            state[p] = taut
            D[p, 0, 0] = D[p, 1, 1] = c_t
            D[p, 0, 1] = D[p, 1, 0] = c_t * nu
            D[p, 2, 2] = c_t * 0.5 * (1.0 - nu)
            S[p, 0] = c_t * (a + nu * b)
            S[p, 1] = c_t * (nu * a + b)
            S[p, 2] = c_t * 0.5 * (1.0 - nu) * e[p, 2]


@nb.njit(**_OPTIONS)
def _tangent_stiffness(F, S, D, dN, dV, K):
    B = np.empty((4, 3, 3))
    DB = np.empty((4, 3, 3))
    for el in range(F.shape[0]):
        for k in range(4):
            for l in range(4):
                for i in range(3):
                    for j in range(3):
                        K[el, k, l, i, j] = 0.0
        for g in range(F.shape[1]):
            w = dV[el, g]
            for k in range(4):
                d1, d2 = dN[el, g, k, 0], dN[el, g, k, 1]
                for i in range(3):
                    f1, f2 = F[el, g, i, 0], F[el, g, i, 1]
                    B[k, 0, i] = d1 * f1
                    B[k, 1, i] = d2 * f2
                    B[k, 2, i] = d1 * f2 + d2 * f1
            for k in range(4):
                for v in range(3):
                    for i in range(3):
                        DB[k, v, i] = w * (D[el, g, v, 0] * B[k, 0, i] + D[el, g, v, 1] * B[k, 1, i]
                                           + D[el, g, v, 2] * B[k, 2, i])
            s11, s22, s12 = S[el, g, 0], S[el, g, 1], S[el, g, 2]
            for k in range(4):
                dk1, dk2 = dN[el, g, k, 0], dN[el, g, k, 1]
                for l in range(k, 4):
                    dl1, dl2 = dN[el, g, l, 0], dN[el, g, l, 1]
                    geometric = w * (dk1 * (s11 * dl1 + s12 * dl2) + dk2 * (s12 * dl1 + s22 * dl2))
                    for i in range(3):
                        for j in range(3):
                            K[el, k, l, i, j] += (B[k, 0, i] * DB[l, 0, j] + B[k, 1, i] * DB[l, 1, j]
                                                  + B[k, 2, i] * DB[l, 2, j])
                        K[el, k, l, i, i] += geometric
        for k in range(4):
            for l in range(k + 1, 4):
                for i in range(3):
                    for j in range(3):
                        K[el, l, k, j, i] = K[el, k, l, i, j]


@nb.njit(**_OPTIONS)
def _strain(ue, dN, F0, F, e):
    G = np.empty((3, 2))
    for el in range(ue.shape[0]):
        for g in range(dN.shape[1]):
            G[:] = 0.0
            for k in range(4):
                d1, d2 = dN[el, g, k, 0], dN[el, g, k, 1]
                for i in range(3):
                    G[i, 0] += ue[el, k, i] * d1
                    G[i, 1] += ue[el, k, i] * d2
            e11 = e22 = e12 = 0.0
            for i in range(3):
                a1, a2 = F0[el, g, i, 0], F0[el, g, i, 1]
                g1, g2 = G[i, 0], G[i, 1]
                F[el, g, i, 0], F[el, g, i, 1] = a1 + g1, a2 + g2
                e11 += (a1 + 0.5 * g1) * g1
                e22 += (a2 + 0.5 * g2) * g2
                e12 += a1 * g2 + g1 * a2 + g1 * g2
            e[el, g, 0], e[el, g, 1], e[el, g, 2] = e11, e22, e12


@nb.njit(**_OPTIONS)
def _internal_force(F, S, dN, dV, out):
    for el in range(F.shape[0]):
        for k in range(4):
            for i in range(3):
                out[el, k, i] = 0.0
        for g in range(F.shape[1]):
            w = dV[el, g]
            s11, s22, s12 = S[el, g, 0], S[el, g, 1], S[el, g, 2]
            for i in range(3):
                f1, f2 = F[el, g, i, 0], F[el, g, i, 1]
                p1, p2 = w * (f1 * s11 + f2 * s12), w * (f1 * s12 + f2 * s22)   # (F S)_ia dV
                for k in range(4):
                    out[el, k, i] += dN[el, g, k, 0] * p1 + dN[el, g, k, 1] * p2


@nb.njit(**_OPTIONS)
def _surface(x, dh, el, g, xr, xs):
    for i in range(3):
        xr[i] = dh[g, 0, 0] * x[el, 0, i] + dh[g, 1, 0] * x[el, 1, i] + dh[g, 2, 0] * x[el, 2, i] \
            + dh[g, 3, 0] * x[el, 3, i]
        xs[i] = dh[g, 0, 1] * x[el, 0, i] + dh[g, 1, 1] * x[el, 1, i] + dh[g, 2, 1] * x[el, 2, i] \
            + dh[g, 3, 1] * x[el, 3, i]


@nb.njit(**_OPTIONS)
def _pressure_load(x, dp, wh, dh, out):
    xr, xs = np.empty(3), np.empty(3)
    for el in range(x.shape[0]):
        for k in range(4):
            for i in range(3):
                out[el, k, i] = 0.0
        for g in range(dh.shape[0]):
            _surface(x, dh, el, g, xr, xs)
            n0 = xr[1] * xs[2] - xr[2] * xs[1]
            n1 = xr[2] * xs[0] - xr[0] * xs[2]
            n2 = xr[0] * xs[1] - xr[1] * xs[0]
            for k in range(4):
                a = wh[k, g] * dp[el]
                out[el, k, 0] += a * n0
                out[el, k, 1] += a * n1
                out[el, k, 2] += a * n2


@nb.njit(**_OPTIONS)
def _pressure_stiffness(x, dp, wh_dr, wh_ds, dh, K):
    v = np.empty((4, 4, 3))
    xr, xs = np.empty(3), np.empty(3)
    for el in range(x.shape[0]):
        v[:] = 0.0
        for g in range(dh.shape[0]):
            _surface(x, dh, el, g, xr, xs)
            for k in range(4):
                for l in range(4):
                    a, b = wh_ds[g, k, l], wh_dr[g, k, l]
                    for i in range(3):
                        v[k, l, i] += a * xr[i] - b * xs[i]
        p = dp[el]
        for k in range(4):
            for l in range(4):
                a0, a1, a2 = p * v[k, l, 0], p * v[k, l, 1], p * v[k, l, 2]
                K[el, k, l, 0, 0] = K[el, k, l, 1, 1] = K[el, k, l, 2, 2] = 0.0
                K[el, k, l, 0, 1], K[el, k, l, 1, 0] = -a2, a2      # [a]x
                K[el, k, l, 1, 2], K[el, k, l, 2, 1] = -a0, a0
                K[el, k, l, 2, 0], K[el, k, l, 0, 2] = -a1, a1
