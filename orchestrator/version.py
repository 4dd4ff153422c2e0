"""Which memwing made a file: the package's version and, in a git checkout, its revision.

The version is the installed distribution's (pyproject.toml, read by importlib.metadata);
the revision is ``git rev-parse --short HEAD`` of the source tree when that tree is the top of
a git checkout, with whether it has uncommitted changes; None elsewhere (an installed wheel,
no git on the machine). Nothing here ever fails a run.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

SOURCE_TREE = Path(__file__).resolve().parents[1]     # the repository (or site-packages)


@functools.cache
def version() -> str:
    """memwing's version, e.g. 0.1.0 ('unknown' when the distribution is not installed)."""
    from importlib import metadata

    try:
        return metadata.version("memwing")
    except metadata.PackageNotFoundError:
        return "unknown"


def _git(*args) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(SOURCE_TREE), *args], capture_output=True, text=True,
                              timeout=10, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.cache
def git_revision() -> tuple[str, bool] | None:
    """(short revision, dirty) of the source tree's git checkout, or None when it is none."""
    top = _git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != SOURCE_TREE:
        return None          # not a checkout, or the tree is inside some other repository
    revision = _git("rev-parse", "--short", "HEAD")
    if not revision:
        return None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return revision, bool(status)


def provenance() -> dict:
    """The keys results.json, manifest.json, polar.json and mesh_study.json carry:
    ``memwing_version``, ``git_revision`` (None outside a checkout) and ``git_dirty``."""
    git = git_revision()
    return {"memwing_version": version(), "git_revision": git[0] if git else None,
            "git_dirty": git[1] if git else None}


def describe() -> str:
    """'memwing 0.1.0 (git 1a2b3c4, uncommitted changes)', as ``memwing --version`` prints it."""
    git = git_revision()
    if git is None:
        return f"memwing {version()}"
    return f"memwing {version()} (git {git[0]}{', uncommitted changes' if git[1] else ''})"
