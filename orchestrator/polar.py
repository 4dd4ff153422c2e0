"""A sweep's tables and figures: polar.csv, polar.json, and CL, CM_le and the drag polar
against the first axis, one curve per combination of the others; over alpha also the lift
and moment slopes and the neutral point (orchestrator.derived; docs/studies.md)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from . import derived, report
from .version import provenance


def write_polar(study: Study) -> None:
    """polar.csv and polar.json, atomically, with the rows found so far."""
    rows, columns = polar_rows(study), study.columns
    report.write_csv(study.out / "polar.csv", columns, [[csv_value(r.get(c)) for c in columns] for r in rows])
    report.write_json(study.out / "polar.json", {
        "case": study.base.name, "case_argument": study.case_arg, "mesh": f"{study.base.mesh.nc}x{study.base.mesh.ns}",
        "axes": {a.name: [a.shown(v) for v in a.values] for a in study.axes},
        "set": study.identity["set"], "options": study.identity["options"],
        "n_points": len(study.points), **provenance(), "columns": columns,
        "points": [{c: r.get(c) for c in columns} for r in rows]})


def csv_value(v):
    return "" if v is None else v


def numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def x_axis(study: Study, rows: list[dict]) -> str | None:
    """alpha_deg if swept, else the first numeric axis, else None."""
    names = [a.name for a in study.axes]
    if "alpha_deg" in names:
        return "alpha_deg"
    return next((n for n in names if all(numeric(r.get(n)) for r in rows)), None)


def curves(study: Study, rows: list[dict], x: str) -> list[tuple[str, list[dict]]]:
    """(label, rows sorted by x) per combination of the other axes' values, in their order."""
    others = [a.name for a in study.axes if a.name != x]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r.get(n)) for n in others), []).append(r)

    def order(members):     # numbers as numbers
        return [(0, v, "") if numeric(v) else (1, 0, str(v)) for v in (members[0].get(n) for n in others)]

    def shown(v):
        return f"{v:g}" if isinstance(v, float) else str(v)
    return [(", ".join(f"{n}={shown(m[0].get(n))}" for n in others) or study.base.name, sorted(m, key=lambda r: r[x]))
            for m in sorted(groups.values(), key=order)]


def _slopes_into(members: list[dict], ok, CL: str, CM: str, suffix: str) -> None:
    """CL_alpha, CM_alpha, x_np_over_c_ref (+ suffix) of the rows ``ok`` picks, into them."""
    good = [r for r in members if ok(r)]
    found = derived.polar_slopes([r["alpha_deg"] for r in good], [r[CL] for r in good],
                                 [r[CM] if r.get(CM) is not None else np.nan for r in good])
    for k, r in enumerate(good):
        for name, values in found.items():
            r[name + suffix] = float(values[k]) if np.isfinite(values[k]) else None


def polar_rows(study: Study) -> list[dict]:
    """The study's rows (copies) with, over alpha, CL_alpha, CM_alpha and x_np_over_c_ref on
    the converged points of each curve, and with --rigid CL_alpha_rigid and CL_alpha_gain."""
    rows = [dict(r) for r in study.table()]
    if "alpha_deg" not in [a.name for a in study.axes]:
        return rows
    for _, members in curves(study, rows, "alpha_deg"):
        _slopes_into(members, lambda r: r["converged"] and r.get("CL") is not None, "CL", "CM_le", "")
        if study.rigid:
            _slopes_into(members, lambda r: r.get("CL_rigid") is not None, "CL_rigid", "CM_le_rigid", "_rigid")
    for r in rows:
        a, b = r.get("CL_alpha"), r.get("CL_alpha_rigid")
        r["CL_alpha_gain"] = a / b if a is not None and b else None
    return rows


# -- figures ----------------------------------------------------------------------------

def _points(ax, members, x, y, colour, label, style, marks) -> tuple[int, int]:
    """One curve of converged points; with ``marks`` its unconverged points (red rings) and
    failed ones (red crosses on the x axis, where it is not CDi): how many of each."""
    good = [r for r in members if r["converged"] and r.get(y) is not None and r.get(x) is not None]
    ax.plot([r[x] for r in good], [r[y] for r in good], style, color=colour, ms=4, label=label)
    if not marks:
        return 0, 0
    loose = [r for r in members if not r["converged"] and r.get(y) is not None and r.get(x) is not None]
    ax.plot([r[x] for r in loose], [r[y] for r in loose], "o", mfc="none", mec="tab:red", ms=8)
    failed = [r for r in members if r.get(y) is None or r.get(x) is None]
    if x != "CDi":
        ax.plot([r[x] for r in failed], [0.02] * len(failed), "x", color="tab:red", ms=8,
                transform=ax.get_xaxis_transform())
    return len(loose), len(failed)


def _panel(ax, groups, x, series, ylabel, marks) -> tuple[int, int]:
    """Series [(column, style, what)] of every group in its colour (its label on the first
    series); the legend names the groups (with ``marks``, and more than one), the series'
    styles where there are several, and 'not converged' / 'failed' only where there are such
    points."""
    plt = report.pyplot()
    counts = np.zeros(2, dtype=int)
    for k, (label, members) in enumerate(groups):
        for n, (y, style, _) in enumerate(series):
            counts += _points(ax, members, x, y, f"C{k % 10}", label if n == 0 else None, style, marks and n == 0)
    single = {groups[0][0]} if len(groups) == 1 else set()     # one curve: the title names it
    handles = [h for h in ax.get_legend_handles_labels()[0] if h.get_label() not in single] if marks else []
    if len(series) > 1:
        handles += [plt.Line2D([], [], ls=style[1:], marker=style[0], color="0.35", ms=4, label=what)
                    for _, style, what in series]
    if counts[0]:
        handles.append(plt.Line2D([], [], ls="none", marker="o", mfc="none", mec="tab:red", ms=8,
                                  label="not converged"))
    if counts[1] and x != "CDi":
        handles.append(plt.Line2D([], [], ls="none", marker="x", color="tab:red", ms=8, label="failed"))
    if handles:
        ax.legend(handles=handles, fontsize=7)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return int(counts[0]), int(counts[1])


def _draw(groups, x, panels, title, reference=None):
    """Panels [(series, ylabel)] stacked over x, the first twice as tall and with the marks
    (and ``reference(ax)``, a reference curve drawn first): the figure."""
    plt = report.pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 2.6 + 2.2 * len(panels)), sharex=True, squeeze=False,
                             height_ratios=[2] + [1] * (len(panels) - 1), layout="constrained")
    if reference is not None:
        reference(axes[0, 0])
    failed = [_panel(ax, groups, x, series, ylabel, k == 0)[1]
              for k, (ax, (series, ylabel)) in enumerate(zip(axes[:, 0], panels))][0]
    axes[-1, 0].set_xlabel({"alpha_deg": "alpha [deg]"}.get(x, x))
    hidden = f" ({failed} failed points not shown)" if x == "CDi" and failed else ""
    axes[0, 0].set_title(title + hidden, fontsize=10)
    return fig


def _elliptic(rows, AR):
    """Draws CDi = CL^2 / (pi AR), the induced drag of elliptic loading (e = 1), on an axis."""
    top = max([abs(r["CL"]) for r in rows if r.get("CL") is not None] or [1.0])
    CL = np.linspace(-top, top, 101) if any((r.get("CL") or 0) < 0 for r in rows) else np.linspace(0, top, 51)
    return lambda ax: ax.plot(CL**2 / (np.pi * AR), CL, ":", color="0.5", lw=1.2,
                              label=f"elliptic loading, e = 1 (AR = {AR:.3g})")


def figure_polars(study: Study) -> list[Path]:
    """The figures of :func:`polar_figures` as PNG files in the study's folder: their paths."""
    written = []
    for name, fig in polar_figures(study).items():
        report.save(study.out / name, fig)
        written.append(study.out / name)
    return written


def polar_figures(study: Study) -> dict:
    """File name -> figure: CL and CM_le against alpha (or the first numeric axis), over alpha
    with the slopes and the neutral point below, and the drag polar with the elliptic
    loading's: a curve per combination of the other axes' values; --rigid's plate dashed."""
    rows = polar_rows(study)
    x = x_axis(study, rows)
    if x is None or not any(r.get("CL") is not None for r in rows):
        return {}
    groups, c, alpha = curves(study, rows, x), study.base, x == "alpha_deg"
    where = f"{c.name}, {c.mesh.nc}x{c.mesh.ns}" if "mesh" not in [a.name for a in study.axes] else c.name
    short = "alpha" if alpha else re.sub(r"[^A-Za-z0-9_.-]", "_", x)

    def with_rigid(y, rigid_y):
        return [(y, "o-", "membrane")] + [(rigid_y, "s--", "rigid plate")] if study.rigid else [(y, "o-", "")]
    lift = [(with_rigid("CL", "CL_rigid"), "CL")] + ([(with_rigid("CL_alpha", "CL_alpha_rigid"), "dCL/dalpha [1/rad]")]
                                                    if alpha else [])
    moment = [(with_rigid("CM_le", "CM_le_rigid"), "CM_le")] + (
        [([("x_np_over_c_ref", "o-", "neutral point"), ("x_cp_over_c_ref", "^:", "centre of pressure")],
          "x / c_ref aft of the\nroot leading edge")] if alpha else [])
    gains = [r["CL_alpha_gain"] for r in rows if r.get("CL_alpha_gain") is not None]
    gain = f"\nmembrane's CL_alpha / rigid plate's: {min(gains):.3g} to {max(gains):.3g}" if gains else ""
    return {f"CL_{short}.png": _draw(groups, x, lift, f"lift: {where}{gain}"),
            "drag_polar.png": _draw(groups, "CDi", [([("CL", "o-", "")], "CL")], f"drag polar: {where}",
                                    _elliptic(rows, derived.aspect_ratio(c))),
            f"CM_le_{short}.png": _draw(groups, x, moment, f"moment about the leading edge: {where}")}
