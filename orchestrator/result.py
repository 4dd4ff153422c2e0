"""A run's result: the arrays, the coefficients, the convergence path, and the files
`memwing run` writes (docs/usage.md, "Result files")."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path

import numpy as np

from memwing import cases, loads
from memwing.exchange import COEFFICIENTS
from memwing.options import Settings
from memwing.velocity_stepping import CouplingResult

from . import derived, report
from .result_set import ResultSet
from .version import provenance


@dataclass(kw_only=True)
class Result(CouplingResult):
    """A run's outcome (memwing.velocity_stepping.CouplingResult: the converged or last
    shape, the aero model's own pressures and coefficients, the convergence path) with the
    case it solved and how: the aero model, the settings, the time it took."""

    case: cases.Case
    aero_model: str                     # model name of the aero FMU
    time_split_s: dict = field(default_factory=dict)   # build_and_load, solve, reports (s)
    settings: Settings | None = None
    aero_parameters: dict = field(default_factory=dict)   # the aero FMU's own options set by name
    levels: list = field(default_factory=list)   # the coarser lattices of mesh sequencing (level_summary)
    rigid: dict | None = None     # a sweep's --rigid: the rigid plate's CL, CDi, CM_le at this point

    @classmethod
    def of(cls, coupled: CouplingResult, **more) -> "Result":
        """The Result of a coupled run ``coupled``, with the ``more`` fields of a Result."""
        return cls(**{f.name: getattr(coupled, f.name) for f in fields(CouplingResult)}, **more)

    @property
    def solve_split_s(self) -> dict:
        """aerodynamics, structure, exchange (s)."""
        t = self.timings
        return {"aerodynamics": t.aerodynamics, "structure": t.structure, "exchange": t.exchange}

    CL = property(lambda self: self.coefficients.get("CL"))
    CDi = property(lambda self: self.coefficients.get("CDi"))
    CM_le = property(lambda self: self.coefficients.get("CM_le"))

    @property
    def displacement(self) -> np.ndarray:
        return self.positions - self.case.mesh.nodes

    @cached_property
    def gauss(self):
        """Stresses and wrinkle states at the Gauss points (membrane analyses only)."""
        if self.case.analysis == "rigid":
            return None
        membrane = self.case.membrane()
        membrane.u = self.displacement
        return membrane.gauss_state()

    def spanwise(self) -> dict:
        """The spanwise load distribution from the aero model's pressures (memwing.loads)."""
        c = self.case
        return loads.spanwise(self.positions, c.mesh.nc, c.mesh.ns, self.dp, c.alpha, c.q, c.c_ref)

    def relaxed_wake(self):
        """The force-free wake lines (ns+1, n+1, 3) of memwing's VortexLattice at the final
        shape, when the run relaxed its wake (the ``wake_sweeps`` option); else None. The
        FMU does not output its wake: the library's lattice recomputes it with the same
        options (its dp agrees with the FMU's to the interface tolerance)."""
        from memwing.vortex_lattice import WAKE_DEFAULTS, VortexLattice

        if self.aero_model != "VortexLattice" or not self.aero_parameters.get("wake_sweeps"):
            return None
        c = self.case
        options = {k: type(v)(self.aero_parameters.get(k, v)) for k, v in WAKE_DEFAULTS.items()}
        lattice = VortexLattice(c.mesh.nc, c.mesh.ns, wake="relaxed", **options)
        return lattice.solve(self.positions, c.V_final, c.alpha, c.rho, S_ref=c.S_ref, c_ref=c.c_ref).wake

    def level_summary(self) -> dict:
        """This run as a coarser level of mesh sequencing: its mesh, counts, coefficients, time."""
        c = self.case
        return {"mesh": f"{c.mesh.nc}x{c.mesh.ns}", "converged": self.converged,
                "n_explicit_steps": self.n_explicit_steps, "n_implicit_iterations": self.n_implicit_iterations,
                "rollbacks": self.rollbacks, **{k: self.coefficients.get(k) for k in COEFFICIENTS},
                "wall_time_s": sum(self.time_split_s.values()), "time_split_s": self.time_split_s,
                "solve_split_s": self.solve_split_s}

    def summary(self) -> dict:
        """What results.json holds (docs/usage.md lists every key)."""
        c, last = self.case, (self.history[-1] if self.history else {})
        data = {
            "case": c.name, "analysis": c.analysis, "mesh": f"{c.mesh.nc}x{c.mesh.ns}",
            "aero_model": self.aero_model, "Pi1": c.Pi1, "Pi2": c.Pi2, "alpha_deg": c.alpha_deg, "nu": c.nu,
            **{k: self.coefficients.get(k) for k in COEFFICIENTS},
            **derived.run_coefficients(c, self.positions, self.dp, self.coefficients),
            "converged": self.converged, "n_explicit_steps": self.n_explicit_steps,
            "n_implicit_iterations": self.n_implicit_iterations,
            "residual_history": [row["R_U"] for row in self.history if not row["event"]],
            "krylov_iterations": [row["krylov_iterations"] for row in self.history
                                  if not row["event"] and row.get("krylov_iterations")],
            **{k: last.get(k) for k in ("n_taut", "n_wrinkled", "n_slack")},
            "wall_time_s": sum(self.time_split_s.values()), "time_split_s": self.time_split_s,
            "solve_split_s": self.solve_split_s,
            "V_final": c.V_final, "q": c.q, "S_ref": c.S_ref, "c_ref": c.c_ref, "span": c.span,
            "E": c.E, "thickness": c.thickness, "rho": c.rho, "pretension": c.pretension,
            "bending_stiffness": c.bending_stiffness,
            "boundary_conditions": c.notes, "supports": c.constraints, "rollbacks": self.rollbacks,
            "notes": self.notes, "max_camber_z_over_c": float(np.abs(self.displacement[:, 2]).max() / c.c_ref),
            "levels": self.levels, **provenance(),
        }
        if self.rigid is not None:
            data["rigid"] = self.rigid
        if self.settings is not None:
            data["options"] = dataclasses.asdict(self.settings)
        if c.analysis == "uniform-pressure":
            centre = int(c.mesh.node(c.mesh.nc // 2, c.mesh.ns // 2))
            data["w_centre_over_c"] = float(self.displacement[centre, 2] / c.c_ref)
            data["k"] = data["w_centre_over_c"] * c.Pi1       # w/c = k / Pi1 (Fig. 4a)
        return data

    def write(self, out, force: bool = False) -> Path:
        """Write the result files into the folder ``out`` as one set (orchestrator.result_set:
        ``out`` must be new, empty or a memwing result set, unless ``force``)."""
        results = ResultSet(out, force)
        try:
            self.write_files(results.path)
            results.publish()
        except BaseException:
            results.discard()
            raise
        return Path(out)

    def write_files(self, folder: Path) -> None:
        """The files of docs/usage.md into ``folder``: results.json, loads.csv, shape.vtu and,
        as the analysis has them, history.csv, spanwise.csv and the figures."""
        t0 = time.perf_counter()
        c, folder = self.case, Path(folder)
        title = (f"{c.name}, {c.mesh.nc}x{c.mesh.ns}, Pi1 = {c.Pi1:g}, alpha = {c.alpha_deg:g} deg, "
                 f"nu = {c.nu:g}" + (f", {self.aero_model}" if self.aero_model not in ("VortexLattice", "UniformPressure") else ""))
        report.write_loads(folder / "loads.csv", c, self.positions, self.dp)
        if self.gauss is not None:
            report.write_vtu(folder / "shape.vtu", c, self.positions, self.gauss, self.dp)
        if self.history:
            report.write_history(folder / "history.csv", self.history)
            report.draw(report.figure_convergence, folder / "convergence.png", self.history,
                        "convergence path: " + title)
        if c.analysis != "uniform-pressure":
            span = self.spanwise()
            report.write_csv(folder / "spanwise.csv", list(span), np.column_stack(list(span.values())).tolist())
            stations = (0.1, 0.3, 0.5, 0.7, 0.9)
            report.draw(report.figure_chordwise, folder / "chordwise_loading.png", c, self.positions, self.dp,
                        stations, "chordwise loading: " + title)
            report.draw(report.figure_spanwise, folder / "spanwise.png", c, self.positions, self.dp,
                        "spanwise loading: " + title, self.CL)
            report.draw(report.figure_pressure, folder / "pressure.png", c, self.positions, self.dp,
                        "pressure on the deformed planform: " + title)
        wake = self.relaxed_wake()
        if wake is not None:
            report.write_wake_vtu(folder / "wake.vtu", wake)
        if self.gauss is not None:
            report.draw(report.figure_stresses, folder / "stresses.png", c, self.positions, self.gauss,
                        "principal stresses: " + title)
            report.draw(report.figure_shape, folder / "shape.png", c, self.positions, "equilibrium shape: " + title)
            if c.analysis == "aeroelastic":
                report.draw(report.figure_sections, folder / "sections.png", c, self.positions,
                            (0.1, 0.3, 0.5, 0.7, 0.9), "cross sections: " + title)
        report.wait_figures()
        self.time_split_s["reports"] = time.perf_counter() - t0
        report.write_json(folder / "results.json", self.summary())
