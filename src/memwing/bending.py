"""The film's bending stiffness: a Kirchhoff plate term added to the membrane (optional).

Tension-field theory (:mod:`memwing.wrinkle`) gives a wrinkled point no stiffness across
its wrinkles, so the mean surface there may bend across them for nothing; the paper's
membrane has no other stiffness. A real film resists that bending with
D = E d^3 / (12 (1 - nu^2)). Against a pressure dp it dominates at wavelengths below about
2 pi (D / dp)^(1/3) (0.18 m for the paper's sail, dp about 2q), which the grid resolves from about
16 x 16 on: without it, the shape across the wrinkles, and with it the coupled map's
largest eigenvalues, are left to the grid.

The energy is the plate's, U = 1/2 int kappa^T C_b kappa dA (kappa = (w_11, w_22, 2 w_12),
C_b = D [[1, nu, 0], [nu, 1, 0], [0, 0, (1 - nu)/2]]), in the small-slope form of a flat
reference: w is the displacement along its normal, so the term is a constant matrix in the
displacements (the moderate-rotation, von Karman-like plate). A bilinear w has no second
derivatives, so they come from gradients recovered at the nodes (rotation-free): each
node's gradient is the area-weighted mean of its elements' centre gradients, and kappa is
the derivative of the bilinear interpolant of those (2 x 2 Gauss points per element).
The recovery does not see the panel-scale checkerboard (-1)^(i+j) and sawtooth (-1)^i (their
element-centre gradients, or the nodes' means of them, vanish); a consistent stabilization
(:func:`_stabilization`, zero on quadratic w away from the edges of a uniform lattice)
gives them the energy of their second differences. The energy's kernel is then the plane deflections alone; the
simply supported square plate converges at first order (the one-sided recovery along its
edges), 1.5 % high at 64 x 64 and within 0.2 % extrapolated (tests/test_bending.py).
Supports that fix w give w = 0 and leave the slope free (simple support); free edges have
the natural conditions.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .element import CORNERS, shape_functions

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


def _shape_derivatives(X2: np.ndarray, rs, jacobian: bool = False):
    """dN_k/dX_a (ne, 4, 2) and det J (ne,) of bilinear elements X2 (ne, 4, 2) at (r, s),
    one point for all (2,) or one per element (ne, 2); with ``jacobian`` also J^-1
    (ne, 2, 2), rows grad r and grad s."""
    _, dh = shape_functions(np.broadcast_to(np.asarray(rs, dtype=float), (len(X2), 2)))   # (ne, 4, 2)
    J = np.einsum("eka,ekb->eab", X2, dh)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    Jinv = np.linalg.inv(J)
    dN = np.einsum("ekb,eba->eka", dh, Jinv)
    return (dN, det, Jinv) if jacobian else (dN, det)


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
    S, W = _stabilization(X2, quads, n_nodes, dN0, area, P, D, nu)
    return (P.T @ KG @ P + S.T @ sp.diags(W) @ S).tocsr(), normal


# the midpoints of the local edges (corner m to m+1) in (r, s)
_EDGE_MIDPOINTS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])


def _stabilization(X2, quads, n_nodes, dN0, area, P, D, nu):
    """Rows S (sparse, on w) and weights W of the energy 1/2 sum W (S w)^2 that gives the
    panel-scale deflections the recovery cannot see their curvature, consistently (zero for
    a quadratic w away from the edges of a uniform lattice):

    * across each interior edge, the jump of the element-centre gradients over the centres'
      distance, (g_B - g_A).n / d, less the recovered normal curvature there, n.H n of the
      two elements' interpolated gradients at the edge midpoint, averaged; weight D l d
      (the sawtooth (-1)^i gets the energy of its second differences);
    * in each element, its own twist (the bilinear's r s mode) less the recovered Hessian's
      component along that mode at the centre; weight 2 D (1 - nu) A (the checkerboard)."""
    ne = len(quads)
    centre_gradient = _node_rows(dN0.transpose(0, 2, 1), quads, n_nodes)          # (2 ne, n): rows (e, a)
    # interior edges: local edge m of element A and m' of element B with the same two nodes
    a, b = quads, np.roll(quads, -1, axis=1)
    key = np.sort(np.stack([a, b], axis=-1), axis=-1).reshape(-1, 2)
    order = np.lexsort(key.T[::-1])
    same = np.all(key[order[1:]] == key[order[:-1]], axis=1)
    first, second = order[:-1][same], order[1:][same]
    eA, mA, eB, mB = first // 4, first % 4, second // 4, second % 4
    t = X2[eB, (mB + 1) % 4] - X2[eB, mB]
    length = np.linalg.norm(t, axis=1)
    keep = length > 1e-12 * np.sqrt(area.max())
    eA, mA, eB, mB, t, length = eA[keep], mA[keep], eB[keep], mB[keep], t[keep], length[keep]
    n = np.stack([t[:, 1], -t[:, 0]], axis=1) / length[:, None]
    gap = X2[eB].mean(axis=1) - X2[eA].mean(axis=1)
    n *= np.sign(np.einsum("ei,ei->e", n, gap))[:, None]
    d = np.einsum("ei,ei->e", n, gap)
    jump = (_rows_along(centre_gradient, eB, n) - _rows_along(centre_gradient, eA, n)).multiply(1.0 / d[:, None])
    recovered = 0.5 * (_recovered_curvature(X2, quads, n_nodes, P, eA, _EDGE_MIDPOINTS[mA], n, n)
                       + _recovered_curvature(X2, quads, n_nodes, P, eB, _EDGE_MIDPOINTS[mB], n, n))
    edges = (jump - recovered).tocsr()
    # element twists: w_h's r s coefficient gamma.w along T = grad r (x) grad s, symmetrized;
    # gamma = h - (h.X) dN0 (h = c_r c_s / 4, Flanagan and Belytschko's hourglass vector) is
    # zero on linear w on any quadrilateral
    _, _, Jinv = _shape_derivatives(X2, (0.0, 0.0), jacobian=True)
    grad_r, grad_s = Jinv[:, 0, :], Jinv[:, 1, :]
    T = np.einsum("ea,eb->eab", grad_r, grad_s) + np.einsum("ea,eb->eab", grad_s, grad_r)
    size = np.linalg.norm(T, axis=(1, 2))
    h = 0.25 * CORNERS[:, 0] * CORNERS[:, 1]
    gamma = h - np.einsum("eka,ea->ek", dN0, np.einsum("k,eka->ea", h, X2))
    own = _node_rows((gamma * size[:, None])[:, None, :], quads, n_nodes)
    unit = T / size[:, None, None]
    all_elements = np.arange(ne)
    twist_R = _recovered_curvature(X2, quads, n_nodes, P, all_elements, np.zeros((ne, 2)), unit)
    twists = (own - twist_R).tocsr()
    S = sp.vstack([edges, twists]).tocsr()
    W = np.concatenate([D * length * d, 2.0 * D * (1.0 - nu) * area])
    return S, W


def _node_rows(values: np.ndarray, quads: np.ndarray, n_nodes: int) -> sp.csr_matrix:
    """Rows (element, c) of sum_k values[e, c, k] w[quads[e, k]] as a sparse matrix on w."""
    ne, nr, _ = values.shape
    rows = np.broadcast_to((np.arange(ne)[:, None] * nr + np.arange(nr))[:, :, None], values.shape)
    cols = np.broadcast_to(quads[:, None, :], values.shape)
    return sp.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(ne * nr, n_nodes))


def _rows_along(rows2: sp.csr_matrix, elements: np.ndarray, n: np.ndarray) -> sp.csr_matrix:
    """n . (rows 2e, 2e+1 of rows2) for each (element, direction n)."""
    return rows2[2 * elements].multiply(n[:, :1]) + rows2[2 * elements + 1].multiply(n[:, 1:])


def _recovered_curvature(X2, quads, n_nodes, P, elements, rs, u, v=None) -> sp.csr_matrix:
    """Rows on w of u.H v (or <H, u> for a tensor u, v None) at the points rs (one per row)
    of ``elements``, H_ab = sum_k dN_k/dX_a G_kb the Hessian of their interpolated
    recovered gradients G = P w."""
    dN, _ = _shape_derivatives(X2[elements], rs)                                  # (m, 4, a)
    tensor = np.einsum("ea,eb->eab", u, v) if v is not None else u               # (m, a, b)
    values = np.einsum("eka,eab->ekb", dN, tensor)                                # on G_kb
    m = len(elements)
    rows = np.broadcast_to(np.arange(m)[:, None, None], values.shape)
    cols = 2 * quads[elements][:, :, None] + np.arange(2)
    onG = sp.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(m, 2 * n_nodes))
    return onG @ P
