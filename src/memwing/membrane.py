"""The membrane problem: supports, equations, assembly of the tangent K and the
out-of-balance force R - F (paper Sec. II.A, Eqs. 2-6, A2).

The element arrays come from :mod:`memwing.element`; assembly is one scatter of them into a
fixed sparse pattern. The modified Newton-Raphson iteration on K and R - F is
:mod:`memwing.newton`, the tangent's LU :mod:`memwing.tangent_lu`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import scipy.sparse as sp

from . import element, wrinkle
from .bending import bending_matrix
from .compiled import COMPILED_FROM, load as load_kernels, pick
from .element import H_GAUSS, element_geometry
from .mesh import Mesh

ISOTROPIC = np.array([1.0, 1.0, 0.0])   # an equal biaxial strain (1, 1, 0), Voigt

# the element routines and the material law evaluated in NumPy (memwing.element, memwing.wrinkle)
NUMPY_KERNELS = SimpleNamespace(strain=element.strain, respond=wrinkle.respond,
                                internal_force=element.internal_force, tangent_stiffness=element.tangent_stiffness,
                                pressure_load=element.pressure_load, pressure_stiffness=element.pressure_stiffness)


def _warm_up(kernels) -> None:
    """Compile (or load from numba's cache) every element kernel, on one flat element."""
    X = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]])
    geo = element_geometry(X, 1e-3)
    F, e = kernels.strain(np.zeros((1, 4, 3)), geo)
    r = kernels.respond(e, 1e9, 0.3)
    kernels.internal_force(F, r.stress, geo)
    kernels.tangent_stiffness(F, r.stress, r.tangent, geo)
    kernels.pressure_load(X, np.ones(1))
    kernels.pressure_stiffness(X, np.ones(1))


@functools.cache
def compiled_kernels():
    """The routines of NUMPY_KERNELS from memwing.element_compiled, or None where they do not
    run (:func:`memwing.compiled.load`); the answer is kept for the process."""
    module = load_kernels("element_compiled", _warm_up, "membrane element kernels")
    return None if module is None else SimpleNamespace(**{name: getattr(module, name) for name in vars(NUMPY_KERNELS)})


_COMPONENTS = {"x": 0, "y": 1, "z": 2, "1": 0, "2": 1, "3": 2}


def _rotation(c: np.ndarray, centre: np.ndarray, extent: float) -> str:
    """Words for the rigid motion v(x) = t + w x (x - centre), c = (t, w), w != 0 (a free
    translation is refused earlier, by the components the supports fix)."""
    t, w = c[:3], c[3:]
    point = centre + np.cross(w, t) / (w @ w)       # the axis's point nearest the centre
    point[np.abs(point) < 1e-9 * extent] = 0.0
    return "rotation about the axis along " + _direction(w) + " through (" + \
        ", ".join(f"{v:.3g}" for v in point + 0.0) + ") m"


def _direction(v: np.ndarray) -> str:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if abs(v[k]) > 1 - 1e-6:
        return "xyz"[k]
    return "(" + ", ".join(f"{a:.3g}" for a in v + 0.0) + ")"


def check_pretension(value: float) -> float:
    """``value`` if it is a valid Membrane.pretension (finite, >= 0), else ValueError."""
    try:
        ok = bool(np.isfinite(value) and value >= 0)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"pretension (the initial isotropic prestrain eps0) must be finite "
                         f"and >= 0, got {value!r}")
    return float(value)


@dataclass
class GaussState:
    """Per-Gauss-point results, arrays shaped (elements, 9, ...)."""

    state: np.ndarray              # wrinkle.TAUT / WRINKLED / SLACK
    strain: np.ndarray             # Green strain, Voigt, local initial frame (without the
                                   # pretension: the material law sees strain + eps0 (1, 1, 0))
    stress: np.ndarray             # second Piola–Kirchhoff stress, Voigt, local initial frame
    principal_stress: np.ndarray   # (.., 2) sigma1 >= sigma2
    direction: np.ndarray          # (.., 3) unit vector of sigma1, pushed to the current shape
    position: np.ndarray           # (.., 3) current position of the Gauss point

    def counts(self) -> tuple[int, int, int]:
        """Numbers of taut, wrinkled and slack Gauss points."""
        c = np.bincount(self.state.ravel(), minlength=3)
        return int(c[0]), int(c[1]), int(c[2])


@dataclass
class Membrane:
    """An elastic membrane on a :class:`~memwing.mesh.Mesh` with its boundary conditions:
    the problem :class:`memwing.newton.NewtonSolver` solves, by the tangent K and the
    out-of-balance force R - F of :meth:`system` (Eq. 6) at the displacements :attr:`u`.

    ``constraints`` maps node-set names of the mesh (or integer node arrays given as
    ``(nodes, components)`` pairs in ``extra_constraints``) to the fixed displacement
    components, e.g. ``{"perimeter": "xyz"}`` or ``{"luff": "xz", "head": "xyz"}``.
    Constrained DOFs are eliminated; coincident nodes share their DOFs.
    ``span`` is the length b of Eq. (8) (default: the mesh's extent along y).
    ``consistent`` selects the exact wrinkled tangent (default) or the paper's C_W;
    ``load_stiffness`` adds the follower-pressure stiffness (non-symmetric) to the tangent.
    ``pretension`` is a real, persistent initial isotropic prestrain eps0 >= 0 (Pi2 =
    eps0 E d / (q b), Eq. 11): the material law (stress, internal force, both parts of the
    tangent) sees the Green strain + eps0 (1, 1, 0) throughout the solve, so the undeformed
    membrane carries the isotropic prestress E eps0 / (1 - nu). It is unrelated to the
    artificial ``prestrain`` of the first iteration
    (:meth:`memwing.newton.NewtonSolver.first_prestrain`), which it makes
    unnecessary. 0 (default) is the unstressed membrane.
    ``bending`` is the film's bending stiffness D >= 0 (N m; :func:`memwing.bending.film_stiffness`
    gives E d^3 / (12 (1 - nu^2))): a plate term on the deflection of a flat membrane
    (:mod:`memwing.bending`), constant in the displacements, in the tangent and the internal
    force. 0 (default) is the paper's pure membrane.
    ``compiled`` evaluates the element routines and the material law by their compiled twins
    (:mod:`memwing.element_compiled`, the same equations to rounding) if True, in NumPy if
    False, and if None (default) compiled from COMPILED_FROM (memwing.compiled) elements on where
    numba runs (:mod:`memwing.compiled`).
    """

    mesh: Mesh
    E: float
    nu: float
    thickness: float
    constraints: dict = field(default_factory=dict)
    extra_constraints: tuple = ()
    span: float | None = None
    consistent: bool = True
    load_stiffness: bool = True
    pretension: float = 0.0
    bending: float = 0.0
    compiled: bool | None = None

    def __post_init__(self):
        wrinkle.check_material(self.E, self.nu)
        self.pretension = check_pretension(self.pretension)
        if not np.isfinite(self.thickness) or self.thickness <= 0:
            raise ValueError(f"thickness must be positive and finite, got {self.thickness!r}")
        if isinstance(self.bending, (bool, np.bool_)) or not isinstance(self.bending, (int, float, np.floating)) \
                or not np.isfinite(self.bending) or self.bending < 0:
            raise ValueError(f"bending stiffness must be a finite number >= 0 in N m, got {self.bending!r} (the "
                             "film's own is memwing.bending.film_stiffness(E, nu, thickness))")
        quads = self._quads = self.mesh.quads          # (a property of the mesh, made on each call)
        self._X = self.mesh.nodes[quads]                # initial element nodes (ne, 4, 3)
        self.geometry = element_geometry(self._X, self.thickness)
        kernels = pick(self.compiled, len(quads) >= COMPILED_FROM, compiled_kernels, "element_compiled",
                       "membrane element kernels")
        self.kernels = kernels or NUMPY_KERNELS   # strain, respond, internal_force, ... (either module's)
        if self.span is None:
            self.span = float(np.ptp(self.mesh.nodes[:, 1]))
        if not self.span > 0:
            raise ValueError(f"span b must be positive, got {self.span!r}")
        self._number_equations(quads)
        self._u = np.zeros((self.mesh.n_nodes, 3))
        self._cached_state = None  # (material, u, _material_state(u)) of the last state asked for

    @property
    def u(self) -> np.ndarray:
        """Nodal displacements ^t u (n_nodes, 3), m."""
        return self._u

    @u.setter
    def u(self, value):
        value = np.asarray(value, dtype=float)
        if value.shape != (self.mesh.n_nodes, 3) or not np.all(np.isfinite(value)):
            raise ValueError(f"displacements u must be finite, of shape ({self.mesh.n_nodes}, 3); "
                             f"got shape {value.shape}")
        self._u = value

    def start_from(self, u) -> None:
        """Start from the displacements ``u`` (n_nodes, 3), e.g. a converged shape carried
        over from another lattice: the supports' components are set to 0 and coincident
        nodes take their representative's value, so the state is one the iteration can reach."""
        u = np.asarray(u, dtype=float)
        self.u = u                                   # checks shape and finiteness
        self.u = self.expand(self.free_values(u))

    def free_values(self, u: np.ndarray) -> np.ndarray:
        """The free-DOF vector of nodal values u (n_nodes, 3): each equation takes its
        representative node's value; constrained components are dropped."""
        free = np.zeros(self.n_eq)
        free[self._own_eq] = u[self._own]
        return free

    # -- DOF numbering and sparse pattern ---------------------------------------------
    def _number_equations(self, quads):
        fixed = np.zeros((self.mesh.n_nodes, 3), dtype=bool)
        for name in self.constraints:
            if isinstance(name, str) and name not in self.mesh.node_sets:
                raise ValueError(f"unknown node set {name!r}; this mesh has {sorted(self.mesh.node_sets)}")
        items = [(self.mesh.node_sets[name] if isinstance(name, str) else name, comps)
                 for name, comps in self.constraints.items()] + list(self.extra_constraints)
        for nodes, comps in items:
            comps = "xyz" if comps == "all" else comps
            bad = set(comps) - set(_COMPONENTS)
            if bad:
                raise ValueError(f"unknown displacement component(s) {sorted(bad)}; use x, y, z")
            nodes = np.atleast_1d(np.asarray(nodes))
            if nodes.dtype.kind not in "iu" or nodes.ndim != 1 or not np.all((nodes >= 0) & (nodes < self.mesh.n_nodes)):
                raise ValueError(f"constrained nodes must be node indices 0..{self.mesh.n_nodes - 1}, "
                                 f"got {nodes.ravel()[:10].tolist()}")
            fixed[nodes[:, None], [_COMPONENTS[c] for c in comps]] = True
        rep = self.mesh.representative
        group_fixed = np.zeros_like(fixed)
        np.logical_or.at(group_fixed, rep, fixed)
        fixed = group_fixed[rep]
        for c, name in enumerate("xyz"):
            if not fixed[:, c].any():
                raise ValueError(
                    f"unconstrained system: no displacement in {name} is fixed, so the membrane "
                    "has a free rigid-body translation; add constraints"
                )
        self._fixed = fixed
        eq_rep = -np.ones((self.mesh.n_nodes, 3), dtype=np.int64)
        free_rep = ~fixed & (rep == np.arange(self.mesh.n_nodes))[:, None]
        eq_rep[free_rep] = np.arange(free_rep.sum())
        self.n_eq = int(free_rep.sum())
        if self.n_eq == 0:
            raise ValueError(f"the supports fix every displacement of this {self.mesh.nc}x{self.mesh.ns} "
                             "lattice: there is nothing to solve (a finer mesh has free nodes)")
        self._build_pattern(eq_rep[rep], quads)

    def check_supports(self):
        """ValueError naming a rigid-body motion (a translation, or a rotation about a named
        axis) that the supports leave free: a mechanism the membrane's stiffness cannot stop,
        along which Newton would wander without end. The first Newton iteration calls it;
        callers that can, call it before anything is built."""
        centre = self.mesh.nodes.mean(axis=0)
        X = self.mesh.nodes - centre
        modes = np.zeros((6, self.mesh.n_nodes, 3))
        modes[[0, 1, 2], :, [0, 1, 2]] = 1.0
        for k, axis in enumerate(np.eye(3)):
            modes[3 + k] = np.cross(axis, X)
        # the modes' components on the fixed DOFs: a combination with none there is free
        _, sv, vt = np.linalg.svd(modes[:, self._fixed].T, full_matrices=True)
        rank = int(np.count_nonzero(sv > 1e-9 * sv.max())) if sv.size else 0
        if rank < 6:
            extent = float(np.ptp(self.mesh.nodes, axis=0).max())
            free = f"{6 - rank} rigid-body motions" if rank < 5 else "a rigid-body motion"
            raise ValueError(f"the supports leave {free} free (a mechanism; "
                             f"{_rotation(vt[-1], centre, extent)}): fix more displacement components")

    def _build_pattern(self, dof_eq, quads):
        """Equation numbers (n_nodes, 3; -1 if fixed) and the fixed sparse pattern of K,
        compressed by columns, that assembly scatters into."""
        self.dof_eq = dof_eq
        nodal = dof_eq[quads]                               # (ne, 4, 3): entries (k, l, i, j)
        shape = (len(quads), 4, 4, 3, 3)
        rows = np.broadcast_to(nodal[:, :, None, :, None], shape).ravel()
        cols = np.broadcast_to(nodal[:, None, :, None, :], shape).ravel()
        keep = (rows >= 0) & (cols >= 0)
        self._k_keep = np.flatnonzero(keep)
        self._own = (dof_eq >= 0) & (self.mesh.representative == np.arange(self.mesh.n_nodes))[:, None]
        self._own_eq = dof_eq[self._own]       # free_values: each equation's representative node
        bending = self._bending_on_equations(dof_eq)
        b = bending.tocoo()
        # K_b for K_b U in extended precision (_bending_force); None without bending
        self._bending_extended = sp.csr_matrix(bending, dtype=np.longdouble) if b.nnz else None
        key = np.concatenate([cols[keep] * self.n_eq + rows[keep], b.col * self.n_eq + b.row])
        unique, slot = np.unique(key, return_inverse=True)
        self._k_slot = slot[:keep.sum()]
        self._bending_data = np.bincount(slot[keep.sum():], weights=b.data, minlength=len(unique)) if b.nnz else None
        self._k_indices = (unique % self.n_eq).astype(np.int32)
        self._k_indptr = np.concatenate(
            [[0], np.cumsum(np.bincount(unique // self.n_eq, minlength=self.n_eq))]).astype(np.int32)
        self._f_keep = np.flatnonzero(nodal.ravel() >= 0)
        self._f_slot = nodal.ravel()[self._f_keep]

    def _bending_on_equations(self, dof_eq) -> sp.csr_matrix:
        """The bending stiffness on the free DOFs, S^T K_w S with w = S U the deflections
        along the reference normal (coincident nodes share their equations); empty
        without bending."""
        if not self.bending:
            return sp.csr_matrix((self.n_eq, self.n_eq))
        K_w, normal = bending_matrix(self.mesh.nodes, self._quads, self.bending, self.nu)
        node, comp = np.nonzero(dof_eq >= 0)
        S = sp.csr_matrix((normal[comp], (node, dof_eq[node, comp])), shape=(self.mesh.n_nodes, self.n_eq))
        S.eliminate_zeros()
        return (S.T @ K_w @ S).tocsr()

    def assemble_matrix(self, Ke: np.ndarray) -> sp.csc_matrix:
        """Direct-stiffness assembly of element matrices in node blocks (ne, 4, 4, 3, 3)
        on the free DOFs, plus the constant bending stiffness if there is one."""
        data = np.bincount(self._k_slot, weights=Ke.reshape(-1)[self._k_keep],
                           minlength=len(self._k_indices))
        if self._bending_data is not None:
            data += self._bending_data
        return sp.csc_matrix((data, self._k_indices, self._k_indptr), shape=(self.n_eq, self.n_eq))

    def assemble_vector(self, Fe: np.ndarray) -> np.ndarray:
        """Direct-stiffness assembly of element vectors (ne, 12) on the free DOFs."""
        return np.bincount(self._f_slot, weights=Fe.reshape(-1)[self._f_keep], minlength=self.n_eq)

    def expand(self, U_free: np.ndarray) -> np.ndarray:
        """Nodal (n_nodes, 3) array from free-DOF values; constrained DOFs get 0."""
        return np.where(self.dof_eq >= 0, np.append(U_free, 0.0)[self.dof_eq], 0.0)

    # -- element evaluation ----------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """Current node positions ^t x = ^0 x + ^t u (Eq. 2d)."""
        return self.mesh.nodes + self.u

    def check_pressure(self, dp):
        """The panel pressures dp (a number or one per panel) as an array of n_panels, checked."""
        dp = np.asarray(dp, dtype=float)
        if dp.shape not in ((), (1,), (self.mesh.n_panels,)):
            raise ValueError(f"pressures dp: {dp.size} values for a lattice of {self.mesh.n_panels} panels")
        dp = np.broadcast_to(dp, (self.mesh.n_panels,))
        if not np.all(np.isfinite(dp)):
            raise ValueError("pressures dp must be finite (got NaN or infinity)")
        return dp

    def material_strain(self, e: np.ndarray, prestrain: float = 0.0) -> np.ndarray:
        """The strain the material law sees for Green strains e (..., 3): e + (pretension +
        prestrain) (1, 1, 0); e itself (the same array, bit for bit) when both are 0."""
        extra = self.pretension + prestrain
        return e + extra * ISOTROPIC if extra else e

    def _material_state(self, u=None):
        """Element nodes x, F, Green strain and wrinkle response (to the Green strain plus
        the pretension, :meth:`material_strain`) at displacement u (default the current
        one). The last is kept: the FMU asks for the counts after an iteration and the next
        iteration starts from the same state. The cache is checked against a copy of u
        (and the material, pretension included), so changing u in place is safe."""
        u = self.u if u is None else u
        key = (self.E, self.nu, self.consistent, self.pretension)
        cached = self._cached_state
        if cached is not None and cached[0] == key and np.array_equal(cached[1], u):
            return cached[2]
        ue = u[self._quads]
        x = self._X + ue
        F, e = self.kernels.strain(ue, self.geometry)   # from du/dX: no cancellation in E
        state = x, F, e, self.kernels.respond(self.material_strain(e), self.E, self.nu, self.consistent)
        self._cached_state = (key, np.array(u, dtype=float), state)
        return state

    def internal_force(self, u=None) -> np.ndarray:
        """Assembled internal force F on the free DOFs at displacement u (Eq. A2c), the
        bending's K_b U included."""
        _, F, _, resp = self._material_state(u)
        return self.assemble_vector(self.kernels.internal_force(F, resp.stress, self.geometry)) + self._bending_force(u)

    def _bending_force(self, u=None):
        """K_b U at displacement u; 0 without bending.

        Summed in extended precision: K_b U is a fourth difference of U, small against its
        terms (D U / h^2 each), and the double-precision rounding of that sum is noise at
        every wavelength, which the membrane's compliance at long wavelengths amplifies (the
        sail with bending under a fixed pressure: R_U stalled near 1e-11 at 50 x 50 and
        1e-10..1e-9 at 100 x 100, growing with the plate operator's h^-4 conditioning)."""
        if self._bending_extended is None:
            return 0.0
        U = self.free_values(self.u if u is None else u).astype(np.longdouble)
        return (self._bending_extended @ U).astype(float)

    def out_of_balance(self, dp, u=None) -> np.ndarray:
        """R - F on the free DOFs at displacement u, the right-hand side of Eq. (6)."""
        x, F, _, resp = self._material_state(u)
        dp = self.check_pressure(dp)
        k = self.kernels
        return (self.assemble_vector(k.pressure_load(x, dp) - k.internal_force(F, resp.stress, self.geometry))
                - self._bending_force(u))

    def load(self, dp, u=None) -> np.ndarray:
        """Assembled follower pressure load R on the free DOFs (Eq. A2d)."""
        return self.assemble_vector(self.kernels.pressure_load(self._material_state(u)[0], self.check_pressure(dp)))

    def system(self, dp, u=None, prestrain: float = 0.0):
        """Tangent K = K_L + K_NL (- dR/du) and out-of-balance force R - F at u (Eq. 6).

        ``prestrain`` adds an equal biaxial strain to the state from which the tangent is
        assembled (not to F): the artificial prestrain that lets a flat, unstressed
        membrane take its first step (Sec. III.A). The ``pretension``, by contrast, is in
        both (it is part of the material's strain).
        """
        dp = self.check_pressure(dp)
        x, F, e, resp = self._material_state(u)
        if prestrain:
            prestrained = self.material_strain(e, prestrain)
            resp_k = self.kernels.respond(prestrained, self.E, self.nu, self.consistent)
        else:
            resp_k = resp
        Ke = self.kernels.tangent_stiffness(F, resp_k.stress, resp_k.tangent, self.geometry)
        if self.load_stiffness:
            Ke -= self.kernels.pressure_stiffness(x, dp)
        return self.assemble_matrix(Ke), self.out_of_balance(dp, u)

    # -- results ----------------------------------------------------------------------
    def gauss_state(self) -> GaussState:
        """Wrinkle state, stresses and principal directions at every Gauss point."""
        x, F, e, resp = self._material_state()
        s1, s2, theta = wrinkle.principal(resp.stress, shear_factor=1.0)
        local = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        d = np.einsum("egia,ega->egi", F, local)
        d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
        pos = np.einsum("gk,eki->egi", H_GAUSS, x)
        return GaussState(resp.state.copy(), e.copy(), resp.stress.copy(),    # not the cache's
                          np.stack([s1, s2], axis=-1), d, pos)

    def counts(self) -> tuple[int, int, int]:
        """Numbers of taut, wrinkled and slack Gauss points at the current state."""
        c = np.bincount(self._material_state()[3].state.ravel(), minlength=3)
        return int(c[0]), int(c[1]), int(c[2])
