"""The values a study is given on the command line: comma lists, ranges A0:A1:DA, JSON,
and lists of meshes (docs/studies.md)."""

from __future__ import annotations

import argparse
import json
import math
import re

from memwing import cases
from memwing.options import parse_mesh

MAX_POINTS = 100_000

_NUMBER = r"\s*[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\s*"
_RANGE = re.compile(rf"({_NUMBER}):({_NUMBER}):({_NUMBER})")


def split_list(text: str) -> list[str]:
    """Split ``text`` at the commas outside brackets and quotes."""
    items, depth, quote, start = [], 0, None, 0
    for k, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:k])
            start = k + 1
    items.append(text[start:])
    return [item.strip() for item in items]


def expand_range(text: str) -> list[float] | None:
    """The values of ``A0:A1:DA`` (A1 included when it lies on the grid), or None if ``text``
    is no range. ValueError for a zero step, a step away from A1 or too many values."""
    m = _RANGE.fullmatch(text)
    if not m:
        return None
    a0, a1, da = (float(g) for g in m.groups())
    if da == 0:
        raise ValueError(f"{text!r}: the step DA of A0:A1:DA must not be zero")
    if (a1 - a0) / da < 0:
        raise ValueError(f"{text!r}: the step {da:g} leads away from {a1:g}; "
                         f"use {a0:g}:{a1:g}:{-da:g}")
    n = math.floor((a1 - a0) / da * (1 + 1e-12) + 1e-9)
    if n + 1 > MAX_POINTS:
        raise ValueError(f"{text!r} has {n + 1} values; at most {MAX_POINTS}")
    # A0 + k DA, rounded to 12 significant digits: 0:1:0.1 gives 0.3, not 0.30000000000000004
    return [float(f"{a0 + k * da:.12g}") for k in range(n + 1)]


def parse_values(text: str, numeric: bool) -> list:
    """A comma list of values and ranges A0:A1:DA; numbers if ``numeric``, else each value
    read as JSON (3, 0.5, "cosine", [1, 2]) or taken as text. Duplicates are dropped."""
    if not text.strip():
        raise ValueError("no values given")
    values = []
    for item in split_list(text):
        if not item:
            raise ValueError(f"{text!r} has an empty value")
        expanded = expand_range(item)
        if expanded is not None:
            values.extend(expanded)
            continue
        if ":" in item and re.fullmatch(r"[-+.\deE:\s]*", item):
            raise ValueError(f"{item!r} is not a range: give A0:A1:DA, three numbers")
        if numeric:
            try:
                value = float(item)
            except ValueError:
                raise ValueError(f"{item!r} is not a number") from None
            if not math.isfinite(value):
                raise ValueError(f"{item!r} is not a finite number")
            values.append(value)
        else:
            try:
                values.append(json.loads(item))
            except json.JSONDecodeError:
                values.append(item)
    unique = {}
    for v in values:
        unique.setdefault(json.dumps(v, sort_keys=True), v)
    if len(unique) > MAX_POINTS:
        raise ValueError(f"{len(unique)} values; at most {MAX_POINTS}")
    return list(unique.values())


def numbers(flag: str):
    """An argparse type: the numbers of ``flag``'s VALUES (parse_values)."""
    def parse(text):
        try:
            return parse_values(text, numeric=True)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = flag.lstrip("-")
    return parse


def parse_set(text: str) -> tuple[str, list]:
    """KEY=V1,V2,... of ``memwing sweep --set``: a case-file key or a short name
    (memwing.cases.case_file_key), and its values (parse_values)."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key or not all(part.isidentifier() for part in key.split(".")):
        raise argparse.ArgumentTypeError(f"--set must look like KEY=V1,V2,..., got {text!r}")
    try:
        key = cases.case_file_key(key)
        return key, parse_values(values, numeric=False)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--set {key}: {exc}") from None


def meshes(text: str) -> list[tuple[int, int]]:
    """NCxNS,NCxNS,... of ``memwing study mesh --meshes``: three or more distinct meshes."""
    try:
        found = [parse_mesh(item) for item in split_list(text)]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if len(set(found)) != len(found):
        raise argparse.ArgumentTypeError(f"a mesh is given twice in {text!r}")
    if len(found) < 3:
        raise argparse.ArgumentTypeError(f"a mesh study needs three or more meshes, got {text!r}")
    return found
