"""SPH dies that start clear of the workpiece: no strain before touch, a clean landing."""

from __future__ import annotations

import numpy as np
import pytest

import sph
from verification.case import closing_speed, load_case
from verification.exact import homogeneous_compression

SPACING = 2e-3
REDUCTION = 0.3


def landed_block(gap_spacings: float):
    """The frictionless homogeneous block (2 mm spacing) to 30 % stroke, both flat dies moved
    out by gap_spacings spacings: the runner after the run, the problem, and each history
    row's net reduction (stroke minus both gaps, over h0)."""
    case = load_case("homogeneous_compression", [
        f"sph.spacing={SPACING}", f"loading.reduction={REDUCTION}",
        f"loading.snapshots=[{REDUCTION}]"])
    problem = case.problem()
    gap = gap_spacings * SPACING
    for d in problem["dies"]:
        d["surface"] = d["surface"] + np.array([0.0, gap if d["side"] == "above" else -gap])
    runner = sph.runner.Runner(problem)
    runner.run()
    h0 = problem["loading"]["h0"]
    net = np.array([r["reduction"] for r in runner.rows]) - 2.0 * gap / h0
    return runner, problem, net


@pytest.mark.parametrize("gap_spacings", [0.1, 0.4, 0.8])
def test_block_landing_on_the_dies_stays_homogeneous(gap_spacings):
    """After both dies touch, the block deforms as if it had started in contact: the final
    eqps field is uniform (std / mean <= 1 %), its mean within 1 % of the exact material point
    at the net compression, and the force within 2 % of the exact path (max-norm of the
    relative error over the rows with net compression >= 5 %: past yield and the landing's
    waves). Mirror images that acted before touch gave, at 0.35 spacings and 1 mm, the rows
    next to the dies 57 % more eqps than exact and the interior 20 % more."""
    runner, problem, net = landed_block(gap_spacings)
    mat = problem["workpiece"]["material"]
    h0, w0 = problem["loading"]["h0"], problem["loading"]["width0"]
    eqps = runner.sim.workpiece.eqps
    exact_eqps = homogeneous_compression(mat, h0, w0, [net[-1]])["eqps"][0]
    assert eqps.std() / eqps.mean() <= 0.01
    assert eqps.mean() == pytest.approx(exact_eqps, rel=0.01)
    late = net >= 0.05
    assert late.sum() >= 5
    force = np.array([r["force"] for r in runner.rows])[late]
    exact = homogeneous_compression(mat, h0, w0, net[late])["force"]
    assert np.abs(force / exact - 1.0).max() <= 0.02


def leaving_block(speed: float):
    """The homogeneous block (2 mm spacing) set moving up at `speed` off the lower die it
    starts on, which stands still, while the upper die, 3 spacings clear, comes down at its
    5 m/s: the run stops at a 10 % stroke, before the two meet. Returns the runner after the
    run and the block's momentum at the start (kg m/s per metre)."""
    case = load_case("homogeneous_compression", [
        f"sph.spacing={SPACING}", "loading.reduction=0.1", "loading.snapshots=[0.1]"])
    problem = case.problem()
    for d in problem["dies"]:
        if d["side"] == "above":
            d["surface"] = d["surface"] + np.array([0.0, 3.0 * SPACING])
        else:
            d["velocity"] = np.zeros(2)
    problem["loading"]["closing_speed"] = closing_speed(problem["dies"])
    runner = sph.runner.Runner(problem)
    body = runner.sim.workpiece
    body.v[:, 1] = speed
    # the block's kinetic energy booked as the work that set it moving
    runner.sim.external_work = 0.5 * speed**2 * body.m.sum()
    momentum = speed * body.m.sum()
    runner.run()
    return runner, momentum


def test_a_block_leaving_a_die_is_let_go():
    """A die pushes and never pulls: a block moving off the die it rests on flies free, its
    momentum unchanged to 0.5 % (the lower die's whole impulse over the run) and no particle
    yields, while the upper die has not reached it. Images that held the body as a symmetry
    plane whatever its stress tore this block plastically (the run stopped on its energy
    balance), and at the forging's boss the billet climbed the boss's sides in tension where
    the FEM's leaves them."""
    runner, momentum = leaving_block(5.0)
    body = runner.sim.workpiece
    assert len(runner.rows) >= 10
    assert all(r["force_normal_upper"] == 0.0 for r in runner.rows)  # never reached it
    assert body.v[:, 1] @ body.m == pytest.approx(momentum, rel=0.005)
    assert body.eqps.max() == 0.0


@pytest.mark.parametrize("spacing", [2.28e-3, 1.14e-3, 0.76e-3])
def test_a_disks_columns_land_where_its_circle_does(spacing):
    """The 40 mm disk's lattice: the face of each column's top particle (centre plus its
    contact distance, `lattice.contact_distances`) sits within 0.15 spacings of the circle
    (max-norm) over the columns within R / 2 of the axis (those the die reaches by 13 %
    reduction, where the circle's slope is at most 30 degrees: the distance is taken along
    the circle's normal, not the die's), so each column lands where the circle does; the
    half-cell layer alone left them 0.41 to 0.48 spacings short, and columns landed together.
    A lattice-aligned rectangle keeps half a spacing (abs 1e-15 m), its half extent too."""
    from sph import lattice

    R = 0.02
    th = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]
    circle = np.column_stack([R * np.cos(th), R * np.sin(th)])
    pts, _ = lattice.lattice_volumes(circle, spacing)
    d, _ = lattice.contact_distances(pts, circle, spacing, 0.5)
    short = []
    for x in np.unique(np.round(pts[:, 0], 12)):
        if abs(x) > 0.5 * R:
            continue
        col = np.isclose(pts[:, 0], x)
        top = np.argmax(pts[col, 1])
        face = pts[col, 1][top] + d[col][top]
        short.append(np.sqrt(R * R - x * x) - face)
    assert np.max(np.abs(short)) <= 0.15 * spacing
    box = np.array([[-0.01, -0.01], [0.01, -0.01], [0.01, 0.01], [-0.01, 0.01]])
    pts, _ = lattice.lattice_volumes(box, 1e-3)
    d, half = lattice.contact_distances(pts, box, 1e-3, 0.5)
    assert np.abs(d - 0.5e-3).max() < 1e-15
    assert np.array_equal(half, d)  # the half extent, which the width and height take
