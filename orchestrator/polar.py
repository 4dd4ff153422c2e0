"""A sweep's tables and figures: polar.csv, polar.json, and CL, CM_le and the drag polar
against the first axis, one curve per combination of the others (docs/studies.md)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from . import report
from .version import provenance


def write_polar(study: Study) -> None:
    """polar.csv and polar.json, atomically, with the rows found so far."""
    rows, columns = study.table(), study.columns
    report.write_csv(study.out / "polar.csv", columns, [[csv_value(r.get(c)) for c in columns] for r in rows])
    report.write_json(study.out / "polar.json", {
        "case": study.base.name, "case_argument": study.case_arg, "mesh": f"{study.base.mesh.nc}x{study.base.mesh.ns}",
        "axes": {a.name: [a.shown(v) for v in a.values] for a in study.axes},
        "set": study.identity["set"], "options": study.identity["options"],
        "n_points": len(study.points), **provenance(), "columns": columns, "points": [{c: r.get(c) for c in columns} for r in rows]})


def csv_value(v):
    return "" if v is None else v


def figure_polars(study: Study) -> list[Path]:
    """CL and CM_le against alpha (or the first axis), and the drag polar CL against CDi: one
    curve per combination of the other axes' values; failed points marked."""
    rows = study.table()
    if not any(r.get("CL") is not None for r in rows):
        return []
    names = [a.name for a in study.axes]
    x = "alpha_deg" if "alpha_deg" in names else next(
        (n for n in names if all(isinstance(r.get(n), (int, float)) and not isinstance(r.get(n), bool) for r in rows)), None)
    if x is None:
        return []
    others = [n for n in names if n != x]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r.get(n)) for n in others), []).append(r)

    def order(item):     # the curves in the order of their values, numbers as numbers
        return [(0, v, "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0, str(v))
                for v in (item[1][0].get(n) for n in others)]

    def shown(v):
        return f"{v:g}" if isinstance(v, float) else str(v)
    label_x = "alpha [deg]" if x == "alpha_deg" else x
    short_x = "alpha" if x == "alpha_deg" else re.sub(r"[^A-Za-z0-9_.-]", "_", x)
    c = study.base
    title = f"{c.name}, {c.mesh.nc}x{c.mesh.ns}" if "mesh" not in names else c.name
    plt = report.pyplot()
    written = []
    for y, xname, fname in (("CL", x, f"CL_{short_x}.png"), ("CL", "CDi", "drag_polar.png"),
                            ("CM_le", x, f"CM_le_{short_x}.png")):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        hidden = 0
        for k, (key, members) in enumerate(sorted(groups.items(), key=order)):
            members = sorted(members, key=lambda r: r[x])
            colour = f"C{k % 10}"
            label = ", ".join(f"{n}={shown(members[0].get(n))}" for n in others) or c.name
            good = [r for r in members if r["converged"] and r.get(y) is not None and r.get(xname) is not None]
            ax.plot([r[xname] for r in good], [r[y] for r in good], "o-", color=colour, ms=4, label=label)
            unconverged = [r for r in members if not r["converged"] and r.get(y) is not None and r.get(xname) is not None]
            if unconverged:
                ax.plot([r[xname] for r in unconverged], [r[y] for r in unconverged], "o", mfc="none",
                        mec="tab:red", ms=8)
            failed = [r for r in members if r.get(y) is None or r.get(xname) is None]
            if failed and xname == x:
                ax.plot([r[x] for r in failed], [0.02] * len(failed), "x", color="tab:red", ms=8,
                        transform=ax.get_xaxis_transform())
            hidden += len(failed) if xname != x else 0
        handles = [plt.Line2D([], [], ls="none", marker="o", mfc="none", mec="tab:red", ms=8, label="not converged"),
                   plt.Line2D([], [], ls="none", marker="x", color="tab:red", ms=8, label="failed")]
        ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=8)
        ax.set_xlabel(label_x if xname == x else "CDi")
        ax.set_ylabel(y)
        ax.grid(alpha=0.3)
        what = {"CL": "lift", "CM_le": "moment about the leading edge"}[y] if xname == x else "drag polar"
        ax.set_title(f"{what}: {title}" + (f" ({hidden} failed points not shown)" if hidden else ""), fontsize=10)
        report.write_png(study.out / fname, fig)
        plt.close(fig)
        written.append(study.out / fname)
    return written
