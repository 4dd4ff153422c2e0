"""The force-free (relaxed) wake of the vortex lattice and of the VortexLattice FMU.

Measured on this machine (the numbers the bounds below are set from):

* flat rectangle A = 2, 8 x 16, alpha = 2 deg: 1 sweep to a residual of 9e-5 rad; CL
  (Trefftz) +1.6e-5 relative to the fixed free-stream wake, against -1.2e-4 for the chord
  plane wake ``wake="x"``;
* the same at 15 deg: 1 sweep (5.8e-3 rad); CL -9.7e-4 (near field -1.7e-3), between the
  chord-plane wake (-6.8e-3; near field -1.2e-2) and the free-stream wake; the tip lines
  end 0.16 c inboard and 0.56 c above the mid-span line, which ends 0.81 c below the
  free-stream line.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from memwing import mesh
from memwing.vortex_lattice import WAKE_DEFAULTS, VortexLattice, WakeNotConverged, freestream_direction

ROOT = Path(__file__).resolve().parents[1]

V = 10.0


def rectangle(nc=8, ns=16, **kw):
    """Flat rectangular plate, chord 1, span 2 (A = 2), in the x-y plane, y from -1 to 1."""
    return mesh.rectangle(1.0, 2.0, nc, ns, **kw)


def pair(m, alpha, **kw):
    """(fixed free-stream wake, relaxed wake) solves of the same plate."""
    fixed = VortexLattice(m.nc, m.ns).solve(m.nodes, V, alpha)
    lattice = VortexLattice(m.nc, m.ns, wake="relaxed", **kw)
    return fixed, lattice.solve(m.nodes, V, alpha), lattice


def test_wake_stations_grow_geometrically_from_the_trailing_edge_panels_to_the_wake_length():
    """The wake's first segment is as long as the mean trailing-edge panel, the next ones
    grow by one ratio r, and n of them reach wake_length c_ref: r is checked against the
    real root > 1 of first (r^n - 1) = length (r - 1), found by numpy's polynomial roots."""
    m = rectangle(nc=8, ns=6)
    lattice = VortexLattice(m.nc, m.ns, wake="relaxed")
    s = lattice.wake_stations(m.nodes, c_ref=1.0)
    n, length, first = lattice.wake_panels, lattice.wake_length, 1.0 / m.nc
    ds = np.diff(s)
    assert s[0] == 0.0 and s[-1] == pytest.approx(length, rel=1e-14)
    assert ds[0] == pytest.approx(first, rel=1e-12)
    ratio = ds[1:] / ds[:-1]
    coefficients = np.zeros(n + 1)    # first r^n - length r + (length - first) = 0
    coefficients[0], coefficients[-2], coefficients[-1] = first, -length, length - first
    roots = np.roots(coefficients)
    r = max(z.real for z in roots if abs(z.imag) < 1e-9 and z.real > 1 + 1e-9)
    assert ratio == pytest.approx(np.full(n - 1, r), rel=1e-12)
    # a long wake of few segments: a ratio beyond e, where the bracket is doubled first
    far = VortexLattice(m.nc, m.ns, wake="relaxed", wake_panels=4, wake_length=100.0)
    ds = np.diff(far.wake_stations(m.nodes, c_ref=1.0))
    r = max(z.real for z in np.roots([first, 0, 0, -100.0, 100.0 - first]) if abs(z.imag) < 1e-9 and z.real > 1)
    assert r > np.e and ds[0] == pytest.approx(first, rel=1e-12)
    assert ds[1:] / ds[:-1] == pytest.approx(np.full(3, r), rel=1e-12) and ds.sum() == pytest.approx(100.0)
    # panels long enough to reach the length in n equal segments: equal segments
    short = lattice.wake_stations(m.nodes, c_ref=first * n / length / 2)
    assert np.diff(short) == pytest.approx(np.full(n, np.diff(short)[0]), rel=1e-14)


# --------------------------------------------------------------------------- (a) small alpha
def test_small_alpha_converges_in_few_sweeps_and_hardly_changes_lift():
    """At 2 deg the relaxed wake lies between the two straight wakes, the free-stream one
    (up at alpha from the plate) and the chord-plane one (wake="x"): it leaves the trailing
    edge along the chord (Kutta) and then rises at alpha - 2 eps, with the far downwash
    2 eps = 2 CL / (pi A) < alpha. So its lift differs from the free-stream wake's by less
    than the chord-plane wake's does (measured 1.6e-5 against 1.2e-4), both far below 1 %."""
    m = rectangle()
    alpha = np.radians(2.0)
    fixed, relaxed, _ = pair(m, alpha)
    chord_plane = VortexLattice(m.nc, m.ns, wake="x").solve(m.nodes, V, alpha)
    assert relaxed.wake_converged and relaxed.wake_sweeps <= 2
    assert relaxed.wake_residual <= WAKE_DEFAULTS["wake_tolerance"]
    assert abs(relaxed.CL / fixed.CL - 1) < 1e-3
    assert abs(relaxed.CL - fixed.CL) < abs(chord_plane.CL - fixed.CL)
    assert abs(relaxed.CL_near - fixed.CL_near) < abs(chord_plane.CL_near - fixed.CL_near)
    for name in ("CDi", "CM_le", "CD_near"):
        assert getattr(relaxed, name) == pytest.approx(getattr(fixed, name), rel=1e-3), name
    # the wake's mid-span line ends between the two straight wakes
    mid = relaxed.wake[m.ns // 2]
    length = np.linalg.norm(np.diff(mid, axis=0), axis=1).sum()
    assert length == pytest.approx(WAKE_DEFAULTS["wake_length"] * relaxed.c_ref, rel=1e-12)
    assert 0.0 < mid[-1, 2] < length * np.sin(alpha)


# --------------------------------------------------------------------------- (b) streamlines
def cored_segments(p, a, b, core):
    """Velocity (P, S, 3) at p (P, 3) of unit segments a -> b (S, 3), with the kernel's core
    (memwing.biot_savart docstring), written out directly."""
    r1, r2 = p[:, None] - a[None], p[:, None] - b[None]
    n1, n2 = np.linalg.norm(r1, axis=-1), np.linalg.norm(r2, axis=-1)
    length2 = np.sum((b - a) ** 2, axis=-1)
    den = n1 * n2 * (n1 * n2 + np.sum(r1 * r2, axis=-1)) + 0.5 * core**2 * length2
    return np.cross(r1, r2) * ((n1 + n2) / den)[..., None] / (4 * np.pi)


def cored_legs(p, c, u, core):
    r = p[:, None] - c[None]
    n = np.linalg.norm(r, axis=-1)
    return np.cross(u, r) / (4 * np.pi * (n * (n - r @ u) + 0.5 * core**2))[..., None]


def horseshoe_velocity(points, grid, wake, gamma, v_inf, core):
    """Velocity at ``points`` of the horseshoes one by one: in from infinity along side line
    j, bound segment Q(i, j) -> Q(i, j+1), out along side line j+1: the side edges from the
    quarter point to the trailing edge (split at the quarter points, as in the lattice: with
    a core, a split segment induces a little less near it), then the wake line, then the
    semi-infinite leg."""
    ns, nc = grid.shape[0] - 1, grid.shape[1] - 1
    u = v_inf / np.linalg.norm(v_inf)
    quarter = grid[:, :-1] + 0.25 * (grid[:, 1:] - grid[:, :-1])
    a, b, s, legs, leg_s = [], [], [], [], []
    for j in range(ns):
        for i in range(nc):
            g = gamma[j * nc + i]
            a.append(quarter[j, i]), b.append(quarter[j + 1, i]), s.append(g)
            for line, sign in ((j + 1, g), (j, -g)):
                side = np.stack([quarter[line, i:], grid[line, i + 1:]], axis=1).reshape(-1, 3)
                path = np.concatenate([side, wake[line, 1:]])
                a.extend(path[:-1]), b.extend(path[1:]), s.extend([sign] * (len(path) - 1))
                legs.append(path[-1]), leg_s.append(sign)
    v = np.einsum("psk,s->pk", cored_segments(points, np.array(a), np.array(b), core), np.array(s))
    return v_inf + v + np.einsum("psk,s->pk", cored_legs(points, np.array(legs), u, core), np.array(leg_s))


def test_relaxed_wake_lines_are_streamlines():
    """At the returned wake's nodes (the gamma of the same solve), every wake segment is
    parallel to the local velocity within wake_tolerance; the velocity summed horseshoe by
    horseshoe here, independently of the lattice's filament grid."""
    m = rectangle(6, 12)
    alpha, tol = np.radians(10.0), 1e-4
    r = VortexLattice(6, 12, wake="relaxed", wake_tolerance=tol).solve(m.nodes, V, alpha)
    assert r.wake_converged and r.wake.shape == (13, WAKE_DEFAULTS["wake_panels"] + 1, 3)
    grid = m.grid()
    assert np.array_equal(r.wake[:, 0], grid[:, -1])   # the lines start at the trailing-edge nodes
    core = WAKE_DEFAULTS["wake_core"] * np.linalg.norm(np.diff(grid[:, -1], axis=0), axis=1).mean()
    nodes = r.wake[:, :-1].reshape(-1, 3)
    v = horseshoe_velocity(nodes, grid, r.wake, r.gamma, V * freestream_direction(alpha), core)
    seg = np.diff(r.wake, axis=1).reshape(-1, 3)
    angle = np.arctan2(np.linalg.norm(np.cross(seg, v), axis=1), np.einsum("ij,ij->i", seg, v))
    assert angle.max() <= tol
    assert angle.max() == pytest.approx(r.wake_residual, rel=1e-6, abs=1e-12)
    # the fixed wake is not force-free: its legs are off the local velocity by far more
    straight = r.wake[:, :1] + (np.linalg.norm(r.wake - r.wake[:, :1], axis=-1)[..., None]
                                * freestream_direction(alpha))
    g_fixed = VortexLattice(6, 12).solve(m.nodes, V, alpha).gamma
    v0 = horseshoe_velocity(nodes, grid, straight, g_fixed, V * freestream_direction(alpha), core)
    seg0 = np.diff(straight, axis=1).reshape(-1, 3)
    assert np.arctan2(np.linalg.norm(np.cross(seg0, v0), axis=1), np.einsum("ij,ij->i", seg0, v0)).max() > 100 * tol


# --------------------------------------------------------------------------- (c) roll-up, lift
def test_wake_rolls_up_at_larger_alpha_and_lift_falls_between_the_straight_wakes():
    """At 15 deg the tip lines move inboard and ride up over the sheet, which descends below
    the free-stream line (downwash). The relaxed wake lies between the free-stream wake and
    the chord-plane wake: trailing vorticity nearer the wing's plane induces more downwash
    on it, so CL falls from the free-stream wake's toward the chord-plane wake's
    (measured: relaxed -9.7e-4, chord plane -6.8e-3 relative; near field -1.7e-3, -1.2e-2)."""
    m = rectangle()
    alpha = np.radians(15.0)
    fixed, relaxed, _ = pair(m, alpha)
    chord_plane = VortexLattice(m.nc, m.ns, wake="x").solve(m.nodes, V, alpha)
    assert relaxed.wake_converged and relaxed.wake_sweeps <= 4
    w = relaxed.wake
    for tip in (0, -1):   # y = -1 and y = +1: both tips inboard
        assert abs(w[tip, -1, 1]) < abs(w[tip, 0, 1]) - 0.05
        assert w[tip, -1, 2] > w[m.ns // 2, -1, 2] + 0.2     # above the mid-span line
    mid = w[m.ns // 2]
    length = np.linalg.norm(np.diff(mid, axis=0), axis=1).sum()
    assert 0.0 < mid[-1, 2] < length * np.sin(alpha) - 0.3   # below the free-stream line
    assert np.allclose(w[::-1, :, 1], -w[:, :, 1], atol=1e-9)  # symmetric roll-up
    assert chord_plane.CL < relaxed.CL < fixed.CL
    assert chord_plane.CL_near < relaxed.CL_near < fixed.CL_near
    assert 3e-4 < 1 - relaxed.CL / fixed.CL < 3e-3
    assert relaxed.CDi < fixed.CDi and relaxed.CM_le > fixed.CM_le   # less lift, less nose-down


# --------------------------------------------------------------------------- (d) no sweeps
# CL, CDi, CM_le and sum(dp) of the case below with the lattice before the relaxed wake
# existed (git 6f290b1), which wake_sweeps = 0 must keep
BEFORE = (0.7037293106021305, 0.07176644369850965, -0.2259677826629551, 2555.7295382416014)


def test_zero_sweeps_is_exactly_the_fixed_wake():
    m = rectangle(6, 10, camber=lambda t, y: 0.03 * np.sin(np.pi * t))
    alpha = np.radians(12.0)
    fixed = VortexLattice(6, 10).solve(m.nodes, V, alpha)
    none = VortexLattice(6, 10, wake="relaxed", wake_sweeps=0).solve(m.nodes, V, alpha)
    for name in ("gamma", "dp", "forces", "velocity", "wake"):
        assert np.array_equal(getattr(none, name), getattr(fixed, name)), name
    for name in ("CL", "CDi", "CL_near", "CD_near", "CM_le"):
        assert getattr(none, name) == getattr(fixed, name), name
    assert none.wake_residual is None and none.wake_sweeps == 0 and none.wake_converged is None
    np.testing.assert_allclose((fixed.CL, fixed.CDi, fixed.CM_le, fixed.dp.sum()), BEFORE, rtol=1e-12)
    # the fixed wake's points: straight along the free stream at the relaxed wake's stations
    assert np.allclose(np.cross(np.diff(fixed.wake, axis=1), freestream_direction(alpha)), 0.0, atol=1e-15)


# --------------------------------------------------------------------------- library details
def test_reuse_keeps_the_wake_of_the_factorization():
    m = rectangle(6, 8)
    alpha = np.radians(10.0)
    lattice = VortexLattice(6, 8, wake="relaxed")
    full = lattice.solve(m.nodes, V, alpha, prepare_reuse=True)
    stored = full.factorization
    assert stored.wake.shape == full.wake.shape and stored.wake_sweeps == full.wake_sweeps
    same = lattice.solve(m.nodes, V, alpha, factorization=stored, method="reuse")
    np.testing.assert_allclose(same.dp, full.dp, rtol=0, atol=1e-12 * np.abs(full.dp).max())
    assert np.array_equal(same.wake, full.wake) and same.wake_residual == full.wake_residual
    # the stored wake moves with the trailing edge; a fresh solve of the moved plate agrees
    shift = np.array([3.0, -2.0, 1.0])
    moved = lattice.solve(m.nodes + shift, V, alpha, factorization=stored, method="reuse")
    np.testing.assert_allclose(moved.wake, full.wake + shift, rtol=0, atol=1e-12)
    fresh = VortexLattice(6, 8, wake="relaxed").solve(m.nodes + shift, V, alpha)
    np.testing.assert_allclose(fresh.dp, full.dp, rtol=0, atol=1e-8 * np.abs(full.dp).max())
    # a factorization through its dict (an FMU state) reuses the same wake
    lattice.solve(m.nodes, V, np.radians(3.0))
    restored = type(stored).from_dict(stored.to_dict())
    again = lattice.solve(m.nodes, V, alpha, factorization=restored, method="reuse")
    assert np.array_equal(again.dp, same.dp) and np.array_equal(again.wake, same.wake)
    # a krylov solve of a relaxed lattice relaxes its wake: it factorizes
    relaxed = lattice.solve(m.nodes, V, alpha, factorization=stored, method="krylov")
    assert relaxed.factorized and relaxed.krylov_iterations == 0
    # the system of the returned wake is the one that was factored
    A = lattice.influence_matrix(m.nodes, alpha, wake=full.wake)
    np.testing.assert_allclose(A @ full.gamma, -full.normals @ (V * freestream_direction(alpha)),
                               rtol=0, atol=1e-10 * V)


def test_non_convergence_warns_and_keeps_the_last_wake():
    """The warning names the caller's line, of a solve (any method) and of factorize."""
    m = rectangle(6, 8)
    lattice = VortexLattice(6, 8, wake="relaxed", wake_sweeps=1, wake_tolerance=1e-9)
    with pytest.warns(WakeNotConverged, match="did not converge in 1 sweeps") as caught:
        r = lattice.solve(m.nodes, V, np.radians(15.0))
        lattice.solve(m.nodes, V, np.radians(15.0), method="krylov")
        lattice.factorize(m.nodes, np.radians(15.0))
    assert r.wake_converged is False and r.wake_sweeps == 1 and r.wake_residual > 1e-9
    assert np.all(np.isfinite(r.dp)) and np.isfinite(r.CL)
    assert [w.filename for w in caught] == [__file__] * 3


def test_degenerate_tip_and_invariances():
    """The sail-like triangle (its head line has zero-length segments) relaxes finitely;
    the relaxed solve is invariant under translation and scales with the speed."""
    m = mesh.triangle(1.0, 2.0, 6, 12)
    alpha = np.radians(20.0)
    lattice = VortexLattice(6, 12, wake="relaxed")
    with warnings.catch_warnings():
        warnings.simplefilter("error", WakeNotConverged)
        r = lattice.solve(m.nodes, V, alpha)
    assert np.all(np.isfinite(r.wake)) and np.all(r.dp > 0) and r.wake_converged
    moved = lattice.solve(m.nodes + [50.0, 20.0, -10.0], V, alpha)
    fast = lattice.solve(m.nodes, 3 * V, alpha)
    np.testing.assert_allclose(moved.dp, r.dp, rtol=0, atol=1e-8 * np.abs(r.dp).max())
    np.testing.assert_allclose(fast.dp, 9 * r.dp, rtol=1e-10)
    assert np.array_equal(fast.wake, r.wake)   # relaxed at unit speed


@pytest.mark.parametrize("bad", [dict(wake_panels=0), dict(wake_sweeps=-1), dict(wake_sweeps=1.5),
                                 dict(wake_length=0.0), dict(wake_tolerance=-1e-3),
                                 dict(wake_core=0.0), dict(wake_core=np.nan)])
def test_bad_wake_options_raise(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        VortexLattice(4, 4, wake="relaxed", **bad)


# --------------------------------------------------------------------------- (e) the FMU
@pytest.fixture(scope="module")
def lattice_fmu(tmp_path_factory):
    sys.path.insert(0, str(ROOT))
    import build_fmus
    from memwing import cases

    case = cases.get("rectangular", nc=6, ns=6)
    return case, build_fmus.build(case, tmp_path_factory.mktemp("wake_fmu"), models=("VortexLattice",))["VortexLattice"]


def deformed(case, amplitude=0.04):
    x = case.mesh.nodes.copy()
    x[:, 2] += amplitude * np.sin(np.pi * x[:, 0]) * np.cos(0.5 * np.pi * x[:, 1])
    return x


def step(fmu, x, V_inf, t=0.0):
    for c, axis in enumerate("xyz"):
        fmu.set(axis, x[:, c])
    fmu.set("V_inf", V_inf)
    fmu.step(t, 1.0)
    return fmu.get("dp"), fmu.get("CL"), fmu.get("CDi"), fmu.get("CM_le")


def library(case, **kw):
    lattice = VortexLattice(6, 6, **kw)
    mp = lattice.reference(lattice.grid(case.mesh.nodes))["moment_point"]
    return lattice, lambda x, **o: lattice.solve(x, case.V_final, case.alpha, case.rho, case.S_ref,
                                                 case.c_ref, mp, **o)


def test_fmu_relaxed_wake_matches_the_library(lattice_fmu):
    from orchestrator import fmu as driver

    case, path = lattice_fmu
    options = {"wake_sweeps": 3, "wake_panels": 12, "wake_length": 4.0, "wake_tolerance": 1e-4,
               "wake_core": 0.3}
    fmu = driver.load(path, options)
    try:
        x = deformed(case)
        dp, CL, CDi, CM = step(fmu, x, case.V_final)
        residual = fmu.get("wake_residual")
    finally:
        fmu.close()
    _, solve = library(case, wake="relaxed", **options)
    r = solve(x)
    assert r.wake_sweeps > 0 and residual == pytest.approx(r.wake_residual, rel=1e-10)
    np.testing.assert_allclose(dp, r.dp, rtol=0, atol=1e-10 * np.abs(r.dp).max())
    for got, want in ((CL, r.CL), (CDi, r.CDi), (CM, r.CM_le)):
        assert got == pytest.approx(want, rel=1e-10, abs=1e-12)
    # the default, wake_sweeps = 0, is exactly the fixed wake
    fmu = driver.load(path)
    try:
        dp0, CL0, _, _ = step(fmu, x, case.V_final)
        assert fmu.get("wake_residual") == 0.0
    finally:
        fmu.close()
    fixed = library(case)[1](x, method="krylov")      # the FMU's exact solves
    assert np.array_equal(dp0, fixed.dp) and CL0 == fixed.CL and CL != CL0


@pytest.mark.parametrize("serialize", [False, True])
def test_fmu_state_round_trip_with_reuse(lattice_fmu, serialize):
    """refactor_interval 2: the second step reuses the first's LU and wake; a state taken
    after the first step, restored, gives the second step again bit for bit, and the reuse
    step matches the library's."""
    from orchestrator import fmu as driver

    case, path = lattice_fmu
    fmu = driver.load(path, {"wake_sweeps": 3})
    try:
        fmu.set_integer("refactor_interval", 2)
        x0, x1 = deformed(case, 0.04), deformed(case, 0.05)
        step(fmu, x0, case.V_final, 0.0)
        state = fmu.fmu.getFMUstate()
        if serialize:
            blob = fmu.fmu.serializeFMUstate(state)
            fmu.fmu.freeFMUstate(state)
            state = fmu.fmu.deSerializeFMUstate(blob)
        first = step(fmu, x1, case.V_final, 1.0)
        step(fmu, deformed(case, 0.0), case.V_final, 2.0)   # a new factorization and wake
        fmu.fmu.setFMUstate(state)
        again = step(fmu, x1, case.V_final, 1.0)
        fmu.fmu.freeFMUstate(state)
    finally:
        fmu.close()
    assert np.array_equal(first[0], again[0]) and first[1:] == again[1:]
    lattice, solve = library(case, wake="relaxed", wake_sweeps=3)
    stored = solve(x0, prepare_reuse=True).factorization
    reused = solve(x1, factorization=stored, method="reuse")
    np.testing.assert_allclose(first[0], reused.dp, rtol=0, atol=1e-10 * np.abs(reused.dp).max())
    assert first[1] == pytest.approx(reused.CL, rel=1e-10)


def test_fmu_logs_a_wake_that_did_not_converge(lattice_fmu):
    """The step succeeds with the last wake's results and the FMU logs a warning (status 1)."""
    from orchestrator import fmu as driver

    case, path = lattice_fmu
    fmu = driver.load(path, {"wake_sweeps": 1, "wake_tolerance": 1e-12})
    try:
        dp, CL, _, _ = step(fmu, deformed(case), case.V_final)
        residual = fmu.get("wake_residual")
        warned = [text for status, text in fmu.messages if status == 1]
    finally:
        fmu.close()
    assert np.all(np.isfinite(dp)) and np.isfinite(CL) and residual > 1e-12
    assert any("did not converge in 1 sweeps" in text for text in warned)


def test_a_run_with_the_force_free_wake_writes_its_wake_for_paraview(tmp_path):
    """memwing run ... --aero-set wake_sweeps=N: wake.vtu holds one poly line per wake line."""
    import json
    import xml.etree.ElementTree as ET

    from orchestrator import cli

    out = tmp_path / "run"
    assert cli.main(["run", "rectangular", "--mesh", "6x6", "--aero-set", "wake_sweeps=4", "--out", str(out),
                     "--fmu-dir", str(tmp_path / "fmus")]) == 0
    piece = ET.parse(out / "wake.vtu").getroot().find("UnstructuredGrid/Piece")
    assert int(piece.get("NumberOfCells")) == 7
    points = np.array(piece.find("Points/DataArray").text.split(), dtype=float).reshape(7, -1, 3)
    assert np.allclose(points[:, 0, 0], 1.0, atol=0.01)             # from the (free, deflected) trailing edge ...
    assert np.all(np.diff(points[..., 0], axis=1) > 0)              # ... downstream
    types = piece.find("Cells/DataArray[@Name='types']").text.split()
    assert set(types) == {"4"}                                      # VTK_POLY_LINE
    assert "wake.vtu" in json.loads((out / "manifest.json").read_text())["files"]
    # without the option there is no wake file
    plain = tmp_path / "plain"
    assert cli.main(["run", "rectangular", "--mesh", "6x6", "--out", str(plain), "--fmu-dir", str(tmp_path / "fmus")]) == 0
    assert not (plain / "wake.vtu").exists()
