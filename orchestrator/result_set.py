"""Output folders that lose nothing of the user's: what ``--out`` may replace, the lock every
writer of a folder holds, staging folders named after their owner, and the leftovers of
runs that were killed, removed by later ones (docs/usage.md, "What --out may replace").

A folder may be replaced only if it is empty or holds one whole memwing result set (its
manifest.json lists every file in it); the current folder and its parents never are.
Staging folders and temporary files are named ``.NAME.HOST-PID.XXXXXXXX.part`` (or
``.old``), so that a later run on the same host can tell those of a process that no longer
exists and remove them.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
from pathlib import Path

from . import interrupt

MANIFEST = "manifest.json"
_STAGED = re.compile(r"^\.(?P<name>.+)\.(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)\.[A-Za-z0-9_]{8}(?P<kind>\.part|\.old|)$")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname()) or "host"


def owner() -> str:
    """HOST-PID of this process, as its staging folders carry it."""
    return f"{_host()}-{os.getpid()}"


def staging(parent: Path, name: str, suffix: str = ".part") -> Path:
    """A new, empty folder ``parent/.NAME.HOST-PID.XXXXXXXX<suffix>`` of this process."""
    return Path(tempfile.mkdtemp(dir=parent, prefix=f".{name}.{owner()}.", suffix=suffix))


def staging_file(parent: Path, name: str) -> tuple[int, str]:
    """A new temporary file ``parent/.NAME.HOST-PID.XXXXXXXX.part`` of this process: (fd, path)."""
    return tempfile.mkstemp(dir=parent, prefix=f".{name}.{owner()}.", suffix=".part")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # another user's process
        return True
    return True


def remove_stale(parent: Path, name: str | None = None) -> list[Path]:
    """Remove the staging folders and temporary files in ``parent`` (of the folder ``name``,
    or any) whose owner, a process on this host, no longer exists; returns them."""
    removed, host = [], _host()
    try:
        entries = list(Path(parent).iterdir())
    except OSError:
        return removed
    for path in entries:
        m = _STAGED.match(path.name)
        if not m or m["host"] != host or (name is not None and m["name"] != name) or _alive(int(m["pid"])):
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        removed.append(path)
    return removed


class FolderLock:
    """The lock every memwing writer of the folder ``out`` holds (a run, a study, a point's
    files): an flock on ``.NAME.lock`` beside it, removed again when released. ValueError
    when another process holds it."""

    def __init__(self, out: Path):
        self.path = Path(out).parent / f".{Path(out).name}.lock"
        while True:
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EAGAIN, errno.EACCES):
                    raise ValueError(f"another memwing run or study is writing into {out}") from None
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:            # (else the holder removed the file meanwhile: lock the new one)
                self.fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            os.close(self.fd)
            self.fd = None


def inside(folder: Path, path: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies below it (both resolved)."""
    folder, path = folder.resolve(), path.resolve()
    return path == folder or folder in path.parents


def foreign_entries(out: Path) -> list[str]:
    """What in the folder ``out`` is not part of one whole memwing result set: [] for an
    empty folder or a complete set (its manifest lists every file, with its size)."""
    names = sorted(p.name for p in out.iterdir())
    if not names:
        return []
    try:
        files = json.loads((out / MANIFEST).read_text())["files"]
        complete = all((out / name).is_file() and (out / name).stat().st_size == f["bytes"]
                       for name, f in files.items())
    except (OSError, ValueError, KeyError, TypeError):
        return [n for n in names if n != MANIFEST] or names
    unlisted = [n for n in names if n != MANIFEST and n not in files]
    return unlisted if complete else (unlisted or [MANIFEST])


def check_replaceable(out: Path, force: bool = False) -> None:
    """ValueError unless the folder ``out`` may be written: it is not a file, not the current
    folder nor one of its parents, and it is missing, empty or one whole memwing result set
    (``force``: any folder)."""
    out = Path(out)
    if inside(out, Path.cwd()):
        raise ValueError(f"--out {str(out) or '.'!r} is the current folder or contains it: give a folder of its own")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.is_dir() and not force:
        foreign = foreign_entries(out)
        if foreign:
            shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
            raise ValueError(f"{out} holds files that are not a memwing result set ({shown}): give another "
                             "--out (an empty or new folder, or one of memwing's results), or --force to "
                             "replace it")


class ResultSet:
    """A run's result files, written into a staging folder beside ``out`` and moved into place
    whole by :meth:`publish`: the folder holds this run's files or the previous run's, never
    a mix. Creating it checks that ``out`` may be written (:func:`check_replaceable`) and
    locks it, before anything is computed. ``manifest.json`` lists every file with its size
    and SHA-256, and the run id, which results.json carries too."""

    def __init__(self, out, force: bool = False):
        import uuid

        self.out, self.force = Path(out), force
        check_replaceable(self.out, force)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.lock = FolderLock(self.out)
        try:
            remove_stale(self.out.parent, self.out.name)
            self.run_id = uuid.uuid4().hex[:16]
            self.path = staging(self.out.parent, self.out.name)
            os.chmod(self.path, 0o777 & ~_umask())
        except BaseException:
            self.lock.release()
            raise
        self._abandon = interrupt.on_abandon(self._remove)    # a process abandoned mid-run leaves nothing

    def publish(self) -> None:
        """Move the staged files into place, replacing what ``out`` holds; ValueError (the
        files kept beside it) if ``out`` has come to hold something else meanwhile."""
        from .report import write_json
        from .version import provenance

        try:
            results = self.path / "results.json"
            if results.exists():
                data = json.loads(results.read_text())
                data["run_id"] = self.run_id
                write_json(results, data)
            files = {p.name: {"bytes": p.stat().st_size, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
                     for p in sorted(self.path.iterdir())}
            write_json(self.path / MANIFEST, {"run_id": self.run_id, **provenance(), "files": files})
            try:
                check_replaceable(self.out, self.force)
            except ValueError as exc:
                kept = self.out.parent / f"{self.out.name}-{self.run_id}"
                os.replace(self.path, kept)
                raise ValueError(f"{exc}; the results are in {kept}") from None
            if self.out.is_dir():
                old = staging(self.out.parent, self.out.name, ".old")
                os.replace(self.out, old / "previous")
                os.replace(self.path, self.out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(self.path, self.out)
        finally:
            interrupt.forget(self._abandon)
            self.lock.release()

    def discard(self) -> None:
        interrupt.forget(self._abandon)
        self._remove()

    def _remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        self.lock.release()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
