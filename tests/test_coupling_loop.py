"""The coupling loop's step control and rollback, on scripted participants with FMU state.

The toy structure 'solves' by taking the pressure it is sent (R_U = the change of its
pressure) and refuses a step whose pressure jumps by more than ``limit`` from its state,
as a membrane refuses a step that folds it; its state is its values (the failures it is
scripted to make are not part of it).
"""

import numpy as np
import pytest

from memwing.exchange import CouplingError
from memwing.options import Settings
from memwing.velocity_stepping import couple as run


class ToyFMU:
    model_name = "Toy"

    def __init__(self, can_checkpoint=True):
        self.messages, self.can_checkpoint, self.states = [], can_checkpoint, {}
        self.values = {"V_inf": 0.0, "dp": np.zeros(1), "x": np.zeros(4), "y": np.zeros(4), "z": np.zeros(4)}
        self.variables = dict.fromkeys(["nc", "ns", "x", "y", "z", "dp", "V_inf", "CL", "residual", "n_taut",
                                        "n_wrinkled", "n_slack", "n_held"])

    def refs(self, name):
        return np.zeros(self.values[name].size if name in self.values and np.ndim(self.values[name]) else 1)

    def get_integer(self, name):
        return 1 if name in ("nc", "ns") else 0

    def set_integer(self, name, value):
        pass

    def set(self, name, value):
        self.values[name] = np.array(value, dtype=float)

    def get(self, name):
        return self.values[name]

    def positions(self):
        return np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])  # a flat 1 x 1 grid

    def get_state(self):
        key = len(self.states) + 1
        self.states[key] = {k: np.copy(v) for k, v in self.values.items()}
        return key

    def set_state(self, key):
        self.values = {k: np.copy(v) for k, v in self.states[key].items()}

    def free_state(self, key):
        del self.states[key]



class ToyStructure(ToyFMU):
    model_name = "ToyStructure"

    def __init__(self, limit=np.inf, fail_implicit=0, limit_from=0.0, **kw):
        super().__init__(**kw)
        self.limit, self.fail_implicit, self.limit_from = limit, fail_implicit, limit_from
        self.values.update(held=np.zeros(1), residual=np.ones(1), p=np.zeros(1))

    def get(self, name):
        return float(self.values[name][0]) if name == "residual" else self.values[name]

    def step(self, t, dt):
        dp = float(self.values["dp"][0])
        jump = abs(dp - float(self.values["p"][0]))
        if (jump > self.limit and float(self.values["p"][0]) >= self.limit_from) or (self.fail_implicit and t >= 1000):
            self.fail_implicit = max(self.fail_implicit - 1, 0)
            self.messages.append((3, f"jump {jump:.3g} would fold the toy"))
            raise RuntimeError("discard")
        self.values["residual"] = np.array([jump])
        self.values["p"] = np.array([dp])


class ToyAero(ToyFMU):
    """dp = V^2 (1 - gain p_structure) : a linear map in the implicit phase."""

    model_name = "ToyAero"

    def __init__(self, structure, gain=0.0, **kw):
        super().__init__(**kw)
        self.structure, self.gain = structure, gain
        self.values.update(CL=np.ones(1))

    def get(self, name):
        return float(self.values[name][0]) if name == "CL" else self.values[name]

    def step(self, t, dt):
        V = float(self.values["V_inf"])
        self.values["dp"] = np.array([V * V * (1 - self.gain * float(self.structure.values["p"][0]))])


def test_explicit_steps_halve_after_a_failed_step_and_grow_back():
    """dp = V^2 and the steps are equal in V^2: with 10 steps to V = 10 every jump would be
    10; from p = 40 on the toy refuses jumps over 8, so steps are rolled back and halved, and
    grow back (and fail again) after good steps; the velocity steps dV shrink toward
    V_final, the steps in V^2 do not."""
    structure = ToyStructure(limit=8.0, limit_from=40.0)
    result = run(structure, ToyAero(structure), 10.0, Settings(n_steps=10, steps_to_grow=2))
    # 10, 20, 30, 40, then 45, 50 and a step of 10 again that fails, ... to 100: 6 rollbacks
    assert result.converged and result.rollbacks == 6
    explicit = [r for r in result.history if r["phase"] == "explicit"]
    rolled = [r for r in explicit if r["event"]]
    assert len(rolled) == result.rollbacks and all("fold the toy" in r["event"] for r in rolled)
    accepted = [r for r in explicit if not r["event"]]
    assert accepted[-1]["V_inf"] == pytest.approx(10.0) and len(accepted) == result.n_explicit_steps > 10
    first = explicit.index(rolled[0])
    assert max(r["R_U"] for r in explicit[first:] if not r["event"]) <= 8.0
    V = np.array([0.0] + [r["V_inf"] for r in accepted])
    assert np.allclose(np.diff(V), [r["dV"] for r in accepted])
    steps = np.diff(V**2)
    assert steps.min() == pytest.approx(5.0) and steps.max() == pytest.approx(10.0)   # halved, and back
    assert not structure.states       # every checkpoint freed


def test_explicit_steps_are_equal_in_the_square_of_the_speed():
    """Without failures: n_steps equal steps of V_final^2 / n_steps (100 by default), the
    last dV = V_final / (2 n) to first order, and the last step at V_final exactly (also
    where the steps' sum falls a few ulps short of V_final^2)."""
    assert Settings().n_steps == 100
    for V_final, n in ((10.0, 50), (7.3, 100), (13.9, 200), (53.8, 100)):
        structure = ToyStructure()
        result = run(structure, ToyAero(structure), V_final, Settings(n_steps=n))
        V = np.array([0.0] + [r["V_inf"] for r in result.history if r["phase"] == "explicit"])
        assert result.n_explicit_steps == n and V[-1] == V_final
        np.testing.assert_allclose(np.diff(V**2), V_final**2 / n, rtol=1e-9)
        assert V[1] == pytest.approx(V_final / np.sqrt(n)) and V[-1] - V[-2] == pytest.approx(V_final / (2 * n), rel=0.01)


def test_without_fmu_state_the_fixed_schedule_runs_and_a_failure_stops_it():
    structure = ToyStructure(can_checkpoint=False)
    result = run(structure, ToyAero(structure, can_checkpoint=False), 10.0, Settings(n_steps=10))
    assert result.converged and result.n_explicit_steps == 10 and "no rollback" in result.notes[0]
    structure = ToyStructure(limit=8.0, limit_from=40.0, can_checkpoint=False)
    with pytest.raises(CouplingError, match="fold the toy.*no rollback") as err:
        run(structure, ToyAero(structure, can_checkpoint=False), 10.0, Settings(n_steps=10))
    assert err.value.history


def test_implicit_failure_restarts_from_the_best_state_with_a_smaller_factor():
    """A linear map dp = q (1 - 0.5 p): the structure refuses its first two implicit steps;
    the loop goes back to the best state, halves the first factor twice and converges."""
    structure = ToyStructure(fail_implicit=2)
    aero = ToyAero(structure, gain=0.005)
    settings = Settings(n_steps=10, structure_iterations=2)
    # the implicit phase begins at pseudo-time 10 explicit + 1 .. 2 structure steps: fail from 1000 on
    structure.values["p"] = np.zeros(1)
    result = run(_after(structure, 11), aero, 10.0, settings)   # iteration 0 takes one step
    assert result.converged and result.rollbacks == 2
    restarts = [r for r in result.history if r["phase"] == "implicit" and r["event"]]
    assert [r["factor"] for r in restarts] == [0.25, 0.125]
    p = float(structure.values["p"][0])
    assert p == pytest.approx(100.0 * (1 - 0.005 * p), rel=1e-9)


def _after(structure, n_explicit):
    """Shift the toy's pseudo-time so that failures start with the implicit phase."""
    step = structure.step

    def shifted(t, dt):
        return step(t + 1000 - n_explicit if t >= n_explicit else t, dt)

    structure.step = shifted
    return structure


def test_an_implicit_phase_that_keeps_failing_ramps_again_with_twice_the_steps():
    """More failures than restarts: both toys go back to their start and ramp again."""
    structure = ToyStructure(fail_implicit=Settings().max_restarts + 1)
    aero = ToyAero(structure, gain=0.005)
    result = run(_after(structure, 11), aero, 10.0, Settings(n_steps=10, structure_iterations=2))
    ramps = [r for r in result.history if r["event"] and r["event"].startswith("ramp again")]
    assert result.converged and len(ramps) == 1 and "20 steps" in ramps[0]["event"]
    assert ramps[0]["dV"] == pytest.approx(10.0 / np.sqrt(20))      # the new ramp's first velocity step
    assert result.n_explicit_steps == 20 and not structure.states
