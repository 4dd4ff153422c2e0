"""FMU ``MembraneStructure``: the membrane of a memwing case as an FMI 2.0 co-simulation slave.

With ``coupling`` = 1 (the default, for engines that only step and copy) a ``do_step`` that
brings pressures computed on its last shape brings the membrane into equilibrium with them,
accelerated at a constant flow (memwing.engine_coupling), and gives a new shape; with
``coupling`` = 0 (memwing's own master) one ``do_step`` is one modified Newton-Raphson
iteration (:meth:`memwing.newton.NewtonSolver.iterate`) on the case's
:class:`memwing.membrane.Membrane` with the pressure jumps ``dp`` it holds. The
first iteration uses the artificial prestrain (parameter ``prestrain``), unless the membrane
carries a real, persistent isotropic prestrain (parameter ``pretension``, eps0 of Pi2 =
eps0 E d / (q b)), which makes that device unnecessary. Outputs are the current node
positions, the residual R_U, the Gauss-point counts of the wrinkle states and, with
``coupling`` = 1, the shape counter, the interface residual and ``converged``.
"""

import numpy as np
from memwing_fmi import RAMP_TIME, BufferedSlave, Fmi2Causality, Fmi2Variability
from memwing.newton import NewtonSolver
from memwing.options import Settings, carried_by
from pythonfmu.enums import Fmi2Status

TUNABLE = ("tangent_reuse",)       # read at every step; the other options' parameters at initialization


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
        self.add_compiled_kernels("element routines and material law")
        self.register_coupling()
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

    def register_coupling(self):
        """The variables of the structure's own coupling (memwing.engine_coupling)."""
        self.coupling, self.shape_id, self.dp_shape_id, self.converged = 1, 0, -1, False
        self.add_integer("coupling", "1: the structure couples itself with the aero model (each step that brings "
                         "pressures of its last shape brings it into equilibrium with them, accelerated by "
                         "IQN-ILS at a constant flow: for engines that only step and copy); 0: one Newton "
                         "iteration per step (a master that couples the FMUs itself, as memwing's does)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        for o in carried_by("MembraneStructure"):     # the solver's options it takes (memwing.options)
            variability = Fmi2Variability.tunable if o.name in TUNABLE else Fmi2Variability.fixed
            if o.kind == "int":
                setattr(self, o.fmu[1], o.default)
                self.add_integer(o.fmu[1], o.help, causality=Fmi2Causality.parameter, variability=variability)
            else:
                self.add_real(o.fmu[1], None, o.default, o.unit or "1", o.help, causality=Fmi2Causality.parameter,
                              variability=variability)
        self.add_real("ramp_time", None, RAMP_TIME, "s", "coupling = 1 without V_used connected: the pseudo-time of "
                      "the aero model's speed ramp (its ramp_time)", causality=Fmi2Causality.parameter,
                      variability=Fmi2Variability.tunable)
        self.add_integer("dp_shape_id", "the aero model's dp_shape_id: the shape_id of the positions dp was "
                         "computed on (-1: not connected; then every other step pairs them)",
                         causality=Fmi2Causality.input)
        self.add_real("V_used", None, -1.0, "m/s", "the aero model's V_used: the speed of its last step "
                      "(-1: not connected; then the ramp is ramp_time's)", causality=Fmi2Causality.input)
        self.add_integer("shape_id", "counter of the shapes the structure gave (x, y, z): connect it to the aero "
                         "model's shape_id")
        self.add_real("interface_residual", None, 1.0, "1", "coupling = 1: |dp_aero - dp_sent|_A / |dp_aero|_A "
                      "of the last pair (1 before the first)", causality=Fmi2Causality.output)
        self.add_boolean("converged", "coupling = 1: R_U < tol and the interface residual < interface_tol "
                         "(the shape is then held)")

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
        self.engine = None
        if self.coupling not in (0, 1):
            raise ValueError(f"coupling must be 0 or 1, got {self.coupling}")
        if self.coupling:
            from memwing.engine_coupling import StructureCoupling

            settings = Settings(**{o.name: getattr(self, o.fmu[1]) if o.kind == "int" else self.value(o.fmu[1])
                                   for o in carried_by("MembraneStructure")})
            self.engine = StructureCoupling(self.model, settings)

    def step(self, current_time, step_size):
        if self.engine is not None:
            return self.couple(current_time + step_size)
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
        positions = membrane.positions
        for c, axis in enumerate("xyz"):
            self.put(axis, positions[:, c])
        self.put("residual", residual)
        self.report()

    def report(self):
        """The outputs of the membrane's state (after the positions and the residual)."""
        solver = self.model
        self.iteration = int(solver.iteration)
        self.factorizations = int(solver.factorizations)
        self.n_held = int(solver.held)
        self.put("step_length", solver.last_step_length)
        self.n_taut, self.n_wrinkled, self.n_slack = (int(n) for n in solver.membrane.counts())

    def couple(self, t_end):
        """A step of the structure's own coupling; its state is unchanged if it fails."""
        engine, before = self.engine, self.engine.get_state()
        model_before = self.model.get_state()
        engine.prestrain, engine.relaxation = self.value("prestrain"), self.value("relaxation")
        engine.ramp_time = self.value("ramp_time")
        self.model.tangent_reuse = self.value("tangent_reuse")     # checked there
        try:
            moved = engine.step(self.value("dp"), int(self.dp_shape_id), self.value("V_used"), t_end)
        except Exception:
            engine.set_state(before)
            self.model.set_state(model_before)
            raise
        if engine.pairing == 2 and before["pairing"] != 2:
            self.log(f"{self.modelName} '{self.instance_name}': dp_shape_id is not connected: every other step "
                     "pairs the pressures with their shape (connect shape_id and dp_shape_id to use every step "
                     "under a Gauss-Seidel order)", Fmi2Status.warning)
        if engine.stopped and engine.stopped != before["stopped"]:
            self.log(f"{self.modelName} '{self.instance_name}': the coupling stops at its best state: "
                     f"{engine.stopped}", Fmi2Status.warning)
        if moved:
            for c, axis in enumerate("xyz"):
                self.put(axis, self.model.membrane.positions[:, c])
            self.put("residual", engine.last.residual)
            self.report()
        self.put("interface_residual", engine.interface if np.isfinite(engine.interface) else 1.0)
        self.shape_id, self.converged = engine.shape_id, bool(engine.converged)

    def model_state(self):
        return {"membrane": self.model.get_state(),
                "coupling": None if self.engine is None else self.engine.get_state()}

    def restore_model(self, state):
        self.model.set_state(state["membrane"])
        if self.engine is not None and state["coupling"] is not None:
            self.engine.set_state(state["coupling"])
