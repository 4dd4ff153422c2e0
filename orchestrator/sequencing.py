"""Mesh sequencing: the coarser lattices a run solves first, and the start shape each
gives the next (docs/usage.md, "Mesh sequencing")."""

from __future__ import annotations

import numpy as np

from memwing import cases
from memwing.mesh import transfer
from memwing.options import check_meshes

from .result import Result

SEQUENCE_ABOVE = 256      # panels: finer lattices are sequenced by default. Measured (whole runs, the
                          # FMUs built; from rest -> sequenced): the sail 32x32 37.7 -> 20.6 s, 24x24
                          # 10.6 -> 8.7 s, at alpha 10 44.2 -> 12.7 s, Pi1 8 24.7 -> 19.3 s, 20x20 10.6 ->
                          # 9.1 s; the rectangular wing 24x24 11.6 -> 9.0 s (Pi1 5: 15.1 -> 16.0 s); at
                          # 16x16 and 12x12 about even (sail 7.5 -> 7.7 s, 6.7 -> 7.1 s)
SEQUENCE_COARSEST = 256   # panels: the coarsest level of an automatic sequence has at most this many
SEQUENCE_MIN_SIDE = 4     # panels: no automatic level has fewer along a side (a chord of one or two
                          # panels is no lattice to start a wing from)


def check_sequence(sequence, aero=None, case_or_file=None):
    """The ``sequence`` option (memwing.options.check_meshes: "auto" or a list of meshes);
    ValueError if coarser meshes are asked for where they cannot be made: with an aero FMU
    file (built for one lattice) or a Case object (no case to remesh)."""
    sequence = check_meshes(sequence)
    if sequence != "auto" and len(sequence) and (aero is not None or isinstance(case_or_file, cases.Case)):
        raise ValueError("mesh sequencing needs a case file or name (to make the coarser lattices) and "
                         "memwing's own aero FMUs (an aero FMU file is built for one lattice)")
    return sequence


def auto_sequence(nc: int, ns: int) -> list[tuple[int, int]]:
    """The coarser lattices solved first for an nc x ns one: none up to SEQUENCE_ABOVE
    panels, else successive halvings (rounded up) down to the first of at most
    SEQUENCE_COARSEST panels, coarsest first (48x48: 12x12, 24x24), and none with a side
    below SEQUENCE_MIN_SIDE panels (8x200: 4x100)."""
    if nc * ns <= SEQUENCE_ABOVE:
        return []
    levels = [(nc, ns)]
    while levels[-1][0] * levels[-1][1] > SEQUENCE_COARSEST:
        a, b = (-(-side // 2) for side in levels[-1])
        if min(a, b) < SEQUENCE_MIN_SIDE:
            break
        levels.append((a, b))
    return levels[:0:-1]


def start_displacement(start, case: cases.Case) -> np.ndarray:
    """Displacements (Nn, 3) on ``case``'s lattice from ``start``: a Result (carried over
    from its lattice by memwing.mesh.transfer when that differs) or an array."""
    if isinstance(start, Result):
        if start.case.mesh.nodes.shape == case.mesh.nodes.shape and np.array_equal(start.case.mesh.nodes, case.mesh.nodes):
            return start.displacement
        return transfer(start.case.mesh, start.displacement, case.mesh)
    u = np.asarray(start, dtype=float)
    if u.shape != (case.mesh.n_nodes, 3) or not np.all(np.isfinite(u)):
        raise ValueError(f"a start shape must be finite displacements of shape ({case.mesh.n_nodes}, 3), "
                         f"got {u.shape}")
    return u
