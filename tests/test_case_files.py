"""Case files: the format (every key, every error), the paper's cases as files, and users'
own wings run from a file, from orchestrator.run and from a Case built in Python, alike."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import orchestrator
from memwing import case_file, cases, mesh
from memwing import options
from orchestrator import api, cli

ROOT = Path(__file__).resolve().parents[1]
WINGS = ROOT / "examples" / "wings"


def write(tmp_path, text, name="wing.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


BASE = """
[planform]
shape = "rectangle"
chord = 1.0
span = 4.0
[mesh]
nc = 4
ns = 6
[supports]
perimeter = "xyz"
[material]
E = 1.0e9
nu = 0.3
thickness = 2.0e-4
[flow]
alpha_deg = 5.0
Pi1 = 20.0
"""


# ----------------------------------------------------------------------- the paper's cases
def test_paper_cases_are_the_papers_configurations():
    sail = cases.get("sail")
    assert np.array_equal(sail.mesh.nodes, mesh.triangle(1.0, 2.0, 24, 24).nodes)
    assert sail.constraints == {"luff": "xz", "head": "xyz", "clew": "xyz"}
    assert (sail.span, sail.S_ref, sail.c_ref, sail.Pi1, sail.nu) == (2.0, 1.0, 1.0, 17.0, 0.5)
    assert sail.alpha == math.radians(20.0) and sail.analysis == "aeroelastic"
    rect = cases.get("rectangular")
    assert np.array_equal(rect.mesh.nodes, mesh.rectangle(1.0, 2.0, 16, 16).nodes)
    assert rect.constraints == {"leading_edge": "xyz", "side_edges": "xyz"}
    assert (rect.span, rect.S_ref, rect.Pi1, rect.nu) == (2.0, 2.0, 15.0, 0.5)
    ell = cases.get("elliptic", aspect_ratio=8.0)
    b = math.pi * 8.0 / 4.0
    assert ell.analysis == "rigid" and ell.span == pytest.approx(b, rel=1e-15)
    assert ell.S_ref == pytest.approx(math.pi * b / 4.0, rel=1e-15)
    assert np.allclose(ell.mesh.nodes, mesh.ellipse(1.0, b, 8, 40, "uniform", "cosine").nodes, atol=1e-15)
    square = cases.get("square", Pi1=5.0)
    assert square.analysis == "uniform-pressure" and square.aero == "UniformPressure"
    assert square.q == pytest.approx(1e9 * 2e-4 / 125.0, rel=1e-15)


def test_case_round_trips_exactly_through_its_dict():
    for name in cases.PAPER_CASES_NAMES:
        case = cases.get(name, nc=5, ns=7)
        data = json.loads(json.dumps(case.to_dict()))
        again = cases.Case.from_dict(data)
        assert again.to_dict() == case.to_dict()
        assert np.array_equal(again.mesh.nodes, case.mesh.nodes)


# ----------------------------------------------------------------------- the format
def test_defaults_and_derived_values(tmp_path):
    case, solver = cases.load(write(tmp_path, BASE))
    assert case.name == "wing" and solver == {}
    assert (case.S_ref, case.c_ref, case.span, case.rho) == (4.0, 1.0, 4.0, 1.225)
    assert case.pretension == 0.0 and case.moment_point is None
    speed, _ = cases.load(write(tmp_path, BASE.replace("Pi1 = 20.0", "V_inf = 9.0"), "v.toml"))
    assert speed.V_final == pytest.approx(9.0, rel=1e-14)
    pre, _ = cases.load(write(tmp_path, BASE.replace("thickness = 2.0e-4", "thickness = 2.0e-4\nPi2 = 0.5"), "p.toml"))
    assert pre.Pi2 == pytest.approx(0.5, rel=1e-14)


def test_overrides_by_dotted_key_drop_the_other_of_a_pair(tmp_path):
    path = write(tmp_path, BASE.replace("Pi1 = 20.0", "V_inf = 9.0"))
    case, _ = cases.load(path, {"flow.Pi1": 12.0, "mesh.nc": 3, "material.E": 2e9})
    assert case.Pi1 == 12.0 and case.mesh.nc == 3 and case.E == 2e9
    assert cases.get(str(path), aspect_ratio=2.0).span == 2.0


@pytest.mark.parametrize("change, message", [
    (("[mesh]", "[mesh]\nnx = 3"), r"unknown key 'nx' in \[mesh\]"),
    (("shape = \"rectangle\"", "shape = \"hexagon\""), r"unknown shape 'hexagon'"),
    (("chord = 1.0\n", ""), r"a rectangle needs 'chord'"),
    (("chord = 1.0", "chord = 1.0\nfoot = 2.0"), r"'foot' in \[planform\] does not apply to a rectangle"),
    (("span = 4.0", "span = 4.0\naspect_ratio = 2.0"), r"one of 'span' or 'aspect_ratio'"),
    (("chord = 1.0", "chord = -1.0"), r"'chord' in \[planform\] must be positive"),
    (("nc = 4", "nc = 4.5"), r"'nc' in \[mesh\] must be an integer"),
    (("nc = 4", "nc = 0"), r"'nc' in \[mesh\] must be a positive integer"),
    (("[mesh]", "[mesh]\nchordwise = \"log\""), r"'chordwise' in \[mesh\] must be one of"),
    (("perimeter = \"xyz\"", "perimeter = \"xyw\""), r"'perimeter' in \[supports\] must name"),
    (("perimeter = \"xyz\"", "luff = \"xz\""), r"unknown node set 'luff'"),
    (("perimeter = \"xyz\"", ""), r"\[supports\] is empty"),
    (("E = 1.0e9\n", ""), r"missing key 'E' in \[material\]"),
    (("nu = 0.3", "nu = \"soft\""), r"'nu' in \[material\] must be a finite number"),
    (("nu = 0.3", "nu = 0.7"), r"Poisson's ratio"),
    (("Pi1 = 20.0", ""), r"'V_inf' \(m/s\) or 'Pi1'"),
    (("Pi1 = 20.0", "Pi1 = 20.0\nV_inf = 3.0"), r"one of 'V_inf' or 'Pi1'"),
    (("alpha_deg = 5.0", "alpha_deg = 95.0"), r"alpha must be finite and below 90"),
    (("[flow]", "[wind]\nspeed = 3\n[flow]"), r"unknown key 'wind'"),
    (("[flow]", "[solver]\nsteps = 3\n[flow]"), r"unknown key 'steps' in \[solver\]"),
    (("[planform]", "analysis = \"cfd\"\n[planform]"), r"unknown analysis 'cfd'"),
])
def test_every_mistake_is_named(tmp_path, change, message):
    old, new = change
    assert old in BASE
    with pytest.raises(ValueError, match=message):
        cases.load(write(tmp_path, BASE.replace(old, new, 1)))


def test_unreadable_files_are_named(tmp_path):
    with pytest.raises(ValueError, match="cannot read case file"):
        cases.load(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="is not valid TOML"):
        cases.load(write(tmp_path, "[planform\nshape = 1"))
    with pytest.raises(ValueError, match="unknown case 'wing'"):
        cases.load("wing")


def test_quadrilateral_lattice_fills_its_corners():
    corners = [[0.0, 0.0], [1.0, 0.0], [1.046, 1.5], [0.546, 1.5]]
    m = mesh.quadrilateral(corners, 5, 7)
    g = m.grid()
    assert np.allclose(g[0, 0, :2], corners[0]) and np.allclose(g[0, -1, :2], corners[1])
    assert np.allclose(g[-1, -1, :2], corners[2]) and np.allclose(g[-1, 0, :2], corners[3])
    area = 0.5 * np.linalg.norm(mesh.panel_normals(g), axis=-1).sum()
    assert area == pytest.approx(0.5 * (1.0 + 0.5) * 1.5, rel=1e-12)   # a trapezium
    assert np.all(mesh.panel_normals(g)[..., 2] > 0)
    for bad in ([[0, 0], [1, 0], [1, 1]], [[0, 0], [0, 1], [1, 1], [1, 0]], [[0, 0], [-1, 0], [-1, 1], [0, 1]]):
        with pytest.raises(ValueError, match="corners|chords"):
            mesh.quadrilateral(bad, 2, 2)


def test_docs_list_every_key():
    text = (ROOT / "docs" / "case_files.md").read_text()
    for table, keys in case_file.SCHEMA.items():
        for key in keys:
            assert re.search(rf"\| `{key}` \|", text), f"docs/case_files.md does not list {table}.{key}"
    for shape in case_file.SHAPES:
        assert f'"{shape}"' in text


def test_solver_keys_are_the_options():
    """The [solver] table takes every option by its name, and a keyword wins over the file."""
    assert set(case_file.SCHEMA["solver"]) == set(options.OPTIONS)
    table = dict(n_steps=10, max_steps=100, tol=1e-9, interface_tol=1e-7, max_iterations=50,
                 acceleration="aitken", omega=0.4, structure_iterations=5, relaxation=0.5, tangent_reuse=0.0,
                 sequence="none")
    settings = options.resolve(table, {"max_iterations": 60})
    assert settings == options.Settings(**{**table, "max_iterations": 60, "sequence": []})
    assert settings.fmu_parameters("MembraneStructure") == {"tangent_reuse": 0.0, "tol": 1e-9, "interface_tol": 1e-7,
                                                           "max_iterations": 60, "structure_iterations": 5}
    assert options.resolve({k: None for k in table}) == options.Settings()
    with pytest.raises(ValueError, match="unknown option 'n_step'"):
        options.resolve({"n_step": 3})
    with pytest.raises(ValueError, match=r"relaxation must lie in \(0, 1\], got 2.0"):
        options.resolve({"relaxation": 2.0})


def test_a_case_files_solver_table_is_checked_where_it_is_read(tmp_path):
    file = tmp_path / "wing.toml"
    file.write_text((WINGS / "ar6_clamped.toml").read_text() + "\n[solver]\nn_step = 3\n")
    with pytest.raises(ValueError, match="unknown key 'n_step' in \\[solver\\]"):
        cases.load(file)
    file.write_text((WINGS / "ar6_clamped.toml").read_text() + "\n[solver]\ntol = \"small\"\n")
    with pytest.raises(ValueError, match="'tol' in \\[solver\\] must be a finite number"):
        cases.load(file)


# ----------------------------------------------------------------------- users' wings, end to end
def python_tapered_wing() -> cases.Case:
    """The wing of examples/wings/tapered_swept.toml on a 6 x 6 lattice, built in Python."""
    corners = [[0.0, 0.0], [1.0, 0.0], [1.046, 1.5], [0.546, 1.5]]
    q = 0.5 * 1.225 * 12.0**2
    from memwing.nondim import pi1

    return cases.Case(name="tapered-swept", mesh=mesh.quadrilateral(corners, 6, 6),
                      constraints={"leading_edge": "xyz", "root": "xyz", "tip": "xyz"},
                      span=1.5, S_ref=1.125, c_ref=1.0, Pi1=pi1(1e9, 2e-4, q, 1.5),
                      alpha=math.radians(8.0), nu=0.4, E=1e9, thickness=2e-4, rho=1.225,
                      moment_point=(0.0, 0.0, 0.0))


@pytest.mark.slow
def test_users_wings_run_alike_from_a_file_the_api_and_python(tmp_path):
    fmu_dir = tmp_path / "fmus"
    file = WINGS / "tapered_swept.toml"
    out = tmp_path / "cli"
    assert cli.main(["run", str(file), "--mesh", "6x6", "--n-steps", "100", "--out", str(out),
                     "--fmu-dir", str(fmu_dir)]) == 0
    from_cli = json.loads((out / "results.json").read_text())
    from_api = orchestrator.run(file, mesh=(6, 6), fmu_dir=fmu_dir)
    from_python = orchestrator.run(python_tapered_wing(), fmu_dir=fmu_dir, n_steps=100)
    assert from_api.converged and from_python.converged
    for key in ("CL", "CDi", "CM_le"):
        assert from_api.coefficients[key] == pytest.approx(from_cli[key], rel=1e-12, abs=1e-14)
        assert from_python.coefficients[key] == pytest.approx(from_cli[key], rel=1e-12, abs=1e-14)
    np.testing.assert_allclose(from_python.positions, from_api.positions, rtol=0, atol=1e-12)
    assert from_cli["CL"] > 0 and from_cli["CM_le"] < 0
    # the result object writes the command's files
    written = from_api.write(tmp_path / "api")
    assert {p.name for p in written.iterdir()} == {p.name for p in out.iterdir()}


@pytest.mark.slow
def test_ar6_rectangle_clamped_all_round(tmp_path):
    wing = cases.Case(name="ar6-clamped", mesh=mesh.rectangle(1.0, 6.0, 4, 12),
                      constraints={"perimeter": "xyz"}, span=6.0, S_ref=6.0, c_ref=1.0,
                      Pi1=20.0, alpha=math.radians(6.0), nu=0.3, E=1e9, thickness=2e-4)
    from_file = orchestrator.run(WINGS / "ar6_clamped.toml", mesh=(4, 12), fmu_dir=tmp_path)
    from_python = orchestrator.run(wing, fmu_dir=tmp_path)
    assert from_file.converged and from_python.converged
    for key in ("CL", "CDi", "CM_le"):
        assert from_python.coefficients[key] == pytest.approx(from_file.coefficients[key], rel=1e-12)
    # clamped all round: the membrane bulges up under the suction and lifts more than the flat plate
    flat = orchestrator.run(replace(wing, name="ar6-rigid", analysis="rigid"), fmu_dir=tmp_path)
    assert from_file.CL > flat.CL > 0


def test_keys_for_overrides():
    assert cases.case_file_key("alpha_deg") == "flow.alpha_deg"
    assert cases.case_file_key("analysis") == "analysis"          # top-level keys as they are
    assert cases.case_file_key("material.E") == "material.E"
    with pytest.raises(ValueError, match="unknown parameter 'foo'.*top-level key"):
        cases.case_file_key("foo")


def test_set_a_top_level_key_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "rigid"
    assert cli.main(["run", "rectangular", "--mesh", "4x4", "--set", "analysis=rigid", "--out", str(out),
                     "--fmu-dir", str(tmp_path / "fmus")]) == 0
    assert json.loads((out / "results.json").read_text())["analysis"] == "rigid"


def test_a_free_rotation_is_refused_before_any_build(tmp_path, capsys):
    """Held along its leading edge only, the rectangle could turn about it: refused with the
    hinge named, before an FMU is built (exit 2, no output folder)."""
    file, fmus = tmp_path / "hinged.toml", tmp_path / "fmus"
    file.write_text('name = "hinged"\n[planform]\nshape = "rectangle"\nchord = 1.0\nspan = 2.0\n'
                    '[mesh]\nnc = 4\nns = 4\n[supports]\nleading_edge = "xyz"\n'
                    '[material]\nE = 1e9\nnu = 0.3\nthickness = 2e-4\n[flow]\nalpha_deg = 6.0\nPi1 = 15.0\n')
    assert cli.main(["run", str(file), "--out", str(tmp_path / "out"), "--fmu-dir", str(fmus)]) == 2
    assert "rotation about the axis along y through (0, 0, 0) m" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not fmus.exists()
    with pytest.raises(ValueError, match="rigid-body motion free"):
        orchestrator.run(file, fmu_dir=fmus)
    assert not fmus.exists()


def test_a_compressible_speed_is_noted(tmp_path):
    """The lattice is incompressible: a run in air beyond Mach 0.3 says so."""
    fast = orchestrator.run("rectangular", mesh=(4, 4), overrides={"analysis": "rigid", "flow.V_inf": 150.0},
                       fmu_dir=tmp_path)
    assert any("Mach 0.44 in air" in note for note in fast.notes)
    slow = orchestrator.run("rectangular", mesh=(4, 4), overrides={"analysis": "rigid", "flow.V_inf": 50.0},
                       fmu_dir=tmp_path)
    assert not any("Mach" in note for note in slow.notes)
