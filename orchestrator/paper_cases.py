"""The paper's Fig. 4 as `memwing run square` and `memwing run elliptic`: the clamped square
under pressure over Pi1 = 5, 10, 20, 40, and rigid flat elliptic plates of aspect ratio 4,
6 and 8, each point a run through the FMUs, with the reference curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from memwing import vortex_lattice

from . import api, derived, report
from .arguments import case_overrides
from .progress import Progress
from .version import provenance

SQUARE_PI1 = (5.0, 10.0, 20.0, 40.0)
ELLIPTIC_ASPECT_RATIOS = (4.0, 6.0, 8.0)
K_SQUARE = {0.3: 0.287}  # shared reference, nu = 0.3


def coupled(case, settings, args, label):
    """One run of ``case`` through the FMUs with a progress line: an api.Result."""
    progress = Progress(label, case.V_final)
    try:
        return api.run_case(case, settings, args.aero, args.fmu_dir, progress, dict(args.aero_set))
    finally:
        progress.close()


def run_square(case, settings, args, out: Path) -> dict:
    """Fig. 4a through UniformPressure + MembraneStructure: centre deflection vs Pi1."""
    sweep, first = [], None
    for Pi1 in SQUARE_PI1:
        c = api.resolve_case("square", (case.mesh.nc, case.mesh.ns), {**case_overrides(args), "flow.Pi1": Pi1})[0]
        result = coupled(c, settings, args, f"square Pi1={Pi1:g}")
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


def run_elliptic(case, settings, args, out: Path) -> dict:
    """Fig. 4b: the VortexLattice FMU alone on rigid flat elliptic plates of aspect ratio 4, 6, 8."""
    sweep = []
    for A in ELLIPTIC_ASPECT_RATIOS:
        c = api.resolve_case("elliptic", (case.mesh.nc, case.mesh.ns),
                             {**case_overrides(args), "planform.aspect_ratio": A})[0]
        result = api.run_case(c, settings, args.aero, args.fmu_dir, None, dict(args.aero_set))
        helmbold = float(vortex_lattice.helmbold_lift_slope(A))
        sweep.append({"aspect_ratio": A, "CL": result.CL, "CDi": result.CDi, "CM_le": result.CM_le,
                      "CL_alpha": result.CL / c.alpha, "CL_alpha_helmbold": helmbold,
                      "CL_alpha_lifting_line": float(vortex_lattice.lifting_line_lift_slope(A)),
                      "relative_to_helmbold": result.CL / c.alpha / helmbold - 1,
                      "span_efficiency": derived.span_efficiency(result.CL, result.CDi, derived.aspect_ratio(c)),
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
            "n_slack": None, "wall_time_s": sum(d["wall_time_s"] for d in sweep), **provenance(), "sweep": sweep}
    report.write_json(out / "results.json", data)
    return data


def figure_run(args):
    """The paper's Fig. 4 run for ``memwing run square`` / ``elliptic`` without the swept
    option; None for one case."""
    if args.case == "square" and args.Pi1 is None and "flow.Pi1" not in dict(args.overrides):
        return run_square
    if args.case == "elliptic" and args.aspect_ratio is None and "planform.aspect_ratio" not in dict(args.overrides):
        return run_elliptic
    return None
