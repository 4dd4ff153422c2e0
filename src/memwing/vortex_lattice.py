"""Horseshoe vortex lattice on a structured (deformed) node grid (paper Sec. II.C, Eq. 10).

The lattice works on the membrane's grid: node (i, j), i = 0..nc leading to trailing edge,
j = 0..ns along the span, flat index k = j*(nc+1) + i; panel (i, j) has p = j*nc + i and
corners (i, j), (i+1, j), (i+1, j+1), (i, j+1) (see :mod:`memwing.mesh`).

Panel (i, j) carries one horseshoe of circulation gamma[p]:

* bound segment from the quarter point of side j (1/4 along the side from node (i, j) to
  (i+1, j)) to the quarter point of side j+1;
* trailing legs along the side lines j and j+1 through the downstream panels' side edges to
  the trailing-edge nodes, then semi-infinite along the wake direction: the free stream
  (``wake="freestream"``, default) or +x (``wake="x"``);
* control point 3/4 along the line from the mid-point of the leading panel edge to that of
  the trailing panel edge, normal n = (x(i+1,j+1) - x(i,j)) x (x(i,j+1) - x(i+1,j)),
  normalized (+z for a flat wing in the x-y plane).

Sign conventions (docs/fmus.md, "Variables"): free stream V_inf (cos alpha, 0, sin alpha); gamma > 0
and dp = p_lower - p_upper > 0 push along +n; lift is the force along (-sin alpha, 0, cos alpha),
drag along the free stream; CM_le is the moment about the +y axis through ``moment_point``,
positive nose-up (lift aft of that point gives CM_le < 0; a flat plate has CM_le = -CL/4).

Forces (Eq. 10b) use the total velocity at the bound-segment mid-point by default (the usual
practice: it recovers the leading-edge suction, so the near-field drag approaches the
Trefftz-plane induced drag); ``velocity_at="control_point"`` is the paper's choice, which on a
flat plate gives forces normal to it. CL and CDi come from the Trefftz plane (far field), as
in the paper; CL_near, CD_near, lift and drag from the summed panel forces.

Force-free wake (``wake="relaxed"``; the paper: "a wake alignment procedure could easily be
incorporated"; docs/wake.md). Behind the trailing edge each trailing leg continues as a
polyline of ``wake_panels`` straight segments, ``wake_length`` reference chords c_ref long
(arc length; the c_ref of the solve), the first segment as long as the trailing-edge panels
(their mean chord) and the next ones growing by a constant ratio, and from its last node a
semi-infinite leg along the free stream. Every solve that factorizes starts from the
straight free-stream wake and makes at most ``wake_sweeps`` sweeps of:

1. assemble and factor Eq. 10a with the current wake and solve gamma (at unit speed: the
   wake's shape does not depend on V_inf);
2. the velocity v at the wake nodes: free stream plus that of the whole lattice (bound,
   wing and wake segments, legs) with a vortex core of radius ``wake_core`` mean spacings of
   the trailing-edge nodes, so that lines rolling up around each other stay finite (a line
   induces nothing at its own nodes). The residual is the largest angle between a wake
   segment and v at its first node, i.e. the largest relative Kutta–Joukowski force on a
   wake segment, |v x dl| / (|v| |dl|); when it is at most ``wake_tolerance`` (rad) the
   wake is force-free and the sweeps stop;
3. otherwise march every line from its trailing-edge node, x_{k+1} = x_k + v(x_k)/|v(x_k)| ds_k
   (ds_k the segment lengths, unchanged): a loop over the segments k, vectorized across the
   lines, Gauss–Seidel in k: v(x_k) is evaluated with segments 0..k-1 already marched and
   the rest of each line translated with x_k, so that a line's own remaining segments start
   at x_k and induce nothing there. Then back to 1 with the new wake.

The solve's results are those of the last wake (gamma solved with it), which the result
carries (``result.wake``, (ns+1, wake_panels+1, 3) points from the trailing-edge nodes),
with its residual (``wake_residual``), the sweeps made (``wake_sweeps``) and
``wake_converged``; a residual still above the tolerance after ``wake_sweeps`` sweeps warns
:class:`WakeNotConverged` and keeps those results. ``wake_sweeps=0`` is exactly the fixed
free-stream wake.

Defaults (:data:`WAKE_DEFAULTS`): 16 panels over 5 c_ref, at most 10 sweeps, 0.01 rad, core
0.25; how fast the sweeps converge, how far the loads are from those of a converged wake
and how much the wake's parameters matter: docs/wake.md, "Results".

CL and CDi of a relaxed wake come from the Trefftz plane through the trailing edge: the
wake's lines projected, normal to the free stream, from where they leave the wing (the same
formula as for the fixed free-stream wake, with the relaxed wake's gamma). For a force-free
wake the far-field lift (the vortex impulse rho V_inf sum gamma y) and induced drag (the
kinetic energy of the cross flow) are invariants of its evolution downstream, so any plane
across the wake gives them, and in this one the sheet is still the lattice's trailing edge,
where the discrete sheet formula is accurate. At the end of the relaxed wake it is not: the
sheet has rolled up round a few lines, and CDi computed there depends on wake_length and
wake_panels far more than in this plane (docs/wake.md, "Method"). The fixed and the
relaxed CL and CDi are thus the same far-field quantity and their difference is the wake's
effect on the loading; the near-field values (CL_near, CD_near) are, as always, from the
panel forces. A reuse solve (``method="reuse"``) keeps the
factorization's wake, moved with the trailing edge.

Solves and factorizations. A solve's :class:`Factorization` (the LU of Eq. 10a at its
geometry, a value) comes back in its result and is passed to later solves. One function,
:func:`choose_method`, decides how a solve goes, from the method asked for or from the
schedule of a caller that reuses a factorization for a number of solves (the VortexLattice
FMU's ``refactor_interval`` and ``krylov_max_iterations``), and each way is one method of
:class:`VortexLattice`:

* ``"direct"`` (:meth:`VortexLattice._solve_direct`) assembles and factorizes Eq. 10a at the
  positions given, relaxing a relaxed wake first;
* ``"reuse"`` (:meth:`VortexLattice._solve_reuse`) takes the given factorization as it is:
  an approximation of first order in the change of shape since it was made, with this
  geometry's normals in the right-hand side and its bound segments in Eq. 10b, and the
  velocity of Eq. 10b from the factorization's force-velocity matrix where it has one
  (``prepare_reuse``: an error of the same order); it keeps the factorization's wake, moved
  with the trailing edge. It needs a double-precision factorization: without one it is
  ``"direct"``;
* ``"krylov"`` (:meth:`VortexLattice._solve_krylov`) assembles the system at the positions
  given and solves it by GMRES (:mod:`memwing.krylov`) preconditioned by the given
  factorization, to a relative residual of :data:`KRYLOV_RTOL`, as exact as the direct
  solve; without a factorization, or when GMRES needs more than ``krylov_max_iterations``
  iterations, the assembled system is factorized in single precision and solved by GMRES on
  that LU (in double precision where :data:`SINGLE_LU_ITERATIONS` do not reach the
  tolerance, or where ``prepare_reuse`` asks for reuse solves, which need a double LU). Such
  a factorization only preconditions (:attr:`Factorization.double` is False). Given a
  ``guess`` (circulations near the answer, e.g. the last solve's scaled to this speed) whose
  residual is below that of 0 (|b|), GMRES starts one preconditioned step from it and needs
  only the iterations that reduce the residual left there to the tolerance; GMRES on a
  solve's own LU starts from the first GMRES's best answer. A relaxed wake is relaxed at
  every factorizing solve, so a krylov solve of a relaxed lattice is ``"direct"``, in
  double precision.

``prepare_reuse`` stores with a new factorization the induced velocity at the force points
per unit circulation (3 Np^2 numbers) for later reuse solves.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import scipy.linalg

from . import krylov
from .biot_savart import Filaments
from .compiled import COMPILED_FROM, check_option
from .mesh import fold_defect, panel_normals

WAKES = ("freestream", "x", "relaxed")
VELOCITY_POINTS = ("midpoint", "control_point")
# the force-free wake's defaults (module docstring, "Force-free wake"; docs/wake.md)
WAKE_DEFAULTS = {"wake_panels": 16, "wake_length": 5.0, "wake_sweeps": 10, "wake_tolerance": 1e-2,
                 "wake_core": 0.25}
METHODS = ("direct", "reuse", "krylov")
# relative residual |b - A x| / |b| of a krylov solve: the backward error of the direct
# LU solve is of order 1e-15 |A| |x|, so the two agree to about cond(A) 1e-13
KRYLOV_RTOL = 1e-13
# GMRES iterations on a single-precision LU of the same system before it is factorized in
# double instead: each gains about the seven digits of single precision
SINGLE_LU_ITERATIONS = 10


class WakeNotConverged(RuntimeWarning):
    """A relaxed wake still off its streamlines by more than ``wake_tolerance`` after
    ``wake_sweeps`` sweeps: the solve's results are those of its last wake."""


def freestream_direction(alpha: float) -> np.ndarray:
    """Unit free-stream direction (cos alpha, 0, sin alpha)."""
    return np.array([np.cos(alpha), 0.0, np.sin(alpha)])


def helmbold_lift_slope(aspect_ratio):
    """Helmbold's lift slope of an elliptic wing, 2 pi A / (2 + sqrt(A^2 + 4)), per radian."""
    A = np.asarray(aspect_ratio, dtype=float)
    return 2.0 * np.pi * A / (2.0 + np.sqrt(A * A + 4.0))


def lifting_line_lift_slope(aspect_ratio):
    """Prandtl's lifting-line lift slope of an elliptic wing, 2 pi A / (A + 2), per radian."""
    A = np.asarray(aspect_ratio, dtype=float)
    return 2.0 * np.pi * A / (A + 2.0)


def lift_direction(alpha: float) -> np.ndarray:
    """Unit lift direction (-sin alpha, 0, cos alpha): normal to the free stream in x-z."""
    return np.array([-np.sin(alpha), 0.0, np.cos(alpha)])


@dataclass(frozen=True)
class VortexLatticeResult:
    """One lattice solve. Panel arrays are in panel order p = j*nc + i; SI units."""

    gamma: np.ndarray           # (Np,) m^2/s horseshoe circulations
    dp: np.ndarray              # (Np,) Pa, p_lower - p_upper, positive along +n
    forces: np.ndarray          # (Np, 3) N, Kutta–Joukowski force on each bound segment (Eq. 10b)
    force_points: np.ndarray    # (Np, 3) m, bound-segment mid-points (where the forces act)
    velocity: np.ndarray        # (Np, 3) m/s, total velocity used in Eq. 10b
    control_points: np.ndarray  # (Np, 3) m
    normals: np.ndarray         # (Np, 3) unit panel normals
    areas: np.ndarray           # (Np,) m^2
    nodes: np.ndarray           # (Nn, 3) m, the positions solved for
    nc: int
    ns: int
    CL: float                   # far field (Trefftz plane)
    CDi: float                  # far field (Trefftz plane)
    CL_near: float              # summed panel forces
    CD_near: float              # summed panel forces
    CM_le: float                # about +y through moment_point, nose-up positive
    lift: float                 # N, summed panel forces
    drag: float                 # N, summed panel forces
    V_inf: float
    alpha: float
    rho: float
    q: float                    # Pa, 0.5 rho V_inf^2
    S_ref: float
    c_ref: float
    moment_point: np.ndarray
    # (ns+1, n_wake+1, 3) m: the wake lines from the trailing-edge nodes (wake[:, 0]) to the
    # start of their semi-infinite legs (wake[:, -1]); for the fixed wakes the straight legs
    # sampled at the same stations (relaxed: as solved for)
    wake: np.ndarray | None = None
    # relaxed wake: largest angle (rad) between a wake segment and the velocity at its first
    # node with this gamma (the force-free residual), the sweeps (wake updates) made and
    # whether the residual is within wake_tolerance (a reuse solve: those of the solve that
    # factorized); None for the fixed wakes
    wake_residual: float | None = None
    wake_sweeps: int = 0
    wake_converged: bool | None = None
    # the factorization this solve used or made (pass it to later solves), whether it made
    # it, and the GMRES iterations of a krylov solve (0 otherwise)
    factorization: Factorization | None = None
    factorized: bool = True
    krylov_iterations: int = 0


@dataclass(frozen=True)
class Factorization:
    """The LU of Eq. 10a's ring system at one geometry (LAPACK's of its transpose; in single
    precision when a krylov solve made it as its own preconditioner) and what
    solves with it reuse: the force-point velocity matrix (``prepare_reuse``: induced
    velocity components per unit ring circulation, (3 Np, Np)), and for a relaxed wake the
    wake lines relative to the trailing-edge nodes with their residual and sweeps. A value:
    nothing changes it in place, so checkpoints share it."""

    lu: np.ndarray
    piv: np.ndarray
    velocity: np.ndarray | None = None
    wake: np.ndarray | None = None
    wake_residual: float | None = None
    wake_sweeps: int = 0

    def to_dict(self) -> dict:
        """Its fields as a dict of arrays and scalars (an FMU state); :meth:`from_dict`."""
        return {k: v for k, v in vars(self).items() if v is not None}

    @classmethod
    def from_dict(cls, data: dict) -> "Factorization":
        f = {k: data.get(k) for k in ("lu", "piv", "velocity", "wake")}
        return cls(**{k: None if v is None else np.asarray(v) for k, v in f.items()},
                   wake_residual=None if data.get("wake_residual") is None else float(data["wake_residual"]),
                   wake_sweeps=int(data.get("wake_sweeps", 0)))

    @property
    def double(self) -> bool:
        """Whether the LU is in double precision: False for the single-precision LU that a
        krylov solve makes as its own preconditioner, which :meth:`solve` applies to single
        precision only."""
        return self.lu.dtype == np.float64

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with A x = b, A the factorized ring system (to single precision if not double)."""
        x = scipy.linalg.lu_solve((self.lu, self.piv), b.astype(self.lu.dtype, copy=False), trans=1,
                                  check_finite=False)
        return x.astype(float, copy=False)


def choose_method(factorization: Factorization | None = None, relaxed: bool = False,
                  method: str | None = None, *, refactor_interval: int | None = None,
                  solves_on_factorization: int = 0, krylov_max_iterations: int = 30,
                  prepare_reuse: bool = False) -> str:
    """How a solve goes: "direct", "reuse" or "krylov" (module docstring, "Solves and
    factorizations"), given the ``factorization`` at hand and whether the lattice is
    ``relaxed``.

    ``method``: the one asked for; or, with ``refactor_interval``, the schedule of a caller
    that keeps a factorization for ``refactor_interval`` solves: "reuse" while it has served
    fewer (``solves_on_factorization``; where reuse solves are to be prepared, only one that
    carries their force-velocity matrix), else an exact solve, "krylov" at an interval of 1
    with a ``krylov_max_iterations`` above 0 and "direct" otherwise. "reuse" without a
    double-precision factorization and "krylov" on a relaxed wake (relaxed at every
    factorizing solve) are "direct"."""
    if refactor_interval is not None:
        if method is not None:
            raise TypeError("choose_method takes a method or a schedule (refactor_interval), not both")
        if refactor_interval < 1:
            raise ValueError(f"refactor_interval must be >= 1, got {refactor_interval}")
        if krylov_max_iterations < 0:
            raise ValueError(f"krylov_max_iterations must be >= 0, got {krylov_max_iterations}")
        # an LU stored without the matrix is not reused where reuse solves are prepared: it
        # would cost a Biot-Savart evaluation per solve until the next factorization
        reuse = (0 < solves_on_factorization < refactor_interval and factorization is not None
                 and (factorization.velocity is not None or not prepare_reuse))
        exact = "krylov" if refactor_interval == 1 and krylov_max_iterations > 0 else "direct"
        method = "reuse" if reuse else exact
    elif method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if method == "reuse" and (factorization is None or not factorization.double) \
            or method == "krylov" and relaxed:   # (a single-precision LU only preconditions)
        return "direct"
    return method


@dataclass(frozen=True)
class _Geometry:
    grid: np.ndarray            # (ns+1, nc+1, 3)
    bound_a: np.ndarray         # (ns, nc, 3)
    bound_b: np.ndarray
    control_points: np.ndarray  # (Np, 3)
    normals: np.ndarray         # (Np, 3)
    areas: np.ndarray           # (Np,)
    line: np.ndarray            # (ns+1, 2nc, 3) the side lines Q_0, x_1, ..., Q_{nc-1}, x_nc
    u: np.ndarray               # direction of the semi-infinite legs
    core: float                 # m, the lattice's core radius
    options: dict               # chunk_bytes, workers, compiled of the Biot–Savart kernel
    wake: np.ndarray | None = None  # (ns+1, n_wake+1, 3) relaxed wake lines, None: fixed legs from the TE

    @property
    def n_wake(self) -> int:
        return 0 if self.wake is None else self.wake.shape[1] - 1

    def filaments_with(self, core: float, wake=None) -> Filaments:
        """The filaments of this lattice with the core radius ``core`` (m) and the wake lines
        ``wake`` (None: legs from the trailing edge): side lines, then wake lines (no across
        segments), then the legs."""
        points = self.line if wake is None else np.concatenate([self.line, wake[:, 1:]], axis=1)
        nc = self.line.shape[1] // 2
        return Filaments(points.transpose(1, 0, 2), self.u, core, step=2, across_rows=nc, **self.options)

    def wake_filaments(self, core: float, wake: np.ndarray) -> Filaments:
        """The wake lines ``wake`` (ns+1, n+1, 3) alone, from the trailing-edge nodes, with
        their legs and the core radius ``core``."""
        return Filaments(wake.transpose(1, 0, 2), self.u, core, across_rows=1, **self.options)

    @cached_property
    def filaments(self) -> Filaments:
        """Side-line pieces, bound segments, wake segments and legs of this geometry, built
        on first use (a reuse solve needs none)."""
        return self.filaments_with(self.core, self.wake)


@dataclass(frozen=True)
class _Solution:
    """What one solve path found: the geometry it solved at, the factorization it used or
    made, the ring strengths of Eq. 10a, whether it factorized, its GMRES iterations, and the
    total velocity at the force points where a stored matrix gave it (None: Eq. 10b takes it
    from Biot–Savart)."""

    geo: _Geometry
    factorization: Factorization
    rings: np.ndarray
    factorized: bool
    krylov_iterations: int = 0
    velocity: np.ndarray | None = None


class VortexLattice:
    """Horseshoe lattice for an ``nc`` x ``ns`` panel grid.

    ``wake``: "freestream" (default) or "x": the direction of the semi-infinite legs from the
    trailing edge; "relaxed": the force-free wake of the module docstring, with
    ``wake_panels`` segments per line over ``wake_length`` reference chords c_ref, at most
    ``wake_sweeps`` relaxation sweeps per factorizing solve (0: exactly the fixed "freestream"
    wake), stopped when every wake segment is within ``wake_tolerance`` (rad) of the local
    velocity, the velocity at the wake nodes with a vortex core of ``wake_core`` mean
    spacings of the trailing-edge nodes (defaults :data:`WAKE_DEFAULTS`).
    ``core``: vortex core radius as a fraction of the lattice extent (largest coordinate
    range), keeping near-singular cases (points on filament lines) finite.
    ``velocity_at``: where the total velocity of Eq. 10b is evaluated: "midpoint" of the
    bound segment (default, the usual practice) or "control_point" (the paper's choice).
    ``chunk_bytes``: size of one (points x filament points) temporary of the NumPy
    Biot–Savart kernel (about six per worker), and of the row blocks of segment washes the
    compiled one hands the force-free wake; ``workers``: threads (default: the usable CPUs).
    ``compiled``: the Biot–Savart kernel (:mod:`memwing.biot_savart`): None (default) is
    numba's where it works from :data:`memwing.compiled.COMPILED_FROM` panels on and NumPy's below,
    True numba's (or an error), False NumPy's.
    """

    def __init__(self, nc: int, ns: int, wake: str = "freestream", core: float = 1e-6,
                 velocity_at: str = "midpoint", chunk_bytes: int = 2**21, workers: int | None = None,
                 wake_panels: int = WAKE_DEFAULTS["wake_panels"],
                 wake_length: float = WAKE_DEFAULTS["wake_length"],
                 wake_sweeps: int = WAKE_DEFAULTS["wake_sweeps"],
                 wake_tolerance: float = WAKE_DEFAULTS["wake_tolerance"],
                 wake_core: float = WAKE_DEFAULTS["wake_core"], compiled: bool | None = None):
        if int(nc) != nc or int(ns) != ns or nc < 1 or ns < 1:
            raise ValueError(f"nc and ns must be positive integers, got {nc!r}, {ns!r}")
        if wake not in WAKES:
            raise ValueError(f"unknown wake {wake!r}; choose one of {WAKES}")
        if velocity_at not in VELOCITY_POINTS:
            raise ValueError(f"unknown velocity_at {velocity_at!r}; choose one of {VELOCITY_POINTS}")
        if not np.isfinite(core) or core < 0:
            raise ValueError(f"core must be finite and >= 0, got {core!r}")
        for name, value, least in (("wake_panels", wake_panels, 1), ("wake_sweeps", wake_sweeps, 0)):
            if int(value) != value or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        _positive("wake_length", wake_length)
        if not (np.isfinite(wake_tolerance) and wake_tolerance >= 0):
            raise ValueError(f"wake_tolerance must be finite and >= 0 (rad), got {wake_tolerance!r}")
        _positive("wake_core", wake_core)
        self.nc, self.ns = int(nc), int(ns)
        self.wake, self.core, self.velocity_at = wake, float(core), velocity_at
        self.wake_panels, self.wake_sweeps = int(wake_panels), int(wake_sweeps)
        self.wake_length = float(wake_length)
        self.wake_tolerance, self.wake_core = float(wake_tolerance), float(wake_core)
        self.chunk_bytes = int(chunk_bytes)
        self.workers = workers
        check_option(compiled)
        # None: the compiled kernels (where numba works) only where they repay numba's cost
        self.compiled = (compiled if compiled is not None or self.n_panels >= COMPILED_FROM
                         else False)

    @property
    def relaxed(self) -> bool:
        """Whether solves relax the wake (``wake="relaxed"`` and ``wake_sweeps`` > 0)."""
        return self.wake == "relaxed" and self.wake_sweeps > 0

    @property
    def n_panels(self) -> int:
        return self.nc * self.ns

    # ------------------------------------------------------------------ geometry
    def grid(self, positions) -> np.ndarray:
        """Validated node positions, (Nn, 3) or (ns+1, nc+1, 3), as (ns+1, nc+1, 3)."""
        x = np.asarray(positions, dtype=float)
        n_nodes = (self.nc + 1) * (self.ns + 1)
        if x.shape not in ((n_nodes, 3), (self.ns + 1, self.nc + 1, 3)):
            raise ValueError(f"a {self.nc}x{self.ns} lattice needs node positions of shape "
                             f"({n_nodes}, 3) or ({self.ns + 1}, {self.nc + 1}, 3), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("node positions contain NaN or infinite coordinates")
        return x.reshape(self.ns + 1, self.nc + 1, 3)

    def _geometry(self, positions, alpha: float, wake_offsets=None) -> _Geometry:
        """The lattice at these positions; ``wake_offsets`` (ns+1, n_wake+1, 3): wake lines
        relative to the trailing-edge nodes, continuing the side lines (None: the fixed legs)."""
        g = self.grid(positions)
        extent = np.ptp(g.reshape(-1, 3), axis=0).max()
        lead, trail = g[:, :-1], g[:, 1:]                     # side edges on lines j = 0..ns
        quarter = lead + 0.25 * (trail - lead)
        le_mid, te_mid = 0.5 * (g[:-1, :-1] + g[1:, :-1]), 0.5 * (g[:-1, 1:] + g[1:, 1:])
        n = panel_normals(g)
        defect = fold_defect(g, n)
        if defect:
            raise ValueError(defect)
        area = 0.5 * np.linalg.norm(n, axis=-1)
        n = n / (2.0 * area[..., None])
        # Each side line j as a polyline Q_0, x_1, Q_1, x_2, ..., Q_{nc-1}, x_nc (Q: quarter
        # points), stored (2 nc, ns+1): its segments are the trailing pieces, and the bound
        # segments join Q_i across neighbouring lines. A relaxed wake continues each line
        # with its wake nodes W_1..W_n (no across segments there).
        line = np.stack([quarter, trail], axis=2).reshape(self.ns + 1, 2 * self.nc, 3)
        wake = None if wake_offsets is None else g[:, -1:] + wake_offsets
        return _Geometry(g, quarter[:-1], quarter[1:], (le_mid + 0.75 * (te_mid - le_mid)).reshape(-1, 3),
                         n.reshape(-1, 3), area.ravel(), line, self._wake_direction(alpha),
                         self.core * extent, {"chunk_bytes": self.chunk_bytes, "workers": self.workers,
                                              "compiled": self.compiled}, wake)

    def _wake_direction(self, alpha: float) -> np.ndarray:
        return np.array([1.0, 0.0, 0.0]) if self.wake == "x" else freestream_direction(alpha)

    def wake_stations(self, positions, c_ref: float) -> np.ndarray:
        """(n_wake+1,) m: arc length from the trailing edge to each wake node, 0 to
        wake_length c_ref. The first segment is as long as the trailing-edge panels (their
        mean chord), the next ones grow by a constant ratio (1 if wake_panels of that
        length reach wake_length c_ref already: equal segments)."""
        g = self.grid(positions)
        n, length = self.wake_panels, self.wake_length * c_ref
        first = np.linalg.norm(g[:, -1] - g[:, -2], axis=-1).mean()
        k = np.arange(n + 1)
        if n * first >= length:
            return length * k / n

        def excess(log_r):   # reach of n segments first r^k, minus the length: increasing
            return first * np.expm1(n * log_r) / np.expm1(log_r) - length

        # bisection for its root (not scipy.optimize, whose import every process that runs
        # the lattice would pay; benchmarks/README.md): 2^-60 of the bracket
        lo, hi = 1e-12, 1.0
        while excess(hi) < 0:
            lo, hi = hi, 2.0 * hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if excess(mid) < 0 else (lo, mid)
        log_r = 0.5 * (lo + hi)
        return length * np.expm1(k * log_r) / np.expm1(n * log_r)

    def _wake_core(self, grid: np.ndarray) -> float:
        """Core radius (m) of the wake's velocity evaluation: wake_core times the mean
        distance between neighbouring trailing-edge nodes (the wake's line spacing)."""
        return self.wake_core * np.linalg.norm(np.diff(grid[:, -1], axis=0), axis=-1).mean()

    # ------------------------------------------------------------------ Eq. 10a
    # The system is assembled and factored in its vortex-ring form: ring (i, j) is bound
    # segment i, the side pieces to bound segment i+1 (reversed) and back, the last ring of a
    # strip the horseshoe from the trailing edge. Horseshoe (i, j) is the sum of rings
    # i' >= i of its strip, so A_horseshoe = A_ring S with S summing over i' >= i, and
    # A_ring G = b gives gamma(i, j) = G(i, j) - G(i-1, j) exactly; each ring column is
    # local, so no cumulative sums are needed in the hot loop. Rows and columns of A_ring
    # are in strip-minor order q = i*ns + j, the layout of the filament grid.
    def _ring_order(self) -> np.ndarray:
        """Panel p = j*nc + i of each ring-system index q = i*ns + j."""
        return np.arange(self.n_panels).reshape(self.ns, self.nc).T.ravel()

    def _ring_wash(self, geo: _Geometry, points, directions, own_bound=None) -> np.ndarray:
        """(D, M, Np): velocity along ``directions`` (D, M, 3) at ``points`` (M, 3) per unit
        ring circulation, columns in ring order q. ``own_bound[m]`` = (i, j) of a bound
        segment that point m lies on, left out (its velocity there is zero). The rings of the
        filament grid are the lattice's: ring (i, j) runs along bound i, down side line j+1 to
        bound i+1, back along it and up line j; those of the last row (i = nc-1) run on
        through the wake to infinity."""
        skip = None if own_bound is None else own_bound[:, 0] * self.ns + own_bound[:, 1]
        return geo.filaments.ring_wash(points, directions, skip)

    def _ring_influence(self, geo: _Geometry) -> np.ndarray:
        order = self._ring_order()
        return self._ring_wash(geo, geo.control_points[order], geo.normals[None, order])[0]

    def _force_points(self, geo: _Geometry):
        """Where Eq. 10b takes the velocity, and the bound segment (i, j) each lies on."""
        if self.velocity_at == "control_point":
            return geo.control_points, None
        p = np.arange(self.n_panels)  # panel p = j*nc + i lies on bound segment (i, j)
        return (0.5 * (geo.bound_a + geo.bound_b)).reshape(-1, 3), np.column_stack([p % self.nc, p // self.nc])

    def _velocity_matrix(self, geo: _Geometry) -> np.ndarray:
        """(3 Np, Np): the induced velocity components (rows c*Np + p) at the force points
        per unit ring circulation (columns in ring order q)."""
        points, own = self._force_points(geo)
        axes = np.broadcast_to(np.eye(3)[:, None], (3,) + points.shape)
        return self._ring_wash(geo, points, axes, own).reshape(-1, self.n_panels)

    def system_matrix(self, positions, alpha: float, wake=None) -> np.ndarray:
        """The matrix :meth:`solve` factors: Eq. 10a in vortex-ring form, order q = i*ns + j.
        ``wake``: wake lines (ns+1, n+1, 3) from the trailing-edge nodes (e.g. a relaxed
        solve's ``result.wake``) instead of the fixed legs."""
        check_angle(alpha)
        g = self.grid(positions)
        return self._ring_influence(self._geometry(g, alpha, self._offsets(g, wake)))

    def influence_matrix(self, positions, alpha: float, wake=None) -> np.ndarray:
        """A (Np, Np) of Eq. 10a in panel order: A[i, k] = normal velocity at control point i
        per unit circulation of horseshoe k (``wake``: as :meth:`system_matrix`)."""
        nc, ns, n_p = self.nc, self.ns, self.n_panels
        rings = self.system_matrix(positions, alpha, wake).reshape(n_p, nc, ns)
        horseshoes = np.cumsum(rings[:, ::-1], axis=1)[:, ::-1].reshape(n_p, n_p)
        back = np.argsort(self._ring_order())
        return horseshoes[np.ix_(back, back)]

    def _offsets(self, g, wake):
        if wake is None:
            return None
        w = np.asarray(wake, dtype=float)
        if w.ndim != 3 or w.shape[0] != self.ns + 1 or w.shape[1] < 2 or w.shape[2] != 3:
            raise ValueError(f"a wake needs points of shape ({self.ns + 1}, n + 1, 3), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("wake points contain NaN or infinite coordinates")
        return w - g[:, -1:]

    def factorize(self, positions, alpha: float, prepare_reuse: bool = False,
                  c_ref: float | None = None) -> Factorization:
        """The :class:`Factorization` of the system at these positions (see :meth:`solve`
        for ``prepare_reuse``); a relaxed lattice relaxes its wake first (``c_ref``: as in
        :meth:`solve`)."""
        check_angle(alpha)
        g = self.grid(positions)
        if self.relaxed:
            c_ref = self.reference(g)["c_ref"] if c_ref is None else _positive("c_ref", c_ref)
        return self._factorized(self._geometry(g, alpha), alpha, c_ref, prepare_reuse)[1]

    def _factorized(self, geo: _Geometry, alpha: float, c_ref, prepare_reuse: bool):
        """The geometry a direct solve solves at and its new :class:`Factorization`: ``geo``
        itself, or for a relaxed lattice ``geo`` with its relaxed wake (:meth:`_relax`)."""
        if self.relaxed:
            return self._relax(geo.grid, alpha, c_ref, prepare_reuse)
        return geo, self._factorize(geo, prepare_reuse)

    def _factorize(self, geo: _Geometry, prepare_reuse: bool, wake_offsets=None, matrix=None,
                   wake_info=(None, 0), single: bool = False) -> Factorization:
        """Factorize the ring system of ``geo`` (or its assembled ``matrix``, overwritten in
        double precision, kept in single)."""
        a = self._ring_influence(geo) if matrix is None else matrix
        # A is C-ordered, so A.T is Fortran-ordered and LAPACK factors it (or its copy) in place.
        lu, piv = scipy.linalg.lu_factor(a.T.astype(np.float32) if single else a.T, overwrite_a=True,
                                         check_finite=False)
        return Factorization(lu, piv, self._velocity_matrix(geo) if prepare_reuse else None,
                             wake_offsets, *wake_info)

    # ------------------------------------------------------------------ force-free wake
    def _relax(self, g: np.ndarray, alpha: float, c_ref: float, prepare_reuse: bool):
        """Relax the wake at the grid g (module docstring, "Force-free wake"): the last
        wake's geometry and its :class:`Factorization` (with ``prepare_reuse`` the
        force-velocity matrix too). Runs at unit speed: the wake's shape does not depend on it.

        Only the last ring of each strip runs into the wake, so a new wake changes ns columns
        of the ring system: the sweeps solve it by Woodbury's identity with the LU of the
        straight wake's system and the wash of the wake lines at the control points (ns LU
        solves a sweep instead of an assembly and a factorization); the last wake's system
        is then assembled and factored in full, for the results and a later reuse."""
        nc, ns, n = self.nc, self.ns, self.wake_panels
        u = freestream_direction(alpha)
        stations = self.wake_stations(g, c_ref)
        ds = np.diff(stations)
        offsets = np.broadcast_to(stations[:, None] * u, (ns + 1, n + 1, 3))
        core = self._wake_core(g)
        geo = self._geometry(g, alpha, offsets)
        straight = factorization = self._factorize(geo, False, offsets)
        order = self._ring_order()
        points, normals = geo.control_points[order], geo.normals[order]
        rings0 = straight.solve(-normals @ u)
        wash0 = self._wake_wash(geo, points, normals)
        last = (nc - 1) * ns + np.arange(ns)          # ring index q of each strip's last ring
        rings = rings0
        for sweep in range(self.wake_sweeps + 1):
            if sweep:
                geo = replace(geo, wake=g[:, -1:] + offsets)
                change = np.diff(self._wake_wash(geo, points, normals) - wash0, axis=1)
                z = straight.solve(change)
                capacitance = np.eye(ns) + z[last]
                rings = rings0 - z @ np.linalg.solve(capacitance, rings0[last])
            gamma = self._horseshoes(rings)
            field = self._wake_field(geo, core, gamma)
            w = geo.wake
            v = u + field(w[:, :-1].reshape(-1, 3), w).reshape(ns + 1, n, 3)
            residual = float(_angles(np.diff(w, axis=1), v).max())
            if residual <= self.wake_tolerance or sweep == self.wake_sweeps:
                break
            new = self._march(w, u, field, v[:, 0], ds)
            if not np.all(np.isfinite(new)):
                raise ValueError("the wake relaxation gave non-finite wake points")
            offsets = new - new[:, :1]
        if sweep:
            factorization = self._factorize(geo, prepare_reuse, offsets, wake_info=(residual, sweep))
        else:
            factorization = replace(factorization, wake_residual=residual,
                                    velocity=self._velocity_matrix(geo) if prepare_reuse else None)
        if residual > self.wake_tolerance:
            warnings.warn(f"the relaxed wake did not converge in {self.wake_sweeps} sweeps: its segments "
                          f"are up to {residual:.3g} rad off the local velocity (wake_tolerance "
                          f"{self.wake_tolerance:g}); the results are those of this last wake",
                          WakeNotConverged, stacklevel=_outside_caller())
        return geo, factorization

    def _wake_wash(self, geo: _Geometry, points, normals) -> np.ndarray:
        """(M, ns+1): velocity along ``normals`` at ``points`` of each wake line (its
        segments from the trailing-edge node and its semi-infinite leg) per unit strength."""
        lines = geo.wake_filaments(geo.core, geo.wake)
        out = np.empty((len(points), self.ns + 1))

        def combine(r, d, along, across, leg):
            np.add(along.sum(axis=1), leg, out=out[r])

        lines.normal_wash(points, normals, combine)
        return out

    def _rhs(self, normals: np.ndarray, v_inf: np.ndarray) -> np.ndarray:
        """The right-hand side of Eq. 10a in ring order q."""
        return -normals[self._ring_order()] @ v_inf

    def _rings(self, gamma: np.ndarray) -> np.ndarray:
        """Ring strengths in ring order from horseshoe circulations gamma (Np,) in panel
        order: the inverse of :meth:`_horseshoes`."""
        return np.cumsum(gamma.reshape(self.ns, self.nc).T, axis=0).ravel()

    def _horseshoes(self, rings: np.ndarray) -> np.ndarray:
        """Horseshoe circulations gamma (Np,) in panel order from the ring strengths."""
        gamma = rings.reshape(self.nc, self.ns).copy()
        gamma[1:] -= rings.reshape(self.nc, self.ns)[:-1]
        return gamma.T.ravel()

    def _wake_field(self, geo: _Geometry, core: float, gamma: np.ndarray):
        """v(points, wake): the velocity induced at ``points`` by the lattice of ``geo`` with
        circulations ``gamma`` and the wake lines ``wake`` (ns+1, n+1, 3), all filaments with
        the core radius ``core``: the wing's filaments (built once) plus the wake lines'
        (rebuilt for each wake; their legs run from the last wake nodes)."""
        nc, ns = self.nc, self.ns
        side, bound, legs = self._segment_strengths(gamma, self.wake_panels)
        wing = geo.filaments_with(core)
        no_legs, no_across = np.zeros(ns + 1), np.zeros((1, ns))

        def velocity(points, wake):
            lines = geo.wake_filaments(core, wake)
            return (wing.velocity(points, side[:2 * nc - 1], bound, no_legs)
                    + lines.velocity(points, side[2 * nc - 1:], no_across, legs))

        return velocity

    def _march(self, wake: np.ndarray, u, field, v_te, ds) -> np.ndarray:
        """One sweep's new wake (ns+1, n+1, 3): every line marched from its trailing-edge
        node, x_{k+1} = x_k + v(x_k)/|v(x_k)| ds_k, all lines at once (Gauss–Seidel in k).

        v(x_k) is the velocity of the lattice with this sweep's gamma (``field``) and the wake
        as marched so far: segments 0..k-1 new, the rest of each line translated with its
        node x_k, so that the line's own remaining segments start at x_k and induce nothing
        there (evaluated through the old, untranslated line, x_k would see its old copy at the
        distance it moved: a spurious gamma / (2 pi distance) that kept the sweeps from
        converging). ``v_te``: the velocity at the trailing-edge nodes (k = 0).
        """
        new = wake.copy()
        for k in range(self.wake_panels):
            v = v_te if k == 0 else u + field(new[:, k], new)
            shift = new[:, k] + _unit(v, u) * ds[k] - new[:, k + 1]
            new[:, k + 1:] += shift[:, None]
        return new

    # ------------------------------------------------------------------ Eq. 10b
    def _segment_strengths(self, gamma: np.ndarray, n_wake: int = 0):
        """Net circulation of the side pieces and wake segments (2nc-1+n_wake, ns+1), bound
        segments (nc, ns) and legs (ns+1,), in the layout of the filament grid."""
        g = gamma.reshape(self.ns, self.nc).T
        padded = np.zeros((self.nc, self.ns + 2))
        padded[:, 1:-1] = g
        # line j carries +gamma of horseshoes (i, j-1) and -gamma of (i, j) from Q_i downstream
        along = np.cumsum(padded[:, :-1] - padded[:, 1:], axis=0)
        side = np.empty((2 * self.nc - 1, self.ns + 1))
        side[0::2], side[1::2] = along, along[:-1]
        if n_wake:
            side = np.concatenate([side, np.broadcast_to(along[-1], (n_wake, self.ns + 1))])
        return side, g, along[-1]

    def solve(self, positions, V_inf: float, alpha: float, rho: float = 1.225,
              S_ref: float | None = None, c_ref: float | None = None, moment_point=None,
              factorization: Factorization | None = None, method: str = "direct",
              prepare_reuse: bool = False, krylov_max_iterations: int = 30,
              guess: np.ndarray | None = None) -> VortexLatticeResult:
        """Circulations (Eq. 10a), panel forces and pressures (Eq. 10b) and coefficients.

        S_ref, c_ref and moment_point default to :meth:`reference` of these positions; pass
        the undeformed values when the geometry deforms (c_ref also sets a relaxed wake's
        length). ``method`` ("direct", "reuse" or "krylov", made "direct" by
        :func:`choose_method` where this solve cannot take it), ``factorization`` (an
        earlier solve's), ``prepare_reuse`` (a new factorization also stores the velocity at
        the force points per unit circulation, for reuse solves), ``krylov_max_iterations``
        (of GMRES on ``factorization``) and ``guess`` (horseshoe circulations near this
        solve's, e.g. an earlier solve's gamma scaled by the ratio of the speeds, where a
        krylov solve's GMRES starts): module docstring, "Solves and factorizations". The
        result carries the factorization used or made.
        """
        V_inf, rho = _positive("V_inf", V_inf), _positive("rho", rho)
        check_angle(alpha)
        method = choose_method(factorization, self.relaxed, method)
        if int(krylov_max_iterations) != krylov_max_iterations or krylov_max_iterations < 1:
            raise ValueError(f"krylov_max_iterations must be a positive integer, got {krylov_max_iterations!r}")
        guess = self._checked_guess(guess)
        geo = self._geometry(positions, alpha, factorization.wake if method == "reuse" else None)
        ref = self.reference(geo.grid) if any(v is None for v in (S_ref, c_ref, moment_point)) else {}
        S_ref = ref["S_ref"] if S_ref is None else _positive("S_ref", S_ref)
        c_ref = ref["c_ref"] if c_ref is None else _positive("c_ref", c_ref)
        moment_point = ref["moment_point"] if moment_point is None else np.asarray(moment_point, float)
        v_inf = V_inf * freestream_direction(alpha)
        if method == "reuse":
            solution = self._solve_reuse(geo, v_inf, factorization)
        elif method == "krylov":
            solution = self._solve_krylov(geo, v_inf, factorization, prepare_reuse,
                                          int(krylov_max_iterations), guess)
        else:
            solution = self._solve_direct(geo, v_inf, alpha, c_ref, prepare_reuse)
        return self._result(solution, V_inf, v_inf, alpha, rho, S_ref, c_ref, moment_point)

    def _checked_guess(self, guess):
        """``guess`` as an array of this lattice's horseshoe circulations (None: none)."""
        if guess is None:
            return None
        guess = np.asarray(guess, dtype=float)
        if guess.shape != (self.n_panels,):
            raise ValueError(f"guess must hold {self.n_panels} circulations, got shape {guess.shape}")
        if not np.all(np.isfinite(guess)):
            raise ValueError(f"guess has {np.count_nonzero(~np.isfinite(guess))} non-finite circulations")
        return guess

    def _solve_direct(self, geo: _Geometry, v_inf, alpha: float, c_ref: float,
                      prepare_reuse: bool) -> _Solution:
        """Eq. 10a assembled and factorized at ``geo``, with a relaxed lattice's wake relaxed
        first (:meth:`_factorized`)."""
        geo, factorization = self._factorized(geo, alpha, c_ref, prepare_reuse)
        return _Solution(geo, factorization, factorization.solve(self._rhs(geo.normals, v_inf)), True)

    def _solve_reuse(self, geo: _Geometry, v_inf, factorization: Factorization) -> _Solution:
        """Eq. 10a by ``factorization`` as it is, with the normals of ``geo`` (which carries
        the factorization's wake) in the right-hand side; the velocity of Eq. 10b from its
        force-velocity matrix where it has one."""
        rings = factorization.solve(self._rhs(geo.normals, v_inf))
        velocity = (None if factorization.velocity is None
                    else v_inf + (factorization.velocity @ rings).reshape(3, -1).T)
        return _Solution(geo, factorization, rings, False, velocity=velocity)

    def _solve_krylov(self, geo: _Geometry, v_inf, factorization: Factorization | None,
                      prepare_reuse: bool, max_iterations: int, guess) -> _Solution:
        """Eq. 10a assembled at ``geo`` and solved by GMRES (:mod:`memwing.krylov`) to
        :data:`KRYLOV_RTOL`, starting from ``guess``: preconditioned by ``factorization`` in
        at most ``max_iterations``; else (none given, or too far from its geometry) by a
        single-precision LU of this system in at most :data:`SINGLE_LU_ITERATIONS`, unless
        ``prepare_reuse`` asks for a double LU; else by a double-precision LU, directly."""
        a = self._ring_influence(geo)
        rhs = self._rhs(geo.normals, v_inf)

        def gmres(lu: Factorization, limit: int, start):
            return krylov.gmres(a.__matmul__, lu.solve, rhs, KRYLOV_RTOL, limit, start)

        rings, iterations = None if guess is None else self._rings(guess), 0
        if factorization is not None:
            rings, iterations, converged = gmres(factorization, max_iterations, rings)
            if converged:
                return _Solution(geo, factorization, rings, False, iterations)
        if not prepare_reuse:   # a copy of a in single precision: half the size, faster
            single = self._factorize(geo, False, matrix=a, single=True)
            rings, more, converged = gmres(single, SINGLE_LU_ITERATIONS, rings)
            iterations += more
            if converged:
                return _Solution(geo, single, rings, True, iterations)
            del single          # let it go before a is overwritten by its double LU
        double = self._factorize(geo, prepare_reuse, matrix=a)
        return _Solution(geo, double, double.solve(rhs), True, iterations)

    def _result(self, solution: _Solution, V_inf: float, v_inf, alpha: float, rho: float,
                S_ref: float, c_ref: float, moment_point) -> VortexLatticeResult:
        """The panel forces and pressures (Eq. 10b) and the coefficients (far field:
        :meth:`_trefftz`) of a solve path's solution."""
        geo, factorization = solution.geo, solution.factorization
        gamma = self._horseshoes(solution.rings)
        bound = (geo.bound_b - geo.bound_a).reshape(-1, 3)
        mid = (0.5 * (geo.bound_a + geo.bound_b)).reshape(-1, 3)
        v = solution.velocity
        if v is None:
            points, own = self._force_points(geo)
            on_across = None if own is None else own[:, 0] * self.ns + own[:, 1]
            v = v_inf + geo.filaments.velocity(points, *self._segment_strengths(gamma, geo.n_wake),
                                               on_across=on_across)
        forces = rho * gamma[:, None] * np.cross(v, bound)                  # Eq. 10b
        dp = np.einsum("ij,ij->i", forces, geo.normals) / geo.areas

        q = 0.5 * rho * V_inf**2
        total = forces.sum(axis=0)
        lift, drag = total @ lift_direction(alpha), total @ freestream_direction(alpha)
        moment = np.cross(mid - moment_point, forces).sum(axis=0)[1]
        lift_far, drag_far = self._trefftz(geo, gamma, v_inf, rho, alpha)
        if geo.wake is not None:
            wake = geo.wake
        else:
            wake = geo.grid[:, -1:] + self.wake_stations(geo.grid, c_ref)[:, None] * self._wake_direction(alpha)
        relaxed = self.relaxed and factorization.wake_residual is not None
        return VortexLatticeResult(
            gamma=gamma, dp=dp, forces=forces, force_points=mid, velocity=v,
            control_points=geo.control_points, normals=geo.normals, areas=geo.areas,
            nodes=geo.grid.reshape(-1, 3).copy(), nc=self.nc, ns=self.ns,
            CL=lift_far / (q * S_ref) + 0.0, CDi=drag_far / (q * S_ref) + 0.0,   # + 0.0: no -0.0 at alpha 0
            CL_near=lift / (q * S_ref) + 0.0, CD_near=drag / (q * S_ref) + 0.0,
            CM_le=moment / (q * S_ref * c_ref) + 0.0, lift=lift, drag=drag,
            V_inf=V_inf, alpha=float(alpha), rho=rho, q=q,
            S_ref=float(S_ref), c_ref=float(c_ref), moment_point=moment_point, wake=wake,
            wake_residual=factorization.wake_residual if relaxed else None,
            wake_sweeps=factorization.wake_sweeps if relaxed else 0,
            wake_converged=factorization.wake_residual <= self.wake_tolerance if relaxed else None,
            factorization=factorization, factorized=solution.factorized,
            krylov_iterations=solution.krylov_iterations)

    # ------------------------------------------------------------------ far field
    def _trefftz(self, geo: _Geometry, gamma, v_inf, rho, alpha):
        """Lift and induced drag (N) in the Trefftz plane normal to the wake direction u.

        The trailing vortices leave the trailing-edge nodes; projected on the plane (y, u x y)
        they are point vortices of strength gamma_strip(j-1) - gamma_strip(j). Lift is
        rho V_inf x (gamma_strip s) summed over the wake-sheet segments s; the induced drag is
        -rho/2 sum gamma_strip (w . nu) |s| with w the 2-D induced velocity at the segment
        mid-points and nu = u x s / |s| (Katz & Plotkin Sec. 12.3).
        """
        u = self._wake_direction(alpha)
        e1, e2 = np.array([0.0, 1.0, 0.0]), np.cross(u, [0.0, 1.0, 0.0])
        te = geo.grid[:, -1]   # a relaxed wake too: where its lines leave the wing (module docstring)
        pts = np.column_stack([te @ e1, te @ e2])                           # (ns+1, 2)
        strip = gamma.reshape(self.ns, self.nc).sum(axis=1)
        vortex = np.diff(np.concatenate([[0.0], strip, [0.0]])) * -1.0       # along +u
        s = np.diff(pts, axis=0)
        mids = 0.5 * (pts[1:] + pts[:-1])
        r = mids[:, None, :] - pts[None, :, :]
        w = (vortex[None, :, None] * np.stack([-r[..., 1], r[..., 0]], axis=-1)
             / (2.0 * np.pi * np.einsum("ijk,ijk->ij", r, r)[..., None])).sum(axis=1)
        drag = -0.5 * rho * np.sum(strip * (w[:, 0] * -s[:, 1] + w[:, 1] * s[:, 0]))
        s3 = s[:, :1] * e1 + s[:, 1:] * e2
        lift = rho * np.cross(v_inf, strip @ s3) @ lift_direction(alpha)
        return lift, drag

    # ------------------------------------------------------------------ reference values
    def reference(self, positions) -> dict:
        """Default reference values of a geometry.

        S_ref: planform area (panel areas projected on the x-y plane). c_ref: the root chord,
        the longest chord |x(nc, j) - x(0, j)| over the span stations j: the sail's foot, the
        centre chord of a symmetric wing. moment_point: that station's leading-edge node (the
        tack; the mid-span leading-edge point of a symmetric wing); among stations of equal
        longest chord (a rectangle) the one(s) nearest mid-span j = ns/2, averaged if two."""
        g = self.grid(positions)
        n = panel_normals(g)
        chords = np.linalg.norm(g[:, -1] - g[:, 0], axis=-1)
        longest = np.flatnonzero(chords >= (1 - 1e-9) * chords.max())
        offset = np.abs(longest - 0.5 * self.ns)
        root = longest[offset == offset.min()]
        return {"S_ref": 0.5 * np.abs(n[..., 2]).sum(), "c_ref": chords.max(),
                "moment_point": g[root, 0].mean(axis=0)}


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (rad) between the vectors a and b (..., 3)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("...k,...k->...", a, b))


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """v (m, 3) normalized; ``fallback`` where |v| vanishes (a stagnation point)."""
    size = np.linalg.norm(v, axis=-1, keepdims=True)
    tiny = size[:, 0] <= 1e-9 * np.linalg.norm(fallback)
    out = v / np.where(tiny[:, None], 1.0, size)
    out[tiny] = fallback
    return out


def _outside_caller() -> int:
    """The ``stacklevel`` of a warning raised in this module that names the first caller
    outside it (the user's call of :meth:`VortexLattice.solve` or ``factorize``)."""
    frame, level = sys._getframe(2), 2
    while frame is not None and frame.f_code.co_filename == __file__:
        frame, level = frame.f_back, level + 1
    return level


def _positive(name, value):
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return float(value)


def check_angle(alpha):
    if not (np.isfinite(alpha) and abs(alpha) < 0.5 * np.pi):
        raise ValueError(f"alpha must be finite and below 90 degrees in magnitude (a lattice of "
                         f"attached flow), got {np.degrees(alpha)!r} deg")
