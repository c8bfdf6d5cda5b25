"""The plastic volume projection (pressure-Poisson equation on the yielded particles)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sph
from sph import kernels, passes, projection, records
from tests.exact import homogeneous_compression
from tests.side_by_side import side_by_side

DX = 1e-3
H = 1.5 * DX


class Lattice:
    """A 30 x 30 lattice of aluminium particles with the arrays `projection.project` reads."""

    def __init__(self, v_of_x):
        g = np.arange(30) * DX
        x = np.array([[a, b] for b in g for a in g])
        self.x = x - x.mean(axis=0)
        n = len(self.x)
        self.m = np.full(n, 2710.0 * DX * DX)
        self.rho = np.full(n, 2710.0)
        self.nbr, self.count = kernels.build_neighbours(self.x, 2 * H, 80)
        self.h = H
        self.v = np.ascontiguousarray(v_of_x(self.x), dtype=float)
        self.B = np.zeros((n, 3))
        self.particles = self.state(self.v)
        self.neighbours = records.neighbours(self.nbr, self.count)
        self.images = records.no_images(n)
        self.divergence()  # fills B

    def state(self, v, L=None):
        return records.particles(self.x, v=v, m=self.m, rho=self.rho, B=self.B, L=L)

    def divergence(self, v=None):
        n = len(self.x)
        v = self.v if v is None else v
        L = np.zeros((n, 4))
        passes.velocity_gradient(self.state(v, L), self.neighbours, self.images, H, 0, True,
                                 0.25, False, 1.0, 4.0, False)
        return L[:, 0] + L[:, 3]

    def project(self):
        """The paper's Shao-Lo projection, P' = 0 on the two-row layer (div r < 1.9)."""
        divr = projection.free_surface(self.x, self.m, self.rho, self.nbr, self.count, H, 0)
        free = divr < 1.9
        yielded = np.ones(len(self.x), dtype=bool)
        return projection.project(self, 0, yielded, free, 1e-7, 0.1, 1e-10, 500), free

    def project_exact(self):
        """The exact projection (the default), lambda = 0 on the free surface (div r < 1.5)."""
        divr = projection.free_surface(self.x, self.m, self.rho, self.nbr, self.count, H, 0)
        free = divr < 1.5
        yielded = np.ones(len(self.x), dtype=bool)
        return projection.project_exact(self, 0, yielded, free, 1e-7, 1e-10, 500), free

    def area_rate(self, v):
        """sum_a V_a div_a v: the rate of the area sum m / rho under the continuity equation."""
        return float(np.sum(self.m / self.rho * self.divergence(v)))

    def kinetic_energy(self, v):
        return 0.5 * float(np.sum(self.m * (v ** 2).sum(axis=1)))


def test_divergence_free_field_is_left_unchanged():
    """An isochoric linear field with spin, v = (x + 0.3 y, -y - 0.3 x) m/s per mm: the
    projection changes no velocity (max-norm of dv under 1e-8 of max |v|)."""
    lat = Lattice(lambda x: np.column_stack([x[:, 0] + 0.3 * x[:, 1],
                                             -x[:, 1] - 0.3 * x[:, 0]]) * 1e3)
    (dv, its, res, nu), _ = lat.project()
    assert nu > 100
    assert np.abs(dv).max() <= 1e-8 * np.abs(lat.v).max()


def test_exact_projection_leaves_a_divergence_free_field_unchanged():
    """The isochoric linear field with spin of the test above: the exact projection changes
    no velocity either (max-norm of dv under 1e-8 of max |v|)."""
    lat = Lattice(lambda x: np.column_stack([x[:, 0] + 0.3 * x[:, 1],
                                             -x[:, 1] - 0.3 * x[:, 0]]) * 1e3)
    (dv, its, res, nu), _ = lat.project_exact()
    assert nu > 100
    assert np.abs(dv).max() <= 1e-8 * np.abs(lat.v).max()


def test_exact_projection_makes_the_field_divergence_free():
    """v = -x (div = -2 /s): after one exact projection the solver's divergence is zero on
    every unknown (max-norm under 1e-8 of the initial 2 /s; the solve to 1e-10), the rate of
    the area sum m / rho, sum V div, falls to under 5 % of its initial value (measured 3.9 %:
    what is left is the free-surface row, which is moved but not constrained) and the
    kinetic energy falls (an M-orthogonal projection never adds any; measured ratio 0.16)."""
    lat = Lattice(lambda x: -x)
    (dv, its, res, nu), free = lat.project_exact()
    div = lat.divergence(lat.v + dv)
    before, after = lat.area_rate(lat.v), lat.area_rate(lat.v + dv)
    print(f"iterations {its}, residual {res:.2e}, unknowns' |div| max "
          f"{np.abs(div[~free]).max():.2e}, area rate {before:.4e} -> {after:.4e}")
    assert res <= 1e-10 and its >= 1
    assert np.abs(div[~free]).max() < 1e-8 * 2.0
    assert abs(after) < 0.05 * abs(before)
    assert lat.kinetic_energy(lat.v + dv) < lat.kinetic_energy(lat.v)
    assert np.abs(dv[free]).max() > 0.0  # the free surface moves with the interior


def test_compressive_field_loses_its_divergence_inside():
    """v = -x (div = -2 /s everywhere): after one projection the divergence of the unknowns
    whose whole kernel support is unknowns is under 3 % of its initial magnitude (max-norm;
    measured 2.0 %, median 1.2 %: the mismatch of the Shao-Lo Laplacian and the SPH gradient),
    the solve converged to its tolerance (relative residual <= 1e-10), and the P' = 0 layer is
    left alone. (The unknowns next to that layer keep most of their divergence: the velocity
    jumps where the correction stops; see the solver's VolumeProjectionStep.)"""
    lat = Lattice(lambda x: -x)
    (dv, its, res, nu), free = lat.project()
    div = lat.divergence(lat.v + dv)
    inside = ~free
    deep = np.array([inside[i] and inside[lat.nbr[i, :lat.count[i]]].all()
                     for i in range(len(lat.x))])
    print(f"iterations {its}, residual {res:.2e}, div deep {np.abs(div[deep]).max():.4f}")
    assert deep.sum() > 300
    assert res <= 1e-10 and its >= 1
    assert np.abs(div[deep]).max() < 0.03 * 2.0
    assert np.all(dv[free] == 0.0)


def outline_area_rate(x, v):
    """d/dt of the area of the convex hull of the particle centres (the lattice's outline)
    under the velocity v, by the shoelace formula on the hull moved by eps v."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(x).vertices

    def area(p):
        return 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])

    eps = 1e-9
    return (area(x[hull] + eps * v[hull]) - area(x[hull])) / eps


@pytest.mark.xfail(strict=True, reason=(
    "the exact projection zeroes the solver's divergence on every unknown and cuts the rate "
    "of sum m / rho to 3.9 % (test above), but the convex hull of the particle centres "
    "still shrinks at 0.837 of its rate (-1.682e-3 -> -1.409e-3 m^2/s; 0.847 with every "
    "particle constrained, 0.944 for the paper's Shao-Lo form corrected on the surface row "
    "too): the SPH divergence at a truncated support obeys no discrete divergence theorem "
    "with the centres' outline, so no velocity correction built on it can fix the outline"))
def test_projection_reduces_the_outline_area_rate():
    """The paper's claim (method.md §5): the projection keeps the workpiece area. For
    v = -x (area rate -2 A0 in the continuum) one projection must at least halve the area
    rate of the body's outline (convex hull of the centres, relative)."""
    lat = Lattice(lambda x: -x)
    (dv, its, res, nu), _ = lat.project_exact()
    before = outline_area_rate(lat.x, lat.v)
    after = outline_area_rate(lat.x, lat.v + dv)
    print(f"outline area rate {before:.4e} -> {after:.4e} m^2/s")
    assert before < 0.0
    assert abs(after) <= 0.5 * abs(before)


def yielded_interior(sim):
    """Mask of the particles the projection would take as unknowns (yielded, div r >= the
    solver's `projection_min_support`), from the same definitions as the solver's step."""
    from sph.solver import VolumeProjectionStep

    b = sim.workpiece
    step = VolumeProjectionStep(sim)
    divr = projection.free_surface(b.x, b.m, b.rho, b.nbr, b.count, b.h, sim.kernel)
    return step.yielded(b) & (divr >= step.min_support)


def homogeneous_run(projection_on: bool, extra=()):
    """Homogeneous compression at 1 mm to 50 %: history rows and, per row, the density
    scatter (std / mean of rho) among the yielded interior particles."""
    from sph.runner import Runner
    from verification.case import load_case

    case = load_case("homogeneous_compression", [
        "sph.spacing=1e-3", f"sph.volume_projection={str(projection_on).lower()}", *extra])
    problem = case.problem()
    sph.check(problem)
    runner = Runner(problem)
    scatter = []
    output = runner.output

    def output_with_scatter(reduction, final=False):
        output(reduction, final)
        mask = yielded_interior(runner.sim)
        rho = runner.sim.workpiece.rho[mask]
        scatter.append(float(np.std(rho) / np.mean(rho)) if mask.any() else 0.0)

    runner.output = output_with_scatter
    extras = runner.run()
    rows = pd.DataFrame(runner.rows)
    rows["rho_scatter"] = scatter
    exact = homogeneous_compression(problem["workpiece"]["material"], problem["loading"]["h0"],
                                    problem["loading"]["width0"], rows.reduction.values)
    # the exact path's area change is the elastic volume change of its pressure (J - 1)
    j = exact["width"] / problem["loading"]["width0"] * (1.0 - rows.reduction.values) - 1.0
    rows["area_err_exact"] = rows.area_change.values - j
    rows["force_exact"] = exact["force"]
    return problem, extras, rows


HOMOGENEOUS_VARIANTS = {
    "off": (False, ()),
    "on": (True, ()),
    "shao_lo": (True, ("sph.projection_operator=shao_lo", "sph.projection_min_support=1.9")),
}


@pytest.fixture(scope="module")
def homogeneous_runs():
    """The three runs of HOMOGENEOUS_VARIANTS side by side (tests/side_by_side.py): each is a
    single-threaded run (400 particles, under sph.solver.PARALLEL_FROM), and one after the
    other they took 226 s of `make verify`'s slow tests on the 2-core machine."""
    return side_by_side({name: (homogeneous_run, args)
                         for name, args in HOMOGENEOUS_VARIANTS.items()})


@pytest.fixture(scope="module")
def homogeneous_on_off(homogeneous_runs):
    return homogeneous_runs["on"], homogeneous_runs["off"]


@pytest.fixture(scope="module")
def homogeneous_shao_lo(homogeneous_runs):
    return homogeneous_runs["shao_lo"], homogeneous_runs["off"]


@pytest.mark.slow
def test_homogeneous_compression_with_the_projection(homogeneous_on_off):
    """Frictionless compression to 50 % at 1 mm with the (exact) projection on: the PPE solve
    converged on every step (relative residual <= 10 x the 1e-8 tolerance, none flagged); the
    area change (sum m / rho against A0, max-norm over rows) under 0.5 % and smaller than
    without the projection (measured 7.3e-4 against 1.71e-3)."""
    (problem, extras, rows), (_, _, off) = homogeneous_on_off
    assert extras["ppe_solves"] > 1000 and extras["ppe_not_converged"] == 0
    assert extras["ppe_residual_max"] <= 1e-7
    on_change, off_change = rows.area_change.abs().max(), off.area_change.abs().max()
    print(f"area change max: with the projection {on_change:.3e}, without {off_change:.3e}")
    assert on_change < 0.005
    assert on_change < off_change
    assert any(s["name"] == "volume_projection" for s in extras["physics_steps"])


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "measured at 1 mm: die force 7.6 % below the exact path at 4 %, 16.3 % at 32 %, 10.7 % at "
    "50 % (0.4 % without the projection). With div v = 0 the elastic law no longer moves the "
    "mean stress of the yielded particles, so the pressure cannot follow the hardening. "
    "Putting the constraint's pressure into the stress (incremental pressure correction) blew "
    "up: the pressure carries the near-null checkerboard modes of D M^-1 D^T"))
def test_projection_keeps_the_force_on_the_exact_path(homogeneous_on_off):
    """With the projection on, the die force within 3 % of the exact path (rows past 1 %),
    the bound the core's test holds without it."""
    (_, _, rows), _ = homogeneous_on_off
    late = rows[rows.reduction >= 0.01]
    err = np.abs(late.force / late.force_exact - 1).max()
    print(f"force error against the exact path, max {err:.3e}")
    assert err < 0.03


@pytest.mark.slow
def test_shao_lo_projection_changes_nothing_it_should_not(homogeneous_shao_lo):
    """The paper's Shao-Lo form (P' = 0 on the two-row layer, unknowns corrected): it converges
    every step and keeps the force within 3 % of the exact path, and it leaves the area
    change where it was without the projection (within 1e-5 of A0: measured -1.7128e-3
    against -1.7133e-3), which is what the lattice tests say it can do."""
    (_, extras, rows), (_, _, off) = homogeneous_shao_lo
    assert extras["ppe_solves"] > 1000 and extras["ppe_not_converged"] == 0
    late = rows[rows.reduction >= 0.01]
    assert np.abs(late.force / late.force_exact - 1).max() < 0.03
    assert abs(rows.area_change.iloc[-1] - off.area_change.iloc[-1]) < 1e-5


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "measured at 1 mm with the exact projection: area error against the exact path 1.00e-3 "
    "with it, 1.22e-5 without (max-norm over rows); density scatter among the yielded "
    "interior particles 3.7e-4 with, 4.9e-6 without. Without the projection the yielded "
    "particles' divergence is the physical elastic volume rate of the rising pressure, "
    "which the continuity equation already follows; the projection removes it by design"))
def test_projection_brings_the_area_closer_to_the_exact_path(homogeneous_on_off):
    """What the paper expects of the projection: with it, the area error against the exact
    path (max-norm over rows of area / A0 - J_exact) and the density scatter among the
    yielded interior particles (max over rows of std / mean of rho) are both smaller than
    without."""
    (_, _, on), (_, _, off) = homogeneous_on_off
    print(f"area error: on {on.area_err_exact.abs().max():.3e}, off "
          f"{off.area_err_exact.abs().max():.3e}; rho scatter: on {on.rho_scatter.max():.3e}, "
          f"off {off.rho_scatter.max():.3e}")
    assert on.area_err_exact.abs().max() < off.area_err_exact.abs().max()
    assert on.rho_scatter.max() < off.rho_scatter.max()


def test_a_kept_preconditioner_is_reused_and_refactored_when_it_stops_paying():
    """projection._krylov with a kept Preconditioner: a second system of the same unknowns,
    1 % off the first, is solved with the first one's incomplete LU (one factorisation in
    all) to the tolerance (relative residual of the unscaled system); a system unlike it
    (another matrix of the same unknowns) is still solved to the tolerance, and the
    preconditioner is made afresh, for the next step or for this one."""
    import scipy.sparse as sp

    rng = np.random.default_rng(5)
    n = 300
    lap = sp.diags([-np.ones(n - 1), 2.2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    coupling = sp.random(n, n, density=0.02, random_state=11)
    A1 = (lap + 0.05 * (coupling + coupling.T)).tocsr()
    A2 = (A1 + 0.01 * sp.diags(rng.random(n))).tocsr()
    A3 = (sp.diags(rng.random(n) * 50 + 1.0) @ lap + 0.3 * (coupling + coupling.T)).tocsr()
    mask = np.ones(n, dtype=bool)
    kept = projection.Preconditioner()
    tol = 1e-10
    for A in (A1, A2):
        rhs = rng.standard_normal(n)
        sol, its, res = projection._krylov(A, rhs, tol, 500, mask, kept)
        assert res <= tol and np.linalg.norm(A @ sol - rhs) <= tol * np.linalg.norm(rhs)
    assert kept.factorisations == 1
    rhs = rng.standard_normal(n)
    sol, its, res = projection._krylov(A3, rhs, tol, 500, mask, kept)
    assert res <= tol
    assert kept.factorisations == 2
