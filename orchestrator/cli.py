"""The ``memwing`` command: run the paper's cases through the FMUs and write the results.

    memwing run sail --mesh 24x24 --out results/sail
    memwing run rectangular
    memwing run square            # Pi1 sweep 5, 10, 20, 40 (Fig. 4a)
    memwing run elliptic          # aspect ratios 4, 6, 8 (Fig. 4b)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from build_fmus import parse_mesh
from memwing import cases, vortex_lattice
from memwing.membrane import check_tangent_reuse

from . import acceleration, interrupt, report
from .fmu import build_or_reuse, load
from .velocity_stepping import CouplingError, Settings, run

SQUARE_PI1 = (5.0, 10.0, 20.0, 40.0)
ELLIPTIC_ASPECT_RATIOS = (4.0, 6.0, 8.0)
K_SQUARE = {0.3: 0.287}  # shared reference, nu = 0.3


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
            done = row["V_inf"] / self.V_final
            bar = "#" * int(30 * done)
            where = f"explicit [{bar:<30}] step {row['step']}"
        else:
            where = f"implicit iteration {row['iteration']:>3}"
        cl = f" CL={row['CL']:.5f}" if "CL" in row else ""
        rollbacks = f" rollbacks={row['rollbacks']}" if row["rollbacks"] else ""
        line = (f"{self.label}: {where} V={row['V_inf']:.3g} m/s R_U={row['R_U']:.2e}{cl}{rollbacks} "
                f"({now - self.t0:.1f} s)")
        self.stream.write(("\r" + line + "\x1b[K") if self.interactive else line + "\n")
        self.stream.flush()

    def close(self):
        if self.interactive:
            self.stream.write("\n")


def settings_from(args) -> Settings:
    """The master's settings: the defaults, changed by the options given."""
    given = dict(n_steps=args.steps, tol=args.tol, interface_tol=args.interface_tol,
                 max_iterations=args.max_iterations, acceleration=args.acceleration, omega=args.omega,
                 structure_iterations=args.structure_iterations,
                 explicit_newton_relaxation=args.newton_relaxation)
    return Settings(**{k: v for k, v in given.items() if v is not None})


def structure_options(args) -> dict:
    """MembraneStructure parameters set by options (the FMU's start values otherwise)."""
    options = {"relaxation": args.newton_relaxation, "tangent_reuse": args.tangent_reuse}
    return {k: v for k, v in options.items() if v is not None}


def check_options(args) -> None:
    """Every option checked before anything is built or run (ValueError naming it)."""
    settings_from(args).check()
    w = args.newton_relaxation
    if w is not None and not (math.isfinite(w) and 0.0 < w <= 1.0):
        raise ValueError(f"--newton-relaxation must lie in (0, 1], got {w!r}")
    if args.tangent_reuse is not None:
        check_tangent_reuse(args.tangent_reuse)
    if args.blas_threads < 1:
        raise ValueError(f"--blas-threads must be a positive integer, got {args.blas_threads!r}")


def coupled(case, args, label, aero_parameters=None):
    """Build (or reuse) the case's FMUs and run velocity stepping: the CouplingResult."""
    paths = build_or_reuse(case.name, case.mesh.nc, case.mesh.ns, args.fmu_dir, extra=case.extra)
    structure = load(paths["MembraneStructure"], {
        "E": case.E, "nu": case.nu, "thickness": case.thickness, "prestrain": case.prestrain,
        **structure_options(args)})
    aero = load(paths[case.aero], aero_parameters or {})
    settings = settings_from(args)
    progress = Progress(label, case.V_final)
    try:
        return run(structure, aero, case.V_final, settings, progress)
    finally:
        progress.close()
        structure.close()
        aero.close()


def gauss_state(case, positions):
    """Stresses and wrinkle states of the case's membrane at the structure FMU's positions."""
    membrane = case.membrane()
    membrane.u = positions - case.mesh.nodes
    return membrane.gauss_state()


def lattice_result(case, positions):
    """The library's lattice solve at the final shape, for the loading profiles."""
    return vortex_lattice.VortexLattice(case.mesh.nc, case.mesh.ns).solve(
        positions, case.V_final, alpha=case.alpha, rho=case.rho, S_ref=case.S_ref, c_ref=case.c_ref)


def summary(case, result, wall):
    last = result.history[-1]
    return {
        "case": case.name, "mesh": f"{case.mesh.nc}x{case.mesh.ns}", "Pi1": case.Pi1,
        "alpha_deg": case.alpha_deg, "nu": case.nu,
        "CL": result.coefficients.get("CL"), "CDi": result.coefficients.get("CDi"),
        "CM_le": result.coefficients.get("CM_le"),
        "converged": result.converged, "n_explicit_steps": result.n_explicit_steps,
        "n_implicit_iterations": result.n_implicit_iterations,
        "residual_history": [row["R_U"] for row in result.history if not row["event"]],
        "n_taut": last["n_taut"], "n_wrinkled": last["n_wrinkled"], "n_slack": last["n_slack"],
        "wall_time_s": wall,
        "time_split_s": {"aerodynamics": result.timings.aerodynamics,
                         "structure": result.timings.structure, "exchange": result.timings.exchange},
        "V_final": case.V_final, "q": case.q, "S_ref": case.S_ref, "c_ref": case.c_ref,
        "span": case.span, "boundary_conditions": case.notes, "rollbacks": result.rollbacks,
        "notes": result.notes,
    }


def run_wing(case, args, out: Path) -> dict:
    """sail / rectangular: the coupled run with every file and figure."""
    t0 = time.perf_counter()
    result = coupled(case, args, case.name, aero_parameters={
        "alpha": case.alpha, "rho": case.rho, "S_ref": case.S_ref, "c_ref": case.c_ref})
    wall = time.perf_counter() - t0
    data = summary(case, result, wall)
    data["acceleration"] = {"method": settings_from(args).acceleration, "omega": args.omega}
    data["structure_options"] = structure_options(args)
    gauss = gauss_state(case, result.positions)
    z = result.positions[:, 2] / case.c_ref
    data["max_camber_z_over_c"] = float(np.abs(z).max())
    aero = lattice_result(case, result.positions)
    title = f"{case.name}, {case.mesh.nc}x{case.mesh.ns}, Pi1 = {case.Pi1:g}, alpha = {case.alpha_deg:g} deg, nu = {case.nu:g}"
    stations = (0.1, 0.3, 0.5, 0.7, 0.9) if case.name == "sail" else (0.5, 0.7, 0.9)
    report.write_loads(out / "loads.csv", case, aero)
    span_load = vortex_lattice.spanwise_loading(aero)
    keys = list(span_load)
    report.write_csv(out / "spanwise.csv", keys, np.column_stack([span_load[k] for k in keys]).tolist())
    report.write_history(out / "history.csv", result.history)
    report.write_vtu(out / "shape.vtu", case, result.positions, gauss, aero.dp)
    report.figure_stresses(out / "stresses.png", case, gauss, "principal stresses: " + title)
    report.figure_shape(out / "shape.png", case, result.positions, "equilibrium shape: " + title)
    report.figure_chordwise(out / "chordwise_loading.png", aero, stations, "chordwise loading: " + title)
    report.figure_convergence(out / "convergence.png", result.history, "convergence path: " + title)
    report.figure_sections(out / "sections.png", case, result.positions, stations, "cross sections: " + title)
    report.write_json(out / "results.json", data)
    return data


def run_square(case, args, out: Path) -> dict:
    """Fig. 4a through UniformPressure + MembraneStructure: centre deflection vs Pi1."""
    sweep, first = [], None
    centre = case.mesh.node(case.mesh.nc // 2, case.mesh.ns // 2)
    for Pi1 in ([case.Pi1] if args.Pi1 else SQUARE_PI1):
        c = cases.replace(case, Pi1=Pi1)
        t0 = time.perf_counter()
        result = coupled(c, args, f"square Pi1={Pi1:g}", aero_parameters={"p": c.q, "V_ref": c.V_final})
        data = summary(c, result, time.perf_counter() - t0)
        w = float(result.positions[centre, 2] - c.mesh.nodes[centre, 2])
        data.update(w_centre_over_c=w / c.c_ref, k=w / c.c_ref * Pi1, k_reference=K_SQUARE.get(c.nu))
        sweep.append(data)
        if first is None:
            first = (c, result)
    c, result = first
    report.write_vtu(out / "shape.vtu", c, result.positions, gauss_state(c, result.positions),
                     np.full(c.mesh.n_panels, c.q))
    report.write_history(out / "history.csv", result.history)
    report.figure_shape(out / "shape.png", c, result.positions, f"clamped square, Pi1 = {c.Pi1:g}")
    report.figure_convergence(out / "convergence.png", result.history, f"clamped square, Pi1 = {c.Pi1:g}")
    report.write_csv(out / "deflection.csv", ["Pi1", "w_over_c", "k"],
                     [(d["Pi1"], d["w_centre_over_c"], d["k"]) for d in sweep])
    p = np.linspace(4, 42, 100)
    curves = [(p, K_SQUARE[c.nu] / p, "k-", f"w/c = {K_SQUARE[c.nu]} / Pi1 (reference)")] if c.nu in K_SQUARE else []
    report.figure_sweep(out / "deflection.png", [d["Pi1"] for d in sweep], [d["w_centre_over_c"] for d in sweep],
                        "memwing (FMUs)", curves, "Pi1", "w / c",
                        f"Fig. 4a: clamped square, {c.mesh.nc}x{c.mesh.ns}, nu = {c.nu:g}")
    data = dict(sweep[0], sweep=sweep)
    report.write_json(out / "results.json", data)
    return data


def run_elliptic(case, args, out: Path) -> dict:
    """Fig. 4b: the VortexLattice FMU alone on rigid flat elliptic plates."""
    ratios = [case.extra["aspect_ratio"]] if args.aspect_ratio else ELLIPTIC_ASPECT_RATIOS
    sweep = []
    for A in ratios:
        c = cases.get("elliptic", nc=case.mesh.nc, ns=case.mesh.ns, aspect_ratio=A, alpha_deg=case.alpha_deg)
        t0 = time.perf_counter()
        paths = build_or_reuse("elliptic", c.mesh.nc, c.mesh.ns, args.fmu_dir, extra=c.extra)
        aero = load(paths["VortexLattice"], {"alpha": c.alpha, "rho": c.rho, "S_ref": c.S_ref, "c_ref": c.c_ref})
        try:
            for axis, values in zip("xyz", c.mesh.nodes.T):
                aero.set(axis, values)
            aero.set("V_inf", c.V_final)
            aero.step(0.0, 1.0)
            CL, CDi, CM = aero.get("CL"), aero.get("CDi"), aero.get("CM_le")
        finally:
            aero.close()
        helmbold = float(vortex_lattice.helmbold_lift_slope(A))
        sweep.append({"aspect_ratio": A, "CL": CL, "CDi": CDi, "CM_le": CM, "CL_alpha": CL / c.alpha,
                      "CL_alpha_helmbold": helmbold,
                      "CL_alpha_lifting_line": float(vortex_lattice.lifting_line_lift_slope(A)),
                      "relative_to_helmbold": CL / c.alpha / helmbold - 1, "wall_time_s": time.perf_counter() - t0})
    report.write_csv(out / "lift_slope.csv", list(sweep[0]), [list(d.values()) for d in sweep])
    A = np.linspace(3, 9, 100)
    curves = [(A, vortex_lattice.helmbold_lift_slope(A), "k-", "Helmbold"),
              (A, vortex_lattice.lifting_line_lift_slope(A), "k--", "lifting line")]
    report.figure_sweep(out / "lift_slope.png", [d["aspect_ratio"] for d in sweep], [d["CL_alpha"] for d in sweep],
                        "memwing (FMU)", curves, "aspect ratio A", "CL_alpha [1/rad]",
                        f"Fig. 4b: flat elliptic plates, {case.mesh.nc}x{case.mesh.ns}")
    data = {"case": "elliptic", "mesh": f"{case.mesh.nc}x{case.mesh.ns}", "Pi1": None,
            "alpha_deg": case.alpha_deg, "nu": case.nu, "CL": sweep[0]["CL"], "CDi": sweep[0]["CDi"],
            "CM_le": sweep[0]["CM_le"], "converged": True, "n_explicit_steps": 0,
            "n_implicit_iterations": 0, "residual_history": [], "n_taut": None, "n_wrinkled": None,
            "n_slack": None, "wall_time_s": sum(d["wall_time_s"] for d in sweep), "sweep": sweep}
    report.write_json(out / "results.json", data)
    return data


RUNNERS = {"square": run_square, "elliptic": run_elliptic, "rectangular": run_wing, "sail": run_wing}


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="memwing", description=__doc__, epilog=EXIT_CODES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run one of the paper's cases through the FMUs",
                       formatter_class=_Help, epilog=EXIT_CODES)
    r.add_argument("case", choices=sorted(cases.CASES), help="the configuration (paper Sec. III)")
    r.add_argument("--mesh", type=parse_mesh, help="panels NCxNS, chordwise x spanwise (default: the case's)")
    r.add_argument("--steps", type=int, help="explicit velocity steps at the largest step size: the step "
                   "halves after a failed step and grows back after good ones (default: 200)")
    r.add_argument("--acceleration", choices=sorted(acceleration.METHODS),
                   help="accelerator of the implicit phase on the exchanged pressures (default: iqn-ils)")
    r.add_argument("--relaxation", choices=sorted(acceleration.METHODS), dest="old_relaxation",
                   help="deprecated name of --acceleration")
    r.add_argument("--omega", type=float, help="constant relaxation factor, or the first Aitken / IQN-ILS factor "
                   "(defaults: 1 for constant, 0.5 otherwise)")
    r.add_argument("--newton-relaxation", type=float,
                   help="under-relaxation of every Newton increment of the structure (Eq. 2c), in (0, 1] "
                        "(default: 0.3 in the explicit phase, 1 in the implicit one)")
    r.add_argument("--tangent-reuse", type=float,
                   help="structure: solve with the last factorized tangent (modified Newton) while the "
                        "shape lies within this of its, as sum |u - u_f| / b (Eq. 8, dimensionless), and the "
                        "pressures within this relative; 0 = a new tangent every iteration "
                        "(default: 1e-5)")
    r.add_argument("--structure-iterations", type=int,
                   help="implicit phase: structure Newton iterations per lattice solve, stopping once its "
                        "estimated error < tol/10 (default: 50)")
    r.add_argument("--tol", type=float, default=1e-10, help="tolerance on R_U (Eq. 8), dimensionless")
    r.add_argument("--interface-tol", type=float, default=1e-8,
                   help="tolerance on |dp_aero - dp_sent| / |dp_aero|, dimensionless")
    r.add_argument("--max-iterations", type=int, default=300, help="implicit iterations at the final speed")
    r.add_argument("--Pi1", type=float, help="aeroelastic parameter (E d / (q b))^(1/3), dimensionless "
                   "(square: one value instead of the sweep 5, 10, 20, 40)")
    r.add_argument("--alpha", type=float, help="angle of attack, degrees")
    r.add_argument("--nu", type=float, help="Poisson's ratio, dimensionless")
    r.add_argument("--aspect-ratio", type=float, help="elliptic only: one aspect ratio instead of 4, 6, 8")
    r.add_argument("--out", type=Path, help="output folder (default results/CASE-NCxNS)")
    r.add_argument("--blas-threads", type=int, default=1,
                   help="BLAS threads for the lattice's LU; one is fastest for the paper's lattice "
                        "sizes, and a second thread on a busy 2-core machine slowed a 576-panel LU 20-fold")
    r.add_argument("--fmu-dir", type=Path,
                   help="where the FMUs are built and reused from (default: $MEMWING_FMU_CACHE, else "
                        "~/.cache/memwing/fmus; safe to share between concurrent runs)")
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
    nc, ns = args.mesh or (None, None)
    overrides = dict(nc=nc, ns=ns, Pi1=args.Pi1, alpha_deg=args.alpha, nu=args.nu)
    if args.case == "elliptic":
        overrides["aspect_ratio"] = args.aspect_ratio
    if args.old_relaxation is not None:
        print("memwing: --relaxation is deprecated; it names the accelerator, now --acceleration "
              "(--newton-relaxation is the factor on the Newton increments)", file=sys.stderr)
        args.acceleration = args.acceleration or args.old_relaxation
    try:
        check_options(args)
        if args.mesh:                   # before the lattice itself is made
            need, have = memory_estimate(*args.mesh), available_memory()
            if need > 0.8 * have:
                raise ValueError(f"a {nc}x{ns} lattice needs about {need / 2**30:.3g} GiB of memory; "
                                 f"{have / 2**30:.3g} GiB are available")
        case = cases.get(args.case, **overrides)
        if args.case != "elliptic":
            case.membrane()             # the supports and the lattice, checked before any build
        out = args.out or Path("results") / f"{case.name}-{case.mesh.nc}x{case.mesh.ns}"
        results = report.ResultSet(out)
    except (ValueError, TypeError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    try:
        with threadpool_limits(limits=args.blas_threads, user_api="blas"):
            data = RUNNERS[args.case](case, args, results.path)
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
    print(f"results in {out}/")
    if not data["converged"]:
        print(f"memwing: not converged to R_U < {args.tol:g} in {args.max_iterations} implicit "
              "iterations (results.json says converged: false); try more --max-iterations",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
