"""Fixed against force-free wake: coupled runs of the rectangular wing and the sail; prints a table.

    python benchmarks/wake_study.py [--meshes 24 48] [--cases rectangular sail]
                                    [--wake-sweeps 8] [--fmu-dir DIR]

For each case and mesh n x n: one coupled run (``memwing.run``) with today's fixed
free-stream wake (the VortexLattice FMU's default, ``wake_sweeps`` = 0) and one with the
force-free wake (``aero_parameters={"wake_sweeps": N}``, the other wake parameters at their
defaults), both from FMUs built once into a shared folder (``--fmu-dir``; the wake is a
parameter, not part of the build). Printed per run: CL, CDi, CM_le (the FMU's), whether it
converged, its explicit steps and implicit iterations, its wall time (the build excluded,
timed apart) and the part spent in the aero FMU; per case and mesh the differences
(force-free minus fixed, relative), and, at the fixed run's converged shape, the same
differences of a single library lattice solve (the wake's direct effect, without the
shape's response) and the cost of one lattice solve with each wake (best of three), with
the sweeps the force-free one made and its residual.

Then, without coupling (rigid flat plates, 12 x 24: the rectangle of aspect ratio 2 at 15
deg, the sail's triangle at 20 deg): the force-free wake's CL, CDi and CM_le relative to the
fixed wake for other wake_length, wake_panels, wake_core and wake_tolerance, and the CDi a
Trefftz plane at the end of the relaxed wake would give (the lattice takes it through the
trailing edge; memwing.vortex_lattice module docstring); and the cost of one lattice solve
with each wake on those plates at 24 x 24, 32 x 32 and 48 x 48 (best of three).
``--no-coupled`` prints these parts only.
"""

from __future__ import annotations

import orchestrator
import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import memwing  # noqa: E402
from memwing.vortex_lattice import WAKE_DEFAULTS, VortexLattice  # noqa: E402
from orchestrator.api import resolve_case  # noqa: E402
from orchestrator.fmu_cache import build_or_reuse  # noqa: E402

COEFFICIENTS = ("CL", "CDi", "CM_le")


def best_of(fn, repeats=3):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def lattice_solves(case, positions, sweeps):
    """One library solve with each wake at ``positions``: (time, result) for both."""
    n = case.mesh.nc, case.mesh.ns
    fixed = VortexLattice(*n)
    relaxed = VortexLattice(*n, wake="relaxed", wake_sweeps=sweeps)
    mp = (fixed.reference(fixed.grid(case.mesh.nodes))["moment_point"]
          if case.moment_point is None else case.moment_point)

    def solve(lattice):
        return lattice.solve(positions, case.V_final, case.alpha, case.rho, case.S_ref, case.c_ref, mp)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return best_of(lambda: solve(fixed)), best_of(lambda: solve(relaxed))


def rel(a, b):
    return f"{a / b - 1:+.2e}"


def end_plane_cdi(lattice, result):
    """CDi of the Trefftz plane at the end of the relaxed wake: the lattice's Trefftz
    formula with the wake lines' last nodes in place of the trailing-edge nodes."""
    from types import SimpleNamespace

    grid = np.concatenate([lattice.grid(result.nodes), result.wake[:, -1:]], axis=1)
    v_inf = result.V_inf * np.array([np.cos(result.alpha), 0.0, np.sin(result.alpha)])
    return lattice._trefftz(SimpleNamespace(grid=grid), result.gamma, v_inf, result.rho,
                            result.alpha)[1] / (result.q * result.S_ref)


def sensitivity():
    from memwing import mesh

    settings = [{}, {"wake_length": 2.0}, {"wake_length": 10.0}, {"wake_panels": 8},
                {"wake_panels": 32}, {"wake_core": 0.1}, {"wake_core": 0.5},
                {"wake_tolerance": 1e-3}, {"wake_tolerance": 1e-6, "wake_sweeps": 40}]
    print("\nrigid plates, force-free relative to fixed wake, for other wake parameters:")
    print(f"{'plate':24s} {'parameters':38s} {'sweeps':>6s} {'residual':>9s} {'CL':>9s} {'CDi':>9s} "
          f"{'CM_le':>9s} {'CL_near':>9s} {'CD_near':>9s} {'CDi end':>9s}")
    for label, m, alpha in (("rectangle A=2, 15 deg", mesh.rectangle(1.0, 2.0, 12, 24), 15.0),
                            ("triangle (sail), 20 deg", mesh.triangle(1.0, 2.0, 12, 24), 20.0)):
        a = np.radians(alpha)
        fixed = VortexLattice(m.nc, m.ns).solve(m.nodes, 10.0, a)
        for kw in settings:
            lattice = VortexLattice(m.nc, m.ns, wake="relaxed", **kw)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = lattice.solve(m.nodes, 10.0, a)
            text = ", ".join(f"{k} {v:g}" for k, v in kw.items()) or "defaults"
            print(f"{label:24s} {text:38s} {r.wake_sweeps:6d} {r.wake_residual:9.1e} {rel(r.CL, fixed.CL):>9s} "
                  f"{rel(r.CDi, fixed.CDi):>9s} {rel(r.CM_le, fixed.CM_le):>9s} "
                  f"{rel(r.CL_near, fixed.CL_near):>9s} {rel(r.CD_near, fixed.CD_near):>9s} "
                  f"{rel(end_plane_cdi(lattice, r), fixed.CDi):>9s}", flush=True)


def solve_cost(meshes=(24, 32, 48)):
    from memwing import mesh

    print("\none lattice solve, rigid flat plates (best of 3):")
    for label, make, alpha in (("rectangle A=2, 15 deg", lambda n: mesh.rectangle(1.0, 2.0, n, n), 15.0),
                               ("triangle (sail), 20 deg", lambda n: mesh.triangle(1.0, 2.0, n, n), 20.0)):
        for n in meshes:
            m = make(n)
            a = np.radians(alpha)
            t_fixed, _ = best_of(lambda: VortexLattice(n, n).solve(m.nodes, 10.0, a))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t_free, r = best_of(lambda: VortexLattice(n, n, wake="relaxed").solve(m.nodes, 10.0, a))
            print(f"{label:24s} {n}x{n:<3d} fixed {t_fixed:6.3f} s, force-free {t_free:6.3f} s "
                  f"({t_free / t_fixed:4.1f}x; {r.wake_sweeps} sweeps, residual {r.wake_residual:.1e} rad)", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=int, nargs="+", default=[24, 48])
    ap.add_argument("--cases", nargs="+", default=["rectangular", "sail"])
    ap.add_argument("--wake-sweeps", type=int, default=WAKE_DEFAULTS["wake_sweeps"])
    ap.add_argument("--fmu-dir", type=Path, default=Path(tempfile.gettempdir()) / "memwing-wake-study-fmus")
    ap.add_argument("--no-coupled", action="store_true", help="only the rigid plates' parameter study")
    args = ap.parse_args(argv)
    if args.no_coupled:
        sensitivity()
        return solve_cost()
    print(f"force-free wake: wake_sweeps = {args.wake_sweeps}, "
          + ", ".join(f"{k} = {v:g}" for k, v in WAKE_DEFAULTS.items() if k != "wake_sweeps")
          + f"; FMUs in {args.fmu_dir}", flush=True)
    header = (f"{'case':12s} {'mesh':6s} {'wake':10s} {'CL':>9s} {'CDi':>9s} {'CM_le':>9s} {'conv':>5s} "
              f"{'expl/impl':>9s} {'wall s':>7s} {'aero s':>7s}")
    rows, diffs, costs = [header, "-" * len(header)], [], []
    for name in args.cases:
        for n in args.meshes:
            case, _ = resolve_case(name, (n, n), None)
            t = time.perf_counter()
            build_or_reuse(case, args.fmu_dir)
            build = time.perf_counter() - t
            results = {}
            for wake, parameters in (("fixed", None), ("force-free", {"wake_sweeps": args.wake_sweeps})):
                t = time.perf_counter()
                r = orchestrator.run(name, mesh=(n, n), aero_parameters=parameters, fmu_dir=args.fmu_dir)
                wall = time.perf_counter() - t
                results[wake] = r
                rows.append(f"{name:12s} {n}x{n:<3d} {wake:10s} {r.CL:9.5f} {r.CDi:9.5f} {r.CM_le:9.5f} "
                            f"{str(r.converged):>5s} {r.n_explicit_steps:4d}/{r.n_implicit_iterations:<4d} "
                            f"{wall:7.1f} {r.solve_split_s.get('aerodynamics', float('nan')):7.1f}")
                print(rows[-1], flush=True)
            f, g = results["fixed"], results["force-free"]
            (t_fixed, lf), (t_free, lg) = lattice_solves(case, f.positions, args.wake_sweeps)
            diffs.append(f"{name:12s} {n}x{n:<3d} coupled: CL {rel(g.CL, f.CL)} CDi {rel(g.CDi, f.CDi)} "
                         f"CM_le {rel(g.CM_le, f.CM_le)} | same shape: CL {rel(lg.CL, lf.CL)} "
                         f"CDi {rel(lg.CDi, lf.CDi)} CM_le {rel(lg.CM_le, lf.CM_le)} | "
                         f"wake tip moved {np.abs(lg.wake[:, -1] - lf.wake[:, -1]).max() / case.c_ref:.2f} c_ref")
            run_ratio = g.time_split_s["solve"] / f.time_split_s["solve"]
            costs.append(f"{name:12s} {n}x{n:<3d} build {build:5.1f} s | one lattice solve: "
                         f"fixed {t_fixed:6.3f} s, force-free {t_free:6.3f} s ({t_free / t_fixed:4.1f}x; "
                         f"{lg.wake_sweeps} sweeps, residual {lg.wake_residual:.1e} rad) | "
                         f"coupled run {run_ratio:4.2f}x")
    print()
    print("\n".join(rows))
    print("\ndifferences, force-free relative to fixed wake:")
    print("\n".join(diffs))
    print("\ncost:")
    print("\n".join(costs))
    sensitivity()
    solve_cost()


if __name__ == "__main__":
    main()
