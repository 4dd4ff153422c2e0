"""The master algorithm: staggered explicit/implicit velocity stepping of a structure and an
aero participant (paper Sec. II.E, III.B), as a coupling loop in the shape of preCICE's.

:func:`iterate` is the loop: for each move of the phase (memwing.coupling_scheme), take a
checkpoint if asked, write the shape and the speed to the aero participant, advance it,
read its pressures, let the phase turn them into the pressures to send, write those to the
structure, advance it, read its shape, and let the phase judge the step; a failed step
restores the checkpoint the phase names. :func:`couple` runs the phases: the explicit ramp,
then the implicit iterations; when those find no way on, both participants go back to
their start and ramp again with twice the steps, up to ``max_ramps`` times.

Rollback needs fmi2GetFMUstate/fmi2SetFMUstate in both participants; without it the run
keeps the fixed schedule and says so in ``CouplingResult.notes``. Every step, iteration
and rollback is a row of the history. Pseudo-time advances by 1 per structure iteration
(FMI needs a positive step size) and is restored with a checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .coupling_scheme import ImplicitFailed, Iterations, Ramp, RunState, row
from .exchange import CouplingError, Exchange, StepFailed, Timings, check_grids
from .mesh import panel_normals, physical_defect
from .options import Settings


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


class Checkpoints:
    """Named checkpoints of an :class:`Exchange` ("start", "step", "best"), each freed when
    it is replaced or the run ends."""

    def __init__(self, exchange: Exchange):
        self.exchange, self.saved = exchange, {}

    def take(self, name: str) -> None:
        self.free(name)
        self.saved[name] = self.exchange.checkpoint()

    def restore(self, name: str) -> None:
        self.exchange.restore(self.saved[name])

    def free(self, name: str) -> None:
        self.exchange.free(self.saved.pop(name, None))

    def free_all(self) -> None:
        for name in list(self.saved):
            self.free(name)


def iterate(ex: Exchange, phase, recorder: Recorder, saved: Checkpoints) -> None:
    """The coupling loop: the moves of ``phase`` until it ends."""
    while phase.ongoing():
        move = phase.move()
        if move.checkpoint:
            saved.take("step")
        try:
            dp = ex.dp
            if move.aero:
                ex.write_shape(move.V)
                ex.advance_aero()
                dp_aero, coefficients = ex.read_pressures()
                dp, best = phase.read(ex.dp, dp_aero, coefficients)
                if best:
                    saved.take("best")
            ex.write_pressures(dp)
            result = ex.read_shape(ex.advance_structure(move.iterations, move.tol))
            recorder.record(**phase.row(result, ex.krylov_iterations))
            phase.advance(result)
        except StepFailed as exc:
            back = phase.failed(exc)
            saved.restore(back.point)
            recorder.record(**back.row)
            if back.error is not None:
                raise back.error from exc
        finally:
            if move.checkpoint:
                saved.free("step")


def couple(structure, aero, V_final: float, settings: Settings | None = None, progress=None,
           undeformed=None, ramp: bool = True) -> CouplingResult:
    """Velocity stepping of an initialized structure and aero participant to V_final.

    ``progress(row)`` is called after every exchange with the history row (a dict).
    ``undeformed``: the lattice's initial node positions (default: the structure's positions
    now), against which the answer is checked; with ``ramp`` False the structure starts
    from a shape near its equilibrium at V_final and only the implicit phase runs.
    Raises CouplingError with the history when the run fails beyond recovery.
    """
    settings = settings or Settings()
    if not math.isfinite(V_final) or V_final <= 0:
        raise ValueError(f"V_final must be positive and finite, got {V_final!r}")
    nc, ns = check_grids(structure, aero)
    ex, recorder, state = Exchange(structure, aero), Recorder(progress, f"{nc}x{ns}"), RunState()
    saved = Checkpoints(ex)
    initial = (ex.x if undeformed is None else np.asarray(undeformed, dtype=float)).reshape(ns + 1, nc + 1, 3).copy()
    # The interface data are weighted by the square roots of the initial panel areas: the
    # accelerator's least squares and the interface residual then measure pressure fields
    # in the L2 norm of the surface (int dp^2 dA), i.e. by the forces they make, instead of
    # letting the degenerate panels at a vanishing chord (the sail's head) dominate by dp alone.
    weights = np.sqrt(0.5 * np.linalg.norm(panel_normals(initial), axis=-1)).ravel()
    notes = [] if ex.can_roll_back else [
        "an FMU cannot get and set its state: no rollback, the explicit phase keeps the fixed schedule of "
        f"{settings.n_steps} steps and the implicit phase its accelerator's first factor"]
    n_steps = settings.n_steps
    try:
        ex.configure(settings, explicit=ramp)
        if ramp:
            saved.take("start")       # (it holds the explicit-phase parameters too)
        for attempt in range(settings.max_ramps + 1):
            try:
                steps, implicit = _phases(ex, settings, V_final, state, weights, n_steps, ramp, recorder, saved)
                break
            except ImplicitFailed as exc:
                if not ramp or attempt == settings.max_ramps or not ex.can_roll_back:
                    raise
                # the explicit phase left the shape too far behind its load: ramp again from
                # the start with steps half as large
                saved.restore("start")
                n_steps *= 2
                recorder.record(**row("explicit", 0, 0, 0.0, V_final / math.sqrt(n_steps), None, None, None,
                                      state.coefficients, event=f"ramp again with {n_steps} steps: {exc}",
                                      rollbacks=state.rollbacks))
        dp = implicit.dp_aero if implicit.dp_aero is not None else ex.dp
        defect = physical_defect(initial, ex.x.reshape(ns + 1, nc + 1, 3), ex.dp)
        if implicit.converged and defect:
            raise CouplingError(f"no physical equilibrium found: the coupled iteration converged, but {defect}")
    except CouplingError as exc:
        raise CouplingError(str(exc) + _slack_note(recorder.rows), recorder.rows) from exc
    finally:
        saved.free_all()
    iterations = implicit.iteration if implicit.converged else settings.max_iterations
    return CouplingResult(implicit.converged, ex.x, dp, state.coefficients, recorder.rows, steps, iterations,
                          state.rollbacks, ex.timings, notes)


def _phases(ex, settings, V_final, state, weights, n_steps, ramp, recorder, saved):
    """One ramp (or, started near equilibrium, the pressures on that shape at full speed)
    and the implicit iterations after it: (explicit steps, the implicit phase)."""
    if ramp:
        explicit = Ramp(settings, V_final, ex.can_roll_back, state, n_steps)
        iterate(ex, explicit, recorder, saved)
        steps = explicit.steps
        ex.configure(settings, explicit=False)
    else:
        steps = 0
        ex.write_shape(V_final)
        ex.advance_aero()
        ex.dp, state.coefficients = ex.read_pressures()
    implicit = Iterations(settings, V_final, ex.can_roll_back, state, weights, steps)
    try:
        iterate(ex, implicit, recorder, saved)
    finally:
        saved.free("best")
    return steps, implicit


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
