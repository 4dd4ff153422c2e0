"""Driving built FMUs from this process through fmpy, and finding or building them.

:class:`LoadedFMU` wraps one ``FMU2Slave`` instance: arrays are exchanged by name with a
single ``fmi2SetReal``/``fmi2GetReal`` call on numpy-backed ctypes buffers, and the FMU's
log messages are kept per instance. ``exchange``, ``jacobi_step`` and
``gauss_seidel_step`` are the fixed-step schemes a generic co-simulation master uses.
"""

from __future__ import annotations

import atexit
import re
import shutil
import sys
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

from . import interrupt


def installed_pythonfmu(strict: bool = True):
    """Import pythonfmu from its installation (by location), before this process loads an
    FMU, and return it.

    A pythonfmu FMU puts its own resources folder first on sys.path when it is loaded, and
    that folder holds a copy of pythonfmu without the binaries; a build afterwards would take
    that copy and write FMUs without binaries (check_built refuses them). A process spawned
    by one that has loaded FMUs inherits such a sys.path, hence the import by location.
    Once imported, it is the one every later import (the FMUs' too) finds in sys.modules.
    ``strict``: RuntimeError if this process already took pythonfmu from elsewhere."""
    import importlib.metadata
    import importlib.util

    installed = Path(importlib.metadata.distribution("pythonfmu").locate_file("pythonfmu")).resolve()
    module = sys.modules.get("pythonfmu")
    if module is None:
        spec = importlib.util.spec_from_file_location("pythonfmu", installed / "__init__.py",
                                                      submodule_search_locations=[str(installed)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["pythonfmu"] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            sys.modules.pop("pythonfmu", None)
            raise
    if strict and Path(module.__file__).resolve().parent != installed:
        raise RuntimeError(f"this process imported pythonfmu from {Path(module.__file__).parent}, not from "
                           f"its installation {installed}, so an FMU built here would lack its binaries: "
                           "start it with orchestrator.fmu imported first (Dask workers: --preload "
                           "orchestrator.dask_worker)")
    return module


installed_pythonfmu(strict=False)


class FMUStepError(RuntimeError):
    """fmi2DoStep returned fmi2Discard (2), fmi2Error (3) or fmi2Fatal (4); ``status`` says which."""

    def __init__(self, message, status):
        super().__init__(message)
        self.status = status

    @property
    def fatal(self) -> bool:
        """fmi2Fatal: the instance is unusable; only freeing it is allowed (FMI 2.0, 2.1.3)."""
        return self.status == FATAL


class FMUUnusable(RuntimeError):
    """A call on an instance that is closed, or that returned fmi2Fatal."""

    fatal = True


FATAL = 4


class Variable(NamedTuple):
    """A ScalarVariable of an FMU, as far as the master uses it."""

    name: str
    valueReference: int
    type: str           # Real, Integer, Boolean, String or Enumeration
    causality: str


@dataclass(frozen=True)
class Interface:
    """What the master reads of an FMI 2.0 co-simulation FMU's modelDescription.xml."""

    model_name: str
    guid: str
    model_identifier: str
    can_checkpoint: bool
    variables: tuple[Variable, ...]


_ELEMENT = re.compile(r"(\w+)\[(\d+)\]")
_TYPES = ("Real", "Integer", "Boolean", "String", "Enumeration")


def read_interface(path) -> Interface:
    """The model name, GUID, co-simulation identifier, state capability and variables of
    an FMI 2.0 co-simulation FMU; ValueError naming what is missing or malformed.

    Read with lxml (which fmpy uses too): fmpy's read_model_description makes objects of
    every attribute of every variable, 0.1 s for the 4,400 variables of a 24 x 24
    MembraneStructure and 1.4-1.6 s for the 71,000 of a 100 x 100 one, against 0.03 s and
    0.6 s here (most of it lxml parsing the 21 MB file).
    External entities are refused and nothing is fetched (a hostile file reads nothing else)."""
    import zipfile

    from lxml import etree

    with zipfile.ZipFile(path) as archive:
        try:
            data = archive.read("modelDescription.xml")
        except KeyError:
            raise ValueError("no modelDescription.xml in the archive") from None
    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
    root = etree.fromstring(data, parser)
    if root.tag != "fmiModelDescription" or root.get("fmiVersion") != "2.0":
        raise ValueError(f"not an FMI 2.0 model description (root <{root.tag}>, "
                         f"fmiVersion {root.get('fmiVersion')!r})")
    cosim = root.find("CoSimulation")
    if cosim is None or not cosim.get("modelIdentifier"):
        raise ValueError("the FMU has no co-simulation interface (no <CoSimulation modelIdentifier=...>)")
    missing = [key for key in ("modelName", "guid") if not root.get(key)]
    if missing:
        raise ValueError(f"the model description lacks {', '.join(missing)}")
    variables = []
    for element in root.iterfind("ModelVariables/ScalarVariable"):
        name, ref = element.get("name"), (element.get("valueReference") or "").strip()
        kind = next((child.tag for child in element if child.tag in _TYPES), None)
        if not name or not ref.isdigit() or kind is None:
            raise ValueError(f"malformed ScalarVariable {name!r} (valueReference {ref!r}, type {kind!r})")
        variables.append(Variable(name, int(ref), kind, element.get("causality", "local")))
    return Interface(root.get("modelName"), root.get("guid"), cosim.get("modelIdentifier"),
                     cosim.get("canGetAndSetFMUstate") in ("true", "1"), tuple(variables))


class FMULoadError(RuntimeError):
    """An FMU file that cannot be read or instantiated."""


class LoadedFMU:
    """One instance of a built FMU in this process, driven through fmpy's ``FMU2Slave``.

    Arrays are exchanged by name with one ``fmi2SetReal``/``fmi2GetReal`` call on
    numpy-backed ctypes buffers (``set("x", values)``, ``get("dp")``); scalars too
    (``set("V_inf", 3.0)``). Log messages of the FMU are kept in ``messages`` as
    (status, text) pairs and printed when ``echo`` is true.
    """

    def __init__(self, path, instance_name=None, echo=False, unzip_dir=None):
        import ctypes

        import numpy as np
        from fmpy import extract
        from fmpy.fmi2 import fmi2Real, fmi2ValueReference

        self._np, self._ct = np, ctypes
        self._pvr, self._preal = ctypes.POINTER(fmi2ValueReference), ctypes.POINTER(fmi2Real)
        self.path, self.echo = Path(path), echo
        try:
            self.interface = read_interface(path)
        except Exception as exc:       # a corrupt or foreign file: say which, in one line
            raise FMULoadError(f"cannot read the FMU {path}: {type(exc).__name__}: {exc}") from exc
        self.unzip_dir = unzip_dir if unzip_dir is not None else _unzip_folder()
        _UNZIPPED.append(self.unzip_dir)   # removed at exit, whatever happens to the instance
        try:
            extract(str(path), unzipdir=self.unzip_dir)
        except Exception as exc:           # a full disk, a damaged archive: nothing half-extracted stays
            if unzip_dir is None:
                shutil.rmtree(self.unzip_dir, ignore_errors=True)
            raise FMULoadError(f"cannot extract the FMU {path} into {self.unzip_dir}: "
                               f"{type(exc).__name__}: {exc}") from exc
        try:
            self._instantiate(instance_name)
        except Exception as exc:
            shutil.rmtree(self.unzip_dir, ignore_errors=True)
            raise FMULoadError(f"cannot instantiate the FMU {path}: {type(exc).__name__}: {exc}") from exc

    @cached_property
    def description(self):
        """fmpy's whole model description of the FMU (read on first use: start values,
        units, model structure)."""
        from fmpy import read_model_description

        return read_model_description(str(self.path), validate=False)

    def _instantiate(self, instance_name):
        from fmpy.fmi2 import FMU2Slave

        interface = self.interface
        self.model_name = interface.model_name
        self.messages: list[tuple[int, str]] = []
        self.variables, arrays = {}, {}
        for v in interface.variables:
            self.variables[v.name] = v
            m = _ELEMENT.fullmatch(v.name)
            if m:
                arrays.setdefault(m.group(1), []).append((int(m.group(2)), v.valueReference))
        np = self._np
        self._refs: dict[str, object] = {name: np.array([vr for _, vr in sorted(items)], dtype=np.uint32)
                                         for name, items in arrays.items()}
        name = instance_name or self.model_name
        while name in _LOG_TARGETS:       # the shared logger tells instances apart by name
            name += "_"
        self.instance_name = name
        _LOG_TARGETS[name] = self
        self.fmu = FMU2Slave(guid=interface.guid, unzipDirectory=self.unzip_dir,
                             modelIdentifier=interface.model_identifier, instanceName=name)
        _LIBRARIES.append(self.fmu.dll)   # before instantiate: that makes pythonfmu's guard
        self.fmu.instantiate(callbacks=_callbacks(), loggingOn=True)
        self.unusable: str | None = None     # why no call but freeing is allowed (closed, fmi2Fatal)
        self.time_limit: float | None = None  # s a call may take before the process is abandoned
        self.can_checkpoint = interface.can_checkpoint

    def _log(self, status, text):
        self.messages.append((int(status), text))
        if self.echo:
            print(f"[{self.instance_name}] {text}")

    def refs(self, name):
        """Value references of ``name`` (an array's in index order, or a scalar's)."""
        if name in self._refs:
            return self._refs[name]
        return self._np.array([self.variables[name].valueReference], dtype=self._np.uint32)

    def has(self, name) -> bool:
        """Whether the FMU has a variable, or an array x[1..n], called ``name``."""
        return name in self.variables or name in self._refs

    def initialize(self, start_time=0.0, parameters=None):
        """setupExperiment, enterInitializationMode, set ``parameters`` (scalars or whole
        arrays by name), exitInitializationMode."""
        self._call("fmi2SetupExperiment", self.fmu.setupExperiment, None, start_time)
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)
        for name, value in (parameters or {}).items():
            if name in self.variables and self.variables[name].type == "Integer":
                self.set_integer(name, value)
            else:
                self.set(name, value)
        self._call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)
        return self

    def _call(self, what: str, function, *args):
        """``function(*args)`` (an fmpy call) on a usable instance; after fmi2Fatal the instance
        is marked unusable and FMUStepError (fatal) names the call and the logged reason."""
        from fmpy.fmi1 import FMICallException

        if self.unusable is not None:
            raise FMUUnusable(f"the {self.model_name} FMU instance {self.unusable}: {what} is not allowed")
        seen = len(self.messages)
        try:
            with interrupt.fmu_call(f"{self.model_name}'s {what}", self.time_limit):
                return function(*args)
        except FMICallException as exc:
            reasons = [text for status, text in self.messages[seen:] if status >= 2]
            if exc.status == FATAL:
                self.unusable = f"returned fmi2Fatal in {what}"
            text = f"{self.model_name}: {exc}: " + " | ".join(reasons or ["(no reason logged)"])
            raise FMUStepError(" ".join(text.split()), exc.status) from exc

    def set(self, name, values):
        vr = self.refs(name)
        values = self._np.ascontiguousarray(self._np.broadcast_to(values, vr.shape), dtype=self._np.float64)
        self._call("fmi2SetReal", self.fmu.fmi2SetReal, self.fmu.component, vr.ctypes.data_as(self._pvr), vr.size,
                   values.ctypes.data_as(self._preal))

    def get(self, name):
        vr = self.refs(name)
        out = self._np.empty(vr.size)
        self._call("fmi2GetReal", self.fmu.fmi2GetReal, self.fmu.component, vr.ctypes.data_as(self._pvr), vr.size,
                   out.ctypes.data_as(self._preal))
        return out if name in self._refs else float(out[0])

    def get_integer(self, name):
        return self._call("fmi2GetInteger", self.fmu.getInteger, [self.variables[name].valueReference])[0]

    def set_integer(self, name, value):
        self._call("fmi2SetInteger", self.fmu.setInteger, [self.variables[name].valueReference], [int(value)])

    def get_boolean(self, name) -> bool:
        return bool(self._call("fmi2GetBoolean", self.fmu.getBoolean, [self.variables[name].valueReference])[0])

    def positions(self):
        return self._np.stack([self.get("x"), self.get("y"), self.get("z")], axis=1)

    def step(self, current_time, step_size):
        """fmi2DoStep; on fmi2Discard, Error or Fatal raises FMUStepError with the FMU's
        logged reason (``fatal`` after fmi2Fatal, when the instance is unusable)."""
        self._call("fmi2DoStep", self.fmu.doStep, current_time, step_size)

    def get_state(self):
        """fmi2GetFMUstate: a handle to a copy of the FMU's state (free it with :meth:`free_state`)."""
        return self._call("fmi2GetFMUstate", self.fmu.getFMUState)

    def set_state(self, state) -> None:
        """fmi2SetFMUstate; FMUStepError if the FMU refuses it."""
        self._call("fmi2SetFMUstate", self.fmu.setFMUState, state)

    def free_state(self, state) -> None:
        """fmi2FreeFMUstate; nothing on an unusable instance (its states go with it)."""
        if self.unusable is None:
            self._call("fmi2FreeFMUstate", self.fmu.freeFMUState, state)

    def close(self):
        """Terminate and free the instance; any later call raises FMUUnusable. After
        fmi2Fatal nothing is called (FMI allows only fmi2FreeInstance then, and requires
        none): freeing a pythonfmu 0.7 instance whose Python raised released one of its
        objects a second time, and a later garbage collection crashed the process. The FMU's
        shared library stays loaded: a pythonfmu binary hands objects to this interpreter
        that the garbage collector may still visit, and unloading it under them crashed the
        process."""
        if self.unusable is not None and self.unusable.startswith("is closed"):
            return
        fatal = self.unusable is not None
        try:
            if not fatal:
                self.fmu.terminate()
        finally:
            self.unusable = "is closed"
            if not fatal:
                self.fmu.fmi2FreeInstance(self.fmu.component)
            _LOG_TARGETS.pop(self.instance_name, None)


def _unzip_folder() -> str:
    """A new folder for an extracted FMU in the temporary folder, named after this process;
    those of processes that no longer exist (killed mid-run) are removed first, once."""
    import tempfile

    from .result_set import remove_stale, staging

    root = Path(tempfile.gettempdir())
    if not _UNZIPPED:
        remove_stale(root, "memwing-fmu")
    return str(staging(root, "memwing-fmu", ""))


_LIBRARIES: list = []   # every FMU binary loaded in this process; none is ever unloaded
_UNZIPPED: list = []


@atexit.register
def _at_exit():
    release_pythonfmu_state(_LIBRARIES)
    for path in _UNZIPPED:
        shutil.rmtree(path, ignore_errors=True)


def release_pythonfmu_state(libraries) -> int:
    """Release the interpreter guard of each pythonfmu binary while the process is whole;
    returns how many were released.

    A pythonfmu 0.7 binary keeps its guard in a static ``std::shared_ptr``. At exit the
    C++ runtime destroys that pointer, and afterwards the library's unload hook
    (``finalizePythonInterpreter``) assigns ``nullptr`` to the destroyed pointer, which
    releases its control block a second time: that decrements a word of a freed heap
    chunk, glibc's free-list link when the chunk sits in a bin, and exit then aborts with
    "corrupted double-linked list" (about one run of the 24 x 24 sail in four, with every
    result already written). Calling the hook first leaves both teardown paths a null
    pointer; the guard only matters to hosts that pythonfmu itself started Python in.
    The FMUs also register the hook with libc's ``__cxa_atexit`` in every host
    (``memwing_fmi.release_guard_at_exit``); calling it twice is harmless.
    """
    released = 0
    for dll in libraries:
        hook = getattr(dll, "finalizePythonInterpreter", None)
        if hook is not None:
            hook.restype = None
            hook()
            released += 1
    return released


def exchange(structure: LoadedFMU, aero: LoadedFMU):
    """Copy the node positions structure -> aero and the pressures aero -> structure, with
    the pairing connections both have (memwing.engine_coupling.PAIRING)."""
    positions = [structure.get(axis) for axis in "xyz"]
    copies = _pairing(structure, aero, "aero")
    structure.set("dp", aero.get("dp"))
    for axis, values in zip("xyz", positions):
        aero.set(axis, values)
    _copy(copies)
    _copy(_pairing(structure, aero, "structure"))


def jacobi_step(structure: LoadedFMU, aero: LoadedFMU, t: float, h: float):
    """Both FMUs step from the values they hold, then exchange (libcosim's fixed-step scheme)."""
    structure.step(t, h)
    aero.step(t, h)
    exchange(structure, aero)


def gauss_seidel_step(structure: LoadedFMU, aero: LoadedFMU, t: float, h: float):
    """Aero solve at the current positions, then the structure with its pressures."""
    for axis in "xyz":
        aero.set(axis, structure.get(axis))
    _copy(_pairing(structure, aero, "aero"))
    aero.step(t, h)
    structure.set("dp", aero.get("dp"))
    _copy(_pairing(structure, aero, "structure"))
    structure.step(t, h)


def _pairing(structure, aero, to: str) -> list:
    """The values of the PAIRING connections into ``to`` that both FMUs have, read now:
    (target FMU, variable, type, value)."""
    from memwing.engine_coupling import PAIRING

    fmus = {"structure": structure, "aero": aero}
    out = []
    for start, name, end, into, kind in PAIRING:
        if end == to and fmus[start].has(name) and fmus[end].has(into):
            value = fmus[start].get_integer(name) if kind == "Integer" else fmus[start].get(name)
            out.append((fmus[end], into, kind, value))
    return out


def _copy(copies) -> None:
    for fmu, name, kind, value in copies:
        fmu.set_integer(name, value) if kind == "Integer" else fmu.set(name, value)


_LOG_TARGETS: dict = {}
_CALLBACKS = []


def _callbacks():
    """One fmi2CallbackFunctions for all instances: fmpy's native logger proxy (which
    formats printf-style messages) keeps a single target, so dispatch by instance name."""
    if not _CALLBACKS:
        import ctypes

        from fmpy import calloc, free
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

        def logger(env, instance, status, category, message):
            name = instance.decode("utf-8", "replace") if instance else ""
            text = message.decode("utf-8", "replace") if message else ""
            target = _LOG_TARGETS.get(name)
            if target is not None:
                target._log(status, text)
            else:
                print(f"[{name}] {text}")

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(callbacks))
        except Exception:  # pragma: no cover - fmpy without the native proxy
            pass
        _CALLBACKS.append(callbacks)
    return _CALLBACKS[0]




MASTER_PARAMETERS = {"coupling": 0, "ramp_time": 0.0}   # memwing's FMUs as a master that couples them drives them


def master_parameters(fmu: LoadedFMU) -> dict:
    """The parameters with which a master that couples the FMUs itself (memwing's) drives
    ``fmu``, where it has them: one Newton iteration per structure step (``coupling`` 0),
    and the speed it sets itself (``ramp_time`` 0)."""
    return {k: v for k, v in MASTER_PARAMETERS.items() if fmu.has(k)}


def load(path, parameters=None, **options) -> LoadedFMU:
    """Instantiate and initialize the FMU at ``path`` with ``parameters`` (name -> value), to be
    driven as a master that couples the FMUs itself drives them (:func:`master_parameters`,
    unless ``parameters`` set them)."""
    fmu = LoadedFMU(path, **options)
    return fmu.initialize(parameters={**master_parameters(fmu), **(parameters or {})})
