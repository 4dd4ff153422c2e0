"""Biot–Savart law for the straight vortex filaments of a lattice, vectorized over
(field points x filaments).

A segment from a to b of unit circulation induces at p, with r1 = p - a and r2 = p - b,

    v = (r1 x r2) (|r1| + |r2|) / (4 pi [|r1| |r2| (|r1| |r2| + r1.r2) + core^2 |b - a|^2 / 2]),

and a semi-infinite leg that starts at c and runs to infinity along the unit vector u,

    v = (u x r) / (4 pi [|r| (|r| - u.r) + core^2 / 2]),    r = p - c.

Without the core terms both are exact (Katz & Plotkin, *Low-Speed Aerodynamics*, Sec. 2.11);
with them the velocity at a small distance d from a filament is d / (2 pi (d^2 + core^2))
instead of 1 / (2 pi d), so points on a filament line get a finite (zero) velocity.

The filaments join the points of a grid x (A x B points): segments *along* the first index
x[a, b] -> x[a+1, b], segments *across* from x[a, b] to x[a, b+1] at every ``step``-th a
(the first ``across_rows`` of those only, if given: a lattice's lines continue into its
wake, which has no across segments), and a semi-infinite *leg* from each last point
x[A-1, b]. The distances |p - x| are computed once
per grid point and shared by all segments ending there; with the points flattened a-major,
every along segment joins point f to point f + B, so all along arrays are contiguous.
Every product is expanded in p,
|p - x|^2 = |p|^2 - 2 p.x + |x|^2, r1.r2 = |p|^2 - p.(a + b) + a.b and
r1 x r2 = p x (a - b) + a x b, so that each is one matrix product over (points x filaments).
Coordinates are taken relative to the grid's centroid; the expansion then costs about
eps (extent / distance)^2 in relative accuracy (1e-10 at a thousandth of the extent).
Points are processed in row blocks (each (rows x grid points) temporary at most
``chunk_bytes``; a worker holds about six), one thread per worker, each with its own reused
work arrays, so memory stays bounded whatever the lattice size.

Where numba imports, the same law runs compiled (:mod:`memwing.biot_savart_compiled`;
``compiled=None``, the default; ``False``: this NumPy path; ``True``: compiled or an
error; :class:`memwing.vortex_lattice.VortexLattice` takes it from 500 panels on): each
pair formed directly, without the expansion and its loss of accuracy, and without (points
x filaments) temporaries; on 2 cores 4 times faster for the rings of 144 to 2,500 panels
and 6 times for 10,000, 2.3-8 times for the velocities (8 at 10,000).
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .compiled import load as load_kernels, pick

FOUR_PI = 4.0 * np.pi
# OpenBLAS computes a product with m*n*k at most this on the calling thread; the products
# here are cut into column tiles below it, so that the worker threads do not contend for
# the BLAS thread pool (which made assembly several times slower on 2 cores).
BLAS_SERIAL = 2**18
# the least (point, filament) pairs a compiled block is given: about 0.5 ms of work at 2 ns a
# pair, against about 0.1-0.2 ms to start a worker thread and wait for it
MIN_BLOCK_PAIRS = 2**18


def _warm_up(kernels) -> None:
    """Compile (or load from numba's cache) every kernel, on a grid of 2 x 2 points."""
    square = Filaments(np.eye(3)[:2, None] + [[[0, 0, 0], [0, 1, 0]]], [1.0, 0, 0], 0.0, compiled=False)
    square._compiled = kernels
    square.velocity(np.ones((1, 3)), np.ones(2), np.ones(2), np.ones(2))
    square.normal_wash(np.ones((1, 3)), np.ones((1, 3)), lambda *washes: None)
    square.ring_wash(np.ones((1, 3)), np.ones((1, 3)))


@functools.cache
def compiled_kernels():
    """The module of compiled kernels, or None where they do not run (:func:`memwing.compiled.load`);
    the answer is kept for the process."""
    return load_kernels("biot_savart_compiled", _warm_up, "Biot–Savart kernels")


def _rows5(p: np.ndarray) -> np.ndarray:
    """[p, 1, |p|^2] for each point: the left factor of every expanded product."""
    return np.column_stack([p, np.ones(len(p)), np.einsum("ij,ij->i", p, p)])


def _columns(*blocks) -> np.ndarray:
    return np.ascontiguousarray(np.column_stack(blocks).T)


class _Segments:
    """Right-hand factors of the expanded products for segments a -> b."""

    def __init__(self, a, b, core):
        a, b = a.reshape(-1, 3), b.reshape(-1, 3)
        ones = np.ones(len(a))
        self.dot5 = _columns(-(a + b), np.einsum("ij,ij->i", a, b), ones)  # r1.r2
        self.cross6 = _columns(a - b, np.cross(a, b)) / FOUR_PI           # (r1 x r2) / 4 pi
        length2 = np.einsum("ij,ij->i", a - b, a - b)
        # a zero-length segment (a degenerate tip's side line) induces exactly nothing
        # (r1 x r2 = a x a = 0); a core term > 0 keeps its 0 / 0 finite at its own point
        self.core = 0.5 * core**2 * np.where(length2 > 0, length2, 1.0)
        self.size = len(a)


class Filaments:
    """Unit-strength filaments on a grid of points (A, B, 3); see the module docstring."""

    def __init__(self, points, u, core: float, step: int = 1, chunk_bytes: int = 2**21,
                 workers: int | None = None, across_rows: int | None = None,
                 compiled: bool | None = None):
        x = np.asarray(points, dtype=float)
        self.shape = x.shape[:2]
        self.step = step
        # the rows a of the across segments: a = 0, step, ..., step (across_rows - 1)
        n_across = -(-self.shape[0] // step) if across_rows is None else int(across_rows)
        if not 1 <= n_across <= -(-self.shape[0] // step):
            raise ValueError(f"across_rows must lie in [1, {-(-self.shape[0] // step)}], got {across_rows!r}")
        self._across_rows = slice(0, step * (n_across - 1) + 1, step)
        self.origin = x.reshape(-1, 3).mean(axis=0)
        x = x - self.origin
        self.u = np.asarray(u, dtype=float) / np.linalg.norm(u)
        self._x5 = _columns(-2.0 * x.reshape(-1, 3), np.einsum("ijk,ijk->ij", x, x).ravel(),
                            np.ones(x.shape[0] * x.shape[1]))                # |p - x|^2
        self._along = _Segments(x[:-1], x[1:], core)
        self._across = _Segments(x[self._across_rows, :-1], x[self._across_rows, 1:], core)
        self._legs = x[-1]
        self._leg_core = 0.5 * core**2
        self.rows = max(1, int(chunk_bytes) // (8 * self._x5.shape[1]))
        self.workers = workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                   else os.cpu_count())
        self._compiled = pick(compiled, True, compiled_kernels, "biot_savart_compiled", "Biot–Savart kernels")
        # the compiled kernels' layout: grid points (3, G), flat starts of the across rows
        self._X = np.ascontiguousarray(x.reshape(-1, 3).T)
        self._across_starts = np.arange(self._across_rows.start, self._across_rows.stop,
                                        step, dtype=np.int64) * self.shape[1]
        self._cores = (self._along.core.ravel(), self._across.core.ravel())

    @property
    def n_filaments(self) -> int:
        """Along and across segments and legs."""
        return self._along.size + self._across.size + self.shape[1]

    def _points(self, p, n=None):
        """p (M, 3) relative to the origin and, if given, the directions n as (D, M, 3)."""
        p = np.asarray(p, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be of shape (M, 3), got {p.shape}")
        if n is None:
            return p - self.origin
        n = np.asarray(n, dtype=float)
        n = n[None] if n.ndim == 2 else n
        if n.ndim != 3 or n.shape[1:] != p.shape:
            raise ValueError(f"directions must be of shape (M, 3) or (D, M, 3) for {len(p)} points, got {n.shape}")
        return p - self.origin, n

    def _skip(self, skip, n_points: int) -> np.ndarray:
        """Per point the flat index of an across segment left out, -1 for none (None: none)."""
        if skip is None:
            return np.full(n_points, -1, dtype=np.int64)
        skip = np.ascontiguousarray(skip, dtype=np.int64)
        if skip.shape != (n_points,) or skip.size and not -1 <= skip.min() <= skip.max() < self._across.size:
            raise ValueError(f"a left-out segment needs one across-segment index in [-1, {self._across.size}) "
                             f"per point ({n_points}), got shape {skip.shape}")
        return skip

    def _rows_per_thread(self, n_points: int, pairs_per_point: int) -> int:
        """Rows of a block for the compiled kernels: one block per worker, but at least
        MIN_BLOCK_PAIRS (point, filament) pairs in a block, so that a small call (a wake
        node row, a coarse lattice) starts no thread it would wait for longer than it works."""
        return max(-(-n_points // self.workers), -(-MIN_BLOCK_PAIRS // max(pairs_per_point, 1)))

    def _compiled_args(self):
        return (self._X, self.shape[1], self._across_starts, *self._cores, self.u, self._leg_core)

    def _blocks(self, n_points: int, fn, sizes, rows: int | None = None):
        """Call fn(rows, work) over row blocks, each thread with its own work arrays, one
        (rows, s) array per entry s of ``sizes``. The blocks are of equal size, as many as the
        workers (or a multiple), so that no worker waits for another's extra block (576
        points: 4 x 144 rows instead of 218, 218, 140); at most ``rows`` (default: a
        ``chunk_bytes`` temporary per grid point) rows each."""
        if n_points == 0:
            return
        n_blocks = -(-n_points // (rows or self.rows))
        if n_blocks > 1:
            n_blocks = -(-n_blocks // self.workers) * self.workers
        rows = -(-n_points // n_blocks)
        blocks = [slice(k, min(k + rows, n_points)) for k in range(0, n_points, rows)]
        m = min(rows, n_points)

        def run(part):
            work = [np.empty((m, s)) for s in sizes]
            for r in part:
                fn(r, [w[: r.stop - r.start] for w in work])

        n = min(self.workers, len(blocks))
        if n == 1:  # one block: no thread to start (small lattices, every coupled step)
            return run(blocks)
        with ThreadPoolExecutor(n) as pool:
            list(pool.map(run, [blocks[k::n] for k in range(n)]))

    @staticmethod
    def _matmul(left, right, out):
        """out = left (m, k) @ right (k, n) in column tiles that BLAS runs on this thread."""
        width = max(1, BLAS_SERIAL // (right.shape[0] * len(left)))
        for c in range(0, right.shape[1], width):
            np.matmul(left, right[:, c:c + width], out=out[:, c:c + width])
        return out

    def _kernels(self, p, work):
        """Scalar factors: v = K (r1 x r2) for the along (m, (A-1) B) and across segments
        (m, across rows (B-1)), v = K_leg (u x r) for the legs (m, B). Returns them and the
        free work arrays."""
        m, (n_a, n_b) = len(p), self.shape
        dist, *spare = work
        p5 = _rows5(p)
        self._matmul(p5, self._x5, dist)
        np.sqrt(np.maximum(dist, 0.0, out=dist), out=dist)
        r = dist.reshape(m, n_a, n_b)
        pairs = ((self._along, dist[:, :-n_b], dist[:, n_b:], spare[:3]),
                 (self._across, r[:, self._across_rows, :-1], r[:, self._across_rows, 1:], spare[3:]))
        kernels, free = [], []
        for seg, ra, rb, (k, rab, den) in pairs:
            shape = ra.shape
            rab = rab.reshape(shape)
            np.multiply(ra, rb, out=rab)
            self._matmul(p5, seg.dot5, den)
            den = den.reshape(shape)
            den += rab
            den *= rab
            den += seg.core.reshape(shape[1:])
            k = np.add(ra, rb, out=k.reshape(shape))
            k /= den
            kernels.append(k.reshape(m, -1))
            free.append(rab.reshape(m, -1))
        rc = dist[:, -n_b:]
        leg = rc - (p @ self.u)[:, None] + self._legs @ self.u
        leg *= rc
        leg += self._leg_core
        kernels.append(np.reciprocal(leg, out=leg))
        return kernels, free

    def normal_wash(self, p, n, combine):
        """v . n per unit strength at points p (M, 3) along unit vectors n: (M, 3), or
        (D, M, 3) for D directions at each point, which share one kernel evaluation.

        For each row block and direction d, ``combine(rows, d, along, across, legs)``
        receives the velocities along n[d] of every along (m, A-1, B) and across segment
        (m, across rows, B-1) and every leg (m, B); the arrays are reused after it returns."""
        p, n = self._points(p, n)
        n_a, n_b = self.shape
        if self._compiled is not None:
            return self._compiled_wash(p, n, combine)

        def block(r, work):
            pr, m = p[r], len(p[r])
            (k_along, k_across, k_leg), free = self._kernels(pr, work)
            for d, nr in enumerate(n[:, r]):
                left = np.column_stack([np.cross(nr, pr), nr])
                washes = []
                for k, seg, out in ((k_along, self._along, free[0]), (k_across, self._across, free[1])):
                    washes.append(np.multiply(self._matmul(left, seg.cross6, out), k, out=out))
                w = np.cross(nr, self.u) / FOUR_PI  # (u x r).n = (n x u).(p - c)
                leg = k_leg * (np.einsum("ij,ij->i", w, pr)[:, None] - w @ self._legs.T)
                combine(r, d, washes[0].reshape(m, n_a - 1, n_b), washes[1].reshape(m, -1, n_b - 1), leg)

        self._blocks(len(p), block, self._numpy_work)

    def ring_wash(self, p, n, skip=None) -> np.ndarray:
        """(D, M, R (B-1)): the velocity along n (as in :meth:`normal_wash`) at points p per
        unit circulation of each ring of the grid, R its across rows, in the order r (B-1) + j.
        Ring (r, j) is the closed loop of across segment (r, j), line j+1 from across row r
        to the next, across segment (r+1, j) reversed and line j back; the last row's rings
        run on to infinity along the rest of their lines and the legs (horseshoes).
        ``skip[m]`` >= 0: the flat index of an across segment left out at p[m] (a point on it:
        its velocity there is zero)."""
        q, n = self._points(p, n)
        n_b = self.shape[1]
        if n_b < 2:
            raise ValueError("rings need at least two lines (B >= 2)")
        n_rows = self._across.size // (n_b - 1)
        out = np.empty((len(n), len(q), n_rows * (n_b - 1)))
        skip = self._skip(skip, len(q))
        if self._compiled is not None:
            def block(r, work):   # one direction at a time: each its own C-ordered output
                for d in range(len(n)):
                    self._compiled.ring_wash(q[r], np.ascontiguousarray(n[d:d + 1, r]), *self._compiled_args(),
                                             skip[r], np.empty(self._X.shape[1]), np.empty(self.n_filaments),
                                             np.empty((n_rows, n_b)), out[d:d + 1, r])

            self._blocks(len(q), block, [], rows=self._rows_per_thread(len(q), len(n) * self.n_filaments))
            return out
        step = self.step

        def combine(r, d, along, across, legs):
            m, on = len(legs), np.flatnonzero(skip[r] >= 0)
            across[on, skip[r][on] // (n_b - 1), skip[r][on] % (n_b - 1)] = 0.0
            pieces = np.empty((m, n_rows, n_b))   # each line from one across row to the next
            np.add.reduce(along[:, :step * (n_rows - 1)].reshape(m, n_rows - 1, step, n_b), axis=2,
                          out=pieces[:, :-1])
            np.add(along[:, step * (n_rows - 1):].sum(axis=1), legs, out=pieces[:, -1])
            ring = out[d, r].reshape(m, n_rows, n_b - 1)
            np.subtract(pieces[:, :, 1:], pieces[:, :, :-1], out=ring)
            ring += across
            ring[:, :-1] -= across[:, 1:]

        self.normal_wash(p, n, combine)
        return out

    @property
    def _numpy_work(self):
        return [self._x5.shape[1]] + 3 * [self._along.size] + 3 * [self._across.size]

    def _compiled_wash(self, p, n, combine):
        """normal_wash by the compiled kernel: per row block the washes along every direction,
        then ``combine`` for each, in the worker threads."""
        (n_a, n_b), n_dir = self.shape, len(n)
        sizes = (self._along.size, self._across.size, n_b)

        def block(r, work):
            m = r.stop - r.start
            along, across, legs = (w.reshape(m, n_dir, s) for w, s in zip(work, sizes))
            self._compiled.normal_wash(p[r], np.ascontiguousarray(n[:, r]), *self._compiled_args(),
                                       np.empty(self._X.shape[1]), along, across, legs)
            for d in range(n_dir):
                combine(r, d, along[:, d].reshape(m, n_a - 1, n_b), across[:, d].reshape(m, -1, n_b - 1),
                        legs[:, d])

        self._blocks(len(p), block, [n_dir * s for s in sizes])

    def velocity(self, p, along, across, legs, on_across=None) -> np.ndarray:
        """Velocity (M, 3) at points p from filaments of strengths ``along`` (A-1, B),
        ``across`` (across rows, B-1) and ``legs`` (B,).

        ``on_across[m]``: the flat index of an across segment that p[m] lies on (a
        bound-vortex mid-point), left out: its velocity there is zero, which the core would
        turn into 0 * (1 / core^2), i.e. noise (-1: none)."""
        p = self._points(p)
        skip = self._skip(on_across, len(p))
        along, across, legs = (np.ascontiguousarray(g, dtype=float).ravel() for g in (along, across, legs))
        for name, g, size in (("along", along, self._along.size), ("across", across, self._across.size),
                              ("legs", legs, self.shape[1])):
            if g.size != size:
                raise ValueError(f"{name} strengths: {g.size} values for {size} filaments")
        if self._compiled is not None:
            return self._compiled_velocity(p, along, across, legs, skip)
        weights = [np.ascontiguousarray((seg.cross6 * np.ravel(g)).T)
                   for seg, g in ((self._along, along), (self._across, across))]
        leg_weights = np.column_stack([np.ones(len(legs)), self._legs]) * legs[:, None] / FOUR_PI
        v = np.empty((len(p), 3))

        def block(r, work):
            pr = p[r]
            (k_along, k_across, k_leg), _ = self._kernels(pr, work)
            on = np.flatnonzero(skip[r] >= 0)
            k_across[on, skip[r][on]] = 0.0
            g = sum(_tiled_matvec(k, w) for k, w in ((k_along, weights[0]), (k_across, weights[1])))
            h = k_leg @ leg_weights
            v[r] = np.cross(pr, g[:, :3]) + g[:, 3:] + np.cross(self.u, pr * h[:, :1] - h[:, 1:])

        self._blocks(len(p), block, self._numpy_work)
        return v

    def _compiled_velocity(self, p, along, across, legs, skip):
        """velocity by the compiled kernel: no temporaries but a distance per grid point."""
        v = np.empty((len(p), 3))

        def block(r, work):
            self._compiled.velocity(p[r], *self._compiled_args(), np.empty(self._X.shape[1]), along, across,
                                    legs, skip[r], v[r])

        self._blocks(len(p), block, [], rows=self._rows_per_thread(len(p), self.n_filaments))
        return v


def _tiled_matvec(k, w):
    """k (m, S) @ w (S, 6) in row tiles of w that BLAS runs on this thread."""
    width = max(1, BLAS_SERIAL // (w.shape[1] * len(k)))
    return sum(k[:, c:c + width] @ w[c:c + width] for c in range(0, w.shape[0], width))
