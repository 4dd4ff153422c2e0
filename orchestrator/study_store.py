"""A study in its folder: which points are done (reused), which to compute, their rows, and
the folder's sweep.json; resumable, and locked while it is written (docs/studies.md)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import uuid
from pathlib import Path

from memwing import cases, options

from . import api, report
from .result_set import FolderLock, ResultSet, inside, remove_stale
from .cluster import compute, usable_cpus, wait_closed
from .study_points import (TOKEN_FILE, Axis, Point, error_text, file_digest, product, solve_point, source_digest,
                           summary_row, write_point)

FIRST_COLUMNS = ("alpha_deg", "Pi1", "nu")
RESULT_COLUMNS = ("converged", "CL", "CDi", "CM_le", "span_efficiency", "x_cp_over_c_ref", "n_implicit_iterations",
                  "n_explicit_steps", "rollbacks", "wall_time_s", "reused", "run_id", "error", "folder")
SLOPE_COLUMNS = ("CL_alpha", "CM_alpha", "x_np_over_c_ref")          # a sweep over alpha (orchestrator.polar)
RIGID_COLUMNS = ("CL_rigid", "CM_le_rigid", "CL_alpha_rigid", "CL_alpha_gain")   # with --rigid
STATE_FILE = "sweep.json"


class Study:
    """The points of a sweep or mesh study in the folder ``out``: which are done (reused),
    which to compute, their rows; the folder's sweep.json."""

    def __init__(self, out, case_arg, axes: list[Axis], fixed: dict, mesh, given: dict,
                 aero=None, aero_parameters=None, fmu_dir=None, kind="sweep", rigid: bool = False):
        self.out = Path(out).absolute()
        self.rigid = bool(rigid)     # every point also as a rigid plate (its lift slope, the membrane's gain)
        self.case_arg, self.axes, self.kind, self.mesh, self.fixed = str(case_arg), axes, kind, mesh, fixed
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
            base_settings = options.resolve(solver, given)
        except (ValueError, TypeError, OSError) as exc:
            raise ValueError(f"{case_arg}: {exc}") from None
        self.base = base
        if self.rigid and base.analysis == "uniform-pressure":
            raise ValueError(f"--rigid: {case_arg} is a uniform-pressure case, which has no aero model to "
                             "compare with a rigid plate")
        self.identity = json.loads(json.dumps({
            "kind": kind, "case": case_summary(base), "set": {k: fixed[k] for k in sorted(fixed)},
            "swept": sorted(swept), "options": dataclasses.asdict(base_settings),
            "aero": None if self.aero is None else {"file": self.aero.name, "sha256": file_digest(self.aero)},
            "aero_set": self.aero_parameters}, default=str))
        self.points = self._points(given)
        self.source = source_digest()
        self.rows: dict[str, dict] = {}
        self.state = {"points": {}}
        self.refresh = None         # refresh(study): the tables, after every point
        self._lock = None
        self.closing: list = []     # threads closing the local cluster while the tables are drawn

    def _points(self, given: dict) -> list[Point]:
        """Every point of the product of the axes, its case and settings resolved (or its error)."""
        points, checked = [], set()
        for name, shown, overrides in product(self.axes):
            p = Point(name, shown, overrides)
            try:
                p.case, solver = api.resolve_case(self.case_arg, self.mesh, {**self.fixed, **overrides})
                p.settings = options.resolve(solver, given)
                geometry = hashlib.sha256(json.dumps(p.case.geometry(), sort_keys=True).encode()).digest()
                if geometry not in checked:
                    p.case.check_structure()   # once per geometry
                    checked.add(geometry)
            except (ValueError, TypeError, OSError) as exc:
                p.case, p.settings, p.error = None, None, error_text(exc)
            points.append(p)
        if all(p.error for p in points):
            raise ValueError(f"no point of the {self.kind} is valid; the first: {points[0].name}: {points[0].error}")
        return points

    def spec(self, p: Point) -> dict:
        """What a worker's task needs of point ``p``."""
        return {"name": p.name, "case": p.case, "case_argument": self.case_arg, "overrides": {**self.fixed, **p.overrides},
                "settings": p.settings, "aero": self.aero, "aero_parameters": self.aero_parameters,
                "fmu_dir": self.fmu_dir, "out": str(self.out), "token": self.token, "source": self.source,
                "rigid": self.rigid}

    # the folder

    def open(self) -> None:
        """Lock the folder, check that it holds a study of the same case and options (or
        none), and note which points it holds done. ValueError when it cannot be used."""
        if inside(self.out, Path.cwd()):
            raise ValueError(f"{self.out} is the current folder or contains it: give the {self.kind} a folder "
                             "of its own")
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"{self.out} exists and is not a folder")
        if self.out.is_dir() and not (self.out / STATE_FILE).exists():
            foreign = sorted(p.name for p in self.out.iterdir() if p.name not in ("points", TOKEN_FILE))
            if foreign:
                raise ValueError(f"{self.out} holds other files ({', '.join(foreign[:3])}"
                                 f"{', ...' if len(foreign) > 3 else ''}) and no {STATE_FILE}: give another --out")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._lock = FolderLock(self.out)
        (self.out / "points").mkdir(parents=True, exist_ok=True)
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
        for folder in (self.out, self.out / "points"):   # left by processes that were stopped mid-write
            remove_stale(folder)
        report.write_json(state_file, self.state)

    def close(self) -> None:
        """Wait for the local cluster to stop, and unlock the folder."""
        wait_closed(self.closing)
        if self._lock is not None:
            self._lock.release()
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
        if self.rigid and not data.get("rigid"):      # computed without its rigid plate: again, with it
            return None
        return {**summary_row(data), "run_id": data.get("run_id"), "error": "", "reused": True}

    def record(self, p: Point, row: dict) -> dict:
        """Keep the row a worker returned: publish the files it carried (from a worker without
        the output folder), write a failed path, note the run in sweep.json."""
        folder = self.out / "points" / p.name
        files = row.pop("files", None)
        row.pop("died", None)
        if files is not None:
            try:
                results = ResultSet(folder, force=True)       # points/ is the study's own
            except ValueError as exc:
                files, row["error"] = None, f"its result files could not be written: {exc}"
        if files is not None:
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
            row["error"] += f" (its path: points/{report.write_failed_history(folder, history).name})"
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
        row.update({k: data.get(k) for k in (*RESULT_COLUMNS, "CL_rigid", "CM_le_rigid")})
        row["folder"] = f"points/{p.name}" if data.get("run_id") else ""
        row["error"] = data.get("error") or ""
        row["converged"] = bool(data.get("converged")) and not row["error"]
        return row

    @property
    def columns(self) -> list[str]:
        names = [a.name for a in self.axes]
        first = [c for c in FIRST_COLUMNS] + [n for n in names if n not in FIRST_COLUMNS]
        results = list(RESULT_COLUMNS)
        at = results.index("x_cp_over_c_ref") + 1
        results[at:at] = [*(SLOPE_COLUMNS if "alpha_deg" in names else ()), *(RIGID_COLUMNS if self.rigid else ())]
        return first + (["mesh"] if "mesh" not in first else []) + results

    def table(self) -> list[dict]:
        """The rows found so far, in the order of the points."""
        return [self.rows[p.name] for p in self.points if p.name in self.rows]

    def save(self) -> None:
        """sweep.json, and the tables (``self.refresh(study)``), atomically."""
        report.write_json(self.out / STATE_FILE, self.state)
        if self.refresh is not None:
            self.refresh(self)

    def finish(self, p: Point, data: dict) -> dict:
        """Keep point ``p``'s outcome (:meth:`record`), its row, and save: the row."""
        self.rows[p.name] = row = self.row(p, self.record(p, data))
        self.save()
        return row

    # computing

    def run(self, workers: int | None = None, scheduler: str | None = None, refresh=None,
            stream=None, tasks=(solve_point, write_point)) -> dict:
        """Reuse the points done, compute the rest on Dask, keep every row; ``refresh(study)``
        after each. ``tasks``: the chain of Dask tasks of a point (each takes the previous
        one's result, then the point's spec; the last returns its row). Returns counts:
        reused, computed, failed (not converged or an error)."""
        stream = stream or sys.stderr
        self.refresh = refresh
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
        self.save()
        if todo:
            workers = workers or usable_cpus()
            compute(self, todo, min(workers, len(todo)), scheduler, stream, tasks)
        failed = sum(1 for r in self.table() if not r["converged"])
        return {"reused": reused, "computed": len(todo), "failed": failed}

def case_summary(case: cases.Case) -> dict:
    """What a case is, as sweep.json compares it: every parameter, and digests of the lattice."""
    data = case.to_dict()
    lattice = {k: data.pop(k) for k in ("nodes", "node_sets")}
    data["lattice_sha256"] = hashlib.sha256(json.dumps(lattice, sort_keys=True).encode()).hexdigest()[:16]
    return data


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
