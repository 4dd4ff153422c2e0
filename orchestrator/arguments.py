"""The command line's shared arguments: the case, its overrides, the FMUs a run couples, the
cluster of a study, and the solver's options (generated from memwing.options)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from memwing import cases, options
from memwing.cases import parse_override
from memwing.options import argparse_type, parse_mesh

MESH = argparse_type(parse_mesh)


class Help(argparse.ArgumentDefaultsHelpFormatter):
    """Show a default only where there is one (the case's defaults are named in the text)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def parse_parameter(text: str) -> tuple[str, float]:
    """NAME=NUMBER of --aero-set."""
    name, sep, value = text.partition("=")
    try:
        if sep and name.strip():
            return name.strip(), float(value)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"an FMU parameter must look like NAME=NUMBER, got {text!r}")


def case_argument(p) -> None:
    p.add_argument("case", help="a case file FILE.toml (docs/case_files.md), or one of the paper's cases: "
                   + ", ".join(cases.PAPER_CASES_NAMES) + " (examples/cases/NAME.toml)")


def add_model_options(p) -> None:
    """--aero, --aero-set, --fmu-dir: which FMUs a run couples and where they are built."""
    p.add_argument("--aero", type=Path, help="an aero FMU to couple instead of memwing's VortexLattice "
                   "(docs/aero_models.md); every report then comes from its outputs")
    p.add_argument("--aero-set", type=parse_parameter, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter of the aero FMU by name (a number), e.g. a model option "
                        "of its own; repeatable")
    p.add_argument("--fmu-dir", type=Path,
                   help="where the FMUs are built and reused from (default: $MEMWING_FMU_CACHE, else "
                        "~/.cache/memwing/fmus; safe to share between concurrent runs)")


def add_case_options(p, square_note: bool = True) -> None:
    """--set KEY=VALUE and the one-value shortcuts --Pi1, --Pi2, --alpha, --nu, --aspect-ratio."""
    p.add_argument("--set", dest="overrides", type=argparse_type(parse_override), action="append", default=[],
                   metavar="KEY=VALUE", help="set a case-file key, e.g. flow.alpha_deg=10, "
                   "material.E=2e9, or a short name (alpha_deg=10); repeatable")
    p.add_argument("--Pi1", type=float, help="aeroelastic parameter (E d / (q b))^(1/3), dimensionless"
                   + (" (square: one value instead of the sweep 5, 10, 20, 40)" if square_note else ""))
    p.add_argument("--Pi2", type=float, help="pretension parameter eps0 E d / (q b) (Eq. 11), dimensionless")
    p.add_argument("--bending", action="store_true", help="give the membrane its film's bending stiffness "
                   "E d^3 / (12 (1 - nu^2)) (not in the paper; see docs/usage.md)")
    p.add_argument("--alpha", type=float, help="angle of attack, degrees")
    p.add_argument("--nu", type=float, help="Poisson's ratio, dimensionless")
    p.add_argument("--aspect-ratio", type=float, help="a rectangle's or an ellipse's aspect ratio"
                   + (" (elliptic: one value instead of 4, 6, 8)" if square_note else ""))


def case_overrides(args) -> dict:
    """Case-file keys set by options (--set last, so it wins)."""
    return {"flow.Pi1": args.Pi1, "flow.alpha_deg": args.alpha, "material.nu": args.nu,
            "material.Pi2": args.Pi2, "material.bending": args.bending or None,
            "planform.aspect_ratio": args.aspect_ratio, **dict(args.overrides)}


def add_cluster_options(p) -> None:
    """--workers, --scheduler: where the points of a study run."""
    p.add_argument("--workers", type=int, help="worker processes of the local Dask cluster, one thread and "
                   "one BLAS thread each (default: the usable CPUs, here %d)" % len(os.sched_getaffinity(0)))
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the points on an existing Dask cluster, "
                   "e.g. tcp://head:8786, instead of a local one (docs/studies.md)")


def add_solver_options(p) -> None:
    """The solver's options, one flag each (memwing.options)."""
    options.add_arguments(p)
