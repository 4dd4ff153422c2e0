"""Robustness of the coupled solve with default settings: one row per run of `memwing run`.

    python benchmarks/bench_robustness.py [--quick] [--only sail] [--out DIR] [--fmu-dir DIR]
        [--options "--n-steps 50"]

Each run is a whole `memwing run` process with no solver option; the row gives whether it
converged (R_U < 1e-10 and the interface tolerance), CL, CDi, CM_le, the velocity steps
taken, the rollbacks, the implicit iterations and the wall time. ``--options`` adds options
to every run (to try a candidate default on the whole matrix). ``--quick`` runs the
smaller part of the matrix that the slow-marked test runs. The matrix:

* sail and rectangular wing at 8x8, 16x16, 24x24, 32x32, 40x40, 48x48, 64x64, 48x24, 24x48;
* the sail at 24x24 with alpha 5, 10, 30 deg, Pi1 8, 12, 40, nu 0.3;
* the rectangular wing at 24x24 with alpha 5, 25 deg, Pi1 5, 60;
* the clamped square up to 64x64.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MESHES = ["8x8", "16x16", "24x24", "32x32", "40x40", "48x48", "64x64", "48x24", "24x48"]
QUICK = [("sail", "8x8", []), ("sail", "32x32", []), ("rectangular", "16x16", ["--alpha", "25"]),
         ("square", "32x32", ["--Pi1", "10"])]


def matrix():
    """The whole matrix, cheapest runs first."""
    runs = [(case, mesh, []) for mesh in MESHES[:4] + MESHES[7:] for case in ("sail", "rectangular")]
    runs += [("sail", "24x24", ["--alpha", a]) for a in ("5", "10", "30")]
    runs += [("sail", "24x24", ["--Pi1", p]) for p in ("8", "12", "40")]
    runs += [("sail", "24x24", ["--nu", "0.3"])]
    runs += [("rectangular", "24x24", ["--alpha", a]) for a in ("5", "25")]
    runs += [("rectangular", "24x24", ["--Pi1", p]) for p in ("5", "60")]
    runs += [("square", m, ["--Pi1", "10"]) for m in ("8x8", "16x16", "32x32", "64x64")]
    runs += [(case, mesh, []) for mesh in MESHES[4:7] for case in ("sail", "rectangular")]
    return runs


def run_one(case, mesh, options, out: Path, fmu_dir: Path, extra=()) -> dict:
    """One `memwing run` as its own process: its results.json fields, or its error."""
    folder = out / f"{case}-{mesh}{''.join(options).replace('--', '-')}"
    command = [sys.executable, "-m", "orchestrator.cli", "run", case, "--mesh", mesh, *options,
               "--out", str(folder), "--fmu-dir", str(fmu_dir), *extra]
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row = {"case": case, "mesh": mesh, "options": " ".join(options), "exit": done.returncode, "wall_s": wall}
    results = folder / "results.json"
    if results.exists() and done.returncode in (0, 3):
        data = json.loads(results.read_text())
        row.update({k: data.get(k) for k in ("converged", "CL", "CDi", "CM_le", "n_explicit_steps",
                                              "rollbacks", "n_implicit_iterations")})
        if case == "square":
            row["CL"] = data.get("k")      # the square's figure is k = Pi1 w / c
    else:
        row["error"] = (done.stderr.strip().splitlines() or ["?"])[-1][:160]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the smaller matrix of the slow test")
    ap.add_argument("--only", help="only runs of this case")
    ap.add_argument("--out", type=Path, default=None, help="result folders (default: a temporary one)")
    ap.add_argument("--fmu-dir", type=Path, default=Path("fmu-build"))
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    ap.add_argument("--options", default="", help="more options of every run, e.g. \"--n-steps 50\"")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="memwing-robustness-"))
    runs = QUICK if args.quick else matrix()
    runs = [r for r in runs if args.only in (None, r[0])]
    print(f"{'case':<12} {'mesh':<6} {'options':<12} {'conv':<5} {'CL (k)':>9} {'CDi':>8} {'CM_le':>9} "
          f"{'steps':>5} {'rollb':>5} {'impl':>5} {'wall s':>7}", flush=True)
    rows = []
    for case, mesh, options in runs:
        row = run_one(case, mesh, options, out, args.fmu_dir, args.options.split())
        rows.append(row)
        if "error" in row:
            print(f"{case:<12} {mesh:<6} {row['options']:<12} FAIL  {row['error']}  ({row['wall_s']:.1f} s)", flush=True)
            continue
        fmt = lambda v, f: format(v, f) if isinstance(v, (int, float)) else "-"  # noqa: E731
        print(f"{case:<12} {mesh:<6} {row['options']:<12} {str(row['converged']):<5} {fmt(row['CL'], '9.5f')} "
              f"{fmt(row['CDi'], '8.5f')} {fmt(row['CM_le'], '9.5f')} {fmt(row['n_explicit_steps'], '5d')} "
              f"{fmt(row['rollbacks'], '5d')} {fmt(row['n_implicit_iterations'], '5d')} {row['wall_s']:7.1f}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    failed = [r for r in rows if not r.get("converged")]
    print(f"{len(rows) - len(failed)} of {len(rows)} converged")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
