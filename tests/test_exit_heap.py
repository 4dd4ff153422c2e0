"""A Python host that drives the FMUs without memwing's orchestrator exits with a sound heap.

pythonfmu 0.7's binary releases its interpreter guard twice at exit: the C++ runtime
destroys the static std::shared_ptr, then the binary's ELF destructor calls
finalizePythonInterpreter, which assigns nullptr to it and decrements the use count in the
freed control block (valgrind: "Invalid read of size 4 ... finalizePythonInterpreter ...
_dl_fini", the block "free'd ... __run_exit_handlers"). That write lands in a glibc free
list link when the chunk sits in a bin, and the exit aborts ("corrupted double-linked
list", status 134) whenever something later takes that chunk off its list: now and then on
its own. tests/c_host/exitprobe.c, loaded last by the host, allocates every small size
from its own ELF destructor, after the FMU binaries' ones: glibc then checks the links of
the chunks it hands out and a corrupted list aborts every time (10 runs in 10 before the
FMUs released the guard in Python hosts too, memwing_fmi.release_guard_at_exit).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import build_fmus  # noqa: E402
from memwing import cases  # noqa: E402

HOST = ROOT / "tests" / "exit_host.py"
PROBE_SOURCE = ROOT / "tests" / "c_host" / "exitprobe.c"
STEPS = 5
RUNS = 3
GLIBC_MESSAGE = re.compile(r"corrupted|double free|free\(\)|malloc\(\)|malloc_consolidate")

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="glibc's heap and the ELF exit order are Linux's")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler (gcc or cc) on PATH to build tests/c_host/exitprobe.c")
    root = tmp_path_factory.mktemp("exit_heap")
    probe = root / "exitprobe.so"
    subprocess.run([compiler, "-std=c99", "-Wall", "-Wextra", "-O1", "-shared", "-fPIC",
                    "-DROUNDS=1", "-o", str(probe), str(PROBE_SOURCE)],
                   check=True, capture_output=True, text=True)
    fmus = build_fmus.build(cases.get("square", nc=4, ns=4), root / "fmus")
    return {"probe": probe, "fmus": fmus}


def run_host(setup, mode, probe=True, env=None, prefix=()):
    fmus = setup["fmus"]
    args = [*prefix, sys.executable, str(HOST), mode, str(fmus["MembraneStructure"]),
            str(fmus["UniformPressure"]), str(STEPS)]
    if probe:
        args.append(str(setup["probe"]))
    return subprocess.run(args, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, **(env or {})))


@pytest.mark.parametrize("mode", ["fmpy", "fmpy-keep-library", "fmpy-no-free", "loaded-fmu"])
def test_python_host_exits_with_a_sound_heap(setup, mode):
    for _ in range(RUNS):
        result = run_host(setup, mode)
        assert result.stdout.rstrip().endswith("done"), result.stdout[-500:] + result.stderr[-2000:]
        assert result.returncode == 0, (result.returncode, result.stderr[-2000:])
        assert not GLIBC_MESSAGE.search(result.stderr), result.stderr[-2000:]
        assert "exitprobe: heap walked cleanly" in result.stderr, result.stderr[-2000:]


@pytest.mark.slow   # about 20-40 s under valgrind
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_no_write_into_freed_memory_at_exit_under_valgrind(setup, tmp_path):
    """The direct evidence, without the probe: nothing touches a freed block at exit."""
    log = tmp_path / "valgrind.log"
    result = run_host(setup, "fmpy", probe=False, env={"PYTHONMALLOC": "malloc"},
                      prefix=("valgrind", "--undef-value-errors=no", "--num-callers=20",
                              f"--log-file={log}"))
    assert result.returncode == 0, result.stderr[-2000:]
    text = log.read_text()
    assert "finalizePythonInterpreter" not in text, text[-4000:]
    assert "free'd" not in text, text[-4000:]
