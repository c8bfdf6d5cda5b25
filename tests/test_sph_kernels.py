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

# (kernel, h/dx, tolerance of sum V W - 1, of the first moment + I), max-norm over the interior
# particles of a square lattice, uncorrected. The issue asks for 1e-3 in every moment; the
# cubic spline meets that only at h = 2 dx (measured: 4.2e-5 and 9.0e-4). At the default
# h = 1.5 dx its lattice error is 3.44e-3 in sum V W and 6.72e-3 in the first moment (at the
# issue's 1.3 dx: 5.3e-5 and 1.05e-2; at 1.7 dx: 1.7e-3 and 7.8e-3 — not monotone in h,
# the B-spline's lattice sums oscillate with h/dx). So at the default ratio the uncorrected
# moments are asserted at what the kernel truly gives there (the measured value, rounded up
# by under 5 %), and the 1e-3 of the issue is met with `kernel_correction` on (default; next
# test). sum V grad W = 0 holds to round-off inside at every h (lattice symmetry). Wendland
# C2 has a zeroth-moment error of 1.2e-3 even at 2 dx (a known property of the Wendland
# kernels).
MOMENT_CASES = [("cubic_spline", 2.0, 1e-3, 1e-3), ("cubic_spline", RATIO, 3.5e-3, 7e-3),
                ("cubic_spline", 1.3, 1e-4, 1.1e-2), ("wendland_c2", 2.0, 1.3e-3, 1e-3)]


@pytest.mark.parametrize("kind,ratio,tol0,tol1", MOMENT_CASES)
def test_lattice_moments_inside(kind, ratio, tol0, tol1):
    """Inside: sum V W = 1, sum V grad W = 0 (1e-12 h^-1), sum V x_ij (x) grad W = -I."""
    x, poly = block()
    h = ratio * DX
    code = kernels.KERNEL_CODES[kind]
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    vol = np.full(len(x), DX * DX)
    zeroth, grad0, first = passes.kernel_moments(x, vol, nbr, count, h, code, False, LAM_MIN)
    inner = interior(x, poly, 2 * h + 1e-12)
    assert inner.sum() > 50
    assert np.max(np.abs(zeroth[inner] - 1.0)) < tol0
    assert np.max(np.abs(grad0[inner])) * h < 1e-12
    minus_identity = np.array([-1.0, 0.0, 0.0, -1.0])
    assert np.max(np.abs(first[inner] - minus_identity)) < tol1
    # and the truncated kernel at the free surface really is off (so the correction matters)
    edge = ~interior(x, poly, 0.6 * DX)
    assert np.max(np.abs(first[edge] - minus_identity)) > 0.1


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
