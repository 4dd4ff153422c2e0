"""The fmpy master: velocity stepping through the FMUs, relaxation, the memwing command."""

import orchestrator
import json
import math

import numpy as np
import pytest

from memwing import cases, vortex_lattice
from orchestrator import cli
from orchestrator.api import open_fmu
from orchestrator.fmu import load
from orchestrator.fmu_cache import build_or_reuse
from memwing import velocity_stepping as vs
from memwing.exchange import CouplingError, check_grids, newton_error
from memwing.newton import NewtonSolver
from memwing.options import Settings
from memwing.velocity_stepping import couple as run


@pytest.fixture(scope="module")
def fmu_root(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


def coupled_run(root, name, n, settings, structure_parameters=None, **case_parameters):
    case = cases.get(name, nc=n, ns=n, **case_parameters)
    paths = build_or_reuse(case, root)
    structure = open_fmu(paths["MembraneStructure"], case, extra=structure_parameters)
    aero = open_fmu(paths["VortexLattice"], case)
    try:
        return case, run(structure, aero, case.V_final, settings)
    finally:
        structure.close()
        aero.close()


def test_grids_must_match(fmu_root):
    s = load(build_or_reuse(cases.get("square", nc=4, ns=4), fmu_root)["MembraneStructure"])
    a = load(build_or_reuse(cases.get("square", nc=3, ns=4), fmu_root)["UniformPressure"])
    try:
        with pytest.raises(ValueError, match="mesh mismatch.*MembraneStructure is 4x4.*UniformPressure is 3x4"):
            check_grids(s, a)
    finally:
        s.close()
        a.close()


def test_rectangular_wing_converges_and_matches_the_library(fmu_root):
    settings = Settings(n_steps=50, acceleration="iqn-ils")
    case, result = coupled_run(fmu_root, "rectangular", 8, settings)
    assert result.converged and result.history[-1]["R_U"] < 1e-10
    # the library's lattice on the FMU's final shape gives the FMU's coefficients
    lib = vortex_lattice.VortexLattice(8, 8).solve(
        result.positions, case.V_final, alpha=case.alpha, rho=case.rho, S_ref=case.S_ref,
        c_ref=case.c_ref)
    assert lib.CL == pytest.approx(result.coefficients["CL"], rel=1e-8)
    # and the shape is an equilibrium of the library's membrane under those pressures
    m = case.membrane()
    m.u = result.positions - case.mesh.nodes
    S = NewtonSolver(m)
    S.iterate(lib.dp)
    assert S.residual < 1e-8


def test_converged_answer_does_not_depend_on_the_path(fmu_root):
    """Different velocity schedules and accelerators reach the same equilibrium."""
    paths = [Settings(n_steps=100), Settings(n_steps=200), Settings(n_steps=60, acceleration="aitken")]
    results = [coupled_run(fmu_root, "rectangular", 8, settings)[1] for settings in paths]
    assert all(r.converged for r in results)
    for key in ("CL", "CDi", "CM_le"):
        values = [r.coefficients[key] for r in results]
        assert max(values) - min(values) < 1e-8, (key, values)


def test_aitken_converges_where_plain_iteration_stalls(fmu_root):
    """Rectangular wing 10x10 at Pi1 = 4 after only 50 velocity steps (equal in V^2): plain
    iteration stalls, Aitken converges."""
    plain = coupled_run(fmu_root, "rectangular", 10, Settings(n_steps=50, acceleration="constant", omega=1.0,
                                                               max_iterations=300, structure_iterations=1),
                        Pi1=4.0)[1]
    aitken = coupled_run(fmu_root, "rectangular", 10, Settings(n_steps=50, acceleration="aitken",
                                                                structure_iterations=1), Pi1=4.0)[1]
    print(f"implicit iterations: plain {plain.n_implicit_iterations} (converged {plain.converged}, "
          f"last R_U {plain.history[-1]['R_U']:.2e}), Aitken {aitken.n_implicit_iterations}")
    assert not plain.converged and plain.history[-1]["R_U"] > 1e-6
    assert aitken.converged and aitken.n_implicit_iterations < 100


def test_sail_schemes_agree_10x10(fmu_root):
    """The sail's default implicit phase (structure converged per lattice solve, IQN-ILS)
    and the paper's plain iteration with every Newton increment relaxed by 0.3 reach the
    same equilibrium."""
    default = coupled_run(fmu_root, "sail", 10, Settings())[1]
    plain = coupled_run(fmu_root, "sail", 10, Settings(acceleration="constant", omega=1.0, structure_iterations=1,
                                                       relaxation=0.3))[1]
    assert default.converged and plain.converged
    print(f"implicit iterations: default {default.n_implicit_iterations}, plain {plain.n_implicit_iterations}")
    # iteration 0 brings the explicit phase's shape into equilibrium with its pressures
    # before IQN-ILS starts; without it the first secant pair is of another map and this
    # case took 285 iterations (17 with it)
    zero = next(row for row in default.history if row["phase"] == "implicit")
    assert zero["iteration"] == 0 and zero["interface_residual"] is None
    assert 1 < zero["structure_steps"] < Settings().structure_iterations
    assert default.n_implicit_iterations <= 30
    assert all(row["iteration"] > 0 for row in plain.history)   # one Newton step per solve: none
    for key in ("CL", "CDi", "CM_le"):
        assert default.coefficients[key] == pytest.approx(plain.coefficients[key], abs=1e-6)


class ScriptedStructure:
    """A 1 x 1 structure 'FMU' whose steps report scripted (R_U, n_held) pairs."""

    model_name, messages = "ScriptedStructure", []

    def __init__(self, script):
        self.script, self.steps, self.now = list(script), 0, (1.0, 0)
        self.variables = dict.fromkeys(["nc", "ns", "x", "dp", "residual", "relaxation", "n_taut",
                                        "n_wrinkled", "n_slack", "n_held"])

    def refs(self, name):
        return np.zeros(4 if name == "x" else 1)

    def get_integer(self, name):
        return {"nc": 1, "ns": 1, "n_held": self.now[1]}.get(name, 0)

    def get(self, name):
        return self.now[0]

    def set(self, name, value):
        pass

    def step(self, t, dt):
        self.steps += 1
        self.now = self.script.pop(0) if self.script else (1e-14, 0)

    def positions(self):
        return np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])  # a flat 1 x 1 grid


class ConstantAero(ScriptedStructure):
    model_name = "ConstantAero"

    def __init__(self):
        super().__init__([])
        self.variables = dict.fromkeys(["nc", "ns", "x", "dp", "CL"])

    def get(self, name):
        return np.ones(1) if name == "dp" else 0.5


@pytest.mark.parametrize("structure_iterations", [1, 5])
def test_an_iteration_that_held_equations_is_never_taken_for_converged(structure_iterations):
    """R_U does not cover held equations: a structure that converges only by holding loaded
    equations has no equilibrium, and the master says so instead of converging."""
    settings = Settings(n_steps=2, acceleration="constant", omega=1.0, max_iterations=5,
                        structure_iterations=structure_iterations)
    stuck = ScriptedStructure([(0.1, 0), (0.1, 0)] + [(1e-14, 3)] * 20)
    with pytest.raises(CouplingError, match="no equilibrium.*holding 3 loaded equations") as err:
        run(stuck, ConstantAero(), 1.0, settings)
    assert err.value.history[-1]["n_held"] == 3
    # held once, then free again: converges, and not on the held row
    once = ScriptedStructure([(0.1, 0), (0.1, 0)] + [(1e-3, 3)] + [(1e-14, 0)] * 20)
    result = run(once, ConstantAero(), 1.0, settings)
    assert result.converged and result.history[-1]["n_held"] == 0
    assert any(row["n_held"] == 3 for row in result.history)


@pytest.mark.slow
def test_sail_24x24_converges(fmu_root):
    _, result = coupled_run(fmu_root, "sail", 24, Settings())
    assert result.converged and result.history[-1]["R_U"] < 1e-10
    assert result.history[-1]["interface_residual"] < 1e-8
    assert 1.0 < result.coefficients["CL"] < 1.05


def test_a_run_that_cannot_converge_ends_unconverged_with_a_finite_history(fmu_root):
    """Rectangular wing 6x6 at Pi1 = 1.5 (very flexible) under plain iteration, one Newton
    step per lattice solve: it neither converges nor breaks; the run says so."""
    settings = Settings(n_steps=2, acceleration="constant", omega=1.0, structure_iterations=1, max_iterations=30)
    result = coupled_run(fmu_root, "rectangular", 6, settings, Pi1=1.5)[1]
    assert not result.converged and result.n_implicit_iterations == 30
    assert all(np.isfinite(row["R_U"]) for row in result.history if not row["event"])


def test_newton_error_estimate():
    """On x_{k+1} = x_k^2 (quadratic convergence to 0) the estimate bounds the true
    distance to the solution after the increment, and is well below the increment."""
    x = [0.3]
    for _ in range(3):
        x.append(x[-1] ** 2)
    increments = -np.diff(x)
    for k in range(1, len(increments)):
        estimate = newton_error(increments[k], increments[k - 1])
        assert x[k + 1] <= estimate < 0.7 * increments[k]
    # slow contraction: no estimate beyond the increment itself (it underestimates 9x)
    assert newton_error(0.9, 1.0) == 0.9 and newton_error(1.0, 0.0) == 1.0


@pytest.mark.parametrize("bad", [dict(n_steps=0), dict(tol=0.0), dict(acceleration="nope"),
                                 dict(acceleration="constant", omega=1.5)])
def test_bad_settings(bad):
    with pytest.raises(ValueError):
        Settings(**bad).check()


# -- the memwing command --------------------------------------------------------------

def test_memwing_run_rectangular_writes_every_file(tmp_path, fmu_root):
    out = tmp_path / "rect"
    code = cli.main(["run", "rectangular", "--mesh", "6x6", "--n-steps", "40", "--out", str(out),
                     "--fmu-dir", str(fmu_root)])
    assert code == 0
    data = json.loads((out / "results.json").read_text())
    for key in ("case", "mesh", "Pi1", "alpha_deg", "nu", "CL", "CDi", "CM_le", "converged",
                "n_explicit_steps", "n_implicit_iterations", "residual_history", "n_taut",
                "n_wrinkled", "n_slack", "wall_time_s"):
        assert key in data
    assert data["converged"] and data["residual_history"][-1] < 1e-10
    assert data["n_taut"] + data["n_wrinkled"] + data["n_slack"] == 36 * 9
    for name in ("loads.csv", "spanwise.csv", "history.csv", "shape.vtu", "stresses.png", "shape.png",
                 "chordwise_loading.png", "convergence.png", "sections.png"):
        assert (out / name).stat().st_size > 0, name
    assert not list(out.glob(".*.part"))
    assert (out / "shape.vtu").read_text().startswith("<?xml")


def test_memwing_run_square_reproduces_k(tmp_path, fmu_root):
    out = tmp_path / "square"
    assert cli.main(["run", "square", "--mesh", "16x16", "--Pi1", "10", "--out", str(out),
                     "--fmu-dir", str(fmu_root)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert abs(data["k"] / 0.287 - 1) < 0.03
    # the same as the library's load stepping to 1e-8
    case = cases.get("square", nc=16, ns=16, Pi1=10.0)
    m = case.membrane()
    NewtonSolver(m).load_stepping(case.q, n_steps=10)
    assert data["w_centre_over_c"] == pytest.approx(m.u[case.mesh.node(8, 8), 2], rel=1e-6)


def test_memwing_run_elliptic_matches_library_and_helmbold(tmp_path, fmu_root):
    out = tmp_path / "ell"
    assert cli.main(["run", "elliptic", "--out", str(out), "--fmu-dir", str(fmu_root)]) == 0
    data = json.loads((out / "results.json").read_text())
    for row in data["sweep"]:
        A = row["aspect_ratio"]
        case = cases.get("elliptic", aspect_ratio=A)
        lib = vortex_lattice.VortexLattice(case.mesh.nc, case.mesh.ns).solve(
            case.mesh.nodes, case.V_final, alpha=case.alpha, rho=case.rho, S_ref=case.S_ref,
            c_ref=case.c_ref)
        assert row["CL"] == pytest.approx(lib.CL, rel=1e-10)
        helmbold = 2 * math.pi * A / (2 + math.sqrt(A * A + 4))
        assert -0.04 < row["CL_alpha"] / helmbold - 1 < 0


def test_memwing_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "sail", "--mesh", "ten"])
    assert cli.main(["run", "sail", "--nu", "0.7", "--mesh", "4x4", "--fmu-dir", "/nonexistent"]) == 2
    assert "Poisson" in capsys.readouterr().err
    assert cli.main(["run", "sail", "--tangent-reuse", "-1", "--mesh", "4x4", "--fmu-dir", "/nonexistent"]) == 2
    assert "tangent_reuse must be >= 0, got -1.0" in capsys.readouterr().err


def test_a_result_folder_holds_one_whole_run(tmp_path, fmu_root, monkeypatch):
    """Interrupted while writing, the folder keeps the earlier run whole; files get the
    umask's permissions; every file is in the manifest with the run id of results.json."""
    out = tmp_path / "rect"
    args = ["run", "rectangular", "--mesh", "4x4", "--n-steps", "20", "--out", str(out), "--fmu-dir", str(fmu_root)]
    assert cli.main(args) == 0
    first = json.loads((out / "results.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["run_id"] == first["run_id"] and "loads.csv" in manifest["files"]
    assert (out / "loads.csv").stat().st_mode & 0o777 == 0o666 & ~cli.report.UMASK

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    # after some files are written, with the convergence figure in a figure worker
    monkeypatch.setattr(cli.api.Result, "spanwise", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cli.main(args + ["--alpha", "20"])
    assert json.loads((out / "results.json").read_text()) == first
    assert sorted(p.name for p in out.iterdir()) == sorted([*manifest["files"], "manifest.json"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_output_and_oversized_lattices_are_refused_before_computing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["run", "sail", "--mesh", "4x4", "--out", str(blocker / "sub"), "--fmu-dir", str(tmp_path)]) == 2
    assert "memwing:" in capsys.readouterr().err and not list(tmp_path.glob("sail-*"))
    assert cli.main(["run", "sail", "--mesh", "100000x100000", "--fmu-dir", str(tmp_path)]) == 2
    assert "GiB of memory" in capsys.readouterr().err
    assert cli.main(["run", "square", "--mesh", "1x1", "--fmu-dir", str(tmp_path)]) == 2
    assert "nothing to solve" in capsys.readouterr().err
    for bad in (["--relaxation", "0"], ["--relaxation", "1.5"], ["--tol", "inf"],
                ["--blas-threads", "0"], ["--Pi1", "1e300"], ["--Pi1", "1e-120"]):
        assert cli.main(["run", "sail", "--mesh", "4x4", "--fmu-dir", str(tmp_path), *bad]) == 2, bad
        assert capsys.readouterr().err.startswith("memwing: ")


def test_an_fmu_that_fails_is_a_one_line_error(tmp_path, fmu_root, capsys):
    assert cli.main(["run", "elliptic", "--mesh", "1x1", "--aspect-ratio", "6", "--out", str(tmp_path / "e"),
                     "--fmu-dir", str(fmu_root)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("memwing: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_ctrl_c_is_reported_as_interrupted_with_status_130(tmp_path, fmu_root):
    """The memwing command under SIGINT in the middle of its coupling loop: one line, status
    130, no result folder and no staging folder left."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sail"
    code = ("import sys; from orchestrator.cli import entry; "
            f"sys.argv = ['memwing', 'run', 'sail', '--mesh', '8x8', '--n-steps', '4000', '--out', {str(out)!r}, "
            f"'--fmu-dir', {str(fmu_root)!r}]; sys.exit(entry())")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:               # the progress lines of the explicit phase
        lines.append(line)
        if "explicit" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130
    assert rest.strip().endswith("memwing: interrupted") and "Traceback" not in rest
    assert not out.exists() and not list(tmp_path.glob(".*"))


def test_an_unwritable_fmu_cache_is_a_one_line_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["run", "sail", "--mesh", "4x4", "--out", str(tmp_path / "o"), "--fmu-dir", str(blocker / "c")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("memwing: ") and len(err.strip().splitlines()) == 1


def test_no_load_is_its_own_equilibrium(fmu_root):
    """At alpha = 0 the flat wing carries no load: converged at once, with no lift (R_U of
    the unloaded, undeformed membrane is 0, not the 1 that stands before any iteration)."""
    import memwing

    r = orchestrator.run("rectangular", mesh=(4, 4), overrides={"flow.alpha_deg": 0.0}, fmu_dir=fmu_root)
    assert r.converged and r.CL == 0.0 and not r.displacement.any()
    assert r.n_implicit_iterations <= 2


def test_a_failed_run_says_how_much_was_slack():
    row = lambda taut, wrinkled, slack, event=None: dict(n_taut=taut, n_wrinkled=wrinkled, n_slack=slack, event=event)  # noqa: E731
    assert vs._slack_note([row(90, 5, 5)]) == ""
    note = vs._slack_note([row(50, 20, 30), row(0, 0, 0, event="rollback: ...")])
    assert "30 of 100 Gauss points were slack" in note
    assert vs._slack_note([]) == ""
