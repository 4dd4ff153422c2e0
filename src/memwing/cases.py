"""The paper's four configurations as data (Sec. III).

Every case is dimensional (SI) but set by its nondimensional parameters: the material
(E, d) is a sailcloth-like film, and the free-stream speed follows from Pi1 (Eq. 11),
``q = E d / (b Pi1^3)``. Results depend only on Pi1, alpha, nu, the planform and the
boundary conditions.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass, field, replace

from . import mesh as meshes
from .membrane import Membrane
from .nondim import dynamic_pressure
from .wrinkle import check_material

E_FILM = 1.0e9       # Pa, a polyester sailcloth film
D_FILM = 2.0e-4      # m
RHO_AIR = 1.225      # kg/m3


@dataclass(frozen=True)
class Case:
    """One configuration: planform, material, boundary conditions and flow."""

    name: str
    mesh: meshes.Mesh
    constraints: dict
    span: float                  # b of Pi1 and Eq. (8), m
    S_ref: float                 # planform area, m2
    c_ref: float                 # root chord (the sail's foot), m
    Pi1: float
    alpha: float                 # rad
    nu: float
    aero: str = "VortexLattice"  # or "UniformPressure"
    E: float = E_FILM
    thickness: float = D_FILM
    rho: float = RHO_AIR
    prestrain: float = 0.0       # artificial prestrain (Sec. III.A); 0 = sized to the first load
    notes: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        check_material(self.E, self.nu)
        for name in ("thickness", "rho", "Pi1", "span", "S_ref", "c_ref"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not math.isfinite(self.alpha) or abs(self.alpha) >= math.pi / 2:
            raise ValueError(f"alpha must be finite and below 90 degrees, got {math.degrees(self.alpha)!r} deg")
        if self.prestrain < 0 or not math.isfinite(self.prestrain):
            raise ValueError(f"prestrain must be finite and >= 0, got {self.prestrain!r}")
        if not (math.isfinite(self.V_final) and self.V_final > 0):   # q is checked on the way
            raise ValueError(f"Pi1 = {self.Pi1!r} gives a free-stream speed of {self.V_final!r} m/s")

    @property
    def q(self) -> float:
        """Final dynamic pressure (the applied pressure for UniformPressure), Pa."""
        return dynamic_pressure(self.Pi1, self.E, self.thickness, self.span)

    @property
    def V_final(self) -> float:
        """Final free-stream speed, m/s."""
        return math.sqrt(2.0 * self.q / self.rho)

    @property
    def alpha_deg(self) -> float:
        return math.degrees(self.alpha)

    def membrane(self, **options) -> Membrane:
        """A fresh membrane for this case (options go to :class:`Membrane`)."""
        return Membrane(self.mesh, self.E, self.nu, self.thickness, self.constraints,
                        span=self.span, **options)


def square(nc=16, ns=16, Pi1=10.0, nu=0.3, alpha_deg=0.0, chordwise="uniform") -> Case:
    """Fig. 4a: clamped square of side 1 m under uniform pressure p = q."""
    return Case("square", meshes.rectangle(1.0, 1.0, nc, ns, chordwise, "uniform", y0=0.0),
                {"perimeter": "xyz"}, span=1.0, S_ref=1.0, c_ref=1.0, Pi1=Pi1,
                alpha=math.radians(alpha_deg), nu=nu, aero="UniformPressure",
                notes="all perimeter displacements fixed; pressure p = E d / (c Pi1^3)")


def elliptic(nc=8, ns=40, aspect_ratio=6.0, alpha_deg=1.0, nu=0.3, Pi1=10.0,
             chordwise="uniform") -> Case:
    """Fig. 4b: rigid flat elliptic plate, root chord 1 m, b = pi A c0 / 4."""
    if not aspect_ratio > 0:
        raise ValueError(f"aspect_ratio must be positive, got {aspect_ratio!r}")
    span = math.pi * aspect_ratio / 4.0
    return Case("elliptic", meshes.ellipse(1.0, span, nc, ns, chordwise, "cosine"),
                {"perimeter": "xyz"}, span=span, S_ref=math.pi * span / 4.0, c_ref=1.0, Pi1=Pi1,
                alpha=math.radians(alpha_deg), nu=nu,
                notes=f"rigid flat plate, aspect ratio {aspect_ratio:g}",
                extra={"aspect_ratio": aspect_ratio})


def rectangular(nc=16, ns=16, Pi1=15.0, alpha_deg=15.0, nu=0.5, chordwise="uniform") -> Case:
    """Figs. 5-6: flat rectangular wing of aspect ratio 2 (chord 1 m, span 2 m); leading
    edge and both side edges fixed, trailing edge free."""
    return Case("rectangular", meshes.rectangle(1.0, 2.0, nc, ns, chordwise, "uniform"),
                {"leading_edge": "xyz", "side_edges": "xyz"}, span=2.0, S_ref=2.0, c_ref=1.0,
                Pi1=Pi1, alpha=math.radians(alpha_deg), nu=nu,
                notes="leading edge and side edges fixed (u = 0), trailing edge free")


def sail(nc=24, ns=24, Pi1=17.0, alpha_deg=20.0, nu=0.5, chordwise="uniform") -> Case:
    """Figs. 7-8, Table 1: right-triangle Marconi sail, foot 1 m, luff 2 m (b^2/S = 4).

    Luff pinned (u1 = u3 = 0) and free to slide along the mast (u2 free) except at the
    head, which the halyard holds (u = 0); clew pinned (u = 0); foot and leech free.
    With every luff node free in u2 there is no static equilibrium (DESIGN.md sec. 3).
    """
    return Case("sail", meshes.triangle(1.0, 2.0, nc, ns, chordwise, "uniform"),
                {"luff": "xz", "head": "xyz", "clew": "xyz"}, span=2.0, S_ref=1.0, c_ref=1.0,
                Pi1=Pi1, alpha=math.radians(alpha_deg), nu=nu,
                notes="luff pinned, sliding along the mast (u2 free); head held by the halyard "
                      "(u2 = 0); clew pinned; foot and leech free; no image sail")


CASES = {"square": square, "elliptic": elliptic, "rectangular": rectangular, "sail": sail}


def get(name: str, **parameters) -> Case:
    """The case ``name`` with parameters overridden: the factory's own (nc, ns, Pi1,
    alpha_deg, nu, chordwise, ...) and any :class:`Case` field (E, thickness, rho,
    prestrain). ``None`` values keep the default."""
    try:
        factory = CASES[name]
    except KeyError:
        raise ValueError(f"unknown case {name!r}; choose one of {sorted(CASES)}") from None
    given = {k: v for k, v in parameters.items() if v is not None}
    own = set(inspect.signature(factory).parameters)
    fields = {f.name for f in dataclasses.fields(Case)} - {"name", "mesh", "constraints"}
    unknown = set(given) - own - fields
    if unknown:
        raise ValueError(f"case {name!r} has no parameter(s) {sorted(unknown)}")
    case = factory(**{k: v for k, v in given.items() if k in own})
    return replace(case, **{k: v for k, v in given.items() if k not in own})
