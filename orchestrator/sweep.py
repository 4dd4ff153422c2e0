"""``memwing sweep``: the Cartesian product of the values given, each point a whole
``memwing run`` in a Dask worker process, resumable (docs/studies.md is the manual)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from memwing import options

from . import report
from .arguments import (MESH, Help, add_cluster_options, add_model_options, add_solver_options, case_argument)
from .cluster import usable_cpus, wait_closed
from .memory import available_memory, memory_estimate
from .polar import figure_polars, write_polar
from .study_points import Axis
from .study_store import Study
from .values import numbers, parse_set

AXIS_FLAGS = {"alpha": "flow.alpha_deg", "Pi1": "flow.Pi1", "nu": "material.nu"}
SWEEP_DESCRIPTION = """Run the Cartesian product of the values given (--alpha, --Pi1, --nu, --set KEY=V1,V2),
each point a whole `memwing run` in a Dask worker process, and write DIR/polar.csv,
DIR/polar.json, the figures CL_alpha.png, drag_polar.png, CM_le_alpha.png and every point's
result folder DIR/points/NAME. Over alpha the polar has the lift and moment slopes and the
neutral point; --rigid compares every point with the rigid flat plate. The same command again computes only the points that are
missing or failed. docs/studies.md is the manual."""
SWEEP_EPILOG = """exit status: 0 every point converged; 2 bad options or input (a bad range, an unknown
key, DIR holding a sweep of another case or other options); 3 some points did not converge or
failed (polar.csv names them and their errors); 130 interrupted (Ctrl-C: the finished points
and polar.csv stay; run the same command again to compute the rest)"""


def add_parser(sub) -> None:
    s = sub.add_parser("sweep", help="a parameter sweep (polar) on Dask: the Cartesian product of the "
                       "values given, resumable (docs/studies.md)", formatter_class=Help,
                       epilog=SWEEP_EPILOG, description=SWEEP_DESCRIPTION)
    case_argument(s)
    s.add_argument("--alpha", type=numbers("--alpha"), metavar="VALUES",
                   help="angles of attack, degrees: A0:A1:DA (A1 included when it lies on the grid), "
                        "a comma list, or both (0:10:2,15); --alpha=-4:4:2 for a negative start")
    s.add_argument("--Pi1", type=numbers("--Pi1"), metavar="VALUES", help="values of Pi1, as --alpha")
    s.add_argument("--nu", type=numbers("--nu"), metavar="VALUES", help="values of nu, as --alpha")
    s.add_argument("--set", dest="sweep_sets", type=parse_set, action="append", default=[],
                   metavar="KEY=V1,V2", help="a case-file key (flow.V_inf) or short name (E, Pi2, ...) "
                   "with its values (a list, a range A0:A1:DA; each value read as JSON, else text); "
                   "one value sets the key for every point; repeatable")
    s.add_argument("--rigid", action="store_true",
                   help="also run every point as a rigid flat plate (analysis rigid: one lattice solve): "
                        "polar.csv gets CL_rigid, CM_le_rigid, CL_alpha_rigid and the membrane's gain "
                        "CL_alpha / CL_alpha_rigid, the figures the rigid curves")
    s.add_argument("--mesh", type=MESH, help="panels NCxNS of every point (default: the case's)")
    s.add_argument("--out", type=Path, required=True,
                   help="the sweep's folder: polar.csv, polar.json, figures, points/; give the same "
                        "folder again to compute only what is missing or failed")
    add_cluster_options(s)
    add_model_options(s)
    add_solver_options(s)


def command(args) -> int:
    """``memwing sweep``: exit status as SWEEP_EPILOG says."""
    return run_study(args, sweep_study, run_sweep)


def run_study(args, make, run) -> int:
    """A study of the command line: ``make(args, given)`` the Study, open its folder, ``run``
    it; exit status 2 for bad input, else ``run``'s."""
    given = options.from_arguments(args)
    try:
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        study = make(args, given)
        workers = args.workers or usable_cpus()
        if args.scheduler and args.workers:
            print(f"memwing: --workers {args.workers} is ignored with --scheduler: the cluster's workers "
                  "run the points", file=sys.stderr)
        if not args.scheduler:
            workers = fit_workers(study, workers)
        try:
            study.open()
        except BaseException:
            study.close()
            raise
    except (ValueError, TypeError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    try:
        return run(study, workers, args.scheduler)
    except (ValueError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    finally:
        study.close()


def fit_workers(study: Study, workers: int) -> int:
    """As many workers as the memory holds (each may run the largest lattice of the study)."""
    sizes = [(p.case.mesh.nc, p.case.mesh.ns) for p in study.points if p.case is not None]
    need, have = max(memory_estimate(*s) for s in sizes), available_memory()
    if need > 0.8 * have:
        nc, ns = max(sizes, key=lambda s: s[0] * s[1])
        raise ValueError(f"a {nc}x{ns} lattice needs about {need / 2**30:.3g} GiB of memory; "
                         f"{have / 2**30:.3g} GiB are available")
    fit = max(1, int(0.8 * have // need))
    if fit < workers:
        print(f"memwing: {workers} workers would need about {workers * need / 2**30:.3g} GiB; "
              f"running {fit}", file=sys.stderr)
    return min(workers, fit)


def sweep_study(args, given) -> Study:
    axes, fixed = [], {}
    for flag, key in AXIS_FLAGS.items():
        values = getattr(args, flag)
        if values is not None:
            axes.append(Axis(key, tuple(values)))
    for key, values in args.sweep_sets:
        if key in fixed or any(a.key == key for a in axes):
            raise ValueError(f"{key} is given twice")
        if key in ("mesh.nc", "mesh.ns") and args.mesh:
            raise ValueError(f"{key} is swept and --mesh gives it too")
        if len(values) == 1:
            fixed[key] = values[0]
        else:
            axes.append(Axis(key, tuple(values)))
    if not axes:
        raise ValueError("nothing to sweep: give --alpha, --Pi1, --nu or --set KEY=V1,V2")
    return Study(args.out, args.case, axes, fixed, args.mesh, given, args.aero, dict(args.aero_set),
                 args.fmu_dir, kind="sweep", rigid=args.rigid)


def import_pyplot_meanwhile() -> None:
    """Import matplotlib in the background while the points run: the figures come last."""
    import threading

    threading.Thread(target=report.pyplot, name="memwing-import-pyplot", daemon=True).start()


def run_sweep(study: Study, workers: int, scheduler: str | None) -> int:
    t0 = time.perf_counter()
    import_pyplot_meanwhile()
    counts = study.run(workers, scheduler, refresh=write_polar)
    figures = figure_polars(study)
    wait_closed(study.closing)
    rows = study.table()
    print(f"{len(rows)} points in {study.out}/: polar.csv, polar.json"
          + (", " + ", ".join(f.name for f in figures) if figures else "") + ", points/ "
          f"({counts['reused']} reused, {counts['computed']} computed, {time.perf_counter() - t0:.1f} s)")
    if counts["failed"]:
        bad = [r for r in rows if not r["converged"]]
        print(f"memwing: {len(bad)} of {len(rows)} points did not converge or failed (polar.csv, column "
              f"error), e.g. {next(p.name for p in study.points if not study.rows[p.name]['converged'])}: "
              f"{bad[0]['error']}", file=sys.stderr)
        return 3
    return 0
