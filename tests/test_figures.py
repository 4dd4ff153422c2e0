"""The figures of a run, a sweep and a mesh study: each has the elements it is read by (colour
bars, outlines, the elliptic reference, legends without empty entries), labels inside the
figure and not over each other, and the glyph lattice of stresses.png is the same at any mesh."""

from __future__ import annotations

import numpy as np
import pytest

import orchestrator
from memwing import cases, loads, vortex_lattice, wrinkle
from orchestrator import polar, report, study
from orchestrator.study_points import Axis
from orchestrator.study_store import Study

plt = report.pyplot()


@pytest.fixture(scope="module")
def sail(tmp_path_factory):
    """A converged 6x6 sail through the FMUs, with its files written."""
    root = tmp_path_factory.mktemp("sail")
    result = orchestrator.run("sail", mesh=(6, 6), fmu_dir=root / "fmus")
    result.write(root / "out")
    return result, root / "out"


def colour_bars(fig) -> list:
    return [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]


def inside(fig, artist) -> bool:
    """Whether the artist's extent lies inside the figure."""
    fig.canvas.draw()
    box, frame = artist.get_window_extent(), fig.bbox
    return box.x0 >= frame.x0 - 0.5 and box.x1 <= frame.x1 + 0.5 and box.y0 >= frame.y0 - 0.5 and box.y1 <= frame.y1 + 0.5


def test_a_run_writes_every_figure(sail):
    _, out = sail
    for name in ("stresses.png", "pressure.png", "spanwise.png", "shape.png", "convergence.png",
                 "chordwise_loading.png", "sections.png"):
        assert (out / name).stat().st_size > 10_000, name


def test_stresses_colour_map_scale_outlines_and_glyphs(sail):
    result, _ = sail
    c = result.case
    fig = report.stresses_figure(c, result.positions, result.gauss, "t")
    [bar] = colour_bars(fig)
    assert "sigma1" in bar.get_ylabel() and "Pa" in bar.get_ylabel()
    ax = fig.axes[0]
    [mesh] = [a for a in ax.collections if a.get_array() is not None and a.get_array().size == c.mesh.n_panels]
    unit = {"MPa": 1e6, "kPa": 1e3, "Pa": 1.0}[bar.get_ylabel().split("[")[1].rstrip("]")]
    assert np.allclose(np.asarray(mesh.get_array()).ravel() * unit,
                       result.gauss.principal_stress[..., 0].mean(axis=1), rtol=1e-12)
    wrinkled = (result.gauss.state == wrinkle.WRINKLED).sum(axis=1) > 4
    assert wrinkled.any()                                      # the 6x6 sail has a wrinkled leech
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(t.startswith(f"wrinkled: {wrinkled.sum()} elements") for t in texts)
    assert not any(t.startswith("slack") for t in texts)        # none: no entry
    plt.close(fig)


def test_the_glyph_lattice_is_the_same_at_any_mesh():
    sites = [report._glyph_sites(cases.get("sail", nc=n, ns=n).mesh.grid()[..., :2])[0] for n in (8, 24, 64)]
    assert 40 < len(sites[0]) < 200
    for other in sites[1:]:
        assert np.array_equal(other, sites[0])


def test_outline_of_flagged_panels():
    xy = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0)), axis=-1)        # 3 x 3 panels
    one = np.zeros((3, 3), bool)
    one[1, 1] = True
    assert len(report._outline(xy, one)) == 4
    two = one.copy()
    two[1, 2] = True                                              # on the planform's edge too
    edges = report._outline(xy, two)
    assert len(edges) == 6
    length = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1).sum()
    assert length == pytest.approx(6.0)                           # the 2 x 1 block's perimeter
    assert len(report._quads(xy, two)) == 2


def test_pressure_figure_is_dp_over_q_with_a_colour_bar(sail):
    result, _ = sail
    c = result.case
    fig = report.pressure_figure(c, result.positions, result.dp, "t")
    [bar] = colour_bars(fig)
    assert bar.get_ylabel().startswith("dp / q")
    [mesh] = [a for a in fig.axes[0].collections if a.get_array() is not None]
    assert np.allclose(np.asarray(mesh.get_array()).ravel(), result.dp / c.q)
    plt.close(fig)


def test_spanwise_figure_compares_with_the_elliptic_loading_of_the_same_lift():
    """On a flat elliptic plate the lattice's section lift is the elliptic loading itself (to the
    lattice's error), and the reference carries the strips' own lift."""
    c = cases.get("elliptic", nc=8, ns=40)
    r = vortex_lattice.VortexLattice(8, 40).solve(c.mesh.nodes, c.V_final, c.alpha, c.rho, S_ref=c.S_ref, c_ref=c.c_ref)
    fig = report.spanwise_figure(c, c.mesh.nodes, r.dp, "t", r.CL)
    top, bottom = fig.axes
    assert top.get_ylabel() == "c cl / c_ref" and bottom.get_ylabel() == "section cl"
    (eta, computed), (fine, elliptic) = (line.get_data() for line in top.get_lines()[:2])
    s = loads.spanwise(c.mesh.nodes, 8, 40, r.dp, c.alpha, c.q, c.c_ref)
    assert np.array_equal(computed, s["ccl_cref"])
    reference = np.interp(eta, fine, elliptic)
    middle = (eta > 0.1) & (eta < 0.9)
    assert np.max(np.abs(computed[middle] / reference[middle] - 1)) < 0.03
    strips = np.sum(s["ccl_cref"] * s["width"]) * c.c_ref / c.S_ref
    assert f"CL {strips:.4g}" in top.get_legend().get_texts()[1].get_text()
    plt.close(fig)


def test_shape_has_a_colour_bar_and_the_convergence_labels_stay_inside(sail):
    result, _ = sail
    fig = report.shape_figure(result.case, result.positions, "t")
    [bar] = colour_bars(fig)
    assert bar.get_ylabel() == "z / c_ref"
    plt.close(fig)
    fig = report.convergence_figure(result.history, "t")
    right = next(ax for ax in fig.axes if ax.get_ylabel().startswith("CL"))
    assert inside(fig, right.yaxis.label)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts] + [ax.get_title(loc="right") for ax in fig.axes]
    assert "no rollbacks" in texts and not any(t.startswith("0 rollback") for t in texts)
    plt.close(fig)


def test_mesh_study_panels_do_not_overlap():
    meshes = [{"mesh": f"{n}x{n}", "h": 1 / n, "converged": True, "CL": 1 + 0.1 / n, "CDi": 0.1 + 0.01 / n,
               "CM_le": -0.16 - 0.01 / n} for n in (8, 12, 16, 24)]
    analysis = {k: {"order": 1.0, "extrapolated": meshes[-1][k], "gci_fine": 0.01, "gci_fine_percent": 1.0}
                for k in study.KEYS}
    fig = study.mesh_study_figure("sail", {"meshes": meshes, "richardson": analysis, "notes": []})
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [ax.get_tightbbox(renderer) for ax in fig.axes]       # each panel with its labels and title
    for a, b in zip(boxes, boxes[1:]):
        assert a.x1 <= b.x0, "panel labels overlap"
    assert all(inside(fig, ax.yaxis.label) for ax in fig.axes)
    plt.close(fig)


def fake_study(tmp_path, rows, rigid=False) -> Study:
    """A sweep over alpha whose rows are given (nothing is run)."""
    s = Study(tmp_path / "sweep", "rectangular", [Axis("flow.alpha_deg", tuple(r["alpha_deg"] for r in rows))], {},
              (3, 3), {}, rigid=rigid)
    for p, r in zip(s.points, rows):
        s.rows[p.name] = {"Pi1": 15.0, "nu": 0.5, "mesh": "3x3", "error": "", **r}
    return s


def legend_texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]


def polar_row(alpha, converged=True, failed=False, **more):
    a = np.radians(alpha)
    values = {} if failed else {"CL": 2.7 * a, "CDi": (2.7 * a) ** 2 / (2 * np.pi), "CM_le": -0.6 * a,
                                "x_cp_over_c_ref": 0.22}
    return {"alpha_deg": alpha, "converged": converged and not failed, **values, **more}


def test_polar_legends_list_only_what_is_there(tmp_path):
    good = fake_study(tmp_path / "a", [polar_row(a) for a in (2.0, 4.0, 6.0, 8.0)])
    figures = polar.polar_figures(good)
    assert set(figures) == {"CL_alpha.png", "drag_polar.png", "CM_le_alpha.png"}
    for name, fig in figures.items():
        texts = legend_texts(fig)
        assert "not converged" not in texts and "failed" not in texts, name
        assert all(t.strip() for t in texts), name                   # no empty entry
        plt.close(fig)
    assert any(t.startswith("elliptic loading, e = 1") for t in legend_texts(polar.polar_figures(good)["drag_polar.png"]))
    bad = fake_study(tmp_path / "b", [polar_row(2.0), polar_row(4.0, converged=False), polar_row(6.0, failed=True),
                                      polar_row(8.0)])
    texts = legend_texts(polar.polar_figures(bad)["CL_alpha.png"])
    assert "not converged" in texts and "failed" in texts
    plt.close("all")


def test_polar_figures_show_the_slopes_and_the_neutral_point(tmp_path):
    rows = [polar_row(a, CL_rigid=3.0 * np.radians(a), CM_le_rigid=-0.7 * np.radians(a)) for a in (2.0, 4.0, 6.0, 8.0)]
    figures = polar.polar_figures(fake_study(tmp_path, rows, rigid=True))
    lift, moment = figures["CL_alpha.png"], figures["CM_le_alpha.png"]
    assert [ax.get_ylabel() for ax in lift.axes] == ["CL", "dCL/dalpha [1/rad]"]
    slope = lift.axes[1].get_lines()
    assert np.allclose(slope[0].get_ydata(), 2.7) and np.allclose(slope[1].get_ydata(), 3.0)   # membrane, rigid
    assert "rigid plate's: 0.9 to 0.9" in lift.axes[0].get_title()
    assert "rigid plate" in legend_texts(lift)
    x_np = moment.axes[1].get_lines()[0]
    assert np.allclose(x_np.get_ydata(), 0.6 / 2.7)
    assert {"neutral point", "centre of pressure"} <= set(legend_texts(moment))
    plt.close("all")
