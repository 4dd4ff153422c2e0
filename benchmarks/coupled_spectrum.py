"""Largest eigenvalues of the linearized coupled map at a converged state, and where their
modes live.

    python benchmarks/coupled_spectrum.py [--case sail] [--mesh 24x24] [-k 6] [--bending] [--fmu-dir DIR]

The implicit phase iterates the map G: dp -> dp_aero(x_eq(dp)): the structure in
equilibrium with the pressures dp, then the lattice on that shape. Its Jacobian at the
converged state, J v = d dp_aero/dx . K^-1 dR/d(dp) v, is applied matrix-free (K the
structure's tangent with the follower-load stiffness, the lattice's derivative by central
differences) and its largest eigenvalues are found by ARPACK. A plain or constantly relaxed
iteration converges only when every eigenvalue has real part < 1; IQN-ILS is a
quasi-Newton method and needs no such bound, but the more and the larger the eigenvalues
outside the unit circle, the more iterations it takes.

The same spectrum with the taut (isotropic) material tangent in place of the wrinkled one,
at the same state and stresses, shows how much of it comes from the wrinkle model: a
wrinkled point has no stiffness across its wrinkles. ``--bending`` gives the membrane its
film's bending stiffness (memwing.bending), which resists bending across the wrinkles.
"""

import argparse
import time

import numpy as np
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from memwing import cases, wrinkle
from memwing.element import pressure_stiffness, tangent_stiffness
from memwing.vortex_lattice import VortexLattice
from memwing.options import argparse_type, parse_mesh
from orchestrator.api import open_fmu
from orchestrator.fmu_cache import build_or_reuse
from memwing.velocity_stepping import couple as run


def converged_state(case, fmu_dir):
    paths = build_or_reuse(case, fmu_dir)
    structure = open_fmu(paths["MembraneStructure"], case)
    aero = open_fmu(paths["VortexLattice"], case)
    try:
        result = run(structure, aero, case.V_final)
    finally:
        structure.close()
        aero.close()
    if not result.converged:
        raise SystemExit("the coupled run did not converge")
    return result.positions, result.dp


def tangent(membrane, dp, taut: bool):
    """K_L + K_NL - dR/du at the membrane's state, with the wrinkled or the taut tangent."""
    x, F, _, resp = membrane._material_state()
    D = np.broadcast_to(wrinkle.taut_matrix(membrane.E, membrane.nu), resp.tangent.shape) if taut else resp.tangent
    Ke = tangent_stiffness(F, resp.stress, D, membrane.geometry) - pressure_stiffness(x, dp)
    return membrane.assemble_matrix(Ke), resp.state


def spectrum(case, x, dp, K, k):
    membrane = case.membrane()
    membrane.u = x - case.mesh.nodes
    lu = spla.splu(K.tocsc())
    lattice = VortexLattice(case.mesh.nc, case.mesh.ns)
    flow = dict(alpha=case.alpha, rho=case.rho, S_ref=case.S_ref, c_ref=case.c_ref)
    size = np.abs(membrane.u).max()

    def apply(v):
        dx = membrane.expand(lu.solve(membrane.load(v)))
        eps = 1e-4 * size / max(np.abs(dx).max(), 1e-300)
        plus = lattice.solve(x + eps * dx, case.V_final, **flow).dp
        minus = lattice.solve(x - eps * dx, case.V_final, **flow).dp
        return (plus - minus) / (2 * eps)

    n = case.mesh.n_panels
    values, vectors = spla.eigs(spla.LinearOperator((n, n), matvec=apply, dtype=float), k=k, which="LM", tol=1e-6)
    order = np.argsort(-np.abs(values))
    return values[order], vectors[:, order]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="sail")
    ap.add_argument("--mesh", type=argparse_type(parse_mesh), default=(24, 24))
    ap.add_argument("-k", type=int, default=6, help="eigenvalues to find")
    ap.add_argument("--bending", action="store_true", help="the film's bending stiffness on")
    ap.add_argument("--fmu-dir", default="fmu-build")
    args = ap.parse_args()
    nc, ns = args.mesh
    case = cases.get(args.case, nc=nc, ns=ns, bending=args.bending or None)
    with threadpool_limits(1, "blas"):
        t0 = time.perf_counter()
        x, dp = converged_state(case, args.fmu_dir)
        print(f"{case.name} {nc}x{ns}: converged in {time.perf_counter() - t0:.1f} s")
        membrane = case.membrane()
        membrane.u = x - case.mesh.nodes
        for taut in (False, True):
            K, state = tangent(membrane, dp, taut)
            values, vectors = spectrum(case, x, dp, K, args.k)
            print("taut tangent everywhere:" if taut else "wrinkled tangent (the model's):")
            wrinkled = (state == wrinkle.WRINKLED).mean(axis=1)        # per panel
            for value, vector in zip(values, vectors.T):
                top = np.argsort(-np.abs(vector))[:6]
                where = ", ".join(f"({p % nc},{p // nc})" for p in top)
                print(f"  {value.real:+7.3f} {value.imag:+7.3f}i  |l| = {abs(value):6.3f}   largest on panels (i,j) "
                      f"{where}; wrinkled there: {100 * wrinkled[top].mean():.0f} %")


if __name__ == "__main__":
    main()
