"""The fmpy master: staggered explicit/implicit velocity stepping (paper Sec. II.E, III.B).

The coupling loop has the shape of a preCICE loop, with the two FMUs as participants
behind an :class:`Exchange`: store a checkpoint, solve the aerodynamics on the current
shape, send its pressures, solve the structure, advance; restore the checkpoint when
the step failed.

* **Explicit phase**: velocity steps up to V_final, each one lattice solve and one Newton
  iteration of the structure with its pressures, under-relaxed by
  ``explicit_newton_relaxation`` (Eq. 2c; the structure's own ``relaxation`` returns for the
  implicit phase). The steps are equal in V^2, i.e. in the dynamic pressure, the load:
  what the implicit phase inherits is the lag of the last steps, and steps of V_final^2 /
  ``n_steps`` end at V_final with dV = V_final / (2 n_steps), the step of twice as many
  equal velocity steps (on the sail and the rectangular wing from 8x8 to 24x24, compliant
  and at small angles, 100 such steps left every implicit phase the iterations 200 equal
  velocity steps did, with the same answer to 1e-10), while the early steps, where the load
  is small, are larger. The step
  size is controlled like an ODE integrator's: it starts at V_final^2 / ``n_steps``, is
  halved after a failed step (an FMU discarded it: a singular tangent, no step that keeps
  the membrane whole), and doubled again, up to its start value, after ``steps_to_grow``
  good steps in a row.
* **Implicit phase** at V_final: the structure is brought into equilibrium with each set of
  pressures it is sent (up to ``structure_iterations`` Newton iterations, until the error
  of its state is estimated below ``structure_tol``: the last R_U, or R_U theta/(1 - theta)
  once Newton contracts by theta < 1/2, Deuflhard's estimate), so the exchange is a map
  dp -> dp_aero whose fixed point the accelerator (constant, Aitken, IQN-ILS) finds.
  Iteration 0 brings the shape the explicit phase leaves into equilibrium with its last
  pressures. The interface data are the pressures weighted by the square roots of the
  panel areas, so that norms and least squares measure pressure fields as int dp^2 dA.
  Converged: R_U (Eq. 8) < ``tol``, the interface residual
  |dp_aero - dp_sent|_A / |dp_aero|_A < ``interface_tol``, and no equation held (``n_held``:
  nodes surrounded by slack material get a zero increment, which R_U does not cover).
  A failed iteration (an FMU discarded it, the structure found no equilibrium, R_U grew
  ``divergence_factor``-fold over its best, or, with the structure in equilibrium per
  solve, the interface residual ``growth_limit``-fold over its best) restores the state
  with the best interface residual and restarts the accelerator with half its first factor;
  after an overshoot (the interface residual grew) IQN-ILS also gets a trust radius: its
  updates at most half as large as the one that overshot (and at most half the last
  radius), doubled after every iteration that lowered the interface residual, as a
  trust-region method shrinks and grows its radius (a restart that only halved the first
  factor met the same overshoot two iterations later). A structure that finds no
  equilibrium with the pressures sent is not an overshoot: the shape is too far from the
  load path, and the ramp taken again is the remedy.
  When that fails ``max_restarts`` times, or after a restart ``stall_iterations`` go by
  without a better interface residual, or iteration 0 fails, the explicit phase left the
  shape too far behind its load: both FMUs go back to their state at the start and ramp
  again with twice the steps, up to ``max_ramps`` times.

Rollback needs fmi2GetFMUstate/fmi2SetFMUstate in both FMUs; with an FMU that lacks them
the run keeps the fixed schedule and says so in ``CouplingResult.notes``. Every step,
iteration and rollback is a row of the history. Pseudo-time advances by 1 per exchange
(FMI needs a positive step size) and is restored with a checkpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from memwing.mesh import panel_normals, physical_defect

from . import acceleration


MIN_STEP_FRACTION = 2.0**-10    # the smallest step, as a fraction of the first (V_final^2 / n_steps in V^2)


class CouplingError(RuntimeError):
    """The coupled iteration failed beyond recovery; ``history`` holds what was done."""

    def __init__(self, message: str, history=()):
        super().__init__(message)
        self.history = list(history)


class StepFailed(CouplingError):
    """One exchange failed (an FMU discarded its step, or a check failed): roll back."""


class Overshoot(StepFailed):
    """An implicit iteration's interface residual grew far over its best: the accelerator's
    update was too large."""


class ImplicitFailed(CouplingError):
    """The implicit phase found no way from the shape the explicit phase left: ramp again."""


@dataclass
class Settings:
    """Options of the master algorithm: one set for every case and mesh."""

    n_steps: int = 100                 # explicit velocity steps at the largest step size, equal in V^2 (the load)
    max_steps: int | None = None       # budget of explicit steps, rejected ones included (default 10 n_steps)
    tol: float = 1e-10                 # on R_U (Eq. 8)
    interface_tol: float = 1e-8        # on the relative interface residual of dp
    max_iterations: int = 300          # implicit iterations, restarts included
    acceleration: str = "iqn-ils"      # constant, aitken, iqn-ils
    omega: float | None = None         # constant factor / first Aitken or IQN-ILS factor
    growth_limit: float = 10.0         # an implicit iteration whose interface residual grows this much over its best failed
    divergence_factor: float = 1e4     # an implicit R_U this many times its best failed
    steps_to_grow: int = 4             # good explicit steps in a row before the step size doubles
    max_restarts: int = 5              # implicit rollbacks before the ramp is taken again
    stall_iterations: int = 50         # after a restart: iterations without a better interface residual before the ramp is taken again
    max_ramps: int = 3                 # ramps again from the start, each with twice the steps
    structure_iterations: int = 50     # structure do_steps per lattice solve, implicit phase
    structure_tol: float | None = None  # their estimated error bound (default tol / 10)
    explicit_refactor_interval: int = 20  # aero FMU's refactor_interval in the explicit phase, if it has one
    explicit_newton_relaxation: float | None = 0.3  # structure's relaxation (Eq. 2c) in the explicit phase, then back
    ramp: bool = True                  # take the explicit phase; False: the structure starts near equilibrium at V_final

    def check(self):
        for name in ("n_steps", "max_iterations", "steps_to_grow", "structure_iterations",
                     "explicit_refactor_interval", "stall_iterations"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.max_steps is not None and (int(self.max_steps) != self.max_steps or self.max_steps < self.n_steps):
            raise ValueError(f"max_steps must be an integer >= n_steps, got {self.max_steps!r}")
        for name in ("max_restarts", "max_ramps"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        for name in ("tol", "interface_tol"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value < 1):
                raise ValueError(f"{name} must lie in (0, 1), got {value!r}")
        if self.structure_tol is not None and not (math.isfinite(self.structure_tol) and self.structure_tol > 0):
            raise ValueError(f"structure_tol must be positive and finite, got {self.structure_tol!r}")
        for name in ("growth_limit", "divergence_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 1):
                raise ValueError(f"{name} must be finite and > 1, got {value!r}")
        w = self.explicit_newton_relaxation
        if w is not None and not (math.isfinite(w) and 0.0 < w <= 1.0):
            raise ValueError(f"explicit_newton_relaxation must lie in (0, 1], got {w!r}")
        acceleration.make(self.acceleration, self.omega)


@dataclass
class Timings:
    aerodynamics: float = 0.0
    structure: float = 0.0
    exchange: float = 0.0


@dataclass
class CouplingResult:
    """The converged (or last) state of a coupled run and its convergence path."""

    converged: bool
    positions: np.ndarray
    dp: np.ndarray
    coefficients: dict
    history: list = field(default_factory=list)
    n_explicit_steps: int = 0
    n_implicit_iterations: int = 0
    rollbacks: int = 0
    timings: Timings = field(default_factory=Timings)
    notes: list = field(default_factory=list)


@dataclass(frozen=True)
class StructureStep:
    """What the structure reports after one or more Newton iterations with one dp."""

    residual: float        # R_U of the first iteration (Eq. 8)
    n_taut: int
    n_wrinkled: int
    n_slack: int
    n_held: int            # most loaded equations any of the iterations held
    iterations: int = 1
    stuck: bool = False    # converged while still holding loaded equations: no equilibrium

    def counts(self) -> dict:
        return dict(n_taut=self.n_taut, n_wrinkled=self.n_wrinkled, n_slack=self.n_slack,
                    n_held=self.n_held)


def check_grids(structure, aero) -> tuple[int, int]:
    """The FMUs' (nc, ns); ValueError naming both if they differ."""
    grids = [(f.model_name, (f.get_integer("nc"), f.get_integer("ns"))) for f in (structure, aero)]
    (_, g1), (_, g2) = grids
    if g1 != g2:
        raise ValueError("mesh mismatch between FMUs: " + ", ".join(
            f"{name} is {nc}x{ns}" for name, (nc, ns) in grids))
    nc, ns = g1
    if structure.refs("x").size != (nc + 1) * (ns + 1) or aero.refs("dp").size != nc * ns:
        raise ValueError(f"FMU variables do not match a {nc}x{ns} grid")
    return g1


def newton_error(last: float, previous: float) -> float:
    """Estimated distance to the solution after a Newton increment of norm ``last`` that
    followed one of norm ``previous``: last theta / (1 - theta), theta = last / previous,
    when the iteration contracts (theta < 1/2, Deuflhard's a-posteriori estimate); else
    ``last`` itself."""
    theta = last / previous if previous > 0 else 1.0
    return last * theta / (1.0 - theta) if theta < 0.5 else last


class Exchange:
    """The two participants and the data between them: node positions x (structure ->
    aero), pressures dp (aero -> structure), pseudo-time t; keeps the timings and takes
    and restores checkpoints of both FMUs with the master's own data."""

    def __init__(self, structure, aero):
        self.structure, self.aero = structure, aero
        self.timings = Timings()
        self.t = 0.0
        self.x = structure.positions()
        self.dp = np.zeros(aero.refs("dp").size)
        self.outputs = [name for name in ("CL", "CDi", "CM_le") if name in aero.variables]
        self.holds = "n_held" in structure.variables      # our MembraneStructure; optional
        self.krylov = "krylov_iterations" in aero.variables  # our VortexLattice; optional
        self.krylov_iterations = 0                            # GMRES iterations of the last aero solve
        self.can_roll_back = all(getattr(f, "can_checkpoint", False) for f in (structure, aero))

    def _clock(self, name, start):
        setattr(self.timings, name, getattr(self.timings, name) + time.perf_counter() - start)

    def solve_aero(self, V: float):
        """One lattice solve at the current shape and speed V: dp_aero and coefficients."""
        t0 = time.perf_counter()
        self.aero.set("V_inf", V)
        for c, axis in enumerate("xyz"):
            self.aero.set(axis, self.x[:, c])
        t1 = time.perf_counter()
        self._clock("exchange", t0)
        _step(self.aero, self.t)
        self._clock("aerodynamics", t1)
        t2 = time.perf_counter()
        out = self.aero.get("dp"), {name: self.aero.get(name) for name in self.outputs}
        self.krylov_iterations = self.aero.get_integer("krylov_iterations") if self.krylov else 0
        self._clock("exchange", t2)
        return out

    def solve_structure(self, dp, iterations: int = 1, tol: float = 0.0) -> StructureStep:
        """Newton iterations of the structure with dp, up to ``iterations``, until the
        error estimate of :func:`newton_error` is below ``tol``; then reads the positions."""
        t0 = time.perf_counter()
        self.structure.set("dp", dp)
        self.dp = np.array(dp, dtype=float)
        self._clock("exchange", t0)
        first, held, previous, error, done = None, 0, None, math.inf, 0
        while done < iterations and error >= tol:
            t1 = time.perf_counter()
            _step(self.structure, self.t)
            self.t += 1.0
            self._clock("structure", t1)
            t2 = time.perf_counter()
            last = self.structure.get("residual")
            n_held = self.structure.get_integer("n_held") if self.holds else 0
            self._clock("exchange", t2)
            if not math.isfinite(last):
                raise StepFailed(f"{self.structure.model_name} reported R_U = {last}")
            first = last if first is None else first
            held = max(held, n_held)
            error = last if previous is None else newton_error(last, previous)
            previous, done = last, done + 1
        t3 = time.perf_counter()
        self.x = self.structure.positions()
        counts = [self.structure.get_integer(n) for n in ("n_taut", "n_wrinkled", "n_slack")]
        self._clock("exchange", t3)
        return StructureStep(first, *counts, held, done, stuck=bool(error < tol and n_held))

    def checkpoint(self):
        """Both FMUs' states with x, dp and t; None where the FMUs cannot roll back."""
        if not self.can_roll_back:
            return None
        return (self.structure.get_state(), self.aero.get_state(), self.x.copy(), self.dp.copy(), self.t)

    def restore(self, checkpoint) -> None:
        s, a, x, dp, t = checkpoint
        self.structure.set_state(s)
        self.aero.set_state(a)
        self.x, self.dp, self.t = x.copy(), dp.copy(), t

    def free(self, checkpoint) -> None:
        if checkpoint is not None:
            self.structure.free_state(checkpoint[0])
            self.aero.free_state(checkpoint[1])


class Recorder:
    """The history rows, each passed on to ``progress`` (a callable) as it is made; each row
    starts with the lattice ``mesh`` ("NCxNS") it was made on."""

    def __init__(self, progress=None, mesh: str = ""):
        self.rows: list[dict] = []
        self.progress = progress
        self.mesh = mesh

    def record(self, **row) -> dict:
        bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
        if bad and row.get("event") is None:
            raise StepFailed(f"non-finite {', '.join(bad)} at {row['phase']} step {row['step']} "
                             f"iteration {row['iteration']}")
        row = {"mesh": self.mesh, **row}
        self.rows.append(row)
        if self.progress is not None:
            self.progress(row)
        return row


def _row(phase, step, iteration, V, dV, structure: StructureStep | None, interface, factor,
         coefficients, event=None, rollbacks=0, krylov_iterations=0):
    counts = structure.counts() if structure is not None else dict(n_taut=0, n_wrinkled=0, n_slack=0, n_held=0)
    return dict(phase=phase, step=step, iteration=iteration, V_inf=V, dV=dV,
                R_U=structure.residual if structure is not None else math.nan,
                interface_residual=interface, factor=factor,
                structure_steps=structure.iterations if structure is not None else 0,
                **counts, rollbacks=rollbacks, krylov_iterations=krylov_iterations, event=event,
                **coefficients)


class VelocityStepping:
    """The coupling loop over an :class:`Exchange`, writing rows to a :class:`Recorder`."""

    def __init__(self, exchange: Exchange, V_final: float, settings: Settings, recorder: Recorder,
                 weights: np.ndarray):
        self.ex, self.V_final, self.settings, self.recorder = exchange, V_final, settings, recorder
        self.weights = weights
        self.rollbacks = 0
        self.coefficients: dict = {}
        self.notes: list[str] = []
        if not exchange.can_roll_back:
            self.notes.append("an FMU cannot get and set its state: no rollback, the explicit phase "
                              f"keeps the fixed schedule of {settings.n_steps} steps and the implicit "
                              "phase its accelerator's first factor")

    def _failed(self, reason: str, what: str):
        """After a failed step: raise if there is no way back, else count the rollback."""
        if not self.ex.can_roll_back:
            raise CouplingError(f"{what}: {reason} (no rollback: an FMU cannot set its state)")
        self.rollbacks += 1

    def explicit(self, n_steps: int) -> int:
        """Velocity steps up to V_final, equal in V^2 (module docstring) and at most
        V_final^2 / n_steps each; returns the number of accepted steps."""
        s = self.settings
        V2_final = self.V_final**2
        d_max = V2_final / n_steps            # the largest step in V^2
        budget = s.max_steps or 10 * n_steps
        ex, V, V2, d, step, good, tried = self.ex, 0.0, 0.0, d_max, 0, 0, 0
        while V2 < V2_final:
            if tried >= budget:
                raise CouplingError(f"explicit phase: {budget} velocity steps tried, V = {V:.4g} of "
                                    f"{self.V_final:.4g} m/s reached")
            tried += 1
            V2_next = V2 + d
            if V2_next >= V2_final * (1 - 1e-12):   # the last step ends at V_final, not ulps off it
                V2_next, V_next = V2_final, self.V_final
            else:
                V_next = math.sqrt(V2_next)
            checkpoint = ex.checkpoint()
            try:
                dp, coefficients = ex.solve_aero(V_next)
                result = ex.solve_structure(dp)
                self.coefficients = coefficients
                self.recorder.record(**_row("explicit", step + 1, 1, V_next, V_next - V, result, None,
                                            None, coefficients, rollbacks=self.rollbacks,
                                            krylov_iterations=ex.krylov_iterations))
            except StepFailed as exc:
                self._failed(str(exc), f"explicit step to V = {V_next:.4g} m/s")
                ex.restore(checkpoint)
                self.recorder.record(**_row("explicit", step + 1, 1, V_next, V_next - V, None, None, None,
                                            self.coefficients, event=f"rollback: {exc}",
                                            rollbacks=self.rollbacks))
                d, good = 0.5 * d, 0
                if d < MIN_STEP_FRACTION * d_max:
                    raise CouplingError(f"explicit phase: the step from V = {V:.4g} m/s fails even at "
                                        f"{d / d_max:.2g} of the first step size (in V^2): {exc}") from exc
                continue
            finally:
                ex.free(checkpoint)
            V, V2, step, good = V_next, V2_next, step + 1, good + 1
            if good >= s.steps_to_grow and d < d_max:
                d, good = min(2.0 * d, d_max), 0
        return step

    def implicit(self, step: int):
        """Iterations at V_final until converged: (converged, iterations, dp_aero)."""
        s, ex, w = self.settings, self.ex, self.weights
        tol = s.tol / 10 if s.structure_tol is None else s.structure_tol
        omega, last_step, previous_interface = s.omega, math.inf, math.inf
        accelerate = acceleration.make(s.acceleration, omega)
        equilibrated = s.structure_iterations > 1   # then dp -> dp_aero is a map: its residual must not grow
        best_residual = math.inf
        if equilibrated:
            # Iteration 0: the explicit phase leaves the shape lagging behind its pressures;
            # bring it into equilibrium with them first, so that every residual the
            # accelerator sees belongs to the map dp -> dp_aero it solves.
            try:
                result = ex.solve_structure(ex.dp, s.structure_iterations, tol)
                self.recorder.record(**_row("implicit", step, 0, self.V_final, 0.0, result, None, None,
                                            self.coefficients, rollbacks=self.rollbacks))
                if result.stuck:
                    raise StepFailed(_no_equilibrium(result))
            except StepFailed as exc:
                raise ImplicitFailed(f"implicit iteration 0 (the structure brought into equilibrium with "
                                     f"the last explicit pressures): {exc}") from exc
        best, best_interface, best_iteration, restarts, dp_aero = None, math.inf, 0, 0, ex.dp
        try:
            for it in range(1, s.max_iterations + 1):
                try:
                    dp_aero, coefficients = ex.solve_aero(self.V_final)
                    y_sent, y_aero = w * ex.dp, w * dp_aero
                    interface = float(np.linalg.norm(y_aero - y_sent) / max(np.linalg.norm(y_aero), 1e-300))
                    if equilibrated and interface > s.growth_limit * best_interface:
                        raise Overshoot(f"the interface residual grew to {interface:.3g}, "
                                         f"{interface / best_interface:.3g} times its best")
                    if interface < best_interface:      # the state this solve saw is the best yet
                        ex.free(best)
                        best, best_interface, best_iteration = ex.checkpoint(), interface, it
                    elif restarts and it - best_iteration > s.stall_iterations:
                        raise ImplicitFailed(f"implicit iteration {it}: no better interface residual than "
                                             f"{best_interface:.3g} in {s.stall_iterations} iterations "
                                             f"after {restarts} restart(s)")
                    if interface < previous_interface and accelerate.max_step is not None:
                        accelerate.max_step *= 2.0     # the last step did well: the trust radius grows
                    previous_interface = interface
                    self.coefficients = coefficients
                    y_next = accelerate(y_sent, y_aero)
                    last_step = float(np.linalg.norm(y_next - y_sent))
                    result = ex.solve_structure(y_next / w, s.structure_iterations, tol)
                    self.recorder.record(**_row("implicit", step, it, self.V_final, 0.0, result, interface,
                                                accelerate.factor, coefficients, rollbacks=self.rollbacks,
                                                krylov_iterations=ex.krylov_iterations))
                    if result.stuck:
                        raise StepFailed(_no_equilibrium(result))
                    if not equilibrated and result.residual > s.divergence_factor * max(best_residual, s.tol):
                        raise StepFailed(f"R_U grew to {result.residual:.3g}, over {s.divergence_factor:g} "
                                         f"times its best {best_residual:.3g}")
                    best_residual = min(best_residual, result.residual)
                except StepFailed as exc:
                    self._failed(str(exc), f"implicit iteration {it}")
                    restarts += 1
                    if restarts > s.max_restarts or best is None:
                        raise ImplicitFailed(f"implicit iteration {it}: {exc}; {restarts - 1} restarts "
                                             "from the best state did not get past it") from exc
                    ex.restore(best)
                    previous_interface = best_interface
                    omega = 0.5 * (omega or accelerate.omega)
                    radius = accelerate.max_step   # an overshoot: a (smaller) trust radius; else as it was
                    if isinstance(exc, Overshoot):       # (last_step is finite: an overshoot follows a step)
                        radius = 0.5 * min(last_step, radius or math.inf)
                    accelerate = acceleration.make(s.acceleration, omega, radius)
                    self.recorder.record(**_row("implicit", step, it, self.V_final, 0.0, None, None, omega,
                                                self.coefficients, event=f"rollback: {exc}",
                                                rollbacks=self.rollbacks))
                    continue
                if result.residual < s.tol and interface < s.interface_tol and not result.n_held:
                    return True, it, dp_aero
            return False, s.max_iterations, dp_aero
        finally:
            ex.free(best)


def _slack_note(rows) -> str:
    """A failed run's last good state, if a tenth or more of its Gauss points were slack:
    material that carries no load (far from the supports, or between free edges)."""
    done = [r for r in rows if not r["event"] and r["n_taut"] + r["n_wrinkled"] + r["n_slack"]]
    if not done:
        return ""
    last = done[-1]
    total = last["n_taut"] + last["n_wrinkled"] + last["n_slack"]
    if last["n_slack"] < 0.1 * total:
        return ""
    return (f" (at the last good state {last['n_slack']} of {total} Gauss points were slack: material "
            "that carries no load there, e.g. far from the supports or between free edges)")


def _no_equilibrium(result: StructureStep) -> str:
    return (f"the structure has no equilibrium with these pressures: its Newton iteration "
            f"converged while holding {result.n_held} loaded equations (nodes surrounded by slack "
            "material carry pressure but have no stiffness)")


def run(structure, aero, V_final: float, settings: Settings | None = None, progress=None,
        undeformed=None) -> CouplingResult:
    """Velocity stepping of an initialized structure FMU and aero FMU to V_final.

    ``progress(row)`` is called after every exchange with the history row (a dict).
    ``undeformed``: the lattice's initial node positions (default: the structure's positions
    now), against which the answer is checked; with ``settings.ramp`` False the structure
    starts from a shape near its equilibrium at V_final and only the implicit phase runs.
    Raises CouplingError with the history when the run fails beyond recovery.
    """
    settings = settings or Settings()
    settings.check()
    if not math.isfinite(V_final) or V_final <= 0:
        raise ValueError(f"V_final must be positive and finite, got {V_final!r}")
    nc, ns = check_grids(structure, aero)
    exchange, recorder = Exchange(structure, aero), Recorder(progress, f"{nc}x{ns}")
    initial = (exchange.x if undeformed is None else np.asarray(undeformed, dtype=float)).reshape(ns + 1, nc + 1, 3).copy()
    # The interface data are weighted by the square roots of the initial panel areas: the
    # accelerator's least squares and the interface residual then measure pressure fields
    # in the L2 norm of the surface (int dp^2 dA), i.e. by the forces they make, instead of
    # letting the degenerate panels at a vanishing chord (the sail's head) dominate by dp alone.
    weights = np.sqrt(0.5 * np.linalg.norm(panel_normals(initial), axis=-1)).ravel()
    loop = VelocityStepping(exchange, V_final, settings, recorder, weights)
    reuses = "refactor_interval" in aero.variables   # our VortexLattice; optional in the contract
    w = settings.explicit_newton_relaxation if "relaxation" in structure.variables else None
    implicit_w = structure.get("relaxation") if w is not None else None
    n_steps, start = settings.n_steps, None

    def phase(explicit: bool) -> None:
        """The FMUs' parameters of the explicit or the implicit phase (which solves exactly)."""
        if reuses:
            aero.set_integer("refactor_interval", settings.explicit_refactor_interval if explicit else 1)
        if w is not None:
            structure.set("relaxation", w if explicit else implicit_w)

    try:
        phase(explicit=settings.ramp)
        if settings.ramp:
            start = exchange.checkpoint()   # holds the explicit-phase parameters too
        for ramp in range(settings.max_ramps + 1):
            try:
                if settings.ramp:
                    steps = loop.explicit(n_steps)
                    phase(explicit=False)
                else:      # started near equilibrium: the pressures on that shape, at full speed
                    steps, (exchange.dp, loop.coefficients) = 0, exchange.solve_aero(V_final)
                converged, iterations, dp = loop.implicit(steps)
                break
            except ImplicitFailed as exc:
                if start is None or ramp == settings.max_ramps or not settings.ramp:
                    raise
                # the explicit phase left the shape too far behind its load: ramp again from
                # the start with steps half as large
                exchange.restore(start)
                n_steps *= 2
                recorder.record(**_row("explicit", 0, 0, 0.0, V_final / math.sqrt(n_steps), None, None, None,
                                       loop.coefficients, event=f"ramp again with {n_steps} steps: {exc}",
                                       rollbacks=loop.rollbacks))
        defect = physical_defect(initial, exchange.x.reshape(ns + 1, nc + 1, 3), exchange.dp)
        if converged and defect:
            raise CouplingError(f"no physical equilibrium found: the coupled iteration converged, but {defect}")
    except CouplingError as exc:
        raise CouplingError(str(exc) + _slack_note(recorder.rows), recorder.rows) from exc
    finally:
        exchange.free(start)
    return CouplingResult(converged, exchange.x, dp, loop.coefficients, recorder.rows, steps, iterations,
                          loop.rollbacks, exchange.timings, loop.notes)


def _step(fmu, t):
    seen = len(fmu.messages)
    try:
        fmu.step(t, 1.0)
    except Exception as exc:  # fmpy raises on fmi2Error / fmi2Discard
        reasons = "; ".join(text for _, text in fmu.messages[seen:][-3:]) or str(exc)
        raise StepFailed(f"{fmu.model_name} failed at pseudo-time {t:g}: {reasons}") from exc
