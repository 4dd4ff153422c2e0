"""The LU of the membrane's tangent K (Eq. 6): SuperLU in symmetric mode, in one symmetric
fill-reducing order of K's fixed pattern.

The pattern is symmetric and the matrix nearly so: a fill-reducing order of K^T + K,
symmetric mode and a weak diagonal-pivot threshold keep the fill low. The pattern never
changes, so the order is found once and every matrix is factorized in it (ordering was a
quarter of a factorization at 24 x 24; one path for all also makes a restored state repeat
its run bit for bit). In-plane and transverse stiffnesses differ by orders of magnitude, so
strict partial pivoting would wreck the ordering; if the weak pivots lose accuracy, the
matrix is factorized again with threshold 1 (partial pivoting).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DIAG_PIVOT = 1e-3        # SuperLU's diagonal-pivot threshold for the tangent


def entry_columns(K: sp.csc_matrix) -> np.ndarray:
    """The column of each stored entry of the CSC matrix K."""
    return np.repeat(np.arange(K.shape[1]), np.diff(K.indptr))


def diagonal_entries(K: sp.csc_matrix) -> np.ndarray:
    """The positions of K's diagonal in K.data (the pattern holds every diagonal entry)."""
    return np.flatnonzero(K.indices == entry_columns(K))


class _SymmetricOrder:
    """A symmetric permutation of a fixed CSC pattern, K[p][:, p] with p = new_to_old,
    applied to any matrix of that pattern by one gather of its values."""

    def __init__(self, K: sp.csc_matrix, perm_c: np.ndarray):
        self.old_to_new = np.asarray(perm_c, dtype=np.int64)       # SuperLU's column order
        self.new_to_old = np.argsort(self.old_to_new)
        p = self.new_to_old
        positions = sp.csc_matrix((np.arange(1.0, K.nnz + 1), K.indices, K.indptr), shape=K.shape)
        permuted = positions[p][:, p].tocsc()
        permuted.sort_indices()
        self.gather = permuted.data.astype(np.int64) - 1
        self.indices, self.indptr, self.shape = permuted.indices, permuted.indptr, K.shape

    def matrix(self, K: sp.csc_matrix) -> sp.csc_matrix:
        return sp.csc_matrix((K.data[self.gather], self.indices, self.indptr), shape=self.shape)


def _splu(A: sp.csc_matrix, permc_spec: str, threshold: float = DIAG_PIVOT):
    """SuperLU's LU of A in symmetric mode, with the diagonal-pivot ``threshold``."""
    return spla.splu(A, permc_spec=permc_spec, diag_pivot_thresh=threshold, options={"SymmetricMode": True})


def _pymetis():
    """The pymetis module, or None where it is not installed or does not import."""
    try:
        import pymetis
    except ImportError:
        return None
    return pymetis


def metis_version() -> str | None:
    """The version of pymetis (METIS's nested dissection) that orders the tangent here, or None."""
    module = _pymetis()
    return None if module is None else str(module.version)


def nested_dissection(K: sp.csc_matrix) -> np.ndarray | None:
    """METIS's nested-dissection order (old -> new equation numbers) of the graph of K's
    symmetric pattern, or None where pymetis is not installed."""
    pymetis = _pymetis()
    if pymetis is None:
        return None
    columns = entry_columns(K)
    off = K.indices != columns
    starts = np.concatenate([[0], np.cumsum(np.bincount(columns[off], minlength=K.shape[0]))])
    _, old_to_new = pymetis.nested_dissection(pymetis.CSRAdjacency(starts, K.indices[off]))
    return np.asarray(old_to_new, dtype=np.int64)


def fill_reducing_order(K: sp.csc_matrix) -> _SymmetricOrder:
    """The symmetric order of K's fixed pattern with the smaller LU: SuperLU's minimum
    degree on K^T + K, or METIS's nested dissection of that graph (pymetis, where it is
    installed), compared on a diagonally dominant matrix of the pattern, on which SuperLU
    pivots on the diagonal, so that the choice depends on the pattern alone. Measured on
    the sail (L + U entries, factorization): minimum degree has 4-7 % fewer at 12 x 12 and
    24 x 24, nested dissection 8-16 % fewer and a factorization 1.2-1.4 times faster at
    100 x 100; where the two change places depends on the lattice (the clamped square
    takes nested dissection at 16 x 16). Costs two factorizations, once per pattern."""
    pattern = sp.csc_matrix((np.full(K.nnz, -1.0), K.indices, K.indptr), shape=K.shape)
    pattern.data[diagonal_entries(K)] = 1.0 + np.diff(K.indptr)      # each column's entries, +1
    first = _splu(pattern, "MMD_AT_PLUS_A")
    best, fill = _SymmetricOrder(K, first.perm_c), first.L.nnz + first.U.nnz
    dissection = nested_dissection(K)
    if dissection is not None:
        order = _SymmetricOrder(K, dissection)
        lu = _splu(order.matrix(pattern), "NATURAL")
        if lu.L.nnz + lu.U.nnz < fill:
            best = order
    return best


class TangentLU:
    """Solves with tangents of one fixed sparse pattern, each factorized in the order
    :func:`fill_reducing_order` chose for the first (``order``)."""

    def __init__(self):
        self.order: _SymmetricOrder | None = None

    def solve(self, K: sp.csc_matrix, rhs: np.ndarray):
        """U with K U = rhs (K without a zero diagonal), and a function that solves with the
        same factorization; ValueError if K is singular."""
        try:
            if self.order is None:
                self.order = fill_reducing_order(K)
            order = self.order
            A, b = order.matrix(K), rhs[order.new_to_old]
            for threshold in (DIAG_PIVOT, 1.0):
                lu = _splu(A, "NATURAL", threshold)
                U = lu.solve(b)[order.old_to_new]
                if np.linalg.norm(K @ U - rhs) <= 1e-8 * np.linalg.norm(rhs):
                    break
        except RuntimeError as exc:
            raise ValueError(f"singular system ({exc}); check the boundary conditions") from exc
        return U, lambda b: lu.solve(b[order.new_to_old])[order.old_to_new]
