"""Elastic particle dies: two elastic blocks pressed together against their plane-strain
elastic answer; the disk between elastic steel plates at the coarse spacing."""

from __future__ import annotations

import numpy as np
import pytest

import sph
from sph.runner import Runner
from verification.case import load_case
from verification.two_blocks import two_block_force

STEEL = ["materials.steel.youngs_modulus=206e9", "materials.steel.poisson_ratio=0.3",
         "materials.steel.density=7800.0"]


def blocks_problem(spacing, steel_die=True):
    """An elastic aluminium block (20 x 20 mm) on a rigid frictionless die, pressed by an
    elastic steel block (20 x 10 mm, the upper die's body) driven through its back row (or,
    without `steel_die`, by the case's rigid upper die), to a stroke of 40 um at 0.1 m/s
    closing speed (quasi-static: kinetic / internal < 1e-4), a history row every 0.02 % (ten:
    a row's force is the die's impulse over a window around it, so a single row would
    average the whole loading)."""
    steel = ["dies.upper.model=elastic", *STEEL, "dies.upper.material=steel",
             "dies.upper.thickness=0.01", "dies.upper.profile=[[-0.01, 0.01], [0.01, 0.01]]"]
    ov = [*(steel if steel_die else []),
          "dies.upper.velocity=[0.0, -0.05]", "dies.lower.velocity=[0.0, 0.05]",
          "loading.reduction=0.002", "loading.snapshots=[0.002]", f"sph.spacing={spacing}",
          "sph.ramp_time=1e-4", "sph.output_interval=2e-4"]
    problem = load_case("homogeneous_compression", ov).problem()
    problem["workpiece"]["material"].update(yield_stress=None, plastic=False,
                                            hardening="none")
    return problem


@pytest.fixture(scope="module")
def blocks():
    problem = blocks_problem(1e-3)
    sph.check(problem)
    runner = Runner(problem)
    extras = runner.run()
    return problem, runner, extras


def two_block_answer(sim) -> float:
    """The die force (N/m) of the two blocks at the run's stroke
    (`verification.two_blocks`): the workpiece (20 x 20 mm) on its frictionless floor, the
    steel block from its face (y = 10 mm) to its driven back row's initial centres, clamped
    there in x as the drive holds it."""
    w, die = sim.workpiece.mat, sim.elastic_dies[0]
    d = die.body.mat
    back = float(die.body.X0[die.back, 1].mean()) - 0.01
    return two_block_force(0.02, (0.02, w.E, w.nu), (back, d.E, d.nu), sim.stroke(sim.t))


def test_two_block_reference_is_converged_and_bracketed():
    """The two-block reference on 10, 20 and 40 elements across the half width agrees within
    2e-4 (relative), and lies between the die block's two limits: uniaxial stress (the 1D
    answer, sigma_xx = 0) below and full lateral clamping (eps_xx = 0) above."""
    work, die, stroke = (0.02, 70e9, 0.3), (0.0095, 206e9, 0.3), 40e-6
    forces = [two_block_force(0.02, work, die, stroke, cells) for cells in (10, 20, 40)]
    assert max(forces) / min(forces) - 1.0 < 2e-4, forces

    def series(die_modulus):
        return 0.02 * stroke / (work[0] * (1 - work[2] ** 2) / work[1] + die[0] / die_modulus)

    uniaxial = series(die[1] / (1 - die[2] ** 2))
    clamped = series(die[1] * (1 - die[2]) / ((1 + die[2]) * (1 - 2 * die[2])))
    assert uniaxial < forces[-1] < clamped


def test_rigid_dies_block_matches_1d():
    """The same elastic block between rigid frictionless dies (no steel body): the die force
    within 0.5 % of E' stroke / H * width and the mid-height pressure within 0.5 % of
    E' stroke / H (relative, final row; E' = E / (1 - nu^2); the margin is the loading's own
    dynamics, kinetic / internal energy under 1e-4). It pins the block, its mirror images and
    the force row down, so what the elastic-die test below leaves is the steel body's."""
    runner = Runner(blocks_problem(1e-3, steel_die=False))
    runner.run()
    sim = runner.sim
    w = sim.workpiece
    sigma = w.mat.E / (1.0 - w.mat.nu ** 2) * sim.stroke(sim.t) / 0.02
    assert abs(runner.rows[-1]["force"] / (sigma * 0.02) - 1.0) < 0.005
    mid = np.abs(w.x[:, 1]) < 0.5 * sim.spacing
    assert abs(-float(w.stress[mid, 1].mean()) / sigma - 1.0) < 0.005


def test_blocks_contact_force_converges_to_the_two_block_answer(blocks):
    """Die force (the history's `force`, final row) against the two-block reference: above it
    (the steel body's rows at its contact face and driven back row have a truncated support
    that no image completes, so the body is stiffer), within 2.5 % at 1 mm, and closing at
    first order (observed rate >= 0.8 from 2 to 1 mm). The interface pressure (mean -sigma_yy
    of the workpiece's row touching the die) is the force / width within 1 % (the
    workpiece is in uniaxial stress), and the drive holds the steel block against the
    contact force within 1 % (static). The rate is measured on lattices whose rows fit the
    blocks (2 and 1 mm): the boundary rows' error depends on where they sit against the
    faces, so a lattice whose face rows sit closer than half a spacing has another one."""
    _, runner, _ = blocks
    coarse = Runner(blocks_problem(2e-3))
    coarse.run()
    errors = [r.rows[-1]["force"] / two_block_answer(r.sim) - 1.0 for r in (coarse, runner)]
    rate = np.log2(errors[0] / errors[1])
    print(f"force error against the two-block answer: 2 mm {errors[0]:+.4f}, 1 mm "
          f"{errors[1]:+.4f}, observed rate {rate:.2f}")
    assert 0.0 < errors[1] < 0.025
    assert rate >= 0.8
    sim = runner.sim
    force = runner.rows[-1]["force"]
    w = sim.workpiece
    top = w.x[:, 1] > w.x[:, 1].max() - 0.5 * sim.spacing
    pressure = -float(w.stress[top, 1].mean())
    assert abs(pressure * 0.02 / force - 1.0) < 0.01, (pressure * 0.02, force)
    die = sim.elastic_dies[0]
    assert abs(-die.drive_force[1] / force - 1.0) < 0.01, (die.drive_force, force)


def test_blocks_no_particle_in_the_other_body_and_energy(blocks):
    """No workpiece particle centre above the lowest steel particle centre, no steel particle
    centre below the highest workpiece one (max over particles, m); energy error (relative to
    the external work) under 2 % at every history row (max-norm)."""
    problem, runner, extras = blocks
    sim = runner.sim
    w, d = sim.workpiece, sim.elastic_dies[0].body
    assert w.x[:, 1].max() < d.x[:, 1].min()
    gap = d.x[:, 1].min() - w.x[:, 1].max()
    assert gap > 0.5 * sim.spacing, gap  # the particle faces (half spacings) barely overlap
    assert max(abs(r["energy_error"]) for r in runner.rows) < 0.02
    assert extras["max_penetration"] < 1e-3 * sim.stroke(sim.t)
    assert extras["max_kinetic_ratio"] < 1e-3


def test_stability_bound_uses_the_stiffest_body():
    """The fixed time step bound with a steel die is the steel's: c = sqrt((K + 4G/3)/rho)
    of steel in COURANT_LIMIT h / (c + v) (relative 1e-12), below the aluminium-only bound."""
    problem = blocks_problem(1e-3)
    steel = sph.solver.Material(problem["dies"][0]["material"])
    al = sph.solver.Material(problem["workpiece"]["material"])
    h = problem["sph"]["smoothing_ratio"] * 1e-3
    courant = sph.parameters.COURANT_LIMIT * h / (steel.c + 0.05)
    bound = sph.solver.stability_bound(problem)
    assert bound <= courant * (1 + 1e-12)
    assert steel.c > al.c
    problem["sph"]["time_step"] = 1.01 * courant
    with pytest.raises(sph.InputError):
        sph.check(problem)


@pytest.mark.slow  # a 50 % disk run: in make verify, make test keeps the two-block contact checks
def test_disk_with_elastic_plates_reaches_50_percent_coarse():
    """The disk between elastic steel plates (both plates `model = "elastic"`) at the coarse
    spacing (2.28 mm) runs to 50 % without a stop; each plate is a particle body of its own
    (the contracts lattice), the force is positive and the energy error under 5 %."""
    case = load_case("disk_compression", ["dies.upper.model=elastic",
                                          "dies.lower.model=elastic", "sph.spacing=2.28e-3"])
    problem = case.problem()
    sph.check(problem)
    runner = Runner(problem)
    extras = runner.run()
    assert extras["final_reduction"] == pytest.approx(0.5)
    bodies = extras["bodies"]
    assert set(bodies) == {"workpiece", "upper", "lower"}
    assert bodies["upper"] == bodies["lower"] > 0
    assert runner.rows[-1]["force"] > 0.0
    assert max(abs(r["energy_error"]) for r in runner.rows) < 0.05


def test_paper_plates_have_324_particles():
    """The disk's plates at the default 1.14 mm spacing give the paper's 324 particles each."""
    problem = load_case("disk_compression", ["dies.upper.model=elastic",
                                             "dies.lower.model=elastic"]).problem()
    sph.check(problem)
    sim = sph.solver.Simulation(problem)
    assert [len(d.body.x) for d in sim.elastic_dies] == [324, 324]
    assert np.all([len(d.back) == 81 for d in sim.elastic_dies])


def test_body_contact_law_and_crossing_detection():
    """One workpiece particle against a row of die surface particles (normal -y): the normal
    force is k (d_i - g) (relative 1e-12, no relative velocity), equal and opposite on the
    die (momentum, abs 1e-6 N/m), split between the two surface particles it stands between
    in proportion to its position (0.8 and 0.2 at 0.2 spacings from the nearest, abs 1e-6 N/m),
    and a particle whose centre is past the die surface is reported (its index), as the run
    then stops."""
    from sph import contact, records

    dx, k = 1e-3, 1e11
    xs = np.column_stack([np.arange(-3, 4) * dx, np.full(7, 1e-3)])
    sidx = np.arange(7, dtype=np.int64)
    n0 = np.tile([0.0, -1.0], (7, 1))
    ds = np.full(7, 0.5 * dx)
    eye = np.tile([1.0, 0.0, 0.0, 1.0], (7, 1))
    for y, crossed in ((0.1e-3, False), (0.6e-3, True)):
        xw = np.array([[0.2 * dx, y]])
        fcw, fcs = np.zeros((1, 2)), np.zeros((7, 2))
        work = records.particles(xw, F=eye[:1], fc=fcw)
        die = records.particles(xs, F=eye, fc=fcs)
        law = records.ContactLaw(k=k, zeta=0.3, mu=0.0, kt=0.0, friction=False, m_cell=1.0,
                                 m_cell_die=1.0)
        surf = records.surface(sidx, n0, ds, contact.surface_neighbours(xs, n0, dx))
        found, gap, nrm, deff = np.zeros(1, bool), np.zeros(1), np.zeros((1, 2)), np.zeros(1)
        prox, partner = records.proximity(found, gap, nrm, deff), np.full((1, 2), -1, np.int64)
        share = np.zeros(1)
        contact.body_geometry(work, np.full(1, 0.5 * dx), die, surf, 2 * dx, 3.5 * dx, prox,
                              partner, share)
        out = contact.body_contact(work, die, surf, prox, partner, share, law, 1e-8,
                                   np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), 1.0)
        g = (xs[3, 1] - y) - 0.5 * dx
        assert out[1] == pytest.approx(-k * (0.5 * dx - g), rel=1e-12)
        assert np.abs(fcs.sum(axis=0) + fcw[0]).max() < 1e-6
        assert abs(fcs[3, 1] + 0.8 * fcw[0, 1]) < 1e-6
        assert abs(fcs[4, 1] + 0.2 * fcw[0, 1]) < 1e-6
        assert (out[5] == 0) is crossed


def dented_surface_row(dx: float, tilt: float):
    """Eleven surface particles of a die above (normal -y) whose normals are turned by
    F = rotation(theta_s), theta_s = tilt * x_s / (5 dx): a row bent symmetrically about
    x = 0 as under a load; the records `body_geometry` reads."""
    from sph import contact, records

    xs = np.column_stack([np.arange(-5, 6) * dx, np.full(11, 1e-3)])
    th = tilt * xs[:, 0] / (5 * dx)
    F = np.column_stack([np.cos(th), np.sin(th), -np.sin(th), np.cos(th)])
    n0 = np.tile([0.0, -1.0], (11, 1))
    surf = records.surface(np.arange(11, dtype=np.int64), n0, np.full(11, 0.5 * dx),
                           contact.surface_neighbours(xs, n0, dx))
    return records.particles(xs, F=np.ascontiguousarray(F), fc=np.zeros((11, 2))), surf


def test_body_surface_is_continuous_and_mirror_symmetric_between_surface_particles():
    """A workpiece particle swept along a bent die surface row (normals turned by up to
    0.2 rad) in 1e-3 spacing steps: gap and normal change by at most 1e-3 spacing (resp.
    1e-3 rad) from one step to the next, also where the nearest surface particle changes
    (the plane of the nearest one alone jumps by the neighbours' normal difference there);
    and the row being symmetric about x = 0, the normal at -x mirrors the one at x (abs
    1e-12): a body whose lattice stands midway between the die's particles feels no
    sideways push from the choice of the nearest."""
    from sph import contact, records

    dx = 1e-3
    die, surf = dented_surface_row(dx, 0.2)
    sweep = np.arange(-3000, 3001) * 1e-3 * dx
    xw = np.column_stack([sweep, np.full(len(sweep), 0.2e-3)])
    n = len(xw)
    work = records.particles(xw, F=np.tile([1.0, 0.0, 0.0, 1.0], (n, 1)))
    found, gap, nrm, deff = np.zeros(n, bool), np.zeros(n), np.zeros((n, 2)), np.zeros(n)
    partner, share = np.full((n, 2), -1, np.int64), np.zeros(n)
    contact.body_geometry(work, np.full(n, 0.5 * dx), die, surf, 2 * dx, 3.5 * dx,
                          records.proximity(found, gap, nrm, deff), partner, share)
    assert found.all()
    assert np.abs(np.diff(gap)).max() <= 1e-3 * dx
    assert np.abs(np.diff(np.arctan2(nrm[:, 0], -nrm[:, 1]))).max() <= 1e-3
    assert np.abs(nrm[::-1, 0] + nrm[:, 0]).max() < 1e-12
    assert np.abs(nrm[::-1, 1] - nrm[:, 1]).max() < 1e-12
    assert len(np.unique(partner[:, 0])) == 7  # it did pass from one to the next


def test_body_friction_strength_follows_the_load_with_a_fading_memory():
    """A workpiece particle sliding (relative tangential speed 1 m/s) on a die surface row
    under images' normal load P: its friction force after n steps is
    mu P (1 - (1 - relax)^n) (relative 1e-12), it reaches mu P (Coulomb's law, relative
    1e-12 after the memory has faded), and a particle off the die loses its strength."""
    from sph import contact, records

    dx, mu, load, relax = 1e-3, 0.3, 2e5, 0.1
    xs = np.column_stack([np.arange(-3, 4) * dx, np.full(7, 1e-3)])
    eye = np.tile([1.0, 0.0, 0.0, 1.0], (7, 1))
    n0 = np.tile([0.0, -1.0], (7, 1))
    surf = records.surface(np.arange(7, dtype=np.int64), n0, np.full(7, 0.5 * dx),
                           contact.surface_neighbours(xs, n0, dx))
    law = records.ContactLaw(k=1e11, zeta=0.3, mu=mu, kt=1e11, friction=True, m_cell=1.0,
                             m_cell_die=1.0)
    work = records.particles(np.array([[0.2 * dx, -0.2e-3]]), F=eye[:1],
                             v=np.array([[1.0, 0.0]]), fc=np.zeros((1, 2)))
    die = records.particles(xs, F=eye, fc=np.zeros((7, 2)))
    found, gap, nrm, deff = np.zeros(1, bool), np.zeros(1), np.zeros((1, 2)), np.zeros(1)
    prox, partner = records.proximity(found, gap, nrm, deff), np.full((1, 2), -1, np.int64)
    share = np.zeros(1)
    contact.body_geometry(work, np.full(1, 0.5 * dx), die, surf, 2 * dx, 3.5 * dx, prox,
                          partner, share)
    assert found[0] and gap[0] > deff[0]  # images' load only, no penalty force
    ft, strength, fg = np.zeros((1, 2)), np.zeros(1), np.array([[0.0, -load]])
    for n in range(1, 200):
        out = contact.body_contact(work, die, surf, prox, partner, share, law, 1e-6, ft, fg,
                                   strength, relax)
        assert abs(out[0]) == pytest.approx(mu * load * (1 - (1 - relax) ** n), rel=1e-12)
    assert abs(out[0]) == pytest.approx(mu * load, rel=1e-8)
    found[0] = False
    contact.body_contact(work, die, surf, prox, partner, share, law, 1e-6, ft, fg, strength,
                         relax)
    assert strength[0] == 0.0


def test_body_friction_state_is_checkpointed():
    """The elastic-die contact step's checkpoint holds its stick tractions and its friction
    strengths, and restoring it into a fresh simulation gives both back exactly."""
    problem = blocks_problem(2e-3)
    problem["contact"]["friction"] = 0.2
    sims = [sph.solver.Simulation(problem) for _ in range(2)]
    steps = [next(s for s in sim.steps if s.name == "body_contact_friction") for sim in sims]
    rng = np.random.default_rng(0)
    for arrays in (steps[0].ft, steps[0].strength):
        for v in arrays.values():
            v[...] = rng.random(v.shape)
    state = steps[0].state()
    assert {k[:3] for k in state} == {"ft_", "fs_"}
    steps[1].restore(state)
    for a, b in ((steps[0].ft, steps[1].ft), (steps[0].strength, steps[1].strength)):
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_plastic_die_material_is_refused():
    """An elastic die is elastic only: a die material with a yield stress is an InputError
    naming dies.upper.material."""
    problem = blocks_problem(2e-3)
    problem["dies"][0]["material"]["yield_stress"] = 400e6
    with pytest.raises(sph.InputError) as err:
        sph.check(problem)
    assert err.value.key == "dies.upper.material"


@pytest.mark.slow
@pytest.mark.paper
def test_paper_setting_disk_reaches_50_percent_coarse_rung():
    """The paper's setting (disk_compression_paper: elastic steel plates at 1 m/s) on its
    coarse rung (2.28 mm) runs to 50 % without a stop; energy error (relative to the
    external work) under 5 % at every row (max-norm)."""
    problem = load_case("disk_compression_paper", ["sph.spacing=2.28e-3"]).problem()
    sph.check(problem)
    runner = Runner(problem)
    extras = runner.run()
    assert extras["final_reduction"] == pytest.approx(0.5)
    assert runner.rows[-1]["force"] > 0.0
    assert max(abs(r["energy_error"]) for r in runner.rows) < 0.05


def total_momentum(sim) -> np.ndarray:
    return sum((b.m[:, None] * b.v).sum(axis=0) for b in sim.bodies)


def test_elastic_die_conserves_momentum_but_for_the_drive():
    """The block pressed by an elastic steel die that slides over it (mu = 0.3, mirror images
    on) on a rigid lower die (not mirrored by an elastic one: two equal elastic dies would
    cancel each other's lost reactions), the first 400 steps (landing, stick, slip). At every
    step: the contact forces are equal and opposite, the die body's summing to minus the
    die's force on the workpiece, images included (relative 1e-12 of its largest component);
    the forces between the bodies (f_c of all particles, the drive on the die's back rows
    included) sum to the drive's and the rigid die's force (1e-12 of the sum of |f_c|); and
    the bodies' own pair forces (stress, viscosity, artificial stress) sum to zero (1e-12 of
    the sum of their sizes |m a|, whatever the densities); and the change of the total
    momentum of the workpiece and the die body is the impulse (dt_{n-1} + dt_n)/2 of the
    drive and the rigid die alone (1e-12 of the impulse of the sum of |m a| + |f_c|, plus
    1e-14 of the sum of |m v|: round-off)."""
    problem = load_case("block_sliding", ["contact.friction=0.3", "dies.upper.model=elastic",
                                          *STEEL, "dies.upper.material=steel"]).problem()
    sph.check(problem)
    sim = sph.solver.Simulation(problem)
    assert sim.use_ghosts and len(sim.dies) == 1 and len(sim.elastic_dies) == 1
    (die,), (rigid,) = sim.elastic_dies, sim.dies
    worst, touched = 0.0, 0
    for _ in range(400):
        sim.compute_rates()
        dt = sim.auto_dt(sim.vmax)
        dt_kick = 0.5 * (sim.dt_prev + dt)
        on_die = die.body.fc.sum(axis=0)
        assert np.abs(on_die + die.force).max() <= 1e-12 * np.abs(die.force).max(), (
            on_die, die.force)
        p0 = total_momentum(sim)
        external = rigid.force.copy()
        sim.kick_drift(dt)  # adds the drive into the back rows' f_c
        fc = sum(b.fc.sum(axis=0) for b in sim.bodies)
        fc_size = sum(float(np.abs(b.fc).sum()) for b in sim.bodies)
        assert np.abs(fc - die.drive_force - external).max() <= 1e-12 * fc_size, (
            fc, die.drive_force, external)
        pair = sum((b.m[:, None] * (b.a_phys + b.a_num)).sum(axis=0) for b in sim.bodies)
        scale = sum(float(np.abs(b.m[:, None] * (b.a_phys + b.a_num)).sum()) for b in sim.bodies)
        assert np.abs(pair).max() <= 1e-12 * scale, (pair, scale)
        change = total_momentum(sim) - p0 - dt_kick * (die.drive_force + external)
        size = sum(float(np.abs(b.m[:, None] * b.v).sum()) for b in sim.bodies)
        bound = 1e-12 * dt_kick * (scale + fc_size) + 1e-14 * size
        worst = max(worst, float(np.abs(change).max()) / max(bound, 1e-300))
        touched = max(touched, die.n_contact)
        sim.t += dt
        sim.dt_prev = dt
        sim.step_index += 1
    assert touched > 0  # the die carries load
    assert np.abs(sim.workpiece.fg[1]).max() > 0.0  # and so do its images
    assert worst <= 1.0, worst


def test_quasi_static_ratio_leaves_out_the_dies_drive_motion():
    """The kinetic energy in the quasi-static check (`dynamic_kinetic_energy`) counts an
    elastic die body's motion relative to its drive velocity: a die moving rigidly at its
    prescribed speed over a workpiece at rest gives 0 (1e-12 of the die's kinetic energy),
    and a die at rest gives its drive motion's 1/2 M |V|^2 back (relative 1e-12)."""
    sim = Runner(blocks_problem(1e-3)).sim
    sim.t = 1.0  # after the ramp: the full drive velocity
    die = sim.elastic_dies[0]
    V = die.velocity(sim.t)
    mass = float(die.body.m.sum())
    sim.workpiece.v[:] = 0.0
    die.body.v[:] = V
    sim.kinetic_energy = 0.5 * mass * float(V @ V)
    assert abs(sim.dynamic_kinetic_energy()) <= 1e-12 * sim.kinetic_energy
    die.body.v[:] = 0.0
    sim.kinetic_energy = 0.0
    assert sim.dynamic_kinetic_energy() == pytest.approx(0.5 * mass * float(V @ V), rel=1e-12)
