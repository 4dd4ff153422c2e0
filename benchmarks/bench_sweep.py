"""The acceptance measurement of `memwing sweep`: one worker against two.

    python benchmarks/bench_sweep.py [--repeats 3] [--mesh 12x12] [--alpha 4:20:4] [--workers 2]

Runs `memwing sweep rectangular --mesh 12x12 --alpha 4:20:4` as a whole process, serially
(--workers 1) and on two workers, each into a fresh folder (nothing reused), interleaved
(A B, B A, A B, ...) so that drifting load from other processes hits both alike, and prints
every wall time, the medians and their ratio (goal: two workers at most 0.6x serial). The
FMU cache is a fresh folder, warmed before the first measurement, so no build is timed.
The sources are a snapshot of the working tree taken at the start (on PYTHONPATH, ahead of
the editable install), so that edits made meanwhile in the tree change neither the numbers
nor the FMUs (a sweep refuses workers whose sources differ from the client's).
Then it checks that every row of the polar equals a single `memwing run` of its point to
1e-10 (CL, CDi, CM_le). Each run also reports how many cores its processes used (CPU time
over wall time) and how busy the rest of the machine was meanwhile (/proc/stat): another
process's benchmark on a 2-core machine leaves two workers less than two cores.
"""

import argparse
import csv
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KEYS = ("CL", "CDi", "CM_le")


def busy_jiffies() -> tuple[int, int]:
    """(busy, total) CPU time of the whole machine so far, in clock ticks (/proc/stat)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    idle = fields[3] + fields[4]          # idle, iowait
    return sum(fields) - idle, sum(fields)


def memwing(args, env, cwd, check=True, usage=None):
    """`memwing ARGS` as a process in ``cwd`` (not the repository: its folder would come first
    on sys.path, ahead of the snapshot). ``usage``: a dict that gets the CPU time of the
    process and its workers and the machine's busy cores meanwhile."""
    t0, r0, (b0, _) = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN), busy_jiffies()
    done = subprocess.run([sys.executable, "-c", "import sys; from orchestrator.cli import entry; "
                           "sys.exit(entry())", *args], env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1, (b1, _) = resource.getrusage(resource.RUSAGE_CHILDREN), busy_jiffies()
    if usage is not None:
        usage["cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        usage["machine_busy_cores"] = (b1 - b0) / os.sysconf("SC_CLK_TCK") / wall
    if check and done.returncode != 0:
        sys.exit(f"memwing {' '.join(args)} exited with {done.returncode}:\n{done.stderr[-3000:]}")
    return wall, done


def loadavg() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="rectangular")
    ap.add_argument("--mesh", default="12x12")
    ap.add_argument("--alpha", default="4:20:4")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, help="a folder to keep the sweeps in (default: a temporary one)")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="memwing-bench-sweep-"))
    work.mkdir(parents=True, exist_ok=True)
    root = Path(__file__).resolve().parents[1]
    snapshot = work / "source"
    shutil.rmtree(snapshot, ignore_errors=True)
    for part in ("src/memwing", "orchestrator", "fmus", "examples/cases", "build_fmus.py"):
        copy = shutil.copytree if (root / part).is_dir() else shutil.copy2
        (snapshot / part).parent.mkdir(parents=True, exist_ok=True)
        copy(root / part, snapshot / part, **({"ignore": shutil.ignore_patterns("__pycache__")}
                                              if (root / part).is_dir() else {}))
    env = {**os.environ, "MEMWING_FMU_CACHE": str(work / "fmus"),
           "PYTHONPATH": os.pathsep.join([str(snapshot), str(snapshot / "src"), os.environ.get("PYTHONPATH", "")])}
    sweep = ["sweep", args.case, "--mesh", args.mesh, "--alpha", args.alpha]
    print(f"memwing {' '.join(sweep)}: 1 worker against {args.workers}, {args.repeats} interleaved repeats; "
          f"{len(os.sched_getaffinity(0))} usable CPUs, load average {loadavg()}")
    memwing(["run", args.case, "--mesh", args.mesh, "--alpha", args.alpha.split(":")[0], "--out",
             str(work / "warm")], env, work)                               # builds the FMUs: not timed
    times = {1: [], args.workers: []}
    last = {}
    for k in range(args.repeats):
        order = (1, args.workers) if k % 2 == 0 else (args.workers, 1)
        for n in order:
            out = work / f"sweep-w{n}-r{k}"
            usage = {}
            wall, _ = memwing([*sweep, "--workers", str(n), "--out", str(out)], env, work, usage=usage)
            times[n].append(wall)
            last[n] = out
            others = usage["machine_busy_cores"] - usage["cpu_s"] / wall
            print(f"  repeat {k + 1}: {n} worker{'s' if n > 1 else ' '} {wall:7.2f} s, its processes used "
                  f"{usage['cpu_s'] / wall:4.2f} cores, the rest of the machine {others:4.2f} "
                  f"(load average {loadavg()})", flush=True)
    serial, parallel = statistics.median(times[1]), statistics.median(times[args.workers])
    print(f"median: 1 worker {serial:.2f} s, {args.workers} workers {parallel:.2f} s, ratio {parallel / serial:.3f} "
          f"(goal <= 0.6); best: {min(times[1]):.2f} s, {min(times[args.workers]):.2f} s, "
          f"ratio {min(times[args.workers]) / min(times[1]):.3f}")
    # every row against a single `memwing run` of its point
    rows = list(csv.DictReader(open(last[args.workers] / "polar.csv")))
    worst = 0.0
    for row in rows:
        out = work / f"single-{row['alpha_deg']}"
        memwing(["run", args.case, "--mesh", args.mesh, "--alpha", row["alpha_deg"], "--out", str(out)], env, work)
        single = json.loads((out / "results.json").read_text())
        for key in KEYS:
            worst = max(worst, abs(float(row[key]) - single[key]))
            for n in last:                           # the serial sweep too
                other = next(r for r in csv.DictReader(open(last[n] / "polar.csv")) if r["alpha_deg"] == row["alpha_deg"])
                worst = max(worst, abs(float(other[key]) - single[key]))
    ok = worst <= 1e-10 and len(rows) > 0 and all(r["converged"] == "True" for r in rows)
    print(f"{len(rows)} rows against single `memwing run`s: largest difference of CL, CDi, CM_le {worst:.3g} "
          f"({'OK' if ok else 'FAILED'}, tolerance 1e-10)")
    check = subprocess.run([sys.executable, "-c", "import memwing, orchestrator; print(memwing.__file__, "
                            "orchestrator.__file__)"], env=env, cwd=work, capture_output=True, text=True).stdout.strip()
    print(f"files in {work}; sources from {check}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
