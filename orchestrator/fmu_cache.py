"""The FMU cache: the FMUs of a case's geometry, built once and shared safely between
concurrent runs (docs/usage.md, "The FMU cache")."""

from __future__ import annotations

import hashlib
import re
import shutil
from pathlib import Path


def cache_root() -> Path:
    """The FMU cache: $MEMWING_FMU_CACHE, else memwing/fmus in the user's cache folder
    ($XDG_CACHE_HOME, default ~/.cache), the same from any working directory."""
    import os

    if os.environ.get("MEMWING_FMU_CACHE"):
        return Path(os.environ["MEMWING_FMU_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "memwing" / "fmus"


def _build_key(build_fmus, case) -> str:
    """Digest of everything an FMU is built from: the slaves, plumbing, memwing and builder
    sources, and the case's geometry (its lattice, node sets and supports)."""
    import json

    import memwing

    files = sorted(Path(build_fmus.FMU_SOURCES).glob("*.py")) + sorted(
        Path(memwing.__file__).parent.glob("*.py")) + [Path(build_fmus.__file__)]
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    h.update(json.dumps(case.geometry(), sort_keys=True).encode())
    return h.hexdigest()


def check_built(path, model: str, case) -> str | None:
    """What is wrong with the FMU at ``path`` as the ``model`` of ``case``: not a whole
    archive, another model, another geometry (lattice, node sets, supports); None if nothing."""
    import json
    import zipfile

    from fmus.memwing_fmi import CASE_FILE
    from memwing.cases import GEOMETRY

    try:
        with zipfile.ZipFile(path) as z:
            if z.testzip() is not None:
                return f"{path} is corrupt"
            names = set(z.namelist())
            if "modelDescription.xml" not in names:
                return f"{path} has no modelDescription.xml"
            if not any(n.startswith("binaries/") and not n.endswith("/") for n in names):
                return f"{path} has no binaries"
            found = re.search(rb'modelName="([^"]*)"', z.read("modelDescription.xml"))
            if not found or found.group(1).decode() != model:
                return f"{path} is not a {model} FMU"
            built_for = json.loads(z.read(f"resources/{CASE_FILE}"))
    except (OSError, zipfile.BadZipFile, KeyError, ValueError) as exc:
        return f"{path} cannot be read: {exc}"
    wanted = case.geometry()
    differ = [k for k in GEOMETRY if built_for.get(k) != wanted[k]]
    if differ:
        return (f"{path} was built for another case ({built_for.get('name')!r}, "
                f"{built_for.get('nc')}x{built_for.get('ns')}): its {', '.join(differ)} differ")
    return None


def build_or_reuse(case, root=None) -> dict:
    """Paths of the three FMUs of ``case`` (a :class:`memwing.cases.Case`) under ``root``
    (default :func:`cache_root`), built only if missing, stale or damaged.

    FMUs are keyed by the case's geometry (lattice, node sets, supports): cases that differ
    only in their parameters (material, alpha, speed, reference values) share them, and the
    master sets those parameters when it loads them. A build goes to a folder of its own and
    is renamed into place whole, so concurrent runs share the cache safely: each sees a
    complete folder or builds one; a reader never sees a half-written FMU. The folder's name
    holds a digest of the sources and the geometry, and every FMU in it is checked (a whole
    archive, its model, its geometry) before it is used.
    """
    import os

    import build_fmus

    from .result_set import remove_stale, staging

    root = Path(root) if root is not None else cache_root()
    key = _build_key(build_fmus, case)
    out = root / f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', case.name)}-{case.mesh.nc}x{case.mesh.ns}-{key[:12]}"
    paths = {name: out / f"{name}.fmu" for name in build_fmus.SLAVES}

    def problems():
        return [p for name, path in paths.items() if (p := check_built(path, name, case))]

    if out.is_dir() and not problems():
        return paths
    root.mkdir(parents=True, exist_ok=True)
    remove_stale(root)                         # builds of processes that were killed
    stage = staging(root, out.name)
    try:
        build_fmus.build(case, stage)
        (stage / "build.sha256").write_text(key + "\n")
        if out.is_dir() and not problems():    # another run put a good folder there meanwhile
            return paths
        if out.is_dir():                       # damaged: move it aside, then replace it
            old = staging(root, out.name, ".old")
            os.replace(out, old / "fmus")
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.replace(stage, out)
        except OSError:                        # another run put a folder there first
            if problems():
                raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    missing = problems()
    if missing:
        raise RuntimeError("the FMU build did not give usable FMUs: " + "; ".join(missing))
    return paths
