"""Load profiles from the panel pressures on a deformed lattice, whatever computed them.

Every function takes the node positions (Nn, 3) of an nc x ns lattice and the panel
pressure jumps dp (p = j*nc + i, positive along the panel normal, docs/fmus.md), so the
reports of a run come from the aero model's own output, with no lattice solve of memwing's.
The force on panel p is dp_p A_p n_p.
"""

from __future__ import annotations

import numpy as np

from .mesh import panel_normals
from .vortex_lattice import lift_direction


def panels(nodes, nc: int, ns: int) -> dict:
    """Per panel: ``centroid`` (Np, 3) (mean of its corners), ``area`` (Np,) and unit
    ``normal`` (Np, 3)."""
    g = np.asarray(nodes, dtype=float).reshape(ns + 1, nc + 1, 3)
    n2 = panel_normals(g).reshape(-1, 3)                         # 2 A n
    twice = np.linalg.norm(n2, axis=1)
    corners = np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, 1:], g[1:, :-1]])
    return {"centroid": corners.mean(axis=0).reshape(-1, 3), "area": 0.5 * twice,
            "normal": n2 / np.maximum(twice, 1e-300)[:, None]}


def strip_eta(g: np.ndarray) -> np.ndarray:
    """Strip centres as fractions of the leading-edge arc length from j = 0 (grid (ns+1, nc+1, 3))."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(g[:, 0], axis=0), axis=-1))])
    return 0.5 * (arc[1:] + arc[:-1]) / arc[-1]


def spanwise(nodes, nc: int, ns: int, dp, alpha: float, q: float, c_ref: float) -> dict:
    """Spanwise load distribution, one entry per strip j (arrays of length ns).

    ``eta``: strip centre (:func:`strip_eta`); ``y``: mean y of the strip's panel
    centroids; ``chord``: mean of the strip's two side chords; ``width``: the strip's
    trailing edge projected on the plane normal to the free stream (its span in the Trefftz
    plane); ``lift_per_span`` (N/m): the strip's pressure force along the lift direction,
    divided by its width; ``cl`` = lift_per_span / (q chord); ``ccl_cref`` = cl chord / c_ref.
    """
    g = np.asarray(nodes, dtype=float).reshape(ns + 1, nc + 1, 3)
    p = panels(nodes, nc, ns)
    force = (np.asarray(dp) * p["area"])[:, None] * p["normal"]
    lift = (force @ lift_direction(alpha)).reshape(ns, nc).sum(axis=1)
    te = g[:, -1]
    width = np.hypot(np.diff(te[:, 1]), np.diff(te @ lift_direction(alpha)))
    chords = np.linalg.norm(g[:, -1] - g[:, 0], axis=-1)
    chord = 0.5 * (chords[1:] + chords[:-1])
    cl = lift / width / (q * chord)
    return {"eta": strip_eta(g), "y": p["centroid"][:, 1].reshape(ns, nc).mean(axis=1),
            "chord": chord, "width": width, "lift_per_span": lift / width, "cl": cl,
            "ccl_cref": cl * chord / c_ref}


def chordwise(nodes, nc: int, ns: int, dp, q: float, eta) -> tuple[np.ndarray, np.ndarray]:
    """Chordwise loading dp/q at span stations ``eta`` (fractions of the leading-edge arc
    length, :func:`strip_eta`), interpolated linearly between strip centres.

    Returns x/c (len(eta), nc), the panel centres as fractions of the arc length along the
    strip's mid-line, and dp/q (len(eta), nc)."""
    eta = np.atleast_1d(np.asarray(eta, dtype=float))
    if not np.all((eta >= 0) & (eta <= 1)):
        raise ValueError(f"span stations eta must lie in [0, 1], got {eta}")
    g = np.asarray(nodes, dtype=float).reshape(ns + 1, nc + 1, 3)
    mid_line = 0.5 * (g[1:] + g[:-1])                                       # (ns, nc+1, 3)
    s = np.concatenate([np.zeros((ns, 1)),
                        np.cumsum(np.linalg.norm(np.diff(mid_line, axis=1), axis=-1), axis=1)], axis=1)
    s /= s[:, -1:]
    x_c = 0.5 * (s[:, 1:] + s[:, :-1])
    load = np.asarray(dp).reshape(ns, nc) / q
    centres = strip_eta(g)
    at = lambda table: np.column_stack([np.interp(eta, centres, col) for col in table.T])  # noqa: E731
    return at(x_c), at(load)
