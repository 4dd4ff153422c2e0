"""The fmpy master: staggered explicit/implicit velocity stepping (paper Sec. II.E, III.B).

The loop follows the shape of a preCICE coupling loop, with the FMUs as participants:

* explicit phase, steps k = 1..N at V_k = V_final k / N: the aerodynamics solves on the
  current shape, the structure takes one Newton iteration with those pressures;
* implicit phase at V_final: the same exchange, with the pressures sent to the structure
  relaxed by an accelerator (constant, Aitken, IQN-ILS), until R_U (Eq. 8) < ``tol`` and
  the interface residual |dp_aero - dp_sent| / |dp_aero| < ``interface_tol``, from a
  structure iteration that held no equation (``n_held``: nodes surrounded by slack
  material get a zero increment, which R_U does not cover).
  With ``structure_iterations`` > 1 the structure takes up to that many Newton iterations
  (do_steps) per lattice solve, until the error of its state is estimated below
  ``structure_tol`` (the last R_U, or R_U theta / (1 - theta) once Newton contracts by
  theta = R_U / R_U_previous < 1/2, Deuflhard's estimate): the structure is then in
  equilibrium with the pressures it was sent, so the exchange is a function dp -> dp_aero
  that a quasi-Newton accelerator (IQN-ILS) can solve. The R_U of the first of those
  iterations, taken from the equilibrium with the previous pressures, is the one recorded
  and tested. Iteration 0 brings the shape the explicit phase leaves (which lags behind its
  pressures) into that equilibrium first, so that every residual the accelerator sees is
  one of that map. A constant (or Aitken's scalar) relaxation cannot converge when the
  Jacobian of that map has an eigenvalue with real part > 1 (the 24x24 sail).

Pseudo-time advances by 1 per exchange (FMI needs a positive step size). The master
only talks to the FMUs through fmpy (:class:`orchestrator.fmu.LoadedFMU`), so any aero
FMU that honours the interface of DESIGN.md sec. 2 can replace ours.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import acceleration


class CouplingError(RuntimeError):
    """The coupled iteration diverged or an FMU failed; ``history`` holds what was done."""

    def __init__(self, message: str, history=()):
        super().__init__(message)
        self.history = list(history)


@dataclass
class Settings:
    """Options of the master algorithm."""

    n_steps: int = 200                 # explicit velocity steps
    tol: float = 1e-10                 # on R_U (Eq. 8)
    interface_tol: float = 1e-8        # on the relative interface residual of dp
    max_iterations: int = 300          # implicit iterations
    relaxation: str = "aitken"         # constant, aitken, iqn-ils
    omega: float | None = None         # constant factor / first Aitken factor
    divergence_factor: float = 1e4     # R_U growth over its implicit minimum that is divergence
    structure_iterations: int = 1      # structure do_steps per lattice solve, implicit phase
    structure_tol: float | None = None  # stop them at an estimated error below this (default tol / 10)
    implicit_newton_relaxation: float | None = None  # set the structure's relaxation for the implicit phase
    explicit_refactor_interval: int = 20  # aero FMU's refactor_interval in the explicit phase, if it has one

    @classmethod
    def for_case(cls, case, **changes) -> "Settings":
        """The case's own master settings (memwing.cases.Case), with ``changes`` (None keeps)."""
        base = dict(n_steps=case.n_steps, relaxation=case.relaxation,
                    structure_iterations=case.structure_iterations,
                    implicit_newton_relaxation=case.implicit_newton_relaxation)
        base.update({k: v for k, v in changes.items() if v is not None})
        return cls(**base)

    def check(self):
        if int(self.n_steps) != self.n_steps or self.n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {self.n_steps!r}")
        if not self.tol > 0 or not self.interface_tol > 0:
            raise ValueError("tolerances must be positive")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(f"max_iterations must be a positive integer, got {self.max_iterations!r}")
        if int(self.structure_iterations) != self.structure_iterations or self.structure_iterations < 1:
            raise ValueError(f"structure_iterations must be a positive integer, got {self.structure_iterations!r}")
        if self.structure_tol is not None and not self.structure_tol > 0:
            raise ValueError("structure_tol must be positive")
        w = self.implicit_newton_relaxation
        if w is not None and not (math.isfinite(w) and 0.0 < w <= 1.0):
            raise ValueError(f"implicit_newton_relaxation must lie in (0, 1], got {w!r}")
        k = self.explicit_refactor_interval
        if int(k) != k or k < 1:
            raise ValueError(f"explicit_refactor_interval must be a positive integer, got {k!r}")
        acceleration.make(self.relaxation, self.omega)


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
    timings: Timings = field(default_factory=Timings)


def check_grids(structure, aero) -> tuple[int, int]:
    """The FMUs' (nc, ns); ValueError naming both if they differ."""
    grids = {f.model_name: (f.get_integer("nc"), f.get_integer("ns")) for f in (structure, aero)}
    (g1, g2) = grids.values()
    if g1 != g2:
        raise ValueError("mesh mismatch between FMUs: " + ", ".join(
            f"{name} is {nc}x{ns}" for name, (nc, ns) in grids.items()))
    nc, ns = g1
    if structure.refs("x").size != (nc + 1) * (ns + 1) or aero.refs("dp").size != nc * ns:
        raise ValueError(f"FMU variables do not match a {nc}x{ns} grid")
    return g1


class _Clock:
    def __init__(self, timings: Timings, name: str):
        self.timings, self.name = timings, name

    def __enter__(self):
        self.t = time.perf_counter()

    def __exit__(self, *exc):
        setattr(self.timings, self.name, getattr(self.timings, self.name) + time.perf_counter() - self.t)


def run(structure, aero, V_final: float, settings: Settings | None = None, progress=None) -> CouplingResult:
    """Velocity stepping of an initialized structure FMU and aero FMU to V_final.

    ``progress(row)`` is called after every exchange with the history row (a dict).
    Raises CouplingError with the history on divergence or an FMU failure.
    """
    settings = settings or Settings()
    settings.check()
    if not math.isfinite(V_final) or V_final <= 0:
        raise ValueError(f"V_final must be positive and finite, got {V_final!r}")
    check_grids(structure, aero)
    accelerate = acceleration.make(settings.relaxation, settings.omega)
    timings = Timings()
    history: list[dict] = []
    outputs = [name for name in ("CL", "CDi", "CM_le") if name in aero.variables]
    state = {"t": 0.0, "x": structure.positions(), "dp": np.zeros(aero.refs("dp").size)}

    def aero_solve(V):
        with _Clock(timings, "exchange"):
            aero.set("V_inf", V)
            for c, axis in enumerate("xyz"):
                aero.set(axis, state["x"][:, c])
        with _Clock(timings, "aerodynamics"):
            _step(aero, state["t"])
        with _Clock(timings, "exchange"):
            return aero.get("dp"), {name: aero.get(name) for name in outputs}

    def fetch_positions():
        with _Clock(timings, "exchange"):
            state["x"] = structure.positions()

    def structure_iteration(dp, send=True, read=True):
        """One structure step with dp (``send``: set it first) and its outputs (``read``: the
        positions too, which only the next lattice solve needs)."""
        with _Clock(timings, "exchange"):
            if send:
                structure.set("dp", dp)
        with _Clock(timings, "structure"):
            _step(structure, state["t"])
        if read:
            fetch_positions()
        with _Clock(timings, "exchange"):
            residual = structure.get("residual")
            counts = [structure.get_integer(n) for n in ("n_taut", "n_wrinkled", "n_slack")]
            counts.append(structure.get_integer("n_held") if holds else 0)
        state["dp"] = dp
        state["t"] += 1.0
        return residual, counts

    def record(phase, step, iteration, V, residual, interface, coefficients, counts, omega,
               structure_steps=1):
        row = dict(phase=phase, step=step, iteration=iteration, V_inf=V, R_U=residual,
                   interface_residual=interface, omega=omega, structure_steps=structure_steps,
                   n_taut=counts[0], n_wrinkled=counts[1], n_slack=counts[2], n_held=counts[3],
                   **coefficients)
        if not all(np.isfinite(v) for v in row.values() if isinstance(v, float)):
            raise CouplingError(f"non-finite values at {phase} step {step} iteration {iteration}: {row}")
        history.append(row)
        if progress is not None:
            progress(row)

    advice = (f"take more velocity steps (now {settings.n_steps}) or relax more strongly "
              "(a smaller --newton-relaxation or --omega, or --relaxation aitken)")
    reuses = "refactor_interval" in aero.variables   # our VortexLattice; optional in the contract
    holds = "n_held" in structure.variables          # our MembraneStructure; optional too
    try:
        if reuses:
            aero.set_integer("refactor_interval", settings.explicit_refactor_interval)
        for k in range(1, settings.n_steps + 1):
            V = V_final * k / settings.n_steps
            candidate, coefficients = aero_solve(V)
            residual, counts = structure_iteration(candidate)
            record("explicit", k, 1, V, residual, None, coefficients, counts, None)
        if reuses:
            aero.set_integer("refactor_interval", 1)   # the implicit phase solves exactly
        converged, it, candidate, coefficients = _implicit(settings, accelerate, aero_solve,
                                                          structure_iteration, fetch_positions, record,
                                                          state, V_final, structure, coefficients)
    except CouplingError as exc:
        last = history[-1] if history else {"phase": "explicit", "step": 0, "iteration": 0}
        raise CouplingError(f"{exc} (after {last['phase']} step {last['step']}, iteration "
                            f"{last['iteration']}); {advice}", history) from exc
    return CouplingResult(converged, state["x"], candidate, coefficients, history,
                          settings.n_steps, it, timings)


def _implicit(settings, accelerate, aero_solve, structure_iteration, fetch_positions, record, state,
              V_final, structure, coefficients):
    """Iterations at V_final with the accelerator until R_U and the interface converge."""
    accelerate.reset()
    if settings.implicit_newton_relaxation is not None:
        structure.set("relaxation", settings.implicit_newton_relaxation)
    structure_tol = settings.tol / 10 if settings.structure_tol is None else settings.structure_tol

    def equilibrium(dp):
        """Structure iterations with dp until the estimated error < structure_tol (at most
        structure_iterations); the R_U of the first, the wrinkle counts of the last with the
        most equations any of them held, the number taken, and whether the structure
        converged while still holding some (no equilibrium).
        With R_U quadratically convergent the estimate saves the iteration that would only
        confirm it (1e-9 -> 1e-13)."""
        residual, counts = structure_iteration(dp, read=False)
        held = counts[3]
        steps, last, error = 1, residual, residual
        while steps < settings.structure_iterations and error >= structure_tol:
            previous = last
            last, counts = structure_iteration(dp, send=False, read=False)
            steps += 1
            held = max(held, counts[3])
            error = newton_error(last, previous)
        fetch_positions()
        return residual, counts[:3] + [held], steps, bool(error < structure_tol and counts[3])

    def no_equilibrium(counts):
        return (f"the structure has no equilibrium with these pressures: its Newton iteration "
                f"converged while holding {counts[3]} loaded equations (nodes surrounded by slack "
                "material carry pressure but have no stiffness)")

    if settings.structure_iterations > 1:
        # Iteration 0: the explicit phase leaves the shape lagging behind its pressures.
        # Bring it into equilibrium with them first, so that the accelerator's first residual,
        # and every secant pair after it, belongs to the map dp -> dp_aero it solves.
        what = "implicit iteration 0 (the structure brought into equilibrium with the last explicit pressures)"
        try:
            residual, counts, steps, stuck = equilibrium(state["dp"])
        except CouplingError as exc:
            raise CouplingError(f"{what}: {exc}") from exc
        record("implicit", settings.n_steps, 0, V_final, residual, None, coefficients, counts, None, steps)
        if stuck:
            raise CouplingError(f"{what}: {no_equilibrium(counts)}")
    converged, best = False, math.inf
    for it in range(1, settings.max_iterations + 1):
        candidate, coefficients = aero_solve(V_final)
        r = candidate - state["dp"]
        interface = float(np.linalg.norm(r) / max(np.linalg.norm(candidate), 1e-300))
        residual, counts, steps, stuck = equilibrium(accelerate(state["dp"], candidate))
        record("implicit", settings.n_steps, it, V_final, residual, interface, coefficients, counts,
               getattr(accelerate, "last_omega", accelerate.omega), steps)
        if stuck:
            raise CouplingError(no_equilibrium(counts))
        best = min(best, residual)
        if residual < settings.tol and interface < settings.interface_tol and not counts[3]:
            converged = True
            break
        if residual > settings.divergence_factor * best:
            raise CouplingError(f"coupled iteration diverged: R_U = {residual:.3g}, "
                                f"{residual / best:.3g} times its minimum {best:.3g}")
    return converged, it, candidate, coefficients


def newton_error(last: float, previous: float) -> float:
    """Estimated distance to the solution after a Newton increment of norm ``last`` that
    followed one of norm ``previous``: last theta / (1 - theta), theta = last / previous,
    when the iteration contracts (theta < 1/2, Deuflhard's a-posteriori estimate); else
    ``last`` itself."""
    theta = last / previous if previous > 0 else 1.0
    return last * theta / (1.0 - theta) if theta < 0.5 else last


def _step(fmu, t):
    try:
        fmu.step(t, 1.0)
    except Exception as exc:  # fmpy raises on fmi2Error / fmi2Discard
        reasons = "; ".join(text for _, text in fmu.messages[-3:]) or str(exc)
        raise CouplingError(f"{fmu.model_name} failed at pseudo-time {t:g}: {reasons}") from exc
