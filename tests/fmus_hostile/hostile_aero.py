"""A third-party aero FMU that misbehaves as told, on a 2 x 2 lattice: a plain pythonfmu
slave (none of memwing's plumbing), so that its failures reach the host as they are.

MODE (replaced when the test builds it): "ok", "raise" (an exception in doStep: fmi2Fatal),
"exit" (sys.exit in doStep), "discard" (doStep returns False), "nan" (NaN dp with fmi2OK),
"block" (doStep never returns), "raise-init" (an exception in exitInitializationMode),
"raise-state" (an exception in fmi2GetFMUstate).
"""

import sys
import time

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

MODE = "ok"
NC = NS = 2


class HostileAero(Fmi2Slave):
    author = "memwing tests"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.nc, self.ns, self.V_inf = NC, NS, 10.0
        nodes, panels = (NC + 1) * (NS + 1), NC * NS
        self.positions, self.dp = [0.0] * (3 * nodes), [0.0] * panels
        for name in ("nc", "ns"):
            self.register_variable(Integer(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        for a, axis in enumerate("xyz"):
            for k in range(nodes):
                self.register_variable(Real(f"{axis}[{k + 1}]", causality=Fmi2Causality.input,
                                            getter=lambda i=a * nodes + k: self.positions[i],
                                            setter=lambda v, i=a * nodes + k: self.positions.__setitem__(i, v)))
        self.register_variable(Real("V_inf", causality=Fmi2Causality.input))
        for p in range(panels):
            self.register_variable(Real(f"dp[{p + 1}]", causality=Fmi2Causality.output,
                                        getter=lambda i=p: self.dp[i]))

    def exit_initialization_mode(self):
        if MODE == "raise-init":
            raise RuntimeError("cannot initialize")

    def _get_fmu_state(self):
        if MODE == "raise-state":
            raise RuntimeError("no state today")
        return super()._get_fmu_state()

    def do_step(self, current_time, step_size):
        if MODE == "raise":
            raise RuntimeError("boom")
        if MODE == "exit":
            sys.exit(3)
        if MODE == "discard":
            return False
        if MODE == "block":
            time.sleep(1e6)
        value = float("nan") if MODE == "nan" else 0.5 * 1.225 * self.V_inf ** 2
        self.dp = [value] * len(self.dp)
        return True
