"""FEM reference on the disk case: Hertz contact width (elastic) and the plastic run."""

import sys
from pathlib import Path

import numpy as np
import pytest

import fem_reference
from verification.case import load_case
from verification.rundir import RunWriter

sys.path.insert(0, str(Path(__file__).parent))
from cached import read_run, verify_run  # noqa: E402


def run_disk(tmp_path, overrides, elastic=False):
    case = load_case("disk_compression", overrides)
    problem = case.problem()
    if elastic:
        m = problem["workpiece"]["material"]
        m.update(yield_stress=None, plastic=False, hardening="none")
    writer = RunWriter(tmp_path / "run", "fem", case.resolved_toml(), quiet=True)
    extras = fem_reference.run(problem, writer)
    return problem, writer, extras


def test_elastic_disk_contact_half_width_is_hertzian(tmp_path):
    """Elastic disk (R = 20 mm) between rigid flat plates, mesh refined to 0.1 mm at the
    plates: at every row the contact half-width (2 x the rms lever arm of the contact forces,
    exact for a Hertzian pressure) is within 10 % of a = sqrt(4 P R / (pi E*))."""
    problem, writer, _ = run_disk(tmp_path, [
        "loading.reduction=0.005", "loading.snapshots=[0.005]", "fem.mesh_size=2e-3",
        "fem.die_refinement=0.05", "fem.refinement_band=4e-3", "fem.increment=0.0025"],
        elastic=True)
    m = problem["workpiece"]["material"]
    e_star = m["youngs_modulus"] / (1 - m["poisson_ratio"] ** 2)
    radius = problem["workpiece"]["shape"]["radius"]
    rows = writer.rows[1:]
    assert len(rows) >= 2
    for row in rows:
        a = np.sqrt(4 * row["force"] * radius / (np.pi * e_star))
        assert row["contact_half_width"] == pytest.approx(a, rel=0.10)
        assert a > 5 * 1e-4  # resolved by at least 5 refined elements


def test_plastic_disk_first_tenth(tmp_path):
    """Coarse disk to 10 %: completes, area conserved to 0.1 % (plastic flow is isochoric,
    elastic volume change ~ 1e-3), penetration under 1 % of the element size, force rising,
    markers symmetric about the vertical axis (|x| of the +-45 degree markers equal to 1 %)."""
    problem, writer, extras = run_disk(tmp_path, [
        "loading.reduction=0.1", "loading.snapshots=[0.1]", "fem.mesh_size=2.5e-3"])
    rows = writer.rows
    assert rows[-1]["reduction"] == pytest.approx(0.1)
    area = np.array([r["area"] for r in rows])
    assert np.abs(area / problem["workpiece"]["area"] - 1).max() < 1e-3
    force = np.array([r["force"] for r in rows])
    assert (np.diff(force) > 0).all()
    assert extras["max_penetration_ratio"] < 0.01
    # the contract's extras: penetration in metres (the ratio times the element size)
    h = problem["fem"]["mesh_size"]
    assert extras["max_penetration"] == pytest.approx(extras["max_penetration_ratio"] * h,
                                                      rel=1e-12)
    assert extras["remeshes"] == 0 and extras["increments"] == len(rows) - 1
    assert extras["n_nodes"] > 0 and extras["n_elements"] > 0
    assert extras["newton_iterations_mean"] >= 1 and extras["cutbacks"] >= 0
    # energy balance, dimensionless as the contract says: (W_ext - U - W_p) / W_ext; at 10 %
    # within the harness's 5 % (absolute value of the final row). (The first increment's
    # row is not: the trapezoidal external work of a force rising like d^p, p < 1, from
    # first contact is low by 0.5 - 1 / (1 + p) of itself whatever the step; see bench.)
    for r in rows[1:]:
        assert r["energy_error"] == pytest.approx(r["energy_residual"] / r["external_work"],
                                                  rel=1e-12)
    assert abs(rows[-1]["energy_error"]) <= 0.05
    last = [r for r in writer.marker_rows if r[1] == rows[-1]["reduction"]]
    x45, xm45 = last[1][3], last[2][3]
    assert x45 == pytest.approx(xm45, rel=1e-2)


@pytest.mark.slow
def test_disk_to_half(tmp_path):
    """The shipped disk case on a 2 mm mesh reaches 50 % with penetration under 1 % of the
    element size (measured: 189 s, 132 s after the return-map change; since the solver work
    of issue 4: 65 increments, 826 Newton iterations, 20 cutbacks, 97 s of CPU on a machine
    loaded ~5x over its 2 cores; with the compiled material kernel, the fixed-order
    factorisation, the steady-fall iterations and BLAS-free norms, benchmarks/bench_fem.py:
    64 increments, 860 Newton iterations, 15 cutbacks, 20 s of CPU and of wall time at load
    3; the 1 mm default mesh there: 120 increments, 1517 iterations, 45 cutbacks, 198 s)."""
    problem, writer, extras = run_disk(tmp_path, ["fem.mesh_size=2e-3"])
    assert writer.rows[-1]["reduction"] == pytest.approx(0.5)
    assert extras["max_penetration_ratio"] < 0.01


@pytest.mark.slow
def test_coarse_forging_completes_or_stops_with_a_diagnosis():
    """The forging case on its coarse rung (2 mm mesh; the run `make verify` makes, from its
    cache): it runs past 12 % reduction (where the billet first folds at the boss fillets)
    and either completes at 70 % or stops with a PhysicalFailure whose reason names the
    reduction and the element or node, after its last converged row; every row finite,
    penetration under 1 % of the element size (max norm over the rows)."""
    summary, _, hist = read_run(verify_run("die_forging", "fem", "coarse"))
    assert hist.reduction.iloc[-1] > 0.12
    if summary["status"] == "completed":
        assert hist.reduction.iloc[-1] == pytest.approx(0.7)
    else:
        assert summary["status"] == "failed", summary
        reason = summary["reason"]
        assert "reduction" in reason and ("element" in reason or "node" in reason), reason
    assert np.isfinite(hist[["force", "width", "height", "area"]].to_numpy()).all()
    assert hist.penetration_ratio.max() < 0.01
