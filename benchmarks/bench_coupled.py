"""End-to-end wall time of a coupled case through the FMUs, split into aerodynamics,
structure and exchange (issue goal: the 24 x 24 sail under 5 s on 2 cores).

    python benchmarks/bench_coupled.py [--case sail] [--mesh 24x24] [--steps 100]
        [--max-iterations 300] [--explicit-refactor-interval 20] [--blas-threads 1]

Besides the split it counts the structure's Newton iterations and the lattice solves, and
times one library Newton iteration (full tangent) at the converged shape, outside the FMUs:
a yardstick of the machine's speed, which drifts on a shared VM (compare configurations
in interleaved runs, or by the ratio of the total to that yardstick).
"""

import argparse
import tempfile
import time

from threadpoolctl import threadpool_limits

from memwing import cases
from memwing.newton import NewtonSolver
from memwing.options import argparse_type, parse_mesh
from orchestrator.api import open_fmu
from orchestrator.fmu_cache import build_or_reuse
from memwing.options import Settings
from memwing.velocity_stepping import couple as run


def newton_yardstick(case, positions, dp, repeat=5, number=10):
    """Best time of one NewtonSolver.iterate (new tangent) at this state, seconds."""
    solver = NewtonSolver(case.membrane())
    state = {"u": positions - case.mesh.nodes, "iteration": 1, "residual": 1.0}
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            solver.set_state(state)
            solver.iterate(dp)
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="sail")
    ap.add_argument("--mesh", type=argparse_type(parse_mesh), default=(24, 24))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--max-iterations", type=int, default=300)
    ap.add_argument("--fmu-dir", default=None)
    ap.add_argument("--blas-threads", type=int, default=1)
    ap.add_argument("--explicit-refactor-interval", type=int, default=None)
    args = ap.parse_args()
    nc, ns = args.mesh
    case = cases.get(args.case, nc=nc, ns=ns)
    root = args.fmu_dir or tempfile.mkdtemp(prefix="memwing-bench-")
    t0 = time.perf_counter()
    paths = build_or_reuse(case, root)
    t_build = time.perf_counter() - t0
    structure = open_fmu(paths["MembraneStructure"], case)
    aero = open_fmu(paths[case.aero], case)
    changes = dict(n_steps=args.steps, max_iterations=args.max_iterations,
                   explicit_refactor_interval=args.explicit_refactor_interval)
    settings = Settings(**{k: v for k, v in changes.items() if v is not None})
    try:
        t0 = time.perf_counter()
        with threadpool_limits(limits=args.blas_threads, user_api="blas"):
            result = run(structure, aero, case.V_final, settings)
        wall = time.perf_counter() - t0
        factorized = structure.get_integer("factorizations")
    finally:
        structure.close()
        aero.close()
    n = len(result.history)
    t = result.timings
    with threadpool_limits(limits=args.blas_threads, user_api="blas"):
        yardstick = newton_yardstick(case, result.positions, result.dp)
    print(f"{case.name} {nc}x{ns}: {settings.n_steps} explicit steps + {result.n_implicit_iterations} "
          f"implicit iterations ({settings.acceleration}, {result.rollbacks} rollbacks), "
          f"converged: {result.converged}, last R_U {result.history[-1]['R_U']:.2e}")
    print(f"  FMU build (not in the total): {t_build:.2f} s")
    print(f"  total       {wall:8.3f} s   ({1e3 * wall / n:.2f} ms per exchange, {n} exchanges)")
    for name in ("aerodynamics", "structure", "exchange"):
        v = getattr(t, name)
        print(f"  {name:<11} {v:8.3f} s   ({100 * v / wall:4.1f} %, {1e3 * v / n:.2f} ms per exchange)")
    other = wall - t.aerodynamics - t.structure - t.exchange
    print(f"  master      {other:8.3f} s   ({100 * other / wall:4.1f} %)")
    newton = sum(row["structure_steps"] for row in result.history)
    reuse = (f" (one in {settings.explicit_refactor_interval} factorized)"
             if "refactor_interval" in aero.variables else "")
    print(f"  yardstick: one library Newton iteration at the converged shape {1e3 * yardstick:.2f} ms; "
          f"total / yardstick = {wall / yardstick:.0f}")
    print(f"  structure: {newton} Newton iterations ({1e3 * t.structure / newton:.1f} ms each, "
          f"{factorized} with a new tangent); "
          f"aero: {result.n_explicit_steps} explicit solves{reuse}, {result.n_implicit_iterations} at V_final")


if __name__ == "__main__":
    main()
