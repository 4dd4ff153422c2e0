"""The points of a study: the product of the swept axes, and the Dask tasks that solve one
point as a whole ``memwing run`` would and write its result folder."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import re
import tempfile
import time
from pathlib import Path

from memwing import cases
from memwing.options import Settings

from . import api
from .values import MAX_POINTS

SHORT_NAMES = {dotted: short for short, dotted in cases.SHORT_KEYS.items()}
TOKEN_FILE = ".sweep-token"     # in a study's folder: a worker that reads the study's token sees the folder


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
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_") or "_"


@dataclasses.dataclass
class Point:
    """One case of a study: its name (its folder under DIR/points), the axis values, the case
    and options resolved (None and ``error`` when they do not resolve)."""

    name: str
    values: dict                 # axis name -> value as shown
    overrides: dict
    case: cases.Case | None = None
    settings: Settings | None = None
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


# what a point's row takes from its results.json (Result.summary)
SUMMARY_KEYS = ("converged", "CL", "CDi", "CM_le", "span_efficiency", "x_cp_over_c_ref", "n_implicit_iterations",
                "n_explicit_steps", "rollbacks", "wall_time_s", "mesh", "alpha_deg", "Pi1", "nu")


def summary_row(data: dict) -> dict:
    """A point's row from its summary (results.json): SUMMARY_KEYS, and its rigid plate's CL and
    CM_le (CL_rigid, CM_le_rigid; None without --rigid)."""
    rigid = data.get("rigid") or {}
    return {**{k: data.get(k) for k in SUMMARY_KEYS}, "CL_rigid": rigid.get("CL"), "CM_le_rigid": rigid.get("CM_le")}


def error_text(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def source_digest() -> str:
    """Digest of the sources that decide a point's numbers: memwing, the FMU slaves and their
    builder, and the master (memwing's velocity stepping, orchestrator's api, fmu, result,
    sequencing), and
    which Biot–Savart and element kernels run (compiled or NumPy: they differ in the last digits),
    and whether the structure may factorize in METIS's order (pymetis installed: the same)."""
    import build_fmus
    import memwing
    from memwing import biot_savart, membrane, tangent_lu

    here = Path(__file__).parent
    files = (sorted(Path(memwing.__file__).parent.glob("*.py")) + sorted(Path(build_fmus.FMU_SOURCES).glob("*.py"))
             + [Path(build_fmus.__file__)]
             + [here / f"{m}.py" for m in ("api", "fmu", "result", "sequencing")])
    h = hashlib.sha256(b"".join(b"compiled " if kernels() else b"numpy "
                                for kernels in (biot_savart.compiled_kernels, membrane.compiled_kernels)))
    h.update(f"metis {tangent_lu.metis_version()} ".encode())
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

    from memwing.exchange import CouplingError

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
            result = api.run_levels(task["case_argument"], task["overrides"], task["case"], task["settings"],
                                    task["aero"], task["fmu_dir"], None, task["aero_parameters"])
            if task.get("rigid"):
                rigid_plate(result, task)
        return {"result": result, "row": row}
    except CouplingError as exc:
        row["error"] = error_text(exc)
        if exc.history:
            row["failed_history"] = exc.history
    except Exception as exc:        # ValueError, FMUStepError, FMULoadError, a build that failed, ...
        row["error"] = error_text(exc)
    row["wall_time_s"] = time.perf_counter() - t0
    return {"row": row}


def rigid_plate(result, task: dict) -> None:
    """The point's planform as a rigid flat plate (analysis "rigid": the aero FMU alone, one
    solve, at the same alpha and speed): its CL, CDi and CM_le into ``result.rigid``."""
    t0 = time.perf_counter()
    case = dataclasses.replace(task["case"], analysis="rigid", bending=False)
    rigid = api.run_case(case, task["settings"], task["aero"], task["fmu_dir"], None, task["aero_parameters"])
    result.rigid = {k: rigid.coefficients.get(k) for k in ("CL", "CDi", "CM_le")}
    result.time_split_s["rigid"] = time.perf_counter() - t0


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
            result.write(folder, force=True)       # points/ is the study's own
            row["run_id"] = json.loads((folder / "manifest.json").read_text())["run_id"]
        else:
            with tempfile.TemporaryDirectory(prefix="memwing-point-") as tmp:
                result.write_files(Path(tmp))
                row["files"] = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir())}
    except Exception as exc:
        row["error"] = f"its result files could not be written: {error_text(exc)}"
    row.update(summary_row(result.summary()))
    row["converged"] = bool(result.converged)
    if not result.converged:
        s, last = task["settings"], (result.history[-1] if result.history else {})
        row["error"] = row["error"] or (f"not converged to R_U < {s.tol:g} in {result.n_implicit_iterations} "
                                        f"implicit iterations (last R_U {last.get('R_U', math.nan):.3g})")
    return row
