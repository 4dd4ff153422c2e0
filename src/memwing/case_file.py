"""Case files: a user's own wing in TOML, read into the arguments of :class:`memwing.cases.Case`.

A case file describes one configuration in physical terms (SI units unless a key's name
says otherwise): ``[planform]``, ``[mesh]``, ``[supports]``, ``[material]``, ``[flow]``,
the optional ``[reference]`` values and the optional master settings ``[solver]``. Every
key, its unit, default and allowed values are listed in docs/case_files.md. Unknown keys
are errors that name the key and its table; so are missing ones, values of the wrong type
and values out of range.

Overrides are dotted keys (``{"flow.alpha_deg": 10, "mesh.nc": 24}``); setting one key of
an exclusive pair (``flow.V_inf`` / ``flow.Pi1``, ``planform.span`` /
``planform.aspect_ratio``, ``material.pretension`` / ``material.Pi2``) drops the other.
"""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path

import numpy as np

from . import mesh as meshes
from . import options
from .nondim import dynamic_pressure, pi1

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

REQUIRED = "required"
KINDS = {"int": int, "float": float, "str": str, "meshes": (str, list)}   # an option's kind -> its TOML types
ANALYSES = ("aeroelastic", "uniform-pressure", "rigid")
SHAPES = {                     # planform shape -> its keys (one of each tuple)
    "rectangle": (("chord",), ("span", "aspect_ratio")),
    "ellipse": (("root_chord",), ("span", "aspect_ratio")),
    "triangle": (("foot",), ("luff",)),
    "quadrilateral": (("corners",),),
    "sections": (("sections",),),
}
STATION_KEYS = ("le", "chord")   # a station of a planform given by sections
EXCLUSIVE = {"flow": ("V_inf", "Pi1"), "planform": ("span", "aspect_ratio"), "material": ("pretension", "Pi2")}
# table -> key -> (type, default); the planform's keys depend on its shape
SCHEMA = {
    "": {"name": (str, None), "analysis": (str, "aeroelastic"), "description": (str, "")},
    "planform": {"shape": (str, REQUIRED), "chord": (float, None), "span": (float, None),
                 "aspect_ratio": (float, None), "root_chord": (float, None), "foot": (float, None),
                 "luff": (float, None), "corners": (list, None), "sections": (list, None)},
    "mesh": {"nc": (int, REQUIRED), "ns": (int, REQUIRED), "chordwise": (str, "uniform"),
             "spanwise": (str, "uniform")},
    "material": {"E": (float, REQUIRED), "nu": (float, REQUIRED), "thickness": (float, REQUIRED),
                 "prestrain": (float, 0.0), "pretension": (float, None), "Pi2": (float, None),
                 "bending": (bool, False)},
    "flow": {"alpha_deg": (float, REQUIRED), "V_inf": (float, None), "Pi1": (float, None),
             "rho": (float, 1.225)},
    "reference": {"S_ref": (float, None), "c_ref": (float, None), "b": (float, None),
                  "moment_point": (list, None)},
    "solver": {name: (KINDS[o.kind], None) for name, o in options.OPTIONS.items() if "case" in o.routes},
}
SUPPORT_COMPONENTS = "xyz"


def read(path) -> dict:
    """The tables of the case file at ``path`` (its ``name`` defaulting to the file's stem)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            spec = tomllib.load(f)
    except OSError as exc:
        raise ValueError(f"cannot read case file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"case file {path} is not valid TOML: {exc}") from None
    spec.setdefault("name", path.stem)
    return spec


def with_overrides(spec: dict, overrides: dict | None) -> dict:
    """A copy of ``spec`` with dotted-key overrides applied (``None`` values are ignored)."""
    spec = copy.deepcopy(spec)
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        table, _, key = dotted.rpartition(".")
        if table and table not in SCHEMA and table != "supports":
            raise ValueError(f"override {dotted!r}: a case file has no table [{table}]")
        target = spec.setdefault(table, {}) if table else spec
        if not isinstance(target, dict):
            raise ValueError(f"override {dotted!r}: [{table}] is not a table")
        for other in EXCLUSIVE.get(table, ()):
            if key in EXCLUSIVE[table] and other != key:
                target.pop(other, None)
        target[key] = value
    return spec


def _typed(where: str, value, kind):
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise ValueError(f"{where} must be an integer, got {value!r}")
        return int(value)
    if not isinstance(value, kind):
        names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise ValueError(f"{where} must be a {names}, got {value!r}")
    return value


def _table(spec: dict, table: str) -> dict:
    """The table with its keys checked and typed and its defaults filled in."""
    given = spec if table == "" else spec.get(table, {})
    if not isinstance(given, dict):
        raise ValueError(f"[{table}] must be a table")
    keys = SCHEMA[table]
    where = lambda key: f"{key!r}" if table == "" else f"{key!r} in [{table}]"  # noqa: E731
    unknown = sorted(set(given) - set(keys) - (set(SCHEMA) | {"supports"} if table == "" else set()))
    if unknown:
        raise ValueError(f"unknown key {where(unknown[0])}; allowed: {', '.join(sorted(keys))}")
    out = {}
    for key, (kind, default) in keys.items():
        if key in given:
            out[key] = _typed(where(key), given[key], kind)
        elif default == REQUIRED:
            raise ValueError(f"missing key {where(key)}")
        elif default is not None:
            out[key] = default
    pair = EXCLUSIVE.get(table, ())
    if sum(k in out for k in pair) > 1:
        raise ValueError(f"give one of {' or '.join(repr(k) for k in pair)} in [{table}], not both")
    return out


def _positive(where: str, value: float) -> float:
    if not value > 0:
        raise ValueError(f"{where} must be positive, got {value!r}")
    return value


def _planform(p: dict, nc: int, ns: int, chordwise: str, spanwise: str):
    """The lattice and the planform's own reference values: S_ref, c_ref (None: none to
    offer), b and the moment point (None: the lattice's default)."""
    shape = p["shape"]
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r} in [planform]; choose one of {', '.join(SHAPES)}")
    what = "planform given by sections" if shape == "sections" else shape
    allowed = {"shape", *(k for group in SHAPES[shape] for k in group)}
    extra = sorted(set(p) - allowed)
    if extra:
        raise ValueError(f"{extra[0]!r} in [planform] does not apply to a {what}; it takes "
                         f"{', '.join(sorted(allowed - {'shape'}))}")
    for group in SHAPES[shape]:
        if not any(k in p for k in group):
            raise ValueError(f"a {what} needs {' or '.join(repr(k) for k in group)} in [planform]")
    for key in ("chord", "span", "aspect_ratio", "root_chord", "foot", "luff"):
        if key in p:
            _positive(f"{key!r} in [planform]", p[key])
    if shape == "rectangle":
        c = p["chord"]
        b = p.get("span", c * p.get("aspect_ratio", 0.0))
        return meshes.rectangle(c, b, nc, ns, chordwise, spanwise), c * b, c, b, None
    if shape == "ellipse":
        c = p["root_chord"]
        b = p.get("span", math.pi * c * p.get("aspect_ratio", 0.0) / 4.0)
        return meshes.ellipse(c, b, nc, ns, chordwise, spanwise), math.pi * c * b / 4.0, c, b, None
    if shape == "triangle":
        return (meshes.triangle(p["foot"], p["luff"], nc, ns, chordwise, spanwise),
                0.5 * p["foot"] * p["luff"], p["foot"], p["luff"], None)
    if shape == "sections":
        return _sections(p["sections"], nc, ns, chordwise, spanwise)
    try:
        corners = np.array(p["corners"], dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"'corners' in [planform] must be four [x, y] pairs, got {p['corners']!r}") from None
    m = meshes.quadrilateral(corners, nc, ns, chordwise, spanwise)
    x, y = corners.T
    area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return (m, float(area), float(np.hypot(*(corners[1] - corners[0]))), float(np.ptp(y)),
            (float(x[0]), float(y[0]), 0.0))


def _stations(given: list) -> tuple[list, list]:
    """The leading-edge points and chords of 'sections' in [planform]: a list of tables
    {le = [x, y, z], chord = c}, checked key by key."""
    le, chord = [], []
    for k, station in enumerate(given):
        name = lambda key: f"'sections' in [planform]: {key!r} at station {k}"  # noqa: E731
        if not isinstance(station, dict):
            raise ValueError(f"'sections' in [planform] must be a list of tables {{le = [x, y, z], "
                             f"chord = c}}, got {station!r} at station {k}")
        unknown = sorted(set(station) - set(STATION_KEYS))
        if unknown:
            raise ValueError(f"{name(unknown[0])} is no key of a station, which takes {', '.join(STATION_KEYS)}")
        missing = [key for key in STATION_KEYS if key not in station]
        if missing:
            raise ValueError(f"{name(missing[0])} is missing")
        point = station["le"]
        if not isinstance(point, list) or len(point) != 3:
            raise ValueError(f"{name('le')} must be three numbers [x, y, z] in m, got {point!r}")
        le.append([_typed(name("le"), v, float) for v in point])
        chord.append(_typed(name("chord"), station["chord"], float))
    return le, chord


def _sections(given: list, nc: int, ns: int, chordwise: str, spanwise: str):
    """:func:`_planform` of a planform given by sections: S_ref the area (trapezoids between
    stations), c_ref the first station's chord (None if 0), b the extent in y, and the
    moment point the first station's leading edge."""
    le, chord = _stations(given)
    try:
        m = meshes.sections(le, chord, nc, ns, chordwise, spanwise)
    except ValueError as exc:
        raise ValueError(f"'sections' in [planform]: {exc}") from None
    y, c = np.array(le)[:, 1], np.array(chord)
    area = float(np.sum(0.5 * (c[1:] + c[:-1]) * np.diff(y)))
    return m, area, (float(c[0]) if c[0] > 0 else None), float(y[-1] - y[0]), tuple(le[0])


def _supports(spec: dict, m: meshes.Mesh, analysis: str) -> dict:
    given = spec.get("supports", {})
    if not isinstance(given, dict):
        raise ValueError("[supports] must be a table of node set = \"xyz\"")
    out = {}
    for name, comps in given.items():
        if name not in m.node_sets:
            raise ValueError(f"unknown node set {name!r} in [supports]; this planform has "
                             f"{', '.join(sorted(m.node_sets))}")
        if (not isinstance(comps, str) or not comps or len(set(comps)) != len(comps)
                or set(comps) - set(SUPPORT_COMPONENTS)):
            raise ValueError(f"{name!r} in [supports] must name the fixed components as letters of "
                             f"\"xyz\" (e.g. \"xyz\", \"xz\"), got {comps!r}")
        out[name] = comps
    if not out and analysis != "rigid":
        raise ValueError("[supports] is empty: a membrane needs supports (e.g. perimeter = \"xyz\")")
    return out


def case_arguments(spec: dict) -> tuple[dict, dict]:
    """The keyword arguments of :class:`memwing.cases.Case` and the ``[solver]`` table of a
    case-file ``spec`` (a dict of its tables), checked key by key."""
    top = _table(spec, "")
    if top["analysis"] not in ANALYSES:
        raise ValueError(f"unknown analysis {top['analysis']!r}; choose one of {', '.join(ANALYSES)}")
    if "name" not in top or not top["name"].strip():
        raise ValueError("the case needs a 'name'")
    grid, material, flow = _table(spec, "mesh"), _table(spec, "material"), _table(spec, "flow")
    reference, solver = _table(spec, "reference"), _table(spec, "solver")
    try:
        options.resolve(solver)
    except ValueError as exc:
        raise ValueError(f"[solver]: {exc}") from None
    for key in ("nc", "ns"):
        if grid[key] < 1:
            raise ValueError(f"{key!r} in [mesh] must be a positive integer, got {grid[key]!r}")
    for key in ("chordwise", "spanwise"):
        if grid[key] not in meshes.SPACINGS:
            raise ValueError(f"{key!r} in [mesh] must be one of {', '.join(meshes.SPACINGS)}, got {grid[key]!r}")
    m, S_ref, c_ref, b, point = _planform(_table(spec, "planform"), grid["nc"], grid["ns"],
                                          grid["chordwise"], grid["spanwise"])
    if c_ref is None and "c_ref" not in reference:
        raise ValueError("the planform's first chord is 0, so it has no root chord to refer CM_le to: "
                         "give 'c_ref' in [reference]")
    args = dict(name=top["name"], notes=top["description"], mesh=m, constraints=_supports(spec, m, top["analysis"]),
                analysis=top["analysis"], S_ref=reference.get("S_ref", S_ref),
                c_ref=reference.get("c_ref", c_ref), span=reference.get("b", b),
                alpha=math.radians(flow["alpha_deg"]), rho=flow["rho"], nu=material["nu"],
                E=material["E"], thickness=material["thickness"], prestrain=material["prestrain"],
                bending=material["bending"])
    for key in ("S_ref", "c_ref", "b"):
        _positive(f"{key!r} in [reference]", reference.get(key, 1.0))
    _positive("'E' in [material]", args["E"])
    _positive("'thickness' in [material]", args["thickness"])
    _positive("'rho' in [flow]", args["rho"])
    if "moment_point" in reference:
        point = reference["moment_point"]
        if len(point) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in point):
            raise ValueError(f"'moment_point' in [reference] must be [x, y, z] in m, got {point!r}")
        args["moment_point"] = tuple(float(v) for v in point)
    elif point is not None:
        args["moment_point"] = point
    if ("V_inf" in flow) == ("Pi1" in flow):
        raise ValueError("give the speed in [flow] as one of 'V_inf' (m/s) or 'Pi1'")
    if "V_inf" in flow:
        q = 0.5 * args["rho"] * _positive("'V_inf' in [flow]", flow["V_inf"]) ** 2
        args["Pi1"] = pi1(args["E"], args["thickness"], q, args["span"])
    else:
        args["Pi1"] = flow["Pi1"]
    if "Pi2" in material:
        q = dynamic_pressure(args["Pi1"], args["E"], args["thickness"], args["span"])
        args["pretension"] = material["Pi2"] * q * args["span"] / (args["E"] * args["thickness"])
    else:
        args["pretension"] = material.get("pretension", 0.0)
    return args, solver
