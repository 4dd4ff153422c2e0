"""Vortex lattice (paper Sec. II.C, Eq. 10): kernel, verification cases, invariances, bad input."""

import numpy as np
import pytest

from memwing import mesh
from memwing import biot_savart
from memwing.compiled import unavailable
from memwing.biot_savart import Filaments
from memwing import loads, vortex_lattice
from memwing.vortex_lattice import VELOCITY_POINTS, VortexLattice

ALPHA = np.radians(1.0)


def helmbold(A):
    return 2 * np.pi * A / (2 + np.sqrt(A**2 + 4))


def elliptic_plate(A, nc, ns, span=1.0, **kw):
    """Flat elliptic plate of aspect ratio A = b^2 / S = 4 b / (pi c0)."""
    return mesh.ellipse(4 * span / (np.pi * A), span, nc, ns, **kw)


def twisted_wing(nc=6, ns=12):
    """A non-planar lattice: cambered, twisted (4 deg root to tip) and with dihedral."""
    m = mesh.rectangle(1.0, 4.0, nc, ns, chordwise="cosine",
                       camber=lambda t, y: 0.04 * np.sin(np.pi * t))
    x, y, z = m.nodes.T.copy()
    twist = np.radians(4.0) * y / 2.0
    xq = x - 0.25
    x, z = 0.25 + xq * np.cos(twist) + z * np.sin(twist), -xq * np.sin(twist) + z * np.cos(twist)
    return m, np.column_stack([x, y, z + 0.1 * np.abs(y)])


def rotation_y(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def direct_segment(p, a, b):
    """Textbook Biot–Savart of a unit segment a -> b (Katz & Plotkin Eq. 2.72)."""
    r1, r2 = p[:, None] - a[None], p[:, None] - b[None]
    c = np.cross(r1, r2)
    r0 = b - a
    f = np.sum(r0 * (r1 / np.linalg.norm(r1, axis=-1)[..., None]
                     - r2 / np.linalg.norm(r2, axis=-1)[..., None]), axis=-1)
    return c * (f / np.sum(c * c, axis=-1))[..., None] / (4 * np.pi)


# --------------------------------------------------------------------------- kernel
# both paths of the Biot–Savart kernel: NumPy's expanded products and numba's compiled loops
KERNELS = [False, pytest.param(True, marks=pytest.mark.skipif(
    biot_savart.compiled_kernels() is None, reason="numba does not work here"))]


@pytest.mark.parametrize("compiled", KERNELS)
@pytest.mark.parametrize("step", [1, 2])
def test_kernel_matches_textbook_biot_savart(step, compiled):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 3, 3)) + 10.0  # away from the origin: the kernel centres itself
    u = np.array([1.0, 0.3, -0.2]) / np.linalg.norm([1.0, 0.3, -0.2])
    p = 3 * rng.normal(size=(6, 3)) + 10.0
    fil = Filaments(x, u, core=0.0, step=step, chunk_bytes=8 * 12 * 2, compiled=compiled)  # two-row blocks
    along, across, legs = rng.normal(size=(3, 3)), rng.normal(size=(4 // step, 2)), rng.normal(size=3)
    far = 1e6  # the semi-infinite legs as very long segments
    a = np.concatenate([x[:-1].reshape(-1, 3), x[::step, :-1].reshape(-1, 3), x[-1]])
    b = np.concatenate([x[1:].reshape(-1, 3), x[::step, 1:].reshape(-1, 3), x[-1] + far * u])
    strengths = np.concatenate([along.ravel(), across.ravel(), legs])
    expected = np.einsum("psk,s->pk", direct_segment(p, a, b), strengths)
    assert np.allclose(fil.velocity(p, along, across, legs), expected, rtol=0, atol=1e-9)
    n = rng.normal(size=(6, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    got = {}
    fil.normal_wash(p, n, lambda r, d, *w: got.setdefault(r.start, [np.copy(v).reshape(len(v), -1) for v in w]))
    wash = np.concatenate([np.concatenate(got[k], axis=1) for k in sorted(got)])
    assert np.allclose(wash, np.einsum("psk,pk->ps", direct_segment(p, a, b), n), rtol=0, atol=1e-9)


@pytest.mark.parametrize("compiled", KERNELS)
def test_kernel_closed_forms_and_core(compiled):
    # segment -L..L seen from distance d at its middle; semi-infinite leg from its start plane
    d, L = 0.3, 10.0
    x = np.array([[[-L, 0, 0], [-L, 50, 0]], [[L, 0, 0], [L, 50, 0]]])

    def velocity(fil, p, along=0.0, leg=0.0):  # the first along segment and its leg only
        return fil.velocity(np.atleast_2d(p), np.array([[along, 0.0]]), np.zeros((2, 1)),
                            np.array([leg, 0.0]))

    exact = Filaments(x, [1.0, 0, 0], core=0.0, compiled=compiled)
    v_segment = 2 * L / np.hypot(L, d) / (4 * np.pi * d)
    assert np.allclose(velocity(exact, [0, d, 0], along=1.0), [0, 0, v_segment], rtol=1e-12)
    assert np.allclose(velocity(exact, [L, d, 0], leg=1.0), [0, 0, 1 / (4 * np.pi * d)], rtol=1e-12)
    # on the filament: finite and zero; near it: d / (2 pi (d^2 + core^2))
    core = 1e-3
    cored = Filaments(x, [1.0, 0, 0], core=core, compiled=compiled)
    for on in ([0.0, 0, 0], [3 * L, 0, 0]):
        assert np.allclose(velocity(cored, on, along=1.0, leg=1.0), 0.0)
    for dist in (0.1 * core, d):
        v = velocity(cored, [0.0, 0.0, dist], along=1.0)
        assert np.allclose(v, [0, -dist / (2 * np.pi * (dist**2 + core**2)), 0], rtol=1e-3)


@pytest.mark.parametrize("compiled", KERNELS)
def test_kernel_is_invariant_under_rotation_and_translation(compiled):
    rng = np.random.default_rng(2)
    x, p = rng.normal(size=(4, 3, 3)), 2 * rng.normal(size=(5, 3))
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    u = np.array([1.0, 0.0, 0.2]) / np.hypot(1.0, 0.2)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)  # a proper rotation
    shift = np.array([3.0, -7.0, 40.0])

    def wash(x, u, p, n):
        got = []
        Filaments(x, u, core=1e-6, compiled=compiled).normal_wash(
            p, n, lambda r, d, *w: got.extend(np.ravel(v) for v in w))
        return np.concatenate(got)

    assert np.allclose(wash(x @ R.T + shift, R @ u, p @ R.T + shift, n @ R.T), wash(x, u, p, n),
                       rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("compiled", KERNELS)
@pytest.mark.parametrize("step, rows", [(1, 3), (2, 2), (2, 1), (2, 3)])
def test_ring_wash_matches_textbook_loops(step, rows, compiled):
    """Filaments.ring_wash: each ring the closed loop of its segments, the last row's
    horseshoes running on to infinity (legs as very long segments), a skipped segment left
    out of both rings it bounds."""
    rng = np.random.default_rng(5)
    A, B = 5, 4
    x = rng.normal(size=(A, B, 3)) + [[[2.0 * a, 1.5 * b, 0.0] for b in range(B)] for a in range(A)]
    u = np.array([1.0, 0.1, 0.2]) / np.linalg.norm([1.0, 0.1, 0.2])
    p = rng.normal(size=(7, 3)) * 3 + [4.0, 2.0, 0.0]
    n = rng.normal(size=(2, 7, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    skip = np.array([-1, 0, 2, -1, 1, -1, 2])
    fil = Filaments(x, u, core=0.0, step=step, across_rows=rows, chunk_bytes=8 * 20 * 3, compiled=compiled)
    got = fil.ring_wash(p, n, skip)
    far = x[-1] + 1e6 * u
    starts = [step * r for r in range(rows)]
    for r in range(rows):
        for j in range(B - 1):
            a0 = starts[r]
            a1 = starts[r + 1] if r + 1 < rows else A - 1
            seg_a, seg_b, keys = [x[a0, j]], [x[a0, j + 1]], [r * (B - 1) + j]   # across (r, j)
            for a in range(a0, a1):                                                # out along j+1
                seg_a.append(x[a, j + 1]), seg_b.append(x[a + 1, j + 1]), keys.append(-1)
            if r + 1 < rows:                                                       # across (r+1, j) reversed
                seg_a.append(x[a1, j + 1]), seg_b.append(x[a1, j]), keys.append((r + 1) * (B - 1) + j)
            else:                                                                  # the legs
                seg_a += [x[A - 1, j + 1], far[j]]
                seg_b += [far[j + 1], x[A - 1, j]]
                keys += [-1, -1]
            for a in range(a1 - 1, a0 - 1, -1):                                    # back along j
                seg_a.append(x[a + 1, j]), seg_b.append(x[a, j]), keys.append(-1)
            w = direct_segment(p, np.array(seg_a), np.array(seg_b))                # (7, S, 3)
            keys = np.array(keys)
            w[(keys[None, :] == skip[:, None]) & (keys[None, :] >= 0)] = 0.0
            expected = np.einsum("psk,dpk->dp", w, n)
            assert np.allclose(got[:, :, r * (B - 1) + j], expected, rtol=0, atol=1e-9), (r, j)
    with pytest.raises(ValueError, match="left-out segment needs one across-segment index"):
        fil.ring_wash(p, n, np.full(7, rows * (B - 1)))


def _textbook_wash(p, n, a, b, core):
    """Washes of unit segments a -> b along n at p in extended precision, cored like the kernel."""
    p, n, a, b = (np.asarray(v, dtype=np.longdouble) for v in (p, n, a, b))
    r1, r2 = p[:, None] - a[None], p[:, None] - b[None]
    ra, rb = np.sqrt((r1 * r1).sum(-1)), np.sqrt((r2 * r2).sum(-1))
    den = ra * rb * (ra * rb + (r1 * r2).sum(-1)) + 0.5 * core**2 * ((b - a) ** 2).sum(-1)
    return ((np.cross(r1, r2) * n[:, None]).sum(-1) * (ra + rb) / den / (4 * np.pi)).astype(float)


@pytest.mark.skipif(biot_savart.compiled_kernels() is None, reason="numba does not work here")
def test_compiled_kernel_is_accurate_next_to_a_segment():
    """Points 1e-5 m off the mid-points of a cambered chordwise line of 100 segments, 10 m
    from the origin: the compiled kernel's washes equal an extended-precision evaluation to
    1e-10 of the largest (measured 2.9e-11: the cancellation in |r1| |r2| + r1.r2 beside a
    segment, which both forms share), the expanded products to 1e-6 (measured 4.1e-7)."""
    m = mesh.rectangle(1.0, 1.0, 100, 100)
    x = m.nodes + [10.0, 10.0, 0.0]
    x[:, 2] += 0.05 * np.sin(np.pi * m.nodes[:, 0])
    line = m.grid(x)[40:41]                          # (1, 101, 3): the chordwise line j = 40
    a, b = line[0, :-1], line[0, 1:]
    assert np.ptp(a[:, 2]) > 0.04                    # cambered
    p = 0.5 * (a + b)[::7] + [0.0, 0.0, 1e-5]
    n = np.tile([0.1, 1.0, 0.2], (len(p), 1)) / np.linalg.norm([0.1, 1.0, 0.2])  # across the line
    expected = _textbook_wash(p, n, a, b, 1e-6)
    for compiled, tol in ((True, 1e-10), (False, 1e-6)):
        got = {}
        Filaments(line, [1.0, 0, 0], 1e-6, compiled=compiled).normal_wash(
            p, n, lambda r, d, along, across, legs: got.__setitem__(r.start, across.reshape(len(across), -1).copy()))
        wash = np.concatenate([got[k] for k in sorted(got)])
        err = np.abs(wash - expected).max() / np.abs(expected).max()
        assert err < tol, (compiled, err)


@pytest.mark.skipif(biot_savart.compiled_kernels() is None, reason="numba does not work here")
@pytest.mark.parametrize("velocity_at, options", [
    ("midpoint", {}), ("control_point", {}), ("midpoint", {"wake": "relaxed", "wake_sweeps": 2})])
def test_compiled_and_numpy_lattices_agree(velocity_at, options):
    """The whole solve on a cambered, twisted wing with dihedral (a relaxed wake's too, and
    the velocity matrix of a reuse factorization): the two kernels give the same pressures
    and coefficients (to the expanded products' accuracy)."""
    m, x = twisted_wing(8, 16)
    compiled, plain = (VortexLattice(m.nc, m.ns, velocity_at=velocity_at, compiled=c, **options)
                       .solve(x, 12.0, np.radians(5), prepare_reuse=True) for c in (True, False))
    assert np.abs(compiled.dp - plain.dp).max() < 1e-9 * np.abs(plain.dp).max()
    velocity = compiled.factorization.velocity
    assert np.abs(velocity - plain.factorization.velocity).max() < 1e-9 * np.abs(velocity).max()
    assert np.abs(compiled.wake - plain.wake).max() < 1e-9
    for key in ("CL", "CDi", "CL_near", "CD_near", "CM_le"):
        assert getattr(compiled, key) == pytest.approx(getattr(plain, key), rel=1e-10, abs=1e-12)


# the NumPy path evaluates the left-out segment's 1 / 0 (and 0 * inf) before it zeroes it
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("compiled", KERNELS)
def test_kernel_without_core_leaves_out_a_points_own_segment(compiled):
    """With no core, a force point exactly on its bound segment (dyadic coordinates) would
    meet 0 / 0 there: that segment is left out, and the answer is finite."""
    x = np.zeros((3, 5, 3)) + np.arange(5)[None, :, None] * [0, 1.0, 0] + np.arange(3)[:, None, None] * [0.5, 0, 0]
    fil = Filaments(x, [1.0, 0, 0], 0.0, step=2, compiled=compiled)
    on = np.array([[0.0, 1.5, 0.0], [1.0, 2.5, 0.0]])   # mid-points of across segments 1 and 6
    v = fil.velocity(on, np.ones(10), np.ones(8), np.ones(5), on_across=[1, 6])
    assert np.all(np.isfinite(v))
    rings = fil.ring_wash(on, np.tile([0.0, 0.0, 1.0], (2, 1)), skip=[1, 6])
    assert np.all(np.isfinite(rings))
    result = VortexLattice(4, 4, core=0.0, compiled=compiled).solve(mesh.rectangle(1.0, 4.0, 4, 4).nodes,
                                                                     10.0, np.radians(5))
    assert np.all(np.isfinite(result.dp)) and np.isfinite(result.CL_near)


def test_lattice_takes_the_compiled_kernel_where_it_pays():
    """By default small lattices take NumPy's kernel (numba's import would cost more than
    it saves), large ones numba's where it works; either can be asked for."""
    from memwing.compiled import COMPILED_FROM as COMPILED_FROM_PANELS

    assert VortexLattice(20, 20).compiled is False and 20 * 20 < COMPILED_FROM_PANELS
    assert VortexLattice(24, 24).compiled is None and 24 * 24 >= COMPILED_FROM_PANELS
    assert VortexLattice(4, 4, compiled=True).compiled is True
    assert VortexLattice(64, 64, compiled=False).compiled is False
    with pytest.raises(TypeError, match="compiled must be None, True or False"):
        VortexLattice(4, 4, compiled="yes")


@pytest.mark.parametrize("compiled", KERNELS)
def test_kernel_refuses_mismatched_shapes(compiled):
    x = np.zeros((3, 4, 3)) + np.arange(4)[None, :, None] * [0, 1.0, 0] + np.arange(3)[:, None, None] * [1.0, 0, 0]
    fil = Filaments(x, [1.0, 0, 0], 1e-6, compiled=compiled)
    p = np.array([[0.5, 0.5, 0.3], [1.5, 2.5, -0.2]])
    strengths = np.ones(8), np.ones(9), np.ones(4)
    with pytest.raises(ValueError, match="directions must be of shape"):
        fil.ring_wash(p, np.ones((1, 3)))
    with pytest.raises(ValueError, match="directions must be of shape"):
        fil.normal_wash(p, np.ones((3, 3, 3)), lambda *w: None)
    with pytest.raises(ValueError, match="points must be of shape"):
        fil.velocity(p[:, :2], *strengths)
    with pytest.raises(ValueError, match="legs strengths: 3 values for 4 filaments"):
        fil.velocity(p, np.ones(8), np.ones(9), np.ones(3))
    for on_across in ([0], [0, 9]):
        with pytest.raises(ValueError, match="left-out segment"):
            fil.velocity(p, *strengths, on_across=on_across)
    assert fil.velocity(np.empty((0, 3)), *strengths).shape == (0, 3)
    assert fil.ring_wash(np.empty((0, 3)), np.empty((0, 3))).shape == (1, 0, 9)
    # -1: no segment left out
    assert np.array_equal(fil.velocity(p, *strengths, on_across=[-1, -1]), fil.velocity(p, *strengths))
    with pytest.raises(TypeError, match="compiled must be None, True or False"):
        Filaments(x, [1.0, 0, 0], 1e-6, compiled=1)


def test_compiled_kernels_run_where_numba_is_installed():
    """Where numba is installed the compiled kernels must work: a fallback there would
    otherwise skip every compiled test with the suite still passing."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        pytest.skip("numba is not installed")
    assert biot_savart.compiled_kernels() is not None, unavailable("biot_savart_compiled")


def test_kernel_without_numba(monkeypatch):
    """Where numba is not installed the NumPy path runs and asking for the compiled one says
    why; a numba that imports but cannot compile falls back with a warning, and asking for
    it then gives that reason; a fault of memwing's own is not hidden by the fallback."""
    import sys

    import memwing.compiled

    x = np.zeros((2, 2, 3)) + [[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0]]]
    monkeypatch.setattr(memwing.compiled, "UNAVAILABLE", {})
    monkeypatch.setitem(sys.modules, "numba", None)      # import numba: ModuleNotFoundError
    monkeypatch.delitem(sys.modules, "memwing.biot_savart_compiled", raising=False)
    monkeypatch.delattr(memwing, "biot_savart_compiled", raising=False)
    monkeypatch.setattr(biot_savart, "compiled_kernels", biot_savart.compiled_kernels.__wrapped__)
    assert biot_savart.compiled_kernels() is None
    assert Filaments(x, [1.0, 0, 0], 0.0)._compiled is None
    with pytest.raises(ImportError, match="numba is not installed"):
        Filaments(x, [1.0, 0, 0], 0.0, compiled=True)
    monkeypatch.undo()

    kernels = pytest.importorskip("memwing.biot_savart_compiled")
    monkeypatch.setattr(memwing.compiled, "UNAVAILABLE", {})
    monkeypatch.setattr(biot_savart, "compiled_kernels", biot_savart.compiled_kernels.__wrapped__)

    def broken(*args, **kwargs):
        raise RuntimeError("cannot cache function: no locator available")

    monkeypatch.setattr(kernels, "velocity", broken)
    with pytest.warns(RuntimeWarning, match="no locator available"):
        assert biot_savart.compiled_kernels() is None
    with pytest.warns(RuntimeWarning), pytest.raises(ImportError, match="no locator available"):
        Filaments(x, [1.0, 0, 0], 0.0, compiled=True)

    def buggy(*args, **kwargs):
        raise TypeError("a bug of memwing's own")

    monkeypatch.setattr(kernels, "velocity", buggy)
    with pytest.raises(TypeError, match="memwing's own"):
        biot_savart.compiled_kernels()


# --------------------------------------------------------------------------- Eq. 10a consistency
def test_flow_tangency_at_control_points_on_a_nonplanar_wing():
    m, x = twisted_wing()
    r = VortexLattice(m.nc, m.ns, velocity_at="control_point").solve(x, 12.0, np.radians(5), 1.2)
    normal = np.einsum("ij,ij->i", r.velocity, r.normals)
    assert np.abs(normal).max() < 1e-10 * r.V_inf


# --------------------------------------------------------------------------- paper Fig. 4b
def test_elliptic_plate_lift_slope_just_below_helmbold():
    """Flat elliptic plates, nc x ns = 8 x 48 (uniform chordwise, cosine spanwise): CL_alpha
    within 4 % of Helmbold and below it, furthest below at A = 4 (converged lattices land
    2-4 % below; the convergence in ns is printed by benchmarks/bench_vortex_lattice.py)."""
    deficit = {}
    for A in (4, 6, 8):
        m = elliptic_plate(A, 8, 48)
        r = VortexLattice(8, 48).solve(m.nodes, 10.0, ALPHA, 1.225)
        deficit[A] = 1 - r.CL / ALPHA / helmbold(A)
        print(f"A = {A}: CL_alpha = {r.CL / ALPHA:.4f}, Helmbold {helmbold(A):.4f}, "
              f"{100 * deficit[A]:.2f} % below")
    assert all(0 < deficit[A] < 0.04 for A in deficit)
    assert deficit[4] > deficit[6] > deficit[8]


def test_elliptic_plate_induced_drag_and_near_far_field():
    """A = 6, nc x ns = 4 x 80, cosine spanwise: Trefftz CDi = CL^2/(pi A) within 3 %;
    near-field (bound-midpoint Kutta–Joukowski) lift within 1 % and drag within 2 % of it."""
    A = 6
    m = elliptic_plate(A, 4, 80)
    r = VortexLattice(4, 80).solve(m.nodes, 10.0, np.radians(2.0), 1.225)
    A_lattice = 1.0 / r.S_ref
    assert r.CDi == pytest.approx(r.CL**2 / (np.pi * A_lattice), rel=0.03)
    assert r.CL_near == pytest.approx(r.CL, rel=0.01)
    assert r.CD_near == pytest.approx(r.CDi, rel=0.02)
    assert r.lift == pytest.approx(r.CL_near * r.q * r.S_ref) and r.drag > 0


def test_control_point_velocity_gives_normal_force_without_suction():
    """The paper's choice (v at the control point, where v is tangent to a flat plate) gives
    forces normal to the plate, so CD_near = CL_near tan(alpha): no leading-edge suction."""
    m = elliptic_plate(6, 4, 40)
    alpha = np.radians(3.0)
    r = VortexLattice(4, 40, velocity_at="control_point").solve(m.nodes, 10.0, alpha)
    assert np.allclose(np.cross(r.forces, r.normals), 0.0, atol=1e-12 * np.abs(r.forces).max())
    assert r.CD_near == pytest.approx(r.CL_near * np.tan(alpha), rel=1e-9)
    assert r.CD_near > 3 * r.CDi


# --------------------------------------------------------------------------- toward 2-D
def test_high_aspect_ratio_section_lift_slope():
    """Rectangle of A = 100, nc x ns = 4 x 100 (uniform): the mid-span section lift slope is
    within 2 % of 2 pi A / (A + 2)."""
    A = 100
    m = mesh.rectangle(1.0, A, 4, 100)
    r = VortexLattice(4, 100).solve(m.nodes, 10.0, ALPHA)
    s = loads.spanwise(r.nodes, r.nc, r.ns, r.dp, r.alpha, r.q, r.c_ref)
    cl_mid = np.interp(0.5, s["eta"], s["cl"])
    assert cl_mid / ALPHA == pytest.approx(2 * np.pi * A / (A + 2), rel=0.02)
    assert r.CM_le == pytest.approx(-r.CL / 4, rel=0.01)  # lift at the quarter chord, nose-down


# --------------------------------------------------------------------------- signs
def test_signs_of_pressure_lift_and_moment():
    m = mesh.rectangle(1.0, 6.0, 6, 12)
    lattice = VortexLattice(6, 12)
    r = lattice.solve(m.nodes, 10.0, np.radians(4.0))
    assert np.allclose(r.normals, [0, 0, 1])
    assert np.all(r.gamma > 0) and np.all(r.dp > 0) and r.CL > 0 and r.CDi > 0
    assert np.all(np.diff(r.dp.reshape(12, 6), axis=1) < 0)  # loading falls toward the TE
    assert r.CM_le < 0  # about the leading edge: nose-down
    te = lattice.solve(m.nodes, 10.0, np.radians(4.0), moment_point=[1.0, 0.0, 0.0])
    assert te.CM_le > 0  # about the trailing edge: the same lift is nose-up
    assert r.S_ref == pytest.approx(6.0) and r.c_ref == pytest.approx(1.0)
    assert np.allclose(r.moment_point, 0.0)  # mid-span leading edge of the rectangle
    sail = VortexLattice(4, 8).reference(mesh.triangle(1.5, 3.0, 4, 8).nodes)
    assert np.allclose(sail["moment_point"], 0.0) and sail["c_ref"] == pytest.approx(1.5)  # tack, foot
    assert sail["S_ref"] == pytest.approx(0.5 * 1.5 * 3.0)


# --------------------------------------------------------------------------- invariances
@pytest.fixture(scope="module")
def twisted():
    m, x = twisted_wing()
    lattice = VortexLattice(m.nc, m.ns)
    return m, x, lattice, lattice.solve(x, 12.0, np.radians(5), 1.2)


def same_coefficients(a, b, rel=1e-9):
    for name in ("CL", "CDi", "CL_near", "CD_near", "CM_le"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), rel=rel, abs=1e-12), name


def test_mirrored_lattice_gives_same_coefficients(twisted):
    m, x, lattice, r = twisted
    mirrored = lattice.solve(x * [1, -1, 1], 12.0, np.radians(5), 1.2)
    same_coefficients(mirrored, r)


def test_translation_changes_nothing(twisted):
    m, x, lattice, r = twisted
    shift = np.array([120.0, -45.0, 30.0])
    moved = lattice.solve(x + shift, 12.0, np.radians(5), 1.2)
    same_coefficients(moved, r)
    assert np.allclose(moved.dp, r.dp, rtol=1e-8, atol=1e-9 * np.abs(r.dp).max())


def test_rotating_geometry_and_free_stream_together_changes_nothing(twisted):
    m, x, lattice, r = twisted
    theta = np.radians(25.0)
    R = rotation_y(theta)  # turns the free stream at alpha into the one at alpha - theta
    turned = lattice.solve(x @ R.T, 12.0, np.radians(5) - theta, 1.2, S_ref=r.S_ref)
    same_coefficients(turned, r, rel=1e-8)
    assert np.allclose(turned.dp, r.dp, rtol=1e-8, atol=1e-9 * np.abs(r.dp).max())
    assert np.allclose(turned.forces, r.forces @ R.T, atol=1e-9 * np.abs(r.forces).max())


def test_gamma_scales_with_speed_and_dp_with_its_square(twisted):
    m, x, lattice, r = twisted
    fast = lattice.solve(x, 3 * 12.0, np.radians(5), 1.2)
    assert np.allclose(fast.gamma, 3 * r.gamma, rtol=1e-10)
    assert np.allclose(fast.dp, 9 * r.dp, rtol=1e-10)
    same_coefficients(fast, r)


def test_reversed_span_order_gives_same_loads(twisted):
    m, x, lattice, r = twisted
    rev = lattice.solve(m.grid(x)[::-1].reshape(-1, 3), 12.0, np.radians(5), 1.2)
    order = np.arange(m.n_panels).reshape(m.ns, m.nc)[::-1].ravel()
    assert np.allclose(rev.forces[order], r.forces, atol=1e-10 * np.abs(r.forces).max())
    assert np.allclose(rev.normals[order], -r.normals)
    assert np.allclose(rev.dp[order], -r.dp)  # same pressure jump, opposite normal
    same_coefficients(rev, r)


# --------------------------------------------------------------------------- planforms, options
@pytest.mark.parametrize("make", [lambda: elliptic_plate(6, 6, 20),
                                  lambda: mesh.triangle(1.0, 2.0, 6, 12)])
def test_degenerate_tip_panels_are_finite(make):
    m = make()
    r = VortexLattice(m.nc, m.ns).solve(m.nodes, 10.0, np.radians(5))
    assert np.all(np.isfinite(r.dp)) and np.all(r.dp > 0) and r.CL > 0


def test_spacings_and_wake_options_agree_at_small_alpha():
    base = VortexLattice(8, 32).solve(elliptic_plate(6, 8, 32).nodes, 10.0, ALPHA).CL
    for chordwise in ("cosine", "cosine-te"):
        m = elliptic_plate(6, 8, 32, chordwise=chordwise)
        assert VortexLattice(8, 32).solve(m.nodes, 10.0, ALPHA).CL == pytest.approx(base, rel=0.01)
    x_wake = VortexLattice(8, 32, wake="x").solve(elliptic_plate(6, 8, 32).nodes, 10.0, ALPHA).CL
    assert x_wake == pytest.approx(base, rel=1e-3)


def test_factorization_reuse():
    flat = mesh.rectangle(1.0, 5.0, 6, 16)
    bent = mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: 0.01 * np.sin(np.pi * t))
    lattice = VortexLattice(6, 16)
    flat_lu = lattice.factorize(flat.nodes, ALPHA)
    reused = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=flat_lu, method="reuse")
    assert reused.factorization is flat_lu and not reused.factorized
    # exactly the stored (flat) matrix with the bent geometry's normals on the right
    A_flat = lattice.influence_matrix(flat.nodes, ALPHA)
    v = 10.0 * np.array([np.cos(ALPHA), 0, np.sin(ALPHA)])
    assert np.allclose(reused.gamma, np.linalg.solve(A_flat, -reused.normals @ v), rtol=1e-10)
    fresh = lattice.solve(bent.nodes, 10.0, ALPHA)
    flat_cl = lattice.solve(flat.nodes, 10.0, ALPHA).CL
    assert abs(reused.CL - fresh.CL) < 0.1 * abs(fresh.CL - flat_cl)
    same = lattice.solve(flat.nodes, 10.0, ALPHA, factorization=flat_lu, method="reuse")
    assert same.CL == pytest.approx(flat_cl, rel=1e-12)


@pytest.mark.parametrize("amplitude", [0.0, 0.01, 0.1, 0.3])
def test_krylov_solve_equals_the_direct_solve(amplitude):
    """GMRES on the bent geometry's system, preconditioned by the flat plate's LU, gives the
    direct solve's answer (to 1e-12 of dp), in a few iterations (13 for a camber of 0.3-0.6 c)
    and without factorizing."""
    flat = mesh.rectangle(1.0, 5.0, 6, 16)
    bent = mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: amplitude * np.sin(np.pi * t) * (1 + y / 5))
    lattice = VortexLattice(6, 16)
    flat_lu = lattice.factorize(flat.nodes, ALPHA)
    krylov = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=flat_lu, method="krylov")
    direct = lattice.solve(bent.nodes, 10.0, ALPHA)
    assert direct.factorized and direct.factorization is not flat_lu and direct.krylov_iterations == 0
    assert not krylov.factorized and krylov.factorization is flat_lu
    assert 0 < krylov.krylov_iterations <= 15 or (amplitude == 0 and krylov.krylov_iterations == 0)
    np.testing.assert_allclose(krylov.dp, direct.dp, rtol=0, atol=1e-12 * np.abs(direct.dp).max())
    for name in ("CL", "CDi", "CM_le"):
        assert getattr(krylov, name) == pytest.approx(getattr(direct, name), rel=1e-12, abs=1e-14)


def test_krylov_solve_from_a_guess_takes_fewer_iterations_to_the_same_answer():
    """GMRES started from the circulations of a nearby shape's solve (scaled to this speed)
    meets the same tolerance in fewer iterations on an earlier LU (7 -> 4 here), and in no
    more on its own (1 either way: the single-precision LU leaves one to do)."""
    flat = mesh.rectangle(1.0, 5.0, 6, 16)
    shapes = [mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: a * np.sin(np.pi * t) * (1 + y / 5))
              for a in (0.1, 0.100001)]
    lattice = VortexLattice(6, 16)
    flat_lu = lattice.factorize(flat.nodes, ALPHA)
    near = lattice.solve(shapes[0].nodes, 8.0, ALPHA)
    direct = lattice.solve(shapes[1].nodes, 10.0, ALPHA)
    for factorization in (flat_lu, None):
        cold = lattice.solve(shapes[1].nodes, 10.0, ALPHA, factorization=factorization, method="krylov")
        warm = lattice.solve(shapes[1].nodes, 10.0, ALPHA, factorization=factorization, method="krylov",
                             guess=near.gamma * 10.0 / 8.0)
        if factorization is None:
            assert 0 < warm.krylov_iterations <= cold.krylov_iterations
        else:
            assert 0 < warm.krylov_iterations <= cold.krylov_iterations - 2
        for result in (cold, warm):
            np.testing.assert_allclose(result.dp, direct.dp, rtol=0, atol=1e-12 * np.abs(direct.dp).max())
    same = lattice.solve(shapes[1].nodes, 10.0, ALPHA, factorization=flat_lu, method="krylov", guess=direct.gamma)
    assert same.krylov_iterations == 0
    with pytest.raises(ValueError, match=r"guess must hold 96 circulations, got shape \(95,\)"):
        lattice.solve(shapes[1].nodes, 10.0, ALPHA, method="direct", guess=direct.gamma[:-1])
    with pytest.raises(ValueError, match="guess has 96 non-finite circulations"):
        lattice.solve(shapes[1].nodes, 10.0, ALPHA, method="krylov", guess=np.full_like(direct.gamma, np.nan))


@pytest.mark.parametrize("nc, ns", [(1, 1), (1, 5), (5, 1), (3, 4), (6, 16)])
def test_ring_strengths_and_horseshoe_circulations_are_inverses(nc, ns):
    lattice = VortexLattice(nc, ns)
    rings = np.random.default_rng(nc * 100 + ns).normal(size=nc * ns)
    np.testing.assert_allclose(lattice._rings(lattice._horseshoes(rings)), rings, rtol=0, atol=1e-14)


def test_krylov_solve_factorizes_when_gmres_needs_too_many_iterations(monkeypatch):
    flat = mesh.rectangle(1.0, 5.0, 6, 16)
    bent = mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: 0.2 * np.sin(np.pi * t))
    lattice = VortexLattice(6, 16)
    flat_lu = lattice.factorize(flat.nodes, ALPHA)
    result = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=flat_lu, method="krylov", krylov_max_iterations=1)
    # one iteration on the flat LU, then 1-4 on the bent geometry's own LU in single precision
    assert result.factorized and 2 <= result.krylov_iterations <= 5 and result.factorization is not flat_lu
    assert result.factorization.lu.dtype == np.float32 and not result.factorization.double
    direct = lattice.solve(bent.nodes, 10.0, ALPHA)
    assert direct.factorization.double
    np.testing.assert_allclose(result.dp, direct.dp, rtol=0, atol=1e-12 * np.abs(direct.dp).max())
    # the single-precision LU preconditions the next krylov solves of nearby shapes
    nearby = mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: 0.21 * np.sin(np.pi * t))
    next_ = lattice.solve(nearby.nodes, 10.0, ALPHA, factorization=result.factorization, method="krylov")
    assert not next_.factorized and 0 < next_.krylov_iterations <= 10
    np.testing.assert_allclose(next_.dp, lattice.solve(nearby.nodes, 10.0, ALPHA).dp, rtol=0,
                               atol=1e-12 * np.abs(direct.dp).max())
    # but it is no answer by itself: a reuse solve given it factorizes (in double) instead
    again = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=result.factorization, method="reuse")
    assert again.factorized and again.factorization.double
    np.testing.assert_allclose(again.gamma, direct.gamma, rtol=1e-12)
    # a krylov solve without a factorization makes its own, the same way
    first = lattice.solve(bent.nodes, 10.0, ALPHA, method="krylov")
    assert first.factorized and not first.factorization.double and 1 <= first.krylov_iterations <= 5
    np.testing.assert_allclose(first.dp, direct.dp, rtol=0, atol=1e-12 * np.abs(direct.dp).max())
    # reuse solves to be prepared need a double LU; so does a single one GMRES cannot use
    prepared = lattice.solve(bent.nodes, 10.0, ALPHA, method="krylov", prepare_reuse=True)
    assert prepared.factorization.double and prepared.factorization.velocity is not None
    np.testing.assert_allclose(prepared.dp, direct.dp, rtol=0, atol=1e-12 * np.abs(direct.dp).max())
    monkeypatch.setattr(vortex_lattice, "SINGLE_LU_ITERATIONS", 0)
    fallback = lattice.solve(bent.nodes, 10.0, ALPHA, method="krylov")
    assert fallback.factorized and fallback.factorization.double and fallback.krylov_iterations == 0
    np.testing.assert_allclose(fallback.dp, direct.dp, rtol=0, atol=1e-13 * np.abs(direct.dp).max())
    with pytest.raises(ValueError, match="unknown method"):
        lattice.solve(bent.nodes, 10.0, ALPHA, method="lu")
    with pytest.raises(ValueError, match="krylov_max_iterations"):
        lattice.solve(bent.nodes, 10.0, ALPHA, factorization=flat_lu, method="krylov", krylov_max_iterations=0)


def test_choose_method_takes_what_a_solve_can_and_the_schedule_of_a_stored_factorization():
    """The method asked for, made "direct" where the solve cannot take it (reuse without a
    double LU, krylov on a relaxed wake); the schedule of refactor_interval,
    krylov_max_iterations and the solves a factorization has served, as the FMU uses it."""
    choose = vortex_lattice.choose_method
    F = vortex_lattice.Factorization
    double, prepared = F(np.eye(2), np.arange(2)), F(np.eye(2), np.arange(2), velocity=np.zeros((6, 2)))
    single = F(np.eye(2, dtype=np.float32), np.arange(2))
    for fz in (None, double, single):
        for relaxed in (False, True):
            assert choose(fz, relaxed, "direct") == "direct"
            assert choose(fz, relaxed, "reuse") == ("reuse" if fz is double else "direct")
            assert choose(fz, relaxed, "krylov") == ("direct" if relaxed else "krylov")
    with pytest.raises(ValueError, match="unknown method 'lu'"):
        choose(double, False, "lu")
    with pytest.raises(ValueError, match="unknown method None"):
        choose(double, False)

    def scheduled(fz, solves, interval, limit=30, prepare=None, relaxed=False):
        return choose(fz, relaxed, refactor_interval=interval, solves_on_factorization=solves,
                      krylov_max_iterations=limit, prepare_reuse=interval > 1 if prepare is None else prepare)

    # exact solves: GMRES on the last LU (none yet: its own), a new LU with a limit of 0
    assert [scheduled(fz, n, 1) for fz, n in ((None, 0), (single, 1), (double, 7))] == ["krylov"] * 3
    assert scheduled(single, 1, 1, limit=0) == scheduled(double, 1, 1, relaxed=True) == "direct"
    # an interval of 20: a new LU, then reuse of a prepared double one for 19 solves
    assert [scheduled(prepared, n, 20) for n in (0, 1, 19, 20, 25)] == ["direct"] + ["reuse"] * 2 + ["direct"] * 2
    assert scheduled(prepared, 3, 20, relaxed=True) == "reuse"
    # an LU without the matrix is reused only where none is to be prepared; a single one never
    assert scheduled(double, 3, 20) == "direct" and scheduled(double, 3, 20, prepare=False) == "reuse"
    assert scheduled(single, 3, 20, prepare=False) == scheduled(None, 3, 20) == "direct"
    with pytest.raises(ValueError, match="refactor_interval must be >= 1, got 0"):
        scheduled(double, 1, 0)
    with pytest.raises(ValueError, match="krylov_max_iterations must be >= 0, got -1"):
        scheduled(double, 1, 1, limit=-1)
    with pytest.raises(TypeError, match="not both"):
        choose(double, False, "krylov", refactor_interval=1)


@pytest.mark.parametrize("velocity_at", VELOCITY_POINTS)
def test_prepared_reuse_takes_the_force_velocity_from_the_stored_matrix(velocity_at, monkeypatch):
    flat = mesh.rectangle(1.0, 5.0, 6, 16)
    lattice = VortexLattice(6, 16, velocity_at=velocity_at)
    exact = lattice.solve(flat.nodes, 10.0, ALPHA, prepare_reuse=True)
    stored = exact.factorization
    assert stored.velocity.shape == (3 * 96, 96)

    def no_biot_savart(*args, **kwargs):
        raise AssertionError("a prepared reuse solve evaluated Biot-Savart")

    monkeypatch.setattr(Filaments, "velocity", no_biot_savart)
    same = lattice.solve(flat.nodes, 10.0, ALPHA, factorization=stored, method="reuse")
    scale = np.abs(exact.velocity).max()
    np.testing.assert_allclose(same.velocity, exact.velocity, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(same.dp, exact.dp, rtol=0, atol=1e-12 * np.abs(exact.dp).max())
    assert same.CM_le == pytest.approx(exact.CM_le, rel=1e-12)
    # on a bent geometry the reuse error vanishes (at least) linearly with the change of shape
    errors = []
    for amplitude in (0.01, 0.005):
        bent = mesh.rectangle(1.0, 5.0, 6, 16, camber=lambda t, y: amplitude * np.sin(np.pi * t))
        reused = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=stored, method="reuse")
        monkeypatch.undo()
        fresh = VortexLattice(6, 16, velocity_at=velocity_at).solve(bent.nodes, 10.0, ALPHA)
        monkeypatch.setattr(Filaments, "velocity", no_biot_savart)
        errors.append(np.abs(reused.dp - fresh.dp).max() / np.abs(fresh.dp).max())
    assert errors[0] / errors[1] > 1.8
    assert errors[0] < 2e-3       # 6e-4 (midpoint) and 7e-4 (control point) measured
    # the matrix is part of the factorization's dict (an FMU state): restored, it is reused again
    restored = type(stored).from_dict(stored.to_dict())
    again = lattice.solve(bent.nodes, 10.0, ALPHA, factorization=restored, method="reuse")
    np.testing.assert_array_equal(again.dp, reused.dp)
    # a new factorization without preparing has no matrix
    monkeypatch.undo()
    assert lattice.solve(flat.nodes, 10.0, ALPHA).factorization.velocity is None


@pytest.mark.parametrize("nc, ns", [(1, 5), (5, 1), (3, 4)])
@pytest.mark.parametrize("velocity_at", VELOCITY_POINTS)
def test_velocity_matrix_matches_biot_savart_in_row_blocks(nc, ns, velocity_at):
    """Single-strip and single-row lattices, several row blocks on two worker threads."""
    x = mesh.rectangle(1.0, 2.0, nc, ns).nodes
    x = x + 0.02 * np.random.default_rng(nc * 10 + ns).normal(size=x.shape)
    lattice = VortexLattice(nc, ns, velocity_at=velocity_at, chunk_bytes=512, workers=2)
    exact = lattice.solve(x, 10.0, ALPHA, prepare_reuse=True)
    same = lattice.solve(x, 10.0, ALPHA, factorization=exact.factorization, method="reuse")
    scale = np.abs(exact.velocity).max()
    np.testing.assert_allclose(same.velocity, exact.velocity, rtol=0, atol=1e-12 * scale)


def test_spanwise_and_chordwise_loading():
    m = elliptic_plate(6, 8, 40)
    r = VortexLattice(8, 40).solve(m.nodes, 10.0, np.radians(3))
    s = loads.spanwise(r.nodes, r.nc, r.ns, r.dp, r.alpha, r.q, r.c_ref)
    inner = np.abs(s["eta"] - 0.5) < 0.4
    assert np.ptp(s["cl"][inner]) < 0.03 * s["cl"].mean()  # elliptic loading: nearly constant cl
    # the strips' pressure forces add up to the panels' and, on a flat plate, to the lattice's lift
    # (the Kutta-Joukowski forces there are normal to the plate but for the induced drag)
    pressure_lift = np.sum(r.dp * r.areas * (r.normals @ [-np.sin(r.alpha), 0, np.cos(r.alpha)]))
    assert np.sum(s["lift_per_span"] * s["width"]) == pytest.approx(pressure_lift, rel=1e-12)
    assert pressure_lift == pytest.approx(r.lift, rel=1e-2)
    x_c, load = loads.chordwise(r.nodes, r.nc, r.ns, r.dp, r.q, [0.25, 0.5])
    assert x_c.shape == load.shape == (2, 8)
    assert np.all((x_c > 0) & (x_c < 1)) and np.all(np.diff(load, axis=1) < 0)
    mid = np.interp(0.5, s["eta"], s["cl"])
    dx = np.diff(np.concatenate([[0.0], 0.5 * (x_c[1, 1:] + x_c[1, :-1]), [1.0]]))
    assert np.sum(load[1] * dx) == pytest.approx(mid, rel=0.02)


# --------------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    m = mesh.rectangle(1.0, 4.0, 4, 6)
    lattice = VortexLattice(4, 6)
    solve = lambda x, V=10.0, a=ALPHA, rho=1.2: lattice.solve(x, V, a, rho)  # noqa: E731
    with pytest.raises(ValueError, match="shape"):
        solve(m.nodes[:-1])
    with pytest.raises(ValueError, match="shape"):
        solve(m.nodes.reshape(5, 7, 3))
    for bad in (np.nan, np.inf):
        x = m.nodes.copy()
        x[3, 2] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            solve(x)
    g = m.grid().copy()
    g[2:4, 2] = g[2:4, 1]  # panel (1, 2) loses its chord
    with pytest.raises(ValueError, match="zero area"):
        solve(g)
    g = m.grid().copy()
    g[3, 2, 0] = -0.2  # node (2, 3) pulled ahead of the leading edge: bow-tie panels
    with pytest.raises(ValueError, match="folded"):
        solve(g)
    g = m.grid().copy()
    g[4:, :, 1] = 2 * g[3, 0, 1] - g[4:, :, 1] + 1e-3  # the outboard part folded back on itself
    g[4:, :, 2] = 1e-3
    with pytest.raises(ValueError, match="folded|flip"):
        solve(g)
    for V in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="V_inf"):
            solve(m.nodes, V=V)
    with pytest.raises(ValueError, match="rho"):
        solve(m.nodes, rho=0.0)
    for a in (np.nan, np.inf):
        with pytest.raises(ValueError, match="alpha"):
            solve(m.nodes, a=a)
    with pytest.raises(ValueError, match="wake"):
        VortexLattice(4, 6, wake="up")
