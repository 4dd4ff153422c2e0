"""memwing --version, and the version and git revision in every file that says what made it."""

from __future__ import annotations

import json
import re
import subprocess
import zipfile

import pytest

import orchestrator
from orchestrator import cli, fmu_cache, version

EXPECTED = {"memwing_version", "git_revision", "git_dirty"}


@pytest.fixture
def fresh(monkeypatch):
    """The version lookups without their caches (and restored afterwards)."""
    version.version.cache_clear()
    version.git_revision.cache_clear()
    yield monkeypatch
    monkeypatch.undo()
    version.version.cache_clear()
    version.git_revision.cache_clear()


def checkout() -> bool:
    try:
        top = subprocess.run(["git", "-C", str(version.SOURCE_TREE), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True).stdout.strip()
    except OSError:
        return False
    return bool(top) and top == str(version.SOURCE_TREE)


def test_version_flag_prints_the_package_version_and_revision(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as exit_:
        cli.main(["--version"])
    assert exit_.value.code == 0
    printed = capsys.readouterr().out.strip()
    assert printed.startswith(f"memwing {metadata.version('memwing')}")
    assert metadata.version("memwing") == "0.1.0"          # pyproject.toml's
    if checkout():
        head = subprocess.run(["git", "-C", str(version.SOURCE_TREE), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True).stdout.strip()
        assert f"(git {head}" in printed
        assert version.provenance()["git_revision"] == head


def test_no_git_or_no_checkout_gives_no_revision_and_never_fails(fresh, tmp_path):
    fresh.setenv("PATH", str(tmp_path))            # no git on the machine
    assert version.git_revision() is None
    assert version.provenance() == {"memwing_version": version.version(), "git_revision": None, "git_dirty": None}
    assert version.describe() == f"memwing {version.version()}"
    version.git_revision.cache_clear()
    fresh.undo()
    fresh.setattr(version, "SOURCE_TREE", tmp_path)    # an installed copy: not the top of a checkout
    assert version.git_revision() is None


def test_results_and_manifest_carry_the_version(tmp_path):
    result = orchestrator.run("rectangular", mesh=(4, 4), overrides={"analysis": "rigid"}, fmu_dir=tmp_path / "fmus")
    result.write(tmp_path / "out")
    for name in ("results.json", "manifest.json"):
        data = json.loads((tmp_path / "out" / name).read_text())
        assert {k: data[k] for k in EXPECTED} == version.provenance(), name


def test_the_fmus_name_the_memwing_that_built_them_and_the_cache_key_ignores_the_revision(fresh, tmp_path):
    case = orchestrator.api.resolve_case("rectangular", (2, 2), {"analysis": "rigid"})[0]
    fresh.setattr(version, "git_revision", lambda: ("abc1234", True))
    paths = fmu_cache.build_or_reuse(case, tmp_path)
    with zipfile.ZipFile(paths["VortexLattice"]) as z:
        tool = re.search(r'generationTool="([^"]*)"', z.read("modelDescription.xml").decode()).group(1)
    assert tool.startswith(f"memwing {version.version()} (git abc1234, uncommitted changes) with PythonFMU ")
    stamp = paths["VortexLattice"].stat().st_mtime_ns
    fresh.setattr(version, "git_revision", lambda: ("def5678", False))     # the same sources, committed
    assert fmu_cache.build_or_reuse(case, tmp_path) == paths
    assert paths["VortexLattice"].stat().st_mtime_ns == stamp               # reused, not rebuilt
