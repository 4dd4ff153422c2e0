"""A Python host that runs a plain Gauss-Seidel loop on two memwing FMUs and exits normally:

    python tests/exit_host.py MODE STRUCTURE.fmu AERO.fmu STEPS [PROBE.so]

MODE says how the FMUs are driven and let go:

* ``fmpy``: fmpy's FMU2Slave, as its documentation shows (value references from
  read_model_description, setReal/getReal, doStep, terminate, freeInstance, which also
  unloads the library with fmpy's freeLibrary);
* ``fmpy-keep-library``: the same, freeing the instances with fmi2FreeInstance only;
* ``fmpy-no-free``: the same, freeing nothing;
* ``loaded-fmu``: orchestrator.fmu.LoadedFMU and gauss_seidel_step, closing both.

PROBE (tests/c_host/exitprobe.c, built by the test) is loaded last, so that its ELF
destructor runs after the FMU binaries' at exit and makes a corrupted heap abort the exit
every time. The host prints "done" when every step was taken.
"""

import sys
from pathlib import Path


def run_fmpy(mode, structure_path, aero_path, steps):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    def load(path, name):
        md = read_model_description(path, validate=False)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        return fmu, {v.name: v.valueReference for v in md.modelVariables}

    S, sv = load(structure_path, "structure")
    A, av = load(aero_path, "aero")
    nodes = sum(1 for name in sv if name.startswith("x["))
    panels = sum(1 for name in sv if name.startswith("dp["))
    xyz = [([sv[f"{a}[{k}]"] for k in range(1, nodes + 1)], [av[f"{a}[{k}]"] for k in range(1, nodes + 1)])
           for a in "xyz"]
    dp = ([av[f"dp[{k}]"] for k in range(1, panels + 1)], [sv[f"dp[{k}]"] for k in range(1, panels + 1)])
    for k in range(steps):
        for src, dst in xyz:
            A.setReal(dst, S.getReal(src))
        A.doStep(currentCommunicationPoint=float(k), communicationStepSize=1.0)
        S.setReal(dp[1], A.getReal(dp[0]))
        S.doStep(currentCommunicationPoint=float(k), communicationStepSize=1.0)
    print("residual", S.getReal([sv["residual"]])[0])
    for fmu in (S, A):
        if mode == "fmpy":
            fmu.terminate()
            fmu.freeInstance()
        elif mode == "fmpy-keep-library":
            fmu.terminate()
            fmu.fmi2FreeInstance(fmu.component)


def run_loaded_fmu(structure_path, aero_path, steps):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from orchestrator import fmu as driver

    S = driver.load(structure_path)
    A = driver.load(aero_path)
    for k in range(steps):
        driver.gauss_seidel_step(S, A, float(k), 1.0)
    print("residual", S.get("residual"))
    S.close()
    A.close()


def main(mode, structure_path, aero_path, steps, probe=None):
    if mode == "loaded-fmu":
        run_loaded_fmu(structure_path, aero_path, int(steps))
    elif mode in ("fmpy", "fmpy-keep-library", "fmpy-no-free"):
        run_fmpy(mode, structure_path, aero_path, int(steps))
    else:
        sys.exit(f"unknown mode {mode!r}")
    if probe:
        import ctypes

        ctypes.CDLL(probe)
    print("done", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
