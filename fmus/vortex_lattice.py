"""FMU ``VortexLattice``: the vortex lattice of a memwing case as an FMI 2.0 co-simulation slave.

One ``do_step`` = one lattice solve at the node positions and the speed it holds
(``V_inf``, ramped over ``ramp_time`` when that is > 0). Outputs are the panel pressure
jumps and the coefficients CL, CDi and CM_le.
"""

from memwing_fmi import AeroSlave, Fmi2Causality, Fmi2Variability

# With refactor_interval > 1 each factorization also stores the force-point velocity matrix
# (3 Np^2 doubles) for the reuse solves, up to this size (Np <= 6688 panels); larger lattices
# evaluate Biot-Savart at every reuse solve instead.
VELOCITY_MATRIX_BYTES = 2**30


class VortexLattice(AeroSlave):
    description = "memwing vortex lattice: one lattice solve per step"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        case = self.case()
        self.register_aero_interface(case.mesh.nodes, case.V_final)
        par = dict(causality=Fmi2Causality.parameter)
        self.add_real("alpha", None, case.alpha, "rad", "angle of attack", display_unit="deg", **par)
        self.add_real("rho", None, case.rho, "kg/m3", "air density", **par)
        self.add_real("S_ref", None, case.S_ref, "m2", "reference area of the coefficients", **par)
        self.add_real("c_ref", None, case.c_ref, "m", "reference chord of CM_le", **par)
        out = dict(causality=Fmi2Causality.output)
        self.add_real("CL", None, 0.0, "1", "lift coefficient of the last solve", **out)
        self.add_real("CDi", None, 0.0, "1", "induced drag coefficient of the last solve", **out)
        self.add_real("CM_le", None, 0.0, "1",
                      "pitching moment about the root leading edge, nose-up positive", **out)
        self.refactor_interval = 1
        self.solves_on_factorization = 0
        self.add_integer("refactor_interval",
                         "assemble and factorize the influence matrix every this many solves and "
                         "reuse the last LU in between (1 = every solve, exact)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)

    def initialize_model(self):
        from memwing.vortex_lattice import VortexLattice as Lattice, check_angle

        check_angle(self.value("alpha"))
        case = self.case()
        self.model = Lattice(self.nc, self.ns)
        # moments about the case's point (default the undeformed root leading edge),
        # whatever the deformation
        self.moment_point = (self.model.reference(self.model.grid(case.mesh.nodes))["moment_point"]
                             if case.moment_point is None else case.moment_point)

    def step(self, current_time, step_size):
        if self.refactor_interval < 1:
            raise ValueError(f"refactor_interval must be >= 1, got {self.refactor_interval}")
        prepare = self.refactor_interval > 1 and 24 * self.n_panels**2 <= VELOCITY_MATRIX_BYTES
        # an LU stored without the matrix (the interval was 1 then) is not reused: it would
        # cost a Biot-Savart evaluation per solve until the next factorization
        reuse = (0 < self.solves_on_factorization < self.refactor_interval
                 and (self.model.prepared or not prepare))
        result = self.model.solve(self.positions(), self.speed(current_time, step_size),
                                  alpha=self.value("alpha"), rho=self.value("rho"),
                                  S_ref=self.value("S_ref"), c_ref=self.value("c_ref"),
                                  moment_point=self.moment_point, reuse_factorization=reuse,
                                  prepare_reuse=prepare)
        self.solves_on_factorization = self.solves_on_factorization + 1 if reuse else 1
        self.put("dp", result.dp)
        for name in ("CL", "CDi", "CM_le"):
            self.put(name, getattr(result, name))

    def model_state(self):
        return {"lattice": self.model.get_state(), "solves": self.solves_on_factorization}

    def restore_model(self, state):
        self.model.set_state(state["lattice"])
        self.solves_on_factorization = int(state["solves"])
