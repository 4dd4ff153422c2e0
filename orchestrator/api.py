"""memwing's Python API: run a case through the FMUs and get its result as arrays.

    import memwing
    result = memwing.run("examples/cases/sail.toml", mesh=(16, 16), alpha_deg=15)
    result.CL, result.positions, result.dp, result.history
    result.write("results/my-sail")          # the files `memwing run` writes

Every option is resolved once, here: the case (a :class:`memwing.cases.Case`, a case file
or a paper case's name, with its overrides), then the master's settings (the file's
``[solver]`` table, then keyword options), then the FMU parameters, derived from the case
by :func:`memwing.cases.fmu_parameters` for whichever FMUs are loaded.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from memwing import cases, loads
from memwing.compiled import COMPILED_FROM
from memwing.mesh import transfer
from memwing.membrane import check_tangent_reuse

from . import report
from .fmu import LoadedFMU, build_or_reuse
from .velocity_stepping import CouplingError, Settings, run as velocity_stepping

# options that set the structure FMU's parameters, not the master's Settings
STRUCTURE_OPTIONS = {"newton_relaxation": "relaxation", "tangent_reuse": "tangent_reuse"}
COEFFICIENTS = ("CL", "CDi", "CM_le")


def resolve_case(case_or_file, mesh=None, overrides=None) -> tuple[cases.Case, dict]:
    """The case and its file's ``[solver]`` table. ``case_or_file``: a Case (used as it is),
    a case file, or a paper case's name; ``mesh``: (nc, ns); ``overrides``: dotted case-file
    keys or short names (memwing.cases.SHORT_KEYS)."""
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if isinstance(case_or_file, cases.Case):
        if given or (mesh and tuple(mesh) != (case_or_file.mesh.nc, case_or_file.mesh.ns)):
            raise ValueError("a Case carries its own mesh and parameters: change it with "
                             "dataclasses.replace, or give a case file to override")
        return case_or_file, {}
    dotted = {cases.SHORT_KEYS.get(k, k): v for k, v in given.items()}
    if mesh:
        nc, ns = mesh
        dotted.update({"mesh.nc": nc, "mesh.ns": ns})
    return cases.load(case_or_file, dotted)


@dataclass(frozen=True)
class Options:
    """The master's settings and the structure FMU parameters that options set."""

    settings: Settings
    structure: dict


def resolve_options(solver: dict | None = None, **given) -> Options:
    """The file's ``[solver]`` table, overridden by ``given`` (``None`` keeps a value), checked.
    Keys: the fields of :class:`Settings` and ``newton_relaxation`` (the structure's Newton
    factor in the explicit phase, Eq. 2c, and its ``relaxation``), ``tangent_reuse``."""
    merged = {**{k: v for k, v in (solver or {}).items() if v is not None},
              **{k: v for k, v in given.items() if v is not None}}
    known = {f.name for f in fields(Settings)} | set(STRUCTURE_OPTIONS)
    unknown = sorted(set(merged) - known)
    if unknown:
        raise ValueError(f"unknown option {unknown[0]!r}; known: {', '.join(sorted(known))}")
    w = merged.pop("newton_relaxation", None)
    if w is not None:
        if not (isinstance(w, (int, float)) and math.isfinite(w) and 0.0 < w <= 1.0):
            raise ValueError(f"newton_relaxation must lie in (0, 1], got {w!r}")
        merged["explicit_newton_relaxation"] = w
    reuse = merged.pop("tangent_reuse", None)
    if reuse is not None:
        check_tangent_reuse(reuse)
    settings = Settings(**merged)
    settings.check()
    structure = {"relaxation": w, "tangent_reuse": reuse}
    return Options(settings, {k: v for k, v in structure.items() if v is not None})


def open_fmu(path, case, model=None, extra=None, notes=None) -> LoadedFMU:
    """Load and initialize the FMU at ``path`` with the parameters of ``case`` it has;
    the ones it lacks are named in ``notes``."""
    fmu = LoadedFMU(path)
    unknown = sorted(k for k in extra or {} if not fmu.has(k))
    if unknown:
        fmu.close()
        raise ValueError(f"the {fmu.model_name} FMU at {path} has no variable {', '.join(unknown)}")
    wanted = {**cases.fmu_parameters(case, model or fmu.model_name), **(extra or {})}
    lacking = [k for k in wanted if not fmu.has(k)]
    if lacking and notes is not None:
        notes.append(f"the {fmu.model_name} FMU has no parameter {', '.join(lacking)}: "
                     "its own value(s) were used")
    try:
        return fmu.initialize(parameters={k: v for k, v in wanted.items() if fmu.has(k)})
    except BaseException:
        fmu.close()
        raise


@dataclass
class Result:
    """A run's outcome: the converged (or last) shape and the aero model's own pressures
    and coefficients, with the convergence path."""

    case: cases.Case
    converged: bool
    positions: np.ndarray               # (Nn, 3) m, node positions
    dp: np.ndarray                      # (Np,) Pa, the aero FMU's panel pressure jumps
    coefficients: dict                  # the aero FMU's CL, CDi, CM_le (those it has)
    aero_model: str                     # model name of the aero FMU
    history: list = field(default_factory=list)
    n_explicit_steps: int = 0
    n_implicit_iterations: int = 0
    rollbacks: int = 0
    time_split_s: dict = field(default_factory=dict)   # build_and_load, solve, reports (s)
    solve_split_s: dict = field(default_factory=dict)  # aerodynamics, structure, exchange (s)
    notes: list = field(default_factory=list)
    options: Options | None = None
    aero_parameters: dict = field(default_factory=dict)   # the aero FMU's own options set by name
    levels: list = field(default_factory=list)   # the coarser lattices of mesh sequencing (level_summary)

    CL = property(lambda self: self.coefficients.get("CL"))
    CDi = property(lambda self: self.coefficients.get("CDi"))
    CM_le = property(lambda self: self.coefficients.get("CM_le"))

    @property
    def displacement(self) -> np.ndarray:
        return self.positions - self.case.mesh.nodes

    @cached_property
    def gauss(self):
        """Stresses and wrinkle states at the Gauss points (membrane analyses only)."""
        if self.case.analysis == "rigid":
            return None
        membrane = self.case.membrane()
        membrane.u = self.displacement
        return membrane.gauss_state()

    def spanwise(self) -> dict:
        """The spanwise load distribution from the aero model's pressures (memwing.loads)."""
        c = self.case
        return loads.spanwise(self.positions, c.mesh.nc, c.mesh.ns, self.dp, c.alpha, c.q, c.c_ref)

    def relaxed_wake(self):
        """The force-free wake lines (ns+1, n+1, 3) of memwing's VortexLattice at the final
        shape, when the run relaxed its wake (the ``wake_sweeps`` option); else None. The
        FMU does not output its wake: the library's lattice recomputes it with the same
        options (its dp agrees with the FMU's to the interface tolerance)."""
        from memwing.vortex_lattice import WAKE_DEFAULTS, VortexLattice

        if self.aero_model != "VortexLattice" or not self.aero_parameters.get("wake_sweeps"):
            return None
        c = self.case
        options = {k: type(v)(self.aero_parameters.get(k, v)) for k, v in WAKE_DEFAULTS.items()}
        lattice = VortexLattice(c.mesh.nc, c.mesh.ns, wake="relaxed", **options)
        return lattice.solve(self.positions, c.V_final, c.alpha, c.rho, S_ref=c.S_ref, c_ref=c.c_ref).wake

    def level_summary(self) -> dict:
        """This run as a coarser level of mesh sequencing: its mesh, counts, coefficients, time."""
        c = self.case
        return {"mesh": f"{c.mesh.nc}x{c.mesh.ns}", "converged": self.converged,
                "n_explicit_steps": self.n_explicit_steps, "n_implicit_iterations": self.n_implicit_iterations,
                "rollbacks": self.rollbacks, **{k: self.coefficients.get(k) for k in COEFFICIENTS},
                "wall_time_s": sum(self.time_split_s.values()), "time_split_s": self.time_split_s,
                "solve_split_s": self.solve_split_s}

    def summary(self) -> dict:
        """What results.json holds (docs/usage.md lists every key)."""
        c, last = self.case, (self.history[-1] if self.history else {})
        data = {
            "case": c.name, "analysis": c.analysis, "mesh": f"{c.mesh.nc}x{c.mesh.ns}",
            "aero_model": self.aero_model, "Pi1": c.Pi1, "Pi2": c.Pi2, "alpha_deg": c.alpha_deg, "nu": c.nu,
            **{k: self.coefficients.get(k) for k in COEFFICIENTS},
            "converged": self.converged, "n_explicit_steps": self.n_explicit_steps,
            "n_implicit_iterations": self.n_implicit_iterations,
            "residual_history": [row["R_U"] for row in self.history if not row["event"]],
            "krylov_iterations": [row["krylov_iterations"] for row in self.history
                                  if not row["event"] and row.get("krylov_iterations")],
            **{k: last.get(k) for k in ("n_taut", "n_wrinkled", "n_slack")},
            "wall_time_s": sum(self.time_split_s.values()), "time_split_s": self.time_split_s,
            "solve_split_s": self.solve_split_s,
            "V_final": c.V_final, "q": c.q, "S_ref": c.S_ref, "c_ref": c.c_ref, "span": c.span,
            "E": c.E, "thickness": c.thickness, "rho": c.rho, "pretension": c.pretension,
            "bending_stiffness": c.bending_stiffness,
            "boundary_conditions": c.notes, "supports": c.constraints, "rollbacks": self.rollbacks,
            "notes": self.notes, "max_camber_z_over_c": float(np.abs(self.displacement[:, 2]).max() / c.c_ref),
            "levels": self.levels,
        }
        if self.options is not None:
            s = self.options.settings
            data["acceleration"] = {"method": s.acceleration, "omega": s.omega}
            data["structure_options"] = self.options.structure
        if c.analysis == "uniform-pressure":
            centre = int(c.mesh.node(c.mesh.nc // 2, c.mesh.ns // 2))
            data["w_centre_over_c"] = float(self.displacement[centre, 2] / c.c_ref)
            data["k"] = data["w_centre_over_c"] * c.Pi1       # w/c = k / Pi1 (Fig. 4a)
        return data

    def write(self, out) -> Path:
        """Write the result files into the folder ``out`` as one set (report.ResultSet)."""
        results = report.ResultSet(out)
        try:
            self.write_files(results.path)
            results.publish()
        except BaseException:
            results.discard()
            raise
        return Path(out)

    def write_files(self, folder: Path) -> None:
        """The files of docs/usage.md into ``folder``: results.json, loads.csv, shape.vtu and,
        as the analysis has them, history.csv, spanwise.csv and the figures."""
        t0 = time.perf_counter()
        c, folder = self.case, Path(folder)
        title = (f"{c.name}, {c.mesh.nc}x{c.mesh.ns}, Pi1 = {c.Pi1:g}, alpha = {c.alpha_deg:g} deg, "
                 f"nu = {c.nu:g}" + (f", {self.aero_model}" if self.aero_model not in ("VortexLattice", "UniformPressure") else ""))
        report.write_loads(folder / "loads.csv", c, self.positions, self.dp)
        if self.gauss is not None:
            report.write_vtu(folder / "shape.vtu", c, self.positions, self.gauss, self.dp)
        if self.history:
            report.write_history(folder / "history.csv", self.history)
            report.draw(report.figure_convergence, folder / "convergence.png", self.history,
                        "convergence path: " + title)
        if c.analysis != "uniform-pressure":
            span = self.spanwise()
            report.write_csv(folder / "spanwise.csv", list(span), np.column_stack(list(span.values())).tolist())
            stations = (0.1, 0.3, 0.5, 0.7, 0.9)
            report.draw(report.figure_chordwise, folder / "chordwise_loading.png", c, self.positions, self.dp,
                        stations, "chordwise loading: " + title)
        wake = self.relaxed_wake()
        if wake is not None:
            report.write_wake_vtu(folder / "wake.vtu", wake)
        if self.gauss is not None:
            report.draw(report.figure_stresses, folder / "stresses.png", c, self.gauss, "principal stresses: " + title)
            report.draw(report.figure_shape, folder / "shape.png", c, self.positions, "equilibrium shape: " + title)
            if c.analysis == "aeroelastic":
                report.draw(report.figure_sections, folder / "sections.png", c, self.positions,
                            (0.1, 0.3, 0.5, 0.7, 0.9), "cross sections: " + title)
        report.wait_figures()
        self.time_split_s["reports"] = time.perf_counter() - t0
        report.write_json(folder / "results.json", self.summary())


def run(case_or_file, mesh=None, aero=None, *, overrides=None, aero_parameters=None, fmu_dir=None,
        progress=None, sequence="auto", start=None, **options) -> Result:
    """Run a case through the FMUs: velocity stepping of the MembraneStructure FMU coupled
    with the aero FMU (memwing's VortexLattice, UniformPressure for the pressure-loaded
    membrane, or the FMU file ``aero``), or the aero FMU alone for a rigid analysis.

    ``case_or_file``, ``mesh``, ``overrides``: as :func:`resolve_case`; ``options``: the
    master's settings (:func:`resolve_options`); ``aero_parameters``: more parameters of
    the aero FMU by name (e.g. a model option of its own); ``fmu_dir``: the FMU cache
    (default ``~/.cache/memwing/fmus``); ``progress(row)``: called after every exchange.
    ``start``: a Result (of any lattice of the same planform) or displacements to start
    from (:func:`run_case`); ``sequence``: coarser meshes (nc, ns) solved first, each
    starting from the one before, the last giving the start of this one (mesh sequencing);
    "auto" (default): :func:`auto_sequence` for a case file or name with memwing's own aero
    FMUs (less the levels the file cannot make: too few spanwise panels for its sections),
    none otherwise; "none" or []: no coarser meshes.
    Raises ValueError for bad input, CouplingError when the coupled solve fails.
    """
    case, solver = resolve_case(case_or_file, mesh, overrides)
    return run_levels(case_or_file, overrides, case, resolve_options(solver, **options), sequence, aero,
                      fmu_dir, progress, aero_parameters, start)


def run_levels(case_or_file, overrides, case: cases.Case, options: Options, sequence="auto", aero=None,
               fmu_dir=None, progress=None, aero_parameters=None, start=None) -> Result:
    """:func:`run` with ``case`` (resolved from ``case_or_file`` and ``overrides``) and the
    options resolved: the coarser levels of ``sequence``, then ``case`` from the last."""
    sequence = check_sequence(sequence, aero, case_or_file)
    automatic = sequence == "auto"
    if automatic:
        own = aero is None and not isinstance(case_or_file, cases.Case) and start is None
        sequence = [coarse for coarse in (auto_sequence(case.mesh.nc, case.mesh.ns) if own else [])
                    if builds(case_or_file, coarse, overrides)]
    t0, levels, fallback = time.perf_counter(), [], None

    def path():        # the finished levels' history rows, coarsest first
        return [row for level in levels for row in level.history]

    # The coarse levels take the compiled kernels where the finest level pays numba's cost
    # anyway (memwing.compiled.COMPILED_FROM): the 12 x 12 level of the 24 x 24 sail took
    # 1.2-1.3 s against 1.4-1.8 s in NumPy.
    kernels = {"compiled_kernels": 1} if case.mesh.n_panels >= COMPILED_FROM else {}
    level_options = replace(options, structure={**kernels, **options.structure})
    level_aero = {**kernels, **(aero_parameters or {})} if case.aero == "VortexLattice" \
        else aero_parameters      # (a compiled_kernels of the caller's own is kept)
    try:
        for coarse in sequence:
            level_case = resolve_case(case_or_file, coarse, overrides)[0]
            level = run_case(level_case, level_options, None, fmu_dir, progress, level_aero, start=start)
            if not level.converged:
                raise CouplingError(f"mesh sequencing: the {coarse[0]}x{coarse[1]} level did not converge",
                                    level.history)
            levels.append(level)
            start = level
    except CouplingError as exc:
        if not automatic:
            exc.history = path() + exc.history
            raise
        # a sequence memwing chose itself must not cost the run: this lattice ramps from rest
        fallback = (f"mesh sequencing: the {coarse[0]}x{coarse[1]} level failed ({exc}); this lattice "
                    "ramped from rest instead")
        levels, start = [], None
    t_levels = time.perf_counter() - t0
    try:
        result = run_case(case, options, aero, fmu_dir, progress, aero_parameters, start=start)
    except CouplingError as exc:      # its path, from the coarsest level on
        exc.history = path() + exc.history
        raise
    if sequence:
        result.time_split_s = {"sequence": t_levels, **result.time_split_s}
    if fallback:
        result.notes.insert(0, fallback)
    if levels:
        result.history = path() + result.history
        result.levels = [level.level_summary() for level in levels]
        meshes = ", ".join(level["mesh"] for level in result.levels)
        result.notes.insert(0, f"mesh sequencing: solved {meshes} first, each from the one before")
    return result


SEQUENCE_ABOVE = 256      # panels: finer lattices are sequenced by default. Measured (whole runs, the
                          # FMUs built; from rest -> sequenced): the sail 32x32 37.7 -> 20.6 s, 24x24
                          # 10.6 -> 8.7 s, at alpha 10 44.2 -> 12.7 s, Pi1 8 24.7 -> 19.3 s, 20x20 10.6 ->
                          # 9.1 s; the rectangular wing 24x24 11.6 -> 9.0 s (Pi1 5: 15.1 -> 16.0 s); at
                          # 16x16 and 12x12 about even (sail 7.5 -> 7.7 s, 6.7 -> 7.1 s)
SEQUENCE_COARSEST = 256   # panels: the coarsest level of an automatic sequence has at most this many
SEQUENCE_MIN_SIDE = 4     # panels: no automatic level has fewer along a side (a chord of one or two
                          # panels is no lattice to start a wing from)
SPEED_OF_SOUND_AIR = 340.3   # m/s at 15 deg C
GAS_DENSITY = 10.0           # kg/m3: below this the fluid is taken for air (water is 1000)
INCOMPRESSIBLE_MACH = 0.3    # where compressibility starts to matter (about 5 % in the pressures)
SLOW_COUPLING = 40        # implicit iterations above which a membrane run points to --bending (the robustness
                          # matrix: 12-33 up to 24x24, 53-115 from 32x32 on; 10-17 with bending)


def builds(case_or_file, mesh, overrides=None) -> bool:
    """Whether the case file gives a case on the lattice ``mesh`` (nc, ns): a planform given by
    sections needs a spanwise panel per segment, so a coarse level may have too few."""
    try:
        resolve_case(case_or_file, mesh, overrides)
    except ValueError:
        return False
    return True


def sequence_meshes(sequence):
    """A ``sequence`` option as :func:`run_levels` uses it: "auto", or the coarser meshes as a
    list of (nc, ns); "none" and None are []. ValueError naming anything else."""
    if sequence is None or isinstance(sequence, str) and sequence in ("auto", "none"):
        return "auto" if sequence == "auto" else []
    if isinstance(sequence, str) or not hasattr(sequence, "__iter__"):
        raise ValueError(f"sequence must be 'auto', 'none' or a list of meshes (nc, ns), got {sequence!r}")
    meshes = []
    for m in sequence:
        pair = tuple(m) if hasattr(m, "__iter__") and not isinstance(m, str) else (m,)
        if len(pair) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1
                                     for v in pair):
            raise ValueError(f"a mesh of the sequence must be two positive integers (nc, ns), got {m!r}")
        meshes.append((int(pair[0]), int(pair[1])))
    return meshes


def check_sequence(sequence, aero=None, case_or_file=None):
    """``sequence`` as :func:`sequence_meshes` makes it; ValueError if it is no sequence
    option, or if coarser meshes are asked for where they cannot be made: with an aero FMU
    file (built for one lattice) or a Case object (no case to remesh)."""
    sequence = sequence_meshes(sequence)
    if sequence != "auto" and len(sequence) and (aero is not None or isinstance(case_or_file, cases.Case)):
        raise ValueError("mesh sequencing needs a case file or name (to make the coarser lattices) and "
                         "memwing's own aero FMUs (an aero FMU file is built for one lattice)")
    return sequence


def auto_sequence(nc: int, ns: int) -> list[tuple[int, int]]:
    """The coarser lattices solved first for an nc x ns one: none up to SEQUENCE_ABOVE
    panels, else successive halvings (rounded up) down to the first of at most
    SEQUENCE_COARSEST panels, coarsest first (48x48: 12x12, 24x24), and none with a side
    below SEQUENCE_MIN_SIDE panels (8x200: 4x100)."""
    if nc * ns <= SEQUENCE_ABOVE:
        return []
    levels = [(nc, ns)]
    while levels[-1][0] * levels[-1][1] > SEQUENCE_COARSEST:
        a, b = (-(-side // 2) for side in levels[-1])
        if min(a, b) < SEQUENCE_MIN_SIDE:
            break
        levels.append((a, b))
    return levels[:0:-1]


def start_displacement(start, case: cases.Case) -> np.ndarray:
    """Displacements (Nn, 3) on ``case``'s lattice from ``start``: a Result (carried over
    from its lattice by memwing.mesh.transfer when that differs) or an array."""
    if isinstance(start, Result):
        if start.case.mesh.nodes.shape == case.mesh.nodes.shape and np.array_equal(start.case.mesh.nodes, case.mesh.nodes):
            return start.displacement
        return transfer(start.case.mesh, start.displacement, case.mesh)
    u = np.asarray(start, dtype=float)
    if u.shape != (case.mesh.n_nodes, 3) or not np.all(np.isfinite(u)):
        raise ValueError(f"a start shape must be finite displacements of shape ({case.mesh.n_nodes}, 3), "
                         f"got {u.shape}")
    return u


def run_case(case: cases.Case, options: Options, aero=None, fmu_dir=None, progress=None,
             aero_parameters=None, start=None) -> Result:
    """:func:`run` with the case and options resolved. With ``start`` (a Result or
    displacements, :func:`start_displacement`) the structure starts from that shape and
    only the implicit phase runs; if that fails, the run ramps from the undeformed lattice
    instead and says so in ``notes``."""
    t0 = time.perf_counter()
    if aero is not None and case.analysis == "uniform-pressure":
        raise ValueError("a uniform-pressure analysis has no aero model to swap")
    case.check_structure()
    paths = build_or_reuse(case, fmu_dir)
    aero_path = Path(aero) if aero is not None else paths[case.aero]
    if not aero_path.is_file():
        raise ValueError(f"no aero FMU at {aero_path}")
    notes, split = [], {}
    if case.analysis == "rigid":
        fmu = open_fmu(aero_path, case, "VortexLattice", aero_parameters, notes)
        split["build_and_load"] = time.perf_counter() - t0
        try:
            for axis, values in zip("xyz", case.mesh.nodes.T):
                fmu.set(axis, values)
            fmu.set("V_inf", case.V_final)
            fmu.step(0.0, 1.0)
            dp = fmu.get("dp")
            coefficients = {k: fmu.get(k) for k in COEFFICIENTS if k in fmu.variables}
            name = fmu.model_name
        finally:
            fmu.close()
        split["solve"] = time.perf_counter() - t0 - split["build_and_load"]
        result = Result(case, True, case.mesh.nodes.copy(), dp, coefficients, name,
                        time_split_s=split, notes=notes, options=options,
                        aero_parameters=dict(aero_parameters or {}))
    else:
        def coupled(u_start, settings):
            extra = dict(options.structure)
            if u_start is not None:
                extra.update({f"u_start_{axis}": u_start[:, c] for c, axis in enumerate("xyz")})
            t_load = time.perf_counter()
            structure = open_fmu(paths["MembraneStructure"], case, extra=extra)
            try:
                fmu = open_fmu(aero_path, case, None if aero is not None else case.aero, aero_parameters, notes)
            except BaseException:
                structure.close()
                raise
            split["build_and_load"] = split.get("build_and_load", t_load - t0) + time.perf_counter() - t_load
            try:
                return velocity_stepping(structure, fmu, case.V_final, settings, progress,
                                         undeformed=case.mesh.nodes), fmu.model_name
            finally:
                structure.close()
                fmu.close()

        if start is None:
            run_result, name = coupled(None, options.settings)
        else:
            try:
                run_result, name = coupled(start_displacement(start, case), replace(options.settings, ramp=False))
                notes.append("started from a given shape: the implicit phase only")
            except CouplingError as exc:
                notes.append(f"the start shape led to no equilibrium ({exc}); ramped from the undeformed "
                             "lattice instead")
                run_result, name = coupled(None, options.settings)
        t = run_result.timings
        split["solve"] = time.perf_counter() - t0 - split["build_and_load"]
        coefficients = {k: v for k, v in run_result.coefficients.items() if k in COEFFICIENTS}
        result = Result(case, run_result.converged, run_result.positions, run_result.dp, coefficients, name,
                        run_result.history, run_result.n_explicit_steps, run_result.n_implicit_iterations,
                        run_result.rollbacks, split, {"aerodynamics": t.aerodynamics, "structure": t.structure,
                                                      "exchange": t.exchange}, notes + run_result.notes, options,
                        dict(aero_parameters or {}))
    mach = case.V_final / SPEED_OF_SOUND_AIR
    if case.analysis != "uniform-pressure" and case.rho < GAS_DENSITY and mach > INCOMPRESSIBLE_MACH:
        result.notes.append(f"V_final = {case.V_final:.4g} m/s is Mach {mach:.2g} in air: the vortex lattice is "
                            f"incompressible potential flow, fair up to about Mach {INCOMPRESSIBLE_MACH:g}")
    if case.analysis == "aeroelastic" and not case.bending and result.n_implicit_iterations > SLOW_COUPLING:
        result.notes.append(f"{result.n_implicit_iterations} implicit iterations: the pure membrane's wrinkled "
                            "material leaves grid-scale modes to the coupling; with the film's bending stiffness "
                            "(--bending, a change of the model: docs/usage.md) they stay at 10-20 on any mesh")
    lacking = [k for k in COEFFICIENTS if k not in result.coefficients and case.analysis != "uniform-pressure"]
    if lacking:
        result.notes.append(f"the {result.aero_model} FMU has no output {', '.join(lacking)}: "
                            "left out of the results (loads, spanwise and chordwise profiles come from its dp)")
    return result

