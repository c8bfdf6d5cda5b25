"""Plastic volume constancy, the paper's own idea (method.md §5): a projection of the velocity
of the yielded particles onto a divergence-free field, after the kick (tentative velocity u*).

Two operators (`sph.projection_operator`):

exact (default), `project_exact`: the smallest change of the yielded particles' velocity in
the kinetic-energy norm that makes the solver's own divergence D (that of the velocity-gradient
pass, renormalised, mirror images included) zero on every unknown,

    du = M^-1 D^T lambda,   (D M^-1 D^T) lambda = -D u*,

a symmetric positive definite system (BiCGSTAB with an incomplete LU). lambda = 0 on the free
surface (div r < `sph.projection_min_support`, 1.5), whose particles are still moved by their
neighbours' lambda: that is what lets the outline follow. lambda = dt V p, p the pressure whose
SPH force D^T (V p) is the impulse (kept as `pressure_correction`, not added to the stress).

What it costs (measured, tests/test_sph_projection.py): with div v = 0 the elastic law no
longer moves the mean stress of yielded particles, so their pressure cannot follow the
hardening: in homogeneous compression at 1 mm the area change at 50 % is -7.3e-4 (-1.71e-3
without, the exact elastic path -1.70e-3) but the die force falls 8-16 % below the exact path.
Adding p to the stress (an incremental pressure correction) was tried: the pressure carries
the near-null, checkerboard modes of D M^-1 D^T, which grew tenfold per step with the
artificial stress on (and to an energy error of -12 % with a Shepard filter).

shao_lo, `project`: the paper's form,

    L(P')_a = sum_b m_b 8 / (rho_a + rho_b)^2 (P'_a - P'_b) (r_ab . grad_a W_ab)
              / (|r_ab|^2 + eta^2)                        (Cummins-Rudman / Shao-Lo)
    L(P')_a = (1/dt) div u*_a,   u_a = u*_a - dt (1/rho_a) grad P'_a,
    grad P'_a = rho_a sum_b m_b (P'_a/rho_a^2 + P'_b/rho_b^2) grad_a W_ab,

P' = 0 on the particles with truncated support (use `projection_min_support` = 1.9 with it:
at 1.5 the near-surface unknowns, where this Laplacian is not the divergence of this gradient,
drove the homogeneous case unstable) and only the unknowns corrected. Measured
(tests/test_sph_projection.py): it leaves the area as it was (v = -x on a 30 x 30 lattice: the
divergence it takes from the unknowns reappears in the P' = 0 layer; in homogeneous
compression the area sum m / rho changes -1.7128e-3 with it, -1.7133e-3 without).

Elastic particles are left out of both (neither unknowns nor corrected). A linear isochoric
velocity field has zero right-hand side in both and is left unchanged. Iterations and the
relative residual of every solve are recorded.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .images import image_offset, image_velocity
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


@njit(cache=True, inline="always")
def largest_fan(im):
    """The most images any particle has (`records.Images.gk`), for the entry counts."""
    k = 1
    for a in range(im.gk.shape[0]):
        if im.gdie[a] >= 0 and im.gk[a] > k:
            k = im.gk[a]
    return k


@njit(cache=True, inline="always")
def unknown_count(index):
    """How many particles carry a pressure unknown (index >= 0)."""
    nu = 0
    for a in range(index.shape[0]):
        if index[a] >= 0:
            nu += 1
    return nu


@njit(cache=True)
def assemble(body, nb, im, h, kind, index, eta2, dt):
    """COO entries of -L (rows, cols, vals) over the unknowns and the right-hand side
    -(1/dt) div u*. body (records.Particles: x, v, m, rho, B), nb (records.Neighbours) and
    im (records.Images) of one body; index[a] = unknown number of particle a or -1."""
    x = body.x
    v = body.v
    m = body.m
    rho = body.rho
    B = body.B
    nbr = nb.nbr
    count = nb.count
    gdie = im.gdie
    gvd = im.gvd
    gk = im.gk
    goff = im.goff
    gsn = im.gsn
    gsw = im.gsw
    gnear = im.gnear
    n = x.shape[0]
    nu = unknown_count(index)
    width = nbr.shape[1]
    fan = largest_fan(im)
    rows = np.empty(nu * ((fan + 1) * width + fan + 2), np.int64)
    cols = np.empty(nu * ((fan + 1) * width + fan + 2), np.int64)
    vals = np.empty(nu * ((fan + 1) * width + fan + 2))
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
        for kk in range(count[a] + 1 if gnear[a] else 0):
            b = nbr[a, kk] if kk < count[a] else np.int64(a)
            if gdie[b] < 0:
                continue
            for q in range(gk[b]):
                d0, d1, r2 = image_offset(x[a, 0], x[a, 1], x, b, goff, q)
                if r2 >= supp2 or r2 == 0.0:
                    continue
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                wx = g * d0
                wy = g * d1
                vb = gsw[q, b] * m[b] / rho[b]
                u0, u1 = image_velocity(v, gvd, b, gsn[q, b, 0], gsn[q, b, 1])
                gxx += vb * (u0 - v[a, 0]) * wx
                gxy += vb * (u0 - v[a, 0]) * wy
                gyx += vb * (u1 - v[a, 1]) * wx
                gyy += vb * (u1 - v[a, 1]) * wy
                c = gsw[q, b] * m[b] * 8.0 / (rho[a] + rho[b]) ** 2 * (g * r2) / (r2 + eta2)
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
def correct(body, nb, im, h, kind, P, index, dt):
    """u_a -= dt grad P'_a / rho_a on the unknowns; returns the velocity change (N, 2).
    Arguments as `assemble`, P the pressure P' of every particle."""
    x = body.x
    m = body.m
    rho = body.rho
    nbr = nb.nbr
    count = nb.count
    gdie = im.gdie
    gk = im.gk
    goff = im.goff
    gsw = im.gsw
    gnear = im.gnear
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
        for kk in range(count[a] + 1 if gnear[a] else 0):
            b = nbr[a, kk] if kk < count[a] else np.int64(a)
            if gdie[b] < 0:
                continue
            for q in range(gk[b]):
                d0, d1, r2 = image_offset(x[a, 0], x[a, 1], x, b, goff, q)
                if r2 >= supp2 or r2 == 0.0:
                    continue
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                f = gsw[q, b] * m[b] * (pa / rho[a] ** 2 + P[b] / rho[b] ** 2) * g
                ax += f * d0
                ay += f * d1
        dv[a, 0] = -dt * ax
        dv[a, 1] = -dt * ay
    return dv


@njit(cache=True, inline="always")
def _corrected(B, a, gx, gy):
    """B_a . (gx, gy): the renormalised kernel gradient (B symmetric, rows [xx, xy, yy])."""
    return gx * B[a, 0] + gy * B[a, 1], gx * B[a, 1] + gy * B[a, 2]


@njit(cache=True)
def divergence_operator(body, nb, im, h, kind, index):
    """The velocity divergence of the unknowns as a linear map of the velocity change.

    div_a u = sum_b V_b (u_b - u_a) . B_a grad_a W_ab, the mirror image of b (if any) adding
    V_b w_b (v_die + Q_b (u_b - v_die) - u_a) . B_a grad_a W_ab', Q = I - 2 n n^T: the same
    divergence as the velocity-gradient pass. Returns the COO entries (rows = unknown number,
    cols = 2 b + component) of its linear part and div_a of the current velocity v.
    Arguments as `assemble`.
    """
    x = body.x
    v = body.v
    m = body.m
    rho = body.rho
    B = body.B
    nbr = nb.nbr
    count = nb.count
    gdie = im.gdie
    gvd = im.gvd
    gk = im.gk
    goff = im.goff
    gsn = im.gsn
    gsw = im.gsw
    n = x.shape[0]
    nu = unknown_count(index)
    width = nbr.shape[1] + 1
    size = nu * 4 * ((largest_fan(im) + 1) * width + 1)
    rows = np.empty(size, np.int64)
    cols = np.empty(size, np.int64)
    vals = np.empty(size)
    div = np.zeros(nu)
    supp2 = 4.0 * h * h
    e = 0
    for a in range(n):
        ia = index[a]
        if ia < 0:
            continue
        sa0 = 0.0
        sa1 = 0.0
        d = 0.0
        for kk in range(count[a] + 1):
            b = nbr[a, kk] if kk < count[a] else np.int64(a)
            if kk < count[a]:
                d0 = x[a, 0] - x[b, 0]
                d1 = x[a, 1] - x[b, 1]
                r2 = d0 * d0 + d1 * d1
                if r2 < supp2 and r2 > 0.0:
                    r = math.sqrt(r2)
                    g = kernel_dw(r, h, kind) / r
                    t0, t1 = _corrected(B, a, g * d0, g * d1)
                    vb = m[b] / rho[b]
                    rows[e] = ia
                    cols[e] = 2 * b
                    vals[e] = vb * t0
                    rows[e + 1] = ia
                    cols[e + 1] = 2 * b + 1
                    vals[e + 1] = vb * t1
                    e += 2
                    sa0 -= vb * t0
                    sa1 -= vb * t1
                    d += vb * ((v[b, 0] - v[a, 0]) * t0 + (v[b, 1] - v[a, 1]) * t1)
            if gdie[b] < 0:
                continue
            for q in range(gk[b]):
                d0, d1, r2 = image_offset(x[a, 0], x[a, 1], x, b, goff, q)
                if r2 >= supp2 or r2 == 0.0:
                    continue
                n0 = gsn[q, b, 0]
                n1 = gsn[q, b, 1]
                r = math.sqrt(r2)
                g = kernel_dw(r, h, kind) / r
                t0, t1 = _corrected(B, a, g * d0, g * d1)
                vb = gsw[q, b] * m[b] / rho[b]
                tn = t0 * n0 + t1 * n1  # Q t = t - 2 (t . n) n
                rows[e] = ia
                cols[e] = 2 * b
                vals[e] = vb * (t0 - 2.0 * tn * n0)
                rows[e + 1] = ia
                cols[e + 1] = 2 * b + 1
                vals[e + 1] = vb * (t1 - 2.0 * tn * n1)
                e += 2
                sa0 -= vb * t0
                sa1 -= vb * t1
                u0, u1 = image_velocity(v, gvd, b, n0, n1)
                d += vb * ((u0 - v[a, 0]) * t0 + (u1 - v[a, 1]) * t1)
        rows[e] = ia
        cols[e] = 2 * a
        vals[e] = sa0
        rows[e + 1] = ia
        cols[e + 1] = 2 * a + 1
        vals[e + 1] = sa1
        e += 2
        div[ia] = d
    return rows[:e], cols[:e], vals[:e], div


def _unknowns(yielded, free):
    """The projection's unknowns, the yielded particles off the free surface: (mask, unknown
    number of each particle or -1, count)."""
    mask = yielded & ~free
    index = np.full(len(mask), -1, np.int64)
    nu = int(mask.sum())
    index[mask] = np.arange(nu)
    return mask, index, nu


# A kept incomplete LU is refactored once a solve with it takes more than this many times the
# BiCGSTAB iterations of the solve it was made for (plus 2): made afresh every step, the
# factorisation was the larger part of the projection's cost, and the matrix moves little in
# a step.
REFACTOR_RATIO = 2.0


class Preconditioner:
    """The incomplete LU of one body's Jacobi-scaled PPE matrix, kept from step to step while
    the unknowns are the same particles and it still cuts the iterations: the matrix moves
    little in one time step, and any preconditioner leaves the solution's tolerance as it is
    (the residual is checked on the unpreconditioned system)."""

    def __init__(self):
        self.ilu = None
        self.mask = None  # the unknowns it was made for
        self.fresh_iterations = None  # of the first solve with it
        self.factorisations = 0

    def factor(self, As, mask):
        import scipy.sparse.linalg as spla

        self.mask = mask.copy()
        self.factorisations += 1
        try:
            self.ilu = spla.spilu(As.tocsc(), drop_tol=1e-5, fill_factor=10)
        except RuntimeError:
            self.ilu = None
        self.fresh_iterations = None

    def usable(self, mask) -> bool:
        return self.mask is not None and np.array_equal(mask, self.mask)


def _krylov(A, rhs, tol, maxiter, mask=None, kept: Preconditioner | None = None):
    """BiCGSTAB on the Jacobi-scaled system with an incomplete-LU preconditioner (`kept` from
    an earlier step where `mask`, the unknowns, is the same); returns (solution, iterations,
    relative residual of the unscaled system)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    nu = A.shape[0]
    norm_b = float(np.linalg.norm(rhs))
    scale = 1.0 / A.diagonal()
    As = sp.diags(scale) @ A
    bs = scale * rhs
    if kept is None:
        kept, mask = Preconditioner(), np.ones(nu, dtype=bool)
    reused = kept.usable(mask)
    if not reused:
        kept.factor(As, mask)

    def solve():
        M = (None if kept.ilu is None
             else spla.LinearOperator((nu, nu), kept.ilu.solve))
        its = [0]

        def count_it(_):
            its[0] += 1

        sol, _ = spla.bicgstab(As, bs, rtol=tol, atol=0.0, maxiter=maxiter, M=M,
                               callback=count_it)
        return sol, its[0], float(np.linalg.norm(A @ sol - rhs) / norm_b)

    sol, its, res = solve()
    fresh = kept.fresh_iterations
    if reused and (not res <= tol or (fresh is not None and its > REFACTOR_RATIO * fresh + 2)):
        kept.factor(As, mask)  # for the next step; this one again only where it failed
        if not res <= tol:
            sol, its, res = solve()
            kept.fresh_iterations = its
    elif fresh is None:
        kept.fresh_iterations = its
    return sol, its, res


def project_exact(body, kind, yielded, free, dt, tol, maxiter, kept=None):
    """The exact discrete projection: the smallest change of the yielded particles' velocity,
    in the kinetic-energy norm, that makes the solver's own divergence D (that of the
    velocity-gradient pass, mirror images included) zero on every unknown:

        du = M^-1 D^T lambda,   (D M^-1 D^T) lambda = -D u*,

    M the particle masses; D's columns are restricted to the yielded particles (elastic ones
    are left out). lambda (= dt V p, p the pressure whose SPH force D^T (V p) is this
    impulse, kept as `pressure_correction`) is zero on the free surface (`free`), whose
    particles are still moved by their neighbours' lambda. The matrix is
    symmetric positive definite and the change is an M-orthogonal projection, so it never
    adds kinetic energy (the paper's Shao-Lo form, `project`, can: its Laplacian is not the
    divergence of its gradient). Returns (dv (N, 2), iterations, relative residual, number of
    unknowns)."""
    import scipy.sparse as sp

    n = len(body.x)
    mask, index, nu = _unknowns(yielded, free)
    if nu == 0:
        return np.zeros((n, 2)), 0, 0.0, 0
    r, c, v, div = divergence_operator(body.particles, body.neighbours, body.images, body.h,
                                       kind, index)
    if float(np.linalg.norm(div)) == 0.0:
        return np.zeros((n, 2)), 0, 0.0, nu
    moved = np.repeat(yielded, 2)[c]
    D = sp.csr_matrix((v[moved], (r[moved], c[moved])), shape=(nu, 2 * n))
    inv_mass = sp.diags(np.repeat(1.0 / body.m, 2))
    DM = (D @ inv_mass).tocsr()
    lam, its, res = _krylov((DM @ D.T).tocsr(), -div, tol, maxiter, mask, kept)
    body.pressure_correction = np.zeros(n)
    body.pressure_correction[mask] = lam / (dt * (body.m / body.rho)[mask])
    return (DM.T @ lam).reshape(n, 2), its, res, nu


def project(body, kind, yielded, free, dt, eta_ratio, tol, maxiter, kept=None):
    """Project the body's velocity (after the kick) on its yielded interior particles.

    Returns (dv (N, 2), iterations, relative residual, number of unknowns)."""
    import scipy.sparse as sp

    n = len(body.x)
    mask, index, nu = _unknowns(yielded, free)
    if nu == 0:
        return np.zeros((n, 2)), 0, 0.0, 0
    h = body.h
    rows, cols, vals, rhs = assemble(body.particles, body.neighbours, body.images, h, kind,
                                     index, (eta_ratio * h) ** 2, dt)
    if float(np.linalg.norm(rhs)) == 0.0:
        return np.zeros((n, 2)), 0, 0.0, nu
    A = sp.csr_matrix((vals, (rows, cols)), shape=(nu, nu))
    sol, its, res = _krylov(A, rhs, tol, maxiter, mask, kept)
    P = np.zeros(n)
    P[mask] = sol
    dv = correct(body.particles, body.neighbours, body.images, h, kind, P, index, dt)
    body.pressure_correction = P
    return dv, its, res, nu
