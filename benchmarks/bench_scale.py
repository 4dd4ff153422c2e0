"""Whole runs at growing meshes: wall time as a whole process, its split, peak memory.

    python benchmarks/bench_scale.py [--case sail] [--meshes 24x24,50x50] [--repeats 3]
        [--lattice-panels 10000] [--fmu-dir DIR] [--options=--bending]

For each mesh it runs ``memwing run CASE --mesh M`` as a separate process (once first to
build the FMUs, then ``--repeats`` times) and prints: elements, the whole-process wall time
(median and range), the coarser levels of mesh sequencing and their time, the coupled
solve's time and its split (build/load, solve with its aerodynamics / structure /
exchange, reports), the peak resident memory of the process,
implicit iterations, CL, CDi, CM_le, and a machine yardstick (a dense 1000 x 1000 LU in this
process, best of 5), so figures from a drifting machine can be compared by their ratio.
``--lattice-panels N`` also times one full lattice solve on a flat N-panel rectangle
against a bare LU + solve of a dense matrix of the same size, in the same process, and a
solve of the cambered rectangle by GMRES preconditioned by the flat one's LU (what each
implicit iteration of a coupled run does), with its iterations and its difference from the
direct solve, and the krylov solve of the cambered rectangle without a factorization (its
own single-precision LU, the first solve of a mesh sequence's level). ``--options`` adds
options to every run (e.g. ``--options=--bending``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.linalg


def yardstick() -> float:
    a = np.random.default_rng(0).normal(size=(1000, 1000))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        scipy.linalg.lu_factor(a)
        best = min(best, time.perf_counter() - t0)
    return best


def whole_run(case, mesh, out, fmu_dir, options=()):
    """Wall time (s), peak RSS (bytes) and results.json of one `memwing run` process."""
    cmd = [sys.executable, "-c", "import sys; from orchestrator.cli import entry; sys.exit(entry())",
           "run", case, "--mesh", mesh, "--out", str(out), "--fmu-dir", str(fmu_dir), *options]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode not in (0, 3):
        raise SystemExit(f"memwing run {case} --mesh {mesh} failed ({proc.returncode}): {err[-500:]}")
    return wall, usage.ru_maxrss * 1024, json.loads((out / "results.json").read_text())


def _levels(data, split) -> str:
    """The coarser levels of mesh sequencing and their time, e.g. "12x12: 2.20"; "-" if none."""
    if not data.get("levels"):
        return "-"
    return f"{','.join(level['mesh'] for level in data['levels'])}: {split['sequence']:.2f}"


def lattice_against_lu(n_panels: int) -> dict:
    """Seconds of a full direct solve, a bare LU + solve and a krylov solve; its iterations
    and largest dp difference from the direct solve (relative to the largest dp)."""
    from memwing import mesh
    from memwing.vortex_lattice import VortexLattice

    n = int(round(np.sqrt(n_panels)))
    flat = mesh.rectangle(1.0, 2.0, n, n)
    cambered = mesh.rectangle(1.0, 2.0, n, n, camber=lambda t, y: 0.03 * np.sin(np.pi * t))
    lattice, alpha = VortexLattice(n, n), np.radians(5.0)
    t0 = time.perf_counter()
    first = lattice.solve(flat.nodes, 10.0, alpha)
    full = time.perf_counter() - t0
    t0 = time.perf_counter()
    krylov = lattice.solve(cambered.nodes, 10.0, alpha, factorization=first.factorization, method="krylov")
    t_krylov = time.perf_counter() - t0
    del first
    t0 = time.perf_counter()
    own = lattice.solve(cambered.nodes, 10.0, alpha, method="krylov")   # a single LU of its own + GMRES
    t_own = time.perf_counter() - t0
    own_dp, own_iterations = own.dp, own.krylov_iterations
    del own                      # its LU
    direct = lattice.solve(cambered.nodes, 10.0, alpha)
    error = float(np.abs(krylov.dp - direct.dp).max() / np.abs(direct.dp).max())
    own_error = float(np.abs(own_dp - direct.dp).max() / np.abs(direct.dp).max())
    iterations = krylov.krylov_iterations
    del direct, krylov           # their LUs
    a = np.random.default_rng(1).normal(size=(n * n, n * n)) + n * n * np.eye(n * n)
    t0 = time.perf_counter()
    scipy.linalg.lu_solve(scipy.linalg.lu_factor(a, overwrite_a=True, check_finite=False), np.ones(n * n))
    return {"full": full, "bare": time.perf_counter() - t0, "krylov": t_krylov,
            "iterations": iterations, "error": error, "own": t_own, "own_iterations": own_iterations,
            "own_error": own_error}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="sail")
    ap.add_argument("--meshes", default="24x24,50x50")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lattice-panels", type=int, default=0)
    ap.add_argument("--fmu-dir", type=Path, default=None)
    ap.add_argument("--options", default="", help="more options of every run, e.g. --options=--bending")
    args = ap.parse_args(argv)
    options = args.options.split()
    fmu_dir = args.fmu_dir or Path(tempfile.mkdtemp(prefix="memwing-scale-"))
    print(f"yardstick (dense 1000 x 1000 LU): {1e3 * yardstick():.1f} ms")
    header = ("mesh", "elements", "wall median [s]", "range", "coarser levels [s]", "build+load", "solve", "aero",
              "structure", "exchange", "reports", "peak RSS [MB]", "implicit", "CL", "CDi", "CM_le")
    print(" | ".join(header))
    with tempfile.TemporaryDirectory(prefix="memwing-scale-out-") as tmp:
        for mesh in args.meshes.split(","):
            out = Path(tmp) / mesh
            whole_run(args.case, mesh, out, fmu_dir, options)            # builds the FMUs
            runs = [whole_run(args.case, mesh, out, fmu_dir, options) for _ in range(args.repeats)]
            walls = [r[0] for r in runs]
            wall, rss, data = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
            t, s = data["time_split_s"], data["solve_split_s"]
            nc, ns = (int(v) for v in mesh.lower().split("x"))
            print(" | ".join([mesh, str(nc * ns), f"{statistics.median(walls):.2f}",
                              f"{min(walls):.2f}-{max(walls):.2f}", _levels(data, t), f"{t['build_and_load']:.2f}",
                              f"{t['solve']:.2f}", f"{s['aerodynamics']:.2f}", f"{s['structure']:.2f}",
                              f"{s['exchange']:.2f}", f"{t['reports']:.2f}", f"{rss / 2**20:.0f}",
                              str(data["n_implicit_iterations"]), f"{data['CL']:.6f}", f"{data['CDi']:.6f}",
                              f"{data['CM_le']:.6f}"]))
    if args.lattice_panels:
        r = lattice_against_lu(args.lattice_panels)
        print(f"lattice at {args.lattice_panels} panels: full solve {r['full']:.2f} s, bare LU + solve "
              f"{r['bare']:.2f} s, ratio {r['full'] / r['bare']:.2f}; krylov solve of the cambered plate "
              f"{r['krylov']:.2f} s ({r['iterations']} GMRES iterations, ratio {r['krylov'] / r['bare']:.2f}), "
              f"dp equal to the direct solve's to {r['error']:.1e}; a krylov solve of it without a "
              f"factorization (a single-precision LU of its own) {r['own']:.2f} s ({r['own_iterations']} "
              f"GMRES iterations, ratio {r['own'] / r['bare']:.2f}, dp to {r['own_error']:.1e})")
    print(f"yardstick (dense 1000 x 1000 LU): {1e3 * yardstick():.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
