"""The structure's own coupling, for co-simulation engines that only step and copy
(Gauss–Seidel or Jacobi at a fixed step: libcosim, ecos, OMSimulator, a C host): the
MembraneStructure FMU with ``coupling`` = 1 converges the static aeroelastic equilibrium from
the pressures it is sent and the shapes it gave, with the master's accelerator and policy
(memwing.acceleration, memwing.coupling_scheme.Iterations).

Each step that brings pressures computed on the shape the structure gave last (paired by the
shape counter: the aero FMU echoes the ``shape_id`` of the positions its ``dp`` belongs to as
``dp_shape_id``; without it every other step, which pairs them under either order) brings
the structure into equilibrium with new pressures and gives a new shape:
* while the flow changes (the aero's ``V_used`` differs from the last pair's, or without it
  up to ``ramp_time``), the pressures as they are: the paper's explicit phase, with the
  structure in equilibrium at each speed (a step it cannot take is taken in parts);
* at a constant flow, the accelerator's update of the pressures (IQN-ILS on the fixed point
  dp = dp_aero(x(dp))), with the master's restarts from the best state; converged when R_U <
  ``tol`` and the interface residual < ``interface_tol``, after which the shape is held.
Other steps hold the shape.
"""

from __future__ import annotations

import math

import numpy as np

from .coupling_scheme import ImplicitFailed, Iterations, RunState
from .exchange import EXPLICIT_RELAXATION, StepFailed, StructureStep, converge
from .mesh import panel_normals

PAIRING_UNKNOWN, PAIRED, ALTERNATE = 0, 1, 2
# the connections besides the positions and dp by which the structure pairs each dp with its
# shape and sees the flow change: (from, variable, to, variable, FMI type)
PAIRING = (("structure", "shape_id", "aero", "shape_id", "Integer"),
           ("aero", "dp_shape_id", "structure", "dp_shape_id", "Integer"),
           ("aero", "V_used", "structure", "V_used", "Real"))
SPLITS = 4                # a ramp step the structure cannot take is taken in 2, 4, ... 2^SPLITS parts


class StructureCoupling:
    """The coupling state of a MembraneStructure FMU (``coupling`` = 1) over the Newton
    iteration ``model`` of its membrane (memwing.newton.NewtonSolver), with the solver
    ``settings`` (memwing.options.Settings) and the aero model's ``ramp_time``."""

    def __init__(self, model, settings, ramp_time: float = 0.0):
        self.model, self.settings, self.ramp_time = model, settings, ramp_time
        self.membrane = model.membrane
        self.prestrain, self.relaxation = 0.0, 1.0      # the artificial prestrain, the Newton factor
        mesh = self.membrane.mesh
        self.weights = np.sqrt(0.5 * np.linalg.norm(panel_normals(mesh.grid(mesh.nodes)), axis=-1)).ravel()
        self.shape_id, self.steps, self.pairing = 0, 0, PAIRING_UNKNOWN
        self.dp_sent = np.zeros(mesh.n_panels)
        self.V_used = math.nan           # the flow of the last pair
        self.policy: Iterations | None = None
        self.best: dict | None = None
        self.converged, self.interface, self.stopped = False, math.nan, ""
        self.last: StructureStep | None = None

    # -- which pressures are news
    def fresh(self, dp_shape_id: int) -> bool:
        """Whether the pressures now held were computed on the shape given last."""
        if dp_shape_id >= 0:
            self.pairing = PAIRED
        elif self.steps >= 2 and self.pairing == PAIRING_UNKNOWN:
            self.pairing = ALTERNATE
        if self.pairing == PAIRED:
            return dp_shape_id == self.shape_id
        return self.steps % 2 == 0

    def flow_changed(self, V_used: float, t_end: float) -> bool:
        if V_used >= 0:
            return V_used != self.V_used
        return t_end <= self.ramp_time + 2.0     # no V_used: the aero's ramp, and the lag of Jacobi's order

    def step(self, dp: np.ndarray, dp_shape_id: int, V_used: float, t_end: float) -> bool:
        """One engine step with the pressures ``dp``: True if it gave a new shape."""
        self.steps += 1
        fresh = self.fresh(dp_shape_id)
        if not dp.any() and not self.membrane.u.any():
            return False
        if self.flow_changed(V_used, t_end):       # the ramp: lagged pressures are the explicit phase's
            self.V_used, self.policy, self.best, self.converged, self.stopped = V_used, None, None, False, ""
            self._ramp(dp, iterations=1, relaxation=EXPLICIT_RELAXATION)
        elif not fresh:
            return False
        elif self.policy is None:        # iteration 0: in equilibrium with the first pressures of this flow
            self._ramp(dp)
            self.policy = Iterations(self.settings, self.V_used, True, RunState(), self.weights, 0,
                                     in_equilibrium=True)
        elif self.stopped or (self.converged and self._interface(dp) < self.settings.interface_tol):
            return False
        else:
            self._iterate(dp)
        self.shape_id += 1
        return True

    # -- the two phases
    def _ramp(self, dp: np.ndarray, iterations: int | None = None, relaxation: float | None = None) -> None:
        """Newton iterations with ``dp`` (default: until in equilibrium), in parts of the
        change of pressure if they cannot be taken at once."""
        start, before = self.model.get_state(), self.dp_sent
        for k in range(SPLITS + 1):
            target = dp if k == 0 else before + (dp - before) / 2**k
            try:
                self.last = self.solve(target, iterations, relaxation)
                self.dp_sent = target
                return
            except StepFailed as exc:
                self.model.set_state(start)
                reason = exc
        raise StepFailed(f"the structure finds no equilibrium even with 1/{2**SPLITS} of the change of "
                         f"pressure from the last step's: {reason}")

    def _iterate(self, dp_aero: np.ndarray) -> None:
        """An implicit iteration on the pair (dp_sent, dp_aero): the accelerator's pressures
        and the structure's equilibrium with them; a failure goes back to the best state."""
        policy = self.policy
        try:
            try:
                dp_next, best = policy.read(self.dp_sent, dp_aero, {})
                self.interface = policy.interface
                if best:
                    self.best = {"model": self.model.get_state(), "dp_sent": self.dp_sent}
                self.last = self.solve(dp_next)
                self.dp_sent = dp_next
                policy.advance(self.last)
            except StepFailed as exc:
                policy.failed(exc)
                self._restore_best()
        except ImplicitFailed as exc:
            self._restore_best()
            self.stopped = str(exc)
        self.converged = policy.converged
        if not (self.converged or policy.ongoing() or self.stopped):
            self.stopped = f"not converged in {self.settings.max_iterations} implicit iterations"

    def _restore_best(self) -> None:
        if self.best is not None:
            self.model.set_state(self.best["model"])
            self.dp_sent = self.best["dp_sent"]

    def _interface(self, dp_aero: np.ndarray) -> float:
        w = self.weights
        return float(np.linalg.norm(w * (dp_aero - self.dp_sent)) / max(np.linalg.norm(w * dp_aero), 1e-300))

    def solve(self, dp: np.ndarray, iterations: int | None = None, relaxation: float | None = None) -> StructureStep:
        """The structure's Newton iterations with ``dp``, ``iterations`` of them or until their
        estimated error is below the settings' structure_error (memwing.exchange.converge);
        StepFailed where they fail."""
        from .newton import ConvergenceError

        model, s = self.model, self.settings

        def iterate():
            prestrain = model.first_prestrain(dp, self.prestrain)
            residual = model.iterate(dp, prestrain=prestrain, relaxation=relaxation or self.relaxation)
            return residual, model.held

        try:
            first, held, done, stuck = converge(iterate, iterations or s.structure_iterations,
                                                0.0 if iterations else s.structure_error)
        except (ConvergenceError, ValueError) as exc:
            raise StepFailed(str(exc)) from exc
        return StructureStep(first, *self.membrane.counts(), held, done, stuck=stuck)

    # -- state
    def get_state(self) -> dict:
        return {"shape_id": self.shape_id, "steps": self.steps, "pairing": self.pairing,
                "dp_sent": self.dp_sent, "V_used": self.V_used, "converged": self.converged,
                "interface": self.interface, "stopped": self.stopped, "best": self.best,
                "policy": None if self.policy is None else self.policy.get_state()}

    def set_state(self, saved: dict) -> None:
        for k in ("shape_id", "steps", "pairing", "V_used", "converged", "interface", "stopped"):
            setattr(self, k, saved[k])
        self.dp_sent = np.array(saved["dp_sent"], dtype=float)
        self.best = saved["best"]
        self.policy = None
        if saved["policy"] is not None:
            self.policy = Iterations(self.settings, self.V_used, True, RunState(), self.weights, 0,
                                     in_equilibrium=True)
            self.policy.set_state(saved["policy"])
