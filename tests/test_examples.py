"""The runnable examples under examples/ run as a user would run them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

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
