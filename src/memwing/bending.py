"""The film's bending stiffness: a Kirchhoff plate term added to the membrane (optional).

Tension-field theory (:mod:`memwing.wrinkle`) gives a wrinkled point no stiffness across
its wrinkles, so the mean surface there may bend across them for nothing; the paper's
membrane has no other stiffness. A real film resists that bending with
D = E d^3 / (12 (1 - nu^2)). Against a pressure dp it dominates at wavelengths below about
2 pi (D / dp)^(1/3) (0.2-0.3 m for the paper's sail), which the grid resolves from about
16 x 16 on: without it, the shape across the wrinkles, and with it the coupled map's
largest eigenvalues, are left to the grid.

The energy is the plate's, U = 1/2 int kappa^T C_b kappa dA (kappa = (w_11, w_22, 2 w_12),
C_b = D [[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu)/2]]), in the small-slope form of a flat
reference: w is the displacement along its normal, so the term is a constant matrix in the
displacements (the moderate-rotation, von Karman-like plate). A bilinear w has no second
derivatives, so they come from gradients recovered at the nodes (rotation-free): each
node's gradient is the area-weighted mean of its elements' centre gradients, and kappa is
the derivative of the bilinear interpolant of those (2 x 2 Gauss points per element).
Linear w has no energy (patch test); the simply supported square plate converges at first
order (the one-sided recovery along its edges), to 2 % at 64 x 64 (tests/test_bending.py).
Supports that fix w give w = 0 and leave the slope free (simple support); free edges have
the natural conditions.

A limit of the recovery: the panel-scale checkerboard w = (-1)^(i+j) and sawtooth w = (-1)^i
have zero element-centre gradients (or, at the nodes, zero means of them), so they get no
bending energy (the sawtooth a hundredth of its second differences', from the edges). The
membrane's tension and the follower-pressure stiffness are all that resist those two; the
coupled spectra with bending (benchmarks/README.md) show no mode of theirs. A stabilized
recovery that gives them their energy without spoiling the plate's consistency is not done.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

_CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
_G = 1.0 / np.sqrt(3.0)
_GAUSS_2X2 = np.array([[-_G, -_G], [_G, -_G], [_G, _G], [-_G, _G]])


def film_stiffness(E: float, nu: float, thickness: float) -> float:
    """Bending stiffness D = E d^3 / (12 (1 - nu^2)) of a film, N m."""
    return E * thickness**3 / (12.0 * (1.0 - nu**2))


def reference_plane(nodes: np.ndarray, quads: np.ndarray):
    """Unit normal n and in-plane axes (a1, a2) of a flat reference lattice; ValueError if
    its elements do not lie in one plane."""
    X = nodes[quads]
    normals = np.cross(X[:, 2] - X[:, 0], X[:, 3] - X[:, 1])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    n = normals.mean(axis=0)
    n /= np.linalg.norm(n)
    tilt = float(np.arccos(np.clip(normals @ n, -1.0, 1.0)).max())
    extent = np.ptp(nodes, axis=0).max()
    offset = float(np.abs((nodes - nodes.mean(axis=0)) @ n).max())
    if tilt > 1e-8 or offset > 1e-8 * extent:
        raise ValueError(f"the bending stiffness needs a flat initial membrane; this one's element normals "
                         f"differ by up to {tilt:.3g} rad and its nodes lie up to {offset:.3g} m off their plane")
    a1 = np.eye(3)[np.argmin(np.abs(n))]
    a1 = a1 - (a1 @ n) * n
    a1 /= np.linalg.norm(a1)
    return n, a1, np.cross(n, a1)


def _shape_derivatives(X2: np.ndarray, rs) -> tuple[np.ndarray, np.ndarray]:
    """dN_k/dX_a (ne, 4, 2) and det J (ne,) of bilinear elements X2 (ne, 4, 2) at (r, s)."""
    r, s = rs
    cr, cs = _CORNERS[:, 0], _CORNERS[:, 1]
    dh = 0.25 * np.stack([cr * (1 + cs * s), cs * (1 + cr * r)], axis=-1)     # (4, 2)
    J = np.einsum("eka,kb->eab", X2, dh)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return np.einsum("kb,eba->eka", dh, np.linalg.inv(J)), det


def bending_matrix(nodes: np.ndarray, quads: np.ndarray, D: float, nu: float):
    """The plate's stiffness K (n_nodes x n_nodes, sparse) on the nodal deflections w along
    the reference normal n, U = w^T K w / 2, and that normal."""
    n_nodes, ne = len(nodes), len(quads)
    normal, a1, a2 = reference_plane(nodes, quads)
    X2 = np.einsum("eki,ai->eka", nodes[quads], np.stack([a1, a2]))
    # recovered nodal gradients G = P w (rows 2 node + a): area-weighted element centre gradients
    dN0, det0 = _shape_derivatives(X2, (0.0, 0.0))
    area = 4.0 * det0
    weight = np.bincount(quads.ravel(), weights=np.repeat(area, 4), minlength=n_nodes)
    shape = (ne, 4, 2, 4)                                    # (element, receiving corner, a, source corner)
    rows = np.broadcast_to(2 * quads[:, :, None, None] + np.arange(2)[:, None], shape)
    cols = np.broadcast_to(quads[:, None, None, :], shape)
    values = area[:, None, None, None] * dN0.transpose(0, 2, 1)[:, None] / weight[quads][:, :, None, None]
    P = sp.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(2 * n_nodes, n_nodes))
    # curvatures of the interpolated gradients, kappa = B G_e, at the 2 x 2 Gauss points
    C = D * np.array([[1.0, nu, 0.0], [nu, 1.0, 0.0], [0.0, 0.0, 0.5 * (1.0 - nu)]])
    Ke = np.zeros((ne, 8, 8))
    for rs in _GAUSS_2X2:
        dN, det = _shape_derivatives(X2, rs)
        B = np.zeros((ne, 3, 4, 2))             # d kappa_v / d G_kb
        B[:, 0, :, 0] = B[:, 2, :, 1] = dN[:, :, 0]
        B[:, 1, :, 1] = B[:, 2, :, 0] = dN[:, :, 1]
        B = B.reshape(ne, 3, 8)
        Ke += np.einsum("evi,vw,ewj,e->eij", B, C, B, det)
    dof = (2 * quads[:, :, None] + np.arange(2)).reshape(ne, 8)
    KG = sp.csr_matrix((Ke.ravel(), (np.repeat(dof, 8, axis=1).ravel(), np.tile(dof, (1, 8)).ravel())),
                       shape=(2 * n_nodes, 2 * n_nodes))
    return (P.T @ KG @ P).tocsr(), normal
