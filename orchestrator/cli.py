"""The ``memwing`` command: run a case through the FMUs and write the results.

    memwing run sail --mesh 24x24 --out results/sail
    memwing run my_wing.toml --alpha 8
    memwing run rectangular --aero strip_theory/StripTheory.fmu
    memwing run square            # Pi1 sweep 5, 10, 20, 40 (Fig. 4a)
    memwing run elliptic          # aspect ratios 4, 6, 8 (Fig. 4b)
    memwing check-aero my_aero.fmu
    memwing sweep rectangular --alpha 0:20:2 --Pi1 8,17 --out results/polar   # on Dask
    memwing study mesh sail --meshes 12x12,24x24,48x48
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from memwing import options
from memwing.exchange import CouplingError

from . import api, interrupt, report
from .arguments import (MESH, Help, add_case_options, add_cluster_options, add_model_options, add_solver_options,
                        case_argument, case_overrides)
from .memory import check_memory
from .paper_cases import figure_run
from .fmu import read_interface
from .progress import Progress
from .result_set import ResultSet

FIGURE_WORKERS = 2          # processes that draw a run's figures (report.figure_workers), at most the usable cores

EXIT_CODES = """exit status: 0 converged; 1 the run failed (no equilibrium found, an FMU
failed, an FMU could not be built or loaded); 2 bad options or input, an output folder that
cannot be written, a lattice too large for this machine; 3 not converged in
--max-iterations (the results say so); 130 interrupted (Ctrl-C; 143 for SIGTERM)"""


def build_parser() -> argparse.ArgumentParser:
    from . import study, sweep

    parser = argparse.ArgumentParser(prog="memwing", description=__doc__, epilog=EXIT_CODES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=Version, help="print memwing's version (and git revision) and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a case (a case file or one of the paper's) through the FMUs",
                       formatter_class=Help, epilog=EXIT_CODES)
    case_argument(r)
    r.add_argument("--mesh", type=MESH, help="panels NCxNS, chordwise x spanwise (default: the case's)")
    add_model_options(r)
    add_case_options(r)
    r.add_argument("--out", type=Path, help="output folder (default results/NAME-NCxNS): new, empty, or "
                   "one of memwing's result sets, which it replaces whole")
    r.add_argument("--force", action="store_true", help="let --out replace a folder that holds other files")
    r.add_argument("--blas-threads", type=int, default=1,
                   help="BLAS threads for the lattice's LU; one is fastest for the paper's lattice "
                        "sizes, and a second thread on a busy 2-core machine slowed a 576-panel LU 20-fold")
    add_solver_options(r)
    c = sub.add_parser("check-aero", help="check that an aero FMU honours memwing's contract")
    c.add_argument("fmu", help="the FMU file")
    sweep.add_parser(sub)
    study.add_parser(sub)
    return parser


class Version(argparse.Action):
    """``--version``: the version and git revision, looked up only when asked for."""

    def __init__(self, option_strings, dest, help=None):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from .version import describe

        print(describe())
        parser.exit()


def run_single(case, settings, args, out: Path) -> dict:
    """One case (after the coarser lattices of mesh sequencing): its result files and results.json."""
    progress = None if case.analysis == "rigid" else Progress(case.name, case.V_final)
    try:
        result = api.run_levels(args.case, case_overrides(args), case, settings, args.aero, args.fmu_dir,
                                progress, dict(args.aero_set))
    finally:
        if progress is not None:
            progress.close()
    result.write_files(out)
    return result.summary()


def fail(exc, status: int) -> int:
    """Say what went wrong in one line, ``memwing: ...``, and return the exit status."""
    print("memwing: " + " ".join(str(exc).split()), file=sys.stderr)
    return status


def print_summary(data, stream=sys.stdout):
    rows = data.get("sweep") or [data]
    swept = ("aspect_ratio",) if "sweep" in data else ()     # (every run's results.json has it)
    keys = [k for k in (*swept, "Pi1", "CL", "CDi", "CM_le", "CL_alpha", "relative_to_helmbold",
                        "k", "converged", "n_implicit_iterations", "n_taut", "n_wrinkled", "n_slack",
                        "wall_time_s") if k in rows[0] and rows[0][k] is not None]
    stream.write("  ".join(f"{k:>12}" for k in keys) + "\n")
    for r in rows:
        stream.write("  ".join(f"{r[k]:>12.6g}" if isinstance(r[k], float) else f"{str(r[k]):>12}"
                               for k in keys) + "\n")


def print_times(data) -> None:
    """The time split, the lattice's GMRES iterations and the notes of a run."""
    t, solve = data.get("time_split_s") or {}, data.get("solve_split_s") or {}
    if t:
        print("time: " + ", ".join(f"{k.replace('_', ' ')} {v:.2f} s" for k, v in t.items())
              + (" (solve: " + ", ".join(f"{k} {v:.2f} s" for k, v in solve.items()) + ")" if solve else ""))
    krylov = data.get("krylov_iterations")
    if krylov:
        levels = " (every level of the sequence)" if data.get("levels") else ""
        print(f"lattice: {len(krylov)} solves took GMRES iterations on an earlier LU or their own{levels}, "
              f"{sum(krylov)} iterations ({min(krylov)}-{max(krylov)} each)")
    for note in data.get("notes") or ():
        print(f"note: {note}")


def prepare(args):
    """The case, the settings and the result set of ``memwing run``, checked before anything
    is computed; ValueError, TypeError or OSError for bad input."""
    if args.blas_threads < 1:
        raise ValueError(f"--blas-threads must be a positive integer, got {args.blas_threads!r}")
    if args.mesh:                   # before the lattice itself is made
        check_memory(*args.mesh)
    case, solver = api.resolve_case(args.case, args.mesh, case_overrides(args))
    settings = options.resolve(solver, options.from_arguments(args))
    case.check_structure()          # before any build
    from .sequencing import check_sequence

    check_sequence(settings.sequence, args.aero)
    if args.aero is not None and not args.aero.is_file():
        raise ValueError(f"--aero {args.aero}: no such FMU file")
    out = args.out if args.out is not None else default_out(case, args.aero)
    return case, settings, out, ResultSet(out, args.force)


def default_out(case, aero=None) -> Path:
    """results/NAME-NCxNS (with the aero model's name after it for an aero FMU of one's own),
    the case's name reduced to letters, digits and ._+- so that it stays under results/."""
    name = re.sub(r"[^A-Za-z0-9_.+-]+", "_", case.name).strip("._") or "case"
    model = f"-{re.sub(r'[^A-Za-z0-9_.+-]+', '_', read_interface(aero).model_name)}" if aero is not None else ""
    return Path("results") / f"{name}-{case.mesh.nc}x{case.mesh.ns}{model}"


def run_command(args) -> int:
    """``memwing run``: exit status as EXIT_CODES says."""
    from threadpoolctl import threadpool_limits

    from .cluster import usable_cpus

    try:
        case, settings, out, results = prepare(args)
    except (ValueError, TypeError, OSError) as exc:
        return fail(exc, 2)
    run = figure_run(args) or run_single
    try:
        with threadpool_limits(limits=args.blas_threads, user_api="blas"), \
                report.figure_workers(min(FIGURE_WORKERS, usable_cpus())):
            data = run(case, settings, args, results.path)
        interrupt.check()
        results.publish()
    except CouplingError as exc:
        results.discard()
        return fail(report.failed_history(out, exc), 1)
    except (ValueError, OSError, RuntimeError) as exc:   # FMUStepError, FMULoadError, a build that failed
        results.discard()
        return fail(exc, 1)
    except BaseException:
        results.discard()
        raise
    print_summary(data)
    print_times(data)
    print(f"results in {out}/")
    if not data["converged"]:
        print(f"memwing: not converged to R_U < {settings.tol:g} in {settings.max_iterations} implicit "
              "iterations (results.json says converged: false); try more --max-iterations",
              file=sys.stderr)
        return 3
    return 0


def main(argv=None) -> int:
    """The memwing command; returns its exit status (EXIT_CODES)."""
    args = build_parser().parse_args(argv)
    if args.command == "check-aero":
        from . import check_aero

        return check_aero.main([args.fmu])
    if args.command == "sweep":
        from . import sweep

        return sweep.command(args)
    if args.command == "study":
        from . import study

        return study.command(args)
    return run_command(args)


def entry() -> int:
    """The ``memwing`` command under memwing's signal handlers (orchestrator.interrupt)."""
    return interrupt.main(main)


if __name__ == "__main__":
    sys.exit(entry())
