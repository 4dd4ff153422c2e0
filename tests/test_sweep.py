"""memwing sweep and memwing study mesh on Dask: the points equal single runs, a second run
computes only what is missing or failed, failures are rows, bad input is exit 2, Ctrl-C keeps
the finished points, the mesh study reports the observed order and the GCI."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import orchestrator
from orchestrator import cli, cluster as dask_cluster, polar as polar_tables, study_points, study_store, values, version

ROOT = Path(__file__).resolve().parents[1]
MESH = ["--mesh", "6x6"]
STEPS = ["--n-steps", "60"]
KEYS = ("CL", "CDi", "CM_le")


@pytest.fixture(scope="module")
def fmu_root(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


@pytest.fixture(scope="module")
def cluster():
    """A Dask cluster of two worker processes, as `dask scheduler` and `dask worker --nthreads 1
    --preload orchestrator.dask_worker` give (docs/studies.md)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                         preload=["orchestrator.dask_worker"])
    yield c
    c.close()


def status(argv) -> int:
    """memwing's exit status for ``argv``, argparse's errors included."""
    try:
        return cli.main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code


def polar(out) -> list[dict]:
    with open(out / "polar.csv") as f:
        return list(csv.DictReader(f))


def by_alpha(rows) -> dict:
    return {float(r["alpha_deg"]): r for r in rows}


def test_points_on_a_dask_cluster_equal_single_runs(cluster, fmu_root, tmp_path):
    out = tmp_path / "polar"
    assert status(["sweep", "rectangular", *MESH, "--alpha", "4:12:4", *STEPS, "--out", out,
                   "--fmu-dir", fmu_root, "--scheduler", cluster.scheduler_address]) == 0
    rows = polar(out)
    assert [float(r["alpha_deg"]) for r in rows] == [4.0, 8.0, 12.0]
    assert all(r["converged"] == "True" and r["error"] == "" and r["reused"] == "False" for r in rows)
    polar_json = json.loads((out / "polar.json").read_text())
    assert {k: polar_json[k] for k in ("memwing_version", "git_revision", "git_dirty")} == version.provenance()
    table = polar_json["points"]
    for row, entry in zip(rows, table):
        folder = out / row["folder"]
        results = json.loads((folder / "results.json").read_text())
        assert json.loads((folder / "manifest.json").read_text())["run_id"] == results["run_id"] == row["run_id"]
        single = orchestrator.run("rectangular", mesh=(6, 6), overrides={"alpha_deg": float(row["alpha_deg"])},
                             n_steps=60, fmu_dir=fmu_root)
        for key in KEYS:
            assert abs(float(row[key]) - getattr(single, key)) <= 1e-10, (row["alpha_deg"], key)
            assert abs(entry[key] - getattr(single, key)) <= 1e-10
    # and the command's own single run
    assert status(["run", "rectangular", *MESH, "--alpha", "8", *STEPS, "--out", tmp_path / "single",
                   "--fmu-dir", fmu_root]) == 0
    single = json.loads((tmp_path / "single" / "results.json").read_text())
    for key in KEYS:
        assert abs(float(by_alpha(rows)[8.0][key]) - single[key]) <= 1e-10
    for figure in ("CL_alpha.png", "drag_polar.png", "CM_le_alpha.png"):
        assert (out / figure).stat().st_size > 1000


def test_a_second_run_computes_only_what_is_missing_or_failed(cluster, fmu_root, tmp_path, capsys):
    out = tmp_path / "polar"
    common = ["sweep", "rectangular", *MESH, *STEPS, "--out", out, "--fmu-dir", fmu_root,
              "--scheduler", cluster.scheduler_address]
    assert status([*common, "--alpha", "4,8"]) == 0              # "interrupted" after two points
    first = by_alpha(polar(out))
    stamp = (out / "points" / "alpha_deg=4" / "manifest.json").stat().st_mtime_ns
    # a point whose result set is incomplete counts as missing
    (out / "points" / "alpha_deg=8" / "manifest.json").unlink()
    capsys.readouterr()
    assert status([*common, "--alpha", "4:12:4"]) == 0
    assert "3 points, 1 done before, 2 to compute" in capsys.readouterr().err
    second = by_alpha(polar(out))
    assert second[4.0]["run_id"] == first[4.0]["run_id"] and second[4.0]["reused"] == "True"
    assert (out / "points" / "alpha_deg=4" / "manifest.json").stat().st_mtime_ns == stamp
    assert second[8.0]["run_id"] != first[8.0]["run_id"] and second[8.0]["reused"] == "False"
    assert second[12.0]["reused"] == "False"
    assert second[8.0]["CL"] == first[8.0]["CL"]
    # the same command again computes nothing
    assert status([*common, "--alpha", "4:12:4"]) == 0
    assert {a: r["run_id"] for a, r in by_alpha(polar(out)).items()} == {a: r["run_id"] for a, r in second.items()}
    assert all(r["reused"] == "True" for r in polar(out))
    # other options into the same folder are refused, naming what differs
    capsys.readouterr()
    assert status([*common[:-6], "--n-steps", "70", *common[-6:], "--alpha", "4:12:4"]) == 2
    err = capsys.readouterr().err
    assert "holds a sweep of another case or other options" in err and "n_steps: 60 there, 70 here" in err
    assert status([*common, "--alpha", "4:12:4", "--set", "E=2e9"]) == 2
    # nor into a folder of other files
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "results.json").write_text("{}")
    assert status([*common[:-6], "--out", tmp_path / "other", *common[-4:], "--alpha", "4"]) == 2
    assert "holds other files (results.json) and no sweep.json" in capsys.readouterr().err


def _crash_at_alpha_8(task):
    """A task that kills its worker process at alpha = 8 (as a segfault in an FMU would)."""
    if task["name"] == "alpha_deg=8":
        os._exit(7)
    from orchestrator.study_points import solve_point

    return solve_point(task)


def test_a_failing_point_is_recorded_and_the_others_finish(cluster, fmu_root, tmp_path, capsys):
    out = tmp_path / "bad"
    assert status(["sweep", "rectangular", *MESH, *STEPS, "--alpha", "8,95", "--set", "E=1e9,-1", "--out", out,
                   "--fmu-dir", fmu_root, "--scheduler", cluster.scheduler_address]) == 3
    rows = {(r["alpha_deg"], r["E"]): r for r in polar(out)}
    assert set(rows) == {("8.0", "1000000000.0"), ("8.0", "-1"), ("95.0", "1000000000.0"), ("95.0", "-1")}
    assert rows["8.0", "1000000000.0"]["converged"] == "True"
    assert "below 90 degrees" in rows["95.0", "1000000000.0"]["error"]
    assert "E" in rows["8.0", "-1"]["error"] and rows["8.0", "-1"]["converged"] == "False"
    assert "3 of 4 points did not converge or failed" in capsys.readouterr().err
    # a point that does not converge: its folder is written, its row says why
    out = tmp_path / "short"
    assert status(["sweep", "rectangular", *MESH, *STEPS, "--alpha", "8", "--max-iterations", "1", "--out", out,
                   "--fmu-dir", fmu_root, "--scheduler", cluster.scheduler_address]) == 3
    [row] = polar(out)
    assert row["converged"] == "False" and row["error"].startswith("not converged")
    assert json.loads((out / row["folder"] / "results.json").read_text())["converged"] is False
    # a worker process that dies is a failed point; the others finish
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    study = study_store.Study(tmp_path / "crash", "rectangular", [study_points.Axis("flow.alpha_deg", (4.0, 8.0, 12.0))], {},
                        (6, 6), {"n_steps": 60}, fmu_dir=fmu_root)
    study.open()
    try:
        counts = study.run(scheduler=cluster.scheduler_address, refresh=polar_tables.write_polar,
                           tasks=(_crash_at_alpha_8, study_points.write_point))
    finally:
        study.close()
    rows = by_alpha(polar(tmp_path / "crash"))
    assert counts == {"reused": 0, "computed": 3, "failed": 1}
    assert "worker process running it died" in rows[8.0]["error"]
    assert rows[4.0]["converged"] == rows[12.0]["converged"] == "True"


@pytest.mark.parametrize("options, message", [
    (["--alpha", "0:10:0"], "must not be zero"),
    (["--alpha", "10:0:2"], "leads away from 0"),
    (["--alpha", "0:x:2"], "'0:x:2' is not a number"),
    (["--alpha", "0:10"], "is not a range"),
    (["--alpha", "1,,2"], "has an empty value"),
    (["--Pi1", "nan"], "not a finite number"),
    ([], "nothing to sweep"),
    (["--alpha", "1,2", "--set", "alpha_deg=3"], "flow.alpha_deg is given twice"),
    (["--alpha", "1,2", "--set", "nosuch=1,2"], "unknown parameter 'nosuch'"),
    (["--alpha", "1,2", "--set", "flow.nosuch=1,2"], "no point of the sweep is valid"),
    (["--alpha", "1,2", "--tol", "2"], "tol must lie in (0, 1)"),
    (["--alpha", "1,2", "--workers", "0"], "--workers must be a positive integer"),
])
def test_bad_input_is_exit_2_with_a_clear_message(options, message, tmp_path, capsys):
    assert status(["sweep", "rectangular", *MESH, *options, "--out", tmp_path / "x"]) == 2
    assert message in capsys.readouterr().err


def test_values_and_point_names():
    assert values.parse_values("0:1:0.1", numeric=True)[3] == 0.3
    assert values.parse_values("0:30:7", numeric=True) == [0, 7, 14, 21, 28]
    assert values.parse_values("4:20:4,2,4", numeric=True) == [4, 8, 12, 16, 20, 2]
    assert values.parse_values("10:-10:-10", numeric=True) == [10, 0, -10]
    assert values.parse_values('"cosine",uniform,[1,2]', numeric=False) == ["cosine", "uniform", [1, 2]]
    assert values.parse_set("spanwise=cosine,uniform") == ("mesh.spanwise", ["cosine", "uniform"])
    axes = [study_points.Axis("flow.alpha_deg", (4.0, 12.5)), study_points.Axis("material.E", (1e9,))]
    assert [name for name, _, _ in study_points.product(axes)] == ["alpha_deg=4_E=1000000000", "alpha_deg=12.5_E=1000000000"]


def test_mesh_study_prints_the_order_and_the_gci(cluster, fmu_root, tmp_path, capsys):
    out = tmp_path / "meshes"
    assert status(["study", "mesh", "rectangular", "--meshes", "4x4,6x6,8x8", *STEPS, "--out", out,
                   "--fmu-dir", fmu_root, "--scheduler", cluster.scheduler_address]) == 0
    printed = capsys.readouterr().out
    for text in ("h = 1/sqrt(nc*ns)", "observed order p", "Richardson (h -> 0)", "GCI fine [%]", "4x4", "8x8"):
        assert text in printed
    data = json.loads((out / "mesh_study.json").read_text())
    assert data["memwing_version"] == version.version()
    assert [m["mesh"] for m in data["meshes"]] == ["4x4", "6x6", "8x8"]
    for key in KEYS:
        e = data["richardson"][key]
        assert e["order"] > 0 and e["gci_fine"] >= 0
        assert e["extrapolated"] == pytest.approx(data["meshes"][-1][key], rel=0.2)
    with open(out / "mesh_study.csv") as f:
        labels = [r["mesh"] for r in csv.DictReader(f)]
    assert labels == ["4x4", "6x6", "8x8", "richardson", "observed_order", "gci_fine"]
    assert (out / "mesh_study.png").stat().st_size > 1000


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_points_and_a_second_run_computes_the_rest(fmu_root, tmp_path):
    """The whole command on its own local cluster: Ctrl-C to its process group after the first
    point, exit 130, polar.csv consistent; the same command again computes only the rest, and
    its worker processes exit cleanly (status 0, pythonfmu binaries loaded in them)."""
    out = tmp_path / "polar"
    argv = ["sweep", "rectangular", *MESH, *STEPS, "--alpha", "2:12:2", "--workers", "2", "--out", str(out),
            "--fmu-dir", str(fmu_root)]
    code = "import sys; from orchestrator.cli import entry; sys.exit(entry())"
    process = subprocess.Popen([sys.executable, "-c", code, *argv], cwd=tmp_path, start_new_session=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and process.poll() is None:
        if (out / "polar.csv").exists() and len(polar(out)) >= 1:
            break
        time.sleep(0.2)
    assert process.poll() is None, process.communicate()
    os.killpg(process.pid, signal.SIGINT)                 # what the terminal's Ctrl-C does
    t0 = time.monotonic()
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert time.monotonic() - t0 < 30                     # no hang at shutdown
    assert "interrupted" in stderr and "run the same command again" in stderr
    done = polar(out)
    assert 1 <= len(done) < 6
    state = json.loads((out / "sweep.json").read_text())
    for row in done:
        assert json.loads((out / row["folder"] / "manifest.json").read_text())["run_id"] == row["run_id"]
        assert state["points"][row["folder"].split("/")[1]]["run_id"] == row["run_id"]
    assert status(argv) == 0
    assert dask_cluster.WORKER_EXITCODES and all(c == 0 for c in dask_cluster.WORKER_EXITCODES)
    again = {r["alpha_deg"]: r for r in polar(out)}
    assert len(again) == 6
    for row in done:
        assert again[row["alpha_deg"]]["run_id"] == row["run_id"] and again[row["alpha_deg"]]["reused"] == "True"
    assert sum(r["reused"] == "False" for r in again.values()) == 6 - len(done)
    assert not [p for p in (out / "points").iterdir() if p.name.startswith(".")]   # no staging folder left


def test_a_sweep_over_alpha_reports_the_slopes_and_with_rigid_the_plate_and_the_gain(cluster, fmu_root, tmp_path):
    """polar.csv's CL_alpha, CM_alpha, x_np by central differences; --rigid's plate is the
    library lattice's on the same nodes, its slope the lattice's linear value but for the
    O(alpha^2) of its free-stream wake; the gain CL_alpha / CL_alpha_rigid."""
    import math

    from memwing import cases, vortex_lattice
    from orchestrator import derived

    out = tmp_path / "rigid"
    argv = ["sweep", "rectangular", *MESH, "--alpha", "2:10:2", "--rigid", *STEPS, "--out", out, "--fmu-dir", fmu_root,
            "--scheduler", cluster.scheduler_address]
    assert status(argv) == 0
    rows = polar(out)
    for name in ("span_efficiency", "x_cp_over_c_ref", "CL_alpha", "CM_alpha", "x_np_over_c_ref", "CL_rigid",
                 "CM_le_rigid", "CL_alpha_rigid", "CL_alpha_gain"):
        assert name in rows[0], name
    alpha = np.array([float(r["alpha_deg"]) for r in rows])
    value = lambda key: np.array([float(r[key]) if r[key] else np.nan for r in rows])  # noqa: E731
    assert rows[0]["CL_alpha"] == rows[-1]["CL_alpha"] == "" and all(r["CL_alpha"] for r in rows[1:-1])
    assert np.allclose(value("CL_alpha")[1:-1], derived.slopes(alpha, value("CL"))[1:-1], rtol=1e-12)
    assert np.allclose(value("x_np_over_c_ref")[1:-1], -(value("CM_alpha") / value("CL_alpha"))[1:-1], rtol=1e-12)
    case = cases.get("rectangular", nc=6, ns=6)
    lattice = vortex_lattice.VortexLattice(6, 6)
    library = [lattice.solve(case.mesh.nodes, 10.0, math.radians(a), S_ref=case.S_ref, c_ref=case.c_ref) for a in alpha]
    assert np.allclose(value("CL_rigid"), [r.CL for r in library], rtol=1e-10)
    assert np.allclose(value("CM_le_rigid"), [r.CM_le for r in library], rtol=1e-10)
    slope = value("CL_alpha_rigid")[1:-1]
    assert np.allclose(slope, derived.slopes(alpha, [r.CL for r in library])[1:-1], rtol=1e-9)
    linear = lattice.solve(case.mesh.nodes, 10.0, 1e-4, S_ref=case.S_ref, c_ref=case.c_ref).CL / 1e-4
    assert np.all(np.abs(slope / linear - 1) < 0.005), (slope, linear)
    assert np.allclose(value("CL_alpha_gain")[1:-1], value("CL_alpha")[1:-1] / slope, rtol=1e-12)
    table = json.loads((out / "polar.json").read_text())
    assert table["points"][2]["CL_alpha_gain"] == pytest.approx(float(rows[2]["CL_alpha_gain"]), rel=1e-12)
    assert json.loads((out / "points" / "alpha_deg=4" / "results.json").read_text())["rigid"]["CL"] == \
        pytest.approx(float(rows[1]["CL_rigid"]), rel=1e-15)
    # again: every point reused, its rigid plate with it
    assert status(argv) == 0
    again = polar(out)
    assert all(r["reused"] == "True" for r in again) and [r["CL_alpha_rigid"] for r in again] == \
        [r["CL_alpha_rigid"] for r in rows]


def test_the_neutral_point_of_a_rigid_plate_sweep_against_aerosandbox(cluster, fmu_root, tmp_path):
    """`memwing sweep rectangular --set analysis=rigid`: the VortexLattice FMU (legs along the
    free stream) against AeroSandbox's lattice on the same nodes (legs along +x), within 1 %."""
    from test_derived import aerosandbox_plate

    from orchestrator import derived

    alphas = [2.0, 4.0, 6.0, 8.0, 10.0]
    CL, Cm = aerosandbox_plate(alphas, 6, 6)
    out = tmp_path / "plate"
    assert status(["sweep", "rectangular", *MESH, "--alpha", "2:10:2", "--set", "analysis=rigid", "--out", out,
                   "--fmu-dir", fmu_root, "--scheduler", cluster.scheduler_address]) == 0
    ours = [float(r["x_np_over_c_ref"]) for r in polar(out)[1:-1]]
    theirs = derived.polar_slopes(alphas, CL, Cm)["x_np_over_c_ref"][1:-1]
    assert np.all(np.abs(np.array(ours) / theirs - 1) < 0.01), (ours, theirs)
