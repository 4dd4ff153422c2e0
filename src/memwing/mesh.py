"""Structured quadrilateral lattices shared by the membrane and the vortex lattice.

An ``nc`` x ``ns`` lattice (chordwise x spanwise panels) has ``(nc+1)*(ns+1)`` nodes.
Node (i, j), i = 0..nc from the leading to the trailing edge and j = 0..ns along the
span, has the flat index ``k = j*(nc+1) + i``; panel (i, j) has ``p = j*nc + i`` and the
corner nodes (i, j), (i+1, j), (i+1, j+1), (i, j+1), which are the nodes 1..4 of the
bilinear element (paper Eq. A1e-h: r runs along i, s along j).

The x axis points chordwise toward the trailing edge, y along the span, z up.
Planforms whose chord vanishes at an edge (ellipse tips, the sail's head) have
coincident nodes there; :attr:`Mesh.representative` ties each node to the first node at
the same position so the structure moves them as one.

Shapes: rectangle, ellipse, the right-triangle sail, a quadrilateral, and a planform
given by spanwise stations (:func:`sections`: leading-edge points and chords, linear in
between, each station on a lattice line), of which the triangle is the two-station case.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

SPACINGS = ("uniform", "cosine", "cosine-le", "cosine-te")


def spacing(n: int, kind: str = "uniform") -> np.ndarray:
    """Fractions 0 = t_0 < ... < t_n = 1 of ``n`` intervals.

    ``cosine`` clusters toward both ends, ``cosine-te`` toward t = 1 (the trailing edge,
    as the paper suggests in Sec. III.B), ``cosine-le`` toward t = 0.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"number of intervals must be a positive integer, got {n!r}")
    t = np.linspace(0.0, 1.0, int(n) + 1)
    if kind == "uniform":
        return t
    if kind == "cosine":
        s = 0.5 * (1.0 - np.cos(np.pi * t))
    elif kind == "cosine-te":
        s = np.sin(0.5 * np.pi * t)
    elif kind == "cosine-le":
        s = 1.0 - np.cos(0.5 * np.pi * t)
    else:
        raise ValueError(f"unknown spacing {kind!r}; choose one of {SPACINGS}")
    s[0], s[-1] = 0.0, 1.0
    return s


@dataclass(frozen=True)
class Mesh:
    """Node positions of a structured lattice and its named node sets."""

    nodes: np.ndarray
    nc: int
    ns: int
    node_sets: dict = field(default_factory=dict)

    def __post_init__(self):
        nodes = np.asarray(self.nodes, dtype=float)
        if nodes.shape != ((self.nc + 1) * (self.ns + 1), 3):
            raise ValueError(
                f"a {self.nc}x{self.ns} lattice needs {(self.nc + 1) * (self.ns + 1)} x 3 "
                f"node coordinates, got shape {nodes.shape}"
            )
        if not np.all(np.isfinite(nodes)):
            raise ValueError("node coordinates must be finite")
        object.__setattr__(self, "nodes", nodes)

    @property
    def n_nodes(self) -> int:
        return (self.nc + 1) * (self.ns + 1)

    @property
    def n_panels(self) -> int:
        return self.nc * self.ns

    def node(self, i, j):
        """Flat index of node (i, j)."""
        return np.asarray(j) * (self.nc + 1) + np.asarray(i)

    @property
    def quads(self) -> np.ndarray:
        """(n_panels, 4) corner nodes of each panel in element order h1..h4."""
        i, j = np.meshgrid(np.arange(self.nc), np.arange(self.ns))
        i, j = i.ravel(), j.ravel()
        return np.stack(
            [self.node(i, j), self.node(i + 1, j), self.node(i + 1, j + 1), self.node(i, j + 1)],
            axis=1,
        )

    @property
    def representative(self) -> np.ndarray:
        """For every node, the lowest-numbered node at the same initial position."""
        scale = max(np.ptp(self.nodes, axis=0).max(), 1e-300)
        key = np.round(self.nodes / (scale * 1e-10)).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        return first[inverse.ravel()]

    def grid(self, positions=None) -> np.ndarray:
        """Positions (default: the initial nodes) as an (ns+1, nc+1, 3) array."""
        x = self.nodes if positions is None else np.asarray(positions, dtype=float)
        return x.reshape(self.ns + 1, self.nc + 1, 3)

    def with_nodes(self, nodes) -> "Mesh":
        """The same lattice and node sets at other positions."""
        return Mesh(np.asarray(nodes, dtype=float), self.nc, self.ns, dict(self.node_sets))


def panel_normals(grid: np.ndarray) -> np.ndarray:
    """Diagonal cross products (x(i+1,j+1) - x(i,j)) x (x(i,j+1) - x(i+1,j)) of a grid
    (ns+1, nc+1, 3): (ns, nc, 3), twice the panel area times its unit normal."""
    return np.cross(grid[1:, 1:] - grid[:-1, :-1], grid[1:, :-1] - grid[:-1, 1:])


def fold_defect(grid: np.ndarray, n: np.ndarray | None = None) -> str | None:
    """What makes a deformed lattice (ns+1, nc+1, 3) unusable, naming the first panel
    (i, j): a panel without area, one folded or self-intersecting (a corner turning against
    its normal), or normals flipped between neighbours; None if there is nothing.
    ``n``: the grid's :func:`panel_normals`, if they are at hand."""
    found = folded_panel(grid, n)
    return None if found is None else found[0]


def folded_panel(grid: np.ndarray, n: np.ndarray | None = None) -> tuple[str, tuple[int, int]] | None:
    """:func:`fold_defect`'s message and the first panel (i, j) it names; None if none."""
    n = panel_normals(grid) if n is None else n
    area = 0.5 * np.linalg.norm(n, axis=-1)
    extent = np.ptp(grid.reshape(-1, 3), axis=0).max()
    tol = 1e-12 * extent**2
    bad = np.argwhere(area <= tol)
    if bad.size:
        j, i = bad[0]
        return f"{len(bad)} panel(s) with zero area, first (i, j) = ({i}, {j})", (int(i), int(j))
    here = np.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]])   # h1..h4
    nxt, prev = np.roll(here, -1, axis=0), np.roll(here, 1, axis=0)
    signed = 0.5 * np.einsum("c...k,...k->c...", np.cross(nxt - here, prev - here), n) / (2 * area)
    bad = np.argwhere((signed < -tol).any(axis=0))
    if bad.size:
        j, i = bad[0]
        return f"{len(bad)} folded or self-intersecting panel(s), first (i, j) = ({i}, {j})", (int(i), int(j))
    for bad in (np.argwhere(np.einsum("...k,...k->...", n[1:], n[:-1]) < 0),
                np.argwhere(np.einsum("...k,...k->...", n[:, 1:], n[:, :-1]) < 0)):
        if bad.size:
            j, i = bad[0]
            return f"panel normals flip between neighbours (folded lattice) at panel (i, j) = ({i}, {j})", (int(i), int(j))
    return None


def physical_defect(initial: np.ndarray, current: np.ndarray, dp: np.ndarray) -> str | None:
    """Why a converged shape (ns+1, nc+1, 3) under panel pressures dp (p = j*nc + i) is no
    physical equilibrium of a membrane that started at ``initial``: a fold
    (:func:`fold_defect`), panels turned inside out against their initial orientation, or
    pressures doing negative work on the displacement (the membrane moved against its
    load, measured along the initial normals); None if there is none of these."""
    n0, n = panel_normals(initial), panel_normals(current)
    defect = fold_defect(current, n)
    if defect:
        return defect
    inverted = np.argwhere(np.einsum("...k,...k->...", n0, n) <= 0)
    if inverted.size:
        j, i = inverted[0]
        return f"{len(inverted)} panel(s) turned inside out against their initial orientation, first (i, j) = ({i}, {j})"
    u = current - initial
    u_panel = 0.25 * (u[:-1, :-1] + u[:-1, 1:] + u[1:, 1:] + u[1:, :-1])
    load = 0.5 * dp.reshape(n0.shape[:2])[..., None] * n0        # dp times area times unit initial normal
    work = float(np.sum(load * u_panel))
    scale = float(np.sum(np.abs(load * u_panel)))
    if work < -1e-9 * scale:
        return (f"the membrane moved against its load: the pressures do negative work "
                f"({work:.3g} J) on its displacement")
    return None


def _edge_sets(nc: int, ns: int, aliases: dict) -> dict:
    k = lambda i, j: np.asarray(j) * (nc + 1) + np.asarray(i)  # noqa: E731
    i_all, j_all = np.arange(nc + 1), np.arange(ns + 1)
    sets = {
        "leading_edge": k(0, j_all),
        "trailing_edge": k(nc, j_all),
        "root": k(i_all, 0),
        "tip": k(i_all, ns),
        "le_root": k(np.array([0]), 0),
        "te_root": k(np.array([nc]), 0),
        "le_tip": k(np.array([0]), ns),
        "te_tip": k(np.array([nc]), ns),
    }
    sets["perimeter"] = np.unique(np.concatenate([sets[n] for n in ("leading_edge", "trailing_edge", "root", "tip")]))
    sets["side_edges"] = np.unique(np.concatenate([sets["root"], sets["tip"]]))
    sets.update({alias: sets[name] for alias, name in aliases.items()})
    return sets


def _lattice(nc, y, x_le, chord, chordwise, camber, aliases, z_le=0.0) -> Mesh:
    """Nodes x = x_le_j + t_i c_j at the span stations y_j (arrays over j), at the height
    z_le_j plus an optional camber z(t, y)."""
    t = spacing(nc, chordwise)
    T, Y = np.meshgrid(t, y)  # (ns+1, nc+1)
    X = np.asarray(x_le)[:, None] + T * np.asarray(chord)[:, None]
    Z = np.broadcast_to(np.asarray(z_le, dtype=float)[..., None], X.shape)
    if camber is not None:
        Z = Z + camber(T, Y)
    nodes = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    return Mesh(nodes, nc, len(y) - 1, _edge_sets(nc, len(y) - 1, aliases))


def _check_sizes(**sizes):
    for name, value in sizes.items():
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be positive and finite, got {value!r}")


def rectangle(chord: float, span: float, nc: int, ns: int, chordwise="uniform",
              spanwise="uniform", camber: Callable | None = None, y0: float | None = None) -> Mesh:
    """Rectangle x in [0, chord], y in [y0, y0 + span] (default centred on y = 0)."""
    _check_sizes(chord=chord, span=span)
    y0 = -0.5 * span if y0 is None else y0
    y = y0 + span * spacing(ns, spanwise)
    return _lattice(nc, y, 0.0 * y, chord + 0.0 * y, chordwise, camber, {})


def ellipse(root_chord: float, span: float, nc: int, ns: int, chordwise="uniform",
            spanwise="cosine", camber: Callable | None = None) -> Mesh:
    """Elliptic planform c(y) = c0 sqrt(1 - (2y/b)^2) with a straight quarter-chord line
    at x = c0/4, y in [-b/2, b/2]; the chord vanishes at both tips."""
    _check_sizes(root_chord=root_chord, span=span)
    y = span * (spacing(ns, spanwise) - 0.5)
    c = root_chord * np.sqrt(np.clip(1.0 - (2.0 * y / span) ** 2, 0.0, None))
    return _lattice(nc, y, 0.25 * (root_chord - c), c, chordwise, camber, {})


def triangle(foot: float, luff: float, nc: int, ns: int, chordwise="uniform",
             spanwise="uniform", camber: Callable | None = None) -> Mesh:
    """Right-triangle sail: luff along the y axis from the tack (0, 0) to the head
    (0, luff), foot along x to the clew (foot, 0); chord c(y) = foot (1 - y/luff), so the
    top row of elements degenerates to triangles at the head: :func:`sections` of two stations."""
    _check_sizes(foot=foot, luff=luff)
    return sections([[0.0, 0.0, 0.0], [0.0, luff, 0.0]], [foot, 0.0], nc, ns, chordwise, spanwise, camber)


# the sail's names of the edge sets, which every planform given by sections has
SAIL_NAMES = {"luff": "leading_edge", "leech": "trailing_edge", "foot": "root",
              "head": "tip", "tack": "le_root", "clew": "te_root"}


def sections(le, chord, nc: int, ns: int, chordwise="uniform", spanwise="uniform",
             camber: Callable | None = None) -> Mesh:
    """A planform given by spanwise stations: leading-edge points ``le`` (S, 3), y strictly
    increasing, and chords (S,) running along +x from them (0 only at the first or last
    station). Leading edge, height and chord are linear in y between stations, each
    station lies on a lattice line (:func:`station_lines`), and an optional camber z(t, y)
    adds to the height. Node sets: the edges and corners, also by the sail's names."""
    le, chord = _check_stations(le, chord)
    y, k, u = station_lines(le[:, 1], ns, spanwise)
    at = lambda v: v[k] * (1.0 - u) + v[k + 1] * u  # noqa: E731  (exact at the stations)
    return _lattice(nc, y, at(le[:, 0]), at(chord), chordwise, camber, SAIL_NAMES, z_le=at(le[:, 2]))


def _check_stations(le, chord) -> tuple[np.ndarray, np.ndarray]:
    """The stations of :func:`sections` as arrays; ValueError naming the first bad one."""
    try:
        le, chord = np.array(le, dtype=float), np.array(chord, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("stations need leading-edge points [x, y, z] and chords as numbers") from None
    if len(le) < 2:
        raise ValueError(f"a planform needs two stations at least, got {len(le)}")
    if le.ndim != 2 or le.shape[1] != 3 or chord.shape != (len(le),):
        raise ValueError(f"stations need one leading-edge point [x, y, z] and one chord each, got "
                         f"points of shape {le.shape} and chords of shape {chord.shape}")
    last = len(le) - 1
    for k in range(len(le)):
        if not np.all(np.isfinite(le[k])):
            raise ValueError(f"the leading edge at station {k} must be finite, got {le[k].tolist()}")
        if not (np.isfinite(chord[k]) and chord[k] >= 0):
            raise ValueError(f"the chord at station {k} must be finite and >= 0, got {float(chord[k])!r}")
        if chord[k] == 0 and 0 < k < last:
            raise ValueError(f"the chord at station {k} is 0: only the first or the last station may "
                             "have a chord of 0 (a tip or a head)")
        if k and not le[k, 1] > le[k - 1, 1]:
            raise ValueError(f"y at station {k} ({float(le[k, 1])!r}) must be above y at station {k - 1} "
                             f"({float(le[k - 1, 1])!r}): stations run along the span, y strictly increasing")
    if not np.any(chord > 0):
        raise ValueError("every station has a chord of 0: the planform has no area")
    return le, chord


def segment_panels(y_stations, ns: int) -> np.ndarray:
    """Spanwise panels of each segment between consecutive stations: the ns panels shared
    in proportion to the segments' lengths in y, one at least each. Each segment takes its
    share rounded down (at least 1); the panels left over go one by one to the segments
    furthest below their share, and any too many come back from those furthest above it
    (ties: the first segment)."""
    lengths = np.diff(np.asarray(y_stations, dtype=float))
    if int(ns) != ns or ns < len(lengths):
        raise ValueError(f"{len(lengths) + 1} stations need ns >= {len(lengths)} spanwise panels "
                         f"(one per segment at least), got ns = {ns!r}")
    share = int(ns) * lengths / lengths.sum()
    n = np.maximum(np.floor(share).astype(int), 1)
    while n.sum() < ns:
        n[np.argmax(share - n)] += 1
    while n.sum() > ns:
        n[np.argmax(np.where(n > 1, n - share, -np.inf))] -= 1
    return n


def station_lines(y_stations, ns: int, kind: str = "uniform"):
    """The span stations y_j (ns+1,) of a lattice on which every station is a line: each
    segment takes :func:`segment_panels` panels spaced by ``kind`` within it. Also, for
    each line, its segment k and its fraction u = (y - y_k) / (y_k+1 - y_k) there."""
    ys = np.asarray(y_stations, dtype=float)
    n = segment_panels(ys, ns)
    last = len(n) - 1
    s = [spacing(count, kind)[: None if k == last else -1] for k, count in enumerate(n)]
    k = np.concatenate([np.full(len(t), k) for k, t in enumerate(s)])
    s = np.concatenate(s)
    y = ys[k] * (1.0 - s) + ys[k + 1] * s
    return y, k, (y - ys[k]) / (ys[k + 1] - ys[k])


def quadrilateral(corners, nc: int, ns: int, chordwise="uniform", spanwise="uniform") -> Mesh:
    """A tapered, swept planform: the bilinear map of four corners (x, y) in the order
    leading-edge root, trailing-edge root, trailing-edge tip, leading-edge tip. The root
    is the j = 0 edge; chords run from the leading edge (i = 0) toward +x."""
    c = np.asarray(corners, dtype=float)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"corners must be four finite [x, y] pairs, got {np.asarray(corners).tolist()!r}")
    edges = np.roll(c, -1, axis=0) - c
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    area = 0.5 * np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
    scale = np.ptp(c, axis=0).max() ** 2
    if not area > 1e-12 * scale or np.any(turns < -1e-12 * scale):
        raise ValueError("corners must make a convex quadrilateral of positive area, in the order "
                         "leading-edge root, trailing-edge root, trailing-edge tip, leading-edge tip "
                         "(counter-clockwise seen from +z, the tip at larger y)")
    if not (c[1, 0] - c[0, 0] > 0 and c[2, 0] - c[3, 0] >= 0):
        raise ValueError("the chords (leading edge to trailing edge, at the root and the tip) must "
                         "point toward +x, and the root chord must not vanish")
    T, S = np.meshgrid(spacing(nc, chordwise), spacing(ns, spanwise))     # (ns+1, nc+1)
    xy = ((1 - S)[..., None] * ((1 - T)[..., None] * c[0] + T[..., None] * c[1])
          + S[..., None] * ((1 - T)[..., None] * c[3] + T[..., None] * c[2]))
    nodes = np.concatenate([xy, np.zeros(T.shape + (1,))], axis=-1).reshape(-1, 3)
    return Mesh(nodes, nc, ns, _edge_sets(nc, ns, {}))


def over_xy(m: Mesh) -> bool:
    """Whether a lattice lies flat in the x-y plane, or over it without a fold (every panel's
    normal on the same side of the plane), so that (x, y) names each of its points once."""
    if np.ptp(m.nodes[:, 2]) <= 1e-9 * np.ptp(m.nodes[:, :2]):
        return True
    n = panel_normals(m.grid())
    up = n[..., 2] / np.maximum(np.linalg.norm(n, axis=-1), 1e-300)
    return bool(np.all(up > 1e-9) or np.all(up < -1e-9))


def transfer(source: Mesh, values: np.ndarray, target: Mesh) -> np.ndarray:
    """Nodal ``values`` (source.n_nodes, k) of a lattice carried to the nodes of another
    lattice of the same planform: piecewise-linear interpolation over a triangulation of
    the source's initial nodes in the x-y plane (coincident nodes counted once), nearest
    node outside it. Mesh sequencing starts a fine lattice from a coarse one's shape. The
    lattices lie flat in the x-y plane, or over it without a fold (sections with heights)."""
    from scipy.spatial import Delaunay, cKDTree    # not scipy.interpolate: 0.25 s to import against 0.08 s

    values = np.asarray(values, dtype=float)
    if values.shape[0] != source.n_nodes:
        raise ValueError(f"values must have one row per source node ({source.n_nodes}), got {values.shape}")
    own = np.unique(source.representative)
    points, known = source.nodes[own, :2], values[own].reshape(len(own), -1)
    if not (over_xy(source) and over_xy(target)):
        raise ValueError("transfer needs lattices that lie flat in the x-y plane or over it without a fold")
    p = target.nodes[:, :2]
    triangulation = Delaunay(points)
    simplex = triangulation.find_simplex(p)
    inside = simplex >= 0
    within = simplex[inside]
    T = triangulation.transform[within]          # barycentric maps: (m, 3, 2)
    b = np.einsum("mij,mj->mi", T[:, :2], p[inside] - T[:, 2])
    weights = np.column_stack([b, 1.0 - b.sum(axis=1)])
    out = np.empty((len(p), known.shape[1]))
    out[inside] = np.einsum("mk,mkc->mc", weights, known[triangulation.simplices[within]])
    if not inside.all():
        out[~inside] = known[cKDTree(points).query(p[~inside])[1]]
    return out.reshape((len(p),) + values.shape[1:])
