"""SPH kernels and gradients: lattice moments, free-surface correction, linear exactness."""

from __future__ import annotations

import numpy as np
import pytest

from sph import kernels, lattice, passes, records
from sph.parameters import PARAMETERS

DX = 1.0e-3


def block(nx=24, ny=24, dx=DX, jitter=0.0, seed=0):
    poly = np.array([[0, 0], [nx * dx, 0], [nx * dx, ny * dx], [0, ny * dx]], dtype=float)
    x = lattice.lattice(poly, dx)
    if jitter:
        x = x + jitter * dx * np.random.default_rng(seed).uniform(-1, 1, x.shape)
    return x, poly


def interior(x, poly, margin):
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    return np.all((x - lo > margin) & (hi - x > margin), axis=1)


DEFAULTS = {p["name"]: p["default"] for p in PARAMETERS}
RATIO = DEFAULTS["smoothing_ratio"]  # 1.5: the h every shipped case runs with
LAM_MIN = DEFAULTS["correction_min_eigenvalue"]

def textbook_kernel(r, h, kind):
    """W and dW/dr of the 2D cubic spline (Monaghan & Lattanzio, 10 / (7 pi h^2)) and
    Wendland C2 (7 / (4 pi h^2) (1 - q/2)^4 (2q + 1)), support 2h, written out here apart
    from sph.kernels so the lattice sums below are an independent expectation."""
    q = np.asarray(r, float) / h
    if kind == "cubic_spline":
        s = 10.0 / (7.0 * np.pi * h * h)
        w = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q)**3, 0))
        dw = np.where(q < 1, -3 * q + 2.25 * q**2, np.where(q < 2, -0.75 * (2 - q)**2, 0))
        return s * w, s * dw / h
    s = 7.0 / (4.0 * np.pi * h * h)
    t = np.clip(1 - 0.5 * q, 0, None)
    return s * t**4 * (2 * q + 1), s * (-5.0 * q * t**3) / h


def lattice_sums(kind, ratio, dx=DX):
    """Exact sums over the infinite square lattice of spacing dx, about a lattice point:
    sum V W (the point itself included) and sum V d (x) d W'(r)/r (= sum V x_ij (x) grad W)."""
    n = int(np.ceil(2 * ratio)) + 1
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    d = np.column_stack([i.ravel(), j.ravel()]) * dx
    r = np.hypot(*d.T)
    w, dw = textbook_kernel(r, ratio * dx, kind)
    g = np.divide(dw, r, out=np.zeros_like(r), where=r > 0)
    vol = dx * dx
    first = vol * np.einsum("n,ni,nj->ij", g, d, d)
    return vol * w.sum(), first.ravel()


# (kernel, h/dx): the shipped ratio, the 1.3 and 2 dx, and Wendland C2 at 2 dx
MOMENT_CASES = [("cubic_spline", 2.0), ("cubic_spline", RATIO), ("cubic_spline", 1.3),
                ("wendland_c2", 2.0)]


@pytest.mark.parametrize("kind,ratio", MOMENT_CASES)
def test_lattice_moments_inside(kind, ratio):
    """Inside a square lattice (uncorrected): sum V W and sum V x_ij (x) grad W equal the
    exact infinite-lattice sums of the textbook kernel (`lattice_sums`), max-norm 1e-12
    (round-off), and sum V grad W = 0 (1e-12 h^-1, lattice symmetry). How far those exact
    sums are from 1 and -I is the kernel's own property (next test), not a tolerance here."""
    x, poly = block()
    h = ratio * DX
    code = kernels.KERNEL_CODES[kind]
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    vol = np.full(len(x), DX * DX)
    zeroth, grad0, first = passes.kernel_moments(x, vol, nbr, count, h, code, False, LAM_MIN)
    inner = interior(x, poly, 2 * h + 1e-12)
    assert inner.sum() > 50
    exact_zeroth, exact_first = lattice_sums(kind, ratio)
    assert np.max(np.abs(zeroth[inner] - exact_zeroth)) < 1e-12
    assert np.max(np.abs(grad0[inner])) * h < 1e-12
    assert np.max(np.abs(first[inner] - exact_first)) < 1e-12
    minus_identity = np.array([-1.0, 0.0, 0.0, -1.0])
    # and the truncated kernel at the free surface really is off (so the correction matters)
    edge = ~interior(x, poly, 0.6 * DX)
    assert np.max(np.abs(first[edge] - minus_identity)) > 0.1


def test_cubic_spline_lattice_error_meets_a_thousandth_at_2h_only():
    """The exact infinite-lattice sums (`lattice_sums`): the cubic spline meets 1e-3 in both
    moments (|sum V W - 1| and the first moment's max-norm distance from -I) at h = 2 dx, and
    not at the shipped h = 1.5 dx nor at 1.3 dx, where the first moment is off by more (so
    the shipped runs renormalise the gradient, `kernel_correction`, whose result the next
    test bounds at 1e-3); Wendland C2 at 2 dx meets it in the first moment only."""
    minus_identity = np.array([-1.0, 0.0, 0.0, -1.0])

    def errors(kind, ratio):
        zeroth, first = lattice_sums(kind, ratio)
        return abs(zeroth - 1.0), np.abs(first - minus_identity).max()

    assert max(errors("cubic_spline", 2.0)) < 1e-3
    for ratio in (RATIO, 1.3):
        assert errors("cubic_spline", ratio)[1] > 1e-3
    zeroth, first = errors("wendland_c2", 2.0)
    assert first < 1e-3 < zeroth


@pytest.mark.parametrize("jitter", [0.0, 0.1])
def test_first_moment_exact_near_free_surface_with_correction(jitter):
    """With the renormalisation at the default h and eigenvalue bound: first gradient moment
    = -I at every particle, corners included (max-norm 1e-3). This holds because the bound
    does not bind on a lattice: the smallest eigenvalue of the moment matrix, at a corner
    particle, is 0.236 on the square lattice at h = 1.5 dx and 0.205 with 10 % jitter
    (measured), above the default `correction_min_eigenvalue`. (The old bound 0.25 clipped the
    four corners: first moment off by 2.7e-2 there.) The zeroth gradient moment is not
    corrected and need not be: the velocity gradient sums differences v_j - v_i, so a
    constant field has zero gradient whatever sum V grad W is."""
    x, poly = block(16, 12, jitter=jitter)
    h = RATIO * DX
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    vol = np.full(len(x), DX * DX)
    _, _, raw = passes.kernel_moments(x, vol, nbr, count, h, 0, False, LAM_MIN)
    eig_min = min(np.linalg.eigvalsh(-np.array([[a, b], [b, d]]))[0] for a, b, _, d in raw)
    assert eig_min > LAM_MIN
    _, _, first = passes.kernel_moments(x, vol, nbr, count, h, 0, True, LAM_MIN)
    assert np.max(np.abs(first - np.array([-1.0, 0.0, 0.0, -1.0]))) < 1e-3


def velocity_gradient(x, v, h, correct):
    n = len(x)
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    m = np.full(n, 2700.0 * DX * DX)
    rho = np.full(n, 2700.0)
    L = np.zeros((n, 4))
    body = records.particles(x, v=v, m=m, rho=rho, L=L)
    passes.velocity_gradient(body, records.neighbours(nbr, count), records.no_images(n), h, 0,
                             correct, LAM_MIN, False, 1.0, 4.0, False)
    return L


def test_linear_velocity_field_exact_gradient():
    """v = A x + b: with correction (default h and bound) L = A at every particle (relative
    max-norm 1e-10, 15 % jitter); without it (h = 2 dx, where the lattice moments hold to
    1e-3) L = A inside only (1e-3) and wrong at the free surface."""
    x, poly = block(20, 14, jitter=0.15, seed=3)
    A = np.array([[0.3, -1.1], [0.7, -0.4]])
    v = x @ A.T + np.array([2.0, -5.0])
    h = RATIO * DX
    L = velocity_gradient(x, v, h, True)
    exact = A.ravel()
    assert np.max(np.abs(L - exact)) / np.abs(A).max() < 1e-10
    xs, polys = block(20, 14)
    h = 2.0 * DX
    L0 = velocity_gradient(xs, xs @ A.T, h, False)
    inner = interior(xs, polys, 2 * h + 1e-12)
    assert np.max(np.abs(L0[inner] - exact)) / np.abs(A).max() < 1e-3
    assert np.max(np.abs(L0[~inner] - exact)) / np.abs(A).max() > 0.1


def test_neighbour_search_matches_brute_force():
    x, _ = block(15, 9, jitter=0.3, seed=5)
    r = 2.6 * DX
    nbr, count = kernels.build_neighbours(x, r, 64)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    for i in range(len(x)):
        expect = set(np.flatnonzero((d[i] < r) & (np.arange(len(x)) != i)))
        assert set(nbr[i, :count[i]]) == expect


def test_kernels_normalised_and_derivative_consistent():
    """2D integral of W = 1 (quadrature, 1e-6) and dW/dr matches finite differences."""
    h = 1.0
    r = np.linspace(0, 2.0, 200001)
    for code in (0, 1):
        w, dw = kernels.kernel_values(r, h, code)
        integral = np.trapezoid(2 * np.pi * r * w, r)
        assert abs(integral - 1.0) < 1e-6
        fd = np.gradient(w, r)
        assert np.max(np.abs(fd[1:-1] - dw[1:-1])) < 1e-4 * np.abs(dw).max()


@pytest.mark.parametrize("a, b, d", [(0.1, 1e-6, 2.0), (2.0, 1e-6, 0.1), (0.1, 1e-3, 1.0),
                                     (1.0, -1e-4, 0.05), (0.05, 0.02, 0.08)])
def test_bounded_inverse_matches_the_clipped_eigen_decomposition(a, b, d):
    """The moment matrix inverse with eigenvalues clipped at lam_min, against numpy's eigen
    decomposition, every entry to 1e-12 relative or 1e-14 of the largest (numpy's rounding
    where the exact entry is 0); the small off-diagonal entry too: that is where an
    eigenvector taken from the cancelling form l1 - d, for a < d, was 1e-4 off."""
    lam = 0.15
    w, V = np.linalg.eigh(np.array([[a, b], [b, d]]))
    exact = V @ np.diag(1.0 / np.maximum(w, lam)) @ V.T
    got = passes._bounded_inverse(a, b, d, lam)
    floor = 1e-14 * np.abs(exact).max()
    for g, e in zip(got, (exact[0, 0], exact[0, 1], exact[1, 1]), strict=True):
        assert g == pytest.approx(e, rel=1e-12, abs=floor)
