"""The policy of velocity stepping (paper Sec. II.E, III.B), as preCICE keeps it in its
coupling scheme: what each exchange does, when to checkpoint, when a step failed, what a
failure rolls back to, and when a phase ends. The loop that carries it out is
:func:`memwing.velocity_stepping.iterate`; docs/usage.md ("How a run works") describes it.

A phase gives the loop a :class:`Move` at a time: the speed of the aero solve (if any),
the structure's Newton iterations, and whether to checkpoint first. It reads the
pressures the aero model answers (:meth:`Iterations.read`: the interface residual, the
accelerator's update), judges the structure's report (``advance``) and answers a failed
exchange with a :class:`Rollback`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import acceleration
from .exchange import CouplingError, StepFailed

MIN_STEP_FRACTION = 2.0**-10    # the smallest explicit step, as a fraction of the first (in V^2)


class Overshoot(StepFailed):
    """An implicit iteration's interface residual grew far over its best: the accelerator's
    update was too large."""


class ImplicitFailed(CouplingError):
    """The implicit phase found no way from the shape the explicit phase left: ramp again."""


class Move(NamedTuple):
    """One exchange: an aero solve at speed ``V`` (unless ``aero`` is False), then up to
    ``iterations`` structure Newton iterations until their error estimate is below ``tol``;
    ``checkpoint``: take a rollback point first."""

    V: float
    aero: bool
    iterations: int
    tol: float
    checkpoint: bool


class Rollback(NamedTuple):
    """What a failed exchange rolls back to ("step": the move's checkpoint, "best": the best
    implicit state), the history row that says so, and an error to raise after it."""

    point: str
    row: dict
    error: CouplingError | None = None


def row(phase, step, iteration, V, dV, structure, interface, factor, coefficients, event=None,
        rollbacks=0, krylov_iterations=0) -> dict:
    """A history row (docs/usage.md, history.csv)."""
    counts = structure.counts() if structure is not None else dict(n_taut=0, n_wrinkled=0, n_slack=0, n_held=0)
    return dict(phase=phase, step=step, iteration=iteration, V_inf=V, dV=dV,
                R_U=structure.residual if structure is not None else math.nan,
                interface_residual=interface, factor=factor,
                structure_steps=structure.iterations if structure is not None else 0,
                **counts, rollbacks=rollbacks, krylov_iterations=krylov_iterations, event=event,
                **coefficients)


class Phase:
    """What the phases share: the rollback count, the last coefficients, the failure test."""

    def __init__(self, settings, V_final: float, can_roll_back: bool, state):
        self.settings, self.V_final, self.can_roll_back = settings, V_final, can_roll_back
        self.state = state          # the run's counters: rollbacks and the last coefficients

    def _rollback_allowed(self, reason: str, what: str) -> None:
        if not self.can_roll_back:
            raise CouplingError(f"{what}: {reason} (no rollback: an FMU cannot set its state)")
        self.state.rollbacks += 1


class RunState:
    """Counters that outlive a phase: rollbacks, and the coefficients of the last exchange."""

    def __init__(self):
        self.rollbacks = 0
        self.coefficients: dict = {}


class Ramp(Phase):
    """The explicit phase: velocity steps up to V_final, each one aero solve and one Newton
    iteration with its pressures. The steps are equal in V^2 (the load) and at most
    V_final^2 / n_steps; a failed step is rolled back and halved, and after
    ``steps_to_grow`` good ones in a row the step doubles again, up to its first size, as
    an ODE integrator controls its step; ``max_steps`` (default 10 n_steps) bounds the tries."""

    def __init__(self, settings, V_final, can_roll_back, state, n_steps: int):
        super().__init__(settings, V_final, can_roll_back, state)
        self.V2_final = V_final**2
        self.d_max = self.V2_final / n_steps            # the largest step in V^2
        self.budget = settings.max_steps or 10 * n_steps
        self.V, self.V2, self.d, self.steps, self.good, self.tried = 0.0, 0.0, self.d_max, 0, 0, 0

    def ongoing(self) -> bool:
        return self.V2 < self.V2_final

    def move(self) -> Move:
        if self.tried >= self.budget:
            raise CouplingError(f"explicit phase: {self.budget} velocity steps tried, V = {self.V:.4g} of "
                                f"{self.V_final:.4g} m/s reached")
        self.tried += 1
        self.V2_next = self.V2 + self.d
        if self.V2_next >= self.V2_final * (1 - 1e-12):   # the last step ends at V_final, not ulps off it
            self.V2_next, self.V_next = self.V2_final, self.V_final
        else:
            self.V_next = math.sqrt(self.V2_next)
        return Move(self.V_next, True, 1, 0.0, True)

    def read(self, dp_sent, dp_aero, coefficients):
        """The aero model's pressures, as they are; no best state to keep."""
        self.coefficients = coefficients
        return dp_aero, False

    def row(self, structure, krylov_iterations) -> dict:
        self.state.coefficients = self.coefficients
        return row("explicit", self.steps + 1, 1, self.V_next, self.V_next - self.V, structure, None, None,
                   self.coefficients, rollbacks=self.state.rollbacks, krylov_iterations=krylov_iterations)

    def advance(self, structure) -> None:
        self.V, self.V2, self.steps, self.good = self.V_next, self.V2_next, self.steps + 1, self.good + 1
        if self.good >= self.settings.steps_to_grow and self.d < self.d_max:
            self.d, self.good = min(2.0 * self.d, self.d_max), 0

    def failed(self, exc: StepFailed) -> Rollback:
        """Back to the step's checkpoint with half the step (in V^2)."""
        self._rollback_allowed(str(exc), f"explicit step to V = {self.V_next:.4g} m/s")
        event = row("explicit", self.steps + 1, 1, self.V_next, self.V_next - self.V, None, None, None,
                    self.state.coefficients, event=f"rollback: {exc}", rollbacks=self.state.rollbacks)
        self.d, self.good = 0.5 * self.d, 0
        error = None
        if self.d < MIN_STEP_FRACTION * self.d_max:
            error = CouplingError(f"explicit phase: the step from V = {self.V:.4g} m/s fails even at "
                                  f"{self.d / self.d_max:.2g} of the first step size (in V^2): {exc}")
        return Rollback("step", event, error)


class Iterations(Phase):
    """The implicit phase at V_final. With ``structure_iterations`` > 1 the structure is
    brought into equilibrium with each set of pressures it is sent (until its estimated
    error is below ``structure_tol``), so the exchange is a map dp -> dp_aero whose fixed
    point the accelerator finds; iteration 0 brings the shape the explicit phase left into
    equilibrium with its last pressures. The interface data are the pressures weighted by
    ``weights`` (square roots of the panel areas: norms and least squares then measure
    pressure fields as int dp^2 dA).

    Converged: R_U (Eq. 8) < ``tol``, the interface residual < ``interface_tol`` and no
    equation held. A failed iteration (an FMU discarded it, the structure found no
    equilibrium, R_U grew ``divergence_factor``-fold over its best, or, in equilibrium per
    solve, the interface residual ``growth_limit``-fold over its best) restores the state
    with the best interface residual and restarts the accelerator
    (:meth:`memwing.acceleration.Constant.restarted`). After ``max_restarts``, or
    ``stall_iterations`` after a restart without a better interface residual, or a failed
    iteration 0, it raises :class:`ImplicitFailed`: the ramp is taken again."""

    def __init__(self, settings, V_final, can_roll_back, state, weights: np.ndarray, step: int,
                 in_equilibrium: bool = False):
        super().__init__(settings, V_final, can_roll_back, state)
        self.weights, self.step = weights, step
        self.tol = settings.structure_error
        self.accelerate = acceleration.make(settings.acceleration, settings.omega)
        self.equilibrated = settings.structure_iterations > 1   # then dp -> dp_aero is a map
        # iteration 0 brings the structure into equilibrium, unless it is (``in_equilibrium``)
        self.iteration = 0 if self.equilibrated and not in_equilibrium else 1
        self.best_residual = self.best_interface = self.previous_interface = math.inf
        self.best_iteration = self.restarts = 0
        self.has_best = self.converged = False
        self.interface = None
        self.dp_aero = None

    def ongoing(self) -> bool:
        return not self.converged and self.iteration <= self.settings.max_iterations

    def move(self) -> Move:
        return Move(self.V_final, self.iteration > 0, self.settings.structure_iterations, self.tol, False)

    def read(self, dp_sent, dp_aero, coefficients):
        """The interface residual of dp_aero against the pressures sent, the accelerator's
        next pressures, and whether this state is the best yet (to be kept)."""
        s, w = self.settings, self.weights
        self.dp_aero = dp_aero
        y_sent, y_aero = w * dp_sent, w * dp_aero
        interface = float(np.linalg.norm(y_aero - y_sent) / max(np.linalg.norm(y_aero), 1e-300))
        self.interface = interface
        if self.equilibrated and interface > s.growth_limit * self.best_interface:
            raise Overshoot(f"the interface residual grew to {interface:.3g}, "
                            f"{interface / self.best_interface:.3g} times its best")
        best = interface < self.best_interface
        if best:
            self.best_interface, self.best_iteration, self.has_best = interface, self.iteration, True
        elif self.restarts and self.iteration - self.best_iteration > s.stall_iterations:
            raise ImplicitFailed(f"implicit iteration {self.iteration}: no better interface residual than "
                                 f"{self.best_interface:.3g} in {s.stall_iterations} iterations "
                                 f"after {self.restarts} restart(s)")
        if interface < self.previous_interface:
            self.accelerate.improved()      # the last update did well: a trust radius grows
        self.previous_interface = interface
        self.state.coefficients = coefficients
        return self.accelerate(y_sent, y_aero) / w, best

    def row(self, structure, krylov_iterations) -> dict:
        if self.iteration == 0:
            return row("implicit", self.step, 0, self.V_final, 0.0, structure, None, None,
                       self.state.coefficients, rollbacks=self.state.rollbacks)
        return row("implicit", self.step, self.iteration, self.V_final, 0.0, structure, self.interface,
                   self.accelerate.factor, self.state.coefficients, rollbacks=self.state.rollbacks,
                   krylov_iterations=krylov_iterations)

    def advance(self, structure) -> None:
        """Judge the structure's report; converged, or on to the next iteration."""
        s = self.settings
        if structure.stuck:
            raise StepFailed(no_equilibrium(structure))
        if self.iteration > 0:
            if not self.equilibrated and structure.residual > s.divergence_factor * max(self.best_residual, s.tol):
                raise StepFailed(f"R_U grew to {structure.residual:.3g}, over {s.divergence_factor:g} "
                                 f"times its best {self.best_residual:.3g}")
            self.best_residual = min(self.best_residual, structure.residual)
            self.converged = (structure.residual < s.tol and self.interface < s.interface_tol
                              and not structure.n_held)
        if not self.converged:
            self.iteration += 1

    def failed(self, exc: StepFailed) -> Rollback:
        """Back to the best state with a restarted accelerator; ImplicitFailed where that is
        no way on."""
        if self.iteration == 0:
            raise ImplicitFailed(f"implicit iteration 0 (the structure brought into equilibrium with "
                                 f"the last explicit pressures): {exc}") from exc
        it = self.iteration
        self._rollback_allowed(str(exc), f"implicit iteration {it}")
        self.restarts += 1
        if self.restarts > self.settings.max_restarts or not self.has_best:
            raise ImplicitFailed(f"implicit iteration {it}: {exc}; {self.restarts - 1} restarts "
                                 "from the best state did not get past it") from exc
        self.previous_interface = self.best_interface
        self.accelerate = self.accelerate.restarted(overshoot=isinstance(exc, Overshoot))
        event = row("implicit", self.step, it, self.V_final, 0.0, None, None, self.accelerate.omega,
                    self.state.coefficients, event=f"rollback: {exc}", rollbacks=self.state.rollbacks)
        self.iteration += 1
        return Rollback("best", event)


    KEPT = ("iteration", "best_residual", "best_interface", "previous_interface", "best_iteration", "restarts",
            "has_best", "converged", "interface", "dp_aero")

    def get_state(self) -> dict:
        """Everything the phase's future depends on, as arrays and numbers (for an FMU state)."""
        return {**{k: getattr(self, k) for k in self.KEPT}, "rollbacks": self.state.rollbacks,
                "accelerator": self.accelerate.get_state()}

    def set_state(self, saved: dict) -> None:
        for k in self.KEPT:
            setattr(self, k, saved[k])
        self.state.rollbacks = int(saved["rollbacks"])
        self.accelerate = acceleration.make(self.settings.acceleration, self.settings.omega)
        self.accelerate.set_state(saved["accelerator"])


def no_equilibrium(result) -> str:
    return (f"the structure has no equilibrium with these pressures: its Newton iteration "
            f"converged while holding {result.n_held} loaded equations (nodes surrounded by slack "
            "material carry pressure but have no stiffness)")
