"""The solver's options, each declared once: one field of :class:`Settings` each, with its
type, default, bounds, unit and help.

Every route to an option is made from these fields: the ``memwing`` command's flags
(``--n-steps``: the name with dashes, :func:`add_arguments`), the ``[solver]`` table of a
case file (the same names), the keyword arguments of ``orchestrator.run`` (the same names),
the FMU parameters that carry one (``fmu``: the structure's ``tangent_reuse``), and the
table of the manual (:func:`markdown`). An option is checked once, where it enters
(:meth:`Settings.__post_init__`), with a message that names it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

ACCELERATIONS = ("constant", "aitken", "iqn-ils")
ROUTES = ("cli", "case", "api")


@dataclass(frozen=True)
class Option:
    """What the table says of one option (the metadata of a :class:`Settings` field)."""

    name: str
    kind: str              # "int", "float", "str" or "meshes"
    default: object
    help: str
    unit: str = ""
    low: float | None = None       # bounds; ``open`` says which of them are excluded
    high: float | None = None
    open: str = ""                 # "low", "high", "both" or ""
    choices: tuple = ()
    fmu: tuple = ()                # (model, parameter) of the FMU parameter it sets, if any
    routes: tuple = ROUTES

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def bounds(self) -> str:
        """The allowed values in words: '(0, 1]', '>= 1', one of ..."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.kind == "meshes":
            return "auto, none or meshes NCxNS"
        lo = None if self.low is None else ("(" if self.open in ("low", "both") else "[") + f"{self.low:g}"
        hi = None if self.high is None else f"{self.high:g}" + (")" if self.open in ("high", "both") else "]")
        if lo and hi:
            return f"{lo}, {hi}"
        if lo:
            return ("> " if lo[0] == "(" else ">= ") + lo[1:]
        return "" if not hi else ("< " if hi[-1] == ")" else "<= ") + hi[:-1]

    def check(self, value):
        """``value`` as this option holds it; ValueError naming the option otherwise."""
        if value is None and self.default is None:
            return None
        if self.kind == "meshes":
            return check_meshes(value)
        if self.kind == "str":
            if value not in self.choices:
                raise ValueError(f"{self.name} must be {self.bounds()}, got {value!r}")
            return value
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if self.kind == "int" and not (number and math.isfinite(value) and int(value) == value):
            raise ValueError(f"{self.name} must be an integer, got {value!r}")
        if not (number and math.isfinite(value)):
            raise ValueError(f"{self.name} must be a finite number, got {value!r}")
        value = int(value) if self.kind == "int" else float(value)
        below = self.low is not None and (value <= self.low if self.open in ("low", "both") else value < self.low)
        above = self.high is not None and (value >= self.high if self.open in ("high", "both") else value > self.high)
        if below or above:
            verb = "lie in" if self.low is not None and self.high is not None else "be"
            raise ValueError(f"{self.name} must {verb} {self.bounds()}, got {value!r}")
        return value

    def parse(self, text: str):
        """A value of this option from the command line."""
        if self.kind == "meshes":
            return parse_meshes(text)
        if self.kind == "str":
            return text
        try:
            return int(text) if self.kind == "int" else float(text)
        except ValueError:
            raise ValueError(f"{self.flag} takes {'an integer' if self.kind == 'int' else 'a number'}, "
                             f"got {text!r}") from None


def option(default, help: str, kind: str = "float", **table):
    """A field of :class:`Settings` that carries its :class:`Option` (the name is the field's)."""
    return field(default=default, metadata={"option": dict(default=default, help=help, kind=kind, **table)})


@dataclass(frozen=True)
class Settings:
    """The solver's options (velocity stepping, the implicit phase, the structure's Newton
    iteration, mesh sequencing): one set for every case and mesh."""

    n_steps: int = option(100, "explicit velocity steps at the largest step size, equal in V^2 (the "
                          "load); the step halves after a failed step and grows back after good ones",
                          "int", low=1)
    max_steps: int | None = option(None, "budget of explicit steps, rejected ones included (default: 10 "
                                   "times n_steps)", "int", low=1)
    steps_to_grow: int = option(4, "good explicit steps in a row before the step size doubles", "int", low=1)
    relaxation: float | None = option(None, "factor on the structure's Newton increments (Eq. 2c) in both "
                                      "phases (default: 0.3 in the explicit phase, 1 in the implicit one)",
                                      low=0.0, high=1.0, open="low")
    tangent_reuse: float = option(1e-5, "structure: solve with the last factorized tangent (modified Newton) "
                                  "while the shape lies within this of its, as sum |u - u_f| / b (Eq. 8), "
                                  "and the pressures within this relative; 0: a new tangent every iteration",
                                  low=0.0, fmu=("MembraneStructure", "tangent_reuse"))
    explicit_refactor_interval: int = option(20, "explicit phase: the aero FMU's refactor_interval (an LU "
                                             "every this many solves, reused in between), if it has one",
                                             "int", low=1)
    tol: float = option(1e-10, "tolerance on R_U, the structure's residual (Eq. 8)", low=0.0, high=1.0,
                        open="both", fmu=("MembraneStructure", "tol"))
    interface_tol: float = option(1e-8, "tolerance on the interface residual |dp_aero - dp_sent| / |dp_aero| "
                                  "(area-weighted)", low=0.0, high=1.0, open="both",
                                  fmu=("MembraneStructure", "interface_tol"))
    max_iterations: int = option(300, "implicit iterations at the final speed, restarts included", "int", low=1,
                                 fmu=("MembraneStructure", "max_iterations"))
    acceleration: str = option("iqn-ils", "accelerator of the implicit phase on the exchanged pressures",
                               "str", choices=ACCELERATIONS)
    omega: float | None = option(None, "the constant relaxation factor, or the first Aitken or IQN-ILS "
                                 "factor (default: 1 for constant, 0.5 otherwise)", low=0.0, high=1.0,
                                 open="low")
    structure_iterations: int = option(50, "implicit phase: structure Newton iterations per aero solve, "
                                       "stopping once their estimated error is below structure_tol",
                                       "int", low=1, fmu=("MembraneStructure", "structure_iterations"))
    structure_tol: float | None = option(None, "implicit phase: the structure's estimated error bound per aero "
                                         "solve (default: tol / 10)", low=0.0, open="low")
    growth_limit: float = option(10.0, "an implicit iteration whose interface residual grows this many times "
                                 "over its best failed", low=1.0, open="low")
    divergence_factor: float = option(1e4, "an implicit R_U this many times its best failed (with one Newton "
                                      "iteration per aero solve)", low=1.0, open="low")
    max_restarts: int = option(5, "implicit rollbacks to the best state before the ramp is taken again",
                               "int", low=0)
    stall_iterations: int = option(50, "after a restart: iterations without a better interface residual "
                                   "before the ramp is taken again", "int", low=1)
    max_ramps: int = option(3, "ramps again from the start, each with twice the steps", "int", low=0)
    fmu_time_limit: float = option(3600.0, "the seconds one FMU call may take before the run is abandoned (an "
                                   "FMU that blocks: its folder is removed, exit status 1)", low=0.0, open="low",
                                   unit="s")
    sequence: object = option("auto", "mesh sequencing: these coarser lattices first (NCxNS,NCxNS,..., "
                              "coarsest first), each from the one before, then this one from the last with "
                              "the implicit phase only; auto: above 256 panels, halvings down to at most 256 "
                              "(48x48: 12x12,24x24; none with an aero FMU file); none: ramp from rest",
                              "meshes")

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, OPTIONS[f.name].check(getattr(self, f.name)))
        if self.max_steps is not None and self.max_steps < self.n_steps:
            raise ValueError(f"max_steps must be an integer >= n_steps ({self.n_steps}), got {self.max_steps!r}")

    @property
    def structure_error(self) -> float:
        """The structure's estimated error bound per aero solve of the implicit phase."""
        return self.tol / 10 if self.structure_tol is None else self.structure_tol

    def fmu_parameters(self, model: str) -> dict:
        """The parameters of the FMU ``model`` that these settings set."""
        return {o.fmu[1]: getattr(self, o.name) for o in carried_by(model)}


OPTIONS = {f.name: Option(name=f.name, **f.metadata["option"]) for f in fields(Settings)}


def carried_by(model: str) -> list[Option]:
    """The options that parameters of the FMU ``model`` carry."""
    return [o for o in OPTIONS.values() if o.fmu and o.fmu[0] == model]


def resolve(*layers: dict | None, where: str = "option") -> Settings:
    """Settings from dicts of options, later layers winning (a case file's ``[solver]``
    table, then keyword options); ``None`` values keep the layer below. ValueError naming
    an unknown option (``where``: how the caller names them, e.g. "key in [solver]")."""
    merged = {}
    for layer in layers:
        for key, value in (layer or {}).items():
            if key not in OPTIONS:
                raise ValueError(f"unknown {where} {key!r}; known: {', '.join(OPTIONS)}")
            if value is not None:
                merged[key] = value
    return Settings(**merged)


def given(settings: Settings) -> dict:
    """The options of ``settings`` that differ from the defaults."""
    return {name: getattr(settings, name) for name, o in OPTIONS.items() if getattr(settings, name) != o.default}


# -- mesh sequences -----------------------------------------------------------------------

def parse_mesh(text: str) -> tuple[int, int]:
    """NCxNS (chordwise x spanwise panels): a pair of positive integers; ValueError otherwise."""
    nc, sep, ns = text.strip().lower().partition("x")
    if not (sep and nc.strip().isdigit() and ns.strip().isdigit() and int(nc) >= 1 and int(ns) >= 1):
        raise ValueError(f"mesh must look like NCxNS with positive integers, got {text!r}")
    return int(nc), int(ns)


def parse_meshes(text: str):
    """A ``sequence`` from the command line: auto, none, or NCxNS,NCxNS,..."""
    if text in ("auto", "none"):
        return text
    try:
        return [parse_mesh(m) for m in text.split(",")]
    except ValueError:
        raise ValueError(f"--sequence takes auto, none or meshes NCxNS,NCxNS,..., got {text!r}") from None


def check_meshes(value):
    """A ``sequence``: "auto", or the coarser meshes as a list of (nc, ns); "none" is []."""
    if value == "auto":
        return "auto"
    if value == "none":
        return []
    if isinstance(value, str) or not hasattr(value, "__iter__"):
        raise ValueError(f"sequence must be 'auto', 'none' or a list of meshes (nc, ns), got {value!r}")
    meshes = []
    for m in value:
        pair = tuple(m) if hasattr(m, "__iter__") and not isinstance(m, str) else (m,)
        if len(pair) != 2 or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1 for v in pair):
            raise ValueError(f"a mesh of the sequence must be two positive integers (nc, ns), got {m!r}")
        meshes.append((int(pair[0]), int(pair[1])))
    return meshes


# -- the routes ---------------------------------------------------------------------------

def add_arguments(parser) -> None:
    """One flag per option of the command line (``--n-steps``), default None (the case
    file's value, else the option's default), checked where the options are resolved."""
    group = parser.add_argument_group("solver options (also the [solver] table of a case file)")
    for o in OPTIONS.values():
        if "cli" in o.routes:
            group.add_argument(o.flag, dest=o.name, type=argparse_type(o.parse), default=None,
                               metavar=o.kind.upper() if o.kind != "meshes" else "MESHES",
                               help=f"{o.help} [{o.bounds()}; default {shown(o.default)}]")


def argparse_type(parse):
    """An argparse type from a parser that raises ValueError (:func:`parse_mesh`,
    memwing.cases.parse_override, an option's :meth:`Option.parse`)."""
    import argparse

    def typed(text):
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    typed.__name__ = getattr(parse, "__name__", "value")
    return typed


def from_arguments(args) -> dict:
    """The options given on the command line (parsed by :func:`add_arguments`)."""
    return {name: getattr(args, name) for name in OPTIONS if getattr(args, name, None) is not None}


def shown(value) -> str:
    if value is None:
        return "(in what)"
    return f"{value:g}" if isinstance(value, float) else str(value)


def markdown() -> str:
    """The manual's table of options: every option, its flag, default, allowed values and help."""
    rows = ["| option (`[solver]` key, keyword) | flag | default | allowed | what |", "|---|---|---|---|---|"]
    for o in OPTIONS.values():
        rows.append(f"| `{o.name}` | `{o.flag}` | {shown(o.default)} | {o.bounds()} | {o.help} |")
    return "\n".join(rows) + "\n"


DOCS_BEGIN = "<!-- options: generated from memwing.options (python -m memwing.options); do not edit -->"
DOCS_END = "<!-- end of options -->"


def docs_block() -> str:
    """The table of :func:`markdown` between the markers the manual's pages hold it in."""
    return f"{DOCS_BEGIN}\n{markdown()}{DOCS_END}"


if __name__ == "__main__":
    print(docs_block())
