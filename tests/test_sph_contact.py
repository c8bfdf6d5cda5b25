"""SPH rigid dies: no action without contact, no penetration, friction, stops, input checks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sph
from sph import contact, records
from verification.case import load_case
from verification.exact import slab_compression_force
from verification.rundir import RunWriter


def problem_of(name, overrides=()):
    case = load_case(name, list(overrides))
    return case, case.problem()


def run_problem(case, problem, tmp_path):
    writer = RunWriter(tmp_path / "run", "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    extras = sph.run(problem, writer)
    writer.finish("completed", "", extras)
    return extras, pd.read_csv(tmp_path / "run" / "history.csv")


def test_die_without_contact_does_nothing(tmp_path):
    """Dies moved 5 mm clear of the block close by 0.4 mm: zero force, stress, velocity and
    displacement (exactly), zero external work."""
    case, problem = problem_of("homogeneous_compression",
                               ["sph.spacing=2e-3", "loading.reduction=0.02",
                                "loading.snapshots=[0.02]"])
    for d in problem["dies"]:
        d["surface"] = d["surface"] + np.array([0.0, 5e-3 if d["side"] == "above" else -5e-3])
    runner = sph.runner.Runner(problem)
    runner.run()
    b = runner.sim.workpiece
    assert np.all(b.stress == 0.0) and np.all(b.v == 0.0) and np.all(b.x == b.X0)
    assert all(r["force"] == 0.0 and r["external_work"] == 0.0 for r in runner.rows)


@pytest.mark.slow  # a 70 % forging run: in make verify, beside the default-rung forging checks
def test_forging_coarse_to_70_percent(tmp_path):
    """Forging between the filleted boss/recess dies at twice the default spacing (2.28 mm,
    above the 2 mm fillet radius) to the full 70 % without a particle entering a die (the run
    would stop); |energy error| < 2 % after the ramp (energy fed in at the recess corners
    is what breaks it); the slow test runs the default spacing. The billet is quasi-static
    (kinetic / internal energy well under 1 %), so the upper and lower dies' normal forces
    balance: their difference over their mean, rms over the rows from 10 % reduction on, is
    under 1 % (a spurious body force, such as the sigma grad(rho) / rho of a momentum
    equation that is not antisymmetric in the pair, shows as a sustained imbalance)."""
    case, problem = problem_of("die_forging", ["sph.spacing=2.28e-3"])
    extras, h = run_problem(case, problem, tmp_path)
    late = h[h.time > problem["sph"]["ramp_time"]]
    assert h.reduction.iloc[-1] == pytest.approx(0.7, abs=1e-9)
    assert np.abs(late.energy_error).max() < 0.02
    assert extras["max_penetration"] < 0.05 * problem["sph"]["spacing"]
    rows = h[h.reduction >= 0.1]
    upper, lower = rows.force_normal_upper, rows.force_normal_lower
    imbalance = (upper - lower) / (0.5 * (upper + lower))
    assert rows.kinetic_ratio.max() < 0.01
    assert np.sqrt(np.mean(imbalance ** 2)) < 0.01, imbalance.to_numpy()


def single_particle_geometry(y, vx=0.0):
    """One particle above a flat lower die (surface y = 0), contact distance 1 mm."""
    grid = contact.SegmentGrid(np.array([[-1.0, 0.0], [1.0, 0.0]]), "below", 2e-3, 1e-3)
    x = np.array([[0.0, y]])
    F = np.array([[1.0, 0, 0, 1.0]])
    found = np.zeros(1, bool)
    gap, nrm, deff = np.zeros(1), np.zeros((1, 2)), np.zeros(1)
    contact.die_geometry(records.particles(x, F=F), np.array([1e-3]), records.die_grid(grid),
                         0.0, 0.0, 2e-3, records.proximity(found, gap, nrm, deff), np.arange(1))
    return found, gap, nrm, deff


def penalty(v, m, geometry, k, zeta, mu, kt, dt, friction, ft, fc):
    """contact.penalty_contact of particles with velocities v, masses m and contact forces
    fc against one die of the given (found, gap, nrm, deff), no images; every particle a full
    lattice cell (m_cell = its mass), so its springs are k and kt."""
    body = records.particles(np.zeros_like(v), v=v, m=m, fc=fc)
    law = records.ContactLaw(k=k, zeta=zeta, mu=mu, kt=kt, friction=friction,
                             m_cell=float(m[0]), m_cell_die=np.inf)
    return contact.penalty_contact(body, records.proximity(*geometry), 0.0, 0.0, law, dt, ft,
                                   np.zeros((len(v), 2)))


def test_coulomb_friction_stick_and_slip():
    """Penalty contact: f_n = k (d - g) at rest; a small tangential motion sticks
    (|f_t| < mu f_n, elastic spring k_t u), a larger one slips with |f_t| = mu f_n (1e-12)
    opposing the relative velocity."""
    k, kt, mu, m, dt = 1e9, 1e9, 0.3, 1e-3, 1e-7
    found, gap, nrm, deff = single_particle_geometry(0.8e-3)
    assert found[0] and gap[0] == pytest.approx(0.8e-3) and np.allclose(nrm[0], [0, 1])
    ft = np.zeros((1, 2))
    fc = np.zeros((1, 2))
    v = np.array([[1e-3, 0.0]])  # slow sliding: stick
    geometry = (found, gap, nrm, deff)
    fx, fy, ncon, nstick, _, bad, _ = penalty(v, np.array([m]), geometry, k, 0.0, mu, kt, dt,
                                              True, ft, fc)
    fn = k * 0.2e-3
    assert fy == pytest.approx(fn, rel=1e-12) and ncon == 1 and nstick == 1 and bad == -1
    assert fx == pytest.approx(-kt * 1e-3 * dt, rel=1e-12)
    v = np.array([[1e3, 0.0]])  # fast sliding: slip at the Coulomb cap
    for _ in range(3):
        fc[:] = 0.0
        fx, fy, ncon, nstick, _, bad, _ = penalty(v, np.array([m]), geometry, k, 0.0, mu, kt,
                                                  dt, True, ft, fc)
    assert nstick == 0
    assert fx == pytest.approx(-mu * fn, rel=1e-12)
    # frictionless: no tangential force at all
    fc[:] = 0.0
    fx, fy, *_ = penalty(v, np.array([m]), geometry, k, 0.0, 0.0, kt, dt, False, ft, fc)
    assert fx == 0.0


def test_particle_inside_die_is_reported():
    found, gap, nrm, deff = single_particle_geometry(-0.1e-3)
    assert gap[0] == pytest.approx(-0.1e-3)
    fc = np.zeros((1, 2))
    *_, bad, bad_gap = penalty(np.zeros((1, 2)), np.array([1e-3]), (found, gap, nrm, deff),
                               1e9, 0.0, 0.0, 1e9, 1e-7, False, np.zeros((1, 2)), fc)
    assert bad == 0 and bad_gap == pytest.approx(-0.1e-3)


def test_friction_raises_the_press_force(tmp_path):
    """The wide block (w/h = 4, where the slab method holds; at w/h near 1 it overestimates
    the friction increment several times) with mu = 0.3 to 10 %: the friction step runs,
    particles stick at the die (the centre of the friction hill), the force of every row from
    5 % on is within 8 % of the slab method's (max_abs relative: its own error, the FEM at
    0.5 mm against it, is 5.8 %, plus 2 % for the 1 mm spacing), its rise over the exact
    frictionless force is at least half the slab's, and |energy error| < 2 % at the end."""
    mu = 0.3
    case, problem = problem_of("block_friction", ["loading.reduction=0.1",
                                                  "loading.snapshots=[0.1]",
                                                  f"contact.friction={mu}"])
    extras, h = run_problem(case, problem, tmp_path)
    names = [s["name"] for s in extras["physics_steps"]]
    assert "contact_friction" in names
    assert h.filter(like="stick_").to_numpy().max() > 0
    load, material = problem["loading"], problem["workpiece"]["material"]
    rows = h[h.reduction >= 0.05 - 1e-12]
    assert len(rows) >= 4
    slab = slab_compression_force(material, load["h0"], load["width0"], rows.reduction, mu)
    frictionless = slab_compression_force(material, load["h0"], load["width0"], rows.reduction,
                                          0.0)
    assert np.abs(rows.force / slab - 1.0).max() <= 0.08
    assert ((rows.force - frictionless) > 0.5 * (slab - frictionless)).all()
    assert np.abs(h.energy_error.iloc[-1]) < 0.02


def test_fixed_time_step_above_bound_is_refused():
    _, problem = problem_of("disk_compression", ["sph.time_step=1e-6"])
    with pytest.raises(sph.InputError) as info:
        sph.check(problem)
    assert info.value.key == "sph.time_step"
    assert "stability bound" in info.value.message
    _, problem = problem_of("disk_compression", ["sph.time_step=1e-7"])  # the paper's dt
    sph.check(problem)


def test_unstable_run_stops_with_a_diagnosis(tmp_path):
    """Dies slammed at 20 km/s: the run stops with PhysicalFailure naming step, time and
    particle, and every history row written before it is finite and earlier."""
    case, problem = problem_of("homogeneous_compression",
                               ["sph.spacing=2e-3", "dies.upper.velocity=[0.0, -2e4]",
                                "dies.lower.velocity=[0.0, 2e4]", "sph.ramp_time=0.0"])
    writer = RunWriter(tmp_path / "run", "sph", case.resolved_toml(), quiet=True)
    with pytest.raises(sph.PhysicalFailure) as info:
        sph.run(problem, writer)
    text = str(info.value)
    assert "step" in text and "t =" in text and "particle" in text
    t_fail = float(text.split("t = ")[1].split(" s")[0])
    writer.flush()
    h = pd.read_csv(tmp_path / "run" / "history.csv")
    assert (h.time <= t_fail).all()
    assert np.isfinite(h.select_dtypes("number").to_numpy()).all()


def test_mirror_images_only_on_the_contact_patch():
    """A lattice block (1 mm spacing) over a flat lower die, only its middle three columns
    touching (bottom row at 0.4 mm, the rest of the bottom row at 1.2 mm, beyond the switch-on
    window): the columns above the touching particles get images of weight 1, the particles
    beside the contact edge none (an image there pushes a particle off the die across an open
    gap); a touching particle half-way through the switch-on window (gap d to
    GHOST_APPROACH d) gives its column weight 1/2 (smoothstep)."""
    from sph import kernels

    dx = 1e-3
    xs = np.arange(-5, 6) * dx
    ys = 0.5e-3 + np.arange(5) * dx
    x = np.array([[a, b] for b in ys for a in xs])
    bottom = np.isclose(x[:, 1], ys[0])
    middle = np.abs(x[:, 0]) < 1.5 * dx
    x[bottom & ~middle, 1] = 1.2e-3
    x[bottom & middle, 1] = 0.4e-3
    centre_bottom = np.flatnonzero(bottom & (np.abs(x[:, 0]) < 0.5 * dx))[0]
    assert 0.5e-3 * contact.GHOST_APPROACH < 1.2e-3  # the side particles stay out of it
    x[centre_bottom, 1] = 0.5e-3 * (1.0 + contact.GHOST_APPROACH) / 2  # u = 1/2 of the window
    n = len(x)
    F = np.tile([1.0, 0.0, 0.0, 1.0], (n, 1))
    grid = contact.SegmentGrid(np.array([[-1.0, 0.0], [1.0, 0.0]]), "below", 1e-2, 1e-3)
    found = np.zeros((1, n), bool)
    gap, deff = np.zeros((1, n)), np.zeros((1, n))
    nrm = np.zeros((1, n, 2))
    body = records.particles(x, F=F)
    contact.die_geometry(body, np.full(n, 0.5e-3), records.die_grid(grid), 0.0, 0.0, 1e-2,
                         records.proximity(found[0], gap[0], nrm[0], deff[0]), np.arange(n))
    nbr, count = kernels.build_neighbours(x, 3e-3, 64)
    gdie = np.full(n, -1, np.int64)
    gn, ggap, gvd, gw = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2)), np.zeros(n)
    images = records.images(gdie, gn, ggap, gvd, gw, np.zeros((n, 4)), np.zeros((1, n, 2)))
    contact.select_ghosts(body, records.neighbours(nbr, count), dx, found, gap, nrm, deff,
                          np.zeros((1, n)), 1, np.zeros((1, 2)), 3e-3, images, np.zeros(n),
                          np.tile([-1e8, -1e8, 0.0], (n, 1)), 1e6)  # a pressed block
    low = x[:, 1] < 3e-3 + 0.5e-3  # within reach of the die
    on_patch = np.abs(x[:, 0]) < 1.5 * dx
    assert (gdie[low & on_patch] == 0).all()
    assert (gdie[~on_patch] == -1).all()
    side_cols = on_patch & (np.abs(x[:, 0]) > 0.5 * dx)
    assert np.allclose(gw[low & side_cols], 1.0, atol=1e-15)
    # the half-way particle, and the column above it, have weight 1/2
    centre_col = low & (np.abs(x[:, 0]) < 0.5 * dx)
    assert np.allclose(gw[centre_col], 0.5, atol=1e-12)


def touching_block_weights(stress_of):
    """Image weights of a lattice block (1 mm spacing) whose bottom row touches a flat lower
    die (gap 0.4 mm, contact distance 0.5 mm), each particle at the stress stress_of(x)
    ([xx, yy, xy, zz] rows), the release test reading the stress as the solver does
    (`contact_stress`, release at 1 MPa)."""
    from sph import kernels

    dx, h = 1e-3, 1.5e-3
    xs = np.arange(-5, 6) * dx
    x = np.array([[a, b] for b in 0.4e-3 + np.arange(5) * dx for a in xs])
    n = len(x)
    body = records.particles(x, m=np.full(n, 2.7e-3), rho=np.full(n, 2700.0),
                             stress=stress_of(x), F=np.tile([1.0, 0.0, 0.0, 1.0], (n, 1)))
    grid = contact.SegmentGrid(np.array([[-1.0, 0.0], [1.0, 0.0]]), "below", 1e-2, 1e-3)
    found, gap, deff = np.zeros((1, n), bool), np.zeros((1, n)), np.zeros((1, n))
    nrm = np.zeros((1, n, 2))
    contact.die_geometry(body, np.full(n, 0.5e-3), records.die_grid(grid), 0.0, 0.0, 1e-2,
                         records.proximity(found[0], gap[0], nrm[0], deff[0]), np.arange(n))
    nb = records.neighbours(*kernels.build_neighbours(x, 2 * h, 64))
    sbar = np.zeros((n, 3))
    contact.contact_stress(body, nb, found, gap, deff, h, 0, sbar)
    gdie, gw = np.full(n, -1, np.int64), np.zeros(n)
    images = records.images(gdie, np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2)), gw,
                            np.zeros((n, 4)), np.zeros((1, n, 2)))
    contact.select_ghosts(body, nb, dx, found, gap, nrm, deff, np.zeros((1, n)), 1,
                          np.zeros((1, 2)), 2 * h, images, np.zeros(n), sbar, 1e6)
    low = x[:, 1] < 0.4e-3 + 2 * h - 1e-9  # the rows within 2h of the touching row
    assert (gdie[low] == 0).all()
    return x, gw[low]


def test_images_let_go_of_a_body_in_wall_normal_tension():
    """A die pushes and never pulls: the images of a touching block stand (weight 1) while
    its wall-normal stress is compressive past the release stress, whatever the stress along
    the die, and are released (weight 0) where the die does not press it (no stress, or
    wall-normal tension), as the FEM's contact opens. One particle in tension amid a
    compressed patch (stress noise) does not release it: the test reads the kernel mean."""
    P = 1e8

    def uniform(sxx, syy):
        return lambda x: np.tile([sxx, syy, 0.0, 0.5 * (sxx + syy)], (len(x), 1))

    assert np.allclose(touching_block_weights(uniform(-P, -P))[1], 1.0, atol=1e-15)
    assert np.allclose(touching_block_weights(uniform(P, -P))[1], 1.0, atol=1e-15)
    assert np.allclose(touching_block_weights(uniform(-P, P))[1], 0.0, atol=1e-15)
    assert np.allclose(touching_block_weights(uniform(0.0, 0.0))[1], 0.0, atol=1e-15)

    def one_noisy(x):
        s = uniform(-P, -P)(x)
        s[np.argmin(np.hypot(*x.T)), :2] = P  # the bottom row's middle particle
        return s

    assert np.allclose(touching_block_weights(one_noisy)[1], 1.0, atol=1e-15)


def test_width_is_measured_at_the_particle_faces():
    """Homogeneous deformation F = diag(2, 1/2) of a 10 x 10 lattice (2 mm): the faces sit
    half a stretched spacing beyond the outermost centres, width = 2 w0 and height = h0 / 2
    exactly (1e-12 relative)."""
    _, problem = problem_of("homogeneous_compression", ["sph.spacing=2e-3"])
    sim = sph.solver.Simulation(problem)
    b = sim.workpiece
    b.F[:] = [2.0, 0.0, 0.0, 0.5]
    b.x[:] = b.X0 * np.array([2.0, 0.5])
    w, hgt = sim.extents()
    assert w == pytest.approx(0.04, rel=1e-12) and hgt == pytest.approx(0.01, rel=1e-12)
