"""Planforms given by spanwise sections (memwing.mesh.sections, shape = "sections" in a case
file): the lattice rule, the right-triangle sail as two sections bit for bit, a cranked wing
built by hand, node sets, reference values, every mistake named, and lattices that are not
flat (leading edges with a height)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import orchestrator
from memwing import cases, mesh, nondim
from memwing import membrane as mb
from memwing.newton import NewtonSolver
from memwing.vortex_lattice import VortexLattice

ROOT = Path(__file__).resolve().parents[1]
WINGS = ROOT / "examples" / "wings"
CRANKED = {"le": [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 2.5, 0.0]], "chord": [1.0, 1.0, 0.4]}


def stations_toml(le, chord) -> str:
    return "sections = [" + ", ".join(f"{{le = {list(map(float, p))}, chord = {float(c)}}}"
                                      for p, c in zip(le, chord)) + "]"


def case_text(stations: str, supports='perimeter = "xyz"', mesh_keys="nc = 4\nns = 6", extra="") -> str:
    return (f'[planform]\nshape = "sections"\n{stations}\n[mesh]\n{mesh_keys}\n[supports]\n{supports}\n'
            '[material]\nE = 1.0e9\nnu = 0.3\nthickness = 2.0e-4\n[flow]\nalpha_deg = 5.0\nPi1 = 20.0\n' + extra)


def write(tmp_path, text, name="wing.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def sail_as_sections(tmp_path) -> Path:
    """examples/cases/sail.toml with its planform written as two sections."""
    text = (ROOT / "examples" / "cases" / "sail.toml").read_text()
    old = 'shape = "triangle"\nfoot = 1.0\nluff = 2.0'
    assert old in text
    return write(tmp_path, text.replace(old, 'shape = "sections"\n' + stations_toml(
        [[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]], [1.0, 0.0])), "sail_sections.toml")


# ----------------------------------------------------------------------- the triangle, bit for bit
@pytest.mark.parametrize("kind", mesh.SPACINGS)
@pytest.mark.parametrize("foot, luff, nc, ns", [(1.0, 2.0, 8, 8), (1.3, 2.7, 5, 7), (0.37, 5.1, 3, 11)])
def test_a_right_triangle_as_two_sections_is_the_triangle_bit_for_bit(kind, foot, luff, nc, ns):
    """The sail's lattice by its own formula (x = t foot (1 - y / luff), y = luff s) and as
    two sections: the same numbers, the same node sets."""
    m = mesh.sections([[0.0, 0.0, 0.0], [0.0, luff, 0.0]], [foot, 0.0], nc, ns, kind, kind)
    T, Y = np.meshgrid(mesh.spacing(nc, kind), luff * mesh.spacing(ns, kind))
    by_formula = np.stack([T * (foot * (1.0 - Y / luff)), Y, np.zeros_like(T)], axis=-1).reshape(-1, 3)
    assert np.array_equal(m.nodes, by_formula)
    triangle = mesh.triangle(foot, luff, nc, ns, kind, kind)
    assert np.array_equal(m.nodes, triangle.nodes)
    assert m.node_sets.keys() == triangle.node_sets.keys()
    for name, nodes in triangle.node_sets.items():
        assert np.array_equal(m.node_sets[name], nodes), name


def test_the_sail_file_as_sections_is_the_sails_case(tmp_path):
    sections, sail = cases.get(str(sail_as_sections(tmp_path)), nc=8, ns=8), cases.get("sail", nc=8, ns=8)
    assert np.array_equal(sections.mesh.nodes, sail.mesh.nodes)
    assert all(np.array_equal(sections.mesh.node_sets[k], v) for k, v in sail.mesh.node_sets.items())
    assert (sections.S_ref, sections.c_ref, sections.span) == (sail.S_ref, sail.c_ref, sail.span) == (1.0, 1.0, 2.0)
    assert sections.constraints == sail.constraints
    assert sections.moment_point == (0.0, 0.0, 0.0)       # the tack, the sail's default too


@pytest.mark.slow
def test_the_sail_as_sections_gives_the_sails_coefficients_bit_for_bit(tmp_path):
    fmus = tmp_path / "fmus"
    sail = orchestrator.run("sail", mesh=(8, 8), fmu_dir=fmus)
    sections = orchestrator.run(sail_as_sections(tmp_path), mesh=(8, 8), fmu_dir=fmus)
    assert sail.converged and sections.converged
    for key in ("CL", "CDi", "CM_le"):
        assert sections.coefficients[key] == sail.coefficients[key], key
    assert np.array_equal(sections.positions, sail.positions)


def test_the_stations_as_an_array_of_tables_are_the_same_list(tmp_path):
    tables = "".join(f"[[planform.sections]]\nle = {p}\nchord = {c}\n" for p, c in zip(CRANKED["le"], CRANKED["chord"]))
    inline = case_text(stations_toml(CRANKED["le"], CRANKED["chord"]))
    headers = inline.replace(stations_toml(CRANKED["le"], CRANKED["chord"]) + "\n", "").replace("[mesh]", tables + "[mesh]")
    a, b = cases.load(write(tmp_path, inline, "a.toml"))[0], cases.load(write(tmp_path, headers, "b.toml"))[0]
    assert np.array_equal(a.mesh.nodes, b.mesh.nodes) and (a.S_ref, a.c_ref, a.span) == (b.S_ref, b.c_ref, b.span)


# ----------------------------------------------------------------------- the lattice rule
def test_a_cranked_wing_is_the_lattice_built_by_hand():
    """Three stations, 9 spanwise panels: the segments of 1 m and 1.5 m take 9 x 1/2.5 = 3.6
    and 5.4 panels, rounded down 3 and 5, and the one left over goes to the larger
    remainder, the inboard one: 4 and 5, each uniform within; x_le and the chord are linear
    in y between stations, x = x_le + t c."""
    nc, ns = 4, 9
    m = mesh.sections(CRANKED["le"], CRANKED["chord"], nc, ns)
    y = np.concatenate([np.linspace(0.0, 1.0, 5)[:-1], np.linspace(1.0, 2.5, 6)])
    x_le = np.where(y <= 1.0, 0.0, 0.6 * (y - 1.0) / 1.5)
    c = np.where(y <= 1.0, 1.0, 1.0 - 0.6 * (y - 1.0) / 1.5)
    t = np.linspace(0.0, 1.0, nc + 1)
    expected = np.zeros((ns + 1, nc + 1, 3))
    expected[..., 0] = x_le[:, None] + t[None, :] * c[:, None]
    expected[..., 1] = y[:, None]
    np.testing.assert_allclose(m.nodes, expected.reshape(-1, 3), rtol=0, atol=1e-15)
    # with cosine spacing along the span: cosine within each segment
    m = mesh.sections(CRANKED["le"], CRANKED["chord"], nc, ns, spanwise="cosine")
    s = lambda n: 0.5 * (1 - np.cos(np.pi * np.arange(n + 1) / n))  # noqa: E731
    y = np.concatenate([s(4)[:-1], 1.0 + 1.5 * s(5)])
    np.testing.assert_allclose(m.grid()[:, 0, 1], y, rtol=0, atol=1e-15)


def test_panels_are_shared_by_the_segments_lengths_one_at_least():
    assert mesh.segment_panels([0.0, 1.0, 2.5], 9).tolist() == [4, 5]
    assert mesh.segment_panels([0.0, 1.0, 2.5], 20).tolist() == [8, 12]
    assert mesh.segment_panels([0.0, 0.1, 1.0], 10).tolist() == [1, 9]
    assert mesh.segment_panels([0.0, 1.0, 2.0], 5).tolist() == [3, 2]          # a tie: the first
    assert mesh.segment_panels([0.0, 0.01, 0.02, 1.0], 3).tolist() == [1, 1, 1]
    assert mesh.segment_panels([0.0, 0.01, 0.02, 1.0], 4).tolist() == [1, 1, 2]  # one given back
    with pytest.raises(ValueError, match=r"4 stations need ns >= 3 spanwise panels"):
        mesh.segment_panels([0.0, 1.0, 2.0, 3.0], 2)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", mesh.SPACINGS)
def test_every_station_is_a_lattice_line(seed, kind):
    rng = np.random.default_rng(seed)
    n = rng.integers(2, 7)
    le = np.column_stack([rng.normal(size=n), np.cumsum(rng.uniform(0.05, 2.0, n)), rng.normal(size=n)])
    chord = rng.uniform(0.1, 2.0, n)
    ns = int(rng.integers(n - 1, 4 * n))
    m = mesh.sections(le, chord, 3, ns, spanwise=kind)
    g = m.grid()
    panels = mesh.segment_panels(le[:, 1], ns)
    assert panels.sum() == ns and panels.min() >= 1
    share = ns * np.diff(le[:, 1]) / np.ptp(le[:, 1])
    raised = np.sum(share < 1)                  # segments given their one panel beyond their share
    assert np.all((panels - share < 1) | (panels == 1)) and np.all(share - panels < 1 + raised)
    lines = np.concatenate([[0], np.cumsum(panels)])
    assert np.array_equal(g[lines, 0], le)                             # leading edges, exactly
    assert np.array_equal(g[lines, -1], le + chord[:, None] * [1.0, 0.0, 0.0])   # and trailing edges
    assert np.all(np.diff(g[:, 0, 1]) > 0)


def test_reference_values_of_a_planform_given_by_sections(tmp_path):
    le = [[0.0, 0.0, 0.0], [0.1, 0.7, 0.05], [0.5, 2.0, 0.2], [0.9, 2.6, 0.3]]
    chord = [1.2, 1.0, 0.6, 0.2]
    case = cases.load(write(tmp_path, case_text(stations_toml(le, chord), mesh_keys="nc = 3\nns = 7")))[0]
    y, c = np.array(le)[:, 1], np.array(chord)
    area = sum(0.5 * (c[k] + c[k + 1]) * (y[k + 1] - y[k]) for k in range(3))
    assert case.S_ref == pytest.approx(area, rel=1e-15)
    # the trapezoids are exact for the linear lattice: its panels' area projected on x-y
    lattice = VortexLattice(3, 7).reference(case.mesh.nodes)
    assert lattice["S_ref"] == pytest.approx(area, rel=1e-13)
    assert (case.c_ref, case.span, case.moment_point) == (1.2, 2.6, (0.0, 0.0, 0.0))
    # given ones win; a first chord of 0 has no root chord to offer, so c_ref must be given
    pointed = stations_toml(le, [0.0, 1.0, 0.6, 0.2])
    with pytest.raises(ValueError, match=r"first chord is 0.*give 'c_ref' in \[reference\]"):
        cases.load(write(tmp_path, case_text(pointed), "p.toml"))
    given = cases.load(write(tmp_path, case_text(pointed, extra="[reference]\nc_ref = 0.8\nmoment_point = [0.2, 1.0, 0.0]\n"), "g.toml"))[0]
    assert (given.c_ref, given.moment_point) == (0.8, (0.2, 1.0, 0.0))


# ----------------------------------------------------------------------- node sets
def test_node_sets_are_the_edges_also_by_the_sails_names():
    m = mesh.sections(CRANKED["le"], CRANKED["chord"], 4, 9)
    k = lambda i, j: np.asarray(j) * 5 + np.asarray(i)  # noqa: E731
    assert np.array_equal(m.node_sets["leading_edge"], k(0, np.arange(10)))
    assert np.array_equal(m.node_sets["trailing_edge"], k(4, np.arange(10)))
    assert np.array_equal(m.node_sets["root"], k(np.arange(5), 0))
    assert np.array_equal(m.node_sets["tip"], k(np.arange(5), 9))
    assert m.node_sets["le_tip"].tolist() == [45] and m.node_sets["te_tip"].tolist() == [49]
    assert len(m.node_sets["perimeter"]) == 2 * 5 + 2 * 8
    for sail, name in mesh.SAIL_NAMES.items():
        assert np.array_equal(m.node_sets[sail], m.node_sets[name])
    assert np.array_equal(m.representative, np.arange(m.n_nodes))      # no chord of 0: nothing tied


def test_a_chord_of_zero_at_either_end_ties_the_nodes_there():
    m = mesh.sections([[0.3, -1.0, 0.0], [0.0, 0.0, 0.0], [0.3, 1.0, 0.0]], [0.0, 1.0, 0.0], 4, 6)
    rep = m.representative
    assert np.all(rep[m.node_sets["root"]] == m.node_sets["le_root"][0])
    assert np.all(rep[m.node_sets["tip"]] == m.node_sets["le_tip"][0])
    inside = np.setdiff1d(np.arange(m.n_nodes), np.concatenate([m.node_sets["root"], m.node_sets["tip"]]))
    assert np.array_equal(rep[inside], inside)


# ----------------------------------------------------------------------- every mistake named
BAD = [
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}]", r"'sections' in \[planform\]: a planform needs two stations at least, got 1"),
    ("sections = []", r"two stations at least, got 0"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = nan}]",
     r"'chord' at station 1 must be a finite number, got nan"),
    ("sections = [{le = [0.0, 0.0, inf], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = 1.0}]",
     r"'le' at station 0 must be a finite number, got inf"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = -0.5}]",
     r"the chord at station 1 must be finite and >= 0, got -0.5"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = 0.0}, "
     "{le = [0.0, 2.0, 0.0], chord = 1.0}]", r"the chord at station 1 is 0: only the first or the last"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = 1.0}, "
     "{le = [0.0, 1.0, 0.0], chord = 1.0}]", r"y at station 2 \(1.0\) must be above y at station 1 \(1.0\)"),
    ("sections = [{le = [0.0, 1.0, 0.0], chord = 1.0}, {le = [0.0, 0.0, 0.0], chord = 1.0}]",
     r"y at station 1 \(0.0\) must be above y at station 0 \(1.0\)"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0, twist = 2.0}, {le = [0.0, 1.0, 0.0], chord = 1.0}]",
     r"'twist' at station 0 is no key of a station, which takes le, chord"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0]}]", r"'chord' at station 1 is missing"),
    ("sections = [{le = [0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = 1.0}]",
     r"'le' at station 0 must be three numbers \[x, y, z\] in m, got \[0.0, 0.0\]"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, \"one\", 0.0], chord = 1.0}]",
     r"'le' at station 1 must be a finite number, got 'one'"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, [0.0, 1.0, 0.0, 1.0]]", r"must be a list of tables .* at station 1"),
    ("sections = {le = [0.0, 0.0, 0.0], chord = 1.0}", r"'sections' in \[planform\] must be a list"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 0.0}, {le = [0.0, 1.0, 0.0], chord = 0.0}]", r"the planform has no area"),
    (stations_toml([[0, y, 0] for y in range(8)], [1.0] * 8), r"8 stations need ns >= 7 spanwise panels .* got ns = 6"),
    ("sections = [{le = [0.0, 0.0, 0.0], chord = 1.0}, {le = [0.0, 1.0, 0.0], chord = 1.0}]\nchord = 1.0",
     r"'chord' in \[planform\] does not apply to a planform given by sections"),
    ("", r"a planform given by sections needs 'sections' in \[planform\]"),
]


@pytest.mark.parametrize("stations, message", BAD)
def test_every_mistake_in_the_stations_is_named(tmp_path, stations, message):
    with pytest.raises(ValueError, match=message):
        cases.load(write(tmp_path, case_text(stations)))


def test_the_library_names_the_same_mistakes():
    with pytest.raises(ValueError, match="one leading-edge point"):
        mesh.sections([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [1.0], 2, 2)
    with pytest.raises(ValueError, match="as numbers"):
        mesh.sections([[0.0, 0.0, 0.0], [0.0, 1.0]], [1.0, 1.0], 2, 2)
    with pytest.raises(ValueError, match=r"the leading edge at station 1 must be finite"):
        mesh.sections([[0.0, 0.0, 0.0], [0.0, 1.0, np.nan]], [1.0, 1.0], 2, 2)


# ----------------------------------------------------------------------- lattices that are not flat
def rolled(theta: float, n: int) -> mesh.Mesh:
    """The unit square turned by theta about the x axis, as two sections."""
    return mesh.sections([[0.0, 0.0, 0.0], [0.0, math.cos(theta), math.sin(theta)]], [1.0, 1.0], n, n)


def test_a_membrane_turned_out_of_the_x_y_plane_deflects_turned_with_it():
    """The element works in its initial local frame: the clamped square turned by 25 degrees
    about x and loaded by the same follower pressure takes the flat one's displacements,
    turned; unloaded, neither has an internal force."""
    E, d, theta = 1.0e6, 1.0e-3, math.radians(25.0)
    R = np.array([[1, 0, 0], [0, math.cos(theta), -math.sin(theta)], [0, math.sin(theta), math.cos(theta)]])
    p = nondim.dynamic_pressure(10.0, E, d, 1.0)
    u = []
    for m in (rolled(0.0, 8), rolled(theta, 8)):
        M = mb.Membrane(m, E, 0.3, d, {"perimeter": "xyz"}, span=1.0)
        assert np.abs(M.internal_force()).max() == 0.0
        NewtonSolver(M).load_stepping(p, n_steps=10, prestrain=1e-3)
        u.append(M.u.copy())
    assert np.abs(u[0]).max() > 0.02
    np.testing.assert_allclose(u[1], u[0] @ R.T, rtol=0, atol=1e-12)


def test_a_v_shaped_membrane_deflects_symmetrically():
    """Dihedral: two panels rising 20 degrees either side of y = 0 give a kinked lattice of flat
    trapezoids; clamped all round under a pressure it deflects as its mirror image."""
    h = math.tan(math.radians(20.0))
    m = mesh.sections([[0.0, -1.0, h], [0.0, 0.0, 0.0], [0.0, 1.0, h]], [1.0, 1.0, 1.0], 6, 8)
    n = mesh.panel_normals(m.grid())
    assert np.ptp(n[..., 1] / np.linalg.norm(n, axis=-1)) > 0.6           # two planes, 40 degrees apart
    M = mb.Membrane(m, 1.0e6, 0.3, 1.0e-3, {"perimeter": "xyz"}, span=2.0)
    NewtonSolver(M).load_stepping(nondim.dynamic_pressure(10.0, 1.0e6, 1.0e-3, 2.0), n_steps=10, prestrain=1e-3)
    u = M.u.reshape(9, 7, 3)
    mirror = u[::-1] * [1.0, -1.0, 1.0]
    assert np.abs(u).max() > 0.01
    np.testing.assert_allclose(u, mirror, rtol=0, atol=1e-10)


def test_transfer_between_lattices_with_a_height():
    le, chord = [[0.3, -1.3, -0.75], [0.0, 0.0, 0.0], [0.3, 1.3, -0.75]], [0.5, 1.0, 0.5]
    coarse, fine = mesh.sections(le, chord, 4, 6), mesh.sections(le, chord, 7, 10)
    field = lambda m: np.column_stack([1 + m.nodes[:, 0] - 2 * m.nodes[:, 1], 3 * m.nodes[:, 1]])  # noqa: E731
    np.testing.assert_allclose(mesh.transfer(coarse, field(coarse), fine), field(fine), atol=1e-12)
    # a lattice folded over the x-y plane (a rectangle's y < 0 half turned up over its other
    # half) names some (x, y) twice: refused
    flat = mesh.rectangle(1.0, 2.0, 2, 4)
    nodes = flat.nodes.copy()
    nodes[:, 1], nodes[:, 2] = np.abs(flat.nodes[:, 1]), -np.minimum(flat.nodes[:, 1], 0.0)
    with pytest.raises(ValueError, match="without a fold"):
        mesh.transfer(flat.with_nodes(nodes), field(flat), flat)


KITE = case_text(stations_toml([[0.3, -1.299, -0.75], [0.1, -0.75, -0.201], [0.0, 0.0, 0.0], [0.1, 0.75, -0.201],
                                [0.3, 1.299, -0.75]], [0.5, 0.85, 1.0, 0.85, 0.5]),
                 supports='leading_edge = "xyz"\nside_edges = "xyz"', mesh_keys="nc = 8\nns = 8",
                 extra="[reference]\nc_ref = 1.0\nmoment_point = [0.0, 0.0, 0.0]\n")


@pytest.mark.slow
def test_a_kite_with_a_curved_leading_edge_runs_and_is_sequenced(tmp_path):
    """A full-span kite whose leading edge arcs down to its tips: coupled through the FMUs it
    converges, and started from a coarser lattice (mesh.transfer over the x-y plane) it
    finds the same equilibrium."""
    file, fmus = write(tmp_path, KITE, "kite.toml"), tmp_path / "fmus"
    cold = orchestrator.run(file, fmu_dir=fmus)
    warm = orchestrator.run(file, sequence=[(4, 4)], fmu_dir=fmus)
    assert cold.converged and warm.converged and "mesh sequencing" in warm.notes[0]
    assert 0.2 < cold.CL < 0.6 and cold.CDi > 0
    for key in ("CL", "CDi", "CM_le"):
        assert warm.coefficients[key] == pytest.approx(cold.coefficients[key], rel=1e-8)


def test_an_automatic_level_too_coarse_for_the_stations_is_left_out(tmp_path, monkeypatch):
    """Six stations need five spanwise panels: the automatic 4 x 4 level of an 8 x 8 lattice
    cannot be made, so the lattice ramps from rest, as if no level had been chosen."""
    from orchestrator import api, sequencing

    le = [[0.0, y, 0.0] for y in (0.0, 0.4, 0.8, 1.2, 1.6, 2.0)]
    file = write(tmp_path, case_text(stations_toml(le, [1.0, 0.9, 0.8, 0.7, 0.6, 0.5]), mesh_keys="nc = 8\nns = 8"))
    monkeypatch.setattr(sequencing, "SEQUENCE_ABOVE", 16)
    monkeypatch.setattr(sequencing, "SEQUENCE_COARSEST", 16)
    assert sequencing.auto_sequence(8, 8) == [(4, 4)]
    assert not api.builds(file, (4, 4)) and api.builds(file, (4, 5))
    result = orchestrator.run(file, fmu_dir=tmp_path / "fmus")
    assert result.converged and not result.levels and result.n_explicit_steps > 0
    assert not any("mesh sequencing" in note for note in result.notes)


def test_bending_on_a_lattice_with_a_height_is_refused_before_any_build(tmp_path):
    """The plate term is written for a flat membrane: refused with the command's exit 2."""
    file = write(tmp_path, KITE.replace("thickness = 2.0e-4", "thickness = 2.0e-4\nbending = true"), "kite.toml")
    with pytest.raises(ValueError, match="the bending stiffness needs a flat initial membrane"):
        orchestrator.run(file, fmu_dir=tmp_path / "fmus")
    assert not (tmp_path / "fmus").exists()


def test_the_examples_are_what_they_say():
    """The roach sail: the paper's sail's luff, foot and supports, its leech convex (the
    trailing edge x = c(y) concave in y) and beyond the straight leech, deepest at
    mid-height; the cranked wing: its crank on a lattice line."""
    roach, sail = cases.get(str(WINGS / "roach_sail.toml")), cases.get("sail")
    g = roach.mesh.grid()
    y, chord = g[:, 0, 1], g[:, -1, 0] - g[:, 0, 0]
    assert roach.constraints == sail.constraints and (roach.span, roach.c_ref) == (2.0, 1.0)
    assert np.all(g[:, 0, 0] == 0.0) and chord[-1] == 0.0
    slopes = np.diff(chord) / np.diff(y)
    assert np.all(np.diff(slopes) <= 1e-12)                               # convex leech
    roach_depth = chord - (1.0 - y / 2.0)
    assert np.all(roach_depth[1:-1] > 0) and y[np.argmax(roach_depth)] == 1.0
    assert roach.S_ref == pytest.approx(1.06, rel=1e-14)
    wing = cases.get(str(WINGS / "cranked_wing.toml"))
    assert mesh.segment_panels([0.0, 1.0, 2.5], wing.mesh.ns).tolist() == [8, 12]
    assert wing.mesh.grid()[8, 0, 1] == 1.0 and wing.S_ref == pytest.approx(1.0 + 0.5 * 1.4 * 1.5, rel=1e-14)
