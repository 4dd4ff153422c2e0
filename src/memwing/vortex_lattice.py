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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np
import scipy.linalg

from .biot_savart import Filaments
from .mesh import fold_defect, panel_normals

WAKES = ("freestream", "x")
VELOCITY_POINTS = ("midpoint", "control_point")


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


@dataclass(frozen=True)
class _Geometry:
    grid: np.ndarray            # (ns+1, nc+1, 3)
    bound_a: np.ndarray         # (ns, nc, 3)
    bound_b: np.ndarray
    control_points: np.ndarray  # (Np, 3)
    normals: np.ndarray         # (Np, 3)
    areas: np.ndarray           # (Np,)
    build_filaments: object     # () -> Filaments: built on first use (a reuse solve needs none)

    @cached_property
    def filaments(self) -> Filaments:
        """Side-line pieces, bound segments and legs of this geometry."""
        return self.build_filaments()


class VortexLattice:
    """Horseshoe lattice for an ``nc`` x ``ns`` panel grid.

    ``wake``: direction of the semi-infinite legs, "freestream" (default) or "x".
    ``core``: vortex core radius as a fraction of the lattice extent (largest coordinate
    range), keeping near-singular cases (points on filament lines) finite.
    ``velocity_at``: where the total velocity of Eq. 10b is evaluated: "midpoint" of the
    bound segment (default, the usual practice) or "control_point" (the paper's choice).
    ``chunk_bytes``: size of one (points x filament points) temporary of the Biot–Savart
    kernel (about six per worker); ``workers``: threads (default: the usable CPUs).
    """

    def __init__(self, nc: int, ns: int, wake: str = "freestream", core: float = 1e-6,
                 velocity_at: str = "midpoint", chunk_bytes: int = 2**21, workers: int | None = None):
        if int(nc) != nc or int(ns) != ns or nc < 1 or ns < 1:
            raise ValueError(f"nc and ns must be positive integers, got {nc!r}, {ns!r}")
        if wake not in WAKES:
            raise ValueError(f"unknown wake {wake!r}; choose one of {WAKES}")
        if velocity_at not in VELOCITY_POINTS:
            raise ValueError(f"unknown velocity_at {velocity_at!r}; choose one of {VELOCITY_POINTS}")
        if not np.isfinite(core) or core < 0:
            raise ValueError(f"core must be finite and >= 0, got {core!r}")
        self.nc, self.ns = int(nc), int(ns)
        self.wake, self.core, self.velocity_at = wake, float(core), velocity_at
        self.chunk_bytes = int(chunk_bytes)
        self.workers = workers
        self._lu = None
        self._velocity = None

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

    def _geometry(self, positions, alpha: float) -> _Geometry:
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
        # segments join Q_i across neighbouring lines.
        line = np.stack([quarter, trail], axis=2).reshape(self.ns + 1, 2 * self.nc, 3)
        filaments = partial(Filaments, line.transpose(1, 0, 2), self._wake_direction(alpha),
                            self.core * extent, step=2, chunk_bytes=self.chunk_bytes,
                            workers=self.workers)
        return _Geometry(g, quarter[:-1], quarter[1:], (le_mid + 0.75 * (te_mid - le_mid)).reshape(-1, 3),
                         n.reshape(-1, 3), area.ravel(), filaments)

    def _wake_direction(self, alpha: float) -> np.ndarray:
        return freestream_direction(alpha) if self.wake == "freestream" else np.array([1.0, 0.0, 0.0])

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
        segment that point m lies on, left out (its velocity there is zero)."""
        nc, ns = self.nc, self.ns
        a = np.empty((len(directions), len(points), self.n_panels))

        def combine(r, d, side, bound, leg):
            # side (m, 2nc-1, ns+1), bound (m, nc, ns), leg (m, ns+1): the pieces from Q_i to
            # Q_{i+1} on each line, and from Q_{nc-1} to infinity
            if own_bound is not None:
                bound[np.arange(len(bound)), own_bound[r, 0], own_bound[r, 1]] = 0.0
            pieces = np.empty((len(bound), nc, ns + 1))
            np.add(side[:, 0:-1:2], side[:, 1::2], out=pieces[:, :-1])
            np.add(side[:, -1], leg, out=pieces[:, -1])
            # ring (i, j): out along line j+1, bound i+1 reversed, back along line j, bound i
            out = a[d, r].reshape(-1, nc, ns)
            np.subtract(pieces[:, :, 1:], pieces[:, :, :-1], out=out)
            out += bound
            out[:, :-1] -= bound[:, 1:]

        geo.filaments.normal_wash(points, directions, combine)
        return a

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

    def system_matrix(self, positions, alpha: float) -> np.ndarray:
        """The matrix :meth:`solve` factors: Eq. 10a in vortex-ring form, order q = i*ns + j."""
        check_angle(alpha)
        return self._ring_influence(self._geometry(positions, alpha))

    def influence_matrix(self, positions, alpha: float) -> np.ndarray:
        """A (Np, Np) of Eq. 10a in panel order: A[i, k] = normal velocity at control point i
        per unit circulation of horseshoe k."""
        nc, ns, n_p = self.nc, self.ns, self.n_panels
        rings = self.system_matrix(positions, alpha).reshape(n_p, nc, ns)
        horseshoes = np.cumsum(rings[:, ::-1], axis=1)[:, ::-1].reshape(n_p, n_p)
        back = np.argsort(self._ring_order())
        return horseshoes[np.ix_(back, back)]

    def factorize(self, positions, alpha: float, prepare_reuse: bool = False) -> None:
        """Assemble the system at these positions and store its LU for
        ``solve(..., reuse_factorization=True)`` (see :meth:`solve` for ``prepare_reuse``)."""
        check_angle(alpha)
        self._factorize(self._geometry(positions, alpha), prepare_reuse)

    def get_state(self) -> dict:
        """The stored factorization and force-velocity matrix (what a later reuse depends
        on), for checkpoints. They are shared, not copied: a factorization replaces them and
        nothing changes them in place."""
        lu, piv = self._lu if self._lu is not None else (None, None)
        return {"lu": lu, "piv": piv, "velocity": self._velocity}   # never changed in place: shared

    def set_state(self, state: dict) -> None:
        no_lu = state["lu"] is None
        self._lu = None if no_lu else (np.asarray(state["lu"]), np.asarray(state["piv"]))
        v = state.get("velocity")
        self._velocity = None if no_lu or v is None else np.asarray(v)

    @property
    def prepared(self) -> bool:
        """Whether the stored factorization has its force-velocity matrix (``prepare_reuse``)."""
        return self._velocity is not None

    def _factorize(self, geo: _Geometry, prepare_reuse: bool):
        self._lu = self._velocity = None   # never a matrix of another geometry; free them first
        # A is C-ordered, so A.T is Fortran-ordered and LAPACK factors it in place.
        self._lu = scipy.linalg.lu_factor(self._ring_influence(geo).T, overwrite_a=True, check_finite=False)
        self._velocity = self._velocity_matrix(geo) if prepare_reuse else None

    def _circulation(self, normals: np.ndarray, v_inf: np.ndarray):
        """Ring strengths (ring order q) from the stored LU and the right-hand side of
        Eq. 10a, and the horseshoe circulations gamma (Np,) in panel order."""
        order = self._ring_order()
        rings = scipy.linalg.lu_solve(self._lu, -normals[order] @ v_inf, trans=1, check_finite=False)
        gamma = rings.reshape(self.nc, self.ns).copy()
        gamma[1:] -= rings.reshape(self.nc, self.ns)[:-1]
        return rings, gamma.T.ravel()

    # ------------------------------------------------------------------ Eq. 10b
    def _segment_strengths(self, gamma: np.ndarray):
        """Net circulation of the side pieces (2nc-1, ns+1), bound segments (nc, ns) and
        legs (ns+1,), in the layout of the filament grid."""
        g = gamma.reshape(self.ns, self.nc).T
        padded = np.zeros((self.nc, self.ns + 2))
        padded[:, 1:-1] = g
        # line j carries +gamma of horseshoes (i, j-1) and -gamma of (i, j) from Q_i downstream
        along = np.cumsum(padded[:, :-1] - padded[:, 1:], axis=0)
        side = np.empty((2 * self.nc - 1, self.ns + 1))
        side[0::2], side[1::2] = along, along[:-1]
        return side, g, along[-1]

    def solve(self, positions, V_inf: float, alpha: float, rho: float = 1.225,
              S_ref: float | None = None, c_ref: float | None = None, moment_point=None,
              reuse_factorization: bool = False, prepare_reuse: bool = False) -> VortexLatticeResult:
        """Circulations (Eq. 10a), panel forces and pressures (Eq. 10b) and coefficients.

        S_ref, c_ref and moment_point default to :meth:`reference` of these positions; pass
        the undeformed values when the geometry deforms. Each solve stores its LU; with
        ``reuse_factorization=True`` the stored LU (of an earlier, nearby geometry) is used
        with this geometry's normals in the right-hand side and this geometry's bound
        segments for the forces, an approximation of first order in the change of geometry
        since the factorization. ``prepare_reuse=True`` also stores, with a new LU, the
        induced velocity at the force points per unit circulation (3 Np^2 numbers, about twice
        the cost of the system matrix); reuse solves then take the velocity of Eq. 10b from
        it instead of evaluating Biot–Savart again: an error of the same (first) order in the
        change of geometry, a few times larger than Biot–Savart's at the new geometry.
        """
        V_inf, rho = _positive("V_inf", V_inf), _positive("rho", rho)
        check_angle(alpha)
        geo = self._geometry(positions, alpha)
        ref = self.reference(geo.grid) if any(v is None for v in (S_ref, c_ref, moment_point)) else {}
        S_ref = ref["S_ref"] if S_ref is None else _positive("S_ref", S_ref)
        c_ref = ref["c_ref"] if c_ref is None else _positive("c_ref", c_ref)
        moment_point = ref["moment_point"] if moment_point is None else np.asarray(moment_point, float)
        reuse = reuse_factorization and self._lu is not None
        if not reuse:
            self._factorize(geo, prepare_reuse)
        v_inf = V_inf * freestream_direction(alpha)
        rings, gamma = self._circulation(geo.normals, v_inf)

        bound = (geo.bound_b - geo.bound_a).reshape(-1, 3)
        mid = (0.5 * (geo.bound_a + geo.bound_b)).reshape(-1, 3)
        if reuse and self.prepared:
            v = v_inf + (self._velocity @ rings).reshape(3, -1).T
        else:
            points, own = self._force_points(geo)
            on_across = None if own is None else own[:, 0] * self.ns + own[:, 1]
            v = v_inf + geo.filaments.velocity(points, *self._segment_strengths(gamma), on_across=on_across)
        forces = rho * gamma[:, None] * np.cross(v, bound)                  # Eq. 10b
        dp = np.einsum("ij,ij->i", forces, geo.normals) / geo.areas

        q = 0.5 * rho * V_inf**2
        total = forces.sum(axis=0)
        lift, drag = total @ lift_direction(alpha), total @ freestream_direction(alpha)
        moment = np.cross(mid - moment_point, forces).sum(axis=0)[1]
        lift_far, drag_far = self._trefftz(geo, gamma, v_inf, rho, alpha)
        return VortexLatticeResult(
            gamma=gamma, dp=dp, forces=forces, force_points=mid, velocity=v,
            control_points=geo.control_points, normals=geo.normals, areas=geo.areas,
            nodes=geo.grid.reshape(-1, 3).copy(), nc=self.nc, ns=self.ns,
            CL=lift_far / (q * S_ref), CDi=drag_far / (q * S_ref),
            CL_near=lift / (q * S_ref), CD_near=drag / (q * S_ref),
            CM_le=moment / (q * S_ref * c_ref), lift=lift, drag=drag,
            V_inf=V_inf, alpha=float(alpha), rho=rho, q=q,
            S_ref=float(S_ref), c_ref=float(c_ref), moment_point=moment_point)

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
        te = geo.grid[:, -1]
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


def _positive(name, value):
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return float(value)


def check_angle(alpha):
    if not (np.isfinite(alpha) and abs(alpha) < 0.5 * np.pi):
        raise ValueError(f"alpha must be finite and below 90 degrees in magnitude (a lattice of "
                         f"attached flow), got {np.degrees(alpha)!r} deg")
