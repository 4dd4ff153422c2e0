#!/usr/bin/env python
"""Cost of coupling through FMI: data exchange and a whole coupled iteration.

    python benchmarks/bench_exchange.py [--grids 24 100] [--iterations 8] [--repeats 3]

For each n x n grid it builds the FMUs (square case, alpha = 5 deg so the lattice loads
the membrane) and prints the time of one exchange: all node positions from
MembraneStructure to VortexLattice and all pressures back (get x, y, z; set x, y, z;
get dp; set dp), with numpy-backed fmi2GetReal/fmi2SetReal calls.

For the first grid (24 x 24 by default) it also times a Gauss-Seidel coupled iteration
(positions -> lattice solve -> pressures -> Newton iteration) through the FMUs and the
same library calls in-process (VortexLattice.solve, NewtonSolver.iterate,
Membrane.counts), checks that both give the same positions, and prints the ratio
(goal: at most 1.10).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from orchestrator import fmu as driver  # noqa: E402
from orchestrator.fmu import LoadedFMU  # noqa: E402
from memwing import cases  # noqa: E402
from memwing.newton import NewtonSolver  # noqa: E402
from memwing.vortex_lattice import VortexLattice  # noqa: E402

CASE = "square"
OVERRIDES = {"alpha_deg": 5.0}


def time_exchange(S, A, repeats=50):
    driver.exchange(S, A)
    best = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats):
            driver.exchange(S, A)
        best.append((time.perf_counter() - t0) / repeats)
    return min(best)


def fmu_iterations(fmus, case, n_iter):
    S = LoadedFMU(fmus["MembraneStructure"]).initialize()
    A = LoadedFMU(fmus["VortexLattice"]).initialize()
    try:
        t0 = time.perf_counter()
        for k in range(n_iter):
            driver.gauss_seidel_step(S, A, float(k), 1.0)
        elapsed = time.perf_counter() - t0
        return elapsed / n_iter, S.positions()
    finally:
        S.close()
        A.close()


def library_iterations(case, n_iter):
    m = case.membrane()
    solver = NewtonSolver(m)
    lattice = VortexLattice(case.mesh.nc, case.mesh.ns)
    moment_point = lattice.reference(lattice.grid(case.mesh.nodes))["moment_point"]
    # as the FMU: the first solve factorizes, the next ones go by GMRES on its LU, each
    # starting from the last solve's circulations (the speed is constant here)
    factorization = r = None
    t0 = time.perf_counter()
    for k in range(n_iter):
        positions = m.positions
        r = lattice.solve(np.ascontiguousarray(positions), case.V_final, alpha=case.alpha, rho=case.rho,
                          S_ref=case.S_ref, c_ref=case.c_ref, moment_point=moment_point,
                          factorization=factorization, method="krylov", guess=None if r is None else r.gamma)
        factorization = r.factorization
        solver.iterate(r.dp, prestrain=solver.first_prestrain(r.dp, case.prestrain), relaxation=1.0)
        m.counts()
    elapsed = time.perf_counter() - t0
    return elapsed / n_iter, m.positions


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grids", type=int, nargs="+", default=[24, 100])
    parser.add_argument("--iterations", type=int, default=8, help="coupled iterations per timing run")
    parser.add_argument("--repeats", type=int, default=3, help="timing runs, alternating FMU and in-process (the fastest of each is reported)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="memwing_bench_") as tmp:
        for g, n in enumerate(args.grids):
            t0 = time.perf_counter()
            fmus = build_fmus.build(cases.get(CASE, nc=n, ns=n, **OVERRIDES), Path(tmp) / f"{n}x{n}",
                                    models=("MembraneStructure", "VortexLattice"))
            build_s = time.perf_counter() - t0
            S = LoadedFMU(fmus["MembraneStructure"]).initialize()
            A = LoadedFMU(fmus["VortexLattice"]).initialize()
            values = 3 * (n + 1) ** 2 + n * n          # each one got from an FMU and set in the other
            dt = time_exchange(S, A, repeats=50 if n <= 40 else 5)
            S.close()
            A.close()
            print(f"{n:>3d} x {n:<3d} build {build_s:6.2f} s   one exchange {dt * 1e3:8.3f} ms "
                  f"({values} values got and set, {dt / values * 1e9:5.1f} ns per value)")
            if g == 0:
                case = cases.get(CASE, nc=n, ns=n, **OVERRIDES)
                fmu_t, lib_t = [], []
                for _ in range(args.repeats):
                    t_f, x_f = fmu_iterations(fmus, case, args.iterations)
                    t_l, x_l = library_iterations(case, args.iterations)
                    fmu_t.append(t_f)
                    lib_t.append(t_l)
                    assert np.allclose(x_f, x_l, rtol=0, atol=1e-12), "FMU and library disagree"
                t_f, t_l = min(fmu_t), min(lib_t)
                print(f"{n:>3d} x {n:<3d} coupled iteration: FMUs {t_f * 1e3:8.2f} ms, in-process "
                      f"{t_l * 1e3:8.2f} ms, ratio {t_f / t_l:.3f} (goal <= 1.10)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
