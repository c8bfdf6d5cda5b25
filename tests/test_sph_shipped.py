"""The shipped cases at their default resolution (slow: `make verify` runs them)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import sph
from verification.case import load_case
from verification.rundir import RunWriter


@pytest.mark.slow
@pytest.mark.parametrize("name,target", [("disk_compression", 0.5), ("die_forging", 0.7),
                                         ("homogeneous_compression", 0.5)])
def test_shipped_case_reaches_its_target(name, target, tmp_path):
    """Default resolution: the run completes at the target reduction (a particle inside a die
    would have stopped it), |energy error| < 2 % and kinetic / internal energy < 1 %
    (quasi-static) on every row after the ramp."""
    case = load_case(name)
    problem = case.problem()
    sph.check(problem)
    writer = RunWriter(tmp_path / "run", "sph", case.resolved_toml(), quiet=True)
    writer.target = problem["loading"]["reduction"]
    extras = sph.run(problem, writer)
    writer.finish("completed", "", extras)
    h = pd.read_csv(tmp_path / "run" / "history.csv")
    late = h[h.time > problem["sph"]["ramp_time"]]
    print(f"{name}: {extras['n_particles']} particles, {extras['steps']} steps, "
          f"{extras['loop_wall_s']:.1f} s, energy error max {np.abs(late.energy_error).max():.4f}")
    assert h.reduction.iloc[-1] == pytest.approx(target, abs=1e-9)
    assert np.abs(late.energy_error).max() < 0.02
    assert late.kinetic_ratio.max() < 0.01
