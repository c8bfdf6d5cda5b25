"""Plastic volume constancy, the paper's own idea (method.md §5): a pressure-Poisson projection
of the velocity of the yielded particles.

After the kick (tentative velocity u*), on the yielded particles that are not on a free
surface:

    L(P')_a = sum_b m_b 8 / (rho_a + rho_b)^2 (P'_a - P'_b) (r_ab . grad_a W_ab)
              / (|r_ab|^2 + eta^2)                        (Cummins-Rudman / Shao-Lo)
    L(P')_a = (1/dt) div u*_a,   div u*_a = tr(sum_b V_b (u*_b - u*_a) (x) B_a grad_a W_ab)
    u_a = u*_a - dt (1/rho_a) grad P'_a,  grad P'_a = rho_a sum_b m_b (P'_a/rho_a^2
              + P'_b/rho_b^2) grad_a W_ab

P' = 0 on particles with truncated kernel support (div r below `sph.projection_min_support`,
1.9: the free surface and the layer within about 2h of it; see the solver's
`VolumeProjectionStep` for why not the usual 1.5) and on elastic particles, which are left
out: they are neither unknowns nor corrected. Mirror images behind a die enter the sums with
the particle's own P' (zero flux through the die). The
divergence uses the renormalised gradient, so a linear isochoric velocity field has zero
right-hand side and is left unchanged. The sparse system (negative Laplacian, nearly
symmetric) is solved with scipy's BiCGSTAB preconditioned by an incomplete LU; iterations and
the relative residual of every solve are recorded.

What it can and cannot change (measured, tests/test_sph_projection.py): the particles that
bound the body lie in the P' = 0 layer and are not corrected, so one projection leaves the
outline's area rate as it was (v = -x on a 30 x 30 lattice: -1.682e-3 m^2/s before and after);
the divergence it takes from the unknowns reappears in the layer. In J2 plasticity the
velocity divergence of yielded material is the elastic volume rate (plastic flow is
isochoric by the flow rule), which the continuity equation already follows: in homogeneous
compression the area sum m / rho is within 1.2e-5 of the exact path without the projection
and 1.3e-4 with it. As the lattice stretches (h fixed) div r falls below 1.9 everywhere and
the projection has no unknowns left (from about 45 % in homogeneous compression).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .kernels import kernel_dw


@njit(cache=True)
def free_surface(x, m, rho, nbr, count, h, kind):
    """div r = -sum_b V_b (x_a - x_b) . grad_a W_ab (2 inside a 2D body), (N,)."""
    n = x.shape[0]
    out = np.zeros(n)
    supp2 = 4.0 * h * h
    for a in range(n):
        s = 0.0
        for k in range(count[a]):
            b = nbr[a, k]
            d0 = x[a, 0] - x[b, 0]
            d1 = x[a, 1] - x[b, 1]
            r2 = d0 * d0 + d1 * d1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernel_dw(r, h, kind) / r
            s -= m[b] / rho[b] * g * r2
        out[a] = s
    return out


@njit(cache=True)
def assemble(x, v, m, rho, nbr, count, h, kind, B, index, eta2, dt, gdie, gn, ggap, gvd, gw):
    """COO entries of -L (rows, cols, vals) over the unknowns and the right-hand side
    -(1/dt) div u*. index[a] = unknown number of particle a or -1."""
    n = x.shape[0]
    nu = 0
    for a in range(n):
        if index[a] >= 0:
            nu += 1
    width = nbr.shape[1]
    rows = np.empty(nu * (2 * width + 3), np.int64)
    cols = np.empty(nu * (2 * width + 3), np.int64)
    vals = np.empty(nu * (2 * width + 3))
    rhs = np.zeros(nu)
    supp2 = 4.0 * h * h
    e = 0
    for a in range(n):
        ia = index[a]
        if ia < 0:
            continue
        diag = 0.0
        gxx = 0.0
        gxy = 0.0
        gyx = 0.0
        gyy = 0.0
        for k in range(count[a]):
            b = nbr[a, k]
            d0 = x[a, 0] - x[b, 0]
            d1 = x[a, 1] - x[b, 1]
            r2 = d0 * d0 + d1 * d1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernel_dw(r, h, kind) / r
            wx = g * d0
            wy = g * d1
            vb = m[b] / rho[b]
            gxx += vb * (v[b, 0] - v[a, 0]) * wx
            gxy += vb * (v[b, 0] - v[a, 0]) * wy
            gyx += vb * (v[b, 1] - v[a, 1]) * wx
            gyy += vb * (v[b, 1] - v[a, 1]) * wy
            c = m[b] * 8.0 / (rho[a] + rho[b]) ** 2 * (g * r2) / (r2 + eta2)  # < 0
            diag -= c
            ib = index[b]
            if ib >= 0:
                rows[e] = ia
                cols[e] = ib
                vals[e] = c
                e += 1
        # mirror images behind a die (same P', mirrored normal velocity): zero flux there
        for kk in range(count[a] + 1):
            b = nbr[a, kk] if kk < count[a] else np.int64(a)
            if gdie[b] < 0:
                continue
            n0 = gn[b, 0]
            n1 = gn[b, 1]
            d0 = x[a, 0] - (x[b, 0] - 2.0 * ggap[b] * n0)
            d1 = x[a, 1] - (x[b, 1] - 2.0 * ggap[b] * n1)
            r2 = d0 * d0 + d1 * d1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernel_dw(r, h, kind) / r
            wx = g * d0
            wy = g * d1
            vb = gw[b] * m[b] / rho[b]
            rv0 = v[b, 0] - gvd[b, 0]
            rv1 = v[b, 1] - gvd[b, 1]
            vn = rv0 * n0 + rv1 * n1
            u0 = gvd[b, 0] + rv0 - 2.0 * vn * n0
            u1 = gvd[b, 1] + rv1 - 2.0 * vn * n1
            gxx += vb * (u0 - v[a, 0]) * wx
            gxy += vb * (u0 - v[a, 0]) * wy
            gyx += vb * (u1 - v[a, 1]) * wx
            gyy += vb * (u1 - v[a, 1]) * wy
            c = gw[b] * m[b] * 8.0 / (rho[a] + rho[b]) ** 2 * (g * r2) / (r2 + eta2)
            ib = index[b]
            if ib != ia:
                diag -= c
                if ib >= 0:
                    rows[e] = ia
                    cols[e] = ib
                    vals[e] = c
                    e += 1
        rows[e] = ia
        cols[e] = ia
        vals[e] = diag
        e += 1
        bxx = B[a, 0]
        bxy = B[a, 1]
        byy = B[a, 2]
        div = (gxx * bxx + gxy * bxy) + (gyx * bxy + gyy * byy)
        rhs[ia] = -div / dt
    return rows[:e], cols[:e], vals[:e], rhs


@njit(cache=True)
def correct(x, v, m, rho, nbr, count, h, kind, P, index, dt, gdie, gn, ggap, gw):
    """u_a -= dt grad P'_a / rho_a on the unknowns; returns the velocity change (N, 2)."""
    n = x.shape[0]
    dv = np.zeros((n, 2))
    supp2 = 4.0 * h * h
    for a in range(n):
        if index[a] < 0:
            continue
        pa = P[a]
        ax = 0.0
        ay = 0.0
        for k in range(count[a]):
            b = nbr[a, k]
            d0 = x[a, 0] - x[b, 0]
            d1 = x[a, 1] - x[b, 1]
            r2 = d0 * d0 + d1 * d1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernel_dw(r, h, kind) / r
            f = m[b] * (pa / rho[a] ** 2 + P[b] / rho[b] ** 2) * g
            ax += f * d0
            ay += f * d1
        for kk in range(count[a] + 1):
            b = nbr[a, kk] if kk < count[a] else np.int64(a)
            if gdie[b] < 0:
                continue
            n0 = gn[b, 0]
            n1 = gn[b, 1]
            d0 = x[a, 0] - (x[b, 0] - 2.0 * ggap[b] * n0)
            d1 = x[a, 1] - (x[b, 1] - 2.0 * ggap[b] * n1)
            r2 = d0 * d0 + d1 * d1
            if r2 >= supp2 or r2 == 0.0:
                continue
            r = math.sqrt(r2)
            g = kernel_dw(r, h, kind) / r
            f = gw[b] * m[b] * (pa / rho[a] ** 2 + P[b] / rho[b] ** 2) * g
            ax += f * d0
            ay += f * d1
        dv[a, 0] = -dt * ax
        dv[a, 1] = -dt * ay
    return dv


def project(body, kind, yielded, free, dt, eta_ratio, tol, maxiter):
    """Project the body's velocity (after the kick) on its yielded interior particles.

    Returns (dv (N, 2), iterations, relative residual, number of unknowns)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    n = len(body.x)
    mask = yielded & ~free
    index = np.full(n, -1, np.int64)
    nu = int(mask.sum())
    if nu == 0:
        return np.zeros((n, 2)), 0, 0.0, 0
    index[mask] = np.arange(nu)
    h = body.h
    rows, cols, vals, rhs = assemble(body.x, body.v, body.m, body.rho, body.nbr, body.count,
                                     h, kind, body.B, index, (eta_ratio * h) ** 2, dt,
                                     body.gdie, body.gn, body.ggap, body.gvd, body.gw)
    norm_b = float(np.linalg.norm(rhs))
    if norm_b == 0.0:
        return np.zeros((n, 2)), 0, 0.0, nu
    A = sp.csr_matrix((vals, (rows, cols)), shape=(nu, nu))
    scale = 1.0 / A.diagonal()
    As = sp.diags(scale) @ A  # Jacobi-scaled rows, then ILU
    bs = scale * rhs
    try:
        ilu = spla.spilu(As.tocsc(), drop_tol=1e-5, fill_factor=10)
        M = spla.LinearOperator((nu, nu), ilu.solve)
    except RuntimeError:
        M = None
    its = [0]

    def count_it(_):
        its[0] += 1

    sol, info = spla.bicgstab(As, bs, rtol=tol, atol=0.0, maxiter=maxiter, M=M,
                              callback=count_it)
    res = float(np.linalg.norm(A @ sol - rhs) / norm_b)
    P = np.zeros(n)
    P[mask] = sol
    dv = correct(body.x, body.v, body.m, body.rho, body.nbr, body.count, h, kind, P, index,
                 dt, body.gdie, body.gn, body.ggap, body.gw)
    body.pressure_correction = P
    return dv, its[0], res, nu
