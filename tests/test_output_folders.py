"""Nothing of the user's is lost: what --out may replace, the lock every writer holds, the
current folder, case names in paths, and the leftovers of killed runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import orchestrator
from memwing import cases
from orchestrator import cli, result_set
from orchestrator.fmu_cache import build_or_reuse
from orchestrator.result_set import FolderLock, ResultSet, remove_stale
from orchestrator.study_points import format_value, product, Axis

RIGID = ["run", "rectangular", "--mesh", "3x3", "--set", "analysis=rigid"]     # a run of a second


@pytest.fixture(scope="module")
def fmu_root(tmp_path_factory):
    return tmp_path_factory.mktemp("fmus")


def users_folder(root: Path) -> Path:
    (root / "sub").mkdir(parents=True)
    (root / "thesis.tex").write_text("x")
    (root / "sub" / "data.csv").write_text("1,2")
    return root


def test_out_refuses_a_folder_that_holds_the_users_files(tmp_path, fmu_root, capsys):
    folder = users_folder(tmp_path / "userdata")
    assert cli.main([*RIGID, "--out", str(folder), "--fmu-dir", str(fmu_root)]) == 2
    err = capsys.readouterr().err
    assert "holds files that are not a memwing result set (sub, thesis.tex)" in err and "--force" in err
    assert (folder / "thesis.tex").read_text() == "x" and (folder / "sub" / "data.csv").exists()
    assert not list(fmu_root.iterdir())                      # refused before anything was built
    result = orchestrator.run("rectangular", mesh=(3, 3), overrides={"analysis": "rigid"}, fmu_dir=fmu_root)
    with pytest.raises(ValueError, match="not a memwing result set"):
        result.write(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["sub", "thesis.tex"]
    # a result set with a file of the user's added is not memwing's alone either
    done = tmp_path / "done"
    result.write(done)
    (done / "notes.txt").write_text("mine")
    assert cli.main([*RIGID, "--out", str(done), "--fmu-dir", str(fmu_root)]) == 2
    assert "(notes.txt)" in capsys.readouterr().err and (done / "notes.txt").exists()
    # --force replaces it
    assert cli.main([*RIGID, "--out", str(folder), "--fmu-dir", str(fmu_root), "--force"]) == 0
    assert (folder / "results.json").exists() and not (folder / "thesis.tex").exists()


def test_out_may_be_new_empty_or_a_result_set(tmp_path, fmu_root):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main([*RIGID, "--out", str(empty), "--fmu-dir", str(fmu_root)]) == 0
    first = (empty / "manifest.json").read_text()
    assert cli.main([*RIGID, "--out", str(empty), "--fmu-dir", str(fmu_root)]) == 0   # memwing's: replaced
    assert (empty / "manifest.json").read_text() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]        # no staging, no lock left


def test_no_run_writes_into_a_folder_another_writer_holds(tmp_path, fmu_root, capsys):
    from orchestrator.study_store import Study

    study = Study(tmp_path / "sweep", "rectangular", [Axis("flow.alpha_deg", (4.0, 8.0))], {}, (3, 3), {},
                  fmu_dir=fmu_root)
    study.open()
    try:
        assert cli.main([*RIGID, "--out", str(tmp_path / "sweep"), "--fmu-dir", str(fmu_root)]) == 2
        assert "not a memwing result set (.sweep-token, points, sweep.json)" in capsys.readouterr().err
        assert cli.main([*RIGID, "--out", str(tmp_path / "sweep"), "--fmu-dir", str(fmu_root), "--force"]) == 2
        assert "another memwing run or study is writing into" in capsys.readouterr().err
        assert (tmp_path / "sweep" / "sweep.json").exists()
        with pytest.raises(ValueError, match="another memwing run or study"):
            ResultSet(tmp_path / "sweep", force=True)
    finally:
        study.close()
    # without the study the sweep's folder is still not a result set
    assert cli.main([*RIGID, "--out", str(tmp_path / "sweep"), "--fmu-dir", str(fmu_root)]) == 2
    assert "not a memwing result set" in capsys.readouterr().err
    # two result sets into one folder: the second waits for nobody, it is refused
    lock = FolderLock(tmp_path / "busy")
    try:
        with pytest.raises(ValueError, match="another memwing run or study"):
            ResultSet(tmp_path / "busy")
    finally:
        lock.release()
    ResultSet(tmp_path / "busy").discard()
    assert not (tmp_path / ".busy.lock").exists()


@pytest.mark.parametrize("out", ["../inner", ".", "", "..", "../.."])
def test_out_at_the_current_folder_or_a_parent_is_refused_before_computing(tmp_path, fmu_root, monkeypatch,
                                                                          capsys, out):
    inner = users_folder(tmp_path / "dot" / "inner")
    monkeypatch.chdir(inner)
    assert cli.main([*RIGID, "--out", out, "--fmu-dir", str(fmu_root), "--force"]) == 2
    assert "is the current folder or contains it" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "dot").iterdir()) == ["inner"]
    assert sorted(p.name for p in inner.iterdir()) == ["sub", "thesis.tex"]


@pytest.mark.parametrize("name", ["/an/absolute/path", "../../escape", "..", "a b/c"])
def test_a_case_name_stays_under_results(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    case = cases.get("rectangular", nc=3, ns=3)
    import dataclasses

    out = cli.default_out(dataclasses.replace(case, name=name))
    assert out.parent == Path("results") and "/" not in out.name and not out.name.startswith(".")
    assert result_set.inside(tmp_path / "results", tmp_path / out)


def test_the_default_folder_names_an_aero_model_of_ones_own(fmu_root):
    case = cases.get("rectangular", nc=3, ns=3)
    aero = build_or_reuse(case, fmu_root)["UniformPressure"]
    assert cli.default_out(case) == Path("results/rectangular-3x3")
    assert cli.default_out(case, aero) == Path("results/rectangular-3x3-UniformPressure")


def test_point_folders_keep_the_sign_of_a_value():
    assert format_value(-4.0) == "-4" and format_value(4.0) == "4" and format_value([1, 2]) == "1_2"
    names = [name for name, _, _ in product([Axis("flow.alpha_deg", (-4.0, -2.0, 0.0, 2.0, 4.0))])]
    assert names == ["alpha_deg=-4", "alpha_deg=-2", "alpha_deg=0", "alpha_deg=2", "alpha_deg=4"]


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_leftovers_of_dead_processes_are_removed_and_those_of_live_ones_kept(tmp_path, fmu_root):
    host, dead = result_set.owner().rsplit("-", 1)[0], dead_pid()
    stale = [tmp_path / f".out.{host}-{dead}.abcdefgh.part", tmp_path / f".out.{host}-{dead}.abcdefgh.old"]
    for p in stale:
        p.mkdir()
    file = tmp_path / f".results.json.{host}-{dead}.abcd_fgh.part"
    file.write_text("{")
    live = tmp_path / f".out.{host}-{os.getpid()}.abcdefgh.part"
    other_host = tmp_path / f".out.elsewhere-{dead}.abcdefgh.part"
    live.mkdir()
    other_host.mkdir()
    ResultSet(tmp_path / "out").discard()
    assert not any(p.exists() for p in stale) and file.exists() and live.exists() and other_host.exists()
    assert remove_stale(tmp_path) == [file]
    # the FMU cache: a build that was killed
    killed = fmu_root / f".square-3x3-0123456789ab.{host}-{dead}.abcdefgh.part"
    killed.mkdir()
    build_or_reuse(cases.get("square", nc=3, ns=3), fmu_root)
    assert not killed.exists()


def test_an_fmu_that_cannot_be_extracted_leaves_nothing(tmp_path, fmu_root, monkeypatch):
    import fmpy
    import tempfile

    from orchestrator import fmu as driver

    path = build_or_reuse(cases.get("square", nc=3, ns=3), fmu_root)["UniformPressure"]
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    def full_disk(filename, unzipdir=None, include=None):
        (Path(unzipdir) / "modelDescription.xml").write_text("<half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fmpy, "extract", full_disk)
    with pytest.raises(driver.FMULoadError, match="cannot extract the FMU .* No space left on device"):
        driver.LoadedFMU(path)
    assert list(tmp_path.iterdir()) == []


def test_a_killed_run_leaves_its_staging_folder_to_the_next_run(tmp_path, fmu_root):
    out = tmp_path / "sail"
    command = [sys.executable, "-m", "orchestrator.cli", "run", "sail", "--mesh", "8x8", "--n-steps", "4000",
               "--out", str(out), "--fmu-dir", str(fmu_root)]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    for line in proc.stderr:
        if "explicit" in line:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = [p.name for p in tmp_path.iterdir() if p.name.startswith(".sail.")]
    assert any(name.endswith(".part") for name in left)
    assert cli.main(["run", "sail", "--mesh", "4x4", "--out", str(out), "--fmu-dir", str(fmu_root)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sail"]


@pytest.mark.slow
def test_sigterm_to_a_sweeps_process_group_lists_only_finished_points(tmp_path, fmu_root):
    """The terminal's or a batch system's SIGTERM reaches the workers too: the point they were
    computing is not listed as failed, and the next run of the command computes it."""
    import csv

    out = tmp_path / "polar"
    command = [sys.executable, "-m", "orchestrator.cli", "sweep", "rectangular", "--mesh", "6x6", "--n-steps", "60",
               "--alpha", "4:20:4", "--workers", "2", "--out", str(out), "--fmu-dir", str(fmu_root)]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=tmp_path)
    for line in proc.stderr:
        if line.startswith("[1/"):
            break
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=120)
    rows = list(csv.DictReader((out / "polar.csv").open()))
    assert rows and all(r["converged"] == "True" and not r["error"] for r in rows)
    assert subprocess.run(command, capture_output=True, cwd=tmp_path).returncode == 0
    assert not [p for p in (out / "points").iterdir() if p.name.startswith(".")]
