"""A configuration (planform, supports, material, flow) as data, and the paper's four cases.

A :class:`Case` is dimensional (SI). It is made in Python, or read from a case file
(:func:`load`, format in :mod:`memwing.case_file`); the paper's four cases (Sec. III) are
case files under ``examples/cases/`` and :func:`get` reads them by name. Results depend
only on Pi1 (Eq. 11; the free-stream speed follows from ``q = E d / (b Pi1^3)``), Pi2,
alpha, nu, the planform and the supports. :meth:`Case.to_dict` / :meth:`Case.from_dict`
carry a case exactly (node positions included) into the FMUs built for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from . import case_file
from . import mesh as meshes
from .bending import film_stiffness, reference_plane
from .membrane import Membrane
from .nondim import dynamic_pressure, pi2
from .wrinkle import check_material

PAPER_CASES = Path(__file__).resolve().parents[2] / "examples" / "cases"
ANALYSES = case_file.ANALYSES
# the parts of a case an FMU is built from; the rest are its parameters, set when it is loaded
GEOMETRY = ("nodes", "nc", "ns", "node_sets", "constraints", "span", "moment_point", "analysis")


@dataclass(frozen=True)
class Case:
    """One configuration: planform, material, boundary conditions and flow."""

    name: str
    mesh: meshes.Mesh
    constraints: dict
    span: float                  # b of Pi1 and Eq. (8), m
    S_ref: float                 # planform area, m2
    c_ref: float                 # root chord (the sail's foot), m
    Pi1: float
    alpha: float                 # rad
    nu: float
    E: float
    thickness: float
    rho: float = 1.225
    analysis: str = "aeroelastic"  # or "uniform-pressure" (p = q on every panel), "rigid"
    prestrain: float = 0.0       # artificial prestrain of the first iteration (Sec. III.A); 0 = sized to the load
    pretension: float = 0.0      # persistent isotropic prestrain eps0 (Pi2 = eps0 E d / (q b), Eq. 11)
    bending: bool = False        # the film's bending stiffness (memwing.bending; not in the paper)
    moment_point: tuple | None = None   # m; None: the lattice's default (the root leading edge)
    notes: str = ""

    def __post_init__(self):
        check_material(self.E, self.nu)
        for name in ("thickness", "rho", "Pi1", "span", "S_ref", "c_ref"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not math.isfinite(self.alpha) or abs(self.alpha) >= math.pi / 2:
            raise ValueError(f"alpha must be finite and below 90 degrees, got {math.degrees(self.alpha)!r} deg")
        if not isinstance(self.bending, (bool, np.bool_)):
            raise ValueError(f"bending must be true or false, got {self.bending!r}")
        if self.bending and self.analysis == "rigid":
            raise ValueError("bending stiffness is the membrane's; a rigid analysis has no membrane")
        for name in ("prestrain", "pretension"):
            value = getattr(self, name)
            if value < 0 or not math.isfinite(value):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.analysis not in ANALYSES:
            raise ValueError(f"analysis must be one of {ANALYSES}, got {self.analysis!r}")
        if self.moment_point is not None:
            point = tuple(float(v) for v in self.moment_point)
            if len(point) != 3 or not all(map(math.isfinite, point)):
                raise ValueError(f"moment_point must be three finite coordinates, got {self.moment_point!r}")
            object.__setattr__(self, "moment_point", point)
        if not (math.isfinite(self.V_final) and self.V_final > 0):   # q is checked on the way
            raise ValueError(f"Pi1 = {self.Pi1!r} gives a free-stream speed of {self.V_final!r} m/s")

    @property
    def q(self) -> float:
        """Final dynamic pressure (the applied pressure for UniformPressure), Pa."""
        return dynamic_pressure(self.Pi1, self.E, self.thickness, self.span)

    @property
    def V_final(self) -> float:
        """Final free-stream speed, m/s."""
        return math.sqrt(2.0 * self.q / self.rho)

    @property
    def alpha_deg(self) -> float:
        return math.degrees(self.alpha)

    @property
    def Pi2(self) -> float:
        """Prestrain parameter of the pretension (Eq. 11)."""
        return pi2(self.pretension, self.E, self.thickness, self.q, self.span)

    @property
    def bending_stiffness(self) -> float:
        """The film's D = E d^3 / (12 (1 - nu^2)) with ``bending``, else 0 (N m)."""
        return film_stiffness(self.E, self.nu, self.thickness) if self.bending else 0.0

    @property
    def aero(self) -> str:
        """The aerodynamic FMU of this analysis."""
        return "UniformPressure" if self.analysis == "uniform-pressure" else "VortexLattice"

    def to_dict(self) -> dict:
        """Every field as JSON-ready data, exactly (floats round-trip through repr)."""
        data = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "mesh"}
        data.update(nodes=self.mesh.nodes.tolist(), nc=self.mesh.nc, ns=self.mesh.ns,
                    node_sets={k: np.asarray(v).tolist() for k, v in self.mesh.node_sets.items()},
                    moment_point=None if self.moment_point is None else list(self.moment_point))
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "Case":
        data = dict(data)
        m = meshes.Mesh(np.array(data.pop("nodes"), dtype=float), data.pop("nc"), data.pop("ns"),
                        {k: np.array(v, dtype=int) for k, v in data.pop("node_sets").items()})
        return cls(mesh=m, **data)

    def geometry(self) -> dict:
        """The part of :meth:`to_dict` an FMU is built from (see GEOMETRY)."""
        data = self.to_dict()
        return {k: data[k] for k in GEOMETRY}

    def check_structure(self) -> None:
        """ValueError if this case's membrane cannot be solved: a degenerate lattice, a
        support set that names nothing or leaves a rigid-body motion free, a bending
        stiffness on a membrane that is not flat. Nothing to check for a rigid analysis.
        Cheap: callers run it before any FMU is built."""
        if self.analysis != "rigid":
            # NumPy kernels: the check loads no numba; the plate term changes no support
            self.membrane(bending=0.0, compiled=False).check_supports()
        if self.bending:
            reference_plane(self.mesh.nodes, self.mesh.quads)    # the plate term needs a flat membrane

    def membrane(self, **options) -> Membrane:
        """A fresh membrane for this case (options go to :class:`Membrane`)."""
        options.setdefault("pretension", self.pretension)
        options.setdefault("bending", self.bending_stiffness)
        return Membrane(self.mesh, self.E, self.nu, self.thickness, self.constraints,
                        span=self.span, **options)


def load(source, overrides: dict | None = None) -> tuple[Case, dict]:
    """The case of a case file (a path, or the name of one of the paper's cases) with
    dotted-key ``overrides`` applied, and its ``[solver]`` table."""
    path = Path(source)
    if path.suffix != ".toml" and not path.exists():
        if str(source) not in PAPER_CASES_NAMES:
            raise ValueError(f"unknown case {str(source)!r}: give a case file (FILE.toml) or one of "
                             f"{', '.join(PAPER_CASES_NAMES)}")
        path = PAPER_CASES / f"{source}.toml"
    arguments, solver = case_file.case_arguments(case_file.with_overrides(case_file.read(path), overrides))
    return Case(**arguments), solver


def fmu_parameters(case: Case, model: str) -> dict:
    """The parameters that make an FMU of ``model`` compute ``case``: the structure's
    material, and for an aero model the flow and reference values of the contract (a
    third-party aero model is treated as VortexLattice is)."""
    if model == "MembraneStructure":
        return {"E": case.E, "nu": case.nu, "thickness": case.thickness,
                "prestrain": case.prestrain, "pretension": case.pretension,
                "bending_stiffness": case.bending_stiffness}
    if model == "UniformPressure":
        return {"p": case.q, "V_ref": case.V_final}
    return {"alpha": case.alpha, "rho": case.rho, "S_ref": case.S_ref, "c_ref": case.c_ref}


PAPER_CASES_NAMES = ("square", "elliptic", "rectangular", "sail")
# keyword of get() -> dotted key of the case file
SHORT_KEYS = {"nc": "mesh.nc", "ns": "mesh.ns", "chordwise": "mesh.chordwise",
              "spanwise": "mesh.spanwise", "Pi1": "flow.Pi1", "V_inf": "flow.V_inf",
              "alpha_deg": "flow.alpha_deg", "rho": "flow.rho", "nu": "material.nu",
              "E": "material.E", "thickness": "material.thickness",
              "prestrain": "material.prestrain", "pretension": "material.pretension",
              "Pi2": "material.Pi2", "bending": "material.bending", "aspect_ratio": "planform.aspect_ratio"}


def case_file_key(name: str) -> str:
    """The case-file key ``name`` stands for: a dotted key (TABLE.KEY) or a top-level key as
    it is, a short name (SHORT_KEYS) as its dotted key; ValueError for anything else."""
    if "." in name or name in case_file.SCHEMA[""]:
        return name
    if name not in SHORT_KEYS:
        raise ValueError(f"unknown parameter {name!r}: give a case-file key (TABLE.KEY), a top-level key "
                         f"({', '.join(case_file.SCHEMA[''])}) or one of {', '.join(sorted(SHORT_KEYS))}")
    return SHORT_KEYS[name]


def parse_override(text: str) -> tuple[str, object]:
    """KEY=VALUE of ``--set``: a case-file key (``flow.alpha_deg``, ``analysis``) or a short
    name (``alpha_deg``, SHORT_KEYS), the value as JSON (``3``, ``0.5``, ``"cosine"``) or
    text; ValueError for anything else."""
    import json

    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not all(part.isidentifier() for part in key.split(".")):
        raise ValueError(f"override must look like KEY=VALUE, got {text!r}")
    key = case_file_key(key)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def get(name: str, **parameters) -> Case:
    """The case ``name`` (a paper case or a case file) with parameters overridden by their
    short names (SHORT_KEYS: nc, ns, Pi1, alpha_deg, nu, E, thickness, Pi2, aspect_ratio,
    ...). ``None`` values keep the file's value."""
    unknown = sorted(set(parameters) - set(SHORT_KEYS))
    if unknown:
        raise ValueError(f"case {name!r} has no parameter(s) {unknown}; known: {sorted(SHORT_KEYS)}")
    return load(name, {SHORT_KEYS[k]: v for k, v in parameters.items()})[0]
