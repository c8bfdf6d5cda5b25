"""The paper's own setting (issue 5, item 4): the Al disk between elastic steel plates
(960 + 2 x 324 particles) at 1 m/s per plate to 50 %, `disk_compression_paper` at its default
spacing, through the harness.

The run is the one `make verify` makes (its default rung of this case): it is taken from the
run cache (`WORKBENCH_RUN_ROOT`, default runs/verify/) when a finished run of the same resolved
case and the same code is there, and made (and cached) otherwise. The automatic step is used:
the paper's 1e-7 s is above this solver's accepted bound here (6.5e-8 s, set by the contact
penalty, which scales with the steel's P-wave modulus; see the case file).
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from cached import verify_run  # noqa: E402

CASE = "disk_compression_paper"


def paper_run() -> Path:
    """The finished default-resolution SPH run of the paper case (cached or made now)."""
    return verify_run(CASE, "sph")


@pytest.mark.slow
@pytest.mark.paper
def test_paper_setting_disk_reaches_50_percent_without_a_stop():
    """Status "completed" (no PhysicalFailure: no penetration, non-finite value, speed or
    energy stop), the last history row at 50 % (abs 1e-9), every row finite, the force
    positive past 1 %, |energy error| under 5 % at every row after the ramp (max-norm), the
    run's wall time recorded in its summary; both plates are particle bodies of 324."""
    directory = paper_run()
    summary = json.loads((directory / "summary.json").read_text())
    assert summary["status"] == "completed", summary.get("reason")
    hist = pd.read_csv(directory / "history.csv")
    assert hist.reduction.iloc[-1] == pytest.approx(0.5, abs=1e-9)
    assert hist[["force", "width", "height", "area", "energy_error"]].notna().all().all()
    assert (hist.force[hist.reduction > 0.01] > 0.0).all()
    ramp = tomllib.loads((directory / "resolved_case.toml").read_text())["sph"]["ramp_time"]
    late = hist[hist.time > ramp]
    print(f"wall {summary['wall_time_s']:.0f} s, steps {summary['steps']}, "
          f"|energy error| max {late.energy_error.abs().max():.4f}, "
          f"final force {hist.force.iloc[-1]:.4g} N/m")
    assert late.energy_error.abs().max() < 0.05
    assert math.isfinite(summary["wall_time_s"]) and summary["wall_time_s"] > 0.0
    assert summary["bodies"] == {"workpiece": summary["n_particles"], "upper": 324,
                                 "lower": 324}
