"""Biot–Savart law for straight vortex filaments, vectorized over (field points x filaments).

A segment from a to b of unit circulation induces at p, with r1 = p - a and r2 = p - b,

    v = (r1 x r2) (|r1| + |r2|) / (4 pi [|r1| |r2| (|r1| |r2| + r1.r2) + core^2 |b - a|^2 / 2]),

and a semi-infinite leg that starts at c and runs to infinity along the unit vector u,

    v = (u x r) / (4 pi [|r| (|r| - u.r) + core^2 / 2]),    r = p - c.

Without the core terms both are exact (Katz & Plotkin, *Low-Speed Aerodynamics*, Sec. 2.11);
with them the velocity at a small distance d from a filament is d / (2 pi (d^2 + core^2))
instead of 1 / (2 pi d), so points on a filament line get a finite (zero) velocity.

Every product is expanded in p, |p - a|^2 = |p|^2 - 2 p.a + |a|^2,
r1.r2 = |p|^2 - p.(a + b) + a.b and r1 x r2 = p x (a - b) + a x b, so that each becomes one
matrix product over (points x filaments). Coordinates are taken relative to the filaments'
centroid; the expansion then loses about eps (extent / distance)^2 in relative accuracy
(1e-9 at a thousandth of the extent).
The points are processed in row blocks (each (rows x filaments) temporary at most
``chunk_bytes``), one thread per worker, each with its own reused work arrays.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

FOUR_PI = 4.0 * np.pi
# OpenBLAS computes a product with m*n*k at most this on the calling thread; the products
# here are cut into column tiles below it, so that the worker threads do not contend for
# the BLAS thread pool (which made assembly several times slower on 2 cores).
BLAS_SERIAL = 2**18


def _rows5(p: np.ndarray) -> np.ndarray:
    """[p, 1, |p|^2] for each point: the left factor of every expanded product."""
    return np.column_stack([p, np.ones(len(p)), np.einsum("ij,ij->i", p, p)])


def _distance_cols(x: np.ndarray) -> np.ndarray:
    """(5, n) [-2 x, |x|^2, 1]: _rows5(p) @ this = |p - x|^2."""
    return np.ascontiguousarray(np.column_stack([-2.0 * x, np.einsum("ij,ij->i", x, x), np.ones(len(x))]).T)


class Filaments:
    """Unit-strength segments a[s] -> b[s] and semi-infinite legs from c[t] along u."""

    def __init__(self, a, b, c, u, core: float, chunk_bytes: int = 2**21, workers: int | None = None):
        a, b, c = (np.asarray(x, dtype=float).reshape(-1, 3) for x in (a, b, c))
        self.origin = np.concatenate([a, b, c]).mean(axis=0)
        a, b, c = a - self.origin, b - self.origin, c - self.origin
        self.u = np.asarray(u, dtype=float) / np.linalg.norm(u)
        self.n_segments, self.n_legs = len(a), len(c)
        self._a5, self._b5, self._c5 = _distance_cols(a), _distance_cols(b), _distance_cols(c)
        # r1.r2 = |p|^2 - p.(a + b) + a.b
        self._dot5 = np.ascontiguousarray(
            np.column_stack([-(a + b), np.einsum("ij,ij->i", a, b), np.ones(len(a))]).T)
        # r1 x r2 = p x (a - b) + a x b, with 1 / (4 pi)
        self._cross6 = np.ascontiguousarray(np.column_stack([a - b, np.cross(a, b)]).T) / FOUR_PI
        self._c = c
        self._cu = c @ self.u
        self._seg_core = 0.5 * core**2 * np.einsum("ij,ij->i", a - b, a - b)
        self._leg_core = 0.5 * core**2
        self.rows = max(1, int(chunk_bytes) // (8 * self.n_segments))
        width = max(1, BLAS_SERIAL // (6 * self.rows))
        self._tiles = [slice(k, k + width) for k in range(0, self.n_segments, width)]
        self.workers = workers or len(os.sched_getaffinity(0))

    def _blocks(self, n_points: int, fn):
        """Call fn(rows, work) over row blocks, each thread with its own work arrays."""
        blocks = [slice(k, min(k + self.rows, n_points)) for k in range(0, n_points, self.rows)]

        def run(part):
            m = min(self.rows, n_points)
            work = [np.empty((m, self.n_segments)) for _ in range(4)] + [np.empty((m, self.n_legs))]
            for r in part:
                fn(r, [w[: r.stop - r.start] for w in work])

        n = min(self.workers, len(blocks))
        with ThreadPoolExecutor(n) as pool:
            list(pool.map(run, [blocks[k::n] for k in range(n)]))

    def _matmul(self, left, right, out):
        """out = left (m, k) @ right (k, S), tile by tile."""
        for c in self._tiles:
            np.matmul(left, right[:, c], out=out[:, c])
        return out

    def _kernels(self, p, work):
        """Scalar factors K (m, S) and K_leg (m, T): v = K (r1 x r2), v = K_leg (u x r).
        K is left in work[0], K_leg in work[4]; work[2] is free afterwards."""
        ra, rb, rab, den, leg = work
        p5 = _rows5(p)
        for r, x5 in ((ra, self._a5), (rb, self._b5)):
            self._matmul(p5, x5, r)
            np.sqrt(np.maximum(r, 0.0, out=r), out=r)
        np.multiply(ra, rb, out=rab)
        self._matmul(p5, self._dot5, den)
        den += rab
        den *= rab
        den += self._seg_core
        ra += rb
        ra /= den
        np.matmul(p5, self._c5, out=leg)
        np.sqrt(np.maximum(leg, 0.0, out=leg), out=leg)
        den_leg = leg - (p @ self.u)[:, None] + self._cu
        den_leg *= leg
        den_leg += self._leg_core
        np.reciprocal(den_leg, out=leg)
        return ra, leg

    def normal_wash(self, p, n, combine):
        """v . n per unit strength at points p (M, 3) with unit normals n (M, 3).

        For each row block, ``combine(rows, seg, leg)`` receives the normal velocities of
        every segment (m, S) and leg (m, T); the arrays are reused after it returns."""
        p = np.asarray(p, dtype=float) - self.origin

        def block(r, work):
            pr, nr = p[r], n[r]
            k_seg, k_leg = self._kernels(pr, work)
            k_seg *= self._matmul(np.column_stack([np.cross(nr, pr), nr]), self._cross6, work[2])
            w = np.cross(nr, self.u) / FOUR_PI  # (u x r).n = (n x u).(p - c)
            k_leg *= np.einsum("ij,ij->i", w, pr)[:, None] - w @ self._c.T
            combine(r, k_seg, k_leg)

        self._blocks(len(p), block)

    def velocity(self, p, gamma_segments, gamma_legs, on_segment=None) -> np.ndarray:
        """Velocity (M, 3) at points p induced by all filaments with the given strengths.

        ``on_segment[m]``: index of a segment that p[m] lies on (a bound-vortex mid-point),
        left out: its velocity there is zero, but 0 * (1 / core^2) would only give noise."""
        p = np.asarray(p, dtype=float) - self.origin
        seg_weights = np.ascontiguousarray((self._cross6 * gamma_segments).T)
        leg_weights = np.column_stack([np.ones(self.n_legs), self._c]) * gamma_legs[:, None] / FOUR_PI
        v = np.empty((len(p), 3))

        def block(r, work):
            pr = p[r]
            k_seg, k_leg = self._kernels(pr, work)
            if on_segment is not None:
                k_seg[np.arange(len(pr)), on_segment[r]] = 0.0
            g = sum(k_seg[:, c] @ seg_weights[c] for c in self._tiles)
            h = k_leg @ leg_weights
            v[r] = np.cross(pr, g[:, :3]) + g[:, 3:] + np.cross(self.u, pr * h[:, :1] - h[:, 1:])

        self._blocks(len(p), block)
        return v
