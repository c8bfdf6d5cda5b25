"""Smoothing kernels (2D) and the cell-list neighbour search, as numba functions on arrays.

Kernel codes: 0 = cubic B-spline (Monaghan & Lattanzio 1985, 2D normalisation 10/(7 pi h^2)),
1 = Wendland C2 (normalisation 7/(4 pi h^2)). Both have support radius 2h.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

CUBIC_SPLINE, WENDLAND_C2 = 0, 1
KERNEL_CODES = {"cubic_spline": CUBIC_SPLINE, "wendland_c2": WENDLAND_C2}


@njit(cache=True, inline="always")
def kernel_w(r, h, kind):
    """Kernel value W(r, h).

    Parameters
    ----------
    r : float
        Distance between the two points, m.
    h : float
        Smoothing length, m (support 2h).
    kind : int
        0 cubic spline, 1 Wendland C2.

    Returns
    -------
    float
        W in 1/m^2.
    """
    q = r / h
    if kind == 0:
        s = 10.0 / (7.0 * math.pi * h * h)
        if q < 1.0:
            return s * (1.0 - 1.5 * q * q + 0.75 * q * q * q)
        if q < 2.0:
            t = 2.0 - q
            return s * 0.25 * t * t * t
        return 0.0
    s = 7.0 / (4.0 * math.pi * h * h)
    if q < 2.0:
        t = 1.0 - 0.5 * q
        return s * t * t * t * t * (2.0 * q + 1.0)
    return 0.0


@njit(cache=True, inline="always")
def kernel_dw(r, h, kind):
    """Radial derivative dW/dr (<= 0), 1/m^3; see `kernel_w` for the arguments."""
    q = r / h
    if kind == 0:
        s = 10.0 / (7.0 * math.pi * h * h * h)
        if q < 1.0:
            return s * (-3.0 * q + 2.25 * q * q)
        if q < 2.0:
            t = 2.0 - q
            return -s * 0.75 * t * t
        return 0.0
    s = 7.0 / (4.0 * math.pi * h * h * h)
    if q < 2.0:
        t = 1.0 - 0.5 * q
        return -5.0 * s * q * t * t * t
    return 0.0


@njit(cache=True)
def kernel_values(r, h, kind):
    """Vectorised W and dW/dr for an array of distances (tests, diagnostics).

    Parameters
    ----------
    r : (n,) float array
    h : float
    kind : int

    Returns
    -------
    w, dw : (n,) float arrays
    """
    w = np.empty(r.size)
    dw = np.empty(r.size)
    for k in range(r.size):
        w[k] = kernel_w(r[k], h, kind)
        dw[k] = kernel_dw(r[k], h, kind)
    return w, dw


@njit(cache=True)
def max_displacement(x, x0):
    """max over particles and components of |x - x0|, m (the Verlet-list rebuild test)."""
    d = 0.0
    for i in range(x.shape[0]):
        for c in range(x.shape[1]):
            a = abs(x[i, c] - x0[i, c])
            if a > d:
                d = a
    return d


@njit(cache=True)
def _cell_sort(x, origin, cell, nx, ny):
    n = x.shape[0]
    cell_of = np.empty(n, np.int64)
    for i in range(n):
        cx = min(max(int((x[i, 0] - origin[0]) / cell), 0), nx - 1)
        cy = min(max(int((x[i, 1] - origin[1]) / cell), 0), ny - 1)
        cell_of[i] = cx + nx * cy
    order = np.argsort(cell_of)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        start[cell_of[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    return cell_of, order, start


@njit(cache=True, parallel=True)
def build_neighbours(x, radius, max_neighbours):
    """Cell-list neighbour search, O(N): every j != i with |x_i - x_j| < radius.

    Parameters
    ----------
    x : (N, 2) float array
        Positions of one body (bodies are never mixed in SPH sums).
    radius : float
        Search radius (kernel support plus the Verlet skin).
    max_neighbours : int
        Width of the neighbour table.

    Returns
    -------
    nbr : (N, max_neighbours) int64 array
        Neighbour indices, the first count[i] entries of row i are valid.
    count : (N,) int64 array
        Neighbours of each particle; a value above max_neighbours means the table overflowed
        (rebuild wider).
    """
    n = x.shape[0]
    lo0, lo1 = x[:, 0].min(), x[:, 1].min()
    hi0, hi1 = x[:, 0].max(), x[:, 1].max()
    nx = max(1, int((hi0 - lo0) / radius) + 1)
    ny = max(1, int((hi1 - lo1) / radius) + 1)
    origin = np.array([lo0, lo1])
    cell_of, order, start = _cell_sort(x, origin, radius, nx, ny)
    nbr = np.empty((n, max_neighbours), np.int64)
    count = np.zeros(n, np.int64)
    r2 = radius * radius
    for i in prange(n):
        c = cell_of[i]
        cx = c % nx
        cy = c // nx
        k = 0
        for dy in range(-1, 2):
            yy = cy + dy
            if yy < 0 or yy >= ny:
                continue
            for dx in range(-1, 2):
                xx = cx + dx
                if xx < 0 or xx >= nx:
                    continue
                cc = xx + nx * yy
                for s in range(start[cc], start[cc + 1]):
                    j = order[s]
                    if j == i:
                        continue
                    ddx = x[i, 0] - x[j, 0]
                    ddy = x[i, 1] - x[j, 1]
                    if ddx * ddx + ddy * ddy < r2:
                        if k < max_neighbours:
                            nbr[i, k] = j
                        k += 1
        count[i] = k
    return nbr, count
