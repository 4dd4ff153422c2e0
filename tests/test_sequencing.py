"""Starting from a given shape (the MembraneStructure FMU's u_start, Membrane.start_from),
carrying a shape between lattices (memwing.mesh.transfer) and mesh sequencing
(orchestrator.run(..., sequence=...)): the same equilibrium as a run from rest."""

from __future__ import annotations

import numpy as np
import pytest

import orchestrator
from memwing import cases, mesh
from memwing.newton import NewtonSolver
from orchestrator.fmu import load
from orchestrator.fmu_cache import build_or_reuse


def test_transfer_reproduces_a_linear_field_and_handles_coincident_nodes():
    coarse, fine = mesh.triangle(1.0, 2.0, 4, 5), mesh.triangle(1.0, 2.0, 9, 7)
    field = lambda m: np.stack([1 + 2 * m.nodes[:, 0] - m.nodes[:, 1], 3 * m.nodes[:, 1],  # noqa: E731
                                0.5 * m.nodes[:, 0] * 0 + 0.25], axis=1)
    np.testing.assert_allclose(mesh.transfer(coarse, field(coarse), fine), field(fine), atol=1e-12)
    # a lattice onto itself is the identity
    np.testing.assert_allclose(mesh.transfer(coarse, field(coarse), coarse), field(coarse), atol=1e-12)
    with pytest.raises(ValueError, match="one row per source node"):
        mesh.transfer(coarse, np.zeros((3, 3)), fine)


def test_transfer_equals_scipys_interpolators_inside_and_outside():
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    coarse, fine = mesh.triangle(1.0, 2.0, 6, 6, chordwise="cosine"), mesh.triangle(1.0, 2.0, 13, 11)
    values = np.random.default_rng(3).normal(size=(coarse.n_nodes, 3))
    own = np.unique(coarse.representative)
    reference = LinearNDInterpolator(coarse.nodes[own, :2], values[own])(fine.nodes[:, :2])
    np.testing.assert_allclose(mesh.transfer(coarse, values, fine), reference, rtol=0, atol=1e-12)
    # nodes outside the source's planform take the nearest source node's values
    wide = mesh.rectangle(2.0, 3.0, 5, 6)         # (no node equally near two source nodes)
    small = mesh.rectangle(1.0, 2.0, 3, 4)
    v = np.random.default_rng(4).normal(size=small.n_nodes)
    out = mesh.transfer(small, v, wide)
    outside = (wide.nodes[:, 0] > 1.0 + 1e-12) | (np.abs(wide.nodes[:, 1]) > 1.0 + 1e-12)
    assert out.shape == (wide.n_nodes,) and outside.any()
    nearest = NearestNDInterpolator(small.nodes[:, :2], v)(wide.nodes[outside, :2])
    np.testing.assert_array_equal(out[outside], nearest)


def test_start_from_zeroes_the_supports_and_ties_coincident_nodes():
    case = cases.get("sail", nc=4, ns=4)
    m = case.membrane()
    u = np.random.default_rng(0).normal(scale=1e-3, size=(m.mesh.n_nodes, 3))
    m.start_from(u)
    head, luff = case.mesh.node_sets["head"], case.mesh.node_sets["luff"]
    assert np.all(m.u[head] == 0) and np.all(m.u[luff][:, [0, 2]] == 0)
    rep = case.mesh.representative
    np.testing.assert_array_equal(m.u, m.u[rep])
    free = (m.dof_eq >= 0) & (rep == np.arange(len(rep)))[:, None]
    np.testing.assert_array_equal(m.u[free], u[free])
    assert NewtonSolver(m).first_prestrain(np.ones(case.mesh.n_panels)) == 0.0     # deformed: no artificial prestrain


def test_structure_fmu_starts_from_u_start(tmp_path):
    case = cases.get("sail", nc=4, ns=4)
    u = np.zeros((case.mesh.n_nodes, 3))
    u[:, 2] = 0.01 * np.sin(np.pi * case.mesh.nodes[:, 0])
    expected = case.membrane()
    expected.start_from(u)
    fmu = load(build_or_reuse(case, tmp_path)["MembraneStructure"],
               {f"u_start_{a}": u[:, c] for c, a in enumerate("xyz")})
    try:
        np.testing.assert_allclose(fmu.positions(), expected.positions, rtol=0, atol=1e-15)
        dp = np.full(case.mesh.n_panels, 2.0)
        fmu.set("dp", dp)
        fmu.step(0.0, 1.0)
        r = NewtonSolver(expected).iterate(dp)
        assert fmu.get("residual") == pytest.approx(r, rel=1e-12)
        np.testing.assert_allclose(fmu.positions(), expected.positions, rtol=0, atol=1e-12)
    finally:
        fmu.close()


@pytest.mark.slow
def test_mesh_sequencing_finds_the_same_equilibrium(tmp_path):
    cold = orchestrator.run("sail", mesh=(8, 8), fmu_dir=tmp_path)
    warm = orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path)
    assert cold.converged and warm.converged
    assert warm.n_explicit_steps == 0 and "mesh sequencing" in warm.notes[0]
    assert "sequence" in warm.time_split_s
    for key in ("CL", "CDi", "CM_le"):
        assert warm.coefficients[key] == pytest.approx(cold.coefficients[key], rel=1e-8)
    np.testing.assert_allclose(warm.positions, cold.positions, rtol=0, atol=1e-7)
    # a start shape far from any equilibrium falls back to the ramp from rest, and says so
    wild = np.random.default_rng(1).normal(scale=0.3, size=(cold.case.mesh.n_nodes, 3))
    again = orchestrator.run("sail", mesh=(8, 8), start=wild, fmu_dir=tmp_path)
    assert again.converged and again.CL == pytest.approx(cold.CL, rel=1e-8)
    assert any("ramped from the undeformed lattice" in note for note in again.notes)
    with pytest.raises(ValueError, match="needs a case file or name"):
        orchestrator.run(cold.case, sequence=[(4, 4)], fmu_dir=tmp_path)


def test_automatic_sequence_halves_fine_lattices_down_to_a_coarse_one():
    from orchestrator.sequencing import auto_sequence

    assert auto_sequence(16, 16) == [] and auto_sequence(8, 32) == []       # up to 256 panels: from rest
    assert auto_sequence(24, 24) == [(12, 12)] and auto_sequence(32, 32) == [(16, 16)]
    assert auto_sequence(48, 48) == [(12, 12), (24, 24)]
    assert auto_sequence(64, 64) == [(16, 16), (32, 32)]
    assert auto_sequence(100, 100) == [(13, 13), (25, 25), (50, 50)]
    assert auto_sequence(48, 24) == [(12, 6), (24, 12)]
    # no level with a side below four panels: a flat wing halves along its span only so far
    assert auto_sequence(8, 200) == [(4, 100)] and auto_sequence(6, 100) == []


def test_a_started_lattice_solves_exactly_from_its_first_solve(tmp_path, monkeypatch):
    """Without a ramp the first lattice solve is already the implicit phase's: exact (a krylov
    solve, on a single-precision LU of its own), not an explicit-phase solve that factorizes
    in double and stores the force velocities for reuse solves that never come."""
    from memwing import exchange, options

    seen = []
    real = exchange.Exchange.advance_aero

    def record(self):
        seen.append((self.aero.get_integer("nc"), self.aero.get_integer("refactor_interval")))
        return real(self)

    monkeypatch.setattr(exchange.Exchange, "advance_aero", record)
    orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path)
    coarse, fine = [i for n, i in seen if n == 4], [i for n, i in seen if n == 8]
    assert coarse[0] == options.Settings().explicit_refactor_interval and coarse[-1] == 1
    assert fine and set(fine) == {1}


def test_a_sequence_option_is_auto_none_or_meshes():
    from memwing.options import check_meshes as sequence_meshes

    assert sequence_meshes("auto") == "auto"
    assert sequence_meshes("none") == sequence_meshes([]) == []
    assert sequence_meshes([(4, 4), np.array([8, 6])]) == [(4, 4), (8, 6)]
    for bad, message in (("4x4", "sequence must be 'auto', 'none' or a list"),
                         (4, "sequence must be 'auto', 'none' or a list"),
                         ([(4, 4, 4)], "two positive integers"), ([4, 4], "two positive integers"),
                         ([(4, 0)], "two positive integers"), ([(4.5, 4)], "two positive integers"),
                         (["4x4"], "two positive integers")):
        with pytest.raises(ValueError, match=message):
            sequence_meshes(bad)
    with pytest.raises(ValueError, match="two positive integers"):
        orchestrator.run("sail", mesh=(8, 8), sequence=[(4, -4)])


def test_an_automatic_sequence_whose_coarse_level_fails_ramps_from_rest(tmp_path, monkeypatch):
    from memwing.exchange import CouplingError
    from orchestrator import api, sequencing

    monkeypatch.setattr(sequencing, "SEQUENCE_ABOVE", 16)
    monkeypatch.setattr(sequencing, "SEQUENCE_COARSEST", 16)
    assert sequencing.auto_sequence(8, 8) == [(4, 4)]
    real = api.run_case

    def coarse_fails(case, *args, **kwargs):
        if case.mesh.nc == 4:
            raise CouplingError("no equilibrium on the coarse level", [{"mesh": "4x4"}])
        return real(case, *args, **kwargs)

    monkeypatch.setattr(api, "run_case", coarse_fails)
    result = orchestrator.run("sail", mesh=(8, 8), fmu_dir=tmp_path)
    assert result.converged and result.n_explicit_steps > 0 and not result.levels
    assert "the 4x4 level failed (no equilibrium on the coarse level)" in result.notes[0]
    assert {row["mesh"] for row in result.history} == {"8x8"} and "sequence" in result.time_split_s
    # a sequence asked for fails the run, with the path that failed
    with pytest.raises(CouplingError, match="no equilibrium on the coarse level") as failed:
        orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path)
    assert failed.value.history == [{"mesh": "4x4"}]


def test_coarse_levels_take_the_compiled_kernels_where_the_finest_level_does(tmp_path, monkeypatch):
    from orchestrator import api

    seen = []
    real = api.run_case

    def record(case, settings, aero, fmu_dir, progress, aero_parameters, start=None, structure_parameters=None):
        seen.append((case.mesh.nc, (structure_parameters or {}).get("compiled_kernels"),
                     (aero_parameters or {}).get("compiled_kernels")))
        return real(case, settings, aero, fmu_dir, progress, aero_parameters, start=start,
                    structure_parameters=structure_parameters)

    monkeypatch.setattr(api, "run_case", record)
    orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path)
    assert seen == [(4, None, None), (8, None, None)]           # 64 panels: NumPy's throughout
    seen.clear()
    monkeypatch.setattr(api, "COMPILED_FROM", 64)                 # as if 8x8 were compiled by size
    result = orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path)
    assert seen == [(4, 1, 1), (8, None, None)] and result.converged
    assert "compiled_kernels" not in result.aero_parameters      # the finest level: by size, as asked
    seen.clear()
    orchestrator.run("sail", mesh=(8, 8), sequence=[(4, 4)], fmu_dir=tmp_path, aero_parameters={"compiled_kernels": 0})
    assert seen == [(4, 1, 0), (8, None, 0)]                       # the caller's own choice is kept


@pytest.mark.slow
def test_command_sequence_option(tmp_path, capsys):
    import csv
    import json

    from orchestrator import cli

    out = tmp_path / "seq"
    assert cli.main(["run", "sail", "--mesh", "8x8", "--sequence", "4x4", "--out", str(out),
                     "--fmu-dir", str(tmp_path)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["n_explicit_steps"] == 0 and "sequence" in data["time_split_s"]
    # the path of every level: the coarse level's ramp and implicit phase, then the fine one's
    (level,) = data["levels"]
    assert level["mesh"] == "4x4" and level["converged"] and level["n_explicit_steps"] == 100
    rows = list(csv.DictReader((out / "history.csv").open()))
    meshes = [r["mesh"] for r in rows]
    n_coarse = meshes.count("4x4")
    assert meshes == ["4x4"] * n_coarse + ["8x8"] * (len(rows) - n_coarse) and n_coarse > 100
    assert {r["phase"] for r in rows[n_coarse:]} == {"implicit"}
    assert len(data["residual_history"]) == len([r for r in rows if not r["event"]])
    cold = orchestrator.run("sail", mesh=(8, 8), fmu_dir=tmp_path)
    assert data["CL"] == pytest.approx(cold.CL, rel=1e-8)
    with pytest.raises(SystemExit):
        cli.main(["run", "sail", "--sequence", "4y4"])
    assert cli.main(["run", "rectangular", "--mesh", "8x8", "--sequence", "4x4", "--aero", str(tmp_path / "a.fmu"),
                     "--fmu-dir", str(tmp_path)]) == 2
    assert "mesh sequencing needs a case file or name" in capsys.readouterr().err
