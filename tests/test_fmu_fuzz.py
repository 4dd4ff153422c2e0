"""Property-based fuzzing of each FMU through fmpy: random values (NaN, infinities, huge and
tiny magnitudes) for every variable, bad value references, bad step sizes, state round trips,
in random orders. The host process survives; a failure is fmi2Discard with a logged reason;
no output is ever NaN or infinite."""

import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from memwing import cases
from orchestrator.fmu import load
from orchestrator.fmu_cache import build_or_reuse

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")   # overflows of 1e300 inputs, caught

CALLS_PER_EXAMPLE = 100
EXAMPLES = 11                # > 1,000 calls per FMU

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(
    [0.0, -0.0, 1e-300, -1e300, 1e300, math.nan, math.inf, -math.inf, 1.0, 0.5, 20.0, 1e9]))
operation = st.one_of(
    st.tuples(st.just("set_real"), st.integers(-5, 5000), wild),
    st.tuples(st.just("set_integer"), st.integers(-5, 5000), st.integers(-2**31, 2**31 - 1)),
    st.tuples(st.just("get_integer"), st.integers(-5, 5000), st.just(0)),
    st.tuples(st.just("step"), wild, st.one_of(wild, st.just(1.0))),
    st.tuples(st.just("step"), st.floats(0, 1e3), st.just(1.0)),
    st.tuples(st.just("state"), st.booleans(), st.just(0)),
    st.tuples(st.just("set_bool_string"), st.integers(-5, 5000), st.just(0)),
    st.tuples(st.just("sane_inputs"), st.just(0), st.just(0)),
)


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    return build_or_reuse(cases.get("sail", nc=2, ns=2), tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("name", ["MembraneStructure", "VortexLattice", "UniformPressure"])
def test_fmus_survive_hostile_calls(fmus, name):
    fmu = load(fmus[name])
    outputs = np.array([v.valueReference for v in fmu.description.modelVariables
                        if v.causality == "output" and v.type == "Real"], dtype=np.uint32)
    n_vars = len(fmu.description.modelVariables)
    inputs = [(v.valueReference, float(v.start)) for v in fmu.description.modelVariables
              if v.causality == "input" and v.type == "Real"]
    counts = {"calls": 0, "discards": 0, "steps": 0}

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(operation, min_size=CALLS_PER_EXAMPLE, max_size=CALLS_PER_EXAMPLE))
    def run(ops):
        for kind, a, b in ops:
            counts["calls"] += 1
            seen = len(fmu.messages)
            if kind == "set_real":
                fmu.fmu.setReal([a % (n_vars + 3)], [b])
            elif kind == "set_integer":
                fmu.fmu.setInteger([a % (n_vars + 3)], [b])
            elif kind == "get_integer":
                fmu.fmu.getInteger([a % (n_vars + 3)])
            elif kind == "sane_inputs":                  # back to the start values, then more hostility
                fmu.fmu.setReal([vr for vr, _ in inputs], [v for _, v in inputs])
            elif kind == "set_bool_string":
                fmu.fmu.getBoolean([a]), fmu.fmu.getString([a])
            elif kind == "state":
                state = fmu.fmu.getFMUState()
                if a:
                    state_bytes = fmu.fmu.serializeFMUState(state)
                    fmu.fmu.freeFMUState(state)
                    state = fmu.fmu.deserializeFMUState(state_bytes)
                fmu.fmu.setFMUState(state)
                fmu.fmu.freeFMUState(state)
            else:
                try:
                    fmu.fmu.doStep(currentCommunicationPoint=a, communicationStepSize=b)
                    counts["steps"] += 1
                except FMICallException as exc:
                    assert exc.status == 2, f"doStep answered {exc.status}, not fmi2Discard"
                    assert any(status >= 3 for status, _ in fmu.messages[seen:]), "no reason logged"
                    counts["discards"] += 1
            values = fmu.fmu.getReal(list(outputs))
            assert np.all(np.isfinite(values)), f"non-finite output after {kind} {a!r} {b!r}"

    try:
        run()
    finally:
        fmu.close()
    print(name, counts)
    assert counts["calls"] >= 1000 and counts["discards"] > 0 and counts["steps"] > 0
