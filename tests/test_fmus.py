"""The memwing FMUs, built into a temporary folder and driven from fmpy's FMU2Slave."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from orchestrator import fmu as driver  # noqa: E402
from orchestrator.fmu import FMUStepError, LoadedFMU  # noqa: E402
from memwing import cases, membrane  # noqa: E402
from memwing.newton import NewtonSolver  # noqa: E402

from fmpy import validation as fmpy_validation  # noqa: E402

MESHES = {"square": (6, 6), "elliptic": (4, 6), "rectangular": (4, 4), "sail": (10, 10)}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """name of case -> {model name: path of the built FMU}."""
    root = tmp_path_factory.mktemp("fmus")
    return {case: build_fmus.build(cases.get(case, nc=nc, ns=ns), root / case) for case, (nc, ns) in MESHES.items()}


@pytest.fixture
def instances():
    """Open an FMU to drive as memwing's master does (driver.master_parameters, unless a
    test sets them)."""
    opened = []

    def open_(path, **kw):
        fmu = LoadedFMU(path, **kw)
        opened.append(fmu)
        initialize = fmu.initialize
        fmu.initialize = lambda start_time=0.0, parameters=None: initialize(
            start_time, {**driver.master_parameters(fmu), **(parameters or {})})
        return fmu

    yield open_
    for fmu in opened:
        fmu.close()


def errors(fmu):
    return [text for status, text in fmu.messages if status >= 2]


# ------------------------------------------------------------------ model descriptions
@pytest.mark.parametrize("case", sorted(MESHES))
def test_fmpy_validate_reports_no_problems(built, case):
    for name, path in built[case].items():
        assert fmpy_validation.validate_fmu(str(path)) == [], (case, name)


def test_model_description_follows_the_contract(built):
    from fmpy import read_model_description

    nc, ns = MESHES["sail"]
    case = cases.get("sail", nc=nc, ns=ns)
    n_nodes, n_panels = (nc + 1) * (ns + 1), nc * ns
    md = {name: read_model_description(str(path)) for name, path in built["sail"].items()}
    assert {name: d.modelName for name, d in md.items()} == {n: n for n in md}
    assert md["MembraneStructure"].coSimulation.canGetAndSetFMUstate
    assert md["VortexLattice"].coSimulation.canSerializeFMUstate
    var = {name: {v.name: v for v in d.modelVariables} for name, d in md.items()}
    s, a, u = var["MembraneStructure"], var["VortexLattice"], var["UniformPressure"]
    for v in (s, a, u):
        assert v["nc"].type == "Integer" and int(v["nc"].start) == nc and v["nc"].causality == "parameter"
        assert int(v["ns"].start) == ns
    # arrays: 1-based structured names, in index order, with units
    assert [s[f"x[{k}]"].causality for k in (1, n_nodes)] == ["output", "output"]
    assert f"x[{n_nodes + 1}]" not in s and "x[0]" not in s
    assert s[f"dp[{n_panels}]"].causality == "input" and s["dp[1]"].unit == "Pa"
    assert a[f"z[{n_nodes}]"].causality == "input" and a["z[1]"].unit == "m"
    assert a[f"dp[{n_panels}]"].causality == "output" and u[f"dp[{n_panels}]"].causality == "output"
    assert all(v.initial == "exact" for d in var.values() for v in d.values() if v.causality == "output")
    # start values from the case
    assert float(s["E"].start) == case.E and s["E"].unit == "Pa"
    assert float(s["thickness"].start) == case.thickness
    assert float(s["prestrain"].start) == case.prestrain
    assert float(s["relaxation"].start) == 1.0 and s["step_length"].causality == "output"
    assert float(s["tangent_reuse"].start) == 1e-5 and s["factorizations"].type == "Integer"
    assert float(a["alpha"].start) == pytest.approx(case.alpha, rel=1e-15)
    assert a["alpha"].unit == "rad" and a["alpha"].displayUnit == "deg"
    assert float(a["V_inf"].start) == pytest.approx(case.V_final, rel=1e-15)
    assert float(a["S_ref"].start) == case.S_ref and float(a["rho"].start) == case.rho
    assert float(s[f"y[{n_nodes}]"].start) == case.mesh.nodes[-1, 1]
    for c, axis in enumerate("xyz"):   # every start value of the arrays (one get_real each at build)
        for v in (s, a):               # (written to 16 digits)
            starts = [float(v[f"{axis}[{k + 1}]"].start) for k in range(n_nodes)]
            assert starts == pytest.approx(case.mesh.nodes[:, c].tolist(), rel=1e-15, abs=1e-300)
    for name in ("residual", "n_taut", "n_wrinkled", "n_slack", "CL", "CDi", "CM_le"):
        assert name in s or name in a, name
    assert all(v.description for d in var.values() for v in d.values())


# ------------------------------------------------------------------ physics through FMI
def library_lattice(case):
    if hasattr(case, "lattice"):
        return case.lattice()
    from memwing.vortex_lattice import VortexLattice

    return VortexLattice(case.mesh.nc, case.mesh.ns)


def centre(case):
    return int(case.mesh.node(case.mesh.nc // 2, case.mesh.ns // 2))


N_STEPS = 10   # load steps of the FMU-driven square, as in NewtonSolver.load_stepping


def run_uniform_load_stepping(S, A, case, tol=1e-10, max_iterations=50):
    """Drive the pair exactly as memwing.newton.NewtonSolver.load_stepping applies the pressure."""
    t = 0.0
    for step in range(1, N_STEPS + 1):
        A.set("p", case.q * step / N_STEPS)
        for _ in range(max_iterations if step == N_STEPS else 1):
            driver.gauss_seidel_step(S, A, t, 1.0)
            t += 1.0
            if step == N_STEPS and S.get("residual") < tol:
                break
    return t


def test_uniform_pressure_with_membrane_reproduces_library_square(built, instances):
    nc, ns = MESHES["square"]
    case = cases.get("square", nc=nc, ns=ns)
    m = case.membrane()
    history = NewtonSolver(m).load_stepping(np.full(case.mesh.n_panels, case.q), n_steps=N_STEPS,
                                            prestrain=case.prestrain)
    S = instances(built["square"]["MembraneStructure"]).initialize(parameters={"tangent_reuse": 0.0})
    A = instances(built["square"]["UniformPressure"]).initialize(parameters={"V_ref": 0.0})
    run_uniform_load_stepping(S, A, case)
    k = centre(case)
    w_lib = m.positions[k, 2]
    assert w_lib > 0.01
    assert abs(S.get("z")[k] - w_lib) <= 1e-8
    assert S.get_integer("iteration") == len(history.residual)
    assert (S.get_integer("n_taut"), S.get_integer("n_wrinkled"), S.get_integer("n_slack")) == m.counts()
    assert not errors(S) and not errors(A)


def test_uniform_pressure_scales_with_speed_and_ramps(built, instances):
    A = instances(built["square"]["UniformPressure"]).initialize(
        parameters={"p": 200.0, "V_ref": 10.0, "ramp_time": 4.0})
    A.set("V_inf", 20.0)
    A.step(0.0, 1.0)                   # ends at t = 1: V = 20 * 1/4 = 5
    assert A.get("V_used") == 5.0
    np.testing.assert_array_equal(A.get("dp"), 200.0 * 0.25)
    A.step(1.0, 7.0)                   # ends at t = 8 > ramp_time: V = 20
    assert A.get("V_used") == 20.0
    np.testing.assert_array_equal(A.get("dp"), 800.0)


def test_vortex_lattice_on_flat_sail_matches_library(built, instances):
    nc, ns = MESHES["sail"]
    case = cases.get("sail", nc=nc, ns=ns)
    ref = library_lattice(case).solve(case.mesh.nodes, case.V_final, alpha=case.alpha, rho=case.rho,
                                      S_ref=case.S_ref, c_ref=case.c_ref)
    A = instances(built["sail"]["VortexLattice"]).initialize()
    for c, axis in enumerate("xyz"):
        A.set(axis, case.mesh.nodes[:, c])
    A.step(0.0, 1.0)
    for name in ("CL", "CDi", "CM_le"):
        assert abs(A.get(name) - getattr(ref, name)) <= 1e-10, name
    np.testing.assert_allclose(A.get("dp"), ref.dp, rtol=0, atol=1e-10 * np.abs(ref.dp).max())
    assert ref.CL > 0.1


def test_lattice_reuses_only_a_prepared_factorization(built, instances):
    """An LU factorized while refactor_interval was 1 has no force-velocity matrix: after the
    interval is raised the next solve factorizes afresh (exact), the one after it reuses."""
    nc, ns = MESHES["sail"]
    case = cases.get("sail", nc=nc, ns=ns)
    lattice = library_lattice(case)
    A = instances(built["sail"]["VortexLattice"]).initialize()
    shapes = [case.mesh.nodes + np.outer(case.mesh.nodes[:, 0] * (1 - case.mesh.nodes[:, 0]), [0, 0, a])
              for a in (0.0, 0.05, 0.1)]
    dps = []
    for k, x in enumerate(shapes):
        if k == 1:
            A.set_integer("refactor_interval", 5)
        for c, axis in enumerate("xyz"):
            A.set(axis, x[:, c])
        A.step(float(k), 1.0)
        dps.append(A.get("dp"))
    exact = [lattice.solve(x, case.V_final, alpha=case.alpha, rho=case.rho).dp for x in shapes]
    scale = np.abs(exact[1]).max()
    np.testing.assert_allclose(dps[1], exact[1], rtol=0, atol=1e-10 * scale)   # factorized
    assert np.abs(dps[2] - exact[2]).max() > 1e-6 * scale                      # reused
    assert not errors(A)


def bent_sails():
    """The sail case of the FMU tests and three shapes of it: flat, and bent by 0.05 and
    0.0505 (the last two close, as the shapes of successive implicit iterations are)."""
    nc, ns = MESHES["sail"]
    case = cases.get("sail", nc=nc, ns=ns)
    x = case.mesh.nodes
    return case, [x + np.outer(x[:, 0] * (1 - x[:, 0]), [0, 0, a]) for a in (0.0, 0.05, 0.0505)]


def lattice_step(fmu, x, t):
    """One step of a lattice FMU at node positions x: (dp, krylov_iterations, factorizations)."""
    for c, axis in enumerate("xyz"):
        fmu.set(axis, x[:, c])
    fmu.step(t, 1.0)
    return fmu.get("dp"), fmu.get_integer("krylov_iterations"), fmu.get_integer("factorizations")


def test_lattice_exact_solves_go_by_gmres_on_the_last_lu(built, instances):
    """With refactor_interval 1 the first solve factorizes in single precision and solves by
    GMRES on that LU, and the later ones are GMRES solves preconditioned by it: the direct
    solve's dp, no new factorization; krylov_max_iterations 0 factorizes every solve (in
    double, directly); a state restores the factorization, the counters and the circulations
    the next GMRES starts from (the same solve again, bit for bit); the FMU's GMRES counts are
    the library's with the last circulations as guesses, fewer than without, and on a speed
    ramp the same shape takes none after the first solve."""
    case, shapes = bent_sails()
    lattice = library_lattice(case)
    exact = [lattice.solve(x, case.V_final, alpha=case.alpha, rho=case.rho).dp for x in shapes]

    A = instances(built["sail"]["VortexLattice"]).initialize()
    runs = [lattice_step(A, shapes[0], 0.0), lattice_step(A, shapes[1], 1.0)]
    state = A.get_state()      # with the LU, the last solve's circulations, where GMRES starts
    runs.append(lattice_step(A, shapes[2], 2.0))
    assert [r[1:] for r in runs] == [(r[1], 1) for r in runs] and all(0 < r[1] <= 10 for r in runs)
    for (dp, _, _), ref in zip(runs, exact):
        np.testing.assert_allclose(dp, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    A.set_state(state)
    again = lattice_step(A, shapes[2], 5.0)
    assert again[1:] == runs[2][1:] and np.array_equal(again[0], runs[2][0])
    # GMRES starts from the last solve's circulations: the library's solves with those as
    # guesses take the FMU's counts, and fewer than a start from nothing
    krylov = dict(alpha=case.alpha, rho=case.rho, method="krylov")
    first = lattice.solve(shapes[0], case.V_final, **krylov)
    V = case.V_final
    second = lattice.solve(shapes[1], V, factorization=first.factorization, guess=V * (first.gamma / V), **krylov)
    third = lattice.solve(shapes[2], V, factorization=first.factorization, guess=V * (second.gamma / V), **krylov)
    cold = lattice.solve(shapes[2], case.V_final, factorization=first.factorization, **krylov)
    assert [r.krylov_iterations for r in (first, second, third)] == [r[1] for r in runs]
    assert third.krylov_iterations < cold.krylov_iterations
    # scaled to the speed: on a ramp the same shape needs no iteration after the first solve
    C = instances(built["sail"]["VortexLattice"]).initialize(parameters={"ramp_time": 3.0})
    ramped = [lattice_step(C, shapes[1], float(k)) for k in range(3)]
    assert ramped[0][1] > 0 and [r[1] for r in ramped[1:]] == [0, 0]
    np.testing.assert_allclose(ramped[2][0], exact[1], rtol=0, atol=1e-11 * np.abs(exact[1]).max())
    B = instances(built["sail"]["VortexLattice"]).initialize()
    B.set_integer("krylov_max_iterations", 0)
    direct = [lattice_step(B, x, float(k)) for k, x in enumerate(shapes)]
    assert [r[1:] for r in direct] == [(0, 1), (0, 2), (0, 3)]
    for (dp, _, _), ref in zip(direct, exact):
        np.testing.assert_allclose(dp, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    assert not errors(A) and not errors(B) and not errors(C)


def test_lattice_start_survives_a_discarded_step_and_a_restore_before_initialization(built, instances,
                                                                                    monkeypatch):
    """A step discarded for non-finite pressures leaves the LU, the counters and the
    circulations the next GMRES starts from as they were, and a state taken before
    initialization restores a lattice that starts from nothing: the next solves' GMRES and
    factorization counts are those of an instance without the detour."""
    from memwing import vortex_lattice

    case, shapes = bent_sails()
    path = built["sail"]["VortexLattice"]
    fresh = instances(path).initialize()
    reference = [lattice_step(fresh, x, float(k))[1:] for k, x in enumerate(shapes)]
    A = instances(path).initialize()
    first = lattice_step(A, shapes[0], 0.0)
    solve = vortex_lattice.VortexLattice.solve

    def nan_pressures(self, *args, **kwargs):
        result = solve(self, *args, **kwargs)
        return dataclasses.replace(result, dp=np.full_like(result.dp, np.nan))

    monkeypatch.setattr(vortex_lattice.VortexLattice, "solve", nan_pressures)
    A.set_integer("krylov_max_iterations", 0)       # a solve that factorizes, then is discarded
    with pytest.raises(FMUStepError, match="discard"):
        lattice_step(A, shapes[2], 1.0)
    assert any("non-finite output(s) ['dp[1]'" in text for text in errors(A))
    monkeypatch.undo()
    A.set_integer("krylov_max_iterations", 30)
    assert (A.get_integer("krylov_iterations"), A.get_integer("factorizations")) == first[1:] == reference[0]
    assert [lattice_step(A, x, float(k))[1:] for k, x in enumerate(shapes[1:], 1)] == reference[1:]
    B = instances(path)
    B.fmu.setupExperiment(startTime=0.0)
    B.fmu.enterInitializationMode()
    before = B.get_state()
    B.fmu.exitInitializationMode()
    assert [lattice_step(B, x, float(k))[1:] for k, x in enumerate(shapes)] == reference
    B.set_state(before)
    assert [lattice_step(B, x, float(k))[1:] for k, x in enumerate(shapes, 3)] == reference
    assert not errors(fresh) and not errors(B)


# ------------------------------------------------------------------ FMU state
def couple_jacobi(S, A, t0, n, h=1.0):
    for i in range(n):
        driver.jacobi_step(S, A, t0 + i * h, h)
    return np.concatenate([S.get("x"), S.get("y"), S.get("z"), [S.get("residual")], A.get("dp")])


@pytest.mark.parametrize("serialize", [False, True], ids=["get-set", "serialize"])
@pytest.mark.parametrize("interval", [2, 1])
def test_state_round_trip_is_bit_identical(built, instances, serialize, interval):
    aero = "VortexLattice"
    S = instances(built["sail"]["MembraneStructure"]).initialize()
    # the stored LU is part of the state too: a double one to reuse (refactor_interval 2), or
    # the single-precision one that preconditions the GMRES solves (1)
    A = instances(built["sail"][aero]).initialize(parameters={"ramp_time": 1.0, "refactor_interval": interval})
    couple_jacobi(S, A, 0.0, 3)
    states = [fmu.fmu.getFMUstate() for fmu in (S, A)]
    if serialize:
        blobs = [fmu.fmu.serializeFMUstate(s) for fmu, s in zip((S, A), states)]
        for fmu, s in zip((S, A), states):
            fmu.fmu.freeFMUstate(s)
        states = [fmu.fmu.deSerializeFMUstate(b) for fmu, b in zip((S, A), blobs)]
    counts = S.get_integer("iteration")
    first = couple_jacobi(S, A, 3.0, 3)
    couple_jacobi(S, A, 6.0, 2)        # wander off, then roll back
    for fmu, s in zip((S, A), states):
        fmu.fmu.setFMUstate(s)
    assert S.get_integer("iteration") == counts
    # inputs are part of the state too: the exchanged values at t = 3 come back
    again = couple_jacobi(S, A, 3.0, 3)
    np.testing.assert_array_equal(again, first)
    assert S.get_integer("n_taut") + S.get_integer("n_wrinkled") + S.get_integer("n_slack") > 0
    assert not errors(S) and not errors(A)


# ------------------------------------------------------------------ errors
def test_bad_parameter_is_logged_and_discarded(built, instances):
    S = instances(built["square"]["MembraneStructure"]).initialize(parameters={"relaxation": 2.0})
    S.set("dp", 100.0)
    with pytest.raises(FMUStepError, match="discard"):
        S.step(0.0, 1.0)
    assert any("relaxation must lie in (0, 1]" in text for text in errors(S))
    S.set("relaxation", 1.0)           # tunable: the master can fix it and go on
    S.step(0.0, 1.0)
    assert S.get_integer("iteration") == 1
    S.set("tangent_reuse", -1.0)
    with pytest.raises(FMUStepError, match="discard"):
        S.step(1.0, 1.0)
    assert any("tangent_reuse must be finite and >= 0" in text for text in errors(S))
    assert S.get_integer("iteration") == 1


def test_compiled_kernels_parameter_chooses_the_implementation(built, instances, monkeypatch):
    import memwing.biot_savart
    import memwing.vortex_lattice
    from memwing import compiled

    received = []      # the compiled= option each library object is made with
    real_membrane, real_lattice = cases.Case.membrane, memwing.vortex_lattice.VortexLattice.__init__

    def make_membrane(self, **options):
        received.append(("membrane", options.get("compiled")))
        return real_membrane(self, **options)

    def make_lattice(self, *args, **options):
        received.append(("lattice", options.get("compiled")))
        real_lattice(self, *args, **options)

    monkeypatch.setattr(cases.Case, "membrane", make_membrane)
    monkeypatch.setattr(memwing.vortex_lattice.VortexLattice, "__init__", make_lattice)
    runs = {"membrane": membrane.compiled_kernels() is not None,
            "lattice": memwing.biot_savart.compiled_kernels() is not None}
    answers = {}
    for code in (-1, 0, 1):
        received.clear()
        S = instances(built["sail"]["MembraneStructure"]).initialize(parameters={"compiled_kernels": code})
        A = instances(built["sail"]["VortexLattice"]).initialize(parameters={"compiled_kernels": code})
        A.step(0.0, 1.0)
        S.set("dp", A.get("dp"))
        S.step(0.0, 1.0)
        answers[code] = A.get("dp"), S.get("z")
        expected = {-1: {k: None for k in runs}, 0: {k: False for k in runs}, 1: runs}[code]
        assert received == [(k, expected[k]) for k in ("membrane", "lattice")]
        assert not errors(S) and not errors(A)
    for code in (0, 1):      # the same equations: equal to rounding
        np.testing.assert_allclose(answers[code][0], answers[-1][0], rtol=1e-8, atol=0)
        np.testing.assert_allclose(answers[code][1], answers[-1][1], rtol=1e-10, atol=1e-14)
    # where numba does not run, 1 is NumPy's with a warning in the log
    monkeypatch.setattr(membrane, "compiled_kernels", lambda: None)
    monkeypatch.setitem(compiled.UNAVAILABLE, "element_compiled", "numba is not installed")
    S = instances(built["sail"]["MembraneStructure"]).initialize(parameters={"compiled_kernels": 1})
    assert any(status == 1 and "compiled kernels unavailable (numba is not installed)" in text
               for status, text in S.messages)
    S.set("dp", answers[-1][0])
    S.step(0.0, 1.0)
    np.testing.assert_array_equal(S.get("z"), answers[0][1])
    # anything else is a bad fixed parameter
    S = instances(built["sail"]["MembraneStructure"]).initialize(parameters={"compiled_kernels": 2})
    assert any("compiled_kernels must be -1, 0 or 1, got 2" in text for text in errors(S))
    with pytest.raises(FMUStepError, match="discard"):
        S.step(0.0, 1.0)


def test_fixed_parameter_cannot_change_after_initialization(built, instances):
    A = instances(built["sail"]["VortexLattice"]).initialize(parameters={"alpha": 0.1})
    A.set("alpha", 0.3)
    assert A.get("alpha") == 0.1
    assert any("fixed parameter(s) ['alpha']" in text for text in errors(A))
    A.set("ramp_time", 5.0)            # tunable
    assert A.get("ramp_time") == 5.0


def test_failed_initialization_is_reported_at_every_step(built, instances):
    S = instances(built["square"]["MembraneStructure"]).initialize(parameters={"thickness": -1.0})
    assert any("thickness must be positive" in text for text in errors(S))
    with pytest.raises(FMUStepError, match="discard"):
        S.step(0.0, 1.0)
    A = instances(built["square"]["UniformPressure"]).initialize(parameters={"nc": 7})
    assert any("built for a 6x6 lattice" in text for text in errors(A))
    with pytest.raises(FMUStepError, match="discard"):
        A.step(0.0, 1.0)


def test_non_finite_input_is_discarded_and_state_kept(built, instances):
    S = instances(built["square"]["MembraneStructure"]).initialize()
    S.set("dp", 50.0)
    S.step(0.0, 1.0)
    z = S.get("z")
    dp = np.full(36, 50.0)
    dp[4] = np.nan
    S.set("dp", dp)
    with pytest.raises(FMUStepError, match="discard"):
        S.step(1.0, 1.0)
    assert any("must be finite" in text for text in errors(S))
    np.testing.assert_array_equal(S.get("z"), z)
    assert S.get_integer("iteration") == 1


def test_degenerate_panel_is_discarded_with_reason(built, instances):
    A = instances(built["square"]["VortexLattice"]).initialize()
    A.set("x", 1.0)                    # every node on one line: zero-area panels
    A.set("y", 0.0)
    with pytest.raises(FMUStepError, match="discard"):
        A.step(0.0, 1.0)
    assert errors(A) and "VortexLattice" in errors(A)[0]


# ------------------------------------------------------------------ command line
def test_command_line_builds_into_out_and_prints_paths(tmp_path):
    out = tmp_path / "cli"
    run = subprocess.run([sys.executable, str(ROOT / "build_fmus.py"), "--case", "square", "--mesh", "3x2",
                          "--out", str(out), "--ssp", "--set", "Pi1=20"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    for name in ("MembraneStructure", "VortexLattice", "UniformPressure"):
        assert f"{name}: {out / (name + '.fmu')}" in run.stdout
    assert (out / "VortexLattice.ssp").exists() and (out / "UniformPressure.ssp").exists()
    bad = subprocess.run([sys.executable, str(ROOT / "build_fmus.py"), "--case", "nosuch", "--mesh", "3x2",
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown case" in bad.stderr


BUNDLED_RUN = r"""
import sys
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "")]
sys.path[:] = [p for p in sys.path if not p.rstrip("/").endswith("src")]
try:
    import memwing
    raise SystemExit("memwing is still importable: " + memwing.__file__)
except ImportError:
    pass
sys.path.insert(0, sys.argv[1])
from orchestrator.fmu import LoadedFMU
S = LoadedFMU(sys.argv[2]).initialize(parameters={"coupling": 0})
S.set("dp", 80.0)
S.step(0.0, 1.0)
S.step(1.0, 1.0)
print(repr(float(S.get("z").max())), sys.modules["memwing"].__file__)
"""


def test_fmu_runs_on_its_bundled_memwing_where_none_is_installed(built, instances):
    run = subprocess.run([sys.executable, "-c", BUNDLED_RUN, str(ROOT), str(built["square"]["MembraneStructure"])],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr + run.stdout
    z_max, memwing_file = run.stdout.split()
    assert "memwing_lib" in memwing_file
    S = instances(built["square"]["MembraneStructure"]).initialize()
    S.set("dp", 80.0)
    S.step(0.0, 1.0)
    S.step(1.0, 1.0)
    assert float(z_max) == float(S.get("z").max()) > 0


def test_reset_gives_a_fresh_instance(built, instances):
    S = instances(built["square"]["MembraneStructure"]).initialize()
    S.set("dp", 80.0)
    S.step(0.0, 1.0)
    first = S.get("z")
    S.step(1.0, 1.0)
    S.fmu.reset()
    S.initialize()
    assert S.get_integer("iteration") == 0 and not S.get("z").any()
    S.set("dp", 80.0)
    S.step(0.0, 1.0)
    np.testing.assert_array_equal(S.get("z"), first)


def test_master_programming_error_is_explained(built, instances):
    """A wrong value reference is logged at fmi2Error and ignored (NaN when read): an
    exception raised into pythonfmu's accessors would be fmi2Fatal and corrupted the host
    interpreter, whose next garbage collection crashed."""
    import gc

    S = instances(built["square"]["MembraneStructure"]).initialize()
    vr = S.variables["n_taut"].valueReference                     # an Integer, asked as Real
    assert np.isnan(S.fmu.getReal([vr])[0])
    S.fmu.setReal([vr, 10**6], [1.0, 2.0])                        # not Real, and not existing
    assert any("not Real variables" in text and "do not exist" in text for text in errors(S))
    gc.collect()
    assert S.get_integer("iteration") == 0                         # the host lives on


# ------------------------------------------------------------------ process teardown
def test_pythonfmu_guard_is_released_before_exit_and_instances_keep_working(built, instances):
    """pythonfmu 0.7 double-releases a static shared_ptr at exit (heap corruption, see
    orchestrator.fmu.release_pythonfmu_state); the driver releases it first at exit. The
    hook must exist in our binaries and, in a Python host, be harmless to call, even twice
    and while an instance is alive."""
    S = instances(built["square"]["MembraneStructure"]).initialize()
    assert S.fmu.dll in driver._LIBRARIES
    assert driver.release_pythonfmu_state([S.fmu.dll, S.fmu.dll]) == 2
    S.set("dp", np.full(S.refs("dp").size, 10.0))
    S.step(0.0, 1.0)
    assert S.get_integer("iteration") == 1 and not errors(S)
    assert driver.release_pythonfmu_state([object()]) == 0   # not a pythonfmu binary


def test_rollback_with_a_reused_tangent_repeats_the_run(built, instances):
    """A structure that reuses its tangent (modified Newton) is rolled back to a state with
    a stored tangent and repeats its iterations bit for bit, factorization count included."""
    S = instances(built["square"]["MembraneStructure"]).initialize(parameters={"tangent_reuse": 1e-3})
    S.set("dp", 50.0)
    t = 0.0
    for _ in range(8):                  # from flat to near equilibrium: the last ones reuse
        S.step(t, 1.0)
        t += 1.0
    state = S.fmu.getFMUstate()
    n = S.get_integer("factorizations")
    first = []
    for _ in range(3):
        S.step(t, 1.0)
        first.append((S.get("residual"), S.positions(), S.get_integer("factorizations")))
    assert first[-1][2] < n + 3        # some of them reused the tangent
    S.fmu.setFMUstate(state)
    for k in range(3):
        S.step(t, 1.0)
        np.testing.assert_array_equal(S.positions(), first[k][1])
        assert (S.get("residual"), S.get_integer("factorizations")) == (first[k][0], first[k][2])
    assert not errors(S)


@pytest.mark.parametrize("name", ["MembraneStructure", "VortexLattice", "UniformPressure"])
def test_bad_references_of_every_type_are_logged_not_fatal(built, instances, name):
    """getInteger([999999]) once made the FMU answer fmi2Fatal, and closing it then
    segfaulted the host. Every bad reference is logged at fmi2Error and reads as 0 / False /
    ""; fixed Integers refuse new values after initialization; the instance closes."""
    fmu = instances(built["sail"][name]).initialize()
    nc = fmu.get_integer("nc")
    assert fmu.fmu.getInteger([999999]) == [0]
    assert fmu.fmu.getBoolean([0, 1]) == [0, 0] and fmu.fmu.getString([2]) == [b""]
    fmu.fmu.setInteger([999999], [3])
    fmu.fmu.setBoolean([1], [True])
    fmu.fmu.setString([2], ["x"])
    fmu.set_integer("nc", nc + 1)
    assert fmu.get_integer("nc") == nc
    texts = [text for status, text in fmu.messages if status == 3]
    for words in ("not Integer variables [999999]", "no such variables", "fixed parameter nc"):
        assert any(words in text for text in texts), words


def test_uniform_pressure_refuses_non_finite_speed_and_pressure(built, instances):
    A = instances(built["square"]["UniformPressure"]).initialize()
    A.step(0.0, 1.0)
    dp, V_used = A.get("dp"), A.get("V_used")
    for name, value in (("V_inf", np.nan), ("V_inf", np.inf), ("p", np.nan)):
        A.set("V_inf", 3.0)
        A.set("p", 40.0)
        A.set(name, value)
        with pytest.raises(FMUStepError):
            A.step(1.0, 1.0)
        np.testing.assert_array_equal(A.get("dp"), dp)
        assert A.get("V_used") == V_used        # outputs unchanged by a failed step
    assert any("V_inf must be finite" in t for t in errors(A)) and any("non-finite output" in t for t in errors(A))


@pytest.mark.parametrize("h", [0.0, -1.0, np.nan, np.inf])
def test_a_step_size_that_is_not_positive_and_finite_is_discarded(built, instances, h):
    S = instances(built["square"]["MembraneStructure"]).initialize()
    S.set("dp", 50.0)
    with pytest.raises(FMUStepError):
        S.step(0.0, h)
    assert any("communication step must be finite and > 0" in t for t in errors(S))
    assert S.get_integer("iteration") == 0


def test_an_angle_of_attack_of_90_degrees_or_more_is_refused(built, instances):
    A = instances(built["sail"]["VortexLattice"]).initialize(parameters={"alpha": np.radians(115.0)})
    with pytest.raises(FMUStepError):
        A.step(0.0, 1.0)
    assert any("below 90 degrees" in t for t in errors(A))
    with pytest.raises(ValueError, match="below 90 degrees"):
        library_lattice(cases.get("sail", nc=4, ns=4)).solve(cases.get("sail", nc=4, ns=4).mesh.nodes,
                                                            5.0, alpha=np.radians(90.0))


def test_another_fmus_state_is_refused_and_the_state_kept(built, instances):
    S = instances(built["square"]["MembraneStructure"]).initialize()
    A = instances(built["square"]["UniformPressure"]).initialize()
    S.set("dp", 50.0)
    S.step(0.0, 1.0)
    foreign = A.fmu.serializeFMUState(A.fmu.getFMUState())
    z = S.get("z")
    S.fmu.setFMUState(S.fmu.deserializeFMUState(foreign))
    assert any("refused an FMU state of UniformPressure" in t for t in errors(S))
    np.testing.assert_array_equal(S.get("z"), z)
    S.step(1.0, 1.0)                      # still usable
    assert S.get_integer("iteration") == 2
