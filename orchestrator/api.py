"""memwing's Python API: run a case through the FMUs and get its result as arrays.

    import orchestrator
    result = orchestrator.run("examples/cases/sail.toml", mesh=(16, 16), overrides={"alpha_deg": 15})
    result.CL, result.positions, result.dp, result.history
    result.write("results/my-sail")          # the files `memwing run` writes

Every option is resolved once, here: the case (a :class:`memwing.cases.Case`, a case file
or a paper case's name, with its overrides), then the solver's options
(:class:`memwing.options.Settings`: the file's ``[solver]`` table, then keyword options),
then the FMU parameters, derived from the case and the settings for whichever FMUs are
loaded.
"""

from __future__ import annotations

import time
from pathlib import Path

from memwing import cases, options
from memwing.compiled import COMPILED_FROM
from memwing.exchange import COEFFICIENTS, CouplingError
from memwing.options import Settings
from memwing.velocity_stepping import couple

from .fmu import LoadedFMU, master_parameters
from .fmu_cache import build_or_reuse
from .result import Result
from .sequencing import auto_sequence, check_sequence, start_displacement

SPEED_OF_SOUND_AIR = 340.3   # m/s at 15 deg C
GAS_DENSITY = 10.0           # kg/m3: below this the fluid is taken for air (water is 1000)
INCOMPRESSIBLE_MACH = 0.3    # where compressibility starts to matter (about 5 % in the pressures)
SLOW_COUPLING = 40           # implicit iterations above which a membrane run points to --bending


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


def open_fmu(path, case, model=None, extra=None, notes=None, time_limit=None) -> LoadedFMU:
    """Load and initialize the FMU at ``path`` with the parameters of ``case`` it has;
    the ones it lacks are named in ``notes``; ``time_limit``: the seconds each call may take
    (orchestrator.interrupt)."""
    fmu = LoadedFMU(path)
    fmu.time_limit = time_limit
    unknown = sorted(k for k in extra or {} if not fmu.has(k))
    if unknown:
        fmu.close()
        raise ValueError(f"the {fmu.model_name} FMU at {path} has no variable {', '.join(unknown)}")
    wanted = {**master_parameters(fmu), **cases.fmu_parameters(case, model or fmu.model_name), **(extra or {})}
    lacking = [k for k in wanted if not fmu.has(k)]
    if lacking and notes is not None:
        notes.append(f"the {fmu.model_name} FMU has no parameter {', '.join(lacking)}: "
                     "its own value(s) were used")
    try:
        return fmu.initialize(parameters={k: v for k, v in wanted.items() if fmu.has(k)})
    except BaseException:
        fmu.close()
        raise


def run(case_or_file, mesh=None, aero=None, *, overrides=None, aero_parameters=None, fmu_dir=None,
        progress=None, start=None, **given) -> Result:
    """Run a case through the FMUs: velocity stepping of the MembraneStructure FMU coupled
    with the aero FMU (memwing's VortexLattice, UniformPressure for the pressure-loaded
    membrane, or the FMU file ``aero``), or the aero FMU alone for a rigid analysis.

    ``case_or_file``, ``mesh``, ``overrides``: as :func:`resolve_case`; ``given``: the
    solver's options by name (memwing.options, docs/usage.md), over the case file's
    ``[solver]`` table; ``aero_parameters``: more parameters of the aero FMU by name (e.g.
    a model option of its own); ``fmu_dir``: the FMU cache (default ``~/.cache/memwing/fmus``);
    ``progress(row)``: called after every exchange; ``start``: a Result (of any lattice of
    the same planform) or displacements to start from (:func:`run_case`).
    Raises ValueError for bad input, CouplingError when the coupled solve fails.
    """
    case, solver = resolve_case(case_or_file, mesh, overrides)
    settings = options.resolve(solver, given)
    return run_levels(case_or_file, overrides, case, settings, aero, fmu_dir, progress, aero_parameters, start)


def run_levels(case_or_file, overrides, case: cases.Case, settings: Settings, aero=None,
               fmu_dir=None, progress=None, aero_parameters=None, start=None) -> Result:
    """:func:`run` with ``case`` (resolved from ``case_or_file`` and ``overrides``) and the
    settings resolved: the coarser levels of the ``sequence`` option, then ``case`` from the
    last (mesh sequencing)."""
    sequence = check_sequence(settings.sequence, aero, case_or_file)
    automatic = sequence == "auto"
    if automatic:
        own = aero is None and not isinstance(case_or_file, cases.Case) and start is None
        sequence = [coarse for coarse in (auto_sequence(case.mesh.nc, case.mesh.ns) if own else [])
                    if builds(case_or_file, coarse, overrides)]
    t0, levels, fallback = time.perf_counter(), [], None
    # The coarse levels take the compiled kernels where the finest level pays numba's cost
    # anyway (memwing.compiled.COMPILED_FROM).
    kernels = {"compiled_kernels": 1} if case.mesh.n_panels >= COMPILED_FROM else {}
    level_aero = {**kernels, **(aero_parameters or {})} if case.aero == "VortexLattice" \
        else aero_parameters      # (a compiled_kernels of the caller's own is kept)
    try:
        for coarse in sequence:
            level_case = resolve_case(case_or_file, coarse, overrides)[0]
            level = run_case(level_case, settings, None, fmu_dir, progress, level_aero, start=start,
                             structure_parameters=kernels)
            if not level.converged:
                raise CouplingError(f"mesh sequencing: the {coarse[0]}x{coarse[1]} level did not converge",
                                    level.history)
            levels.append(level)
            start = level
    except CouplingError as exc:
        if not automatic:
            exc.history = _path(levels) + exc.history
            raise
        # a sequence memwing chose itself must not cost the run: this lattice ramps from rest
        fallback = (f"mesh sequencing: the {coarse[0]}x{coarse[1]} level failed ({exc}); this lattice "
                    "ramped from rest instead")
        levels, start = [], None
    t_levels = time.perf_counter() - t0
    try:
        result = run_case(case, settings, aero, fmu_dir, progress, aero_parameters, start=start)
    except CouplingError as exc:      # its path, from the coarsest level on
        exc.history = _path(levels) + exc.history
        raise
    if sequence:
        result.time_split_s = {"sequence": t_levels, **result.time_split_s}
    if fallback:
        result.notes.insert(0, fallback)
    if levels:
        result.history = _path(levels) + result.history
        result.levels = [level.level_summary() for level in levels]
        meshes = ", ".join(level["mesh"] for level in result.levels)
        result.notes.insert(0, f"mesh sequencing: solved {meshes} first, each from the one before")
    return result


def _path(levels) -> list:
    """The finished levels' history rows, coarsest first."""
    return [row for level in levels for row in level.history]


def builds(case_or_file, mesh, overrides=None) -> bool:
    """Whether the case file gives a case on the lattice ``mesh`` (nc, ns): a planform given by
    sections needs a spanwise panel per segment, so a coarse level may have too few."""
    try:
        resolve_case(case_or_file, mesh, overrides)
    except ValueError:
        return False
    return True


def run_case(case: cases.Case, settings: Settings, aero=None, fmu_dir=None, progress=None,
             aero_parameters=None, start=None, structure_parameters=None) -> Result:
    """One lattice: :func:`run` with the case and settings resolved and no mesh sequencing.
    With ``start`` (a Result or displacements, memwing.sequencing.start_displacement) the
    structure starts from that shape and only the implicit phase runs; if that fails, the
    run ramps from the undeformed lattice instead and says so in ``notes``.
    ``structure_parameters``: more parameters of the MembraneStructure FMU by name."""
    t0 = time.perf_counter()
    if aero is not None and case.analysis == "uniform-pressure":
        raise ValueError("a uniform-pressure analysis has no aero model to swap")
    case.check_structure()
    paths = build_or_reuse(case, fmu_dir)
    aero_path = Path(aero) if aero is not None else paths[case.aero]
    if not aero_path.is_file():
        raise ValueError(f"no aero FMU at {aero_path}")
    run = _rigid if case.analysis == "rigid" else _coupled
    result = run(case, settings, paths, aero_path, aero is not None, dict(aero_parameters or {}),
                 dict(structure_parameters or {}), progress, start, t0)
    result.notes += _warnings(case, result)
    return result


def _rigid(case, settings, paths, aero_path, foreign, aero_parameters, structure_parameters, progress, start,
           t0) -> Result:
    """The aero FMU alone, once, on the undeformed lattice."""
    notes, split = [], {}
    fmu = open_fmu(aero_path, case, "VortexLattice", aero_parameters, notes, settings.fmu_time_limit)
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
    return Result(converged=True, positions=case.mesh.nodes.copy(), dp=dp, coefficients=coefficients,
                  case=case, aero_model=name, time_split_s=split, notes=notes, settings=settings,
                  aero_parameters=aero_parameters)


def _coupled(case, settings, paths, aero_path, foreign, aero_parameters, structure_parameters, progress, start,
             t0) -> Result:
    """Velocity stepping of the MembraneStructure FMU with the aero FMU (from ``start``, if
    given, with the implicit phase only)."""
    notes, split = [], {}

    def attempt(u_start):
        extra = {**settings.fmu_parameters("MembraneStructure"), **structure_parameters}
        if u_start is not None:
            extra.update({f"u_start_{axis}": u_start[:, c] for c, axis in enumerate("xyz")})
        t_load = time.perf_counter()
        structure = open_fmu(paths["MembraneStructure"], case, extra=extra, time_limit=settings.fmu_time_limit)
        try:
            fmu = open_fmu(aero_path, case, None if foreign else case.aero, aero_parameters, notes,
                           settings.fmu_time_limit)
        except BaseException:
            structure.close()
            raise
        split["build_and_load"] = split.get("build_and_load", t_load - t0) + time.perf_counter() - t_load
        try:
            coupled = couple(structure, fmu, case.V_final, settings, progress, undeformed=case.mesh.nodes,
                             ramp=u_start is None)
            return coupled, fmu.model_name
        finally:
            structure.close()
            fmu.close()

    if start is None:
        coupled, name = attempt(None)
    else:
        try:
            coupled, name = attempt(start_displacement(start, case))
            notes.append("started from a given shape: the implicit phase only")
        except CouplingError as exc:
            notes.append(f"the start shape led to no equilibrium ({exc}); ramped from the undeformed "
                         "lattice instead")
            coupled, name = attempt(None)
    split["solve"] = time.perf_counter() - t0 - split["build_and_load"]
    coupled.coefficients = {k: v for k, v in coupled.coefficients.items() if k in COEFFICIENTS}
    coupled.notes = notes + coupled.notes
    return Result.of(coupled, case=case, aero_model=name, time_split_s=split, settings=settings,
                     aero_parameters=aero_parameters)


def _warnings(case, result) -> list[str]:
    """What to watch in a result: compressibility, a slow coupling, coefficients lacking."""
    notes = []
    mach = case.V_final / SPEED_OF_SOUND_AIR
    if case.analysis != "uniform-pressure" and case.rho < GAS_DENSITY and mach > INCOMPRESSIBLE_MACH:
        notes.append(f"V_final = {case.V_final:.4g} m/s is Mach {mach:.2g} in air: the vortex lattice is "
                     f"incompressible potential flow, fair up to about Mach {INCOMPRESSIBLE_MACH:g}")
    if case.analysis == "aeroelastic" and not case.bending and result.n_implicit_iterations > SLOW_COUPLING:
        notes.append(f"{result.n_implicit_iterations} implicit iterations: the pure membrane's wrinkled "
                     "material leaves grid-scale modes to the coupling; with the film's bending stiffness "
                     "(--bending, a change of the model: docs/usage.md) they stay at 10-20 on any mesh")
    lacking = [k for k in COEFFICIENTS if k not in result.coefficients and case.analysis != "uniform-pressure"]
    if lacking:
        notes.append(f"the {result.aero_model} FMU has no output {', '.join(lacking)}: "
                     "left out of the results (loads, spanwise and chordwise profiles come from its dp)")
    return notes

