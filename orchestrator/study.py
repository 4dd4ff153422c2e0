"""``memwing study mesh``: CL, CDi and CM_le on a sequence of meshes, the observed order of
convergence, Richardson-extrapolated values and Roache's grid convergence index (GCI) of the
finest mesh (memwing.richardson), from the three finest meshes that converged.

The meshes are the points of a study (orchestrator/sweep.py): they run in parallel on Dask,
each a whole ``memwing run``, and a study run again into the same folder reuses the meshes
done. The characteristic size is h = 1/sqrt(nc ns), which for similar refinements (the same
ns/nc) has the ratios of 1/nc; Richardson extrapolation uses only those ratios.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from memwing.richardson import richardson

from . import report
from .arguments import (Help, add_case_options, add_cluster_options, add_model_options, add_solver_options,
                        case_argument, case_overrides)
from .cluster import wait_closed
from .study_points import Axis
from .study_store import Study
from .values import meshes
from .version import provenance

KEYS = ("CL", "CDi", "CM_le")
H_DEFINITION = "1/sqrt(nc*ns)"
# An observed order below this is half the lowest formal one (the lattice's, about 1/ns):
# the meshes are not in the asymptotic range and the extrapolation means little
LOWEST_ORDER = 0.5
STUDY_EPILOG = """exit status: 0 every mesh converged and the order was observed; 2 bad options or
input; 3 a mesh did not converge or failed, or fewer than three converged; 130 interrupted"""


def add_parser(sub) -> None:
    st = sub.add_parser("study", help="studies: mesh convergence (memwing study mesh)")
    studies = st.add_subparsers(dest="study", required=True)
    m = studies.add_parser("mesh", help="CL, CDi, CM_le on a sequence of meshes, the observed order, "
                           "Richardson extrapolation and the GCI (docs/studies.md)", formatter_class=Help,
                           epilog=STUDY_EPILOG)
    case_argument(m)
    m.add_argument("--meshes", type=meshes, required=True, metavar="NCxNS,...",
                   help="three or more meshes, e.g. 12x12,24x24,48x48 (similar refinements: the same "
                        "NS/NC)")
    m.add_argument("--out", type=Path, help="the study's folder (default results/NAME-mesh-study); "
                   "resumable as a sweep's")
    add_cluster_options(m)
    add_case_options(m, square_note=False)
    add_model_options(m)
    add_solver_options(m)


def command(args) -> int:
    """``memwing study mesh``: exit status as STUDY_EPILOG says."""
    from .sweep import run_study

    return run_study(args, mesh_study, run_mesh_study)


def mesh_size(nc: int, ns: int) -> float:
    return 1.0 / math.sqrt(nc * ns)


def mesh_study(args, given) -> Study:
    fixed = {k: v for k, v in case_overrides(args).items() if v is not None}
    for key in ("mesh.nc", "mesh.ns"):
        if key in fixed:
            raise ValueError(f"{key} is set by --meshes")
    out = args.out or Path("results") / f"{Path(args.case).stem}-mesh-study"
    return Study(out, args.case, [Axis("mesh", tuple(args.meshes))], fixed, None, given, args.aero,
                 dict(args.aero_set), args.fmu_dir, kind="mesh study")


def analyse(rows: list[dict]) -> dict:
    """The study's rows by mesh (coarse to fine) with h, and the Richardson analysis of the
    three finest converged meshes: per coefficient order, extrapolated value, GCI, or error."""
    meshes = []
    for r in rows:
        nc, ns = map(int, r["mesh"].split("x"))
        meshes.append({"mesh": r["mesh"], "nc": nc, "ns": ns, "panels": nc * ns, "h": mesh_size(nc, ns),
                       **{k: r.get(k) for k in (*KEYS, "converged", "n_implicit_iterations", "wall_time_s",
                                                "error", "folder", "run_id", "reused")}})
    meshes.sort(key=lambda m: -m["h"])
    converged = [m for m in meshes if m["converged"]]
    notes, analysis = [], {"meshes": [m["mesh"] for m in converged[-3:]]}
    if len({round(m["ns"] / m["nc"], 9) for m in meshes}) > 1:
        notes.append("the meshes are not similar refinements (ns/nc differs): h = 1/sqrt(nc ns) is only "
                     "a rough measure of their size")
    if len(converged) < 3:
        notes.append(f"only {len(converged)} of {len(meshes)} meshes converged: no order can be observed")
        return {"meshes": meshes, "richardson": None, "notes": notes}
    finest = converged[-3:]
    ratios = [finest[0]["h"] / finest[1]["h"], finest[1]["h"] / finest[2]["h"]]
    if min(ratios) < 1.3:
        notes.append(f"refinement ratios {ratios[0]:.3g}, {ratios[1]:.3g}: Celik et al. advise at least 1.3")
    for key in KEYS:
        values = [m[key] for m in finest]
        if any(v is None for v in values):
            analysis[key] = {"error": f"the aero model has no {key}"}
            continue
        try:
            e = richardson([m["h"] for m in finest], values)
        except ValueError as exc:
            analysis[key] = {"error": str(exc)}
            continue
        analysis[key] = {"order": e.order, "extrapolated": e.extrapolated, "gci_fine": e.gci_fine,
                         "gci_fine_percent": 100 * e.gci_fine, "oscillatory": e.oscillatory}
        if e.oscillatory:
            notes.append(f"{key}: the differences change sign (oscillatory convergence): its order and "
                         "extrapolation are unreliable")
        elif e.order < LOWEST_ORDER:
            notes.append(f"{key}: observed order {e.order:.2g}, far below any the method has: these meshes "
                         "are not in the asymptotic range, its extrapolation and GCI are unreliable")
    return {"meshes": meshes, "richardson": analysis, "notes": notes}


def table(case_name: str, result: dict) -> str:
    """The printed table: one row per mesh, then the order, the extrapolated values and the GCI."""
    lines = [f"{case_name}: mesh study, h = {H_DEFINITION}",
             f"  {'mesh':<9} {'panels':>7} {'h':>9} " + " ".join(f"{k:>12}" for k in KEYS)
             + f" {'implicit':>8} {'time [s]':>9}  state"]
    for m in result["meshes"]:
        coefficients = " ".join(f"{m[k]:12.7g}" if m[k] is not None else f"{'-':>12}" for k in KEYS)
        state = "converged" if m["converged"] else f"FAILED: {m['error']}"
        implicit = m["n_implicit_iterations"] if m["n_implicit_iterations"] is not None else "-"
        wall = f"{m['wall_time_s']:9.1f}" if m["wall_time_s"] is not None else f"{'-':>9}"
        lines.append(f"  {m['mesh']:<9} {m['panels']:>7} {m['h']:9.5f} {coefficients} {implicit:>8} "
                     f"{wall}  {state}{' (reused)' if m.get('reused') else ''}")
    analysis = result["richardson"]
    if analysis is not None:
        lines.append(f"  from the three finest ({', '.join(analysis['meshes'])}):")

        def cells(field, fmt):
            return " ".join(f"{fmt(analysis[k][field]):>12}" if field in analysis[k] else f"{'-':>12}" for k in KEYS)

        lines.append(f"  {'observed order p':<27} " + cells("order", lambda v: f"{v:.3f}"))
        lines.append(f"  {'Richardson (h -> 0)':<27} " + cells("extrapolated", lambda v: f"{v:.7g}"))
        lines.append(f"  {'GCI fine [%]':<27} " + cells("gci_fine_percent", lambda v: f"{v:.3g}"))
        for k in KEYS:
            if "error" in analysis[k]:
                lines.append(f"  {k}: {analysis[k]['error']}")
    lines += [f"  note: {n}" for n in result["notes"]]
    return "\n".join(lines)


def write_tables(study: Study, result: dict) -> None:
    """mesh_study.json and mesh_study.csv (one row per mesh, then the rows richardson (h = 0),
    observed_order and gci_fine)."""
    c = study.base
    report.write_json(study.out / "mesh_study.json", {"case": c.name, "case_argument": study.case_arg,
                                                      "h_definition": H_DEFINITION, **provenance(), **result})
    columns = ["mesh", "nc", "ns", "panels", "h", *KEYS, "converged", "n_implicit_iterations", "wall_time_s",
               "error", "folder"]
    rows = [[("" if m[k] is None else m[k]) for k in columns] for m in result["meshes"]]
    analysis = result["richardson"]
    if analysis is not None:
        for label, field in (("richardson", "extrapolated"), ("observed_order", "order"), ("gci_fine", "gci_fine")):
            values = [analysis[k].get(field, "") for k in KEYS]
            rows.append([label, "", "", "", 0.0 if label == "richardson" else "", *values, "", "", "",
                         "from " + " ".join(analysis["meshes"]), ""])
    report.write_csv(study.out / "mesh_study.csv", columns, rows)


def figure(path, name, result) -> None:
    """mesh_study.png (:func:`mesh_study_figure`)."""
    report.save(path, mesh_study_figure(name, result))


def mesh_study_figure(name, result):
    """Each coefficient against h, with the extrapolated value at h = 0 and the GCI band of the
    finest mesh; the values in each panel's title, one legend below the panels."""
    plt = report.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4), layout="constrained")
    analysis = result["richardson"] or {}
    largest = max([m["h"] for m in result["meshes"] if m["converged"]] or [1.0])
    for ax, key in zip(axes, KEYS):
        done = [m for m in result["meshes"] if m["converged"] and m[key] is not None]
        ax.plot([m["h"] for m in done], [m[key] for m in done], "o-", color="k", ms=5, label="meshes")
        for k, m in enumerate(done):      # mesh names above and below the curve in turn
            ax.annotate(m["mesh"], (m["h"], m[key]), textcoords="offset points", xytext=(0, 7 if k % 2 else -12),
                        ha="center", fontsize=7)
        e = analysis.get(key) or {}
        title = key
        if "extrapolated" in e:
            ax.plot([0.0], [e["extrapolated"]], "*", color="tab:red", ms=12, label="Richardson extrapolation (h = 0)")
            ax.axhline(e["extrapolated"], color="tab:red", ls="--", lw=0.8)
            band = e["gci_fine"] * abs(done[-1][key])
            ax.errorbar([done[-1]["h"]], [done[-1][key]], yerr=[band], color="tab:blue", capsize=4, lw=1.5,
                        label="GCI band of the finest mesh")
            title = (f"{key}: extrapolated {e['extrapolated']:.6g} (p = {e['order']:.2f}), "
                     f"GCI {e['gci_fine_percent']:.3g} %")
        elif "error" in e:
            title = f"{key}: {e['error']}"
        ax.set_title(title, fontsize=9)
        ax.set_xlim(-0.06 * largest, 1.1 * largest)
        ax.margins(y=0.12)
        ax.set_xlabel(f"h = {H_DEFINITION}")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    fig.legend(handles=axes[0].get_legend_handles_labels()[0], loc="outside lower center", ncols=3, fontsize=8)
    fig.suptitle(f"mesh study: {name}")
    return fig


def run_mesh_study(study: Study, workers: int, scheduler: str | None) -> int:
    from .sweep import import_pyplot_meanwhile

    t0 = time.perf_counter()
    import_pyplot_meanwhile()
    counts = study.run(workers, scheduler, refresh=lambda s: write_tables(s, analyse(s.table())))
    result = analyse(study.table())
    write_tables(study, result)
    figure(study.out / "mesh_study.png", study.base.name, result)
    wait_closed(study.closing)
    print(table(study.base.name, result))
    print(f"{len(result['meshes'])} meshes in {study.out}/: mesh_study.json, mesh_study.csv, mesh_study.png, "
          f"points/ ({counts['reused']} reused, {counts['computed']} computed, {time.perf_counter() - t0:.1f} s)")
    if counts["failed"] or result["richardson"] is None:
        print(f"memwing: {counts['failed']} of {len(result['meshes'])} meshes did not converge or failed"
              + ("; no order observed" if result["richardson"] is None else ""), file=sys.stderr)
        return 3
    return 0
