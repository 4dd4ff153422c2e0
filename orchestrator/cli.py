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
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from build_fmus import parse_mesh, parse_override
from memwing import cases, vortex_lattice

from . import acceleration, api, interrupt, report
from .sweep import usable_cpus
from .velocity_stepping import CouplingError

SQUARE_PI1 = (5.0, 10.0, 20.0, 40.0)
ELLIPTIC_ASPECT_RATIOS = (4.0, 6.0, 8.0)
K_SQUARE = {0.3: 0.287}  # shared reference, nu = 0.3
FIGURE_WORKERS = 2          # processes that draw a run's figures (report.figure_workers), at most the usable cores


class Progress:
    """One status line on stderr, redrawn after every exchange."""

    def __init__(self, label: str, V_final: float, stream=sys.stderr):
        self.label, self.V_final, self.stream = label, V_final, stream
        self.t0 = time.perf_counter()
        self.interactive = stream.isatty()
        self._last = 0.0

    def __call__(self, row):
        interrupt.check()
        now = time.perf_counter()
        final = row["phase"] == "implicit" and row["R_U"] < 1e-9
        if not self.interactive and now - self._last < 2.0 and not final and not row["event"]:
            return
        self._last = now
        if row["phase"] == "explicit":
            done = (row["V_inf"] / self.V_final) ** 2     # the load's fraction: the steps are equal in V^2
            bar = "#" * int(30 * done)
            where = f"explicit [{bar:<30}] step {row['step']}"
        else:
            where = f"implicit iteration {row['iteration']:>3}"
        cl = f" CL={row['CL']:.5f}" if "CL" in row else ""
        rollbacks = f" rollbacks={row['rollbacks']}" if row["rollbacks"] else ""
        mesh = f" {row['mesh']}" if row.get("mesh") else ""    # the lattice (a level of a mesh sequence)
        line = (f"{self.label}{mesh}: {where} V={row['V_inf']:.3g} m/s R_U={row['R_U']:.2e}{cl}{rollbacks} "
                f"({now - self.t0:.1f} s)")
        self.stream.write(("\r" + line + "\x1b[K") if self.interactive else line + "\n")
        self.stream.flush()

    def close(self):
        if self.interactive:
            self.stream.write("\n")


def parse_parameter(text: str) -> tuple[str, float]:
    """NAME=NUMBER of --aero-set."""
    name, sep, value = text.partition("=")
    try:
        if sep and name.strip():
            return name.strip(), float(value)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"an FMU parameter must look like NAME=NUMBER, got {text!r}")


def solver_options(args) -> dict:
    """The master's options given on the command line (None: the file's or the default);
    the deprecated --relaxation names the accelerator."""
    if getattr(args, "old_relaxation", None) is not None:
        print("memwing: --relaxation is deprecated; it names the accelerator, now --acceleration "
              "(--newton-relaxation is the factor on the Newton increments)", file=sys.stderr)
        args.acceleration = args.acceleration or args.old_relaxation
        args.old_relaxation = None
    return dict(n_steps=args.steps, tol=args.tol, interface_tol=args.interface_tol,
                max_iterations=args.max_iterations, acceleration=args.acceleration, omega=args.omega,
                structure_iterations=args.structure_iterations, newton_relaxation=args.newton_relaxation,
                tangent_reuse=args.tangent_reuse)


def case_overrides(args) -> dict:
    """Case-file keys set by options (--set last, so it wins)."""
    return {"flow.Pi1": args.Pi1, "flow.alpha_deg": args.alpha, "material.nu": args.nu,
            "material.Pi2": args.Pi2, "material.bending": args.bending or None,
            "planform.aspect_ratio": args.aspect_ratio, **dict(args.overrides)}


def coupled(case, options, args, label):
    """One run of ``case`` through the FMUs with a progress line: an api.Result."""
    progress = Progress(label, case.V_final)
    try:
        return api.run_case(case, options, args.aero, args.fmu_dir, progress, dict(args.aero_set))
    finally:
        progress.close()


def run_single(case, options, args, out: Path) -> dict:
    """One case (after the coarser lattices of --sequence): its result files and results.json."""
    if case.analysis == "rigid":
        result = api.run_case(case, options, args.aero, args.fmu_dir, None, dict(args.aero_set))
    else:
        progress = Progress(case.name, case.V_final)
        try:
            result = api.run_levels(args.case, case_overrides(args), case, options, args.sequence, args.aero,
                                    args.fmu_dir, progress, dict(args.aero_set))
        finally:
            progress.close()
    result.write_files(out)
    return result.summary()


def parse_sequence(text: str):
    """--sequence: auto, none (as they are: memwing.run takes them), or coarser meshes
    NCxNS,NCxNS,... (coarsest first)."""
    if text in ("auto", "none"):
        return text
    try:
        return [parse_mesh(m) for m in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"--sequence takes auto, none or meshes NCxNS,NCxNS,..., got {text!r}") from None


def run_square(case, options, args, out: Path) -> dict:
    """Fig. 4a through UniformPressure + MembraneStructure: centre deflection vs Pi1."""
    sweep, first = [], None
    for Pi1 in SQUARE_PI1:
        c = api.resolve_case("square", (case.mesh.nc, case.mesh.ns), {**case_overrides(args), "flow.Pi1": Pi1})[0]
        result = coupled(c, options, args, f"square Pi1={Pi1:g}")
        data = result.summary()
        data["k_reference"] = K_SQUARE.get(c.nu)
        sweep.append(data)
        first = first or result
    first.write_files(out)
    c = first.case
    report.write_csv(out / "deflection.csv", ["Pi1", "w_over_c", "k"],
                     [(d["Pi1"], d["w_centre_over_c"], d["k"]) for d in sweep])
    p = np.linspace(4, 42, 100)
    curves = [(p, K_SQUARE[c.nu] / p, "k-", f"w/c = {K_SQUARE[c.nu]} / Pi1 (reference)")] if c.nu in K_SQUARE else []
    report.draw(report.figure_sweep, out / "deflection.png", [d["Pi1"] for d in sweep],
                [d["w_centre_over_c"] for d in sweep], "memwing (FMUs)", curves, "Pi1", "w / c",
                f"Fig. 4a: clamped square, {c.mesh.nc}x{c.mesh.ns}, nu = {c.nu:g}")
    data = dict(sweep[0], sweep=sweep)
    report.write_json(out / "results.json", data)
    return data


def run_elliptic(case, options, args, out: Path) -> dict:
    """Fig. 4b: the VortexLattice FMU alone on rigid flat elliptic plates of aspect ratio 4, 6, 8."""
    sweep = []
    for A in ELLIPTIC_ASPECT_RATIOS:
        c = api.resolve_case("elliptic", (case.mesh.nc, case.mesh.ns),
                             {**case_overrides(args), "planform.aspect_ratio": A})[0]
        result = api.run_case(c, options, args.aero, args.fmu_dir, None, dict(args.aero_set))
        helmbold = float(vortex_lattice.helmbold_lift_slope(A))
        sweep.append({"aspect_ratio": A, "CL": result.CL, "CDi": result.CDi, "CM_le": result.CM_le,
                      "CL_alpha": result.CL / c.alpha, "CL_alpha_helmbold": helmbold,
                      "CL_alpha_lifting_line": float(vortex_lattice.lifting_line_lift_slope(A)),
                      "relative_to_helmbold": result.CL / c.alpha / helmbold - 1,
                      "wall_time_s": sum(result.time_split_s.values())})
    report.write_csv(out / "lift_slope.csv", list(sweep[0]), [list(d.values()) for d in sweep])
    A = np.linspace(3, 9, 100)
    curves = [(A, vortex_lattice.helmbold_lift_slope(A), "k-", "Helmbold"),
              (A, vortex_lattice.lifting_line_lift_slope(A), "k--", "lifting line")]
    report.draw(report.figure_sweep, out / "lift_slope.png", [d["aspect_ratio"] for d in sweep],
                [d["CL_alpha"] for d in sweep], "memwing (FMU)", curves, "aspect ratio A", "CL_alpha [1/rad]",
                f"Fig. 4b: flat elliptic plates, {case.mesh.nc}x{case.mesh.ns}")
    data = {"case": "elliptic", "analysis": "rigid", "mesh": f"{case.mesh.nc}x{case.mesh.ns}", "Pi1": None,
            "alpha_deg": case.alpha_deg, "nu": case.nu, "CL": sweep[0]["CL"], "CDi": sweep[0]["CDi"],
            "CM_le": sweep[0]["CM_le"], "converged": True, "n_explicit_steps": 0,
            "n_implicit_iterations": 0, "residual_history": [], "n_taut": None, "n_wrinkled": None,
            "n_slack": None, "wall_time_s": sum(d["wall_time_s"] for d in sweep), "sweep": sweep}
    report.write_json(out / "results.json", data)
    return data


def runner(args):
    """The paper's Fig. 4 sweeps for ``memwing run square`` / ``elliptic`` without the swept
    option; one case otherwise."""
    if args.case == "square" and args.Pi1 is None and "flow.Pi1" not in dict(args.overrides):
        return run_square
    if args.case == "elliptic" and args.aspect_ratio is None and "planform.aspect_ratio" not in dict(args.overrides):
        return run_elliptic
    return run_single


def print_summary(data, stream=sys.stdout):
    rows = data.get("sweep") or [data]
    keys = [k for k in ("aspect_ratio", "Pi1", "CL", "CDi", "CM_le", "CL_alpha", "relative_to_helmbold",
                        "k", "converged", "n_implicit_iterations", "n_taut", "n_wrinkled", "n_slack",
                        "wall_time_s") if k in rows[0] and rows[0][k] is not None]
    stream.write("  ".join(f"{k:>12}" for k in keys) + "\n")
    for r in rows:
        stream.write("  ".join(f"{r[k]:>12.6g}" if isinstance(r[k], float) else f"{str(r[k]):>12}"
                               for k in keys) + "\n")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Show a default only where there is one (the case's defaults are named in the text)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def add_model_options(p) -> None:
    """--aero, --aero-set, --fmu-dir: which FMUs a run couples and where they are built."""
    p.add_argument("--aero", type=Path, help="an aero FMU to couple instead of memwing's VortexLattice "
                   "(docs/aero_models.md); every report then comes from its outputs")
    p.add_argument("--aero-set", type=parse_parameter, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter of the aero FMU by name (a number), e.g. a model option "
                        "of its own; repeatable")
    p.add_argument("--fmu-dir", type=Path,
                   help="where the FMUs are built and reused from (default: $MEMWING_FMU_CACHE, else "
                        "~/.cache/memwing/fmus; safe to share between concurrent runs)")


def add_master_options(p) -> None:
    """The master's options (the [solver] table of a case file): --steps to --max-iterations."""
    p.add_argument("--steps", type=int, help="explicit velocity steps at the largest step size, equal in V^2 (the "
                   "load): the step halves after a failed step and grows back after good ones (default: 100)")
    p.add_argument("--acceleration", choices=sorted(acceleration.METHODS),
                   help="accelerator of the implicit phase on the exchanged pressures (default: iqn-ils)")
    p.add_argument("--relaxation", choices=sorted(acceleration.METHODS), dest="old_relaxation",
                   help="deprecated name of --acceleration")
    p.add_argument("--omega", type=float, help="constant relaxation factor, or the first Aitken / IQN-ILS factor "
                   "(defaults: 1 for constant, 0.5 otherwise)")
    p.add_argument("--newton-relaxation", type=float,
                   help="under-relaxation of every Newton increment of the structure (Eq. 2c), in (0, 1] "
                        "(default: 0.3 in the explicit phase, 1 in the implicit one)")
    p.add_argument("--tangent-reuse", type=float,
                   help="structure: solve with the last factorized tangent (modified Newton) while the "
                        "shape lies within this of its, as sum |u - u_f| / b (Eq. 8, dimensionless), and the "
                        "pressures within this relative; 0 = a new tangent every iteration "
                        "(default: 1e-5)")
    p.add_argument("--structure-iterations", type=int,
                   help="implicit phase: structure Newton iterations per lattice solve, stopping once its "
                        "estimated error < tol/10 (default: 50)")
    p.add_argument("--tol", type=float, help="tolerance on R_U (Eq. 8), dimensionless (default: 1e-10)")
    p.add_argument("--interface-tol", type=float,
                   help="tolerance on |dp_aero - dp_sent| / |dp_aero|, dimensionless (default: 1e-8)")
    p.add_argument("--max-iterations", type=int, help="implicit iterations at the final speed (default: 300)")


def add_case_options(p, square_note: bool = True) -> None:
    """--set KEY=VALUE and the one-value shortcuts --Pi1, --Pi2, --alpha, --nu, --aspect-ratio."""
    p.add_argument("--set", dest="overrides", type=parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="set a case-file key, e.g. flow.alpha_deg=10, "
                   "material.E=2e9, or a short name (alpha_deg=10); repeatable")
    p.add_argument("--Pi1", type=float, help="aeroelastic parameter (E d / (q b))^(1/3), dimensionless"
                   + (" (square: one value instead of the sweep 5, 10, 20, 40)" if square_note else ""))
    p.add_argument("--Pi2", type=float, help="pretension parameter eps0 E d / (q b) (Eq. 11), dimensionless")
    p.add_argument("--bending", action="store_true", help="give the membrane its film's bending stiffness "
                   "E d^3 / (12 (1 - nu^2)) (not in the paper; see docs/usage.md)")
    p.add_argument("--alpha", type=float, help="angle of attack, degrees")
    p.add_argument("--nu", type=float, help="Poisson's ratio, dimensionless")
    p.add_argument("--aspect-ratio", type=float, help="a rectangle's or an ellipse's aspect ratio"
                   + (" (elliptic: one value instead of 4, 6, 8)" if square_note else ""))


def add_cluster_options(p) -> None:
    """--workers, --scheduler: where the points of a study run (orchestrator/sweep.py)."""
    p.add_argument("--workers", type=int, help="worker processes of the local Dask cluster, one thread and "
                   "one BLAS thread each (default: the usable CPUs, here %d)" % len(os.sched_getaffinity(0)))
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the points on an existing Dask cluster, "
                   "e.g. tcp://head:8786, instead of a local one (docs/studies.md)")


def case_argument(p) -> None:
    p.add_argument("case", help="a case file FILE.toml (docs/case_files.md), or one of the paper's cases: "
                   + ", ".join(cases.PAPER_CASES_NAMES) + " (examples/cases/NAME.toml)")


def build_parser() -> argparse.ArgumentParser:
    from . import sweep

    parser = argparse.ArgumentParser(prog="memwing", description=__doc__, epilog=EXIT_CODES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a case (a case file or one of the paper's) through the FMUs",
                       formatter_class=_Help, epilog=EXIT_CODES)
    case_argument(r)
    r.add_argument("--mesh", type=parse_mesh, help="panels NCxNS, chordwise x spanwise (default: the case's)")
    r.add_argument("--sequence", type=parse_sequence, default="auto", metavar="auto|none|MESHES",
                   help="mesh sequencing: solve these coarser lattices first (NCxNS,NCxNS,..., coarsest "
                        "first), each from the one before, and start this one from the last with the implicit "
                        f"phase only; auto: above {api.SEQUENCE_ABOVE} panels, halvings down to at most "
                        f"{api.SEQUENCE_COARSEST} (48x48: 12x12,24x24; a failed level: from rest), none "
                        "with --aero")
    add_model_options(r)
    add_master_options(r)
    add_case_options(r)
    r.add_argument("--out", type=Path, help="output folder (default results/NAME-NCxNS)")
    r.add_argument("--blas-threads", type=int, default=1,
                   help="BLAS threads for the lattice's LU; one is fastest for the paper's lattice "
                        "sizes, and a second thread on a busy 2-core machine slowed a 576-panel LU 20-fold")
    c = sub.add_parser("check-aero", help="check that an aero FMU honours memwing's contract")
    c.add_argument("fmu", help="the FMU file")

    s = sub.add_parser("sweep", help="a parameter sweep (polar) on Dask: the Cartesian product of the "
                       "values given, resumable (docs/studies.md)", formatter_class=_Help,
                       epilog=sweep.SWEEP_EPILOG, description=sweep.SWEEP_DESCRIPTION)
    case_argument(s)
    s.add_argument("--alpha", type=sweep.numbers("--alpha"), metavar="VALUES",
                   help="angles of attack, degrees: A0:A1:DA (A1 included when it lies on the grid), "
                        "a comma list, or both (0:10:2,15); --alpha=-4:4:2 for a negative start")
    s.add_argument("--Pi1", type=sweep.numbers("--Pi1"), metavar="VALUES", help="values of Pi1, as --alpha")
    s.add_argument("--nu", type=sweep.numbers("--nu"), metavar="VALUES", help="values of nu, as --alpha")
    s.add_argument("--set", dest="sweep_sets", type=sweep.parse_set, action="append", default=[],
                   metavar="KEY=V1,V2", help="a case-file key (flow.V_inf) or short name (E, Pi2, ...) "
                   "with its values (a list, a range A0:A1:DA; each value read as JSON, else text); "
                   "one value sets the key for every point; repeatable")
    s.add_argument("--mesh", type=parse_mesh, help="panels NCxNS of every point (default: the case's)")
    s.add_argument("--out", type=Path, required=True,
                   help="the sweep's folder: polar.csv, polar.json, figures, points/; give the same "
                        "folder again to compute only what is missing or failed")
    add_cluster_options(s)
    add_model_options(s)
    add_master_options(s)

    st = sub.add_parser("study", help="studies: mesh convergence (memwing study mesh)")
    studies = st.add_subparsers(dest="study", required=True)
    m = studies.add_parser("mesh", help="CL, CDi, CM_le on a sequence of meshes, the observed order, "
                           "Richardson extrapolation and the GCI (docs/studies.md)", formatter_class=_Help,
                           epilog=sweep.STUDY_EPILOG)
    case_argument(m)
    m.add_argument("--meshes", type=sweep.meshes, required=True, metavar="NCxNS,...",
                   help="three or more meshes, e.g. 12x12,24x24,48x48 (similar refinements: the same "
                        "NS/NC)")
    m.add_argument("--out", type=Path, help="the study's folder (default results/NAME-mesh-study); "
                   "resumable as a sweep's")
    add_cluster_options(m)
    add_case_options(m, square_note=False)
    add_model_options(m)
    add_master_options(m)
    return parser


EXIT_CODES = """exit status: 0 converged; 1 the run failed (no equilibrium found, an FMU
failed, an FMU could not be built or loaded); 2 bad options or input, an output folder that
cannot be written, a lattice too large for this machine; 3 not converged in
--max-iterations (the results say so); 130 interrupted (Ctrl-C; 143 for SIGTERM)"""


def memory_estimate(nc: int, ns: int) -> float:
    """Bytes a run on an nc x ns lattice needs at its peak, roughly: the dense influence
    matrix, its LU and a temporary (3 Np^2 doubles), the force-velocity matrix of the reuse
    solves (3 Np^2, stored up to 1 GiB) and 200 MB for the interpreter, libraries and the
    structure."""
    n = nc * ns
    return 8.0 * 3 * n * n + min(24.0 * n * n, 2.0**30) + 2e8


def available_memory() -> float:
    """Bytes of memory available now (MemAvailable), or the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def main(argv=None) -> int:
    """The memwing command; returns its exit status (EXIT_CODES)."""
    args = build_parser().parse_args(argv)
    if args.command == "check-aero":
        from . import check_aero

        return check_aero.main([args.fmu])
    if args.command in ("sweep", "study"):
        from . import sweep

        return sweep.main(args)
    options_given = solver_options(args)
    try:
        if args.blas_threads < 1:
            raise ValueError(f"--blas-threads must be a positive integer, got {args.blas_threads!r}")
        if args.mesh:                   # before the lattice itself is made
            need, have = memory_estimate(*args.mesh), available_memory()
            if need > 0.8 * have:
                raise ValueError(f"a {args.mesh[0]}x{args.mesh[1]} lattice needs about {need / 2**30:.3g} GiB "
                                 f"of memory; {have / 2**30:.3g} GiB are available")
        case, solver = api.resolve_case(args.case, args.mesh, case_overrides(args))
        options = api.resolve_options(solver, **options_given)
        case.check_structure()          # before any build
        api.check_sequence(args.sequence, args.aero)
        if args.aero is not None and not args.aero.is_file():
            raise ValueError(f"--aero {args.aero}: no such FMU file")
        out = args.out or Path("results") / f"{case.name}-{case.mesh.nc}x{case.mesh.ns}"
        results = report.ResultSet(out)
    except (ValueError, TypeError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    try:
        with threadpool_limits(limits=args.blas_threads, user_api="blas"), report.figure_workers(min(FIGURE_WORKERS, usable_cpus())):
            data = runner(args)(case, options, args, results.path)
        interrupt.check()
        results.publish()
    except CouplingError as exc:
        results.discard()
        if exc.history:        # keep the path that failed, for a look at what happened
            failed = out.parent / f"{out.name}.failed-history.csv"
            report.write_history(failed, exc.history)
            exc = f"{exc} (its path: {failed})"
        print(f"memwing: {exc}", file=sys.stderr)
        return 1
    except (ValueError, OSError, RuntimeError) as exc:   # FMUStepError, FMULoadError, a build that failed
        results.discard()
        print(f"memwing: {exc}", file=sys.stderr)
        return 1
    except BaseException:
        results.discard()
        raise
    print_summary(data)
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
    print(f"results in {out}/")
    if not data["converged"]:
        s = options.settings
        print(f"memwing: not converged to R_U < {s.tol:g} in {s.max_iterations} implicit "
              "iterations (results.json says converged: false); try more --max-iterations",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
