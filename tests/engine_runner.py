"""Run a system under a co-simulation engine in its own process, as a third-party host would:

    python tests/engine_runner.py libcosim|ecos|libcosim-osp PATH

PATH is an SSP (libcosim, ecos) or an OspSystemStructure.xml (libcosim-osp), exactly as
build_fmus.py --ssp writes it; nothing is set by hand. The engine steps by 1 s until the
structure says ``converged`` or the stop time of the SSP (620 s for the OSP file), and the
script prints a JSON line: steps, converged, the structure's residual, interface_residual
and the aero model's CL, CDi, CM_le (those it has).

The process leaves with os._exit once the line is printed: an engine's native teardown of
pythonfmu binaries is none of this test's business (docs/engines.md).
"""

import json
import os
import re
import sys
import zipfile

OUTPUTS = ("CL", "CDi", "CM_le")


def stop_time(path) -> float:
    if not path.endswith(".ssp"):
        return 620.0
    ssd = zipfile.ZipFile(path).read("SystemStructure.ssd").decode()
    return float(re.search(r'stopTime="([^"]+)"', ssd).group(1))


def libcosim(path):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    ex = (CosimExecution.from_ssp_file(path, step_size=10**9) if path.endswith(".ssp")
          else CosimExecution.from_osp_config_file(path))
    observer = CosimObserver.create_last_value()
    ex.add_observer(observer)
    s, a = (ex.slave_index_from_instance_name(name) for name in ("structure", "aero"))
    refs = {i: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for i in (s, a)}
    converged = lambda: bool(observer.last_boolean_values(s, [refs[s]["converged"]])[0])  # noqa: E731
    steps = 0
    while steps < stop_time(path) and not converged():
        if not ex.step(1):
            sys.exit("libcosim: a step failed")
        steps += 1
    real = lambda i, name: observer.last_real_values(i, [refs[i][name]])[0]  # noqa: E731
    return dict(steps=steps, converged=converged(), residual=real(s, "residual"),
                interface=real(s, "interface_residual"), **{k: real(a, k) for k in OUTPUTS if k in refs[a]})


def ecos(path):
    from ecospy import EcosSimulation

    sim = EcosSimulation(step_size=1.0, ssp_path=path)
    sim.init()
    steps = 0
    while steps < stop_time(path) and not sim.get_bool("structure::converged"):
        sim.step(1)
        steps += 1
    out = dict(steps=steps, converged=sim.get_bool("structure::converged"),
               residual=sim.get_real("structure::residual"), interface=sim.get_real("structure::interface_residual"),
               **{k: sim.get_real(f"aero::{k}") for k in OUTPUTS})
    sim.terminate()
    return out


if __name__ == "__main__":
    engine, path = sys.argv[1], sys.argv[2]
    out = ecos(path) if engine == "ecos" else libcosim(path)
    print(json.dumps(out))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
