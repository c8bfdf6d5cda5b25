"""FEM reference against closed-form solutions: thick-walled cylinder, Prandtl punch."""

import numpy as np
import pytest

from fem_reference.problems import PrandtlPunch, ThickCylinder


@pytest.fixture(scope="module")
def cylinder():
    return ThickCylinder(a=0.01, b=0.013, elements_through=8)


def test_thick_cylinder_elastic_lame_and_first_yield(cylinder):
    """Plane strain, elastic at p = p_e / 2: inner radial displacement within 0.5 % of Lame;
    first-yield pressure (linear scaling of the recovered von Mises stress on r = a) within
    1 % of p_e = sigma0 (b^2 - a^2) / sqrt(3 b^4 + (1 - 2 nu)^2 a^4)."""
    c = cylinder
    pe = c.first_yield_pressure()
    c.load_to(0.5 * pe)
    assert c.model.state.eqps.max() == 0.0
    assert c.inner_radial_displacement() == pytest.approx(c.lame_inner_displacement(0.5 * pe),
                                                          rel=5e-3)
    p_first = 0.5 * pe * c.material["yield_stress"] / c.inner_mises_max()
    assert p_first == pytest.approx(pe, rel=1e-2)


def test_thick_cylinder_collapse_pressure(cylinder):
    """Elastic-perfectly plastic: the largest pressure with a converged equilibrium (Newton
    with cutbacks, steps of 2 % of p_c) within 2 % of p_c = (2/sqrt 3) sigma0 ln(b/a), and the
    wall yields through its thickness: von Mises >= 0.95 sigma0 in the outer tenth (elastic:
    0.77 sigma0 there)."""
    from fem_reference.material import mises

    c = cylinder
    pc = c.collapse_pressure()
    p_max = c.limit_pressure(0.9 * pc, 1.1 * pc, 0.02 * pc)
    assert p_max == pytest.approx(pc, rel=2e-2)
    r = np.hypot(*np.moveaxis(np.asarray(c.model.basis.global_coordinates()), 0, -1).T).T
    outer_layer = r > c.a + 0.9 * (c.b - c.a)
    q = mises(c.model.cauchy())
    assert (q[outer_layer] >= 0.95 * c.material["yield_stress"]).all()


@pytest.mark.parametrize("volumetric", ["mean_dilatation", "none"])
def test_prandtl_punch(volumetric):
    """Smooth flat punch, half-width b, on a 5b x 5b perfectly plastic half-block: the mean
    punch pressure at delta = 0.02 b is within 4 % of (2 + pi) sigma0 / sqrt 3 and has
    levelled off (last 10 % of the stroke adds < 0.5 %). The locking element (no mean
    dilatation) overshoots the 4 % band: the test tells them apart."""
    punch = PrandtlPunch(b=0.005, h_corner=4e-4, fem={"volumetric": volumetric})
    curve = punch.press(0.02 * punch.b, 0.001 * punch.b)
    exact = punch.prandtl_pressure(punch.material["yield_stress"])
    p_end = curve[-1, 1]
    p_90 = np.interp(0.018 * punch.b, curve[:, 0], curve[:, 1])
    if volumetric == "mean_dilatation":
        assert p_end == pytest.approx(exact, rel=4e-2)
        assert p_end / p_90 - 1 < 5e-3
    else:
        assert p_end > 1.04 * exact
