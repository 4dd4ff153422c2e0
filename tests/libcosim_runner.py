"""Run an SSP under libcosim in its own process, as a third-party host would:

    python tests/libcosim_runner.py SSP STEPS OUT.npz

Writes the structure's final x, y, z and residual, its iteration count and, per step, the
aero FMU's V_used. Kept apart from the test process so that neither engine's native
teardown can disturb the other.

The process leaves with os._exit once the results are on disk: when libcosim unloads a
pythonfmu binary, Python objects that binary made outlive it, and the interpreter's
clean-up at exit then corrupted the heap now and then (glibc: "corrupted double-linked
list"), after every result was right. docs/fmus.md tells hosts the same.
"""

import os
import sys

import numpy as np
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver


def main(ssp, steps, out):
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_ssp_file(ssp, step_size=10**9)   # 1 s of pseudo-time, in ns
    observer = CosimObserver.create_last_value()
    ex.add_observer(observer)
    s = ex.slave_index_from_instance_name("structure")
    a = ex.slave_index_from_instance_name("aero")
    refs = {i: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for i in (s, a)}
    speeds = []
    for _ in range(steps):
        if not ex.step(1):
            sys.exit("libcosim step failed")
        speeds.append(observer.last_real_values(a, [refs[a]["V_used"]])[0])
    sr = refs[s]
    n_nodes = sum(1 for name in sr if name.startswith("z["))
    names = [f"{axis}[{k}]" for axis in "xyz" for k in range(1, n_nodes + 1)] + ["residual"]
    np.savez(out, values=np.array(observer.last_real_values(s, [sr[n] for n in names])),
             iteration=observer.last_integer_values(s, [sr["iteration"]])[0], speeds=np.array(speeds))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
