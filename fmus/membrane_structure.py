"""FMU ``MembraneStructure``: the membrane of a memwing case as an FMI 2.0 co-simulation slave.

One ``do_step`` = one modified Newton-Raphson iteration (:meth:`memwing.newton.NewtonSolver.iterate`)
on the case's :class:`memwing.membrane.Membrane` with the pressure jumps ``dp`` it holds; the
first iteration uses the artificial prestrain (parameter ``prestrain``), unless the membrane
carries a real, persistent isotropic prestrain (parameter ``pretension``, eps0 of Pi2 =
eps0 E d / (q b)), which makes that device unnecessary. Outputs are the current node
positions, the residual R_U of that iteration and the Gauss-point counts of the wrinkle
states.
"""

import numpy as np
from memwing_fmi import BufferedSlave, Fmi2Causality, Fmi2Variability
from memwing.newton import NewtonSolver
from memwing.options import OPTIONS


class MembraneStructure(BufferedSlave):
    description = "memwing membrane structure: one modified Newton iteration per step"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        case = self.case()
        self.iteration = self.factorizations = self.n_held = 0
        self.n_taut = self.n_wrinkled = self.n_slack = 0
        par = dict(causality=Fmi2Causality.parameter)
        self.add_real("E", None, case.E, "Pa", "Young's modulus of the membrane", **par)
        self.add_real("nu", None, case.nu, "1", "Poisson's ratio", **par)
        self.add_real("thickness", None, case.thickness, "m", "membrane thickness d", **par)
        self.add_real("prestrain", None, case.prestrain, "1",
                      "artificial isotropic prestrain of the first loaded iteration only "
                      "(Sec. III.A); 0 = sized to that iteration's pressures", **par)
        # the case's pretension once memwing.cases.Case has that field, else none
        self.add_real("pretension", None, getattr(case, "pretension", 0.0), "1",
                      "persistent isotropic prestrain eps0 of the membrane (Pi2 = eps0 E d / (q b), "
                      "Eq. 11): in the material's strain throughout, prestress E eps0 / (1 - nu); "
                      "when > 0 the artificial prestrain is not used", **par)
        self.add_real("bending_stiffness", None, getattr(case, "bending_stiffness", 0.0), "N.m",
                      "bending stiffness D of the film, a plate term on the deflection of the flat "
                      "membrane (E d^3 / (12 (1 - nu^2)) for the film itself); 0 = the pure membrane "
                      "of tension-field theory", **par)
        self.add_real("relaxation", None, 1.0, "1",
                      "factor on the Newton increment (Eq. 2c); 1 = full step",
                      causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        reuse = OPTIONS["tangent_reuse"]
        self.add_real("tangent_reuse", None, reuse.default, "1", reuse.help,
                      causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        self.add_compiled_kernels("element routines and material law")
        for axis in "xyz":
            self.add_real(f"u_start_{axis}", self.n_nodes, 0.0, "m",
                          f"{axis} displacement node k starts from (0: the undeformed lattice; a "
                          "converged shape to start near equilibrium, e.g. from a coarser lattice)",
                          causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        self.add_real("dp", self.n_panels, 0.0, "Pa",
                      "pressure jump p_lower - p_upper on panel p = j*nc + i + 1",
                      causality=Fmi2Causality.input)
        for c, axis in enumerate("xyz"):
            self.add_real(axis, self.n_nodes, case.mesh.nodes[:, c], "m",
                          f"current {axis} coordinate of node k = j*(nc+1) + i + 1",
                          causality=Fmi2Causality.output)
        self.add_real("residual", None, 1.0, "1",
                      "R_U of the last Newton iteration (Eq. 8); 1 before the first",
                      causality=Fmi2Causality.output)
        self.add_integer("iteration", "Newton iterations done")
        self.add_integer("factorizations", "iterations that factorized a new tangent (fewer under tangent_reuse)")
        self.add_integer("n_taut", "Gauss points in the taut state")
        self.add_integer("n_wrinkled", "Gauss points in the wrinkled state")
        self.add_integer("n_slack", "Gauss points in the slack state")
        self.add_real("step_length", None, 1.0, "1",
                      "fraction of the (relaxed) Newton increment the last iteration took: below 1 "
                      "where a full step would fold an element or turn a normal too far",
                      causality=Fmi2Causality.output)
        self.add_integer("n_held", "loaded equations the last iteration held at a zero increment "
                                   "(nodes surrounded by slack material); R_U does not cover them")

    def initialize_model(self):
        from memwing.membrane import compiled_kernels

        membrane = self.case(E=self.value("E"), nu=self.value("nu"),
                             thickness=self.value("thickness"),
                             prestrain=self.value("prestrain")).membrane(
            pretension=self.value("pretension"), bending=self.value("bending_stiffness"),
            compiled=self.compiled_option(compiled_kernels, "element_compiled"))
        self.model = NewtonSolver(membrane)   # its tangent_reuse is set at every step
        start = np.stack([self.value(f"u_start_{axis}") for axis in "xyz"], axis=1)
        if start.any():
            membrane.start_from(start)
            for c, axis in enumerate("xyz"):
                self.put(axis, membrane.positions[:, c])
        self.n_taut, self.n_wrinkled, self.n_slack = (int(n) for n in membrane.counts())

    def step(self, current_time, step_size):
        dp = self.value("dp")
        solver, membrane = self.model, self.model.membrane
        if solver.iteration == 0 and not dp.any() and not membrane.u.any():
            # Unloaded and undeformed: that is the equilibrium (R_U = 0); the iteration would
            # give U = 0 and spend the prestrain, leaving the next (loaded) tangent singular.
            self.log("no load yet: iteration skipped, prestrain kept for the first loaded one")
            self.put("residual", 0.0)
            return
        prestrain = solver.first_prestrain(dp, self.value("prestrain"))
        solver.tangent_reuse = self.value("tangent_reuse")     # checked there
        residual = solver.iterate(dp, prestrain=prestrain, relaxation=self.value("relaxation"))
        self.iteration = int(solver.iteration)
        self.factorizations = int(solver.factorizations)
        self.n_held = int(solver.held)
        positions = membrane.positions
        for c, axis in enumerate("xyz"):
            self.put(axis, positions[:, c])
        self.put("residual", residual)
        self.put("step_length", solver.last_step_length)
        self.n_taut, self.n_wrinkled, self.n_slack = (int(n) for n in membrane.counts())

    def model_state(self):
        return self.model.get_state()

    def restore_model(self, state):
        self.model.set_state(state)
