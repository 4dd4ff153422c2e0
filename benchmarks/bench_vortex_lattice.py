"""Vortex-lattice performance and mesh convergence; prints its figures.

    python benchmarks/bench_vortex_lattice.py [--quick]

1. Influence-matrix assembly (the ring-form matrix that solve() factors) and its LU solve at
   576, 2,500 and 10,000 panels (elliptic plate, nc = ns), next to a bare scipy.linalg.lu_factor + lu_solve of a random matrix of the same
   size in the same run; peak memory of one full ``solve`` (numpy allocations, tracemalloc)
   and the process's peak resident size.
2. Elliptic-plate CL_alpha against Helmbold for A = 4, 6, 8 as the spanwise count ns grows
   (nc = 8, cosine spanwise, uniform chordwise).
"""

import argparse
import resource
import time
import tracemalloc

import numpy as np
import scipy.linalg

from memwing import mesh
from memwing.vortex_lattice import VortexLattice, helmbold_lift_slope


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def performance(sizes):
    """Best of a few interleaved repeats: this machine's timings vary by up to 2x run to run."""
    print("panels  nc x ns   assembly   LU+solve   bare LU+solve   assembly/bare LU   full solve"
          "   peak (solve)   peak RSS")
    alpha = np.radians(4.0)
    rng = np.random.default_rng(0)
    for n in sizes:
        m = mesh.ellipse(1.0, 6.0, n, n)
        lattice = VortexLattice(n, n)
        n_p = n * n
        rhs = np.ones(n_p)
        t_asm, t_lu, t_bare = [], [], []
        for _ in range(5 if n_p <= 2500 else 2):
            t, A = timed(lambda: lattice.system_matrix(m.nodes, alpha))
            t_asm.append(t)
            # as solve() does it: A.T is Fortran-ordered and factored in place
            t, _ = timed(lambda: scipy.linalg.lu_solve(
                scipy.linalg.lu_factor(A.T, overwrite_a=True, check_finite=False), rhs, trans=1))
            t_lu.append(t)
            del A
            B = rng.random((n_p, n_p)) + n_p * np.eye(n_p)
            t, _ = timed(lambda: scipy.linalg.lu_solve(scipy.linalg.lu_factor(B), rhs))
            t_bare.append(t)
            del B
        tracemalloc.start()
        t_full, result = timed(lambda: lattice.solve(m.nodes, 10.0, alpha))
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"{n_p:6d}  {n:3d} x {n:<3d}  {min(t_asm):8.3f} s {min(t_lu):8.3f} s  {min(t_bare):12.3f} s"
              f"  {min(t_asm) / min(t_bare):14.2f}     {t_full:9.3f} s   {peak / 2**30:8.2f} GB"
              f"   {rss:6.2f} GB   (CL = {result.CL:.4f})")
    print("peak (solve): numpy allocations during one full solve (tracemalloc); peak RSS includes"
          " the bare LU's matrix and its copy")


def convergence(ns_list, nc=8):
    alpha = np.radians(1.0)
    helmbold = {A: float(helmbold_lift_slope(A)) for A in (4, 6, 8)}
    print(f"\nElliptic flat plate, nc = {nc}, cosine spanwise: CL_alpha (1/rad) and % from Helmbold")
    print("   ns  " + "".join(f"        A = {A} ({helmbold[A]:.3f})" for A in helmbold))
    for ns in ns_list:
        row = []
        for A in helmbold:
            m = mesh.ellipse(4.0 / (np.pi * A), 1.0, nc, ns)
            cla = VortexLattice(nc, ns).solve(m.nodes, 10.0, alpha).CL / alpha
            row.append(f"   {cla:8.4f} ({100 * (cla / helmbold[A] - 1):+6.2f} %)")
        print(f"{ns:5d}  " + "".join(row))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the 10,000-panel case")
    args = parser.parse_args()
    performance([24, 50] if args.quick else [24, 50, 100])
    convergence([12, 24, 48, 96, 192] if args.quick else [12, 24, 48, 96, 192, 384])
