"""A failing aero FMU never takes its host down: memwing's run and check-aero answer an FMU
that raises, exits, discards, returns NaN with fmi2OK or fails to initialize with a
one-line reason and a documented exit status; an instance after fmi2Fatal or after close
is never called again but to free it."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrator.fmu import FMUStepError, FMUUnusable, LoadedFMU

ROOT = Path(__file__).resolve().parents[1]
TEMPLATE = (ROOT / "tests" / "fmus_hostile" / "hostile_aero.py").read_text()


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """mode -> the FMU file of a HostileAero that misbehaves so (module hostile_MODE)."""
    from orchestrator.fmu import installed_pythonfmu

    builder = installed_pythonfmu().builder.FmuBuilder
    root = tmp_path_factory.mktemp("hostile")
    built = {}
    for mode in ("ok", "raise", "exit", "discard", "nan", "raise-init", "raise-state", "block"):
        script = root / f"hostile_{mode.replace('-', '_')}.py"
        script.write_text(TEMPLATE.replace('MODE = "ok"', f'MODE = "{mode}"'))
        built[mode] = Path(builder.build_FMU(script, dest=root / mode, canGetAndSetFMUstate=True,
                                             canSerializeFMUstate=True))
    return built


def memwing(*args, cwd):
    return subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.mark.parametrize("mode, reason", [
    ("raise", "failed for good at pseudo-time 0 (fmi2Fatal: it cannot be stepped, restored or asked again)"),
    ("exit", "failed for good at pseudo-time 0 (fmi2Fatal"),
    ("discard", "fails even at 0.00049 of the first step size"),
    ("nan", "HostileAero answered its step at pseudo-time 0 with 4 non-finite dp of 4"),
    ("raise-init", "HostileAero"),
    ("raise-state", "HostileAero"),
])
def test_memwing_run_survives_a_failing_aero_fmu(hostile, tmp_path, mode, reason):
    run = memwing("run", "rectangular", "--mesh", "2x2", "--aero", hostile[mode], "--out", tmp_path / "out",
                  "--fmu-dir", tmp_path / "fmus", cwd=tmp_path)
    assert run.returncode == 1, (run.returncode, run.stderr[-2000:])
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("memwing: ") and reason in last and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("mode", ["raise", "exit", "raise-init", "raise-state"])
def test_check_aero_survives_a_failing_aero_fmu(hostile, tmp_path, mode):
    check = memwing("check-aero", hostile[mode], cwd=tmp_path)
    assert check.returncode == 1, (check.returncode, check.stderr[-2000:], check.stdout[-2000:])
    assert "Traceback" not in check.stderr + check.stdout
    assert "checks failed" in check.stdout


def test_an_instance_after_fatal_or_close_is_never_called_again(hostile):
    fmu = LoadedFMU(hostile["raise"]).initialize()
    state = fmu.get_state()
    with pytest.raises(FMUStepError) as failed:
        fmu.step(0.0, 1.0)
    assert failed.value.fatal and "RuntimeError('boom')" in str(failed.value)
    for call in (lambda: fmu.step(1.0, 1.0), lambda: fmu.set_state(state), lambda: fmu.get("dp"),
                 lambda: fmu.set("V_inf", 3.0), lambda: fmu.get_integer("nc")):
        with pytest.raises(FMUUnusable, match="returned fmi2Fatal in fmi2DoStep"):
            call()
    fmu.free_state(state)              # nothing: its states went with it
    fmu.close()                        # nothing is called (freeing it corrupted the interpreter)
    fmu.close()                        # twice is nothing too
    import gc

    for _ in range(50):                # a garbage collection then crashed the process
        junk = [[{} for _ in range(50)] for _ in range(50)]
        gc.collect()
    del junk
    with pytest.raises(FMUUnusable, match="is closed"):
        fmu.get("dp")
    ok = LoadedFMU(hostile["ok"]).initialize()
    ok.close()
    with pytest.raises(FMUUnusable, match="HostileAero FMU instance is closed: fmi2GetReal is not allowed"):
        ok.get("dp")


def test_garbage_state_bytes_are_refused_and_the_host_exits_cleanly(tmp_path):
    """fmi2DeSerializeFMUstate of bytes that are no state (empty, garbage, another FMU's
    numpy archive): the state is refused when set, and the process exits with status 0."""
    code = f"""
import io, sys
import numpy as np
sys.path.insert(0, {str(ROOT)!r})
import build_fmus
from memwing import cases
from orchestrator.fmu import LoadedFMU
fmus = build_fmus.build(cases.get("square", nc=2, ns=2), {str(tmp_path)!r}, models=("UniformPressure",))
A = LoadedFMU(fmus["UniformPressure"]).initialize()
other = io.BytesIO(); np.savez(other, x=np.zeros(3))
for blob in (b"", b"garbage" * 10, other.getvalue()):
    state = A.fmu.deSerializeFMUstate(blob)
    A.set_state(state)
    A.free_state(state)
A.step(0.0, 1.0)
print("refused", sum("refused an FMU state of unreadable bytes" in text for _, text in A.messages))
A.close()
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    assert run.stdout.strip().endswith("refused 3"), run.stdout + run.stderr


def test_an_fmu_call_that_does_not_return_ends_the_run_at_its_time_limit(hostile, tmp_path):
    t0 = time.perf_counter()
    run = memwing("run", "rectangular", "--mesh", "2x2", "--aero", hostile["block"], "--out", tmp_path / "out",
                  "--fmu-dir", tmp_path / "fmus", "--fmu-time-limit", "2", cwd=tmp_path)
    assert run.returncode == 1 and time.perf_counter() - t0 < 60, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1] == ("memwing: HostileAero's fmi2DoStep has not returned in 2 s "
                                                  "(the fmu_time_limit option): stopped")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fmus"]      # no result, no staging folder, no lock


@pytest.mark.parametrize("signals", [[signal.SIGTERM], [signal.SIGINT, signal.SIGINT]])
def test_a_signal_ends_a_run_whose_fmu_blocks(hostile, tmp_path, signals):
    command = [sys.executable, "-m", "orchestrator.cli", "run", "rectangular", "--mesh", "2x2", "--aero",
               str(hostile["block"]), "--out", str(tmp_path / "out"), "--fmu-dir", str(tmp_path / "fmus")]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    time.sleep(6.0)                       # loaded, and inside the aero FMU's first step
    t0 = time.perf_counter()
    for sig in signals:
        proc.send_signal(sig)
        time.sleep(0.05)
    status = proc.wait(timeout=30)
    assert status == 128 + signals[0] and time.perf_counter() - t0 < 10
    assert "memwing: interrupted" in proc.stderr.read()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fmus"]
