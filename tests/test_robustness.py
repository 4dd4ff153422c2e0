"""Default settings converge beyond the paper's meshes (a part of benchmarks/bench_robustness.py)."""

import json

import pytest

from orchestrator import cli


def run(tmp_path, fmu_root, case, mesh, *options):
    out = tmp_path / f"{case}-{mesh}"
    code = cli.main(["run", case, "--mesh", mesh, *options, "--out", str(out), "--fmu-dir", str(fmu_root)])
    return code, json.loads((out / "results.json").read_text()) if code in (0, 3) else None


@pytest.fixture(scope="module")
def fmu_root(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


@pytest.mark.slow
def test_sail_32x32_converges_with_defaults_to_the_strongly_relaxed_answer(tmp_path, fmu_root):
    """Before the structure's step control the 32x32 sail folded a panel at implicit
    iteration 1; with every Newton increment relaxed by 0.1 it converged to CL 1.0134,
    CM_le -0.1607 (quoted to those digits)."""
    code, data = run(tmp_path, fmu_root, "sail", "32x32", "--sequence", "none")    # from rest, as then
    assert code == 0 and data["converged"] and data["residual_history"][-1] < 1e-10
    assert data["CL"] == pytest.approx(1.0134, abs=1e-4)
    assert data["CM_le"] == pytest.approx(-0.1607, abs=1e-4)


@pytest.mark.slow
def test_rectangular_48x48_sequenced_recovers_from_a_failed_start(tmp_path, fmu_root):
    """Sequenced from 12x12 and 24x24, the 48x48 rectangular wing's implicit phase fails
    once (IQN-ILS overshoots from the carried shape); restarted with a trust radius it
    converges (with the first factor halved alone it failed five restarts, then did not
    converge from rest in 300 iterations). CL, CDi, CM_le: those of the run from rest."""
    code, data = run(tmp_path, fmu_root, "rectangular", "48x48")
    assert code == 0 and data["converged"] and data["residual_history"][-1] < 1e-10
    assert any("started from a given shape" in note for note in data["notes"])
    assert data["n_implicit_iterations"] < 100
    assert (data["CL"], data["CDi"], data["CM_le"]) == pytest.approx((0.65385, 0.06668, -0.15471), abs=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("case, mesh, options", [("rectangular", "16x16", ("--alpha", "25")),
                                                 ("sail", "8x8", ())])
def test_other_cases_converge_with_defaults(tmp_path, fmu_root, case, mesh, options):
    code, data = run(tmp_path, fmu_root, case, mesh, *options)
    assert code == 0 and data["converged"] and data["residual_history"][-1] < 1e-10


def test_a_membrane_pushed_far_beyond_small_strain_is_refused_not_reported(tmp_path, fmu_root, capsys):
    """The clamped square at Pi1 = 0.1 (strains of order 10) was once 'converged' with the
    membrane pushed against its pressure (w/c = -21.8); now no step keeps it whole."""
    code, data = run(tmp_path, fmu_root, "square", "4x4", "--Pi1", "0.1")
    assert code == 1 and data is None
    err = capsys.readouterr().err
    assert "keeps the membrane whole" in err or "no physical equilibrium" in err
