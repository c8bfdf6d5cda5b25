"""The shipped cases at their default resolution (slow). The runs are the ones `make verify`
makes, read from its run cache (tests/cached.py) or made and cached now."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from cached import read_run, verify_run  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("name,target", [("disk_compression", 0.5), ("die_forging", 0.7),
                                         ("homogeneous_compression", 0.5)])
def test_shipped_case_reaches_its_target(name, target):
    """Default resolution: the run completes at the target reduction (a particle inside a die
    would have stopped it), |energy error| < 2 % and kinetic / internal energy < 1 %
    (quasi-static) on every row after the ramp (max-norms)."""
    summary, resolved, h = read_run(verify_run(name, "sph"))
    assert summary["status"] == "completed", summary.get("reason")
    late = h[h.time > resolved["sph"]["ramp_time"]]
    print(f"{name}: {summary['n_particles']} particles, {summary['steps']} steps, "
          f"{summary['loop_wall_s']:.1f} s, energy error max {np.abs(late.energy_error).max():.4f}")
    assert h.reduction.iloc[-1] == pytest.approx(target, abs=1e-9)
    assert np.abs(late.energy_error).max() < 0.02
    assert late.kinetic_ratio.max() < 0.01
