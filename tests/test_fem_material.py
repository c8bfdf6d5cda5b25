"""FEM reference, material point: radial return consistency and the complex-step tangent."""

import numpy as np
import pytest

from fem_reference import material as mat

BASE = dict(youngs_modulus=70e9, poisson_ratio=0.3, density=2710.0, yield_stress=34e6,
            plastic=True, hardening_modulus=0.0, swift_k=None, swift_n=None, swift_eps0=None)
LAWS = {
    "none": dict(BASE, hardening="none"),
    "linear": dict(BASE, hardening="linear", hardening_modulus=2.0e9),
    "swift": dict(BASE, hardening="swift", swift_k=180e6, swift_n=0.2),
}


def trial_states(rng, n=200):
    """Trial elastic left Cauchy-Green tensors from random stretches well beyond yield."""
    F = np.eye(2) + 0.02 * rng.standard_normal((n, 2, 2))
    b = F @ np.swapaxes(F, -1, -2)
    return np.stack([b[:, 0, 0], b[:, 1, 1], b[:, 0, 1], np.full(n, 1.0)], axis=-1)


@pytest.mark.parametrize("law", ["none", "linear", "swift"])
def test_return_mapping_lands_on_the_yield_surface(law):
    """|q(tau) - sigma_y(eqps)| / sigma_y <= 1e-10 (max over 200 random plastic points), the
    flow is isochoric (det be unchanged to 1e-12) and the update is exact at zero increment."""
    m = LAWS[law]
    rng = np.random.default_rng(1)
    be = trial_states(rng)
    eqps_n = rng.uniform(0.0, 0.5, len(be))
    tau, be_new, eqps, dg = mat.hencky_j2(m, be, eqps_n)
    plastic = dg > 0
    assert plastic.mean() > 0.9
    sy, _ = mat.yield_stress(m, eqps)
    err = np.abs(mat.mises(tau) - sy)[plastic] / sy[plastic]
    assert err.max() <= 1e-10
    det = lambda b: (b[:, 0] * b[:, 1] - b[:, 2] ** 2) * b[:, 3]  # noqa: E731
    assert np.abs(det(be_new) / det(be) - 1).max() <= 1e-12
    # elastic points keep q <= sigma_y; the returned be reproduces tau elastically
    tau2, _, _, dg2 = mat.hencky_j2(m, be_new, eqps)
    assert np.abs(tau2 - tau).max() <= 1e-8 * 34e6
    assert np.abs(dg2).max() <= 1e-12


def test_log_and_exp_of_symmetric_2x2_are_inverse_and_match_eigen():
    """ln via alpha I + beta A agrees with the eigen-decomposition to 1e-13, exp inverts it."""
    rng = np.random.default_rng(2)
    F = np.eye(2) + 0.3 * rng.standard_normal((100, 2, 2))
    F = F[np.linalg.det(F) > 0.2]
    b = F @ np.swapaxes(F, -1, -2)
    lxx, lyy, lxy = mat.log_sym2(b[:, 0, 0], b[:, 1, 1], b[:, 0, 1])
    w, v = np.linalg.eigh(b)
    ref = np.einsum("nij,nj,nkj->nik", v, np.log(w), v)
    assert np.abs(np.stack([lxx, lyy, lxy]) - np.stack([ref[:, 0, 0], ref[:, 1, 1],
                                                         ref[:, 0, 1]])).max() <= 1e-13
    exx, eyy, exy = mat.exp_sym2(lxx, lyy, lxy)
    assert np.abs(np.stack([exx, eyy, exy]) - np.stack([b[:, 0, 0], b[:, 1, 1], b[:, 0, 1]])
                  ).max() <= 1e-12 * np.abs(b).max()


@pytest.mark.parametrize("law", ["none", "linear", "swift"])
def test_complex_step_derivative_matches_finite_differences(law):
    """d tau / d be_trial by complex step vs central differences: relative error <= 1e-6
    (Frobenius norm over all points), through the plastic branch."""
    m = LAWS[law]
    rng = np.random.default_rng(3)
    be = trial_states(rng, 50)
    eqps_n = rng.uniform(0.0, 0.5, len(be))
    h = 1e-30
    for comp in range(3):
        pert = np.zeros(4)
        pert[comp] = 1.0
        tau_c, _, _, dg = mat.hencky_j2(m, be + 1j * h * pert, eqps_n)
        eps = 1e-7
        tp, _, _, _ = mat.hencky_j2(m, be + eps * pert, eqps_n)
        tm, _, _, _ = mat.hencky_j2(m, be - eps * pert, eqps_n)
        fd = (tp - tm) / (2 * eps)
        cs = tau_c.imag / h
        assert (dg.real > 0).mean() > 0.9
        assert np.linalg.norm(cs - fd) <= 1e-6 * np.linalg.norm(cs)
