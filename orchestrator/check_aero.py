"""Does an FMU fit memwing's aerodynamic contract? (docs/fmus.md, "A third-party aerodynamic FMU")

    memwing check-aero PATH.fmu            # or: python -m orchestrator.check_aero PATH.fmu

:func:`check` returns the problems found (empty: conformant); :func:`main` prints every
check as passed, failed or skipped with what is wrong and exits 0 if all pass, 1 if one
fails, 2 for a file that is not an FMU. The checks (docs/aero_models.md lists them):

1. the file is an FMU (a zip archive with a readable ``modelDescription.xml``);
2. fmpy's validation (``fmpy.validation.validate_fmu``) finds no problem;
3. FMI 2.0 co-simulation;
4. Integer parameters ``nc``, ``ns`` with start values >= 1;
5. inputs ``x[1..Nn]``, ``y[..]``, ``z[..]`` (Nn = (nc+1)(ns+1)) and ``V_inf``, output
   ``dp[1..Np]`` (Np = nc*ns): Real, the right causality, value references consecutive in
   index order; every output ``initial="exact"``; declared units m, m/s, Pa; the optional
   ``CL``, ``CDi``, ``CM_le`` Real outputs, ``ramp_time`` a parameter;
6. it loads and initializes in this process (fmpy), ``alpha`` set to 5 deg if it has one;
7. on a flat rectangular plate (chord 1, span 4, in the x-y plane, nodes numbered
   k = j*(nc+1) + i) at V_inf = 10: the step succeeds, dp is finite, the lift
   sum(dp * area) is positive (dp = p_lower - p_upper along +z; skipped without ``alpha``),
   and so is CL if it has one;
8. with canGetAndSetFMUstate: get the state, step at another speed, set the state, step at
   V_inf = 10 again: every output as before, bit for bit;
9. at V_inf = 0, dp is zero (an FMU may refuse the zero speed with fmi2Discard instead).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

PASSED, FAILED, SKIPPED = "passed", "failed", "skipped"
ALPHA_DEG = 5.0
V_CHECK, V_OTHER = 10.0, 6.0
CHORD, SPAN = 1.0, 4.0
STATUS = {1: "fmi2Warning", 2: "fmi2Discard", 3: "fmi2Error", 4: "fmi2Fatal", 5: "fmi2Pending"}
UNITS = {"x": "m", "y": "m", "z": "m", "V_inf": "m/s", "dp": "Pa"}


@dataclass
class Result:
    name: str
    status: str
    message: str

    def __str__(self):
        return f"{self.status:8} {self.name}: {self.message}"


def check(path) -> list[str]:
    """The problems of the FMU at ``path`` as a memwing aero FMU; empty if it conforms."""
    return [f"{r.name}: {r.message}" for r in run_checks(path) if r.status == FAILED]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="memwing check-aero", description=__doc__.split("\n\n")[0])
    parser.add_argument("fmu", type=Path, help="the aerodynamic FMU to check")
    args = parser.parse_args(None if argv is None else [str(a) for a in argv])
    results = run_checks(args.fmu)
    for result in results:
        print(result)
    if results[0].status == FAILED:           # not an FMU: nothing else was checked
        return 2
    failed = [r for r in results if r.status == FAILED]
    skipped = sum(r.status == SKIPPED for r in results)
    print(f"{args.fmu}: " + (f"{len(failed)} of {len(results)} checks failed" if failed else
                             f"conforms ({len(results) - skipped} checks passed, {skipped} skipped)"))
    return 1 if failed else 0


# ------------------------------------------------------------------------ the checks
def run_checks(path) -> list[Result]:
    """Every check, in order, as :class:`Result` (name, passed/failed/skipped, message)."""
    results: list[Result] = []

    def add(name, problems, passed_message, status=None):
        problems = [p for p in problems if p]
        results.append(Result(name, status or (FAILED if problems else PASSED),
                              "; ".join(problems) if problems else passed_message))
        return not problems

    path = Path(path)
    md, problem = _read(path)
    if not add("FMU archive", [problem], f"{path.name} is a zip archive with a modelDescription.xml"):
        return results
    try:
        from fmpy.validation import validate_fmu

        found = validate_fmu(str(path))
    except Exception as exc:
        found = [f"fmpy's validation failed: {type(exc).__name__}: {exc}"]
    add("fmpy validation", found, "validate_fmu found no problem")
    cs = md.coSimulation is not None
    kind_ok = add("FMI 2.0 co-simulation", [
        md.fmiVersion != "2.0" and f"fmiVersion is {md.fmiVersion!r}, expected '2.0'",
        not cs and "the FMU has no CoSimulation element (model exchange only)"],
        f"fmiVersion 2.0, CoSimulation (modelIdentifier {md.coSimulation.modelIdentifier if cs else '?'})")

    variables = {v.name: v for v in md.modelVariables}
    nc, ns, problems = _lattice(variables)
    lattice_ok = add("Integer parameters nc, ns", problems, f"nc = {nc}, ns = {ns}")
    interface_ok = lattice_ok
    if lattice_ok:
        n_nodes, n_panels = (nc + 1) * (ns + 1), nc * ns
        problems = [q for axis in "xyz" for q in _array(variables, axis, n_nodes, "input", "(nc+1)*(ns+1)")]
        problems += _scalar(variables, "V_inf", "input")
        interface_ok &= add("inputs x, y, z, V_inf", problems,
                            f"x, y, z[1..{n_nodes}] and V_inf are Real inputs, references in index order")
        interface_ok &= add("output dp", _array(variables, "dp", n_panels, "output", "nc*ns"),
                            f"dp[1..{n_panels}] are Real outputs, references in index order")
    else:
        add("inputs x, y, z, V_inf", [], "needs nc, ns", SKIPPED)
        add("output dp", [], "needs nc, ns", SKIPPED)
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    inexact = [v.name for v in outputs if v.initial != "exact"]
    add('outputs initial="exact"', [inexact and f"{len(inexact)} output(s) without initial=\"exact\": "
                                    f"{_some(inexact)} (initial={variables[inexact[0]].initial!r})"],
        f"all {len(outputs)} outputs are initial=\"exact\"")
    add("units", _units(variables), "declared units are m (x, y, z), m/s (V_inf), Pa (dp)")
    add("optional variables", _optional(variables), _optional_summary(variables))

    run = ["load and initialize", f"flat plate at V_inf = {V_CHECK:g}", "lift is positive",
           "state round trip", "dp at V_inf = 0"]
    if not (kind_ok and interface_ok):
        for name in run:
            add(name, [], "the interface checks above failed", SKIPPED)
        return results
    _run(path, md, variables, nc, ns, add, run)
    return results


def _read(path: Path):
    if not path.is_file():
        return None, f"{path} does not exist or is not a file"
    if not zipfile.is_zipfile(path):
        return None, f"{path} is not an FMU: not a zip archive"
    try:
        with zipfile.ZipFile(path) as z:
            if "modelDescription.xml" not in z.namelist():
                return None, f"{path} is not an FMU: the archive has no modelDescription.xml"
        from fmpy import read_model_description

        return read_model_description(str(path), validate=False), None
    except Exception as exc:
        return None, f"{path} is not an FMU: cannot read its modelDescription.xml: {type(exc).__name__}: {exc}"


def _some(names, n=5):
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "")


def _lattice(variables):
    values, problems = {}, []
    for name in ("nc", "ns"):
        v = variables.get(name)
        if v is None:
            problems.append(f"{name} is missing (an Integer parameter stating the lattice)")
        elif v.type != "Integer":
            problems.append(f"{name} is {v.type}, expected Integer")
        elif v.causality != "parameter":
            problems.append(f"{name} has causality {v.causality!r}, expected 'parameter'")
        elif not (str(v.start).strip().isdigit() and int(v.start) >= 1):
            problems.append(f"{name} has start value {v.start!r}, expected the lattice size >= 1")
        else:
            values[name] = int(v.start)
    return values.get("nc"), values.get("ns"), problems


def _array(variables, name, size, causality, formula):
    """What is wrong with the Real array name[1..size] of the given causality."""
    items = {}
    for v in variables.values():
        m = re.fullmatch(rf"{re.escape(name)}\[(\d+)\]", v.name)
        if m:
            items[int(m.group(1))] = v
    if not items:
        return [f"{name} is missing: no variables {name}[1..{size}]"
                + (f" ({name} is a scalar)" if name in variables else "")]
    problems = []
    if len(items) != size:
        problems.append(f"{name} has {len(items)} entries, expected {formula} = {size}")
    elif sorted(items) != list(range(1, size + 1)):
        problems.append(f"{name} is indexed {min(items)}..{max(items)}, expected 1..{size}")
    for attribute, wanted in (("type", "Real"), ("causality", causality)):
        wrong = [(k, getattr(v, attribute)) for k, v in sorted(items.items()) if getattr(v, attribute) != wanted]
        if wrong:
            labels = [f"{name}[{k}]" for k, _ in wrong]
            problems.append(f"{_some(labels, 3)} {'has' if len(wrong) == 1 else 'have'} {attribute} "
                            f"{wrong[0][1]!r}, expected {wanted!r}")
    refs = [items[k].valueReference for k in sorted(items)]
    jumps = [k for k in range(1, len(refs)) if refs[k] != refs[k - 1] + 1]
    if jumps:
        k = jumps[0]
        index = sorted(items)
        problems.append(f"value references of {name} are not consecutive in index order: "
                        f"{name}[{index[k]}] has {refs[k]} after {name}[{index[k - 1]}] with {refs[k - 1]}")
    return problems


def _scalar(variables, name, causality):
    v = variables.get(name)
    if v is None:
        return [f"{name} is missing (a Real {causality})"]
    return [v.type != "Real" and f"{name} is {v.type}, expected Real",
            v.causality != causality and f"{name} has causality {v.causality!r}, expected {causality!r}"]


def _units(variables):
    problems = []
    for v in variables.values():
        base = v.name.split("[")[0]
        wanted = UNITS.get(base)
        unit = getattr(v, "unit", None) or (v.declaredType.unit if getattr(v, "declaredType", None) else None)
        if wanted and unit and unit != wanted:
            problems.append(f"{v.name} has unit {unit!r}, expected {wanted!r}")
    return problems[:3] + ([f"... ({len(problems)} in all)"] if len(problems) > 3 else [])


OPTIONAL_OUTPUTS = ("CL", "CDi", "CM_le")


def _optional(variables):
    problems = [q for name in OPTIONAL_OUTPUTS if name in variables for q in _scalar(variables, name, "output")]
    if "ramp_time" in variables:
        v = variables["ramp_time"]
        problems.append(v.causality != "parameter" and
                        f"ramp_time has causality {v.causality!r}, expected 'parameter'")
    if "alpha" in variables:
        v = variables["alpha"]
        problems.append(v.causality not in ("parameter", "input") and
                        f"alpha has causality {v.causality!r}, expected 'parameter'")
    return problems


def _optional_summary(variables):
    have = [n for n in OPTIONAL_OUTPUTS + ("ramp_time", "alpha", "V_used") if n in variables]
    return f"has {', '.join(have)}" if have else "none of CL, CDi, CM_le, ramp_time, alpha"


def _flat_plate(nc, ns):
    """Nodes of a flat nc x ns rectangle (chord CHORD, span SPAN, x-y plane) and panel areas."""
    import numpy as np

    from memwing.mesh import panel_normals, rectangle

    m = rectangle(CHORD, SPAN, nc, ns)
    return m.nodes, 0.5 * np.linalg.norm(panel_normals(m.grid()), axis=-1).ravel()


def _run(path, md, variables, nc, ns, add, names):
    """The checks that load the FMU and step it (``names``, in order)."""
    import numpy as np

    from orchestrator.fmu import FMUStepError, LoadedFMU, master_parameters

    load_name, plate_name, lift_name, state_name, zero_name = names
    alpha = variables.get("alpha")
    parameters = {}
    if alpha is not None and alpha.type == "Real":
        parameters["alpha"] = ALPHA_DEG if (alpha.unit or "") == "deg" else math.radians(ALPHA_DEG)
    fmu = None
    try:
        fmu = LoadedFMU(path, instance_name="check_aero")
        fmu.initialize(parameters={**master_parameters(fmu), **parameters})   # the speed as it is set
    except Exception as exc:
        reasons = [] if fmu is None else [t for s, t in fmu.messages if s >= 2]
        add(load_name, [f"{type(exc).__name__}: {exc}" + (f" ({' | '.join(reasons)})" if reasons else "")],
            "")
        for name in names[1:]:
            add(name, [], "the FMU did not load", SKIPPED)
        if fmu is not None:
            _close(fmu)
        return
    try:
        add(load_name, [], "instantiated and initialized" +
            (f" with alpha = {ALPHA_DEG:g} deg" if parameters else " (it has no alpha parameter)"))
        nodes, area = _flat_plate(nc, ns)
        for c, axis in enumerate("xyz"):
            fmu.set(axis, nodes[:, c])
        real_outputs = [v.valueReference for v in md.modelVariables
                        if v.causality == "output" and v.type == "Real"]
        int_outputs = [v.valueReference for v in md.modelVariables
                       if v.causality == "output" and v.type in ("Integer", "Boolean")]

        def outputs():
            ints = fmu.fmu.getInteger(int_outputs) if int_outputs else []
            return np.array(fmu.fmu.getReal(real_outputs), dtype=float), np.array(ints)

        clock = [0.0]     # the communication point: steps of 1, back in time with a state

        def step(V, t=None):
            """None if the step succeeds, else an FMUStepError whose text is the logged reason."""
            clock[0] = clock[0] if t is None else t
            fmu.set("V_inf", V)
            seen = len(fmu.messages)
            try:
                fmu.step(clock[0], 1.0)
            except FMUStepError as exc:
                reasons = [text for status, text in fmu.messages[seen:] if status >= 2]
                return FMUStepError(" | ".join(reasons) or "no reason logged", exc.status)
            clock[0] += 1.0
            return None

        failed = step(V_CHECK)
        dp = fmu.get("dp")
        where = f"on a flat {CHORD:g} x {SPAN:g} plate at V_inf = {V_CHECK:g}"
        if failed is not None:
            add(plate_name, [f"fmi2DoStep {where} returned {STATUS.get(failed.status, failed.status)}: {failed}"], "")
            for name in names[2:]:
                add(name, [], f"the step at V_inf = {V_CHECK:g} failed", SKIPPED)
            return
        bad = np.flatnonzero(~np.isfinite(dp))
        add(plate_name, [bad.size and f"dp is not finite {where}: dp[{bad[0] + 1}] = {dp[bad[0]]}"
                         + (f" ({bad.size} entries)" if bad.size > 1 else "")],
            f"the step succeeds, dp is finite (|dp| <= {np.abs(dp).max():.4g} Pa)")
        if not parameters:
            add(lift_name, [], "the FMU has no alpha parameter: the sign of the lift is not checked", SKIPPED)
        else:
            lift = float(np.sum(dp * area))
            problems = [not lift > 0 and
                        f"the lift sum(dp*area) = {lift:.4g} N at alpha = {ALPHA_DEG:g} deg {where} is not "
                        "positive: dp must be p_lower - p_upper, positive along the panel normal (+z)"]
            text = f"sum(dp*area) = {lift:.4g} N"
            if "CL" in variables:
                CL = fmu.get("CL")
                problems.append(not CL > 0 and f"CL = {CL:.4g} at alpha = {ALPHA_DEG:g} deg, expected > 0")
                text += f", CL = {CL:.4g}"
            add(lift_name, problems, text + f" at alpha = {ALPHA_DEG:g} deg")

        if not md.coSimulation.canGetAndSetFMUstate:
            add(state_name, [], "canGetAndSetFMUstate is false (memwing's master then cannot roll back)",
                SKIPPED)
        else:
            add(state_name, _round_trip(fmu, step, clock, outputs, md), "get state, step at V_inf = "
                f"{V_OTHER:g}, set state, step at V_inf = {V_CHECK:g}: every output as before, bit for bit")

        failed = step(0.0)
        if failed is None:
            dp0 = fmu.get("dp")
            nonzero = np.flatnonzero(dp0 != 0)
            add(zero_name, [nonzero.size and f"dp is not zero at V_inf = 0: dp[{nonzero[0] + 1}] = "
                            f"{dp0[nonzero[0]]:.4g} ({nonzero.size} nonzero entries)"], "dp = 0")
        elif failed.status == 2:
            add(zero_name, [], f"the FMU refuses V_inf = 0 with fmi2Discard ({failed}); a master must "
                "not ask for zero speed")
        else:
            add(zero_name, [f"fmi2DoStep at V_inf = 0 returned {STATUS.get(failed.status, failed.status)}: "
                            f"{failed}"], "")
    except Exception as exc:     # the FMU misbehaved in a way no check foresaw: say so, no traceback
        add("running the FMU", [f"{type(exc).__name__}: {exc}"], "")
    finally:
        _close(fmu)


def _round_trip(fmu, step, clock, outputs, md):
    import numpy as np

    names = [v.name for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
    try:
        state = fmu.get_state()
    except Exception as exc:
        return [f"fmi2GetFMUstate failed although canGetAndSetFMUstate is true: {exc}"]
    try:
        t = clock[0]
        failed = step(V_CHECK)
        if failed is not None:
            return [f"a second step at V_inf = {V_CHECK:g} failed: {failed}"]
        first = outputs()
        failed = step(V_OTHER)
        if failed is not None:
            return [f"a step at V_inf = {V_OTHER:g} failed: {failed}"]
        try:
            fmu.set_state(state)
        except Exception as exc:
            return [f"fmi2SetFMUstate failed: {exc}"]
        failed = step(V_CHECK, t)
        if failed is not None:
            return [f"the step at V_inf = {V_CHECK:g} after fmi2SetFMUstate failed: {failed}"]
        again = outputs()
    finally:
        try:
            fmu.free_state(state)
        except Exception:
            pass
    problems = []
    differ = np.flatnonzero(~((first[0] == again[0]) | (np.isnan(first[0]) & np.isnan(again[0]))))
    if differ.size:
        k = differ[0]
        problems.append(f"after fmi2SetFMUstate the step at V_inf = {V_CHECK:g} gives other outputs: "
                        f"{names[k]} = {again[0][k]!r}, before {first[0][k]!r} ({differ.size} outputs differ)")
    if first[1].size and not np.array_equal(first[1], again[1]):
        problems.append("after fmi2SetFMUstate the Integer outputs differ")
    return problems


def _close(fmu):
    try:
        fmu.close()
    except Exception:
        pass


if __name__ == "__main__":
    sys.exit(main())
