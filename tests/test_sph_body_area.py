"""The SPH bodies' material against the case geometry: the particles' volumes sum to each
body's exact area at any spacing, and the clipped outline cells keep the time step."""

from __future__ import annotations

import numpy as np
import pytest

import sph
from sph import lattice
from verification.case import load_case


@pytest.mark.parametrize("case, factor", [
    ("die_forging", 1.0), ("die_forging", 1.5), ("die_forging", 2.0), ("die_forging", 3.0),
    ("disk_compression", 1.0), ("disk_compression", 2.0)])
def test_particle_volumes_sum_to_the_workpiece_area(case, factor):
    """sum m / rho at t = 0 equals the outline's exact area within 0.01 % (relative) at the
    spacing `factor` x the case's. With dx^2 per particle the lattice gave forging +2.65 %
    (1.5x), +5.33 % (2x), +10.8 % (3x) and disk -0.72 % (1x), +2.59 % (2x); the disk's
    polygon itself is 2.6e-5 short of the circle's area pi r^2."""
    spacing = load_case(case).resolved["sph"]["spacing"] * factor
    problem = load_case(case, [f"sph.spacing={spacing!r}"]).problem()
    body = sph.solver.Simulation(problem).workpiece
    area = float((body.m / body.rho).sum())
    assert area / problem["workpiece"]["area"] - 1.0 == pytest.approx(0.0, abs=1e-4)


def test_elastic_plates_hold_their_area():
    """An elastic die's particles hold its body's area to round-off (relative 1e-12): the
    paper-setting disk's 4 mm plates are 3.5 spacings thick."""
    problem = load_case("disk_compression_paper").problem()
    sim = sph.solver.Simulation(problem)
    for die in sim.elastic_dies:
        body = next(d["body"] for d in problem["dies"] if d["name"] == die.name)
        b = np.asarray(body, dtype=float)
        exact = 0.5 * abs(np.dot(b[:, 0], np.roll(b[:, 1], -1))
                          - np.dot(b[:, 1], np.roll(b[:, 0], -1)))
        assert float((die.body.m / die.body.rho).sum()) / exact - 1.0 == pytest.approx(
            0.0, abs=1e-12)


@pytest.mark.parametrize("shape", ["square", "disk", "wedge"])
def test_clipped_cells_tile_the_outline(shape):
    """Off-lattice outlines (a square 7.3 spacings wide shifted off the lattice, a disk of
    radius 4.6 spacings, a 30 degree wedge): the volumes sum to the shoelace area (1e-12), each
    lies in (0, 2.5] cells, and a particle 2 spacings inside holds exactly one cell."""
    dx = 1e-3
    if shape == "square":
        poly = np.array([[0, 0], [7.3, 0], [7.3, 7.3], [0, 7.3]]) * dx + 0.37 * dx
    elif shape == "disk":
        a = np.linspace(0.0, 2 * np.pi, 200, endpoint=False)
        poly = 4.6 * dx * np.column_stack([np.cos(a), np.sin(a)])
    else:
        poly = np.array([[0, 0], [12, 0], [12 * np.cos(np.pi / 6), 12 * np.sin(np.pi / 6)]]) * dx
    pts, vol = lattice.lattice_volumes(poly, dx)
    exact = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1))
                      - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    assert vol.sum() / exact - 1.0 == pytest.approx(0.0, abs=1e-12)
    assert np.all(vol > 0.0) and vol.max() <= 2.5 * dx * dx
    far = lattice.outline_distance(pts, poly) > 2.0 * dx
    assert far.any() and np.allclose(vol[far], dx * dx, rtol=1e-12)
    np.testing.assert_array_equal(pts, lattice.lattice(poly, dx))


def test_clipped_cells_keep_the_contact_time_step():
    """The contact springs scale with m_i / m_cell, so the stability bound is that of a full
    cell however small the lightest clipped cell (forging at 3x: 0.44 of a cell)."""
    spacing = load_case("die_forging").resolved["sph"]["spacing"] * 3.0
    problem = load_case("die_forging", [f"sph.spacing={spacing!r}"]).problem()
    sim = sph.solver.Simulation(problem)
    b = sim.workpiece
    assert b.m.min() < 0.5 * b.m_cell
    limit = sph.solver.COURANT_LIMIT
    full = limit * 2.0 * np.sqrt(b.m_cell / (sim.k_contact + sim.M_max))
    courant = limit * sim.h / sim.c_max
    assert sim.stability_bound(0.0) == pytest.approx(min(courant, full), rel=1e-12)
    assert sph.solver.stability_bound(problem) == pytest.approx(sim.stability_bound(
        float(np.linalg.norm(sim.dies[0].V))), rel=1e-12)
