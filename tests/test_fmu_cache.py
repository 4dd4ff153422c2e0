"""The FMU cache: whole folders only, checked before use, rebuilt when damaged, shared safely."""

import multiprocessing
import shutil
import zipfile

import pytest

from memwing import cases
from orchestrator import fmu, fmu_cache


def test_a_damaged_or_foreign_fmu_is_rebuilt(tmp_path):
    paths = fmu_cache.build_or_reuse(cases.get("square", nc=3, ns=3), tmp_path)
    assert {p.name for p in paths.values()} == {"MembraneStructure.fmu", "VortexLattice.fmu", "UniformPressure.fmu"}
    assert not list(tmp_path.glob(".*"))                       # no staging folder left
    # a zip without its modelDescription.xml (an interrupted write in place, as it once was)
    target = paths["MembraneStructure"]
    with zipfile.ZipFile(target, "w") as z:
        z.writestr("resources/x", "half")
    assert "no modelDescription.xml" in fmu_cache.check_built(target, "MembraneStructure", cases.get("square", nc=3, ns=3))
    again = fmu_cache.build_or_reuse(cases.get("square", nc=3, ns=3), tmp_path)
    assert again == paths and fmu_cache.check_built(target, "MembraneStructure", cases.get("square", nc=3, ns=3)) is None
    # another case's FMU copied into this folder is found out by its content
    other = fmu_cache.build_or_reuse(cases.get("sail", nc=3, ns=3), tmp_path)
    shutil.copy(other["MembraneStructure"], target)
    assert "was built for another case" in fmu_cache.check_built(target, "MembraneStructure", cases.get("square", nc=3, ns=3))
    fmu_cache.build_or_reuse(cases.get("square", nc=3, ns=3), tmp_path)
    assert fmu_cache.check_built(target, "MembraneStructure", cases.get("square", nc=3, ns=3)) is None


def _build(root, queue):
    queue.put({k: str(v) for k, v in fmu_cache.build_or_reuse(cases.get("square", nc=2, ns=3), root).items()})


def test_concurrent_builds_share_one_complete_folder(tmp_path):
    queue = multiprocessing.get_context("spawn").Queue()
    procs = [multiprocessing.get_context("spawn").Process(target=_build, args=(tmp_path, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert results[0] == results[1]
    folders = [d for d in tmp_path.iterdir()]
    assert len(folders) == 1 and not folders[0].name.startswith(".")


def test_a_good_folder_another_run_publishes_during_a_build_is_kept(tmp_path, monkeypatch):
    """Two runs find the cache empty and both build; the one that finishes second keeps the
    folder the first published (readers may already be loading from it) instead of taking
    it for damaged and moving it away (a sweep's worker once lost its VortexLattice.fmu)."""
    import build_fmus

    case = cases.get("square", nc=2, ns=3)
    first = fmu_cache.build_or_reuse(case, tmp_path / "first")
    published = {}
    real_build = build_fmus.build

    def build_while_another_run_publishes(case_, stage, *args, **kwargs):
        out = first["MembraneStructure"].parent
        target = tmp_path / "cache" / out.name
        shutil.copytree(out, target)                     # the other run's complete folder
        published["inode"] = target.stat().st_ino
        return real_build(case_, stage, *args, **kwargs)

    monkeypatch.setattr(build_fmus, "build", build_while_another_run_publishes)
    paths = fmu_cache.build_or_reuse(case, tmp_path / "cache")
    folder = paths["MembraneStructure"].parent
    assert folder.stat().st_ino == published["inode"]    # the published folder, not replaced
    assert [d.name for d in (tmp_path / "cache").iterdir()] == [folder.name]   # no stage left
    assert all(fmu_cache.check_built(p, name, case) is None for name, p in paths.items())


def test_a_corrupt_fmu_file_is_a_one_line_error_and_leaves_no_extraction(tmp_path):
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"not a zip")
    with pytest.raises(fmu.FMULoadError, match="cannot read the FMU .*bad.fmu"):
        fmu.load(bad)


def test_the_interface_read_equals_fmpys_model_description(tmp_path):
    from fmpy import read_model_description

    for path in fmu_cache.build_or_reuse(cases.get("sail", nc=3, ns=2), tmp_path).values():
        md, mine = read_model_description(str(path)), fmu.read_interface(path)
        assert (mine.model_name, mine.guid, mine.model_identifier, mine.can_checkpoint) == (
            md.modelName, md.guid, md.coSimulation.modelIdentifier, md.coSimulation.canGetAndSetFMUstate)
        assert [(v.name, v.valueReference, v.type, v.causality) for v in mine.variables] == [
            (v.name, v.valueReference, v.type, v.causality) for v in md.modelVariables]


def _fmu_with(tmp_path, xml):
    path = tmp_path / "foreign.fmu"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("modelDescription.xml", xml)
    return path


@pytest.mark.parametrize("xml, message", [
    ('<fmiModelDescription fmiVersion="3.0" modelName="m" instantiationToken="g"/>', "not an FMI 2.0"),
    ('<fmiModelDescription fmiVersion="2.0" modelName="m" guid="g"><ModelExchange modelIdentifier="m"/>'
     '</fmiModelDescription>', "no co-simulation interface"),
    ('<fmiModelDescription fmiVersion="2.0" modelName="m"><CoSimulation modelIdentifier="m"/>'
     '</fmiModelDescription>', "lacks guid"),
    ('<fmiModelDescription fmiVersion="2.0" modelName="m" guid="g"><CoSimulation modelIdentifier="m"/>'
     '<ModelVariables><ScalarVariable name="x" valueReference="-1"><Real/></ScalarVariable></ModelVariables>'
     '</fmiModelDescription>', "malformed ScalarVariable 'x'"),
    ('<fmiModelDescription fmiVersion="2.0" modelName="m" guid="g"><CoSimulation modelIdentifier="m"/>'
     '<ModelVariables><ScalarVariable name="x" valueReference="1"/></ModelVariables>'
     '</fmiModelDescription>', "malformed ScalarVariable 'x'"),
    ('<fmiModelDescription fmiVersion="2.0"', "XMLSyntaxError"),
])
def test_a_foreign_model_description_is_a_one_line_error(tmp_path, xml, message):
    with pytest.raises(fmu.FMULoadError, match=message):
        fmu.load(_fmu_with(tmp_path, xml))


def test_the_model_description_reads_no_external_entity(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("SECRET")
    xml = (f'<?xml version="1.0"?><!DOCTYPE m [<!ENTITY e SYSTEM "file://{secret}">]>'
           '<fmiModelDescription fmiVersion="2.0" modelName="&e;" guid="g"><CoSimulation modelIdentifier="m"/>'
           '</fmiModelDescription>')
    with pytest.raises(fmu.FMULoadError, match="external entity") as error:
        fmu.load(_fmu_with(tmp_path, xml))
    assert "SECRET" not in str(error.value)


def test_the_default_cache_is_per_user_not_per_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("MEMWING_FMU_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert fmu_cache.cache_root() == tmp_path / "memwing" / "fmus"
    monkeypatch.setenv("MEMWING_FMU_CACHE", str(tmp_path / "mine"))
    assert fmu_cache.cache_root() == tmp_path / "mine"


def test_an_fmu_without_binaries_is_rebuilt(tmp_path):
    """A loaded FMU's bundled pythonfmu (no binaries) once shadowed the installed one, and
    later builds in that process wrote FMUs without binaries: they are refused and rebuilt."""
    case = cases.get("square", nc=2, ns=2)
    paths = fmu_cache.build_or_reuse(case, tmp_path)
    target = paths["UniformPressure"]
    stripped = tmp_path / "stripped.fmu"
    with zipfile.ZipFile(target) as src, zipfile.ZipFile(stripped, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("binaries/"):
                dst.writestr(item, src.read(item))
    shutil.copy(stripped, target)
    assert "has no binaries" in fmu_cache.check_built(target, "UniformPressure", case)
    fmu_cache.build_or_reuse(case, tmp_path)
    assert fmu_cache.check_built(target, "UniformPressure", case) is None
