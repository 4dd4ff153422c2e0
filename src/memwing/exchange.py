"""The two participants of the coupling and the data between them (preCICE's words: each
is written to, advanced and read from).

A participant is an FMU instance, or any object with its interface (orchestrator.fmu's
LoadedFMU, or in-process slaves): ``model_name``, ``variables``, ``messages``,
``can_checkpoint``, ``refs(name)``, ``set(name, values)``, ``get(name)``,
``get_integer``/``set_integer``, ``positions()``, ``step(t, h)`` (raises on fmi2Discard or
worse), ``get_state``/``set_state``/``free_state``. The structure takes the panel pressures
``dp`` and gives the node positions ``x``, ``y``, ``z``; the aero model takes the positions
and ``V_inf`` and gives ``dp`` (and CL, CDi, CM_le where it has them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

COEFFICIENTS = ("CL", "CDi", "CM_le")


class CouplingError(RuntimeError):
    """The coupled iteration failed beyond recovery; ``history`` holds what was done."""

    def __init__(self, message: str, history=()):
        super().__init__(message)
        self.history = list(history)


class StepFailed(CouplingError):
    """One exchange failed (an FMU discarded its step, or a check failed): roll back."""


@dataclass
class Timings:
    aerodynamics: float = 0.0
    structure: float = 0.0
    exchange: float = 0.0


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
    """The participants' (nc, ns); ValueError naming both if they differ."""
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


def converge(iterate, iterations: int = 1, tol: float = 0.0, name: str = "the structure") -> tuple:
    """Newton iterations ``iterate()`` (one each: its R_U, Eq. 8, and the loaded equations it
    held) up to ``iterations``, until the error estimate of :func:`newton_error` is below
    ``tol``: (R_U of the first, the most equations held, the iterations, whether it converged
    holding equations: no equilibrium). StepFailed where R_U is not finite."""
    first, held, previous, error, done, n_held = None, 0, None, math.inf, 0, 0
    while done < iterations and error >= tol:
        last, n_held = iterate()
        if not math.isfinite(last):
            raise StepFailed(f"{name} reported R_U = {last}")
        first = last if first is None else first
        held = max(held, n_held)
        error = last if previous is None else newton_error(last, previous)
        previous, done = last, done + 1
    return first, held, done, bool(error < tol and n_held)


class Exchange:
    """The structure and the aero participant, the node positions ``x`` (structure -> aero),
    the pressures ``dp`` last sent (aero -> structure) and the pseudo-time ``t``; keeps the
    timings, and takes and restores checkpoints of both with its own data."""

    def __init__(self, structure, aero):
        self.structure, self.aero = structure, aero
        self.timings = Timings()
        self.t = 0.0
        self.x = structure.positions()
        self.dp = np.zeros(aero.refs("dp").size)
        self.outputs = [name for name in COEFFICIENTS if name in aero.variables]
        self.holds = "n_held" in structure.variables      # our MembraneStructure; optional
        self.krylov = "krylov_iterations" in aero.variables  # our VortexLattice; optional
        self.krylov_iterations = 0                            # GMRES iterations of the last aero solve
        self.can_roll_back = all(getattr(f, "can_checkpoint", False) for f in (structure, aero))

    def _clock(self, name, start):
        setattr(self.timings, name, getattr(self.timings, name) + time.perf_counter() - start)

    def configure(self, settings, explicit: bool) -> None:
        """The participants' parameters of the explicit or the implicit phase, where they have
        them: the lattice's refactor interval (the implicit phase solves exactly) and the
        structure's Newton factor (Eq. 2c)."""
        if "refactor_interval" in self.aero.variables:
            self.aero.set_integer("refactor_interval", settings.explicit_refactor_interval if explicit else 1)
        if "relaxation" in self.structure.variables:
            relaxation = settings.relaxation or (EXPLICIT_RELAXATION if explicit else 1.0)
            self.structure.set("relaxation", relaxation)

    # -- the aero participant
    def write_shape(self, V: float) -> None:
        t0 = time.perf_counter()
        self.aero.set("V_inf", V)
        for c, axis in enumerate("xyz"):
            self.aero.set(axis, self.x[:, c])
        self._clock("exchange", t0)

    def advance_aero(self) -> None:
        t0 = time.perf_counter()
        _step(self.aero, self.t)
        self._clock("aerodynamics", t0)

    def read_pressures(self):
        """dp_aero and the coefficients of the aero participant's last solve; StepFailed
        naming them where they are not finite (a model that answered fmi2OK all the same)."""
        t0 = time.perf_counter()
        dp, coefficients = self.aero.get("dp"), {name: self.aero.get(name) for name in self.outputs}
        self.krylov_iterations = self.aero.get_integer("krylov_iterations") if self.krylov else 0
        self._clock("exchange", t0)
        bad = np.count_nonzero(~np.isfinite(dp))
        if bad:
            raise StepFailed(f"{self.aero.model_name} answered its step at pseudo-time {self.t:g} with "
                             f"{bad} non-finite dp of {dp.size}")
        return dp, coefficients

    # -- the structure participant
    def write_pressures(self, dp) -> None:
        t0 = time.perf_counter()
        self.structure.set("dp", dp)
        self.dp = np.array(dp, dtype=float)
        self._clock("exchange", t0)

    def advance_structure(self, iterations: int = 1, tol: float = 0.0) -> tuple:
        """Newton iterations of the structure with the pressures sent (:func:`converge`)."""
        def iterate():
            t1 = time.perf_counter()
            _step(self.structure, self.t)
            self.t += 1.0
            self._clock("structure", t1)
            t2 = time.perf_counter()
            last = self.structure.get("residual")
            n_held = self.structure.get_integer("n_held") if self.holds else 0
            self._clock("exchange", t2)
            return last, n_held

        return converge(iterate, iterations, tol, self.structure.model_name)

    def read_shape(self, advanced: tuple) -> StructureStep:
        """The node positions into ``x``, and the structure's report of ``advanced``."""
        first, held, done, stuck = advanced
        t0 = time.perf_counter()
        self.x = self.structure.positions()
        counts = [self.structure.get_integer(n) for n in ("n_taut", "n_wrinkled", "n_slack")]
        self._clock("exchange", t0)
        return StructureStep(first, *counts, held, done, stuck=stuck)

    # -- checkpoints
    def checkpoint(self):
        """Both participants' states with x, dp and t; None where they cannot roll back."""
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


EXPLICIT_RELAXATION = 0.3   # the structure's Newton factor in the explicit phase, unless an option sets one


def _step(fmu, t):
    """One step of ``fmu`` at pseudo-time t: StepFailed (roll back) if it discarded it or
    failed; CouplingError (stop: nothing but freeing it is allowed) if it is unusable, as
    after fmi2Fatal (an exception with ``fatal`` true)."""
    seen = len(fmu.messages)
    try:
        fmu.step(t, 1.0)
    except Exception as exc:  # fmpy raises on fmi2Discard, fmi2Error and fmi2Fatal
        reasons = " ".join(("; ".join(text for _, text in fmu.messages[seen:][-3:]) or str(exc)).split())
        if getattr(exc, "fatal", False):
            raise CouplingError(f"{fmu.model_name} failed for good at pseudo-time {t:g} (fmi2Fatal: it cannot "
                                f"be stepped, restored or asked again): {reasons}") from exc
        raise StepFailed(f"{fmu.model_name} failed at pseudo-time {t:g}: {reasons}") from exc
