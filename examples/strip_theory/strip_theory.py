"""FMU ``StripTheory``: an example third-party aerodynamic FMU for memwing (strip theory).

Every spanwise strip j of the lattice (between the node lines j and j+1) is taken as a
two-dimensional thin airfoil and solved by the discrete-vortex form of thin-airfoil theory
(the lumped-vortex method of Katz & Plotkin, *Low-Speed Aerodynamics*); an optional lifting-line
correction accounts for the aspect ratio. Build it with memwing's plumbing and check it:

    python build_fmus.py --case rectangular --mesh 16x16 --aero-script examples/strip_theory/strip_theory.py
    memwing check-aero fmu-build/rectangular-16x16/StripTheory.fmu

Equations (see docs/aero_models.md):

* Section of strip j: the points P_i = (node(i, j) + node(i, j+1)) / 2, i = 0..nc, in the
  x-z plane (the plane of the free stream V (cos alpha, sin alpha)). Panel i runs from P_i
  to P_(i+1): length l_i, normal n_i = (-t_z, t_x) with t_i its unit tangent (+z when flat).
* A point vortex Gamma_i (clockwise positive) at the panel's quarter point, a collocation
  point c_k at its three-quarter point; no flow through the panels:

      sum_i Gamma_i K(c_k - v_i) . n_k = -V (cos alpha, sin alpha) . n_k,
      K(d) = (d_z, -d_x) / (2 pi |d|^2)      (velocity of a unit clockwise vortex)

  The local incidence comes in through the normals: a cambered or twisted membrane changes
  the lift. On a flat plate this gives exactly CL = 2 pi sin(alpha) and the centre of
  pressure at the quarter chord, for any number of panels.
* Pressure jump (Kutta-Joukowski per panel): dp_i = rho V Gamma_i / l_i = p_lower - p_upper,
  positive along the panel normal of docs/fmus.md (its sign follows that normal).
* Strip lift rho V sum_i Gamma_i per unit span over the strip width b_j (the distance
  between the strip's side lines in the y-z plane): CL = sum_j rho V Gamma_j b_j / (q S_ref),
  q = rho V^2 / 2.
* Lifting line (parameter ``aspect_ratio`` A > 0): every strip sees the free stream turned
  down by the induced angle eps = CL / (pi A) of an elliptic loading. The solution is linear
  in the free-stream direction, Gamma(alpha - eps) ~ Gamma_0 - eps Gamma_1 (Gamma_1 the
  solution for the direction (-sin alpha, cos alpha)), so eps = CL_0 / (pi A + CL_1), and
  CDi = CL^2 / (pi A). A = 0: pure strip theory, CDi = 0. The flat plate then gives
  CL = 2 pi sin(alpha) A / (A + 2 cos(alpha)) (Prandtl's 2 pi A / (A + 2) per radian).
* CM_le: moment about the undeformed root leading edge (as memwing's VortexLattice), of the
  panel forces dp_i area_i (unit normal) at the panels' quarter points, nose-up positive,
  over q S_ref c_ref.

The coefficients do not depend on V (they are computed at unit speed); at V = 0, dp = 0.
The model keeps no state between steps.
"""

import numpy as np

from memwing_fmi import AeroSlave, Fmi2Causality


def strip_solution(grid, alpha, S_ref, aspect_ratio=0.0):
    """Strip theory on a grid (ns+1, nc+1, 3) of node positions, at unit dynamic pressure.

    Returns (cp, CL, eps): cp (ns, nc) = dp / q along the docs' panel normals, the lift
    coefficient and the induced angle of the lifting-line correction (0 when A = 0)."""
    from memwing.mesh import panel_normals

    P = 0.5 * (grid[:-1] + grid[1:])[..., [0, 2]]            # (ns, nc+1, 2) section points
    d = np.diff(P, axis=1)                                   # (ns, nc, 2) panel vectors
    length = np.linalg.norm(d, axis=-1)
    normal = np.stack([-d[..., 1], d[..., 0]], axis=-1) / length[..., None]
    vortex, colloc = P[:, :-1] + 0.25 * d, P[:, :-1] + 0.75 * d
    r = colloc[:, :, None, :] - vortex[:, None, :, :]       # (ns, k, i, 2)
    K = np.stack([r[..., 1], -r[..., 0]], axis=-1) / (2 * np.pi * (r * r).sum(-1))[..., None]
    A = np.einsum("skid,skd->ski", K, normal)
    free = np.array([[np.cos(alpha), np.sin(alpha)], [-np.sin(alpha), np.cos(alpha)]])
    gamma = np.linalg.solve(A, -np.einsum("skd,ed->ske", normal, free))   # (ns, nc, 2)
    sides = grid.mean(axis=1)[:, 1:]                         # side lines' mean (y, z)
    width = np.linalg.norm(np.diff(sides, axis=0), axis=-1)   # (ns,)
    CL = 2.0 * np.einsum("sie,s->e", gamma, width) / S_ref   # CL of both solutions
    eps = CL[0] / (np.pi * aspect_ratio + CL[1]) if aspect_ratio > 0 else 0.0
    g = gamma[..., 0] - eps * gamma[..., 1]
    n3 = panel_normals(grid)                                 # docs' normals, 2 area long
    side = np.where(n3[..., 0] * normal[..., 0] + n3[..., 2] * normal[..., 1] < 0, -1.0, 1.0)
    return side * 2.0 * g / length, CL[0] - eps * CL[1], eps


class StripTheory(AeroSlave):
    description = "strip theory: a discrete-vortex thin airfoil per spanwise strip, lifting-line corrected"
    author = "an example third party"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)               # reads the case; registers nc, ns
        case = self.case()
        self.register_aero_interface(case.mesh.nodes, case.V_final)   # x, y, z, V_inf, dp, ...
        span = np.ptp(case.mesh.nodes[:, 1])
        par = dict(causality=Fmi2Causality.parameter)                # fixed by default
        self.add_real("alpha", None, case.alpha, "rad", "angle of attack", display_unit="deg", **par)
        self.add_real("rho", None, case.rho, "kg/m3", "air density", **par)
        self.add_real("S_ref", None, case.S_ref, "m2", "reference area of the coefficients", **par)
        self.add_real("c_ref", None, case.c_ref, "m", "reference chord of CM_le", **par)
        self.add_real("aspect_ratio", None, span**2 / case.S_ref, "1",
                      "aspect ratio of the lifting-line correction (0: pure strip theory)", **par)
        out = dict(causality=Fmi2Causality.output)
        self.add_real("CL", None, 0.0, "1", "lift coefficient of the last step", **out)
        self.add_real("CDi", None, 0.0, "1", "induced drag coefficient CL^2 / (pi A) (0 if A = 0)", **out)
        self.add_real("CM_le", None, 0.0, "1", "moment about the root leading edge, nose-up positive", **out)
        self.add_real("eps", None, 0.0, "rad", "induced angle of the lifting-line correction", **out)

    def initialize_model(self):
        """Check the fixed parameters once, keep what every step needs."""
        alpha, A = self.value("alpha"), self.value("aspect_ratio")
        if not (np.isfinite(alpha) and abs(alpha) < 0.5 * np.pi):
            raise ValueError(f"alpha must be finite and below 90 degrees, got {np.degrees(alpha)} deg")
        if not (np.isfinite(A) and A >= 0):
            raise ValueError(f"aspect_ratio must be finite and >= 0, got {A}")
        for name in ("rho", "S_ref", "c_ref"):
            if not (np.isfinite(self.value(name)) and self.value(name) > 0):
                raise ValueError(f"{name} must be positive and finite, got {self.value(name)}")
        from memwing.vortex_lattice import VortexLattice

        # moments about the case's moment point, by default the undeformed root leading edge
        # (as memwing's lattice takes them)
        case = self.case()
        point = getattr(case, "moment_point", None)
        if point is None:
            point = VortexLattice(self.nc, self.ns).reference(case.mesh.nodes)["moment_point"]
        self.model = {"moment_point": np.asarray(point, dtype=float)}

    def step(self, current_time, step_size):
        from memwing.mesh import panel_normals

        V = self.speed(current_time, step_size)          # V_inf after the ramp; sets V_used
        grid = self.positions().reshape(self.ns + 1, self.nc + 1, 3)
        A, S_ref, c_ref = self.value("aspect_ratio"), self.value("S_ref"), self.value("c_ref")
        cp, CL, eps = strip_solution(grid, self.value("alpha"), S_ref, A)
        force = 0.5 * cp[..., None] * panel_normals(grid)          # panel forces / q
        quarter = 0.375 * (grid[:-1, :-1] + grid[1:, :-1]) + 0.125 * (grid[:-1, 1:] + grid[1:, 1:])
        moment = np.cross(quarter - self.model["moment_point"], force).sum(axis=(0, 1))[1]
        self.put("dp", 0.5 * self.value("rho") * V**2 * cp.ravel())   # panel p = j*nc + i + 1
        self.put("CL", CL)
        self.put("CDi", CL**2 / (np.pi * A) if A > 0 else 0.0)
        self.put("CM_le", moment / (S_ref * c_ref))
        self.put("eps", eps)

    # Stateless: the FMU state (all variables, the step count) is BufferedSlave's; a model
    # with memory (a wake, a factorization) returns it here as a dict of arrays and scalars.
    def model_state(self):
        return None

    def restore_model(self, state):
        pass
