"""SPH material: radial return on the yield surface, Jaumann co-rotation of a stressed block."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sph import kernels, lattice, material, passes, records
from sph.solver import Material

BASE = dict(name="al", youngs_modulus=70e9, poisson_ratio=0.3, density=2710.0,
            yield_stress=34e6, plastic=True, hardening_modulus=0.0, swift_k=None,
            swift_n=None, swift_eps0=None)
LAWS = {
    "none": dict(hardening="none"),
    "linear": dict(hardening="linear", hardening_modulus=1.2e9),
    "swift": dict(hardening="swift", swift_k=180e6, swift_n=0.2,
                  swift_eps0=(34e6 / 180e6) ** 5.0),
}


def mises(s):
    p = (s[0] + s[1] + s[3]) / 3
    d = np.array([s[0] - p, s[1] - p, s[3] - p])
    return math.sqrt(1.5 * (d @ d + 2 * s[2] ** 2))


@pytest.mark.parametrize("law", list(LAWS))
def test_return_mapping_lands_on_the_yield_surface(law):
    """After each plastic update sigma_eq = sigma_y(eqps) to 1e-10 (relative), the return is
    radial (deviator parallel to the trial deviator, s_zz included) and pressure elastic."""
    mat = Material({**BASE, **LAWS[law]})
    args = mat.hardening_args()
    stress = np.zeros(4)
    eqps = 0.0
    rng = np.random.default_rng(1)
    plastic_steps = 0
    for _ in range(60):
        L = rng.normal(size=4) * 2e-3
        trial = stress.copy()
        material.point_update(trial, eqps, L, 1.0, mat.parameters, False)
        new = stress.copy()
        eqps_new, dg = material.point_update(new, eqps, L, 1.0, mat.parameters, True)
        sy, _ = material.flow_stress(eqps_new, *args)
        if dg > 0:
            plastic_steps += 1
            assert abs(mises(new) - sy) <= 1e-10 * sy
            pt, pn = trial[[0, 1, 3]].mean(), new[[0, 1, 3]].mean()
            assert abs(pt - pn) <= 1e-9 * sy
            dt_ = trial - np.array([pt, pt, 0, pt])
            dn = new - np.array([pn, pn, 0, pn])
            scale = np.linalg.norm(dn) / np.linalg.norm(dt_)
            assert np.max(np.abs(dn - scale * dt_)) <= 1e-9 * sy
            # the multiplier from the consistency condition: q_trial - 3 G dg = sigma_y
            assert abs(mises(trial) - 3 * mat.G * dg - sy) <= 1e-10 * sy
        else:
            assert mises(new) <= sy * (1 + 1e-12)
        stress, eqps = new, eqps_new
    assert plastic_steps > 20


def test_plane_strain_elastic_zz_and_uniaxial_yield_includes_szz():
    """Elastic plane strain: sigma_zz = nu (sigma_xx + sigma_yy) (1e-12). A pure-d_yy path
    yields where the full deviator (with s_zz) says, not the paper's eq. 10 with s_zz dropped."""
    mat = Material({**BASE, **LAWS["none"]})
    s = np.zeros(4)
    material.point_update(s, 0.0, np.array([1e-5, 0.0, 0.0, -3e-5]), 1.0, mat.parameters,
                          False)
    assert abs(s[3] - mat.nu * (s[0] + s[1])) < 1e-12 * abs(s[1])
    # confined compression: sigma_xx = sigma_zz = lambda e, sigma_yy = (lambda + 2G) e
    lam = mat.K - 2 * mat.G / 3
    e_y = -mat.y0 / (2 * mat.G) * 1.0000001  # just past first yield: |syy - sxx| = 2 G |e|
    s = np.zeros(4)
    _, dg = material.point_update(s, 0.0, np.array([0, 0, 0, e_y]), 1.0, mat.parameters, True)
    assert dg > 0
    s = np.zeros(4)
    _, dg = material.point_update(s, 0.0, np.array([0, 0, 0, 0.999 * e_y]), 1.0,
                                  mat.parameters, True)
    assert dg == 0.0
    assert abs(s[0] - lam * 0.999 * e_y) < 1e-6 * abs(s[1])


def rotated(s, phi):
    c, n = math.cos(phi), math.sin(phi)
    R = np.array([[c, -n], [n, c]])
    S = np.array([[s[0], s[2]], [s[2], s[1]]])
    out = R @ S @ R.T
    return np.array([out[0, 0], out[1, 1], out[0, 1], s[3]])


def test_prestressed_block_rotated_rigidly_corotates():
    """A block rotated rigidly (counter-clockwise) by 90 deg through the SPH velocity gradient
    and the material step: the stress is R sigma R^T at 45 and 90 deg (max-norm 1e-3 of
    |sigma|; 45 deg proves the sign of the Jaumann term), the invariants are unchanged
    (1e-3) and no plastic strain appears."""
    mat = Material({**BASE, **LAWS["swift"]})
    dx = 1e-3
    h = 1.3 * dx
    poly = np.array([[-5e-3, -4e-3], [5e-3, -4e-3], [5e-3, 4e-3], [-5e-3, 4e-3]])
    X = lattice.lattice(poly, dx)
    n = len(X)
    s0 = np.array([20e6, -10e6, 6e6, 3e6])
    assert mises(s0) < 0.9 * mat.y0
    stress = np.tile(s0, (n, 1))
    eqps = np.zeros(n)
    rho = np.full(n, mat.rho0)
    m = rho * dx * dx
    F = np.tile([1.0, 0, 0, 1.0], (n, 1))
    omega = 50.0  # rad/s
    steps = 400
    t_end = 0.5 * math.pi / omega
    dt = t_end / steps
    nbr, count = kernels.build_neighbours(X, 2 * h, 64)  # rigid motion: neighbours unchanged
    neighbours = records.neighbours(nbr, count)
    none = records.no_images(n)
    L = np.zeros((n, 4))
    checked = {}
    for k in range(steps):
        t_mid = (k + 0.5) * dt  # midpoint rule: the spin of the step at its middle
        c, sn = math.cos(omega * t_mid), math.sin(omega * t_mid)
        x = X @ np.array([[c, -sn], [sn, c]]).T
        v = omega * np.column_stack([-x[:, 1], x[:, 0]])
        body = records.particles(x, v=v, m=m, rho=rho, stress=stress, eqps=eqps, F=F, L=L)
        passes.velocity_gradient(body, neighbours, none, h, 0, True, 0.25, False, 1.0, 4.0,
                                 False)
        material.stress_update(body, dt, mat.parameters, True)
        if k + 1 in (steps // 2, steps):
            checked[k + 1] = stress.copy()
    scale = np.abs(s0).max()
    for k, phi in ((steps // 2, math.pi / 4), (steps, math.pi / 2)):
        expect = rotated(s0, phi)
        wrong_sign = rotated(s0, -phi)
        err = np.max(np.abs(checked[k] - expect)) / scale
        assert err < 1e-3, (k, err)
        if k == steps // 2:
            assert np.max(np.abs(checked[k] - wrong_sign)) / scale > 0.1
    final = checked[steps]
    for i in range(0, n, 7):
        assert abs(mises(final[i]) - mises(s0)) < 1e-3 * mises(s0)
        assert abs(final[i, [0, 1, 3]].sum() - s0[[0, 1, 3]].sum()) < 1e-3 * scale
    assert eqps.max() == 0.0
    assert np.max(np.abs(rho / mat.rho0 - 1)) < 1e-10
