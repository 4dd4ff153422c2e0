"""Each option is declared once (memwing.options) and reaches every route it names: the
command's flags, the case file's [solver] table, the API's keywords, the FMU parameter that
carries it, and the manual's tables."""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import pytest

from memwing import case_file, cases, options
from orchestrator import cli

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = {"int": "7", "float": "0.25", "str": None, "meshes": "4x4,6x6"}


def sample(o: options.Option):
    """A valid value of ``o`` other than its default: (command-line text, value)."""
    if o.kind == "str":
        value = next(c for c in o.choices if c != o.default)
        return value, value
    if o.kind == "meshes":
        return "4x4,6x6", [(4, 4), (6, 6)]
    text = SAMPLE[o.kind]
    if o.name == "max_steps":
        text = "700"
    if o.name in ("growth_limit", "divergence_factor"):
        text = "3.5"
    value = o.parse(text)
    return text, value


@pytest.mark.parametrize("name", list(options.OPTIONS))
def test_every_option_reaches_the_command_line_of_every_command(name):
    o = options.OPTIONS[name]
    text, value = sample(o)
    parser = cli.build_parser()
    for command in (["run", "sail"], ["sweep", "sail", "--out", "x", "--alpha", "4"],
                    ["study", "mesh", "sail", "--meshes", "4x4,6x6,8x8"]):
        args = parser.parse_args([*command, o.flag, text])
        assert options.from_arguments(args) == {name: value}, command


@pytest.mark.parametrize("name", list(options.OPTIONS))
def test_every_option_reaches_the_case_file_and_the_api(name, tmp_path):
    o = options.OPTIONS[name]
    _, value = sample(o)
    assert name in case_file.SCHEMA["solver"]
    file = tmp_path / "wing.toml"
    toml = repr(value).replace("(", "[").replace(")", "]") if o.kind == "meshes" else \
        (f'"{value}"' if isinstance(value, str) else repr(value))
    file.write_text((ROOT / "examples" / "wings" / "ar6_clamped.toml").read_text() + f"\n[solver]\n{name} = {toml}\n")
    _, solver = cases.load(file)
    from_file = options.resolve(solver)
    assert getattr(from_file, name) == value
    assert getattr(options.resolve({}, {name: value}), name) == value       # orchestrator.run(**given)
    assert getattr(options.resolve(solver, {name: None}), name) == value    # None keeps the file's


def test_the_fmu_parameters_carry_the_options_defaults(tmp_path):
    """An option that sets an FMU parameter is that parameter, with its default as start value."""
    import build_fmus
    from lxml import etree

    carried = {o.fmu: o for o in options.OPTIONS.values() if o.fmu}
    assert carried
    models = sorted({model for model, _ in carried})
    fmus = build_fmus.build(cases.get("square", nc=2, ns=2), tmp_path, models=models)
    for (model, parameter), o in carried.items():
        with zipfile.ZipFile(fmus[model]) as z:
            root = etree.fromstring(z.read("modelDescription.xml"))
        [variable] = root.xpath(f"//ScalarVariable[@name='{parameter}']")
        assert variable.get("causality") == "parameter"
        assert float(variable[0].get("start")) == o.default
        assert variable.get("description") == o.help
        assert variable.get("variability") == ("tunable" if o.name == "tangent_reuse" else "fixed")


@pytest.mark.parametrize("page", ["usage.md", "case_files.md"])
def test_the_manual_lists_every_option_as_declared(page):
    text = (ROOT / "docs" / page).read_text()
    assert options.docs_block() in text, (f"docs/{page}: the options table is not today's; paste the "
                                          "output of `python -m memwing.options` between its markers")


@pytest.mark.parametrize("bad, message", [
    ({"n_steps": 0}, "n_steps must be >= 1, got 0"), ({"tol": 0.0}, r"tol must lie in \(0, 1\), got 0.0"),
    ({"acceleration": "nope"}, "acceleration must be one of constant, aitken, iqn-ils"),
    ({"omega": 1.5}, r"omega must lie in \(0, 1\]"), ({"n_steps": 2.5}, "n_steps must be an integer"),
    ({"max_steps": 50}, "max_steps must be an integer >= n_steps"), ({"relaxation": float("nan")}, "finite"),
    ({"sequence": "4x4"}, "sequence must be 'auto', 'none' or a list"), ({"tol": True}, "finite number")])
def test_a_bad_option_is_named_where_it_enters(bad, message):
    with pytest.raises(ValueError, match=message):
        options.Settings(**bad)


def test_settings_are_values():
    s = options.Settings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.tol = 1.0
    assert dataclasses.replace(s, tol=1e-9).tol == 1e-9 and s.structure_error == s.tol / 10
