"""The coupled FMUs under an independent co-simulation engine (libcosim, via libcosimpy),
loaded from the SSP file that build_fmus.py writes, against fmpy running the same scheme.

libcosim's fixed-step algorithm is a Jacobi scheme: every FMU steps from the values
exchanged at the start of the step, then outputs are copied to the connected inputs.
Its master knows nothing of velocity stepping: the aero FMU's ramp_time ramps V_inf.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from orchestrator import fmu as driver  # noqa: E402
from orchestrator.fmu import LoadedFMU  # noqa: E402

libcosim = pytest.importorskip("libcosimpy.CosimExecution")
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level  # noqa: E402
from libcosimpy.CosimObserver import CosimObserver  # noqa: E402

# case -> (mesh, aero model, aero parameters, structure parameters, steps)
SETUPS = {
    "square": ((6, 6), "UniformPressure", {"ramp_time": 10.0}, {"relaxation": 1.0}, 25),
    # The 10x10 sail of the current library folds on its second iteration whenever the
    # first loaded iteration sees less than the full speed, so its ramp is one step long.
    "sail": ((10, 10), "VortexLattice", {"ramp_time": 1.0}, {"relaxation": 1.0}, 30),
}
STEP = 1.0


@pytest.fixture(scope="module", params=sorted(SETUPS))
def setup(request, tmp_path_factory):
    case = request.param
    (nc, ns), aero, aero_par, struct_par, steps = SETUPS[case]
    out = tmp_path_factory.mktemp(case)
    fmus = build_fmus.build(case, nc, ns, out, models=("MembraneStructure", aero))
    ssp = build_fmus.write_ssp(fmus, nc, ns, aero, structure_parameters=struct_par,
                               aero_parameters=aero_par, stop_time=steps * STEP)
    return dict(case=case, nc=nc, ns=ns, aero=aero, aero_par=aero_par, struct_par=struct_par,
                steps=steps, fmus=fmus, ssp=ssp)


def run_libcosim(ssp, steps, watch=("V_used",)):
    """Run the SSP for ``steps`` fixed steps; returns the final structure outputs and, per
    step, the aero values named in ``watch``."""
    log_output_level(CosimLogLevel.ERROR)
    ex = libcosim.CosimExecution.from_ssp_file(str(ssp), step_size=int(STEP * 1e9))
    observer = CosimObserver.create_last_value()
    ex.add_observer(observer)
    s = ex.slave_index_from_instance_name("structure")
    a = ex.slave_index_from_instance_name("aero")
    refs = {i: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for i in (s, a)}
    history = []
    for _ in range(steps):
        assert ex.step(1), "libcosim step failed"
        history.append([observer.last_real_values(a, [refs[a][w]])[0] for w in watch])
    sr = refs[s]
    n_nodes = sum(1 for name in sr if name.startswith("z["))
    names = [f"{axis}[{k}]" for axis in "xyz" for k in range(1, n_nodes + 1)] + ["residual"]
    values = np.array(observer.last_real_values(s, [sr[n] for n in names]))
    iteration = observer.last_integer_values(s, [sr["iteration"]])[0]
    return values, iteration, np.array(history)


def run_fmpy_jacobi(fmus, aero, struct_par, aero_par, steps):
    S = LoadedFMU(fmus["MembraneStructure"]).initialize(parameters=struct_par)
    A = LoadedFMU(fmus[aero]).initialize(parameters=aero_par)
    try:
        for n in range(steps):
            driver.jacobi_step(S, A, n * STEP, STEP)
        values = np.concatenate([S.get(axis) for axis in "xyz"] + [[S.get("residual")]])
        return values, S.get_integer("iteration")
    finally:
        S.close()
        A.close()


def test_libcosim_runs_the_ssp_like_fmpy_runs_the_same_jacobi_scheme(setup):
    cosim, cosim_iterations, history = run_libcosim(setup["ssp"], setup["steps"])
    ref, ref_iterations = run_fmpy_jacobi(setup["fmus"], setup["aero"], setup["struct_par"],
                                          setup["aero_par"], setup["steps"])
    assert cosim_iterations == ref_iterations == setup["steps"] - 1   # the first step has no load yet
    n = (setup["nc"] + 1) * (setup["ns"] + 1)
    z = ref[2 * n:3 * n]
    assert np.abs(z).max() > 1e-3                      # it did deform
    np.testing.assert_allclose(cosim, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))
    # the speed ramped under a master that knows nothing of velocity stepping
    V = history[:, 0]
    ramp = setup["aero_par"]["ramp_time"]
    k = np.arange(1, setup["steps"] + 1) * STEP
    np.testing.assert_allclose(V, V[-1] * np.minimum(1.0, k / ramp), rtol=1e-14)
    if ramp > STEP:
        assert V[0] < V[-1]
    if setup["case"] == "square":                       # position-independent load: converged
        assert cosim[-1] < 1e-10                        # residual R_U of the last iteration
