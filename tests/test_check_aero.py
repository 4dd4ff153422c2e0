"""The aero conformance checker (orchestrator/check_aero.py) on the example strip-theory FMU,
on memwing's own aero FMUs and on broken variants of the example, built with build_aero."""

from __future__ import annotations

import math
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from memwing import cases  # noqa: E402
from orchestrator import check_aero  # noqa: E402
from orchestrator.fmu import LoadedFMU  # noqa: E402

EXAMPLE = ROOT / "examples" / "strip_theory" / "strip_theory.py"
NC, NS = 6, 6

# Broken variants: the example's source with a subclass appended (pythonfmu builds the class
# with the longest inheritance chain); module and class names are unique.
VARIANTS = {
    "WrongSign": '''
class WrongSign(StripTheory):
    """dp = p_upper - p_lower: the lift points down."""

    def step(self, current_time, step_size):
        super().step(current_time, step_size)
        self.put("dp", -self.value("dp"))
''',
    "NoLattice": '''
class NoLattice(StripTheory):
    """Does not state its lattice: no nc, ns parameters."""

    def add_integer(self, name, *args, **kwargs):
        if name not in ("nc", "ns"):
            super().add_integer(name, *args, **kwargs)
''',
    "ShortDp": '''
class ShortDp(StripTheory):
    """One dp output too few."""

    def register_aero_interface(self, nodes, V_inf):
        self.n_panels -= 1
        super().register_aero_interface(nodes, V_inf)
''',
    "Diverges": '''
class Diverges(StripTheory):
    """Every step fails (fmi2Discard, through BufferedSlave)."""

    def step(self, current_time, step_size):
        raise RuntimeError("the strip solver diverged")
''',
}


def module_name(model):
    return "".join("_" + c.lower() if c.isupper() else c for c in model).lstrip("_") + "_aero"


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """model name -> path: the example (through build_fmus.py --aero-script), the variants
    (through build_aero) and memwing's VortexLattice and UniformPressure."""
    root = tmp_path_factory.mktemp("aero")
    assert build_fmus.main(["--case", "rectangular", "--mesh", f"{NC}x{NS}",
                            "--aero-script", str(EXAMPLE), "--out", str(root / "example")]) == 0
    paths = {"StripTheory": root / "example" / "StripTheory.fmu"}
    source = EXAMPLE.read_text()
    for model, extra in VARIANTS.items():
        script = root / "scripts" / f"{module_name(model)}.py"
        script.parent.mkdir(exist_ok=True)
        script.write_text(source + "\n" + extra)
        paths[model] = build_fmus.build_aero(script, "rectangular", NC, NS, root / "variants")
    case = cases.get("rectangular", nc=NC, ns=NS)
    paths.update(build_fmus.build(case, root / "own", models=build_fmus.AERO_MODELS))
    return paths


def results(path):
    return {r.name: r for r in check_aero.run_checks(path)}


def test_example_conforms(fmus, capsys):
    path = fmus["StripTheory"]
    assert path.name == "StripTheory.fmu"
    assert check_aero.check(path) == []
    assert check_aero.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "conforms (14 checks passed, 0 skipped)" in out
    assert "failed" not in out


@pytest.mark.parametrize("model", build_fmus.AERO_MODELS)
def test_memwing_aero_fmus_conform(fmus, model):
    assert check_aero.check(fmus[model]) == []
    r = results(fmus[model])
    if model == "UniformPressure":     # no alpha: the sign of the lift is not checked
        assert r["lift is positive"].status == check_aero.SKIPPED
        assert "no alpha parameter" in r["lift is positive"].message
    assert r["dp at V_inf = 0"].message == "dp = 0"    # no flow, no load (the lattice solves nothing)


def test_wrong_sign_of_dp_fails(fmus, capsys):
    problems = check_aero.check(fmus["WrongSign"])
    assert len(problems) == 1, problems
    assert problems[0].startswith("lift is positive: the lift sum(dp*area) = -")
    assert "dp must be p_lower - p_upper" in problems[0]
    assert check_aero.main([str(fmus["WrongSign"])]) == 1
    assert "1 of 14 checks failed" in capsys.readouterr().out


def test_missing_nc_ns_fails(fmus):
    problems = check_aero.check(fmus["NoLattice"])
    assert any("nc is missing" in p and "ns is missing" in p for p in problems), problems
    r = results(fmus["NoLattice"])
    assert r["output dp"].status == check_aero.SKIPPED
    assert r["load and initialize"].status == check_aero.SKIPPED


def test_dp_count_that_does_not_match_fails(fmus):
    problems = check_aero.check(fmus["ShortDp"])
    assert problems == [f"output dp: dp has {NC * NS - 1} entries, expected nc*ns = {NC * NS}"]


def test_step_that_raises_fails_with_the_reason(fmus):
    r = results(fmus["Diverges"])
    plate = r["flat plate at V_inf = 10"]
    assert plate.status == check_aero.FAILED
    assert "returned fmi2Discard" in plate.message
    assert "RuntimeError: the strip solver diverged" in plate.message
    assert r["state round trip"].status == check_aero.SKIPPED
    assert [name for name, x in r.items() if x.status == check_aero.FAILED] == ["flat plate at V_inf = 10"]


def test_files_that_are_not_fmus(tmp_path, capsys):
    empty = tmp_path / "empty.fmu"
    with zipfile.ZipFile(empty, "w") as z:
        z.writestr("readme.txt", "no model description")
    for path in (ROOT / "README.md", empty, tmp_path / "missing.fmu"):
        assert check_aero.main([str(path)]) == 2
        problems = check_aero.check(path)
        assert len(problems) == 1 and problems[0].startswith("FMU archive: ")
    assert "has no modelDescription.xml" in capsys.readouterr().out


def test_build_aero_refuses_memwing_module_names(tmp_path):
    script = tmp_path / "vortex_lattice.py"
    script.write_text(EXAMPLE.read_text())
    with pytest.raises(ValueError, match="taken by memwing"):
        build_fmus.build_aero(script, "rectangular", NC, NS, tmp_path)


def test_example_reproduces_thin_airfoil_theory_on_the_flat_wing(fmus):
    """Flat rectangular wing (chord 1, span 2) at 15 deg: strip theory gives CL = 2 pi sin(alpha)
    with the centre of pressure at the quarter chord; lifting line, A = 2, gives
    CL = 2 pi sin(alpha) A / (A + 2 cos(alpha)) and CDi = CL^2 / (pi A)."""
    case = cases.get("rectangular", nc=NC, ns=NS)
    alpha = math.radians(15.0)
    for A in (0.0, 2.0):
        fmu = LoadedFMU(fmus["StripTheory"]).initialize(parameters={"alpha": alpha, "aspect_ratio": A,
                                                                    "ramp_time": 0.0})
        try:
            for c, axis in enumerate("xyz"):
                fmu.set(axis, case.mesh.nodes[:, c])
            fmu.set("V_inf", 10.0)
            fmu.step(0.0, 1.0)
            CL, CDi, CM = fmu.get("CL"), fmu.get("CDi"), fmu.get("CM_le")
            dp = fmu.get("dp")
        finally:
            fmu.close()
        expected = 2 * math.pi * math.sin(alpha) * (1.0 if A == 0 else A / (A + 2 * math.cos(alpha)))
        assert CL == pytest.approx(expected, rel=1e-12)
        assert CM == pytest.approx(-CL / 4, rel=1e-12)
        assert CDi == (0.0 if A == 0 else pytest.approx(CL**2 / (math.pi * A), rel=1e-12))
        q, area = 0.5 * case.rho * 100.0, case.S_ref / (NC * NS)
        assert np.sum(dp) * area / (q * case.S_ref) == pytest.approx(CL, rel=1e-12)
        assert np.all(np.diff(dp.reshape(NS, NC), axis=1) < 0)   # peaks at the leading edge
