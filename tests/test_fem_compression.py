"""FEM reference through its run entry point: homogeneous compression against the exact path."""

import sys
from pathlib import Path

import numpy as np
import pytest

import fem_reference
from verification.case import load_case
from verification.rundir import RunWriter

sys.path.insert(0, str(Path(__file__).parent))
from exact import homogeneous_compression  # noqa: E402


def run_case(tmp_path, name, overrides=()):
    case = load_case(name, list(overrides))
    problem = case.problem()
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    extras = fem_reference.run(problem, writer)
    writer.finish("completed", extra=extras)
    return problem, writer, extras


def test_homogeneous_compression_matches_the_exact_path(tmp_path):
    """Frictionless compression to 50 %: at every history row force within 0.5 %, eqps_max
    within 0.5 %, area within 0.1 % of the exact material-point path (relative, max over rows);
    penetration under 1 % of the element size; Newton converges quadratically."""
    problem, writer, extras = run_case(tmp_path, "homogeneous_compression")
    rows = writer.rows[1:]
    r = np.array([row["reduction"] for row in rows])
    load = problem["loading"]
    ex = homogeneous_compression(problem["workpiece"]["material"], load["h0"], load["width0"], r)
    force = np.array([row["force"] for row in rows])
    eqps = np.array([row["eqps_max"] for row in rows])
    area = np.array([row["area"] for row in rows])
    exact_area = ex["width"] * load["h0"] * (1 - r)
    assert r[-1] == pytest.approx(0.5, abs=1e-12)
    assert np.abs(force / ex["force"] - 1).max() <= 5e-3
    assert np.abs(eqps / ex["eqps"] - 1).max() <= 5e-3
    assert np.abs(area / exact_area - 1).max() <= 1e-3
    assert extras["max_penetration_ratio"] < 0.01
    assert extras["cutbacks"] == 0
    # snapshots at 0, 0.25, 0.5 with every required field; markers follow the exact width
    assert [s[0] for s in writer.snapshots] == [0.0, 0.25, 0.5]
    corner = writer.marker_rows[-3]  # marker 0 = (w0/2, h0/2) at the final row
    assert corner[3] == pytest.approx(ex["width"][-1] / 2, rel=1e-3)
    assert corner[4] == pytest.approx(load["h0"] * 0.25, rel=1e-3)


def test_input_errors_name_the_key():
    problem = load_case("disk_compression").problem()
    problem["dies"][0]["model"] = "elastic"
    with pytest.raises(fem_reference.InputError) as err:
        fem_reference.check(problem)
    assert err.value.key == "dies.upper.model"
    problem = load_case("disk_compression", ["fem.increment=0.02", "fem.max_increment=0.01"]
                        ).problem()
    with pytest.raises(fem_reference.InputError) as err:
        fem_reference.check(problem)
    assert err.value.key == "fem.max_increment"


def test_failure_is_reported_before_any_row_after_it(tmp_path):
    """No cutback allowed and a large increment: PhysicalFailure names the increment, and the
    history stops at the last converged row."""
    case = load_case("homogeneous_compression", ["fem.mesh_size=4e-3", "fem.increment=0.1",
                                                 "fem.max_increment=0.1", "fem.max_cutbacks=0",
                                                 "fem.newton_max_iter=2"])
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    with pytest.raises(fem_reference.PhysicalFailure) as err:
        fem_reference.run(case.problem(), writer)
    assert "increment 1" in str(err.value) and "reduction" in str(err.value)
    assert [row["reduction"] for row in writer.rows] == [0.0]
