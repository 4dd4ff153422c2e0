"""The total-Lagrangian bilinear membrane element (paper Sec. II.A and Appendix, after Bathe).

Each element has a local orthonormal frame (e1, e2, n) from its initial geometry;
shape-function derivatives are taken with respect to the initial local coordinates
(X1, X2) at 3 x 3 Gauss points (Eq. A5). Displacement components are kept in global axes:
the deformation gradient F = dx/dX (3 x 2) then carries the direction cosines of the local
frame, which is the transformation of Eq. (7) applied once, so element arrays come out in
global axes with no further rotation. The follower pressure load and its load stiffness
are here too.

All routines are vectorized over elements and Gauss points: arrays are shaped
(elements, gauss, ...); :mod:`memwing.membrane` assembles them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

_G = np.sqrt(0.6)
_GAUSS_1D = np.array([-_G, 0.0, _G]), np.array([5.0, 8.0, 5.0]) / 9.0
_R, _S = np.meshgrid(_GAUSS_1D[0], _GAUSS_1D[0], indexing="ij")
GAUSS_RS = np.stack([_R.ravel(), _S.ravel()], axis=1)                       # (9, 2)
GAUSS_W = np.outer(_GAUSS_1D[1], _GAUSS_1D[1]).ravel()                       # (9,)
CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])   # (r, s) of nodes 1-4


def shape_functions(rs: np.ndarray):
    """h_k (Eq. A1e-h) and dh_k/d(r, s) at points rs (n, 2): shapes (n, 4), (n, 4, 2)."""
    r, s = rs[:, :1], rs[:, 1:]
    cr, cs = CORNERS[:, 0], CORNERS[:, 1]
    h = 0.25 * (1 + cr * r) * (1 + cs * s)
    dh = np.stack([0.25 * cr * (1 + cs * s), 0.25 * cs * (1 + cr * r)], axis=-1)
    return h, dh


H_GAUSS, DH_GAUSS = shape_functions(GAUSS_RS)


@dataclass(frozen=True)
class Geometry:
    """Initial (t = 0) element geometry at the Gauss points; the NumPy routines' layouts of
    dN are derived from it on first use (the compiled kernels need neither)."""

    dN: np.ndarray     # (ne, 9, 4, 2) dh_k / dX_a in the initial local frame
    dV: np.ndarray     # (ne, 9) Gauss weight * det J * thickness (Eq. A5c)
    F0: np.ndarray     # (ne, 9, 3, 2) initial dX/dX_a: the local frame's e1, e2 for flat elements
    frame: np.ndarray  # (ne, 3, 3) rows e1, e2, n of each element's local frame

    @cached_property
    def dN_rows(self) -> np.ndarray:
        """(ne, 4, 18) dN with rows k, columns (gauss, a)."""
        return np.ascontiguousarray(self.dN.transpose(0, 2, 1, 3)).reshape(len(self.dN), 4, 18)

    @cached_property
    def dNdN(self) -> np.ndarray:
        """(ne, 16, 36) dV dN_ka dN_lb, rows (k, l), columns (gauss, a, b): 4.6 kB an element."""
        return np.einsum("eg,egka,eglb->eklgab", self.dV, self.dN, self.dN).reshape(len(self.dN), 16, 36)


def element_geometry(X: np.ndarray, thickness: float) -> Geometry:
    """Local frames, Jacobians (Eq. A5a-b) and volume weights from initial nodes X (ne, 4, 3)."""
    n = np.cross(X[:, 2] - X[:, 0], X[:, 3] - X[:, 1])
    n_len = np.linalg.norm(n, axis=1)
    gr = 0.5 * (X[:, 1] - X[:, 0] + X[:, 2] - X[:, 3])
    bad = np.flatnonzero(n_len <= 1e-14 * np.maximum(np.einsum("ei,ei->e", gr, gr), 1e-300))
    if bad.size:
        raise ValueError(f"degenerate element(s) with zero area: {bad[:10].tolist()}")
    n = n / n_len[:, None]
    e1 = gr - np.einsum("ei,ei->e", gr, n)[:, None] * n
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    frame = np.stack([e1, np.cross(n, e1), n], axis=1)
    Xl = np.einsum("eki,eai->eka", X - X.mean(axis=1, keepdims=True), frame[:, :2])  # (ne, 4, 2)
    J = np.einsum("eka,gkb->egab", Xl, DH_GAUSS)                                    # dX_a/dxi_b
    detJ = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    bad = np.flatnonzero((detJ <= 0).any(axis=1))
    if bad.size:
        raise ValueError(
            f"degenerate or inverted element(s), Jacobian <= 0 at a Gauss point: {bad[:10].tolist()}"
        )
    dN = np.ascontiguousarray(np.einsum("gkb,egba->egka", DH_GAUSS, np.linalg.inv(J)))
    F0 = np.einsum("eki,egka->egia", X, dN)
    return Geometry(dN, GAUSS_W * detJ * thickness, F0, frame)


def deformation_gradient(x: np.ndarray, geo: Geometry) -> np.ndarray:
    """F_ia = dx_i/dX_a (ne, 9, 3, 2) from current nodes x (ne, 4, 3); from displacements
    u (ne, 4, 3) the same product gives the displacement gradient G = du/dX = F - F0."""
    return (x.swapaxes(1, 2) @ geo.dN_rows).reshape(-1, 3, 9, 2).transpose(0, 2, 1, 3)


def green_strain(G: np.ndarray, geo: Geometry) -> np.ndarray:
    """Green strain (E11, E22, 2 E12) in Voigt form (Eq. 2a, 5) from the displacement
    gradient G = du/dX (ne, 9, 3, 2): E = (F0^T G + G^T F0 + G^T G) / 2, which equals
    (F^T F - F0^T F0) / 2 but without its cancellation: that difference of two metrics
    near 1 carries a rounding error of eps, against eps |E| here, and its noise in the
    internal force held the Newton residual R_U (Eq. 8) 1 / |E| times above the
    rounding of the solve."""
    F01, F02, G1, G2 = geo.F0[..., 0], geo.F0[..., 1], G[..., 0], G[..., 1]
    return np.stack([((F01 + 0.5 * G1) * G1).sum(-1),
                     ((F02 + 0.5 * G2) * G2).sum(-1),
                     (F01 * G2 + G1 * F02 + G1 * G2).sum(-1)], axis=-1)


def strain(ue: np.ndarray, geo: Geometry):
    """F = F0 + G (ne, 9, 3, 2) and the Green strain (ne, 9, 3) of element displacements
    ue (ne, 4, 3): :func:`deformation_gradient` of ue is G = du/dX, then :func:`green_strain`."""
    G = deformation_gradient(ue, geo)
    return geo.F0 + G, green_strain(G, geo)


def stress_matrix(S: np.ndarray) -> np.ndarray:
    """The 2 x 2 tensor of Voigt stresses S (..., 3): shape (..., 2, 2)."""
    return np.stack([S[..., 0], S[..., 2], S[..., 2], S[..., 1]], axis=-1).reshape(S.shape[:-1] + (2, 2))


def internal_force(F: np.ndarray, S: np.ndarray, geo: Geometry) -> np.ndarray:
    """F = int B_L^T S dV (Eq. A2c), (ne, 12), evaluated as int dN_ka (F S)_ia dV: row
    (k, i) of B_L^T S is dN_ka F_ib S_ba (Eq. A4a-d), without forming B_L."""
    P = (F @ stress_matrix(S)) * geo.dV[..., None, None]            # (ne, 9, 3, 2)
    return (geo.dN_rows @ P.swapaxes(-1, -2).reshape(len(P), 18, 3)).reshape(-1, 12)


def tangent_stiffness(F: np.ndarray, S: np.ndarray, D: np.ndarray, geo: Geometry) -> np.ndarray:
    """K_L + K_NL (Eq. A2a-b, A3-A4) in node blocks, (ne, 4, 4, 3, 3) for (k, l, i, j).

    int B_L^T C B_L + B_NL^T S B_NL dV, written as int dN_ka A_iajb dN_lb dV with
    A_iajb = F_ic C_acbd F_jd + S_ab delta_ij: with dE = M dF (M: 3 x 6, the rows of
    B_L before the shape functions), the material part is M^T C M at each Gauss point.
    """
    ne, ng = F.shape[:2]
    F1, F2 = F[..., 0], F[..., 1]
    M = np.zeros((ne, ng, 3, 2, 3))        # dE_v / dF_ia, Voigt v, columns (a, i)
    M[..., 0, 0, :] = F1
    M[..., 1, 1, :] = F2
    M[..., 2, 0, :] = F2
    M[..., 2, 1, :] = F1
    M = M.reshape(ne, ng, 3, 6)
    A = (M.swapaxes(-1, -2) @ (D @ M)).reshape(ne, ng, 2, 3, 2, 3)
    A = A.transpose(0, 1, 2, 4, 3, 5).reshape(ne, 4 * ng, 9)    # rows (gauss, a, b), columns (i, j)
    A[:, :, ::4] += stress_matrix(S).reshape(ne, 4 * ng, 1)       # S_ab delta_ij
    return (geo.dNdN @ A).reshape(ne, 4, 4, 3, 3)


_DH_ROWS = DH_GAUSS.transpose(0, 2, 1).reshape(18, 4)


def _surface_tangents(x: np.ndarray):
    """dx/dr and dx/ds of the current surface at the Gauss points, (ne, 9, 3) each."""
    t = (_DH_ROWS @ x).reshape(-1, 9, 2, 3)
    return t[:, :, 0], t[:, :, 1]


def pressure_load(x: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """Follower pressure load R = int H^T dp n da (Eq. A2d, A4f), (ne, 12).

    The integral runs over the current (deformed) element area, with the normal of the
    current surface at each Gauss point: n da = (dx/dr x dx/ds) dr ds, exact for the
    bilinear surface under 3 x 3 quadrature. dp > 0 pushes along the normal.
    """
    xr, xs = _surface_tangents(x)
    return ((_WH_ROWS @ _cross(xr, xs)) * dp[:, None, None]).reshape(-1, 12)


_WH_ROWS = (GAUSS_W[:, None] * H_GAUSS).T.copy()      # (4, 9): w_g h_k(g)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross costs twice as much on these small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[..., j], b[..., k], out=out[..., i])
        out[..., i] -= a[..., k] * b[..., j]
    return out


def _skew(a: np.ndarray) -> np.ndarray:
    """[a]x with [a]x b = a x b, shape a.shape + (3,)."""
    out = np.zeros(a.shape + (3,))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        out[..., i, j] = -a[..., k]
        out[..., j, i] = a[..., k]
    return out


# w_g h_k(g) dh_l/dr(g) and w_g h_k(g) dh_l/ds(g), shaped (9, 16) for (k, l)
_WH_DR, _WH_DS = ((GAUSS_W[:, None, None] * H_GAUSS[:, :, None] * DH_GAUSS[:, None, :, b])
                  .reshape(9, 16) for b in (0, 1))


def pressure_stiffness(x: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """Load stiffness dR/dx of the follower pressure (non-symmetric), in node blocks
    (ne, 4, 4, 3, 3) for (k, l, i, j) like :func:`tangent_stiffness`.

    d(n da) = (dx_r x x_s + x_r x dx_s) dr ds, so block (k, l) is
    dp int h_k (dh_l/ds [x_r]x - dh_l/dr [x_s]x) dr ds.
    """
    xr, xs = _surface_tangents(x)
    v = _WH_DS.T @ xr - _WH_DR.T @ xs                       # (ne, 16, 3)
    return _skew(dp[:, None, None] * v).reshape(-1, 4, 4, 3, 3)
