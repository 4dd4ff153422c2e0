"""FMU ``VortexLattice``: the vortex lattice of a memwing case as an FMI 2.0 co-simulation slave.

One ``do_step`` = one lattice solve at the node positions and the speed it holds
(``V_inf``, ramped over ``ramp_time`` when that is > 0). Outputs are the panel pressure
jumps and the coefficients CL, CDi and CM_le.

``wake_sweeps`` > 0 relaxes the trailing legs into a force-free wake in every solve that
factorizes (memwing.vortex_lattice, "Force-free wake"; docs/wake.md), with the parameters
``wake_panels``, ``wake_length``, ``wake_tolerance`` and ``wake_core``; 0 (the default) is
the fixed free-stream wake, exactly as without these parameters. The reuse solves of
``refactor_interval`` > 1 keep the wake of their factorization (moved with the trailing
edge), which is part of the FMU state with the LU.

The exact solves (``refactor_interval`` = 1) of a fixed wake solve the system at the current
shape by GMRES preconditioned by the last LU, factorizing (in single precision, then GMRES on
that LU) only for the first solve and when GMRES needs more than ``krylov_max_iterations``
(0: factorize at every exact solve, in double), GMRES starting one preconditioned step from
the last solve's circulations scaled to the speed; ``krylov_iterations`` and ``factorizations``
report what each solve did. Which of these a step does is the library's choice
(memwing.vortex_lattice.choose_method, from ``refactor_interval``, ``krylov_max_iterations``,
the stored LU and the solves it has served).
"""

import warnings

from memwing_fmi import AeroSlave, Fmi2Causality, Fmi2Variability
from pythonfmu.enums import Fmi2Status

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
        self.krylov_max_iterations = 30
        self.add_integer("krylov_max_iterations",
                         "exact solves: GMRES iterations preconditioned by the last LU before the "
                         "system is factorized instead (0 = factorize at every exact solve)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        self.krylov_iterations = self.factorizations = 0
        self.add_integer("krylov_iterations", "GMRES iterations of the last solve, on the last LU and on "
                         "its own (0: a direct or reuse solve, or a GMRES start already within the "
                         "tolerance)", causality=Fmi2Causality.output)
        self.add_integer("factorizations", "LU factorizations of the influence matrix so far",
                         causality=Fmi2Causality.output)
        self.add_integer("refactor_interval",
                         "solve at the current shape every this many solves (1: every solve, exact, "
                         "by GMRES on the last LU; more: by a new LU) and reuse the last LU in between",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        self.add_compiled_kernels("Biot-Savart kernels")
        # the force-free wake (memwing.vortex_lattice.WAKE_DEFAULTS but wake_sweeps: 0 keeps
        # the fixed free-stream wake of earlier builds)
        from memwing.vortex_lattice import WAKE_DEFAULTS

        fixed = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        self.wake_sweeps = 0
        self.add_integer("wake_sweeps", "force-free wake: at most this many relaxation sweeps per "
                         "factorizing solve (0 = the fixed free-stream wake)", **fixed)
        self.wake_panels = WAKE_DEFAULTS["wake_panels"]
        self.add_integer("wake_panels", "force-free wake: straight segments per wake line, the "
                         "first as long as the trailing-edge panels, then growing", **fixed)
        self.add_real("wake_length", None, WAKE_DEFAULTS["wake_length"], "1",
                      "force-free wake: length of the relaxed wake lines behind the trailing edge "
                      "in reference chords c_ref (then semi-infinite along the free stream)", **fixed)
        self.add_real("wake_tolerance", None, WAKE_DEFAULTS["wake_tolerance"], "rad",
                      "force-free wake: the sweeps stop when no wake segment is further than this "
                      "from the local velocity", display_unit="deg", **fixed)
        self.add_real("wake_core", None, WAKE_DEFAULTS["wake_core"], "1",
                      "force-free wake: vortex core radius of the velocity at the wake nodes, in "
                      "mean spacings of the trailing-edge nodes", **fixed)
        self.add_real("wake_residual", None, 0.0, "rad",
                      "force-free wake: largest angle between a wake segment and the local velocity "
                      "in the last solve's wake (0 for the fixed wake)", display_unit="deg", **out)

    def initialize_model(self):
        from memwing.biot_savart import compiled_kernels
        from memwing.vortex_lattice import VortexLattice as Lattice, check_angle

        check_angle(self.value("alpha"))
        case = self.case()
        if self.wake_sweeps < 0:
            raise ValueError(f"wake_sweeps must be >= 0, got {self.wake_sweeps}")
        compiled = self.compiled_option(compiled_kernels, "biot_savart_compiled")
        # a new lattice: no LU yet, and no last solve's gamma / V_used to start GMRES from
        self.factorization = self.gamma_per_speed = None
        self.solves_on_factorization = 0
        wake = {} if self.wake_sweeps == 0 else dict(   # none: exactly the lattice of earlier builds
            wake="relaxed", wake_sweeps=self.wake_sweeps, wake_panels=self.wake_panels,
            wake_length=self.value("wake_length"), wake_tolerance=self.value("wake_tolerance"),
            wake_core=self.value("wake_core"))
        self.model = Lattice(self.nc, self.ns, compiled=compiled, **wake)
        # moments about the case's point (default the undeformed root leading edge),
        # whatever the deformation
        self.moment_point = (self.model.reference(self.model.grid(case.mesh.nodes))["moment_point"]
                             if case.moment_point is None else case.moment_point)

    def step(self, current_time, step_size):
        from memwing.vortex_lattice import WakeNotConverged, choose_method

        prepare = self.refactor_interval > 1 and 24 * self.n_panels**2 <= VELOCITY_MATRIX_BYTES
        # reuse with a relaxed wake reuses the stored LU's wake too (moved with the trailing edge)
        method = choose_method(self.factorization, self.model.relaxed,
                               refactor_interval=self.refactor_interval,
                               solves_on_factorization=self.solves_on_factorization,
                               krylov_max_iterations=self.krylov_max_iterations, prepare_reuse=prepare)
        V = self.speed(current_time, step_size)
        if V == 0 or self.no_shape_yet():          # no flow, or no shape yet: no load, no solve
            for name in ("dp", "CL", "CDi", "CM_le", "wake_residual"):
                self.put(name, 0.0)
            self._solved = None
            return
        start = method == "krylov" and self.gamma_per_speed is not None   # (only GMRES uses it)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", WakeNotConverged)
            result = self.model.solve(self.positions(), V,
                                      alpha=self.value("alpha"), rho=self.value("rho"),
                                      S_ref=self.value("S_ref"), c_ref=self.value("c_ref"),
                                      moment_point=self.moment_point, factorization=self.factorization,
                                      method=method, prepare_reuse=prepare,
                                      # (a limit of 0 chose no krylov solve)
                                      krylov_max_iterations=max(1, self.krylov_max_iterations),
                                      guess=V * self.gamma_per_speed if start else None)
        for w in caught:   # a wake that did not converge goes to the FMU log; others as before
            if issubclass(w.category, WakeNotConverged):
                self.log(f"{self.modelName} '{self.instance_name}' at t = {current_time:g}: {w.message}",
                         Fmi2Status.warning)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
        self.put("dp", result.dp)
        for name in ("CL", "CDi", "CM_le"):
            self.put(name, getattr(result, name))
        self.put("wake_residual", result.wake_residual or 0.0)
        self._solved = result, V

    def commit(self):
        # the LU, the counters and the start of the next GMRES, once the outputs are finite
        super().commit()
        if self._solved is None:
            return
        result, V = self._solved
        self.factorization = result.factorization
        self.gamma_per_speed = result.gamma / V
        self.solves_on_factorization = 1 if result.factorized else self.solves_on_factorization + 1
        self.factorizations += int(result.factorized)
        self.krylov_iterations = result.krylov_iterations

    def model_state(self):
        # the factorization and gamma are values (never changed in place): shared, not copied
        return {"factorization": None if self.factorization is None else self.factorization.to_dict(),
                "solves": self.solves_on_factorization, "gamma_per_speed": self.gamma_per_speed}

    def restore_model(self, state):
        from memwing.vortex_lattice import Factorization

        f = state.get("factorization")
        self.factorization = None if f is None else Factorization.from_dict(f)
        self.solves_on_factorization = int(state["solves"])
        self.gamma_per_speed = state.get("gamma_per_speed")
