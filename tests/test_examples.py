"""The runnable examples under examples/ run as a user would run them, and every case file
there loads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from memwing import cases
from orchestrator import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_python_api_example_runs(tmp_path):
    env = dict(os.environ, MEMWING_FMU_CACHE=str(tmp_path / "fmus"))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py"), str(out)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    cl = [float(line.split("CL")[1].split()[0]) for line in lines if line.startswith("alpha")]
    assert len(cl) == 3 and 0 < cl[0] < cl[1] < cl[2]            # lift grows with alpha
    data = json.loads((out / "results.json").read_text())
    assert data["case"] == "tapered-swept-stiff" and data["converged"]
    assert (out / "manifest.json").exists() and (out / "shape.vtu").exists()


def test_every_example_case_file_loads():
    files = sorted((ROOT / "examples").glob("**/*.toml"))
    assert {f.name for f in files} >= {"sail.toml", "roach_sail.toml", "cranked_wing.toml"}
    for file in files:
        case, _ = cases.load(file)
        case.check_structure()


@pytest.mark.slow
@pytest.mark.parametrize("name, mesh", [("roach_sail", "8x8"), ("cranked_wing", "6x10")])
def test_the_examples_given_by_sections_run_from_the_command(tmp_path, name, mesh):
    out = tmp_path / "out"
    assert cli.main(["run", str(ROOT / "examples" / "wings" / f"{name}.toml"), "--mesh", mesh,
                     "--out", str(out), "--fmu-dir", str(tmp_path / "fmus")]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["converged"] and data["CL"] > 0
