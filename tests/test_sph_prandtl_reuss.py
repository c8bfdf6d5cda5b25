"""The paper's Prandtl-Reuss ("Dp matrix") update: on the exact homogeneous path, and its drift
off the yield surface shrinking with the step size."""

from __future__ import annotations

import numpy as np
import pytest

from sph import material, records
from sph.solver import Material
from tests.exact import homogeneous_compression
from tests.test_sph_compression import run_case
from verification.case import load_case


def drift_of_a_point(steps: int):
    """One particle in plane-strain compression (d_yy = -1, d_xx = +1, d_zz = 0 per unit time)
    to a strain of 0.2 in `steps` equal steps: max |q / sigma_y - 1| over the path, final
    eqps."""
    mat = Material(load_case("homogeneous_compression").problem()["workpiece"]["material"])
    stress = np.zeros((1, 4))
    eqps = np.zeros(1)
    rho = np.full(1, mat.rho0)
    m = np.full(1, mat.rho0 * 1e-6)
    F = np.array([[1.0, 0.0, 0.0, 1.0]])
    L = np.array([[1.0, 0.3, -0.3, -1.0]])  # with spin: the rotation is part of the update
    drift = np.zeros(1)
    body = records.particles(np.zeros((1, 2)), m=m, rho=rho, stress=stress, eqps=eqps, F=F, L=L)
    dt = 0.2 / steps
    worst = 0.0
    for _ in range(steps):
        material.stress_update_prandtl_reuss(body, dt, mat.parameters, True, False, drift)
        worst = max(worst, abs(drift[0]))
    return worst, eqps[0]


def test_drift_is_bounded_and_first_order_in_the_step():
    """Max-norm drift |q/sigma_y - 1| over the path: under 3 % at 2000 steps to 20 % strain
    (the shipped dt gives ~1e4 steps per 20 %), and it halves with the step (observed order
    within 0.8-1.2 of the forward-Euler tangent's 1) over 2000, 4000, 8000 steps; the final eqps
    converges too (relative change under 1e-3 from 4000 to 8000 steps)."""
    results = [drift_of_a_point(n) for n in (2000, 4000, 8000)]
    drifts = np.array([r[0] for r in results])
    print("drift", drifts)
    assert drifts[0] < 0.03
    orders = np.log2(drifts[:-1] / drifts[1:])
    assert np.all((orders > 0.8) & (orders < 1.2)), orders
    assert abs(results[2][1] / results[1][1] - 1) < 1e-3


def test_return_to_the_surface_removes_the_drift():
    """With the optional return, q = sigma_y after every plastic step (1e-12 relative)."""
    mat = Material(load_case("homogeneous_compression").problem()["workpiece"]["material"])
    stress = np.zeros((1, 4))
    eqps = np.zeros(1)
    rho, m = np.full(1, mat.rho0), np.full(1, mat.rho0 * 1e-6)
    F = np.array([[1.0, 0.0, 0.0, 1.0]])
    L = np.array([[1.0, 0.0, 0.0, -1.0]])
    drift = np.zeros(1)
    body = records.particles(np.zeros((1, 2)), m=m, rho=rho, stress=stress, eqps=eqps, F=F, L=L)
    for _ in range(50):
        material.stress_update_prandtl_reuss(body, 1e-3, mat.parameters, True, True, drift)
    sy, _ = material.flow_stress(eqps[0], *mat.hardening_args())
    q = material.von_mises(stress)[0]
    assert eqps[0] > 0.02 and abs(drift[0]) > 0
    assert q == pytest.approx(sy, rel=1e-12)


@pytest.fixture(scope="module")
def homogeneous_pr(tmp_path_factory):
    return run_case("homogeneous_compression", ["sph.spacing=1e-3", "sph.update=prandtl_reuss"],
                    tmp_path_factory.mktemp("pr"))


def test_homogeneous_compression_with_prandtl_reuss(homogeneous_pr):
    """Frictionless compression to 50 % at 1 mm (as the core test) with the Dp-matrix update:
    force within 3 % of the exact path (max-norm of the relative error over rows past 1 %),
    the drift is in the history and the summary and stays under 1 % at the automatic step."""
    problem, extras, h = homogeneous_pr
    rows = h[h.reduction >= 0.01]
    exact = homogeneous_compression(problem["workpiece"]["material"], problem["loading"]["h0"],
                                    problem["loading"]["width0"], rows.reduction.values)
    err = np.abs(rows.force.values / exact["force"] - 1)
    print(f"force max rel err {err.max():.4f}, drift {extras['yield_drift_max']:.3g}")
    assert err.max() < 0.03
    assert "yield_drift_max" in h.columns
    assert 0.0 < extras["yield_drift_max"] < 0.01
    assert any(s["name"] == "prandtl_reuss_update" for s in extras["physics_steps"])
