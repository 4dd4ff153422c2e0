"""Compiled (numba) kernels of :class:`memwing.biot_savart.Filaments`: the same Biot–Savart
law (that module's docstring), each (point, segment) pair formed directly in registers,
r1 = p - a, r2 = p - b, instead of NumPy's expanded products over (points x filaments).

Each point's distances to the grid points are computed once and shared by the segments
that end there (in ``dist``, a work array of one entry per grid point), as in the NumPy
path (for each direction anew where a call has several). No (points x filaments)
temporaries: ``velocity`` sums over the filaments per point, ``ring_wash`` combines one
point's washes into its rings' while they are in cache, ``normal_wash`` writes one row
block's washes. The direct form is also the more accurate: next to a segment the
expansion's cancellations cost 4e-7 of the largest wash (points 1e-5 m off a cambered line
of segments 10 m from the origin), the direct form 3e-11.

The kernels release the GIL: the caller's threads run row blocks side by side, as they do
NumPy's. ``error_model="numpy"`` lets LLVM vectorize the loops (numba's default gives ``/``
Python's zero check, a branch per division, which kept them scalar: 4-8 ns a pair instead
of 2), and every inner loop indexes views that start where its segments do by its own
counter, without index arithmetic.
"""

from __future__ import annotations

import numba as nb
import numpy as np

INV_FOUR_PI = 0.25 / np.pi


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def _distances(px, py, pz, X, dist):
    X0, X1, X2 = X[0], X[1], X[2]
    for g in range(X.shape[1]):
        dx, dy, dz = px - X0[g], py - X1[g], pz - X2[g]
        dist[g] = np.sqrt(dx * dx + dy * dy + dz * dz)


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True, inline="always")
def _pair(ax, ay, az, bx, by, bz, ra, rb, core):
    """r1 x r2 and its factor (|r1| + |r2|) / (|r1| |r2| (|r1| |r2| + r1.r2) + core) for one
    segment (the module docstring of memwing.biot_savart, without the 4 pi)."""
    rab = ra * rb
    k = (ra + rb) / (rab * (rab + ax * bx + ay * by + az * bz) + core)
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx, k


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True, inline="always")
def _leg(rx, ry, rz, rc, u, core):
    """u x r and its factor 1 / (|r| (|r| - u.r) + core) for one semi-infinite leg."""
    k = 1.0 / (rc * (rc - (u[0] * rx + u[1] * ry + u[2] * rz)) + core)
    return u[1] * rz - u[2] * ry, u[2] * rx - u[0] * rz, u[0] * ry - u[1] * rx, k


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def _segment_wash(px, py, pz, nx, ny, nz, X, dist, a, b, n, core, out):
    """out[s] = velocity along n at p of the unit segment from grid point a + s to b + s."""
    a0, a1, a2, da = X[0, a:], X[1, a:], X[2, a:], dist[a:]
    b0, b1, b2, db = X[0, b:], X[1, b:], X[2, b:], dist[b:]
    for s in range(n):
        cx, cy, cz, k = _pair(px - a0[s], py - a1[s], pz - a2[s], px - b0[s], py - b1[s], pz - b2[s],
                              da[s], db[s], core[s])
        out[s] = INV_FOUR_PI * k * (cx * nx + cy * ny + cz * nz)


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def _segment_velocity(px, py, pz, X, dist, a, b, n, core, strength):
    """Velocity at p of the segments from grid points a + s to b + s of the strengths."""
    a0, a1, a2, da = X[0, a:], X[1, a:], X[2, a:], dist[a:]
    b0, b1, b2, db = X[0, b:], X[1, b:], X[2, b:], dist[b:]
    vx = vy = vz = 0.0
    for s in range(n):
        cx, cy, cz, k = _pair(px - a0[s], py - a1[s], pz - a2[s], px - b0[s], py - b1[s], pz - b2[s],
                              da[s], db[s], core[s])
        k *= strength[s]
        vx += k * cx
        vy += k * cy
        vz += k * cz
    return vx, vy, vz


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def _point_wash(px, py, pz, nx, ny, nz, X, B, across_starts, core_along, core_across, u, leg_core,
                dist, along, across, legs):
    """The washes along n at p of every along, across and leg filament (one point)."""
    n_along = X.shape[1] - B
    _segment_wash(px, py, pz, nx, ny, nz, X, dist, 0, B, n_along, core_along, along)
    for r in range(across_starts.shape[0]):
        k = r * (B - 1)
        _segment_wash(px, py, pz, nx, ny, nz, X, dist, across_starts[r], across_starts[r] + 1,
                      B - 1, core_across[k:], across[k:])
    c0, c1, c2, dc = X[0, n_along:], X[1, n_along:], X[2, n_along:], dist[n_along:]
    for j in range(B):
        cx, cy, cz, k = _leg(px - c0[j], py - c1[j], pz - c2[j], dc[j], u, leg_core)
        legs[j] = INV_FOUR_PI * k * (cx * nx + cy * ny + cz * nz)


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def normal_wash(p, n, X, B, across_starts, core_along, core_across, u, leg_core,
                dist, along, across, legs):
    """Velocity along n[d, m] at p[m] (m, 3) per unit strength: of the along segments
    f -> f + B (f < G - B) into along[m, d], of the across segments of the rows starting at
    across_starts into across[m, d] (row-major), of the legs from the last B grid points
    into legs[m, d]. X: grid points (3, G); dist: work array (G,)."""
    for i in range(p.shape[0]):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        _distances(px, py, pz, X, dist)
        for d in range(n.shape[0]):
            _point_wash(px, py, pz, n[d, i, 0], n[d, i, 1], n[d, i, 2], X, B, across_starts, core_along,
                        core_across, u, leg_core, dist, along[i, d], across[i, d], legs[i, d])


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def ring_wash(p, n, X, B, across_starts, core_along, core_across, u, leg_core, skip,
              dist, segments, pieces, out):
    """out[d, m, r (B-1) + j]: velocity along n[d, m] at p[m] (m, 3) per unit circulation of
    the ring (r, j) of :meth:`memwing.biot_savart.Filaments.ring_wash`; skip[m] >= 0: an
    across segment (flat index) left out at p[m]. Work arrays: ``dist`` (G,), ``segments``
    (one entry per filament), ``pieces`` (across rows, B)."""
    n_along, n_rows = X.shape[1] - B, across_starts.shape[0]
    n_across = n_rows * (B - 1)
    along, across, legs = segments[:n_along], segments[n_along:n_along + n_across], segments[n_along + n_across:]
    for i in range(p.shape[0]):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        _distances(px, py, pz, X, dist)
        for d in range(n.shape[0]):
            _point_wash(px, py, pz, n[d, i, 0], n[d, i, 1], n[d, i, 2], X, B, across_starts, core_along,
                        core_across, u, leg_core, dist, along, across, legs)
            if skip[i] >= 0:
                across[skip[i]] = 0.0
            # the piece of each line from one across row to the next (the last: to infinity)
            pieces[:] = 0.0
            row = 0
            for a in range(n_along // B):
                if row + 1 < n_rows and a * B >= across_starts[row + 1]:
                    row += 1
                piece, seg = pieces[row], along[a * B:]
                for j in range(B):
                    piece[j] += seg[j]
            piece = pieces[n_rows - 1]
            for j in range(B):
                piece[j] += legs[j]
            # ring (r, j): across r, out along line j + 1, across r + 1 reversed, back along line j
            for r in range(n_rows):
                piece, bound, ring = pieces[r], across[r * (B - 1):], out[d, i, r * (B - 1):]
                for j in range(B - 1):
                    ring[j] = piece[j + 1] - piece[j] + bound[j]
                if r + 1 < n_rows:
                    bound = across[(r + 1) * (B - 1):]
                    for j in range(B - 1):
                        ring[j] -= bound[j]


@nb.njit(fastmath=True, error_model="numpy", cache=True, nogil=True)
def velocity(p, X, B, across_starts, core_along, core_across, u, leg_core, dist,
             along, across, legs, skip, v):
    """v[m] = velocity at p[m] (m, 3) of the along, across and leg filaments (layout of
    :func:`normal_wash`) of strengths ``along``, ``across`` and ``legs``; skip[m] >= 0: an
    across segment (flat index) left out at p[m]."""
    G = X.shape[1]
    n_along = G - B
    for i in range(p.shape[0]):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        _distances(px, py, pz, X, dist)
        vx, vy, vz = _segment_velocity(px, py, pz, X, dist, 0, B, n_along, core_along, along)
        for r in range(across_starts.shape[0]):
            # the row's segments before and after a left-out one (not evaluated at all: on
            # its own line its kernel is 0 / 0 without a core)
            k, a = r * (B - 1), across_starts[r]
            cut = skip[i] - k if k <= skip[i] < k + B - 1 else B - 1
            wx, wy, wz = _segment_velocity(px, py, pz, X, dist, a, a + 1, cut, core_across[k:], across[k:])
            vx, vy, vz = vx + wx, vy + wy, vz + wz
            if cut < B - 2:
                wx, wy, wz = _segment_velocity(px, py, pz, X, dist, a + cut + 1, a + cut + 2, B - 2 - cut,
                                               core_across[k + cut + 1:], across[k + cut + 1:])
                vx, vy, vz = vx + wx, vy + wy, vz + wz
        c0, c1, c2, dc = X[0, n_along:], X[1, n_along:], X[2, n_along:], dist[n_along:]
        for j in range(B):
            cx, cy, cz, k = _leg(px - c0[j], py - c1[j], pz - c2[j], dc[j], u, leg_core)
            k *= legs[j]
            vx += k * cx
            vy += k * cy
            vz += k * cz
        v[i, 0], v[i, 1], v[i, 2] = INV_FOUR_PI * vx, INV_FOUR_PI * vy, INV_FOUR_PI * vz
