"""A third-party aero FMU in place of VortexLattice (`memwing run CASE --aero PATH.fmu`):
every report comes from that FMU's own outputs, and what it lacks is left out and said."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import build_fmus
import orchestrator
from memwing import loads, vortex_lattice
from orchestrator import cli
from orchestrator.fmu import load

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "strip_theory" / "strip_theory.py"
N = 6

BARE = '''
class BareStrips(StripTheory):
    """The example without the optional outputs CL, CDi, CM_le and without a rho parameter."""

    def add_real(self, name, *args, **kwargs):
        if name not in ("CL", "CDi", "CM_le", "rho"):
            super().add_real(name, *args, **kwargs)

    def put(self, name, values):
        if name in self._slices:
            super().put(name, values)

    def value(self, name):
        return 1.225 if name == "rho" else super().value(name)
'''


@pytest.fixture(scope="module")
def strips(tmp_path_factory):
    root = tmp_path_factory.mktemp("strips")
    example = build_fmus.build_aero(EXAMPLE, "rectangular", N, N, root / "example")
    script = root / "bare_strips_aero.py"
    script.write_text(EXAMPLE.read_text() + "\n" + BARE)
    bare = build_fmus.build_aero(script, "rectangular", N, N, root / "bare")
    return {"example": example, "bare": bare, "fmu_dir": root / "cache"}


def fmu_solve(path, case, positions):
    """The aero FMU's own dp and CL at ``positions``, in a fresh instance."""
    fmu = load(path, {"alpha": case.alpha, "S_ref": case.S_ref, "c_ref": case.c_ref})
    try:
        for axis, values in zip("xyz", positions.T):
            fmu.set(axis, values)
        fmu.set("V_inf", case.V_final)
        fmu.step(0.0, 1.0)
        return fmu.get("dp"), fmu.get("CL")
    finally:
        fmu.close()


def test_every_report_is_the_swapped_fmus_own(strips, tmp_path):
    result = orchestrator.run("rectangular", mesh=(N, N), aero=strips["example"], fmu_dir=strips["fmu_dir"])
    assert result.converged and result.aero_model == "StripTheory"
    out = result.write(tmp_path / "run")
    case = result.case
    table = np.genfromtxt(out / "loads.csv", delimiter=",", names=True)
    np.testing.assert_allclose(table["dp_Pa"], result.dp, rtol=1e-15, atol=0)
    own_dp, own_CL = fmu_solve(strips["example"], case, result.positions)
    scale = np.abs(own_dp).max()
    np.testing.assert_allclose(result.dp, own_dp, rtol=0, atol=1e-6 * scale)   # converged: to the interface tolerance
    data = json.loads((out / "results.json").read_text())
    assert data["aero_model"] == "StripTheory" and data["CL"] == pytest.approx(own_CL, rel=1e-6)
    # not memwing's lattice on the same shape: that one carries a fifth less load
    lattice = vortex_lattice.VortexLattice(N, N).solve(result.positions, case.V_final, case.alpha, case.rho,
                                                       S_ref=case.S_ref, c_ref=case.c_ref)
    assert abs(lattice.dp.sum() / result.dp.sum() - 1) > 0.1
    # the spanwise strips add up to the panels' pressure forces
    span = np.genfromtxt(out / "spanwise.csv", delimiter=",", names=True)
    p = loads.panels(result.positions, N, N)
    lift = np.sum(result.dp * p["area"] * (p["normal"] @ vortex_lattice.lift_direction(case.alpha)))
    assert np.sum(span["lift_per_span"] * span["width"]) == pytest.approx(lift, rel=1e-12)


def test_what_the_fmu_lacks_is_left_out_and_said(strips, tmp_path, capsys):
    out = tmp_path / "bare"
    assert cli.main(["run", "rectangular", "--mesh", f"{N}x{N}", "--aero", str(strips["bare"]),
                     "--out", str(out), "--fmu-dir", str(strips["fmu_dir"])]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["CL"] is None and data["CDi"] is None and data["CM_le"] is None
    notes = " ".join(data["notes"])
    assert "no output CL, CDi, CM_le" in notes and "no parameter rho" in notes
    assert "no output CL" in capsys.readouterr().out
    assert (out / "loads.csv").exists() and (out / "chordwise_loading.png").exists()


def test_aero_fmu_errors_are_clear(strips, tmp_path, capsys):
    assert cli.main(["run", "rectangular", "--mesh", f"{N}x{N}", "--aero", str(tmp_path / "none.fmu"),
                     "--fmu-dir", str(strips["fmu_dir"])]) == 2
    assert "no such FMU file" in capsys.readouterr().err
    # an FMU for another lattice: the mesh mismatch is named
    assert cli.main(["run", "rectangular", "--mesh", "4x4", "--aero", str(strips["example"]),
                     "--out", str(tmp_path / "o"), "--fmu-dir", str(strips["fmu_dir"])]) == 1
    assert "mesh mismatch" in capsys.readouterr().err
    # a parameter the FMU does not have
    assert cli.main(["run", "rectangular", "--mesh", f"{N}x{N}", "--aero", str(strips["example"]),
                     "--aero-set", "wake_sweeps=3", "--out", str(tmp_path / "o"),
                     "--fmu-dir", str(strips["fmu_dir"])]) == 1
    assert "has no variable wake_sweeps" in capsys.readouterr().err


def test_ssp_couples_the_structure_with_a_third_party_aero_fmu(strips, tmp_path, capsys):
    import zipfile

    out = tmp_path / "ssp"
    assert build_fmus.main(["--case", "rectangular", "--mesh", f"{N}x{N}", "--out", str(out), "--ssp",
                            "--aero-fmu", str(strips["example"])]) == 0
    with zipfile.ZipFile(out / "StripTheory.ssp") as z:
        assert sorted(z.namelist()) == ["SystemStructure.ssd", "resources/MembraneStructure.fmu",
                                        "resources/StripTheory.fmu"]
        ssd = z.read("SystemStructure.ssd").decode()
    assert 'source="resources/StripTheory.fmu"' in ssd
    for name in ("alpha", "rho", "S_ref", "c_ref", "ramp_time"):
        assert f'<ssv:Parameter name="{name}">' in ssd
    assert build_fmus.main(["--case", "rectangular", "--mesh", "4x4", "--out", str(tmp_path / "x"), "--ssp",
                            "--aero-fmu", str(strips["example"])]) == 2
    assert "not 4x4" in capsys.readouterr().err
