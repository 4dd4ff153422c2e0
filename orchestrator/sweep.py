"""Studies on Dask: parameter sweeps (polars) and mesh-convergence studies, resumable.

    memwing sweep rectangular --mesh 12x12 --alpha 0:20:4 --Pi1 8,17 --out results/polar
    memwing study mesh sail --meshes 12x12,24x24,48x48

A study is a list of points, each one case (the Cartesian product of the values given) run
as a whole ``memwing run`` would (:func:`orchestrator.api.run_case`) by a Dask task in a
worker process, which builds or reuses the case's FMUs there (``build_or_reuse`` is safe
between processes) and publishes the point's result folder whole (``Result.write``) under
``DIR/points/NAME``. The client keeps ``DIR/sweep.json`` (what the points are: the case
and options, and the run id of every point computed) and refreshes the tables as points
finish. Running the same command again reuses every point whose folder holds a complete
converged result set of the same case, options and source version, and computes the rest.
A point that fails (bad input, a coupling that fails, an FMU error, a worker that dies) is
a row with its error; it never stops the others. docs/studies.md is the manual.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import itertools
import json
import math
import os
import queue
import re
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

from memwing import cases

from . import api, interrupt, report

SHORT_NAMES = {dotted: short for short, dotted in cases.SHORT_KEYS.items()}
AXIS_FLAGS = {"alpha": "flow.alpha_deg", "Pi1": "flow.Pi1", "nu": "material.nu"}
FIRST_COLUMNS = ("alpha_deg", "Pi1", "nu")
RESULT_COLUMNS = ("converged", "CL", "CDi", "CM_le", "n_implicit_iterations", "n_explicit_steps",
                  "rollbacks", "wall_time_s", "reused", "run_id", "error", "folder")
MAX_POINTS = 100_000
STATE_FILE = "sweep.json"
TOKEN_FILE = ".sweep-token"
LOCK_FILE = ".sweep.lock"

SWEEP_DESCRIPTION = """Run the Cartesian product of the values given (--alpha, --Pi1, --nu, --set KEY=V1,V2),
each point a whole `memwing run` in a Dask worker process, and write DIR/polar.csv,
DIR/polar.json, the figures CL_alpha.png, drag_polar.png, CM_le_alpha.png and every point's
result folder DIR/points/NAME. The same command again computes only the points that are
missing or failed. docs/studies.md is the manual."""
SWEEP_EPILOG = """exit status: 0 every point converged; 2 bad options or input (a bad range, an unknown
key, DIR holding a sweep of another case or other options); 3 some points did not converge or
failed (polar.csv names them and their errors); 130 interrupted (Ctrl-C: the finished points
and polar.csv stay; run the same command again to compute the rest)"""
STUDY_EPILOG = """exit status: 0 every mesh converged and the order was observed; 2 bad options or
input; 3 a mesh did not converge or failed, or fewer than three converged; 130 interrupted"""


# -- values -------------------------------------------------------------------------------

_NUMBER = r"\s*[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\s*"
_RANGE = re.compile(rf"({_NUMBER}):({_NUMBER}):({_NUMBER})")


def split_list(text: str) -> list[str]:
    """Split ``text`` at the commas outside brackets and quotes."""
    items, depth, quote, start = [], 0, None, 0
    for k, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:k])
            start = k + 1
    items.append(text[start:])
    return [item.strip() for item in items]


def expand_range(text: str) -> list[float] | None:
    """The values of ``A0:A1:DA`` (A1 included when it lies on the grid), or None if ``text``
    is no range. ValueError for a zero step, a step away from A1 or too many values."""
    m = _RANGE.fullmatch(text)
    if not m:
        return None
    a0, a1, da = (float(g) for g in m.groups())
    if da == 0:
        raise ValueError(f"{text!r}: the step DA of A0:A1:DA must not be zero")
    if (a1 - a0) / da < 0:
        raise ValueError(f"{text!r}: the step {da:g} leads away from {a1:g}; "
                         f"use {a0:g}:{a1:g}:{-da:g}")
    n = math.floor((a1 - a0) / da * (1 + 1e-12) + 1e-9)
    if n + 1 > MAX_POINTS:
        raise ValueError(f"{text!r} has {n + 1} values; at most {MAX_POINTS}")
    # A0 + k DA, rounded to 12 significant digits: 0:1:0.1 gives 0.3, not 0.30000000000000004
    return [float(f"{a0 + k * da:.12g}") for k in range(n + 1)]


def parse_values(text: str, numeric: bool) -> list:
    """A comma list of values and ranges A0:A1:DA; numbers if ``numeric``, else each value
    read as JSON (3, 0.5, "cosine", [1, 2]) or taken as text. Duplicates are dropped."""
    if not text.strip():
        raise ValueError("no values given")
    values = []
    for item in split_list(text):
        if not item:
            raise ValueError(f"{text!r} has an empty value")
        expanded = expand_range(item)
        if expanded is not None:
            values.extend(expanded)
            continue
        if ":" in item and re.fullmatch(r"[-+.\deE:\s]*", item):
            raise ValueError(f"{item!r} is not a range: give A0:A1:DA, three numbers")
        if numeric:
            try:
                value = float(item)
            except ValueError:
                raise ValueError(f"{item!r} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"{item!r} is not a finite number")
            values.append(value)
        else:
            try:
                values.append(json.loads(item))
            except json.JSONDecodeError:
                values.append(item)
    unique = {}
    for v in values:
        unique.setdefault(json.dumps(v, sort_keys=True), v)
    if len(unique) > MAX_POINTS:
        raise ValueError(f"{len(unique)} values; at most {MAX_POINTS}")
    return list(unique.values())


def numbers(flag: str):
    """An argparse type: the numbers of ``flag``'s VALUES (parse_values)."""
    def parse(text):
        try:
            return parse_values(text, numeric=True)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = flag.lstrip("-")
    return parse


def parse_set(text: str) -> tuple[str, list]:
    """KEY=V1,V2,... of ``memwing sweep --set``: a case-file key or a short name
    (memwing.cases.case_file_key), and its values (parse_values)."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key or not all(part.isidentifier() for part in key.split(".")):
        raise argparse.ArgumentTypeError(f"--set must look like KEY=V1,V2,..., got {text!r}")
    try:
        key = cases.case_file_key(key)
        return key, parse_values(values, numeric=False)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--set {key}: {exc}") from None


def meshes(text: str) -> list[tuple[int, int]]:
    """NCxNS,NCxNS,... of ``memwing study mesh --meshes``: three or more distinct meshes."""
    from build_fmus import parse_mesh

    found = [parse_mesh(item) for item in split_list(text)]
    if len(set(found)) != len(found):
        raise argparse.ArgumentTypeError(f"a mesh is given twice in {text!r}")
    if len(found) < 3:
        raise argparse.ArgumentTypeError(f"a mesh study needs three or more meshes, got {text!r}")
    return found


# -- points ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept parameter: a dotted case-file key (or ``mesh``: (nc, ns) pairs) and its values."""

    key: str
    values: tuple

    @property
    def name(self) -> str:
        return self.key if self.key == "mesh" else SHORT_NAMES.get(self.key, self.key)

    def overrides(self, value) -> dict:
        return {"mesh.nc": value[0], "mesh.ns": value[1]} if self.key == "mesh" else {self.key: value}

    def shown(self, value):
        """The value as a table shows it (a mesh as NCxNS)."""
        return f"{value[0]}x{value[1]}" if self.key == "mesh" else value


def format_value(value) -> str:
    """A value as it appears in a point's folder name."""
    if isinstance(value, tuple):
        text = "x".join(map(str, value))
    elif isinstance(value, bool) or value is None:
        text = json.dumps(value)
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        text = f"{value:.12g}"
    elif isinstance(value, str):
        text = value
    else:
        text = json.dumps(value, separators=(",", ":"), sort_keys=True)
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-") or "-"


@dataclasses.dataclass
class Point:
    """One case of a study: its name (its folder under DIR/points), the axis values, the case
    and options resolved (None and ``error`` when they do not resolve)."""

    name: str
    values: dict                 # axis name -> value as shown
    overrides: dict
    case: cases.Case | None = None
    options: api.Options | None = None
    error: str = ""

    @property
    def cost(self) -> int:
        """Priority on the cluster: the larger lattices first, so the longest ones do not come last."""
        return self.case.mesh.nc * self.case.mesh.ns if self.case is not None else 0


def product(axes: list[Axis]) -> list[tuple[str, dict, dict]]:
    """(name, shown values, overrides) of every combination of the axes' values, in order."""
    total = math.prod(len(a.values) for a in axes)
    if total > MAX_POINTS:
        raise ValueError(f"the sweep has {total} points; at most {MAX_POINTS}")
    combos = []
    for values in itertools.product(*(a.values for a in axes)):
        name = "_".join(f"{a.name}={format_value(v)}" for a, v in zip(axes, values))
        shown = {a.name: a.shown(v) for a, v in zip(axes, values)}
        overrides = {}
        for a, v in zip(axes, values):
            overrides.update(a.overrides(v))
        combos.append((name, shown, overrides))
    names = [c[0] for c in combos]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"two points would share the folder name {twice!r}: give values that differ "
                         "in their first 12 significant digits")
    return combos


def error_text(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def source_digest() -> str:
    """Digest of the sources that decide a point's numbers: memwing, the FMU slaves and their
    builder, and the master (orchestrator's api, fmu, velocity_stepping, acceleration), and
    which Biot–Savart and element kernels run (compiled or NumPy: they differ in the last digits),
    and whether the structure may factorize in METIS's order (pymetis installed: the same)."""
    import build_fmus
    import memwing
    from memwing import biot_savart, membrane

    here = Path(__file__).parent
    files = (sorted(Path(memwing.__file__).parent.glob("*.py")) + sorted(Path(build_fmus.FMU_SOURCES).glob("*.py"))
             + [Path(build_fmus.__file__)]
             + [here / f"{m}.py" for m in ("api", "fmu", "velocity_stepping", "acceleration")])
    h = hashlib.sha256(b"".join(b"compiled " if kernels() else b"numpy "
                                for kernels in (biot_savart.compiled_kernels, membrane.compiled_kernels)))
    h.update(f"metis {membrane.metis_version()} ".encode())
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# -- the worker's task ----------------------------------------------------------------------

def solve_point(task: dict) -> dict:
    """A point's solve on a Dask worker: build or reuse its FMUs and run it. Returns
    ``{"result": Result, "row": ...}``, or ``{"row": ...}`` with the ``error`` that ended it:
    every failure is a row, never an exception, so that the sweep goes on (and Dask does not
    retry a point that failed)."""
    from threadpoolctl import threadpool_limits

    from .velocity_stepping import CouplingError

    t0 = time.perf_counter()
    row = {"error": "", "converged": False, "host": os.uname().nodename, "pid": os.getpid()}
    try:
        pythonfmu_first()
        if task["source"] != source_digest():
            raise RuntimeError(f"this worker ({row['host']}) runs another memwing source version, or the "
                               f"other Biot–Savart and element kernels or factorization order (numba or pymetis on one "
                               f"side only; {source_digest()}, the "
                               f"client's {task['source']}): install the same one")
        with threadpool_limits(limits=1, user_api="blas"):
            result = api.run_case(task["case"], task["options"], task["aero"], task["fmu_dir"], None,
                                  task["aero_parameters"])
        return {"result": result, "row": row}
    except CouplingError as exc:
        row["error"] = error_text(exc)
        if exc.history:
            row["failed_history"] = exc.history
    except Exception as exc:        # ValueError, FMUStepError, FMULoadError, a build that failed, ...
        row["error"] = error_text(exc)
    row["wall_time_s"] = time.perf_counter() - t0
    return {"row": row}


def pythonfmu_first() -> None:
    """Import pythonfmu (and its builder) from its installation, before this process loads an
    FMU: the preload of the workers (orchestrator.dask_worker) and the start of every solve
    (orchestrator.fmu.installed_pythonfmu; RuntimeError, the point fails and the cache stays
    sound, if this process already took pythonfmu from elsewhere)."""
    from .fmu import installed_pythonfmu

    installed_pythonfmu()


def write_point(solved: dict, task: dict) -> dict:
    """A point's result files, a second task (so that the reports of one point and the solve
    of the next share the workers): publish the folder DIR/points/NAME whole (Result.write)
    where the worker sees DIR, else send the files back in the row; returns the row."""
    row, result = solved["row"], solved.get("result")
    if result is None:
        return row
    out = Path(task["out"])
    folder = out / "points" / task["name"]
    try:
        shared = (out / TOKEN_FILE).read_text().strip() == task["token"]
    except OSError:
        shared = False             # another machine: the files travel back to the client
    try:
        if shared:
            result.write(folder)
            row["run_id"] = json.loads((folder / "manifest.json").read_text())["run_id"]
        else:
            with tempfile.TemporaryDirectory(prefix="memwing-point-") as tmp:
                result.write_files(Path(tmp))
                row["files"] = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir())}
    except Exception as exc:
        row["error"] = f"its result files could not be written: {error_text(exc)}"
    data = result.summary()
    row.update({k: data.get(k) for k in ("CL", "CDi", "CM_le", "n_implicit_iterations", "n_explicit_steps",
                                         "rollbacks", "wall_time_s", "mesh", "alpha_deg", "Pi1", "nu")})
    row["converged"] = bool(result.converged)
    if not result.converged:
        s, last = task["options"].settings, (result.history[-1] if result.history else {})
        row["error"] = row["error"] or (f"not converged to R_U < {s.tol:g} in {result.n_implicit_iterations} "
                                        f"implicit iterations (last R_U {last.get('R_U', math.nan):.3g})")
    return row


def run_point(task: dict) -> dict:
    """A point's solve and files in one task (``Study.run(tasks=(run_point,))``)."""
    return write_point(solve_point(task), task)


# -- the cluster ----------------------------------------------------------------------------

def usable_cpus() -> int:
    """The cores this process may run on (its affinity where the platform has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None, closing: list | None = None):
    """A distributed Client: on the cluster at ``scheduler``, or on a local cluster of
    ``workers`` worker processes with one thread and one BLAS thread each, which ignore the
    terminal's Ctrl-C (the client stops them) and report a crash as the task's failure.
    ``closing``: a list that gets a thread closing the local cluster, when the block ended
    without an exception (the caller joins it, :func:`wait_closed`); else it is closed here."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    blas = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                             "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}
    config = {"distributed.nanny.pre-spawn-environ": {**dask.config.get("distributed.nanny.pre-spawn-environ", {}),
                                                      **blas},
              "distributed.scheduler.allowed-failures": 0,      # a crashed point is not run again
              "distributed.scheduler.worker-saturation": 1.0,    # one task per worker (the client sends no more)
              "distributed.worker.daemon": True,
              "distributed.admin.tick.limit": "1h",              # a long FMU call is no stall
              "distributed.worker.memory.target": False, "distributed.worker.memory.spill": False}
    with dask.config.set(config):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                               silence_logs=logging.CRITICAL, preload=["orchestrator.dask_worker"])
        WORKER_EXITCODES.clear()

        def close(client=None):
            processes = worker_processes(cluster)
            try:
                if client is not None:
                    client.close()
            finally:
                cluster.close(timeout=20)
            WORKER_EXITCODES[:] = [p.exitcode for p in processes]

        try:
            client = Client(cluster)
        except BaseException:
            close()
            raise
        try:
            yield client
        except BaseException:
            close(client)
            raise
        if closing is None:
            close(client)
        else:                   # the workers stop while the client draws its figures
            import threading

            thread = threading.Thread(target=close, args=(client,), name="memwing-close-cluster", daemon=True)
            thread.start()
            closing.append(thread)


def wait_closed(closing: list, stream=None) -> None:
    """Join the threads closing local clusters (dask_client) and say if a worker process
    exited with another status than 0."""
    if not closing:
        return
    for thread in closing:
        thread.join(timeout=60)
    closing.clear()
    bad = [code for code in WORKER_EXITCODES if code not in (0, None)]
    if bad:
        (stream or sys.stderr).write(f"note: {len(bad)} worker process(es) exited with status "
                                     f"{', '.join(map(str, bad))} at shutdown (the points they finished are whole)\n")


WORKER_EXITCODES: list = []   # exit statuses of the last local cluster's worker processes


def worker_processes(cluster) -> list:
    """The multiprocessing.Process of each worker of a local cluster (its exit status is checked)."""
    found = []
    for nanny in list(getattr(cluster, "workers", {}).values()):
        process = getattr(getattr(nanny, "process", None), "process", None)
        if process is not None:
            found.append(process)
    return found


# -- a study in its folder -----------------------------------------------------------------

class Study:
    """The points of a sweep or mesh study in the folder ``out``: which are done (reused),
    which to compute, their rows; the folder's sweep.json."""

    def __init__(self, out, case_arg, axes: list[Axis], fixed: dict, mesh, options_given: dict,
                 aero=None, aero_parameters=None, fmu_dir=None, kind="sweep"):
        self.out = Path(out).absolute()
        self.case_arg, self.axes, self.kind = str(case_arg), axes, kind
        self.aero = Path(aero).absolute() if aero is not None else None
        self.aero_parameters = dict(aero_parameters or {})
        self.fmu_dir = Path(fmu_dir).absolute() if fmu_dir is not None else None
        if self.aero is not None and not self.aero.is_file():
            raise ValueError(f"--aero {aero}: no such FMU file")
        swept = {k for a in axes for k in a.overrides(a.values[0])}
        twice = sorted(swept & set(fixed))
        if twice:
            raise ValueError(f"{twice[0]} is both swept and set to one value")
        # the case without the swept values: it must be valid, and it says what the points share
        try:
            base, solver = api.resolve_case(case_arg, mesh, fixed)
            base_options = api.resolve_options(solver, **options_given)
        except (ValueError, TypeError, OSError) as exc:
            raise ValueError(f"{case_arg}: {exc}") from None
        self.base = base
        self.identity = json.loads(json.dumps({
            "kind": kind, "case": case_summary(base), "set": {k: fixed[k] for k in sorted(fixed)},
            "swept": sorted(swept), "options": options_summary(base_options),
            "aero": None if self.aero is None else {"file": self.aero.name, "sha256": file_digest(self.aero)},
            "aero_set": self.aero_parameters}, default=str))
        self.points: list[Point] = []
        checked = set()
        for name, shown, overrides in product(axes):
            p = Point(name, shown, overrides)
            try:
                p.case, solver = api.resolve_case(case_arg, mesh, {**fixed, **overrides})
                p.options = api.resolve_options(solver, **options_given)
                geometry = hashlib.sha256(json.dumps(p.case.geometry(), sort_keys=True).encode()).digest()
                if geometry not in checked:
                    p.case.check_structure()   # once per geometry
                    checked.add(geometry)
            except (ValueError, TypeError, OSError) as exc:
                p.case, p.options, p.error = None, None, error_text(exc)
            self.points.append(p)
        if all(p.error for p in self.points):
            raise ValueError(f"no point of the sweep is valid; the first: {self.points[0].name}: "
                             f"{self.points[0].error}")
        self.source = source_digest()
        self.rows: dict[str, dict] = {}
        self.state = {"points": {}}
        self._lock = None
        self.closing: list = []     # threads closing the local cluster while the tables are drawn

    # the folder

    def open(self) -> None:
        """Lock the folder, check that it holds a study of the same case and options (or
        none), and note which points it holds done. ValueError when it cannot be used."""
        import fcntl

        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"{self.out} exists and is not a folder")
        if self.out.is_dir() and not (self.out / STATE_FILE).exists():
            foreign = sorted(p.name for p in self.out.iterdir() if p.name not in ("points", LOCK_FILE, TOKEN_FILE))
            if foreign:
                raise ValueError(f"{self.out} holds other files ({', '.join(foreign[:3])}"
                                 f"{', ...' if len(foreign) > 3 else ''}) and no {STATE_FILE}: give another --out")
        (self.out / "points").mkdir(parents=True, exist_ok=True)
        self._lock = open(self.out / LOCK_FILE, "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(f"another memwing study is writing into {self.out}") from None
        state_file = self.out / STATE_FILE
        if state_file.exists():
            try:
                state = json.loads(state_file.read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"{state_file} cannot be read ({exc}): give another --out") from None
            differ = differences(state.get("identity", {}), self.identity)
            if differ:
                raise ValueError(f"{self.out} holds a {state.get('identity', {}).get('kind', 'study')} of another "
                                 f"case or other options ({'; '.join(differ[:4])}"
                                 f"{'; ...' if len(differ) > 4 else ''}): give another --out, or the case "
                                 "and options it was run with")
            self.state = state
        self.state.update(identity=self.identity, case=self.case_arg, source=self.source,
                          axes={a.name: [a.shown(v) for v in a.values] for a in self.axes})
        self.state.setdefault("points", {})
        self.token = uuid.uuid4().hex
        with report.atomic(self.out / TOKEN_FILE) as f:
            f.write(self.token + "\n")
        for stale in itertools.chain((self.out / "points").glob(".*.part"), (self.out / "points").glob(".*.old")):
            shutil.rmtree(stale, ignore_errors=True)   # left by a worker that was stopped mid-write
        report.write_json(state_file, self.state)

    def close(self) -> None:
        """Wait for the local cluster to stop, and unlock the folder."""
        wait_closed(self.closing)
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def done(self, p: Point) -> dict | None:
        """The row of ``p`` from its folder, if that holds a complete converged result set of
        this case, these options and this source version; else None."""
        entry = self.state["points"].get(p.name)
        folder = self.out / "points" / p.name
        if not entry or entry.get("source") != self.source or p.case is None:
            return None
        try:
            manifest = json.loads((folder / "manifest.json").read_text())
            data = json.loads((folder / "results.json").read_text())
            complete = all((folder / name).stat().st_size == f["bytes"] for name, f in manifest["files"].items())
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if not (complete and data.get("converged") and manifest.get("run_id") == data.get("run_id") == entry.get("run_id")):
            return None
        row = {k: data.get(k) for k in ("converged", "CL", "CDi", "CM_le", "n_implicit_iterations",
                                        "n_explicit_steps", "rollbacks", "wall_time_s", "mesh",
                                        "alpha_deg", "Pi1", "nu", "run_id")}
        return {**row, "error": "", "reused": True}

    def record(self, p: Point, row: dict) -> dict:
        """Keep the row a worker returned: publish the files it carried (from a worker without
        the output folder), write a failed path, note the run in sweep.json."""
        folder = self.out / "points" / p.name
        files = row.pop("files", None)
        if files is not None:
            results = report.ResultSet(folder)
            try:
                for name, data in files.items():
                    (results.path / name).write_bytes(data)
                results.publish()
            except BaseException:
                results.discard()
                raise
            row["run_id"] = results.run_id
        history = row.pop("failed_history", None)
        if history:
            failed = folder.parent / f"{p.name}.failed-history.csv"
            report.write_history(failed, history)
            row["error"] += f" (its path: points/{failed.name})"
        if row.get("run_id"):
            self.state["points"][p.name] = {"run_id": row["run_id"], "source": self.source,
                                            "values": p.values, "converged": bool(row.get("converged"))}
        else:
            self.state["points"].pop(p.name, None)
        row["reused"] = False
        return row

    def row(self, p: Point, data: dict) -> dict:
        """The table row of ``p``: its axis values, alpha, Pi1 and nu, and its results."""
        c = p.case or self.base
        row = {"alpha_deg": c.alpha_deg, "Pi1": c.Pi1, "nu": c.nu, **p.values, "mesh": f"{c.mesh.nc}x{c.mesh.ns}"}
        row.update({k: data.get(k) for k in RESULT_COLUMNS})
        row["folder"] = f"points/{p.name}" if data.get("run_id") else ""
        row["error"] = data.get("error") or ""
        row["converged"] = bool(data.get("converged")) and not row["error"]
        return row

    @property
    def columns(self) -> list[str]:
        names = [a.name for a in self.axes]
        first = [c for c in FIRST_COLUMNS] + [n for n in names if n not in FIRST_COLUMNS]
        return first + (["mesh"] if "mesh" not in first else []) + list(RESULT_COLUMNS)

    def table(self) -> list[dict]:
        """The rows found so far, in the order of the points."""
        return [self.rows[p.name] for p in self.points if p.name in self.rows]

    def save(self, refresh=None) -> None:
        """sweep.json, and the tables (``refresh(study)``), atomically."""
        report.write_json(self.out / STATE_FILE, self.state)
        if refresh is not None:
            refresh(self)

    # computing

    def run(self, workers: int | None = None, scheduler: str | None = None, refresh=None,
            stream=None, tasks=(solve_point, write_point)) -> dict:
        """Reuse the points done, compute the rest on Dask, keep every row; ``refresh(study)``
        after each. ``tasks``: the chain of Dask tasks of a point (each takes the previous
        one's result, then the point's spec; the last returns its row). Returns counts:
        reused, computed, failed (not converged or an error)."""
        from tqdm import tqdm

        stream = stream or sys.stderr
        todo = []
        for p in self.points:
            if p.error:
                self.rows[p.name] = self.row(p, {"error": p.error})
            elif (found := self.done(p)) is not None:
                self.rows[p.name] = self.row(p, found)
            else:
                todo.append(p)
        reused = sum(1 for r in self.rows.values() if r.get("reused"))
        stream.write(f"{self.kind}: {len(self.points)} points, {reused} done before, {len(todo)} to compute"
                     + (f", {len(self.points) - reused - len(todo)} invalid" if len(self.points) - reused - len(todo)
                        else "") + "\n")
        self.save(refresh)
        if todo:
            workers = workers or usable_cpus()
            self._compute(todo, min(workers, len(todo)), scheduler, refresh, stream, tasks, tqdm)
        failed = sum(1 for r in self.table() if not r["converged"])
        return {"reused": reused, "computed": len(todo), "failed": failed}

    def _compute(self, todo, workers, scheduler, refresh, stream, tasks, tqdm):
        """Run the points' tasks (solve, then files) on Dask, at most one task per worker thread
        at a time, chosen here: the larger lattices first, and a point's files after at most as
        many later solves as there are threads, so that folders appear as the sweep goes and the
        last files of the sweep spread over the workers. One task per thread also means that a
        worker that dies takes only its own point with it."""
        import heapq

        solve, write = tasks
        done_queue: queue.Queue = queue.Queue()
        where = scheduler or f"a local Dask cluster of {workers} worker process{'es' if workers > 1 else ''}"
        stream.write(f"{self.kind}: computing {len(todo)} point{'s' if len(todo) > 1 else ''} on {where}\n")
        stream.flush()
        bar = tqdm(total=len(todo), unit="point", desc=self.kind, file=stream, disable=not stream.isatty(),
                   dynamic_ncols=True, leave=True)
        order = sorted(todo, key=lambda p: -p.cost)
        ready = [((i, 0), i, None) for i in range(len(order))]     # (priority, point, its solve's result)
        running: dict = {}
        finished = 0

        def finish(p, data):
            nonlocal finished
            data = self.record(p, data)
            self.rows[p.name] = row = self.row(p, data)
            self.save(refresh)
            finished += 1
            bar.update(1)
            bar.write(f"[{finished}/{len(todo)}] {point_line(p, row)}", file=stream)
            stream.flush()

        try:
            with dask_client(workers, scheduler, self.closing) as client:
                tag = uuid.uuid4().hex[:8]
                while ready or running:
                    interrupt.check()
                    threads = max(1, sum(client.nthreads().values())) if scheduler else workers
                    while ready and len(running) < threads:
                        _, i, solved = heapq.heappop(ready)
                        p = order[i]
                        spec = {"name": p.name, "case": p.case, "options": p.options, "aero": self.aero,
                                "aero_parameters": self.aero_parameters, "fmu_dir": self.fmu_dir,
                                "out": str(self.out), "token": self.token, "source": self.source}
                        if solved is None:
                            future = client.submit(solve, spec, key=f"memwing-solve-{p.name}-{tag}", pure=False,
                                                   retries=0)
                        else:
                            future = client.submit(write, solved, spec, key=f"memwing-files-{p.name}-{tag}",
                                                   pure=False, retries=0)
                        running[future.key] = (i, solved is None, future)
                        future.add_done_callback(done_queue.put)
                    try:
                        future = done_queue.get(timeout=0.25)
                    except queue.Empty:
                        continue
                    if future.key not in running:
                        continue
                    i, solving, _ = running.pop(future.key)
                    if not solving:
                        finish(order[i], self._outcome(future))
                        continue
                    try:
                        solved = future.result()
                    except Exception:
                        finish(order[i], self._outcome(future))
                        continue
                    if solved.get("result") is None:            # it failed: its row says why
                        finish(order[i], solved["row"])
                    else:
                        heapq.heappush(ready, ((i + threads, 1), i, solved))
                    del future, solved
        except KeyboardInterrupt:
            bar.close()
            stream.write(f"\n{self.kind}: {finished} of {len(todo)} points computed before the interrupt, "
                         f"their folders and {self.kind}'s tables kept: run the same command again to compute "
                         "the rest\n")
            self.save(refresh)
            raise
        bar.close()

    @staticmethod
    def _outcome(future) -> dict:
        """A finished future's row, or a row with the error that ended it (a worker that died)."""
        try:
            return future.result()
        except Exception as exc:
            from distributed import KilledWorker

            if isinstance(exc, KilledWorker):
                return {"error": f"the worker process running it died (a crash, or out of memory): {error_text(exc)}",
                        "converged": False}
            return {"error": error_text(exc), "converged": False}


def point_line(p: Point, row: dict) -> str:
    values = " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.values.items())
    if row["error"] and not row.get("run_id"):
        return f"{values}: failed: {row['error']}"
    coefficients = " ".join(f"{k}={row[k]:.6g}" for k in ("CL", "CDi", "CM_le") if row.get(k) is not None)
    state = "converged" if row["converged"] else "NOT converged"
    return (f"{values}: {coefficients} {state}, {row.get('n_implicit_iterations')} implicit iterations "
            f"({row['wall_time_s']:.1f} s)")


def case_summary(case: cases.Case) -> dict:
    """What a case is, as sweep.json compares it: every parameter, and digests of the lattice."""
    data = case.to_dict()
    lattice = {k: data.pop(k) for k in ("nodes", "node_sets")}
    data["lattice_sha256"] = hashlib.sha256(json.dumps(lattice, sort_keys=True).encode()).hexdigest()[:16]
    return data


def options_summary(options: api.Options) -> dict:
    return {**dataclasses.asdict(options.settings), "structure": options.structure}


def differences(old, new, prefix="") -> list[str]:
    """'key: OLD there, NEW here' for every leaf that differs."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            out += differences(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    if old != new:
        def short(v):
            text = json.dumps(v)
            return text if len(text) < 40 else text[:37] + "..."
        return [f"{prefix.rstrip('.')}: {short(old)} there, {short(new)} here"]
    return []


# -- the sweep's tables and figures -----------------------------------------------------------

def write_polar(study: Study) -> None:
    """polar.csv and polar.json, atomically, with the rows found so far."""
    rows, columns = study.table(), study.columns
    report.write_csv(study.out / "polar.csv", columns, [[csv_value(r.get(c)) for c in columns] for r in rows])
    report.write_json(study.out / "polar.json", {
        "case": study.base.name, "case_argument": study.case_arg, "mesh": f"{study.base.mesh.nc}x{study.base.mesh.ns}",
        "axes": {a.name: [a.shown(v) for v in a.values] for a in study.axes},
        "set": study.identity["set"], "options": study.identity["options"],
        "n_points": len(study.points), "columns": columns, "points": [{c: r.get(c) for c in columns} for r in rows]})


def csv_value(v):
    return "" if v is None else v


def figure_polars(study: Study) -> list[Path]:
    """CL and CM_le against alpha (or the first axis), and the drag polar CL against CDi: one
    curve per combination of the other axes' values; failed points marked."""
    rows = study.table()
    if not any(r.get("CL") is not None for r in rows):
        return []
    names = [a.name for a in study.axes]
    x = "alpha_deg" if "alpha_deg" in names else next(
        (n for n in names if all(isinstance(r.get(n), (int, float)) and not isinstance(r.get(n), bool) for r in rows)), None)
    if x is None:
        return []
    others = [n for n in names if n != x]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r.get(n)) for n in others), []).append(r)

    def order(item):     # the curves in the order of their values, numbers as numbers
        return [(0, v, "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0, str(v))
                for v in (item[1][0].get(n) for n in others)]

    def shown(v):
        return f"{v:g}" if isinstance(v, float) else str(v)
    label_x = "alpha [deg]" if x == "alpha_deg" else x
    short_x = "alpha" if x == "alpha_deg" else re.sub(r"[^A-Za-z0-9_.-]", "_", x)
    c = study.base
    title = f"{c.name}, {c.mesh.nc}x{c.mesh.ns}" if "mesh" not in names else c.name
    plt = report.pyplot()
    written = []
    for y, xname, fname in (("CL", x, f"CL_{short_x}.png"), ("CL", "CDi", "drag_polar.png"),
                            ("CM_le", x, f"CM_le_{short_x}.png")):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        hidden = 0
        for k, (key, members) in enumerate(sorted(groups.items(), key=order)):
            members = sorted(members, key=lambda r: r[x])
            colour = f"C{k % 10}"
            label = ", ".join(f"{n}={shown(members[0].get(n))}" for n in others) or c.name
            good = [r for r in members if r["converged"] and r.get(y) is not None and r.get(xname) is not None]
            ax.plot([r[xname] for r in good], [r[y] for r in good], "o-", color=colour, ms=4, label=label)
            unconverged = [r for r in members if not r["converged"] and r.get(y) is not None and r.get(xname) is not None]
            if unconverged:
                ax.plot([r[xname] for r in unconverged], [r[y] for r in unconverged], "o", mfc="none",
                        mec="tab:red", ms=8)
            failed = [r for r in members if r.get(y) is None or r.get(xname) is None]
            if failed and xname == x:
                ax.plot([r[x] for r in failed], [0.02] * len(failed), "x", color="tab:red", ms=8,
                        transform=ax.get_xaxis_transform())
            hidden += len(failed) if xname != x else 0
        handles = [plt.Line2D([], [], ls="none", marker="o", mfc="none", mec="tab:red", ms=8, label="not converged"),
                   plt.Line2D([], [], ls="none", marker="x", color="tab:red", ms=8, label="failed")]
        ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=8)
        ax.set_xlabel(label_x if xname == x else "CDi")
        ax.set_ylabel(y)
        ax.grid(alpha=0.3)
        what = {"CL": "lift", "CM_le": "moment about the leading edge"}[y] if xname == x else "drag polar"
        ax.set_title(f"{what}: {title}" + (f" ({hidden} failed points not shown)" if hidden else ""), fontsize=10)
        report.write_png(study.out / fname, fig)
        plt.close(fig)
        written.append(study.out / fname)
    return written


# -- the commands ------------------------------------------------------------------------------

def main(args) -> int:
    """``memwing sweep`` and ``memwing study mesh``: exit status as their epilogs say."""
    from . import cli

    options_given = cli.solver_options(args)
    try:
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be a positive integer, got {args.workers}")
        if args.command == "sweep":
            study = sweep_study(args, options_given)
        else:
            from . import study as studies

            study = studies.mesh_study(args, options_given)
        workers = args.workers or usable_cpus()
        if args.scheduler and args.workers:
            print(f"memwing: --workers {args.workers} is ignored with --scheduler: the cluster's workers "
                  "run the points", file=sys.stderr)
        if not args.scheduler:
            workers = fit_workers(study, workers, cli)
        try:
            study.open()
        except BaseException:
            study.close()
            raise
    except (ValueError, TypeError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    try:
        if args.command == "sweep":
            return run_sweep(study, workers, args.scheduler)
        from . import study as studies

        return studies.run_mesh_study(study, workers, args.scheduler)
    except (ValueError, OSError) as exc:
        print(f"memwing: {exc}", file=sys.stderr)
        return 2
    finally:
        study.close()


def fit_workers(study: Study, workers: int, cli) -> int:
    """As many workers as the memory holds (each may run the largest lattice of the study)."""
    sizes = [(p.case.mesh.nc, p.case.mesh.ns) for p in study.points if p.case is not None]
    need, have = max(cli.memory_estimate(*s) for s in sizes), cli.available_memory()
    if need > 0.8 * have:
        nc, ns = max(sizes, key=lambda s: s[0] * s[1])
        raise ValueError(f"a {nc}x{ns} lattice needs about {need / 2**30:.3g} GiB of memory; "
                         f"{have / 2**30:.3g} GiB are available")
    fit = max(1, int(0.8 * have // need))
    if fit < workers:
        print(f"memwing: {workers} workers would need about {workers * need / 2**30:.3g} GiB; "
              f"running {fit}", file=sys.stderr)
    return min(workers, fit)


def sweep_study(args, options_given) -> Study:
    axes, fixed = [], {}
    for flag, key in AXIS_FLAGS.items():
        values = getattr(args, flag)
        if values is not None:
            axes.append(Axis(key, tuple(values)))
    for key, values in args.sweep_sets:
        if key in fixed or any(a.key == key for a in axes):
            raise ValueError(f"{key} is given twice")
        if key in ("mesh.nc", "mesh.ns") and args.mesh:
            raise ValueError(f"{key} is swept and --mesh gives it too")
        if len(values) == 1:
            fixed[key] = values[0]
        else:
            axes.append(Axis(key, tuple(values)))
    if not axes:
        raise ValueError("nothing to sweep: give --alpha, --Pi1, --nu or --set KEY=V1,V2")
    return Study(args.out, args.case, axes, fixed, args.mesh, options_given, args.aero, dict(args.aero_set),
                 args.fmu_dir, kind="sweep")


def import_pyplot_meanwhile() -> None:
    """Import matplotlib in the background while the points run: the figures come last."""
    import threading

    threading.Thread(target=report.pyplot, name="memwing-import-pyplot", daemon=True).start()


def run_sweep(study: Study, workers: int, scheduler: str | None) -> int:
    t0 = time.perf_counter()
    import_pyplot_meanwhile()
    counts = study.run(workers, scheduler, refresh=write_polar)
    figures = figure_polars(study)
    wait_closed(study.closing)
    rows = study.table()
    print(f"{len(rows)} points in {study.out}/: polar.csv, polar.json"
          + (", " + ", ".join(f.name for f in figures) if figures else "") + ", points/ "
          f"({counts['reused']} reused, {counts['computed']} computed, {time.perf_counter() - t0:.1f} s)")
    if counts["failed"]:
        bad = [r for r in rows if not r["converged"]]
        print(f"memwing: {len(bad)} of {len(rows)} points did not converge or failed (polar.csv, column "
              f"error), e.g. {next(p.name for p in study.points if not study.rows[p.name]['converged'])}: "
              f"{bad[0]['error']}", file=sys.stderr)
        return 3
    return 0
