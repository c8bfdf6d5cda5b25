"""SPH kernels and gradients: lattice moments, free-surface correction, linear exactness."""

from __future__ import annotations

import numpy as np
import pytest

from sph import kernels, lattice, passes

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


# (kernel, h/dx, tolerance of sum V W, of the first moment), max-norm over interior particles.
# Measured on the square lattice: the cubic spline at h = 2 dx meets 1e-3 in every moment; at
# the default h = 1.3 dx its zeroth moment is 5e-5 but its first moment is off by 1.05e-2,
# which is why `kernel_correction` is on by default. Wendland C2 needs h = 2 dx and still has a
# zeroth-moment error of 1.2e-3 (a known property of the Wendland kernels).
MOMENT_CASES = [("cubic_spline", 2.0, 1e-3, 1e-3), ("cubic_spline", 1.3, 1e-4, 1.1e-2),
                ("wendland_c2", 2.0, 1.3e-3, 1e-3)]


@pytest.mark.parametrize("kind,ratio,tol0,tol1", MOMENT_CASES)
def test_lattice_moments_inside(kind, ratio, tol0, tol1):
    """Inside: sum V W = 1, sum V grad W = 0 (1e-12 h^-1), sum V x_ij (x) grad W = -I."""
    x, poly = block()
    h = ratio * DX
    code = kernels.KERNEL_CODES[kind]
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    vol = np.full(len(x), DX * DX)
    zeroth, grad0, first = passes.kernel_moments(x, vol, nbr, count, h, code, False, 0.25)
    inner = interior(x, poly, 2 * h + 1e-12)
    assert inner.sum() > 50
    assert np.max(np.abs(zeroth[inner] - 1.0)) < tol0
    assert np.max(np.abs(grad0[inner])) * h < 1e-12
    minus_identity = np.array([-1.0, 0.0, 0.0, -1.0])
    assert np.max(np.abs(first[inner] - minus_identity)) < tol1
    # and the truncated kernel at the free surface really is off (so the correction matters)
    edge = ~interior(x, poly, 0.6 * DX)
    assert np.max(np.abs(first[edge] - minus_identity)) > 0.1


def test_first_moment_exact_near_free_surface_with_correction():
    """With the renormalisation: first gradient moment = -I everywhere (max-norm 1e-3)."""
    x, poly = block(16, 12, jitter=0.1)
    h = 1.3 * DX
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    vol = np.full(len(x), DX * DX)
    _, _, first = passes.kernel_moments(x, vol, nbr, count, h, 0, True, 0.05)
    assert np.max(np.abs(first - np.array([-1.0, 0.0, 0.0, -1.0]))) < 1e-3


def velocity_gradient(x, v, h, correct):
    n = len(x)
    nbr, count = kernels.build_neighbours(x, 2 * h, 80)
    m = np.full(n, 2700.0 * DX * DX)
    rho = np.full(n, 2700.0)
    grad = np.zeros(nbr.shape)
    L = np.zeros((n, 4))
    B = np.zeros((n, 3))
    gdie = np.full(n, -1, np.int64)
    passes.velocity_gradient(x, v, m, rho, nbr, count, h, 0, correct, 0.05, grad, grad, False,
                             1.0, 4.0, L, B, False, gdie, np.zeros((n, 2)), np.zeros(n),
                             np.zeros((n, 2)), np.zeros((n, 4)), np.zeros(n))
    return L


def test_linear_velocity_field_exact_gradient():
    """v = A x + b: with correction L = A at every particle (relative max-norm 1e-10),
    without it (h = 2 dx, where the lattice moments hold to 1e-3) L = A inside only (1e-3)
    and wrong at the free surface."""
    x, poly = block(20, 14, jitter=0.15, seed=3)
    A = np.array([[0.3, -1.1], [0.7, -0.4]])
    v = x @ A.T + np.array([2.0, -5.0])
    h = 1.3 * DX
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
