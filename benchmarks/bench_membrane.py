"""Membrane assembly and Newton-iteration timings (issue: 100 x 100 assembly < 0.3 s,
one Newton iteration < 1 s on 2 cores).

    python benchmarks/bench_membrane.py [--sizes 24 50 100 200] [--repeat 3]
"""

import argparse
import time

import numpy as np

from memwing import mesh
from memwing.membrane import Membrane
from memwing.newton import NewtonSolver


def deformed_square(n):
    m = mesh.rectangle(1.0, 1.0, n, n, y0=0.0)
    M = Membrane(m, 1e6, 0.3, 1e-3, {"perimeter": "xyz"})
    x, y = m.nodes[:, 0], m.nodes[:, 1]
    M.u[:, 2] = 0.1 * np.sin(np.pi * x) * np.sin(np.pi * y)  # a taut, pressurized shape
    M.u[:, 0] = 0.01 * np.sin(2 * np.pi * x) * np.sin(np.pi * y)
    return M


def best(f, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[24, 50, 100, 200])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"{'mesh':>9} {'DOFs':>7} {'assemble K,F [s]':>17} {'Newton iter [s]':>16} {'per element [us]':>17}")
    for n in args.sizes:
        M = deformed_square(n)
        t_asm = best(lambda: M.system(1.0), args.repeat)
        solver = NewtonSolver(M)
        state = solver.get_state()

        def iteration():
            solver.set_state(state)
            solver.iterate(1.0)

        t_it = best(iteration, args.repeat)
        print(f"{n:>4}x{n:<4} {3 * M.mesh.n_nodes:>7} {t_asm:>17.3f} {t_it:>16.3f} {1e6 * t_asm / n**2:>17.2f}")


if __name__ == "__main__":
    main()
