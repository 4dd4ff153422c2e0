"""A plain C host (tests/c_host/host.c) loads the FMUs as a non-Python master would and exits 0.

The host dlopens the FMU binaries with libpython preloaded and PYTHONPATH at this
environment's site-packages (docs/fmus.md, "What a host needs"), steps them, frees the
instances and returns from main; it never calls pythonfmu's finalizePythonInterpreter.
Before the FMUs released pythonfmu's interpreter guard from a C atexit handler, such a host
aborted at exit (exit status 134) in 2 to 10 runs in 10, depending on what it loaded and
whether it freed or unloaded. Its printed results are compared with the same FMUs
driven through fmpy in this process.
"""

from __future__ import annotations

import inspect
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from orchestrator.fmu import LoadedFMU  # noqa: E402

HOST_SOURCE = ROOT / "tests" / "c_host" / "host.c"
NC = NS = 4
STEPS = {"structure": 5, "coupled": 8}
DP = 100.0          # Pa on every panel when the structure runs alone
RUNS = 5


def libpython() -> Path | None:
    """libpython's shared library as sysconfig names it, or None (a static build)."""
    libdir = sysconfig.get_config_var("LIBDIR")
    for name in (sysconfig.get_config_var("INSTSONAME"), sysconfig.get_config_var("LDLIBRARY")):
        if libdir and name and ".so" in name and (Path(libdir) / name).is_file():
            return Path(libdir) / name
    return None


def site_packages() -> str:
    paths = dict.fromkeys(sysconfig.get_paths()[key] for key in ("purelib", "platlib"))
    return os.pathsep.join(paths)


def build_square(out: Path) -> dict[str, Path]:
    """The square's FMUs on an NC x NS lattice (build_fmus.build by name or by Case)."""
    if "nc" in inspect.signature(build_fmus.build).parameters:
        return build_fmus.build("square", NC, NS, out)
    from memwing import cases

    return build_fmus.build(cases.get("square", nc=NC, ns=NS), out)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler (gcc or cc) on PATH to build tests/c_host/host.c")
    lib = libpython()
    if lib is None:
        pytest.skip(f"no shared libpython found via sysconfig (LIBDIR = "
                    f"{sysconfig.get_config_var('LIBDIR')}, LDLIBRARY = "
                    f"{sysconfig.get_config_var('LDLIBRARY')}): a non-Python host must preload it")
    root = tmp_path_factory.mktemp("c_host")
    fmus = build_square(root / "fmus")
    dirs = {}
    for name in ("MembraneStructure", "UniformPressure"):
        dirs[name] = root / name
        with zipfile.ZipFile(fmus[name]) as archive:
            archive.extractall(dirs[name])
    host = root / "host"
    subprocess.run([compiler, "-std=c99", "-Wall", "-Wextra", "-O1", "-o", str(host),
                    str(HOST_SOURCE), "-ldl"], check=True, capture_output=True, text=True)
    env = dict(os.environ, LD_PRELOAD=str(lib), PYTHONPATH=site_packages())
    return {"host": host, "fmus": fmus, "dirs": dirs, "env": env}


def run_host(setup, what, mode):
    dirs = setup["dirs"]
    args = [str(setup["host"]), "--steps", str(STEPS[what]), "--dp", repr(DP)]
    args += {"free": [], "dlclose": ["--dlclose"], "keep": ["--keep"]}[mode]
    args.append(str(dirs["MembraneStructure"]))
    if what == "coupled":
        args.append(str(dirs["UniformPressure"]))
    return subprocess.run(args, env=setup["env"], capture_output=True, text=True, timeout=300)


def parse(stdout: str):
    residuals, z = [], {}
    for line in stdout.splitlines():
        words = line.split()
        if words[:1] == ["step"]:
            residuals.append(float(words[3]))
        elif words[:1] == ["z"]:
            z[int(words[1])] = float(words[2])
    assert stdout.rstrip().endswith("done"), stdout[-500:]
    return np.array(residuals), np.array([z[k] for k in sorted(z)])


def through_fmpy(fmus, what):
    """The host's loop with the same FMUs through fmpy: residual per step, final z."""
    structure = LoadedFMU(fmus["MembraneStructure"]).initialize()
    aero = LoadedFMU(fmus["UniformPressure"]).initialize() if what == "coupled" else None
    residuals = []
    try:
        if aero is None:
            structure.set("dp", np.full(NC * NS, DP))
        for k in range(STEPS[what]):
            if aero is not None:
                for axis in "xyz":
                    aero.set(axis, structure.get(axis))
                aero.step(float(k), 1.0)
                structure.set("dp", aero.get("dp"))
            structure.step(float(k), 1.0)
            residuals.append(float(structure.get("residual")))
        return np.array(residuals), structure.get("z").copy()
    finally:
        structure.close()
        if aero is not None:
            aero.close()


@pytest.mark.slow   # 30 host runs, about 30 s in all
@pytest.mark.parametrize("mode", ["free", "dlclose", "keep"])
@pytest.mark.parametrize("what", ["structure", "coupled"])
def test_c_host_exits_cleanly_with_the_right_results(setup, what, mode):
    """free: fmi2FreeInstance, no dlclose; dlclose: free and unload; keep: neither."""
    want_residuals, want_z = through_fmpy(setup["fmus"], what)
    assert want_z.max() > 0.01           # the membrane is loaded and has deformed
    statuses = []
    for _ in range(RUNS):
        result = run_host(setup, what, mode)
        statuses.append(result.returncode)
        assert result.returncode == 0, (statuses, result.stderr[-2000:])
        residuals, z = parse(result.stdout)
        np.testing.assert_allclose(residuals, want_residuals, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(z, want_z, rtol=1e-10, atol=1e-12)
        assert "status 3" not in result.stderr and "status 4" not in result.stderr, result.stderr
    assert statuses == [0] * RUNS


def test_release_guard_needs_mapped_binaries():
    """Python hosts are covered too (tests/test_exit_heap.py); with no binary of the FMU
    mapped under resources/../binaries nothing is registered."""
    sys.path.insert(0, str(ROOT / "fmus"))
    try:
        import memwing_fmi
    finally:
        sys.path.remove(str(ROOT / "fmus"))
    assert memwing_fmi.release_guard_at_exit(str(ROOT / "fmu-build" / "resources")) == []
