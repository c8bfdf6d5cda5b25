"""The SPH body's material against the case geometry: the particles' volumes sum to the
workpiece's exact area."""

from __future__ import annotations

import pytest

import sph
from verification.case import load_case

UNMET = pytest.mark.xfail(strict=True, reason=(
    "each particle's volume is dx^2, so the particle cells overfill or miss the outline by "
    "up to a spacing per axis wherever the body's size is not a whole number of spacings (the "
    "contact distance is capped at the distance to the outline, the volume is not): the SPH "
    "body then holds more or less material than the FEM's"))


@pytest.mark.parametrize("case, factor", [
    ("die_forging", 1.0),
    pytest.param("die_forging", 1.5, marks=UNMET), pytest.param("die_forging", 2.0, marks=UNMET),
    pytest.param("die_forging", 3.0, marks=UNMET),
    pytest.param("disk_compression", 1.0, marks=UNMET),
    pytest.param("disk_compression", 2.0, marks=UNMET)])
def test_particle_volumes_sum_to_the_workpiece_area(case, factor):
    """sum m / rho at t = 0 equals the outline's exact area within 0.1 % (relative) at the
    spacing `factor` x the case's. The lattice gives (sum / exact - 1): forging 0 at the
    default (55.86 x 35.34 mm is 49 x 31 spacings), +2.65 % (1.5x), +5.33 % (2x, the coarse
    rung), +10.8 % (3x); disk -0.72 % (default), +2.59 % (coarse)."""
    spacing = load_case(case).resolved["sph"]["spacing"] * factor
    problem = load_case(case, [f"sph.spacing={spacing!r}"]).problem()
    body = sph.solver.Simulation(problem).workpiece
    area = float((body.m / body.rho).sum())
    assert area / problem["workpiece"]["area"] - 1.0 == pytest.approx(0.0, abs=1e-3)
