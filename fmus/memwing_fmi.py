"""FMI plumbing shared by the memwing slaves (no physics here).

Every memwing FMU bundles this module next to its slave module, plus the ``memwing``
package under ``memwing_lib/`` and the build's ``memwing_case.json``. It provides

* :class:`Quantity`, a pythonfmu ``Real`` that carries ``unit`` and ``displayUnit``;
* :class:`BufferedSlave`, an ``Fmi2Slave`` whose Real variables all live in one numpy
  buffer indexed by value reference, so ``get_real``/``set_real`` slice it instead of
  calling one getter per value; whose FMU state holds that buffer, the Integer
  variables and the library object's own state (``model_state``/``restore_model``);
  and whose ``do_step`` and initialization log failures through the FMI logger and
  answer fmi2Discard instead of raising (a Python exception would surface as
  fmi2Fatal in pythonfmu's C wrapper);
* :class:`AeroSlave`, the interface every memwing aerodynamic FMU shares (node
  positions and ``V_inf`` in, panel pressures out, the ``ramp_time`` velocity ramp).
* :func:`release_guard_at_exit`, which lets any host (C or Python) exit cleanly despite
  pythonfmu 0.7's interpreter guard.

All memwing FMUs of one build carry identical copies of this module; when several are
loaded into one interpreter the first copy imported serves them all.
"""

from __future__ import annotations

import io
import json
import os
import sys
from typing import Any, Dict, List
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status

_HERE = os.path.dirname(os.path.abspath(__file__))
CASE_FILE = "memwing_case.json"
RAMP_TIME = 20.0      # the speed ramp an engine that knows nothing of velocity stepping gets
COMPILED_OPTIONS = {-1: None, 0: False, 1: True}   # compiled_kernels -> the library's compiled=
LIB_DIR = "memwing_lib"


def ensure_memwing():
    """Import ``memwing``, from the host's environment if it has one, else the bundled copy."""
    try:
        import memwing  # noqa: F401
    except ImportError:
        sys.path.append(os.path.join(_HERE, LIB_DIR))
        import memwing  # noqa: F401
    return sys.modules["memwing"]


ensure_memwing()

# FMU binaries whose interpreter guard is released by a C atexit handler (real paths)
_GUARDS_RELEASED_AT_EXIT: set = set()


def release_guard_at_exit(resources) -> List[str]:
    """In any host on Linux (a C/C++ master, or a Python process driving the FMUs through
    fmpy, ``fmpy.ssp``, libcosim or ``orchestrator.fmu``), release the interpreter guard of
    the FMU binaries under ``resources/..`` at exit, before the C++ runtime destroys it;
    returns the binaries newly registered. Never raises.

    pythonfmu 0.7's binary holds its guard in a static ``std::shared_ptr``; at exit the
    runtime destroys it and the binary's ELF destructor then calls
    ``finalizePythonInterpreter``, which releases the destroyed pointer's control block a
    second time (docs/fmus.md, "Exiting a process that loaded them"). The binary's own
    ``finalizePythonInterpreter``, registered here with libc's ``__cxa_atexit`` (a raw C
    function pointer: a Python callback would hold the GIL that ``Py_Finalize`` needs), runs
    before that destructor, which was registered when the binary was loaded, and leaves it
    a null pointer. The binary is pinned (``RTLD_NODELETE``) so that the handler stays
    mapped whatever the host unloads.

    A Python host needs it as much as a C one: exit handlers run after ``Py_FinalizeEx``,
    and there the guard only drops the static reference (Python was not started by the
    binary, so its thread has nothing to finalize). Without it, a script that drives the
    FMUs with fmpy's ``FMU2Slave`` (``freeInstance`` or not) or ``fmpy.ssp.simulate_ssp``
    writes into a freed chunk at every exit, and glibc aborts now and then
    ("corrupted double-linked list")."""
    if not sys.platform.startswith("linux") or not resources:
        return []
    import ctypes

    registered = []
    try:
        binaries = os.path.join(os.path.dirname(os.path.realpath(os.path.normpath(resources))),
                                "binaries") + os.sep
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            mapped = {parts[5].strip() for parts in (line.split(None, 5) for line in maps)
                      if len(parts) == 6}
        libraries = sorted({os.path.realpath(path) for path in mapped if path.endswith(".so")})
        cxa_atexit = ctypes.CDLL(None).__cxa_atexit
        cxa_atexit.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        cxa_atexit.restype = ctypes.c_int
    except Exception:   # a host that exits uncleanly is better than an FMU that fails
        return registered
    for path in libraries:
        if not path.startswith(binaries) or path in _GUARDS_RELEASED_AT_EXIT:
            continue
        try:
            # loaded by the host already: RTLD_NOLOAD only finds it, RTLD_NODELETE pins it
            binary = ctypes.CDLL(path, mode=os.RTLD_NOW | os.RTLD_NOLOAD | os.RTLD_NODELETE)
            hook = binary.finalizePythonInterpreter
            if cxa_atexit(ctypes.cast(hook, ctypes.c_void_p).value, None, None) == 0:
                _GUARDS_RELEASED_AT_EXIT.add(path)
                registered.append(path)
        except Exception:   # not loaded, or not a pythonfmu binary
            continue
    return registered


# unit name -> (SI base-unit exponents, display units {name: factor to the unit})
UNITS = {
    "m": ({"m": 1}, {}),
    "m2": ({"m": 2}, {}),
    "m/s": ({"m": 1, "s": -1}, {}),
    "s": ({"s": 1}, {}),
    "Pa": ({"kg": 1, "m": -1, "s": -2}, {}),
    "N.m": ({"kg": 1, "m": 2, "s": -2}, {}),
    "kg/m3": ({"kg": 1, "m": -3}, {}),
    "rad": ({"rad": 1}, {"deg": np.pi / 180.0}),
    "1": ({}, {}),
}


class Quantity(Real):
    """A Real variable with a unit (and optional display unit) in modelDescription.xml."""

    def __init__(self, name, unit=None, display_unit=None, **kwargs):
        super().__init__(name, **kwargs)
        if unit is not None and unit not in UNITS:
            raise ValueError(f"unit {unit!r} of {name} is not in memwing_fmi.UNITS")
        self.unit = unit
        self.display_unit = display_unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        real = node.find("Real")
        if self.unit is not None:
            real.set("unit", self.unit)
        if self.display_unit is not None:
            real.set("displayUnit", self.display_unit)
        return node


def _flatten(prefix: str, value, out: Dict[str, np.ndarray]):
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(f"{prefix}/{key}", item, out)
    elif value is None:
        out[prefix + "#none"] = np.zeros(0)
    else:
        out[prefix] = np.asarray(value)


def _unflatten(arrays) -> Dict[str, Any]:
    state: Dict[str, Any] = {}
    for key in arrays.files:
        value = arrays[key]
        if key.endswith("#none"):
            key, value = key[: -len("#none")], None
        elif value.ndim == 0:
            value = value.item()
        node = state
        parts = key.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return state


class BufferedSlave(Fmi2Slave):
    """Fmi2Slave with numpy-buffered Real variables, full FMU state and non-fatal errors.

    Subclasses register variables with :meth:`add_real` / :meth:`add_integer` in
    ``__init__`` (which stays cheap: it also runs at build time), build their library
    object in :meth:`initialize_model` and do their work in :meth:`step`.
    """

    author = "memwing"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        release_guard_at_exit(self.resources)   # any host: a clean exit
        self._starts: List[float] = []
        self._slices: Dict[str, slice] = {}
        self._arrays = set()
        self._real_of_vr: List[int] = []       # buffer index per value reference, -1 if not Real
        self._outputs = np.zeros(0, dtype=bool)  # per buffer index: an output?
        self._int_names: List[str] = []
        self.failure: str | None = None
        self._frozen = None                    # after initialization: fixed parameters
        self.steps_done = 0
        self.model = None
        self.case_info = self._read_case()
        self.nc = int(self.case_info["nc"])
        self.ns = int(self.case_info["ns"])
        self.n_nodes = (self.nc + 1) * (self.ns + 1)
        self.n_panels = self.nc * self.ns
        self.add_integer("nc", "chordwise panels of the lattice (fixed when the FMU is built)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        self.add_integer("ns", "spanwise panels of the lattice (fixed when the FMU is built)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)

    # ----------------------------------------------------------------- case data
    def _read_case(self) -> dict:
        folders = [self.resources] if self.resources else []
        folders.append(_HERE)
        for folder in folders:
            path = os.path.join(folder, CASE_FILE)
            if os.path.exists(path):
                with open(path, encoding="utf-8") as f:
                    return json.load(f)
        raise FileNotFoundError(f"{CASE_FILE} not found in the FMU resources {folders}")

    def case(self, **fields):
        """The memwing case this FMU was built for (a :class:`memwing.cases.Case`), with
        some of its fields replaced."""
        from dataclasses import replace

        from memwing.cases import Case

        return replace(Case.from_dict(self.case_info), **fields)

    # ------------------------------------------------------------- registration
    def add_real(self, name, size=None, start=0.0, unit=None, description=None,
                 causality=Fmi2Causality.local, variability=None, initial=None,
                 display_unit=None):
        """Register a Real scalar (``size`` None) or the array ``name[1..size]``."""
        if causality == Fmi2Causality.output and initial is None:
            initial = Fmi2Initial.exact
        if variability is None:
            variability = (Fmi2Variability.fixed if causality == Fmi2Causality.parameter
                           else Fmi2Variability.continuous)
        count = 1 if size is None else int(size)
        starts = np.broadcast_to(np.asarray(start, dtype=float), (count,))
        first = len(self._starts)
        self._slices[name] = slice(first, first + count)
        if size is not None:
            self._arrays.add(name)
        self._starts.extend(float(s) for s in starts)
        for k in range(count):
            index = first + k
            label = name if size is None else f"{name}[{k + 1}]"
            text = description if size is None else f"{description} ({k + 1} of {count})"
            var = Quantity(label, unit=unit, display_unit=display_unit, description=text,
                           causality=causality, variability=variability, initial=initial,
                           getter=lambda i=index: self._buf[i],
                           setter=lambda v, i=index: self._buf.__setitem__(i, v))
            self._real_of_vr.append(index)
            self.register_variable(var, nested=False)
        self._buf = np.array(self._starts, dtype=float)
        self._outputs = np.append(self._outputs, np.full(count, causality == Fmi2Causality.output))

    def add_integer(self, name, description, causality=Fmi2Causality.output,
                    variability=Fmi2Variability.discrete):
        initial = Fmi2Initial.exact if causality == Fmi2Causality.output else None
        self._int_names.append(name)
        self._real_of_vr.append(-1)
        self.register_variable(Integer(name, description=description, causality=causality,
                                       variability=variability, initial=initial), nested=False)

    def add_boolean(self, name, description, causality=Fmi2Causality.output,
                    variability=Fmi2Variability.discrete):
        """A Boolean variable held in the attribute ``name`` (outputs only here: initial exact)."""
        initial = Fmi2Initial.exact if causality == Fmi2Causality.output else None
        self._int_names.append(name)            # (its value goes into the FMU state with the Integers)
        self._real_of_vr.append(-1)
        self.register_variable(Boolean(name, description=description, causality=causality,
                                       variability=variability, initial=initial), nested=False)

    def add_compiled_kernels(self, what: str):
        """The fixed Integer parameter ``compiled_kernels``: which implementation of ``what``
        runs (read by :meth:`compiled_option`)."""
        from memwing.compiled import COMPILED_FROM

        self.compiled_kernels = -1
        self.add_integer("compiled_kernels", f"the {what}: -1 = compiled by numba from {COMPILED_FROM} "
                         "on, NumPy's below; 0 = NumPy's; 1 = compiled wherever numba runs (NumPy's and "
                         "a logged warning where it does not)",
                         causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)

    def compiled_option(self, kernels, name: str):
        """The ``compiled=`` option of the library object that ``compiled_kernels`` asks for:
        None (-1, by size), False (0) or True (1; False, logged, where ``kernels()``, the
        loader of ``memwing.<name>``, finds that they do not run here)."""
        from memwing.compiled import unavailable

        code = self.compiled_kernels
        if code not in COMPILED_OPTIONS:
            raise ValueError(f"compiled_kernels must be -1, 0 or 1, got {code}")
        if code == 1 and kernels() is None:
            self.log(f"{self.modelName} '{self.instance_name}': compiled kernels unavailable "
                     f"({unavailable(name)}); NumPy's are used", Fmi2Status.warning)
            return False
        return COMPILED_OPTIONS[code]

    def value(self, name):
        """Current value of a registered Real: a float, or a copy of the array."""
        sl = self._slices[name]
        return self._buf[sl].copy() if name in self._arrays else float(self._buf[sl.start])

    def put(self, name, values):
        self._buf[self._slices[name]] = values

    # ----------------------------------------------------------- fast accessors
    def _real_index(self, vrs):
        """Buffer positions of value references; -1 (logged at fmi2Error) for those that do
        not exist or are not Real. Never raises: an exception escaping into pythonfmu 0.7's
        accessors becomes fmi2Fatal and corrupted the host interpreter (a later garbage
        collection segfaulted)."""
        vrs = np.fromiter(vrs, dtype=np.int64, count=len(vrs))  # faster than asarray on lists
        table = self._vr_table
        idx = np.full(vrs.size, -1, dtype=np.int64)
        known = (vrs >= 0) & (vrs < table.size)
        idx[known] = table[vrs[known]]
        if (idx < 0).any():
            missing, not_real = vrs[~known].tolist(), vrs[known & (idx < 0)].tolist()
            self.log(f"a master asked for value references that do not exist {missing} or are "
                     f"not Real variables {not_real}: ignored (NaN when read)", Fmi2Status.error)
        return idx

    @property
    def _vr_table(self):
        table = getattr(self, "_vr_table_cache", None)
        if table is None or table.size != len(self._real_of_vr):
            table = self._vr_table_cache = np.asarray(self._real_of_vr, dtype=np.int64)
        return table

    def get_real(self, vrs):
        if len(vrs) == 1 and 0 <= vrs[0] < len(self._real_of_vr) and self._real_of_vr[vrs[0]] >= 0:
            # one variable (pythonfmu asks so for each start value when it builds the FMU:
            # 150,000 times at 100 x 100), without the arrays of the general path
            return [float(self._buf[self._real_of_vr[vrs[0]]])]
        idx = self._real_index(vrs)
        return np.where(idx >= 0, self._buf[np.maximum(idx, 0)], np.nan).tolist()

    def set_real(self, vrs, values):
        idx = self._real_index(vrs)
        values = np.fromiter(values, dtype=float, count=len(values))
        keep = idx >= 0
        if not keep.all():
            vrs, idx, values = [vr for vr, k in zip(vrs, keep) if k], idx[keep], values[keep]
        refused = self._outputs[idx] if self._frozen is None else self._outputs[idx] | self._frozen[idx]
        if refused.any():
            names = sorted({self.vars[int(vr)].name for vr, f in zip(vrs, refused) if f})
            self.log(f"output(s) or fixed parameter(s) {names[:10]} cannot be set (fixed parameters "
                     "only before initialization ends); the new value is ignored", Fmi2Status.error)
            idx, values = idx[~refused], values[~refused]
        self._buf[idx] = values

    # ---------------------------------------------- Integer, Boolean, String accessors
    # Never raise: pythonfmu 0.7 turns an exception here into fmi2Fatal, after which freeing
    # the instance crashed the host. A reference that names no variable of the type is
    # logged at fmi2Error and reads as 0, False or "" (the call itself returns fmi2OK: that
    # status is pythonfmu's binary's to choose, and it has no other).
    def _typed(self, vrs, kind, what):
        found = [self.vars.get(int(vr)) if 0 <= int(vr) < len(self.vars) else None for vr in vrs]
        bad = [int(vr) for vr, var in zip(vrs, found) if not isinstance(var, kind)]
        if bad:
            self.log(f"a master {what} value references that are not {kind.__name__} variables "
                     f"{bad[:10]}: ignored", Fmi2Status.error)
        return [var if isinstance(var, kind) else None for var in found]

    def get_integer(self, vrs):
        return [int(var.getter()) if var is not None else 0 for var in self._typed(vrs, Integer, "read")]

    def set_integer(self, vrs, values):
        for var, value in zip(self._typed(vrs, Integer, "set"), values):
            if var is None:
                continue
            if self._frozen is not None and var.variability == Fmi2Variability.fixed:
                self.log(f"fixed parameter {var.name} cannot change after initialization; the new "
                         "value is ignored", Fmi2Status.error)
                continue
            var.setter(int(value))

    def _no_such_variables(self, vrs, what):
        if len(vrs):   # memwing FMUs have no String variables
            self.log(f"a master {what} value references {list(vrs)[:10]}: this FMU has no such "
                     "variables; ignored", Fmi2Status.error)

    def get_boolean(self, vrs):
        return [bool(var.getter()) if var is not None else False for var in self._typed(vrs, Boolean, "read")]

    def set_boolean(self, vrs, values):
        for var, value in zip(self._typed(vrs, Boolean, "set"), values):
            if var is None:
                continue
            if var.causality == Fmi2Causality.output:
                self.log(f"output {var.name} cannot be set; the new value is ignored", Fmi2Status.error)
                continue
            var.setter(bool(value))

    def get_string(self, vrs):
        self._no_such_variables(vrs, "read String")
        return [""] * len(vrs)

    def set_string(self, vrs, values):
        self._no_such_variables(vrs, "set String")

    # ------------------------------------------------------------ life cycle
    def exit_initialization_mode(self):
        self._frozen = np.zeros(self._buf.size, dtype=bool)
        for vr, index in enumerate(self._real_of_vr):
            var = self.vars[vr]
            if index >= 0 and var.causality == Fmi2Causality.parameter \
                    and var.variability == Fmi2Variability.fixed:
                self._frozen[index] = True
        try:
            self.check_fixed_integers()
            self.initialize_model()
        except Exception as exc:  # reported at once, and again by every do_step
            self.fail(f"initialization failed: {exc}")

    def check_fixed_integers(self):
        info = self.case_info
        for name in ("nc", "ns"):
            if int(getattr(self, name)) != int(info[name]):
                raise ValueError(
                    f"{name} = {getattr(self, name)} but this FMU was built for a "
                    f"{info['nc']}x{info['ns']} lattice; rebuild it with build_fmus.py --mesh")

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # hosts treat the message as a printf format: escape any '%'
        super().log(str(msg).replace("%", "%%"), status, category)

    def check_outputs(self):
        """ValueError naming the outputs that are not finite (a step that made them fails)."""
        if not np.isfinite(self._buf[self._outputs]).all():
            bad = [self.vars[vr].name for vr, i in enumerate(self._real_of_vr)
                   if i >= 0 and self._outputs[i] and not np.isfinite(self._buf[i])]
            raise ValueError(f"non-finite output(s) {bad[:5]}{' ...' if len(bad) > 5 else ''}")

    def fail(self, reason: str):
        self.failure = reason
        self.log(f"{self.modelName} '{self.instance_name}': {reason}", Fmi2Status.error)

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self.failure is not None:
            self.log(f"{self.modelName} '{self.instance_name}' cannot step: {self.failure}",
                     Fmi2Status.error)
            return False
        before = self._buf.copy()
        try:
            if not (np.isfinite(current_time) and np.isfinite(step_size) and step_size > 0):
                raise ValueError(f"the communication step must be finite and > 0 (FMI 2.0), got "
                                 f"t = {current_time}, h = {step_size}")
            if self.model is None:
                self.initialize_model()
            self.step(current_time, step_size)
            self.check_outputs()
            self.commit()
        except Exception as exc:
            self._buf = before     # outputs (V_used too) as they were before the step
            self.log(f"{self.modelName} '{self.instance_name}': step at t = {current_time:g} "
                     f"failed, outputs left unchanged: {type(exc).__name__}: {exc}",
                     Fmi2Status.error)
            return False
        self.steps_done += 1
        return True

    def initialize_model(self):  # pragma: no cover - abstract
        raise NotImplementedError

    def commit(self):
        """Keep what the step just made for the next steps; :meth:`do_step` calls it only once
        the outputs are checked finite, so a discarded step changes none of it."""

    def step(self, current_time: float, step_size: float):  # pragma: no cover - abstract
        raise NotImplementedError

    def model_state(self):
        """A snapshot of the library object's state (dict of arrays and scalars), or None:
        arrays the object changes in place are copies, arrays it only replaces may be shared."""
        return None

    def restore_model(self, state):
        pass

    # ------------------------------------------------------------------ state
    def _identity(self) -> str:
        return f"{self.modelName} {self.nc}x{self.ns}, {self._buf.size} reals"

    def _get_fmu_state(self):
        return {
            "identity": self._identity(),
            "buf": self._buf.copy(),
            "ints": {name: getattr(self, name) for name in self._int_names},
            "steps_done": self.steps_done,
            "failure": self.failure,
            # model_state() is a snapshot already: it copies what changes in place and shares
            # what is only ever replaced (a checkpoint per velocity step must stay cheap)
            "model": self.model_state() if self.model is not None else None,
        }

    def _set_fmu_state(self, state):
        identity = state.get("identity") if isinstance(state, dict) else None
        if identity != self._identity():
            self.log(f"{self.modelName} '{self.instance_name}': refused an FMU state of "
                     f"{identity or 'unknown origin'} (this is {self._identity()}); the state is "
                     "unchanged", Fmi2Status.error)
            return
        try:
            self._restore_fmu_state(state)
        except Exception as exc:
            self.fail(f"could not restore the FMU state: {type(exc).__name__}: {exc}")

    def _restore_fmu_state(self, state):
        self._buf = np.array(state["buf"], dtype=float)
        for name, value in state["ints"].items():
            setattr(self, name, type(getattr(self, name))(value))
        self.steps_done = int(state["steps_done"])
        self.failure = state["failure"]
        model_state = state.get("model")
        if model_state is not None:
            if self.model is None:
                self.initialize_model()
            self.restore_model(model_state)   # restore_model copies what it will change in place
        elif self.model is not None and self.model_state() is not None:
            self.model = None  # the state was taken before the model existed: rebuild lazily

    @staticmethod
    def _fmu_state_to_bytes(state) -> bytes:
        arrays: Dict[str, np.ndarray] = {}
        _flatten("s", state, arrays)
        out = io.BytesIO()
        np.savez(out, allow_pickle=False, **arrays)
        return out.getvalue()

    @staticmethod
    def _fmu_state_from_bytes(data: bytes):
        """The state of :meth:`_fmu_state_to_bytes`; for bytes that are none (empty, garbage,
        another program's) a state that names them, which fmi2SetFMUstate then refuses and
        logs: an exception here would be fmi2Fatal, and pythonfmu 0.7's binary then crashed
        its host at exit."""
        try:
            with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as arrays:
                return _unflatten(arrays)["s"]
        except Exception as exc:
            return {"identity": f"unreadable bytes ({len(data)} of them: {type(exc).__name__}: {exc})"}

    # -------------------------------------------------------------------- xml
    def to_xml(self, model_options: Dict[str, str] = dict()) -> Element:
        root = super().to_xml(model_options)
        # no output depends directly on an input at the same communication point: a step
        # makes them (engines that look for algebraic loops find none)
        for unknown in root.iterfind("ModelStructure/Outputs/Unknown"):
            unknown.set("dependencies", "")
        used = sorted({v.unit for v in self.vars.values() if getattr(v, "unit", None)})
        if used:
            defs = Element("UnitDefinitions")
            for name in used:
                base, displays = UNITS[name]
                unit = SubElement(defs, "Unit", name=name)
                if base:
                    SubElement(unit, "BaseUnit", {k: str(e) for k, e in base.items()})
                for display, factor in displays.items():
                    SubElement(unit, "DisplayUnit", name=display, factor=f"{factor:.17g}")
            position = list(root).index(root.find("CoSimulation")) + 1
            root.insert(position, defs)
        return root


class AeroSlave(BufferedSlave):
    """The interface of every memwing aerodynamic FMU (docs/fmus.md, "A third-party aerodynamic FMU").

    Inputs x, y, z (node positions) and V_inf; output dp (panel pressure jumps);
    parameter ramp_time: when > 0 the speed used in a step ending at pseudo-time t is
    V_inf * min(1, t / ramp_time), so a master that knows nothing of velocity stepping
    still ramps the speed up (explicit phase) and then keeps it at V_inf.
    """

    def register_aero_interface(self, nodes, V_inf):
        nodes = np.asarray(nodes, dtype=float)
        for c, axis in enumerate("xyz"):
            self.add_real(axis, self.n_nodes, nodes[:, c], "m",
                          f"{axis} coordinate of lattice node k = j*(nc+1) + i + 1",
                          causality=Fmi2Causality.input)
        self.add_real("V_inf", None, V_inf, "m/s", "free-stream speed (final speed of the ramp)",
                      causality=Fmi2Causality.input)
        self.add_real("ramp_time", None, RAMP_TIME, "s",
                      "pseudo-time over which the speed ramps from 0 to V_inf (0: no ramp; memwing's master, which "
                      "steps the speed itself, sets 0)",
                      causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        self.add_real("dp", self.n_panels, 0.0, "Pa",
                      "pressure jump p_lower - p_upper on panel p = j*nc + i + 1",
                      causality=Fmi2Causality.output)
        self.add_real("V_used", None, 0.0, "m/s",
                      "free-stream speed used in the last step (after the ramp)",
                      causality=Fmi2Causality.output)
        self.shape_id, self.dp_shape_id = 0, -1
        self.add_integer("shape_id", "the structure's counter of the positions x, y, z (connect it to the "
                         "structure's shape_id; optional)", causality=Fmi2Causality.input)
        self.add_integer("dp_shape_id", "the shape_id of the positions the last dp was computed on (-1: none "
                         "yet); the structure pairs each dp with its shape by it")

    def no_shape_yet(self) -> bool:
        """Every position at 0: an engine that sets its connectors to 0 before the first
        exchange (fmpy's simulate_ssp); the step gives dp = 0 without a solve."""
        return not self._buf[self._slices["x"].start:self._slices["z"].stop].any()

    def commit(self):
        self.dp_shape_id = self.shape_used

    def positions(self):
        return self._buf[self._slices["x"].start:self._slices["z"].stop].reshape(3, -1).T.copy()

    def speed(self, current_time, step_size):
        V_inf = self.value("V_inf")
        if not (np.isfinite(V_inf) and V_inf >= 0):
            raise ValueError(f"V_inf must be finite and >= 0, got {V_inf}")
        ramp = self.value("ramp_time")
        if ramp < 0 or not np.isfinite(ramp):
            raise ValueError(f"ramp_time must be >= 0, got {ramp}")
        if ramp > 0:
            V_inf *= min(1.0, (current_time + step_size) / ramp)
        self.put("V_used", V_inf)
        self.shape_used = int(self.shape_id)
        return V_inf
