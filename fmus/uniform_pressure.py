"""FMU ``UniformPressure``: an aerodynamic stand-in with the ``VortexLattice`` interface.

It applies the same pressure jump ``p`` to every panel, scaled by (V/V_ref)^2 when
``V_ref`` > 0 (V = ``V_inf``, ramped over ``ramp_time``). It serves the paper's uniformly
loaded square membrane (Fig. 4a) and shows that the aerodynamic FMU can be swapped.
"""

import numpy as np

from memwing_fmi import AeroSlave, Fmi2Causality, Fmi2Variability


class UniformPressure(AeroSlave):
    description = "uniform pressure on every panel, with the VortexLattice interface"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        case = self.case()
        self.register_aero_interface(case.mesh.nodes, case.V_final)
        # tunable: a master may step the load (load stepping) as it steps a speed
        par = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        self.add_real("p", None, case.q, "Pa",
                      "pressure jump applied to every panel at V = V_ref (default: the case's q)",
                      **par)
        self.add_real("V_ref", None, case.V_final, "m/s",
                      "speed at which dp = p; dp scales as (V/V_ref)^2 (0: no scaling)", **par)

    def initialize_model(self):
        self.model = "uniform"

    def step(self, current_time, step_size):
        V = self.speed(current_time, step_size)
        V_ref = self.value("V_ref")
        if V_ref < 0 or not np.isfinite(V_ref):
            raise ValueError(f"V_ref must be >= 0, got {V_ref}")
        scale = (V / V_ref) ** 2 if V_ref > 0 else 1.0
        self.put("dp", np.full(self.n_panels, self.value("p") * scale))
