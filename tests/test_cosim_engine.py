"""The coupled FMUs under an independent co-simulation engine (libcosim, via libcosimpy),
loaded from the SSP file that build_fmus.py writes, against fmpy running the same scheme.

libcosim's fixed-step algorithm is a Jacobi scheme: every FMU steps from the values
exchanged at the start of the step, then outputs are copied to the connected inputs.
Its master knows nothing of velocity stepping: the aero FMU's ramp_time ramps V_inf.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus
from memwing import cases  # noqa: E402
from orchestrator import fmu as driver  # noqa: E402
from orchestrator.fmu import LoadedFMU  # noqa: E402

import libcosimpy.CosimExecution  # noqa: E402,F401  (the test extra installs it)

# case -> (mesh, aero model, aero parameters, structure parameters, steps)
SETUPS = {
    "square": ((6, 6), "UniformPressure", {"ramp_time": 10.0}, {"relaxation": 1.0}, 25),
    # the sail ramps over 20 steps with every Newton increment relaxed by 0.3 (Eq. 2c)
    "sail": ((10, 10), "VortexLattice", {"ramp_time": 20.0}, {"relaxation": 0.3}, 40),
}
STEP = 1.0


@pytest.fixture(scope="module", params=sorted(SETUPS))
def setup(request, tmp_path_factory):
    case = request.param
    (nc, ns), aero, aero_par, struct_par, steps = SETUPS[case]
    out = tmp_path_factory.mktemp(case)
    fmus = build_fmus.build(cases.get(case, nc=nc, ns=ns), out, models=("MembraneStructure", aero))
    ssp = build_fmus.write_ssp(fmus, nc, ns, aero, structure_parameters=struct_par,
                               aero_parameters=aero_par, stop_time=steps * STEP)
    return dict(case=case, nc=nc, ns=ns, aero=aero, aero_par=aero_par, struct_par=struct_par,
                steps=steps, fmus=fmus, ssp=ssp)


def run_libcosim(ssp, steps):
    """Run the SSP for ``steps`` fixed steps in a separate process (tests/libcosim_runner.py);
    returns the final structure outputs, its iteration count and the aero speed per step."""
    out = Path(ssp).with_suffix(".npz")
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "libcosim_runner.py"), str(ssp), str(steps),
                          str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    data = np.load(out)
    return data["values"], int(data["iteration"]), data["speeds"][:, None]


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
