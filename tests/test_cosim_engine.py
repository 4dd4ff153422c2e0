"""Engines that only step and copy couple the FMU pair with the SSP exactly as build_fmus.py
--ssp writes it, nothing set by hand: the structure pairs each pressure field with its
shape, ramps while the flow changes and accelerates its equilibria by IQN-ILS at a constant
flow (memwing.engine_coupling). libcosim, ecos and plain fmpy loops in Gauss–Seidel and
Jacobi order reach memwing run's answer, in at most twice its aero steps."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import build_fmus
import orchestrator
from orchestrator import fmu as driver
from orchestrator.fmu import LoadedFMU

ROOT = Path(__file__).resolve().parents[1]
RUNNER = ROOT / "tests" / "engine_runner.py"
TOL = 3e-8


def built(tmp_path_factory, case, mesh):
    """The FMUs, SSP and OSP files of build_fmus.py --ssp, and memwing run's result."""
    out = tmp_path_factory.mktemp(f"{case}-{mesh}")
    assert build_fmus.main(["--case", case, "--mesh", mesh, "--out", str(out / "fmus"), "--ssp"]) == 0
    nc, ns = map(int, mesh.split("x"))
    reference = orchestrator.run(case, mesh=(nc, ns), fmu_dir=out / "cache")
    assert reference.converged
    return out / "fmus", reference


def aero_steps(result) -> int:
    """memwing run's lattice solves: explicit steps plus implicit iterations, over all levels."""
    return result.n_explicit_steps + result.n_implicit_iterations + sum(
        level["n_explicit_steps"] + level["n_implicit_iterations"] for level in result.levels)


def engine(name, path) -> dict:
    run = subprocess.run([sys.executable, str(RUNNER), name, str(path)], capture_output=True, text=True,
                         timeout=1800)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def fmpy_loop(folder, order) -> dict:
    """A plain fmpy host: nothing set, the positions, dp and the pairing variables copied."""
    S = LoadedFMU(folder / "MembraneStructure.fmu").initialize()
    A = LoadedFMU(folder / "VortexLattice.fmu").initialize()
    step = driver.gauss_seidel_step if order == "gauss-seidel" else driver.jacobi_step
    try:
        steps = 0
        while not S.get_boolean("converged") and steps < build_fmus.default_stop_time(build_fmus.RAMP_TIME):
            step(S, A, float(steps), 1.0)
            steps += 1
        return dict(steps=steps, converged=S.get_boolean("converged"), residual=S.get("residual"),
                    interface=S.get("interface_residual"), **{k: A.get(k) for k in ("CL", "CDi", "CM_le")})
    finally:
        S.close()
        A.close()


def assert_reaches(out, reference, steps):
    assert out["converged"] and out["residual"] < 1e-10 and out["interface"] < 1e-8, out
    for key in ("CL", "CDi", "CM_le"):
        assert out[key] == pytest.approx(reference.coefficients[key], rel=TOL), (key, out)
    assert out["steps"] <= 2 * steps, (out["steps"], steps)


@pytest.fixture(scope="module")
def sail12(tmp_path_factory):
    return built(tmp_path_factory, "sail", "12x12")


@pytest.mark.parametrize("name", ["libcosim", "ecos"])
def test_an_engine_converges_with_the_ssp_as_written(sail12, name):
    folder, reference = sail12
    assert_reaches(engine(name, folder / "VortexLattice.ssp"), reference, aero_steps(reference))


@pytest.mark.parametrize("order", ["gauss-seidel", "jacobi"])
def test_a_plain_fmpy_loop_converges_in_either_order(sail12, order):
    folder, reference = sail12
    assert_reaches(fmpy_loop(folder, order), reference, aero_steps(reference))


def test_libcosim_takes_its_own_system_file_too(sail12):
    folder, reference = sail12
    assert_reaches(engine("libcosim-osp", folder / "VortexLattice_OspSystemStructure.xml"), reference,
                   aero_steps(reference))


@pytest.mark.slow
@pytest.mark.parametrize("case, mesh", [("sail", "24x24"), ("rectangular", "24x24")])
def test_the_engines_converge_on_the_papers_lattices(tmp_path_factory, case, mesh):
    folder, reference = built(tmp_path_factory, case, mesh)
    steps = aero_steps(reference)
    for name in ("libcosim", "ecos"):
        assert_reaches(engine(name, folder / "VortexLattice.ssp"), reference, steps)
    for order in ("gauss-seidel", "jacobi"):
        assert_reaches(fmpy_loop(folder, order), reference, steps)


def test_the_uniformly_loaded_square_converges_under_libcosim(tmp_path_factory):
    folder, reference = built(tmp_path_factory, "square", "8x8")
    out = engine("libcosim", folder / "UniformPressure.ssp")
    assert out["converged"] and out["residual"] < 1e-10, out


def test_a_strip_theory_model_without_the_shape_counter_converges_under_libcosim(tmp_path):
    """A third-party aero model whose dp carries no shape counter (the connection left out):
    the structure pairs every other step, and says so in its log."""
    script = ROOT / "examples" / "strip_theory" / "strip_theory.py"
    assert build_fmus.main(["--case", "rectangular", "--mesh", "8x8", "--out", str(tmp_path / "fmus")]) == 0
    strips = build_fmus.build_aero(script, "rectangular", 8, 8, tmp_path / "strips")
    reference = orchestrator.run("rectangular", mesh=(8, 8), aero=strips, fmu_dir=tmp_path / "cache")
    fmus = {"MembraneStructure": tmp_path / "fmus" / "MembraneStructure.fmu", "StripTheory": strips}
    without_counter = tuple(link for link in build_fmus.PAIRING if link[1] not in ("shape_id", "dp_shape_id"))
    ssp = build_fmus.write_ssp(fmus, 8, 8, "StripTheory", tmp_path / "strips.ssp", pairing=without_counter,
                               stop_time=build_fmus.default_stop_time(build_fmus.RAMP_TIME))
    out = engine("libcosim", ssp)
    assert out["converged"] and out["CL"] == pytest.approx(reference.CL, rel=TOL), out


def test_no_output_depends_directly_on_an_input(sail12):
    """Engines that look for algebraic loops (OMSimulator) find none."""
    from lxml import etree

    folder, _ = sail12
    for fmu in folder.glob("*.fmu"):
        root = etree.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))
        unknowns = root.findall("ModelStructure/Outputs/Unknown")
        assert unknowns and all(u.get("dependencies") == "" for u in unknowns), fmu.name


def test_the_ssp_carries_what_other_engines_need(sail12):
    folder, _ = sail12
    ssd = zipfile.ZipFile(folder / "VortexLattice.ssp").read("SystemStructure.ssd").decode()
    assert 'stopTime="620.0"' in ssd                                 # the ramp and the iterations
    assert '<oms:FixedStepMaster description="oms-ma" stepSize="1"/>' in ssd  # OMSimulator's command line
    for name in ("shape_id", "dp_shape_id", "V_used"):
        assert f'endConnector="{name}"' in ssd


def test_memwing_run_switches_the_structures_coupling_off(sail12):
    """memwing's own master takes one Newton iteration per step and steps the speed itself."""
    folder, reference = sail12
    S = driver.load(folder / "MembraneStructure.fmu")
    A = driver.load(folder / "VortexLattice.fmu")
    try:
        assert S.get_integer("coupling") == 0 and A.get("ramp_time") == 0.0
        S.set("dp", np.full(S.refs("dp").size, 1.0))
        S.step(0.0, 1.0)
        assert S.get_integer("iteration") == 1
    finally:
        S.close()
        A.close()
