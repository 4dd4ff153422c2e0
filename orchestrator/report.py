"""Result files of a run: JSON, CSV, VTU and PNG figures like the paper's, written atomically.

Stresses and wrinkle states are post-processed with the library from the structure
FMU's final node positions (they are a function of the displacement alone); every load
comes from the aero FMU's own panel pressures (memwing.loads), whichever model it is.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
from pathlib import Path

import numpy as np

from memwing import loads, wrinkle

from .result_set import staging_file

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()


@contextlib.contextmanager
def atomic(path: Path, mode: str = "w", make_folder: bool = True):
    """Open a temporary file next to ``path`` and move it into place only on success, with
    the permissions the umask gives a new file (mkstemp's are 0600); ``make_folder``:
    create its folder if missing (else that is an error)."""
    path = Path(path)
    if make_folder:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = staging_file(path.parent, path.name)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path, data) -> None:
    with atomic(path) as f:
        json.dump(data, f, indent=2, default=_jsonable)
        f.write("\n")


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_csv(path, header, rows) -> None:
    with atomic(path, "w") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def write_png(path, fig) -> None:
    """The figure as a PNG into an existing folder: a figure worker still drawing when its
    run is abandoned must not make the discarded result folder again."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=130, bbox_inches="tight")
    with atomic(path, "wb", make_folder=False) as f:
        f.write(buffer.getvalue())


def save(path, fig) -> None:
    """Write ``fig`` as a PNG (:func:`write_png`) and close it."""
    write_png(path, fig)
    pyplot().close(fig)


def die_with_parent(parent: int) -> None:
    """Make this process end when its parent ``parent`` does (SIGKILL, a crash): Linux's
    PR_SET_PDEATHSIG; elsewhere nothing. A worker left behind holds its parent's terminal
    and pipes open for good."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)    # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:     # the parent died before the request
        os._exit(0)


def _figure_worker(parent: int) -> None:
    die_with_parent(parent)
    pyplot()


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# -- figure workers -------------------------------------------------------------------
# Importing matplotlib takes 0.7 s and the seven figures of a run about 2.3 s in one process
# (24 x 24 sail; 1.9 s of reports in two workers), as long as its solve. Worker processes
# started before the solve import it while the solve runs on the other core, and then draw
# the figures side by side.

QUIET_TRACKER = "ignore::UserWarning:multiprocessing.resource_tracker"
_workers = None     # the ProcessPoolExecutor of the open figure_workers block, if any
_drawing = []       # (future, figure, args) sent to it and not yet waited for


@contextlib.contextmanager
def figure_workers(n: int = 2):
    """Draw the figures of :func:`draw` inside the block in ``n`` worker processes (spawned
    now, so that they import matplotlib while the block computes); the block ends when they
    are drawn, and no worker is left after it. Where no process can be started, the
    figures are drawn in this one."""
    global _workers
    import multiprocessing
    import signal
    import threading
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # The workers are started with Ctrl-C ignored, which they keep (Python leaves an ignored
    # SIGINT ignored): the terminal sends it to them too, and the parent stops the pool.
    main = threading.current_thread() is threading.main_thread()
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    pool = None
    # The pool's semaphores start multiprocessing's resource tracker, which outlives a process
    # that is abandoned (orchestrator.interrupt) and then removes them, with a warning that
    # is noise there: the tracker is told to keep quiet.
    warnings = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [warnings, QUIET_TRACKER]))
    try:
        pool = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"), initializer=_figure_worker,
                                   initargs=(os.getpid(),))
        for _ in range(n):           # one task each, so that all n start at once
            pool.submit(int)
        _workers = pool
    except (OSError, NotImplementedError, BrokenProcessPool):   # no semaphores or processes here
        pass
    finally:
        if warnings is None:
            del os.environ["PYTHONWARNINGS"]
        else:
            os.environ["PYTHONWARNINGS"] = warnings
        if main:
            signal.signal(signal.SIGINT, handler)
    try:
        yield
        wait_figures()
    finally:
        _workers = None
        _drawing.clear()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def draw(figure, *args) -> None:
    """``figure(*args)`` (one of the figure_* functions): in a figure worker if a
    :func:`figure_workers` block is open, else here; :func:`wait_figures` waits for it."""
    from concurrent.futures.process import BrokenProcessPool

    if _workers is not None:
        try:
            _drawing.append((_workers.submit(figure, *args), figure, args))
            return
        except BrokenProcessPool:     # a worker died before: the rest are drawn here
            pass
    figure(*args)


def wait_figures() -> None:
    """Wait for the figures sent to workers, raising the first figure's error; a figure
    whose worker died (BrokenProcessPool) is drawn here instead."""
    from concurrent.futures.process import BrokenProcessPool

    jobs = list(_drawing)
    _drawing.clear()
    for future, figure, args in jobs:
        try:
            future.result()
        except BrokenProcessPool:
            figure(*args)


# -- files ----------------------------------------------------------------------------

def write_loads(path, case, positions, dp) -> None:
    """Panel loads on the shape ``positions``: index, (i, j), centroid, area, unit normal,
    dp (the aero FMU's) and dp/q."""
    nc, ns = case.mesh.nc, case.mesh.ns
    p = loads.panels(positions, nc, ns)
    k = np.arange(nc * ns)
    table = np.column_stack([k, k % nc, k // nc, p["centroid"], p["area"], p["normal"], dp, dp / case.q])
    rows = [[int(r[0]), int(r[1]), int(r[2]), *r[3:].tolist()] for r in table]
    write_csv(path, ["panel", "i", "j", "x", "y", "z", "area", "nx", "ny", "nz", "dp_Pa", "dp_over_q"], rows)


def write_history(path, history) -> None:
    keys = list(history[0])
    write_csv(path, keys, [[row[k] for k in keys] for row in history])


def write_failed_history(out: Path, history) -> Path:
    """The rows of a failed run beside its folder ``out``, as OUT.failed-history.csv."""
    path = Path(out).parent / f"{Path(out).name}.failed-history.csv"
    write_history(path, history)
    return path


def failed_history(out: Path, exc) -> str:
    """The message of a failed run (a CouplingError), naming its path where it has one
    (written by :func:`write_failed_history`)."""
    if not exc.history:
        return str(exc)
    return f"{exc} (its path: {write_failed_history(out, exc.history)})"


def write_vtu(path, case, positions, gauss, dp) -> None:
    """The deformed lattice as a VTK UnstructuredGrid (ParaView opens .vtu) with
    displacement per node and, per element, dp, mean PK2 stresses, mean principal
    stresses and the numbers of taut / wrinkled / slack Gauss points."""
    quads = case.mesh.quads
    cells = {
        "dp": dp,
        "S11": gauss.stress[..., 0].mean(1), "S22": gauss.stress[..., 1].mean(1),
        "S12": gauss.stress[..., 2].mean(1),
        "sigma1": gauss.principal_stress[..., 0].mean(1), "sigma2": gauss.principal_stress[..., 1].mean(1),
        **{f"n_{name}": (gauss.state == code).sum(1) for code, name in enumerate(wrinkle.STATE_NAMES)},
    }

    def array(name, values, components=1):
        kind = "Int32" if np.issubdtype(np.asarray(values).dtype, np.integer) else "Float64"
        text = " ".join(repr(v) if kind == "Float64" else str(v) for v in np.ravel(values).tolist())
        return (f'<DataArray type="{kind}" Name="{name}" NumberOfComponents="{components}" '
                f'format="ascii">{text}</DataArray>')

    xml = [
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">',
        "<UnstructuredGrid>",
        f'<Piece NumberOfPoints="{len(positions)}" NumberOfCells="{len(quads)}">',
        "<Points>", array("Points", positions, 3), "</Points>",
        "<Cells>", array("connectivity", quads.astype(np.int64)),
        array("offsets", 4 * np.arange(1, len(quads) + 1)),
        array("types", np.full(len(quads), 9)), "</Cells>",
        "<PointData>", array("displacement", positions - case.mesh.nodes, 3), "</PointData>",
        "<CellData>", *(array(name, v) for name, v in cells.items()), "</CellData>",
        "</Piece>", "</UnstructuredGrid>", "</VTKFile>",
    ]
    with atomic(path) as f:
        f.write("\n".join(xml))


def write_wake_vtu(path, wake) -> None:
    """Wake lines (ns+1, n+1, 3), one VTK poly line each from the trailing edge downstream."""
    lines, points = wake.shape[0], wake.shape[1]
    text = lambda values: " ".join(repr(v) for v in np.ravel(values).tolist())  # noqa: E731
    xml = [
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">',
        "<UnstructuredGrid>", f'<Piece NumberOfPoints="{lines * points}" NumberOfCells="{lines}">',
        '<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">'
        f"{text(wake)}</DataArray></Points>",
        "<Cells>",
        f'<DataArray type="Int64" Name="connectivity" format="ascii">{" ".join(map(str, range(lines * points)))}</DataArray>',
        f'<DataArray type="Int64" Name="offsets" format="ascii">{" ".join(str(points * (k + 1)) for k in range(lines))}</DataArray>',
        f'<DataArray type="UInt8" Name="types" format="ascii">{" ".join(["4"] * lines)}</DataArray>',
        "</Cells>", "</Piece>", "</UnstructuredGrid>", "</VTKFile>",
    ]
    with atomic(path) as f:
        f.write("\n".join(xml))


# -- figures --------------------------------------------------------------------------

def _plan(case, positions, width=6.4):
    """A figure of one axis for the planform seen from above (x right, y up, x/c_ref and
    y/c_ref, equal scales), sized to it with room for a colour bar; and the grid's x-y."""
    plt = pyplot()
    xy = case.mesh.grid(positions)[..., :2] / case.c_ref
    aspect = np.ptp(xy[..., 1]) / max(np.ptp(xy[..., 0]), 1e-9)
    fig, ax = plt.subplots(figsize=(width, float(np.clip(0.75 * (width - 1.4) * aspect + 1.4, 3.5, 11))),
                           layout="constrained")
    ax.set_aspect("equal")
    ax.set_xlabel("x / c_ref")
    ax.set_ylabel("y / c_ref")
    return fig, ax, xy


def pressure_figure(case, positions, dp, title):
    """dp/q on the deformed planform seen from above, with its colour bar (a square-root
    scale; the leading edge's peak beyond the 98th percentile clipped) and the regions of
    dp < 0 outlined."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import PowerNorm

    plt = pyplot()
    fig, ax, xy = _plan(case, positions)
    load = np.asarray(dp).reshape(case.mesh.ns, case.mesh.nc) / case.q
    top = max(float(np.percentile(load, 98)), 1e-12)
    norm = PowerNorm(0.5, min(0.0, float(load.min())), top)     # the 1/sqrt(x) of the leading edge spread out
    mesh = ax.pcolormesh(xy[..., 0], xy[..., 1], load, cmap="viridis", norm=norm, shading="flat", rasterized=True)
    _colour_bar(fig, ax, mesh, f"dp / q  (largest {load.max():.3g}, smallest {load.min():.3g})",
                "max" if load.max() > top else "neither")
    if (load < 0).any():
        ax.add_collection(LineCollection(_outline(xy, load < 0), colors="w", linewidths=1.4, linestyles="--"))
        negative = plt.Line2D([], [], color="w", ls="--", lw=1.4, label=f"dp < 0 ({(load < 0).sum()} panels)")
        _legend_below(fig, [negative], face="0.6")
    ax.set_title(title, fontsize=10)
    return fig


def _colour_bar(fig, ax, mappable, label, extend="neither"):
    """A slim colour bar beside ``ax``; a logarithmic one labelled at 1, 2, 5 times powers of ten."""
    from matplotlib import ticker
    from matplotlib.colors import LogNorm

    bar = fig.colorbar(mappable, ax=ax, fraction=0.05, shrink=0.85, aspect=30, pad=0.03, extend=extend, label=label)
    if isinstance(mappable.norm, LogNorm):
        bar.ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        bar.ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        bar.ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    return bar


def _legend_below(fig, handles, face="white"):
    """The legend under the axes, outside them (no data hidden)."""
    fig.legend(handles=handles, loc="outside lower center", fontsize=7, ncols=min(len(handles), 2), facecolor=face)


def figure_pressure(path, case, positions, dp, title):
    save(path, pressure_figure(case, positions, dp, title))


def _outline(xy, flags) -> np.ndarray:
    """The edges (n, 2, 2) that bound the panels where ``flags`` (ns, nc) is set: between a
    flagged panel and an unflagged one or the planform's edge."""
    f = np.pad(flags, 1)
    across = f[1:-1, 1:] != f[1:-1, :-1]                 # (ns, nc+1): node columns i
    along = f[1:, 1:-1] != f[:-1, 1:-1]                  # (ns+1, nc): node rows j
    columns = np.stack([xy[:-1, :], xy[1:, :]], axis=2)[across]
    rows = np.stack([xy[:, :-1], xy[:, 1:]], axis=2)[along]
    return np.concatenate([columns, rows]).reshape(-1, 2, 2)


def _quads(xy, flags) -> np.ndarray:
    """The corners (n, 4, 2) of the panels where ``flags`` (ns, nc) is set."""
    corners = np.stack([xy[:-1, :-1], xy[:-1, 1:], xy[1:, 1:], xy[1:, :-1]], axis=2)     # (ns, nc, 4, 2)
    return corners[flags]


def _glyph_sites(xy, n=16) -> tuple[np.ndarray, float]:
    """The points (m, 2) of a square lattice, ``n`` spacings along the planform's longer side,
    that lie inside it (x/c_ref, y/c_ref), and the spacing."""
    from matplotlib.path import Path as Outline

    border = np.concatenate([xy[0, :], xy[:, -1], xy[-1, ::-1], xy[::-1, 0]])
    low, high = border.min(axis=0), border.max(axis=0)
    h = max(high - low) / n
    gx, gy = np.meshgrid(*(np.arange(lo + h / 2, hi, h) for lo, hi in zip(low, high)))
    sites = np.column_stack([gx.ravel(), gy.ravel()])
    return sites[Outline(border).contains_points(sites)], h


def _glyphs(xy, gauss, c_ref) -> np.ndarray:
    """Principal-direction crosses (n, 2, 2) on a coarse lattice: a bar of one spacing along
    sigma1 at the nearest Gauss point, and across it a bar of sigma2/sigma1 of that length
    (none where wrinkled, a full cross where the stress is biaxial and equal)."""
    from scipy.spatial import cKDTree

    sites, h = _glyph_sites(xy)
    points = gauss.position.reshape(-1, 3)[:, :2] / c_ref
    nearest = cKDTree(points).query(sites)[1]
    s = gauss.principal_stress.reshape(-1, 2)[nearest]
    d1 = gauss.direction.reshape(-1, 3)[nearest, :2]
    d1 /= np.maximum(np.linalg.norm(d1, axis=1, keepdims=True), 1e-300)
    d2 = np.column_stack([-d1[:, 1], d1[:, 0]])
    ratio = np.clip(s[:, 1] / np.where(s[:, 0] > 0, s[:, 0], np.inf), 0, 1)
    half = 0.4 * h * np.stack([d1 * (s[:, :1] > 0), d2 * ratio[:, None]])           # (2, n, 2)
    return np.concatenate([np.stack([sites - a, sites + a], axis=1) for a in half])


def _stress_scale(values):
    """Unit, factor and norm of a colour scale of stresses: logarithmic from the smallest
    positive one (at least a thousandth of the largest) where they span more than a decade,
    else linear from 0."""
    from matplotlib.colors import LogNorm, Normalize

    top = max(float(np.max(values)), 1e-300)
    unit, factor = next((u, f) for u, f in (("MPa", 1e6), ("kPa", 1e3), ("Pa", 1.0)) if top >= f or f == 1)
    positive = values[values > 0]
    bottom = max(float(positive.min()) if positive.size else top, top / 1e3)
    if top / bottom > 10:
        return unit, factor, LogNorm(bottom / factor, top / factor)
    return unit, factor, Normalize(0.0, top / factor)


def stresses_figure(case, positions, gauss, title):
    """The largest principal stress per element as a colour map with its scale, the wrinkled
    and slack regions outlined (elements with most Gauss points so) and principal-direction
    crosses on a lattice as coarse at any mesh (paper Figs. 5a, 7a)."""
    from matplotlib import patheffects
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Patch

    plt = pyplot()
    fig, ax, xy = _plan(case, positions)
    ns, nc = case.mesh.ns, case.mesh.nc
    sigma1 = gauss.principal_stress[..., 0].mean(axis=1).reshape(ns, nc)
    unit, factor, norm = _stress_scale(sigma1)
    cmap = plt.get_cmap("YlGnBu").with_extremes(under="0.85", bad="0.85")
    mesh = ax.pcolormesh(xy[..., 0], xy[..., 1], sigma1 / factor, cmap=cmap, norm=norm, shading="flat", rasterized=True)
    _colour_bar(fig, ax, mesh, f"largest principal stress sigma1 (PK2) [{unit}]",
                "min" if sigma1.min() / factor < norm.vmin else "neither")      # slack: below the scale, grey
    halo = [patheffects.withStroke(linewidth=2.2, foreground="white")]
    ax.add_collection(LineCollection(_glyphs(xy, gauss, case.c_ref), colors="k", linewidths=0.9, path_effects=halo))
    handles = [plt.Line2D([], [], color="k", marker="+", ms=9, ls="none",
                          label="sigma1 direction (cross bar: sigma2 / sigma1)")]
    counts = np.bincount(gauss.state.ravel(), minlength=3)      # (in the title)
    regions = ((wrinkle.WRINKLED, "tab:red", "-", "//"), (wrinkle.SLACK, "magenta", "--", "\\\\"))
    for code, colour, style, hatch in regions:
        flags = ((gauss.state == code).sum(axis=1) > gauss.state.shape[1] / 2).reshape(ns, nc)
        if flags.any():
            ax.add_collection(PolyCollection(_quads(xy, flags), facecolors="none", edgecolors=colour, linewidths=0,
                                             hatch=hatch, alpha=0.6))
            ax.add_collection(LineCollection(_outline(xy, flags), colors=colour, linewidths=1.6, linestyles=style))
            handles.append(Patch(facecolor="white", edgecolor=colour, hatch=hatch, ls=style, lw=1.6,
                                 label=f"{wrinkle.STATE_NAMES[code]}: {flags.sum()} elements (most Gauss points)"))
    _legend_below(fig, handles)
    ax.autoscale_view()
    ax.set_title(f"{title}\nGauss points taut / wrinkled / slack: {' / '.join(map(str, counts))}", fontsize=10)
    return fig


def figure_stresses(path, case, positions, gauss, title):
    save(path, stresses_figure(case, positions, gauss, title))


def shape_figure(case, positions, title):
    """The equilibrium shape, coloured by z/c_ref with its colour bar (paper Figs. 5b, 7b)."""
    plt = pyplot()
    g = case.mesh.grid(positions) / case.c_ref
    fig = plt.figure(figsize=(7.6, 6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    surface = ax.plot_surface(g[..., 0], g[..., 1], g[..., 2], cmap="viridis", edgecolor="k", lw=0.2, alpha=0.9)
    fig.colorbar(surface, ax=ax, shrink=0.6, pad=0.1, label="z / c_ref")
    ax.set_xlabel("x / c_ref")
    ax.set_ylabel("y / c_ref")
    ax.set_zlabel("z / c_ref")
    ranges = np.ptp(g.reshape(-1, 3), axis=0)
    aspect = np.maximum(ranges, 0.3 * ranges.max())
    exaggeration = aspect[2] / max(ranges[2], 1e-12)
    ax.set_box_aspect(aspect)
    ax.locator_params(axis="z", nbins=4)
    ax.view_init(elev=25, azim=-120)
    ax.set_title(title + (f"\n(z exaggerated {exaggeration:.1f}x)" if exaggeration > 1.05 else ""), fontsize=10)
    return fig


def figure_shape(path, case, positions, title):
    save(path, shape_figure(case, positions, title))


def spanwise_figure(case, positions, dp, title, CL=None):
    """Section lift c cl / c_ref and cl against eta, each with the elliptic loading of the
    same lift (the strips' own, from the aero model's pressures; ``CL``: the aero model's
    own, named beside it) for comparison."""
    plt = pyplot()
    s = loads.spanwise(positions, case.mesh.nc, case.mesh.ns, dp, case.alpha, case.q, case.c_ref)
    shape = lambda eta: np.sqrt(np.clip(1 - (2 * eta - 1) ** 2, 0, None))  # noqa: E731
    scale = np.sum(s["ccl_cref"] * s["width"]) / np.sum(shape(s["eta"]) * s["width"])   # the same lift
    strips = np.sum(s["ccl_cref"] * s["width"]) * case.c_ref / case.S_ref
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 6.4), sharex=True, layout="constrained")
    eta = np.linspace(0, 1, 201)
    top.plot(s["eta"], s["ccl_cref"], "o-", ms=3, color="k", label="memwing (the strips' pressure force)")
    own = f" (the aero model's CL {CL:.4g})" if CL is not None else ""
    top.plot(eta, scale * shape(eta), "--", color="tab:orange",
             label=f"elliptic loading of the same lift, CL {strips:.4g}{own}")
    top.set_ylabel("c cl / c_ref")
    elliptic_cl = scale * shape(s["eta"]) * case.c_ref / np.where(s["chord"] > 0, s["chord"], np.nan)
    bottom.plot(s["eta"], s["cl"], "o-", ms=3, color="k", label="memwing")
    bottom.plot(s["eta"], elliptic_cl, "--", color="tab:orange", label="elliptic loading")
    bottom.set_ylim(min(0.0, 1.1 * s["cl"].min()), 1.3 * max(s["cl"].max(), 1e-12))
    bottom.set_ylabel("section cl")
    bottom.set_xlabel("eta (fraction of the leading edge from its first station)")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    top.set_title(title, fontsize=10)
    return fig


def figure_spanwise(path, case, positions, dp, title, CL=None):
    save(path, spanwise_figure(case, positions, dp, title, CL))


def figure_chordwise(path, case, positions, dp, stations, title):
    """Chordwise loading dp/q at span stations (paper Figs. 6a, 8a)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    xc, load = loads.chordwise(positions, case.mesh.nc, case.mesh.ns, dp, case.q, stations)
    for eta, x, p in zip(stations, xc, load):
        ax.plot(x, p, "o-", ms=3, label=f"span station {eta:.2f}")
    ax.set_xlabel("x / c (local chord)")
    ax.set_ylabel("dp / q")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    write_png(path, fig)
    plt.close(fig)


def figure_convergence(path, history, title):
    save(path, convergence_figure(history, title))


def convergence_figure(history, title):
    """The convergence path of the velocity stepping (paper Fig. 6b), with the explicit
    step sizes, the implicit phases (shaded), the rollbacks (red), the ramps taken again
    (purple) and, with mesh sequencing, where each lattice starts (green)."""
    plt = pyplot()
    n = np.arange(1, len(history) + 1)
    fig, (ax, ax_dv, ax3) = plt.subplots(3, 1, figsize=(7, 8), sharex=True, height_ratios=[2, 1, 1],
                                         layout="constrained")
    events = [(k + 1, r["event"]) for k, r in enumerate(history) if r.get("event")]
    rolled = [k for k, e in events if e.startswith("rollback")]
    ramps = [k for k, e in events if not e.startswith("rollback")]
    done = [k for k, r in enumerate(history) if not r.get("event")]
    ax.semilogy(n[done], [max(history[k]["R_U"], 1e-17) for k in done], "k-", lw=1, label="R_U (Eq. 8)")
    phase, mesh = [r["phase"] for r in history], [r.get("mesh") for r in history]
    levels = [k for k in range(1, len(mesh)) if mesh[k] != mesh[k - 1]]
    starts = [k for k in range(len(phase))
              if phase[k] == "implicit" and (k == 0 or phase[k - 1] != "implicit" or k in levels)]
    ends = sorted(ramps + [k + 0.5 for k in levels])
    for a in (ax, ax_dv, ax3):
        for k in levels:
            a.axvline(k + 0.5, color="tab:green", lw=1)
        for k in starts:       # the implicit phases shaded, up to the next ramp or level (or the end)
            end = next((j for j in ends if j > k + 1), len(history))
            a.axvspan(k + 1, end, color="0.93", lw=0)
        for k in rolled:
            a.axvline(k, color="tab:red", lw=0.6, alpha=0.7)
        for k in ramps:
            a.axvline(k, color="tab:purple", ls="--", lw=1)
    for k in starts:
        if k not in levels:      # a level's start is labelled with its mesh below
            ax.text(k + 1, ax.get_ylim()[1], " implicit", va="top", fontsize=8, color="0.4")
    for k in ([0] + levels) if levels else ():
        ax.text(k + 1, ax.get_ylim()[0], f" {mesh[k]}", va="bottom", fontsize=8, color="tab:green")
    ax.set_ylabel("R_U")
    if "CL" in history[0]:
        ax2 = ax.twinx()
        ax2.plot(n[done], [history[k]["CL"] for k in done], "tab:orange", lw=1)
        ax2.set_ylabel("CL (orange)", color="tab:orange", rotation=270, va="bottom")
        ax2.tick_params(axis="y", colors="tab:orange")
    explicit = [k for k in done if history[k]["phase"] == "explicit"]
    V = np.array([history[k]["V_inf"] for k in explicit])
    V_end = V.max(initial=0.0) or 1.0
    steps = list((V**2 - (V - [history[k]["dV"] for k in explicit]) ** 2) / V_end**2)   # the load step
    ax_dv.plot(n[explicit], steps, "k.", ms=2)
    if steps and max(steps) > 10 * min(steps):   # a log axis only where the sizes span a decade
        ax_dv.set_yscale("log")
    ax_dv.set_ylim(bottom=0 if ax_dv.get_yscale() == "linear" else None)
    ax_dv.set_ylabel("step in V^2 / V_final^2")
    ax_dv.set_title((f"{len(rolled)} rollback(s) (red)" if rolled else "no rollbacks")
                    + (f", {len(ramps)} ramp(s) again (purple)" if ramps else ""), fontsize=8, loc="right")
    for key, colour in (("n_taut", "k"), ("n_wrinkled", "tab:blue"), ("n_slack", "tab:red")):
        ax3.plot(n[done], [history[k][key] for k in done], color=colour, label=key[2:])
    ax3.set_xlabel("exchange (velocity step, then implicit iteration)")
    ax3.set_ylabel("Gauss points")
    ax3.legend(fontsize=8)
    ax.set_title(title)
    return fig


def figure_sections(path, case, positions, stations, title):
    """Membrane cross sections z(x) at span stations (paper Fig. 8b)."""
    plt = pyplot()
    g = case.mesh.grid(positions) / case.c_ref
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for eta in stations:
        j = int(round(eta * case.mesh.ns))
        ax.plot(g[j, :, 0], g[j, :, 2], "o-", ms=2.5, label=f"y/b = {j / case.mesh.ns:.2f}")
    ax.set_xlabel("x / c")
    ax.set_ylabel("z / c (not to scale)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    write_png(path, fig)
    plt.close(fig)


def figure_sweep(path, x, y, label, curves, xlabel, ylabel, title):
    """Computed points against reference curves (x, y, style, label): Figs. 4a, 4b."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for cx, cy, style, clabel in curves:
        ax.plot(cx, cy, style, label=clabel)
    ax.plot(x, y, "o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    write_png(path, fig)
    plt.close(fig)
