#!/usr/bin/env python
"""Build the memwing FMUs (MembraneStructure, VortexLattice, UniformPressure) for one case.

    python build_fmus.py --case square --mesh 8x8 --out fmu-build/square-8x8
    python build_fmus.py --case-file my_wing.toml --ssp         # also write SSP files

Each FMU carries the whole case (lattice nodes, node sets, supports, material, flow) in
``resources/memwing_case.json`` and a copy of the ``memwing`` package in
``resources/memwing_lib`` (used only when the host's Python cannot import memwing), so it
runs in any Python with numpy and scipy (with numba too, the lattice's Biot–Savart runs
compiled). The FMUs' start values are the case's values.

``--ssp`` also writes, for an independent co-simulation engine such as libcosim,
``<aero>.ssp`` archives (SystemStructure.ssd + the two FMUs) that couple
MembraneStructure with VortexLattice or UniformPressure; their parameter bindings set
``ramp_time`` (the velocity ramp of a master that knows nothing of velocity stepping)
and ``relaxation``. See docs/fmus.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.etree import ElementTree
from xml.sax.saxutils import quoteattr

from fmus.memwing_fmi import CASE_FILE, LIB_DIR, RAMP_TIME   # where the slaves look for them
from memwing.cases import parse_override
from memwing.engine_coupling import PAIRING
from memwing.options import argparse_type, parse_mesh

ROOT = Path(__file__).resolve().parent
FMU_SOURCES = ROOT / "fmus"
SLAVES = {
    "MembraneStructure": "membrane_structure.py",
    "VortexLattice": "vortex_lattice.py",
    "UniformPressure": "uniform_pressure.py",
}
AERO_MODELS = ("VortexLattice", "UniformPressure")
SUPPORT_MODULE = "memwing_fmi.py"
DEFAULT_OUT = ROOT / "fmu-build"   # ignored by git


def _stage(stage: Path, case) -> list[Path]:
    """Files every FMU carries: the case, the support module, memwing."""
    import memwing

    case_file = stage / CASE_FILE
    case_file.write_text(json.dumps(case.to_dict()))
    lib = stage / LIB_DIR
    shutil.copytree(Path(memwing.__file__).parent, lib / "memwing",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return [case_file, FMU_SOURCES / SUPPORT_MODULE, lib]


def build(case, out: Path | str | None = None, models=tuple(SLAVES)) -> dict[str, Path]:
    """Build the FMUs of ``models`` for ``case`` (a :class:`memwing.cases.Case`); returns
    name -> path."""
    out = Path(out) if out is not None else DEFAULT_OUT / f"{case.name}-{case.mesh.nc}x{case.mesh.ns}"
    out.mkdir(parents=True, exist_ok=True)
    built = {}
    with tempfile.TemporaryDirectory(prefix="memwing_fmu_") as tmp:
        project_files = _stage(Path(tmp), case)
        for name in models:
            built[name] = _build_fmu(FMU_SOURCES / SLAVES[name], out / f"{name}.fmu", project_files)
    return built


def _build_fmu(script: Path, dest: Path, project_files: list[Path]) -> Path:
    """One FMU of the slave ``script`` with memwing's project files; with FMU state."""
    from unittest import mock

    import pythonfmu.builder
    from pythonfmu import FmuBuilder

    # pythonfmu writes modelDescription.xml as parseString(tostring(tree)).toprettyxml():
    # xml.dom.minidom's pretty-printing took 8 of the 13.6 s that the three FMUs of a 50x50
    # lattice took to build (90,000 elements), and serializing the tree twice with a parse
    # between another 4 s at 100x100; here the tree goes through as it is and ElementTree
    # indents and writes it once, naming the memwing that built it in generationTool.
    fast = contextlib.ExitStack()
    if hasattr(pythonfmu.builder, "parseString") and hasattr(pythonfmu.builder, "tostring"):
        fast.enter_context(mock.patch.object(pythonfmu.builder, "tostring", lambda tree, *args, **kw: tree))
        fast.enter_context(mock.patch.object(pythonfmu.builder, "parseString", _PrettyXml))
    with fast:
        return Path(FmuBuilder.build_FMU(script, dest=dest, project_files=project_files,
                                         canGetAndSetFMUstate=True, canSerializeFMUstate=True))


class _PrettyXml:
    """``minidom.parseString(tostring(tree))`` as far as pythonfmu uses it,
    ``toprettyxml(encoding)``, from the tree itself; its ``generationTool`` names memwing's
    version and git revision before pythonfmu's. (The FMU cache's key is a digest of the
    sources alone: the same sources at another revision reuse the FMUs built before.)"""

    def __init__(self, root: ElementTree.Element):
        self.root = root

    def toprettyxml(self, encoding: str = "UTF-8") -> bytes:
        from orchestrator.version import describe

        tool = self.root.get("generationTool")
        self.root.set("generationTool", describe() + (f" with {tool}" if tool else ""))
        ElementTree.indent(self.root, space="\t")
        declaration = f'<?xml version="1.0" encoding="{encoding}"?>\n'
        return (declaration + ElementTree.tostring(self.root, encoding="unicode")).encode(encoding)


def build_aero(script, case, nc: int | None = None, ns: int | None = None, out=None,
               overrides: dict | None = None) -> Path:
    """Build a user's aerodynamic slave ``script`` (a subclass of ``memwing_fmi.AeroSlave``,
    docs/aero_models.md) as an FMU for ``case``, with the files memwing's own FMUs carry (the
    case, memwing_fmi.py, the memwing package); returns its path.

    ``case``: a :class:`memwing.cases.Case`, or a paper case's name or a case file, to which
    ``nc``, ``ns`` and ``overrides`` (case-file keys or short names, as ``--set``) apply.
    ``out``: a folder (default as :func:`build`), where the FMU is named after the slave's
    class, or a path ending in ``.fmu``. The module name (the script's stem) must differ from
    memwing's own and from any other slave loaded into the same interpreter.
    """
    from memwing import cases

    script = Path(script).resolve()
    if script.suffix != ".py" or not script.is_file():
        raise ValueError(f"the aero script must be an existing .py file, got {script}")
    if script.name in (*SLAVES.values(), SUPPORT_MODULE):
        raise ValueError(f"the aero script's module name {script.stem!r} is taken by memwing's own "
                         "FMU sources; rename the script")
    if isinstance(case, cases.Case):
        if nc is not None or ns is not None or overrides:
            raise ValueError("nc, ns and overrides apply to a case name or file, not to a Case")
    else:
        changes = {cases.SHORT_KEYS.get(k, k): v for k, v in (overrides or {}).items()}
        changes.update({k: v for k, v in (("mesh.nc", nc), ("mesh.ns", ns)) if v is not None})
        case = cases.load(case, changes)[0]
    out = Path(out) if out is not None else DEFAULT_OUT / f"{case.name}-{case.mesh.nc}x{case.mesh.ns}"
    if out.suffix != ".fmu":
        out.mkdir(parents=True, exist_ok=True)
    if str(FMU_SOURCES) not in sys.path:   # the builder imports the script, which imports memwing_fmi
        sys.path.insert(0, str(FMU_SOURCES))
    with tempfile.TemporaryDirectory(prefix="memwing_fmu_") as tmp:
        return _build_fmu(script, out, _stage(Path(tmp), case))


# ----------------------------------------------------------------------------- SSP
SSD_NS = ('xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
          'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
          'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
          'xmlns:oms="https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"')
# OMSimulator's command line gives a system a type only from its own annotation: a fixed-step
# co-simulation master with steps of 1 (the pseudo-time of velocity stepping)
OMS_MASTER = ('<ssd:Annotations><ssc:Annotation type="org.openmodelica"><oms:Annotations><oms:SimulationInformation>'
              '<oms:FixedStepMaster description="oms-ma" stepSize="1"/></oms:SimulationInformation></oms:Annotations>'
              '</ssc:Annotation></ssd:Annotations>')


def _connectors(names, kind, type_="Real"):
    return "".join(f'<ssd:Connector name={quoteattr(n)} kind="{kind}"><ssc:{type_}/></ssd:Connector>'
                   for n in names)


def _bindings(values: dict) -> str:
    if not values:
        return ""
    params = "".join(f'<ssv:Parameter name={quoteattr(k)}>' + (f'<ssv:Integer value="{v}"/>' if isinstance(v, int)
                     else f'<ssv:Real value="{float(v)!r}"/>') + '</ssv:Parameter>' for k, v in values.items())
    return ('<ssd:ParameterBindings><ssd:ParameterBinding><ssd:ParameterValues>'
            f'<ssv:ParameterSet version="1.0" name="parameters"><ssv:Parameters>{params}'
            '</ssv:Parameters></ssv:ParameterSet></ssd:ParameterValues></ssd:ParameterBinding>'
            '</ssd:ParameterBindings>')


def system_structure(nc: int, ns: int, aero: str = "VortexLattice", structure_parameters=None,
                     aero_parameters=None, stop_time=None, pairing=PAIRING,
                     structure_source="resources/MembraneStructure.fmu", aero_source=None) -> str:
    """SystemStructure.ssd text coupling the structure (instance ``structure``) with an
    aerodynamic FMU (instance ``aero``): positions structure -> aero, dp aero -> structure,
    and the ``pairing`` connections of PAIRING that both have (the shape counter and the
    speed, by which the structure pairs each dp with its shape and sees the flow change)."""
    aero_source = aero_source or f"resources/{aero}.fmu"
    n_nodes, n_panels = (nc + 1) * (ns + 1), nc * ns
    xyz = [f"{a}[{k}]" for a in "xyz" for k in range(1, n_nodes + 1)]
    dp = [f"dp[{p}]" for p in range(1, n_panels + 1)]
    links = [("structure", n, "aero", n) for n in xyz] + [("aero", n, "structure", n) for n in dp]
    links += [link[:4] for link in pairing]
    connections = "".join(
        f'<ssd:Connection startElement="{a}" startConnector={quoteattr(b)} endElement="{c}" '
        f'endConnector={quoteattr(d)}/>' for a, b, c, d in links)
    ends = {"structure": {"output": [], "input": []}, "aero": {"output": [], "input": []}}
    for start, out, end, into, type_ in pairing:
        ends[start]["output"].append((out, type_))
        ends[end]["input"].append((into, type_))
    extra = {who: "".join(_connectors([n], kind, t) for kind, items in sides.items() for n, t in items)
             for who, sides in ends.items()}
    stop = "" if stop_time is None else f' stopTime="{float(stop_time)!r}"'
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<ssd:SystemStructureDescription version="1.0" name="memwing" {SSD_NS}>\n'
        '<ssd:System name="memwing">\n<ssd:Elements>\n'
        f'<ssd:Component name="structure" source={quoteattr(structure_source)} '
        'type="application/x-fmu-sharedlibrary">'
        f'<ssd:Connectors>{_connectors(xyz, "output")}{_connectors(dp, "input")}{extra["structure"]}</ssd:Connectors>'
        f'{_bindings(structure_parameters or {})}</ssd:Component>\n'
        f'<ssd:Component name="aero" source={quoteattr(aero_source)} '
        'type="application/x-fmu-sharedlibrary">'
        f'<ssd:Connectors>{_connectors(xyz, "input")}{_connectors(dp, "output")}{extra["aero"]}</ssd:Connectors>'
        f'{_bindings(aero_parameters or {})}</ssd:Component>\n'
        f'</ssd:Elements>\n<ssd:Connections>{connections}</ssd:Connections>\n{OMS_MASTER}\n</ssd:System>\n'
        f'<ssd:DefaultExperiment startTime="0.0"{stop}/>\n'
        '</ssd:SystemStructureDescription>\n'
    )


def write_ssp(fmus: dict, nc: int, ns: int, aero: str = "VortexLattice", path=None,
              structure_parameters=None, aero_parameters=None, stop_time=None, pairing=PAIRING) -> Path:
    """Write ``<aero>.ssp`` (a zip of SystemStructure.ssd and the two FMUs) next to the FMUs.
    ``fmus`` maps model names to FMU files: MembraneStructure and the aero model ``aero``
    (memwing's own, or any FMU that honours the aero contract, docs/fmus.md)."""
    path = Path(path) if path is not None else Path(fmus[aero]).parent / f"{aero}.ssp"
    ssd = system_structure(nc, ns, aero, structure_parameters, aero_parameters, stop_time, pairing)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("SystemStructure.ssd", ssd)
        z.write(fmus["MembraneStructure"], "resources/MembraneStructure.fmu")
        z.write(fmus[aero], f"resources/{aero}.fmu")
    return path


def write_osp(fmus: dict, nc: int, ns: int, aero: str = "VortexLattice", structure_parameters=None,
              aero_parameters=None, pairing=PAIRING) -> Path:
    """Write ``<aero>_OspSystemStructure.xml`` next to the FMUs: the system of :func:`write_ssp`
    in libcosim's own format. libcosim's SSP loader copies both components' connector lists
    into every connection, which takes memory quadratic in the lattice (1.7 GB at 24x24, more
    than 23 GB at 48x48); its loader of this file does not (0.1 GB at 24x24)."""
    folder = Path(fmus["MembraneStructure"]).parent
    n_nodes, n_panels = (nc + 1) * (ns + 1), nc * ns
    links = [("structure", f"{a}[{k}]", "aero", f"{a}[{k}]") for a in "xyz" for k in range(1, n_nodes + 1)]
    links += [("aero", f"dp[{p}]", "structure", f"dp[{p}]") for p in range(1, n_panels + 1)]
    links += [link[:4] for link in pairing]
    connections = "".join(f'<VariableConnection><Variable simulator="{a}" name={quoteattr(b)}/>'
                          f'<Variable simulator="{c}" name={quoteattr(d)}/></VariableConnection>' for a, b, c, d in links)

    def simulator(name, source, values):
        initial = "".join(f'<InitialValue variable={quoteattr(k)}>' + (f'<Integer value="{v}"/>' if isinstance(v, int)
                          else f'<Real value="{float(v)!r}"/>') + '</InitialValue>' for k, v in (values or {}).items())
        return (f'<Simulator name="{name}" source={quoteattr(Path(source).name)}>'
                f'<InitialValues>{initial}</InitialValues></Simulator>')

    path = folder / f"{aero}_OspSystemStructure.xml"
    path.write_text('<?xml version="1.0" encoding="UTF-8"?>\n'
                    '<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" '
                    'version="0.1"><BaseStepSize>1.0</BaseStepSize><Algorithm>fixedStep</Algorithm><Simulators>'
                    + simulator("structure", fmus["MembraneStructure"], structure_parameters)
                    + simulator("aero", fmus[aero], aero_parameters)
                    + f'</Simulators><Connections>{connections}</Connections></OspSystemStructure>\n')
    return path


def default_stop_time(ramp_steps: float) -> float:
    """The stop time of an SSP: the ramp, then the implicit iterations at most, twice (a
    Jacobi engine pairs every other step)."""
    from memwing.options import OPTIONS

    return float(ramp_steps + 2 * OPTIONS["max_iterations"].default)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--case", help="a case file (FILE.toml) or one of the paper's cases: square, "
                       "elliptic, rectangular, sail")
    which.add_argument("--case-file", dest="case", help="a case file (the same as --case FILE.toml)")
    parser.add_argument("--mesh", type=argparse_type(parse_mesh), help="lattice size NCxNS (chordwise x spanwise panels; "
                        "default: the case's)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output folder (default {DEFAULT_OUT.relative_to(ROOT)}/NAME-NCxNS)")
    parser.add_argument("--set", dest="overrides", type=argparse_type(parse_override), action="append", default=[],
                        metavar="KEY=VALUE", help="override a case-file key, e.g. flow.alpha_deg=10 "
                        "or alpha_deg=10 (repeatable)")
    parser.add_argument("--ssp", action="store_true", help="also write VortexLattice.ssp and UniformPressure.ssp")
    parser.add_argument("--ramp-steps", type=float, default=RAMP_TIME,
                        help="ramp_time of the aero FMU and the structure in the SSP files (steps of size 1)")
    parser.add_argument("--relaxation", type=float, default=1.0,
                        help="factor on the structure's Newton increments (Eq. 2c) in the SSP files")
    parser.add_argument("--stop-time", type=float, default=None, help="stopTime of the SSP's DefaultExperiment "
                        "(default: the ramp, then twice the implicit iterations at most, max_iterations)")
    parser.add_argument("--aero-fmu", type=Path, default=None, metavar="PATH",
                        help="with --ssp: couple MembraneStructure with this aero FMU (any FMU "
                             "that honours the contract of docs/fmus.md) in MODEL.ssp")
    parser.add_argument("--aero-script", type=Path, default=None, metavar="PATH",
                        help="build only this aerodynamic slave script (an AeroSlave subclass, "
                             "docs/aero_models.md) with memwing's plumbing, instead of memwing's FMUs")
    args = parser.parse_args(argv)
    if args.aero_script and args.ssp:
        parser.error("--ssp writes the systems of memwing's own FMUs; it does not take --aero-script "
                     "(build the script first, then give its FMU with --ssp --aero-fmu)")
    if args.aero_fmu and not args.ssp:
        parser.error("--aero-fmu is the aero model of the SSP file: give --ssp too")
    from memwing import cases

    overrides = dict(args.overrides)
    if args.mesh:
        overrides.update({"mesh.nc": args.mesh[0], "mesh.ns": args.mesh[1]})
    try:
        case = cases.load(args.case, overrides)[0]
        if case.analysis != "rigid":
            case.membrane()                 # the supports, checked before the build
        if args.aero_script:
            path = build_aero(args.aero_script, case, out=args.out)
            fmus = {path.stem: path}
        else:
            fmus = build(case, args.out)
    except (KeyError, ValueError, TypeError) as exc:
        print(f"build_fmus: cannot build case {args.case!r}: {exc}", file=sys.stderr)
        return 2
    nc, ns = case.mesh.nc, case.mesh.ns
    for name, path in fmus.items():
        print(f"{name}: {path}")
    if args.ssp:
        aeros = {name: {"ramp_time": args.ramp_steps, **({"V_ref": case.V_final} if name == "UniformPressure" else {})}
                 for name in AERO_MODELS}
        if args.aero_fmu:
            try:
                name, parameters = _foreign_aero(args.aero_fmu, case, nc, ns, args.ramp_steps)
            except ValueError as exc:
                print(f"build_fmus: {exc}", file=sys.stderr)
                return 2
            if "ramp_time" not in parameters:
                print(f"build_fmus: {name} has no ramp_time: a master that knows nothing of velocity "
                      "stepping will apply the full speed at once", file=sys.stderr)
            fmus[name] = args.aero_fmu
            aeros = {name: parameters}
        stop = args.stop_time if args.stop_time is not None else default_stop_time(args.ramp_steps)
        for aero, aero_parameters in aeros.items():
            links = PAIRING if aero in AERO_MODELS else _pairing(args.aero_fmu)
            structure = {"relaxation": args.relaxation, "coupling": 1, "ramp_time": args.ramp_steps}
            ssp = write_ssp(fmus, nc, ns, aero, path=Path(fmus["MembraneStructure"]).parent / f"{aero}.ssp",
                            structure_parameters=structure, aero_parameters=aero_parameters, stop_time=stop,
                            pairing=links)
            print(f"SSP {aero}: {ssp}")
            if aero in AERO_MODELS:      # (a foreign aero FMU lives elsewhere than the folder's FMUs)
                print(f"libcosim {aero}: {write_osp(fmus, nc, ns, aero, structure, aero_parameters, links)}")
    return 0


def _pairing(path: Path) -> tuple:
    """The connections of PAIRING that the aero FMU at ``path`` has variables for."""
    from orchestrator.fmu import read_interface

    names = {v.name for v in read_interface(path).variables}
    return tuple(link for link in PAIRING if (link[1] if link[0] == "aero" else link[3]) in names)


def _foreign_aero(path: Path, case, nc: int, ns: int, ramp_steps: float) -> tuple[str, dict]:
    """The model name of the aero FMU at ``path`` and the case's parameters it has (and
    ramp_time = ramp_steps if it has one); ValueError if it is no FMU or is built for
    another lattice."""
    from fmpy import read_model_description

    from memwing.cases import fmu_parameters

    try:
        description = read_model_description(str(path))
    except Exception as exc:
        raise ValueError(f"--aero-fmu {path}: not a readable FMU ({type(exc).__name__}: {exc})") from None
    variables = {v.name: v for v in description.modelVariables}
    lattice = tuple(int(variables[k].start) if k in variables else None for k in ("nc", "ns"))
    if lattice != (nc, ns):
        raise ValueError(f"--aero-fmu {path}: built for the lattice nc, ns = {lattice}, not {nc}x{ns}")
    parameters = {k: v for k, v in fmu_parameters(case, description.modelName).items() if k in variables}
    if "ramp_time" in variables:
        parameters["ramp_time"] = ramp_steps
    return description.modelName, parameters


if __name__ == "__main__":
    sys.exit(main())
