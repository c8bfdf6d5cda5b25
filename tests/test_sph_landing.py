"""SPH dies that start clear of the workpiece: no strain before touch, a clean landing."""

from __future__ import annotations

import numpy as np
import pytest

import sph
from verification.case import load_case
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
