"""The modified Newton–Raphson iteration on a membrane and its load stepping (paper Sec.
II.B, Eqs. 2c, 6 and 8).

As dolfinx's NewtonSolver: the problem, a :class:`~memwing.membrane.Membrane`, gives the
tangent K and the out-of-balance force R - F (:meth:`~memwing.membrane.Membrane.system`);
:class:`NewtonSolver` owns the iteration, its tolerances and its state; the linear solves go
to the tangent's LU (:class:`memwing.tangent_lu.TangentLU`). A step is cut so that no
element folds or turns too far, and turns to a damped (Levenberg–Marquardt) step when that
leaves too little of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from . import wrinkle
from .membrane import Membrane
from .mesh import fold_defect, folded_panel, panel_normals
from .tangent_lu import TangentLU, diagonal_entries, entry_columns

PRESTRAIN_SCALE = 0.05
MAX_ROTATION = 0.5       # rad: the largest turn of an element normal one Newton step may make
MIN_STEP_LENGTH = 2.0**-20
DAMPING_THRESHOLD = 2.0**-3   # a Newton step cut shorter than this turns to a damped one


class ConvergenceError(RuntimeError):
    """A Newton iteration that diverged or did not converge; ``history`` holds R_U."""

    def __init__(self, message: str, history=()):
        super().__init__(message)
        self.history = list(history)


@dataclass
class LoadStepResult:
    """Convergence history of :meth:`NewtonSolver.load_stepping`: one row per Newton iteration."""

    step: list = field(default_factory=list)
    iteration: list = field(default_factory=list)
    residual: list = field(default_factory=list)

    def record(self, step, iteration, residual):
        self.step.append(step)
        self.iteration.append(iteration)
        self.residual.append(residual)


def _dead_equations(K: sp.csc_matrix) -> np.ndarray:
    """Equations without stiffness (a zero diagonal)."""
    diag = np.abs(K.diagonal())
    return np.flatnonzero(diag <= 1e-14 * max(diag.max(initial=0.0), 1e-300))


def _hold(K: sp.csc_matrix, rhs: np.ndarray, eqs: np.ndarray):
    """K and rhs with the equations ``eqs`` replaced by U_eqs = 0."""
    K = K.copy()
    hold = np.zeros(K.shape[0], dtype=bool)
    hold[eqs] = True
    K.data[hold[K.indices] | hold[entry_columns(K)]] = 0.0
    K.data[diagonal_entries(K)[hold]] = 1.0
    rhs = rhs.copy()
    rhs[eqs] = 0.0
    return K, rhs


def _equations_named(membrane: Membrane, eqs: np.ndarray) -> str:
    """The nodes and components of the equations ``eqs``, the first eight of them."""
    node, comp = np.nonzero(np.isin(membrane.dof_eq, eqs))
    items = [f"node {n} {'xyz'[c]}" for n, c in zip(node[:8], comp[:8])]
    more = f" and {len(node) - 8} more" if len(node) > 8 else ""
    return ", ".join(items) + more


def _sliver_note(membrane: Membrane, i: int, j: int) -> str:
    """Why panel (i, j) may fold: it is a sliver of material without stiffness across its
    wrinkles (tension-field theory), which nothing stops from being crushed; '' otherwise."""
    grid = membrane.mesh.grid()
    corners = grid[[j, j, j + 1, j + 1], [i, i + 1, i + 1, i]]
    edges = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
    area = 0.5 * np.linalg.norm(panel_normals(grid)[j, i])
    aspect = edges.max() ** 2 / area
    state = membrane.gauss_state().state[j * membrane.mesh.nc + i]
    loose = int(np.count_nonzero(state != wrinkle.TAUT))
    if aspect < 4 or not loose:
        return ""
    return (f"; that panel is {aspect:.0f} times longer than wide and {loose} of its {state.size} Gauss "
            "points are wrinkled or slack, without stiffness across the wrinkles, so nothing keeps "
            "the sliver from being crushed: a spacing less clustered there (at a free edge) avoids it")


class NewtonSolver:
    """The modified Newton–Raphson iteration (Eq. 6) on ``membrane``.

    ``tangent_reuse`` > 0 lets :meth:`iterate` solve with the tangent factorized at an
    earlier iteration while the state is that close to it: the displacements lie within
    ``tangent_reuse`` of those it was factorized at (in the measure of Eq. 8, sum |u - u_f| / b),
    the pressures within ``tangent_reuse`` relative of its, and the last reused solve with
    unchanged pressures contracted the increment by 4. 0 (default) factorizes a new tangent
    every iteration. :meth:`load_stepping` converges to R_U < ``tol`` (Eq. 8) in at most
    ``max_iterations`` per step, and calls an R_U ``divergence_factor`` times the step's
    smallest a divergence.
    """

    def __init__(self, membrane: Membrane, tangent_reuse: float = 0.0, tol: float = 1e-10,
                 max_iterations: int = 50, divergence_factor: float = 1e6):
        self.membrane = membrane
        self.tangent_reuse = tangent_reuse
        self.tol, self.max_iterations, self.divergence_factor = tol, max_iterations, divergence_factor
        self.lu = TangentLU()
        self.iteration = 0
        self.factorizations = 0   # iterations with a new tangent (fewer under tangent_reuse)
        self.held = 0             # loaded equations the last iteration held at a zero increment
        self.residual = np.inf
        self.last_step_length = 1.0
        self._tangent = None      # the last factorized tangent, for tangent_reuse

    @property
    def tangent_reuse(self) -> float:
        return self._tangent_reuse

    @tangent_reuse.setter
    def tangent_reuse(self, value: float):
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"tangent_reuse must be finite and >= 0, got {value!r}")
        self._tangent_reuse = value

    # -- the artificial prestrain of the first iteration (Sec. III.A) -----------------
    def scaled_prestrain(self, dp, scale: float = PRESTRAIN_SCALE) -> float:
        """An artificial prestrain sized to the load: scale * (mean|dp| b / (E d))^(2/3).

        A flat membrane's first (linear) step deflects as w ~ dp / prestrain, while its
        equilibrium deflects as w ~ dp^(1/3) (the membrane law behind Pi1, Eq. 11), with
        strains ~ (dp b / (E d))^(2/3). Against that scale, ``scale`` = 0.05 lands the first
        step a few times beyond equilibrium, from where Newton approaches the stiffening
        membrane safely; a prestrain too large leaves the next tangent nearly singular.
        """
        m = self.membrane
        mean = float(np.abs(m.check_pressure(dp)).mean())
        if mean == 0.0:
            raise ValueError("cannot size the artificial prestrain: every pressure is zero")
        return scale * (mean * m.span / (m.E * m.thickness)) ** (2.0 / 3.0)

    def first_prestrain(self, dp, prestrain: float = 0.0) -> float:
        """The artificial prestrain for the next iteration with pressures dp: ``prestrain``,
        or :meth:`scaled_prestrain` if it is 0, on the first iteration; 0 after it.

        Always 0 for a membrane that starts deformed (:meth:`Membrane.start_from`) and for
        one with ``pretension`` > 0: its real prestress already gives the flat membrane its
        transverse stiffness (the first tangent is the prestressed membrane's own, the
        linear membrane of tension E d eps0 / (1 - nu)), so no artificial device is needed
        and ``prestrain`` is ignored.
        """
        if self.iteration or self.membrane.pretension > 0 or self.membrane.u.any():
            return 0.0
        return prestrain or self.scaled_prestrain(dp)

    # -- one iteration ------------------------------------------------------------------
    def iterate(self, dp, prestrain: float = 0.0, relaxation: float = 1.0) -> float:
        """One modified Newton–Raphson iteration (Eq. 6) with under-relaxation (Eq. 2c).

        Solves K U = R - F, sets ^{t+dt}u = ^t u + relaxation * U and returns
        R_U = sum |U / b| over the unconstrained DOFs (Eq. 8) of the unrelaxed increment.
        K is the tangent at ^t u, or an earlier one under ``tangent_reuse``. Equations
        without stiffness (a node surrounded by slack material) get U = 0 for this iteration;
        ``held`` counts those that carry an out-of-balance force: R_U says nothing of them, so
        an iteration that held some is no proof of equilibrium. The state is left unchanged
        if the increment is not finite.
        """
        if not 0.0 < relaxation <= 1.0 or not np.isfinite(relaxation):
            raise ValueError(f"relaxation must lie in (0, 1], got {relaxation!r}")
        if prestrain < 0 or not np.isfinite(prestrain):
            raise ValueError(f"prestrain must be finite and >= 0, got {prestrain!r}")
        m = self.membrane
        dp = m.check_pressure(dp)
        if self.iteration == 0:
            m.check_supports()
        solve = None if prestrain or not self.tangent_reuse else self._reusable_tangent(dp)
        reused = solve is not None
        if reused:
            U, n_dead, held = solve(m.out_of_balance(dp)), 0, 0
            dU = relaxation * m.expand(U)
            reused = np.all(np.isfinite(U)) and self.step_length(dU) == 1.0   # else a new tangent
        if not reused:
            K, rhs, U, solve, n_dead, held = self._new_tangent_step(dp, prestrain)
        residual = float(np.abs(U).sum() / m.span)
        if not np.isfinite(residual):
            raise ConvergenceError(f"Newton iteration {self.iteration + 1} produced a non-finite "
                                   "increment", [self.residual])
        dU, length = (dU, 1.0) if reused else self._admissible_step(K, rhs, U, relaxation)
        self.held = held
        if not reused:    # a prestrained or held tangent is not the state's own: never reused
            self.factorizations += 1
            keep = self.tangent_reuse and not prestrain and not n_dead
            self._tangent = {"solve": solve, "u": m.u.copy(), "dp": dp.copy(), "last_dp": None} if keep else None
        elif np.array_equal(dp, self._tangent["last_dp"]) and residual > 0.25 * self.residual:
            self._tangent = None   # it no longer contracts the increment well: a new one next
        if self._tangent is not None:
            self._tangent["last_dp"] = dp.copy()
        self.last_step_length = length
        m.u = m.u + length * dU
        self.iteration += 1
        self.residual = residual
        return residual

    def _new_tangent_step(self, dp, prestrain):
        """Increment from a newly assembled and factorized tangent: the system K, rhs, U, its
        solve function, the number of equations without stiffness (after the first
        iteration), held at U = 0, and how many of those carry an out-of-balance force (so are
        not in equilibrium)."""
        m = self.membrane
        K, rhs = m.system(dp, prestrain=prestrain)
        dead = _dead_equations(K)
        if len(dead) and self.iteration == 0:
            raise ValueError(f"singular system: no stiffness at {_equations_named(m, dead)} (a flat, "
                             "unstressed membrane needs the artificial prestrain, or a pretension)")
        if len(dead) == m.n_eq:
            raise ValueError("singular system: no stiffness anywhere (all the material is slack); "
                             "take more load or velocity steps, or relax the Newton increments more")
        loaded = 0
        if len(dead):
            # nodes surrounded by slack material have no stiffness: they stay where they are
            # for this iteration while the rest moves (the equilibrium is unchanged)
            scale = np.abs(m.load(dp)).max()
            loaded = int(np.count_nonzero(np.abs(rhs[dead]) > 1e-12 * scale))
            K, rhs = _hold(K, rhs, dead)
        U, solve = self.lu.solve(K, rhs)
        return K, rhs, U, solve, len(dead), loaded

    def _reusable_tangent(self, dp):
        """The solve function of the stored tangent if ``tangent_reuse`` allows it here
        (refactorized from its state after :meth:`set_state`), else None."""
        m, t = self.membrane, self._tangent
        if t is None or not np.abs(m.u - t["u"]).sum() / m.span < self.tangent_reuse:
            return None
        if np.linalg.norm(dp - t["dp"]) > self.tangent_reuse * np.linalg.norm(t["dp"]):
            return None
        if t["solve"] is None:   # the same factorization again: not counted a second time
            _, t["solve"] = self.lu.solve(*m.system(t["dp"], u=t["u"]))
        return t["solve"]

    # -- step control -------------------------------------------------------------------
    def _admissible_step(self, K: sp.csc_matrix, rhs: np.ndarray, U: np.ndarray, relaxation: float):
        """The step relaxation * U cut to :meth:`step_length`, or the damped one
        (:meth:`_damped_step`) where that leaves less than DAMPING_THRESHOLD of it: (dU,
        length). ConvergenceError if no step keeps the membrane whole."""
        dU = relaxation * self.membrane.expand(U)
        length = self.step_length(dU)
        if length < DAMPING_THRESHOLD:
            damped, length = self._damped_step(K, rhs, relaxation)
            if length:
                dU = relaxation * self.membrane.expand(damped)
        if not length:
            raise ConvergenceError(self._describe_stuck(dU), [self.residual])
        return dU, length

    def step_length(self, dU: np.ndarray) -> float:
        """The largest lambda in 1, 1/2, 1/4, ... 2^-20 with which u + lambda dU folds no
        element (:func:`memwing.mesh.fold_defect`) and turns no element normal by more than
        MAX_ROTATION: a trust region on the rotations, which the linearization of Eq. (6)
        describes only while they are small. 0 if there is none."""
        grid, positions = self.membrane.mesh.grid, self.membrane.positions
        n0 = panel_normals(grid(positions))
        n0 /= np.linalg.norm(n0, axis=-1, keepdims=True)
        cos_max = np.cos(MAX_ROTATION)
        step = 1.0
        while step >= MIN_STEP_LENGTH:
            trial = grid(positions + step * dU)
            n1 = panel_normals(trial)
            if fold_defect(trial, n1) is None:
                turn = np.einsum("...k,...k->...", n0, n1) / np.linalg.norm(n1, axis=-1)
                if turn.min() >= cos_max:
                    return step
            step *= 0.5
        return 0.0

    def _damped_step(self, K: sp.csc_matrix, rhs: np.ndarray, relaxation: float):
        """A Levenberg–Marquardt increment, (K + mu D) U = rhs, D = diag(|K_ii| + mean |K_ii|),
        with the smallest mu in 1e-6, 1e-5, ... 1e3 whose full step :meth:`step_length`
        admits: where K is nearly singular (material without stiffness across its tension, a
        follower load that softens it) the Newton direction is dominated by that
        near-mechanism, and the damped one turns from it toward the out-of-balance force.
        (U, 1.0), or (U, 0.0) if none is admitted."""
        diagonal = diagonal_entries(K)
        scale = np.abs(K.data[diagonal])
        scale += scale.mean()       # equations with almost no stiffness are damped too
        for mu in 10.0 ** np.arange(-6, 4):
            damped = K.copy()
            damped.data[diagonal] += mu * scale
            U, _ = self.lu.solve(damped, rhs)
            if self.step_length(relaxation * self.membrane.expand(U)) == 1.0:
                return U, 1.0
        return U, 0.0

    def _describe_stuck(self, dU) -> str:
        m = self.membrane
        trial = m.mesh.grid(m.positions + MIN_STEP_LENGTH * dU)
        found = folded_panel(trial)
        why = f"element normals turn by more than {MAX_ROTATION:g} rad" if found is None else \
            found[0] + _sliver_note(m, *found[1])
        return (f"Newton iteration {self.iteration + 1}: no step along the increment, down to "
                f"{MIN_STEP_LENGTH:.2g} of it and damped, keeps the membrane whole ({why})")

    # -- load stepping --------------------------------------------------------------------
    def load_stepping(self, dp, n_steps: int = 10, prestrain: float = 0.0, relaxation: float = 1.0,
                      converge_every_step: bool = False) -> LoadStepResult:
        """Apply pressure dp in n_steps equal increments (Eq. 6, load stepping).

        Each step takes one Newton iteration (explicit) unless ``converge_every_step``; the
        last step iterates until R_U < ``tol``. The very first iteration uses the artificial
        prestrain (:meth:`first_prestrain`; none with a pretension). Raises ConvergenceError
        (with the history) on divergence or when the last step does not converge in
        ``max_iterations``.
        """
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        dp = self.membrane.check_pressure(dp)
        history = LoadStepResult()
        for step in range(1, n_steps + 1):
            load = dp * (step / n_steps)
            converge = step == n_steps or converge_every_step
            for it in range(1, (self.max_iterations if converge else 1) + 1):
                try:
                    r = self.iterate(load, self.first_prestrain(load, prestrain), relaxation)
                except ConvergenceError as exc:
                    raise ConvergenceError(f"load step {step}: {exc}", history.residual) from exc
                history.record(step, it, r)
                if it > 1 and r > self.divergence_factor * min(history.residual[-it:]):
                    raise ConvergenceError(f"Newton iteration diverged at load step {step} "
                                           f"(R_U = {r:.3g}); take more load steps or under-relax",
                                           history.residual)
                if converge and r < self.tol:
                    if self.held:
                        raise ConvergenceError(
                            f"load step {step}: no equilibrium, {self.held} equations are held "
                            "(nodes surrounded by slack material carry load but have no stiffness)",
                            history.residual)
                    break
            else:
                if converge:
                    raise ConvergenceError(f"load step {step} did not reach R_U < {self.tol:g} in "
                                           f"{self.max_iterations} iterations (last {r:.3g})", history.residual)
        return history

    # -- state ----------------------------------------------------------------------------
    def get_state(self) -> dict:
        """Everything the iteration's future depends on: the membrane's displacements (its
        stresses follow from them), the counters, and a stored tangent by the state it was
        factorized at."""
        t = self._tangent
        tangent = None if t is None else {k: (v.copy() if isinstance(v, np.ndarray) else v)
                                          for k, v in t.items() if k != "solve"}
        return {"u": self.membrane.u.copy(), "iteration": self.iteration, "residual": self.residual,
                "factorizations": self.factorizations, "held": self.held,
                "step_length": self.last_step_length, "tangent": tangent}

    def set_state(self, state: dict) -> None:
        missing = {"u", "iteration", "residual"} - set(state)
        if missing:
            raise ValueError(f"membrane state lacks {sorted(missing)}")
        m = self.membrane
        u = np.asarray(state["u"], dtype=float)
        if u.shape != m.u.shape:
            raise ValueError(f"state has displacements of shape {u.shape}, expected {m.u.shape}")
        m.u = u.copy()
        self.iteration = int(state["iteration"])
        self.residual = float(state["residual"])
        self.factorizations = int(state.get("factorizations", 0))
        self.held = int(state.get("held", 0))
        self.last_step_length = float(state.get("step_length", 1.0))
        t = state.get("tangent")
        if t is not None:
            t = {"u": np.array(t["u"], dtype=float), "dp": np.array(t["dp"], dtype=float),
                 "last_dp": None if t["last_dp"] is None else np.array(t["last_dp"], dtype=float)}
            if t["u"].shape != m.u.shape or any(
                    a is not None and a.shape != (m.mesh.n_panels,) for a in (t["dp"], t["last_dp"])):
                raise ValueError("state has a stored tangent of the wrong shape for this membrane")
            t["solve"] = None
        self._tangent = t
