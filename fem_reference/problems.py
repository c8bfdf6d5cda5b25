"""Python API for the textbook checks: thick-walled cylinder under pressure, Prandtl punch.

Both are built from an outline polygon with the same mesher, element, material law and
solver as the forming runs; only the loads differ (follower pressure on edges, prescribed
displacements on dofs).
"""

from __future__ import annotations

import numpy as np

from .meshing import mesh_outline
from .model import Loads, Model
from .parameters import defaults
from .solver import NotConverged, Stats, advance


def perfectly_plastic(youngs_modulus=70e9, poisson_ratio=0.3, yield_stress=34e6) -> dict:
    return dict(name="epp", youngs_modulus=youngs_modulus, poisson_ratio=poisson_ratio,
                density=2700.0, yield_stress=yield_stress, plastic=True, hardening="none",
                hardening_modulus=0.0, swift_k=None, swift_n=None, swift_eps0=None)


def arc(center, radius, a0, a1, n=200):
    t = np.linspace(a0, a1, n)
    return np.column_stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)])


# ------------------------------------------------------------------ thick-walled cylinder
class ThickCylinder:
    """Quarter of a plane-strain tube a <= r <= b with symmetry on x = 0 and y = 0 and a
    follower pressure p on r = a."""

    def __init__(self, a=0.01, b=0.013, material=None, elements_through=6, fem=None):
        self.a, self.b = a, b
        self.material = material or perfectly_plastic()
        self.params = defaults() | (fem or {})
        h = (b - a) / elements_through
        outline = np.vstack([[a, 0.0], arc((0, 0), b, 0.0, np.pi / 2),
                             arc((0, 0), a, np.pi / 2, 0.0)[:-1]])
        # start at (a, 0): (a,0) -> (b,0) along y=0 is the first edge of the outline
        mesh = mesh_outline(outline, lambda p: np.full(len(np.atleast_2d(p)), h))
        probe = Model(mesh, self.material, intorder=self.params["quadrature_order"])
        X = probe.X
        tol = 1e-6 * a
        fixed = np.concatenate([2 * np.flatnonzero(np.abs(X[:, 0]) < tol),
                                2 * np.flatnonzero(np.abs(X[:, 1]) < tol) + 1])
        mid = X[probe.boundary_edges[:, 1]]
        inner = np.abs(np.hypot(*mid.T) - a) < 1e-3 * a
        self.model = Model(mesh, self.material, intorder=self.params["quadrature_order"],
                           fbar=self.params["volumetric"] == "mean_dilatation",
                           fixed_dofs=fixed, pressure_facets=inner)
        self.model_fixed_values = np.zeros(len(self.model.fixed))
        self.stats = Stats()

    def loads(self, p):
        return Loads(pressure=p, prescribed=self.model_fixed_values)

    def first_yield_pressure(self):
        return self.material["yield_stress"] * (self.b**2 - self.a**2) / np.sqrt(
            3 * self.b**4 + (1 - 2 * self.material["poisson_ratio"]) ** 2 * self.a**4)

    def collapse_pressure(self):
        return 2 / np.sqrt(3) * self.material["yield_stress"] * np.log(self.b / self.a)

    def lame_inner_displacement(self, p):
        e, nu = self.material["youngs_modulus"], self.material["poisson_ratio"]
        a, b = self.a, self.b
        A = p * a**2 / (b**2 - a**2)
        B = p * a**2 * b**2 / (b**2 - a**2)
        return (1 + nu) / e * ((1 - 2 * nu) * A * a + B / a)

    def load_to(self, p, step=None, stops=()):
        p0 = getattr(self, "p", 0.0)
        advance(self.model, p0, p, self.loads, self.params | {"max_increment": step or p,
                                                              "increment": step or p,
                                                              "min_increment": 1e-6 * p},
                self.stats, stops=stops)
        self.p = p

    def inner_radial_displacement(self):
        X = self.model.X
        r = np.hypot(*X.T)
        inner = np.abs(r - self.a) < 1e-6 * self.a
        u = self.model.u.reshape(-1, 2)[inner]
        return float(np.mean((u * X[inner]).sum(1) / r[inner]))

    def inner_mises_max(self):
        """Largest von Mises stress on r = a, from the nodal recovery (element fits)."""
        from .material import mises

        sig = self.model.nodal_average(self.model.cauchy())
        r = np.hypot(*self.model.X.T)
        return float(mises(sig[np.abs(r - self.a) < 1e-6 * self.a]).max())

    def limit_pressure(self, p_start, p_stop, step):
        """Raise the pressure until equilibrium is lost; the last converged pressure."""
        self.load_to(p_start)
        try:
            advance(self.model, p_start, p_stop, self.loads,
                    self.params | {"max_increment": step, "increment": step,
                                   "min_increment": 1e-4 * step, "newton_max_iter": 10},
                    self.stats, on_converged=lambda lam, out, it: setattr(self, "p", lam))
        except NotConverged:
            pass
        return self.p


# --------------------------------------------------------------------------- Prandtl punch
class PrandtlPunch:
    """Half of a smooth rigid flat punch (half-width b) pressed into a block of half-width
    `width` * b and depth `depth` * b: u_y = -delta prescribed under the punch, u_x free
    there; symmetry on x = 0, rollers on the far side, bottom fixed."""

    def __init__(self, b=0.005, width=5.0, depth=5.0, h_corner=None, h_far=None,
                 material=None, fem=None):
        self.b = b
        self.material = material or perfectly_plastic()
        self.params = defaults() | (fem or {})
        W, D = width * b, depth * b
        h0 = h_corner or b / 12
        h1 = h_far or b / 1.5
        corner = np.array([b, 0.0])

        def size(p):
            d = np.hypot(*(np.atleast_2d(p) - corner).T)
            return np.minimum(h0 + 0.35 * d, h1)

        outline = np.array([[0.0, -D], [W, -D], [W, 0.0], [b, 0.0], [0.0, 0.0]])
        # densify the top edge so the punch corner is an outline vertex the mesher keeps
        mesh = mesh_outline(outline, size)
        probe = Model(mesh, self.material, intorder=self.params["quadrature_order"])
        X = probe.X
        tol = 1e-6 * b
        top = np.abs(X[:, 1]) < tol
        self.punch_nodes = np.flatnonzero(top & (X[:, 0] <= b + tol))
        fixed_x = np.flatnonzero((np.abs(X[:, 0]) < tol) | (np.abs(X[:, 0] - W) < tol)
                                 | (np.abs(X[:, 1] + D) < tol))
        fixed_y = np.flatnonzero((np.abs(X[:, 1] + D) < tol) | (top & (X[:, 0] <= b + tol)))
        fixed = np.concatenate([2 * fixed_x, 2 * fixed_y + 1])
        self.model = Model(mesh, self.material, intorder=self.params["quadrature_order"],
                           fbar=self.params["volumetric"] == "mean_dilatation",
                           fixed_dofs=fixed)
        m = self.model
        self.punch_dofs = 2 * self.punch_nodes + 1
        self.is_punch = np.isin(m.fixed, self.punch_dofs)
        self.stats = Stats()
        self.curve = [(0.0, 0.0)]

    def loads(self, delta):
        values = np.where(self.is_punch, -delta, 0.0)
        return Loads(prescribed=values)

    def mean_pressure(self, out):
        """Punch force per unit thickness (the internal force at the punch dofs) / b."""
        return -float(out["fint"][self.punch_dofs].sum()) / self.b

    def press(self, delta, step):
        def record(lam, out, it):
            self.curve.append((lam, self.mean_pressure(out)))

        advance(self.model, self.curve[-1][0], delta, self.loads,
                self.params | {"max_increment": step, "increment": step,
                               "min_increment": 1e-4 * step}, self.stats, on_converged=record)
        return np.array(self.curve)

    @staticmethod
    def prandtl_pressure(yield_stress):
        return (2 + np.pi) * yield_stress / np.sqrt(3)
